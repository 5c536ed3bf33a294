//! LaneNet network parity with the public TensorFlow graph (fixtures from
//! `tools/lanenet/make_parity_fixtures.py`: random weights incl. EMA shadows and BN statistics,
//! TuSimple and OpenLKA frames).

use candle_core::{DType, Device, Tensor};
use lkalert::guidance::{network::binary_argmax, Graph, LaneNet, INPUT_HEIGHT, INPUT_WIDTH};

const FIXTURES: &str = "tests/fixtures/lanenet";

/// The largest absolute difference between two tensors of one shape.
fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn load(name: &str) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(format!("{FIXTURES}/{name}"), &Device::Cpu).unwrap()
}

#[test]
fn cpu_graph_matches_tensorflow() {
    network_matches_tensorflow(Graph::Cpu);
}

#[test]
fn candle_graph_matches_tensorflow() {
    network_matches_tensorflow(Graph::Candle);
}

#[test]
fn the_cpu_device_runs_the_cpu_graph() {
    let lanenet = LaneNet::random(1, &Device::Cpu).unwrap();
    assert_eq!(lanenet.graph(), Graph::Cpu);
}

fn network_matches_tensorflow(graph: Graph) {
    let lanenet = LaneNet::load_with(
        format!("{FIXTURES}/weights_f16.safetensors").as_ref(),
        &Device::Cpu,
        graph,
    )
    .unwrap();
    assert_eq!(lanenet.graph(), graph);
    let tf = load("parity_tf.safetensors");
    let frames = tf["input_bgr"].dim(0).unwrap();
    // From the JPEG files themselves, as the public script reads them (cv2.imread, then
    // cv2.resize): our decode and resize must give TF's input bytes exactly.
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{FIXTURES}/parity.json")).unwrap())
            .unwrap();
    let paths = meta["parity_frames"].as_array().unwrap();
    assert_eq!(paths.len(), frames);
    let inputs: Vec<Vec<u8>> = paths
        .iter()
        .enumerate()
        .map(|(i, rel)| {
            let bytes = std::fs::read(format!("../shared/data/{}", rel.as_str().unwrap())).unwrap();
            let frame = lkalert::decode::decode_jpeg(&bytes, u64::MAX).unwrap();
            let ours = lkalert::guidance::preprocess::resize_frame_bgr(&frame).unwrap();
            let theirs = tf["input_bgr"].get(i).unwrap().flatten_all().unwrap();
            assert_eq!(
                ours,
                theirs.to_vec1::<u8>().unwrap(),
                "{rel}: input differs from TF's"
            );
            ours
        })
        .collect();
    let views: Vec<&[u8]> = inputs.iter().map(|v| v.as_slice()).collect();
    let out = lanenet.forward_resized_bgr(&views).unwrap();

    let rows = tf["rows"].to_dtype(DType::U32).unwrap();
    // Ours is NCHW; TF's fixtures are NHWC at the kept rows.
    let nhwc = |t: &Tensor| {
        t.index_select(&rows, 2)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap()
    };
    let logits_diff = max_diff(&nhwc(&out.binary_logits), &tf["binary_logits_rows"]);
    let embedding_diff = max_diff(&nhwc(&out.embedding), &tf["embedding_rows"]);
    println!(
        "{graph:?}: max |logits - tf| = {logits_diff:e}, max |embedding - tf| = {embedding_diff:e}"
    );
    assert!(
        logits_diff <= 1e-4,
        "binary logits differ from TF by {logits_diff}"
    );
    assert!(
        embedding_diff <= 1e-4,
        "embedding differs from TF by {embedding_diff}"
    );

    // Argmax over every pixel: identical except where our own logits are within 1e-4 of a tie.
    let ours = binary_argmax(&out.binary_logits)
        .unwrap()
        .to_dtype(DType::U8)
        .unwrap();
    let ours = ours.flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let theirs = tf["argmax"].flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let l = &out.binary_logits;
    let margin = (l.narrow(1, 1, 1).unwrap() - l.narrow(1, 0, 1).unwrap())
        .unwrap()
        .abs()
        .unwrap();
    let margin = margin.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(ours.len(), frames * INPUT_WIDTH * INPUT_HEIGHT);
    let mismatches: Vec<usize> = (0..ours.len()).filter(|&i| ours[i] != theirs[i]).collect();
    let unexplained = mismatches.iter().filter(|&&i| margin[i] >= 1e-4).count();
    println!(
        "argmax mismatches {} (all near ties: {})",
        mismatches.len(),
        unexplained == 0
    );
    assert_eq!(unexplained, 0, "argmax differs from TF away from ties");
    let lane_fraction = ours.iter().map(|&v| v as f64).sum::<f64>() / ours.len() as f64;
    assert!(
        lane_fraction > 0.01 && lane_fraction < 0.99,
        "degenerate fixture: lane fraction {lane_fraction}"
    );
}

#[test]
fn missing_or_misshaped_tensor_is_named() {
    let dir = std::env::temp_dir().join(format!("lkalert-lanenet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut tensors = load("weights_f16.safetensors");
    let name = "LaneNet/bisenetv2_backend/instance_seg/pix_embedding_conv/W";
    let removed = tensors.remove(name).unwrap();
    let path = dir.join("missing.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let err = format!("{:#}", LaneNet::load(&path, &Device::Cpu).err().unwrap());
    assert!(err.contains(name) && err.contains("missing"), "{err}");

    tensors.insert(name.to_string(), removed.reshape((2, 2, 128, 1)).unwrap());
    let path = dir.join("misshaped.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let err = format!("{:#}", LaneNet::load(&path, &Device::Cpu).err().unwrap());
    assert!(
        err.contains(name) && err.contains("[2, 2, 128, 1]"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn lanenet_can_be_shared_across_worker_threads() {
    fn shareable<T: Send + Sync>() {}
    shareable::<LaneNet>();
    let a = LaneNet::random(7, &Device::Cpu).unwrap();
    let b = LaneNet::random(7, &Device::Cpu).unwrap();
    let frame = vec![128u8; INPUT_WIDTH * INPUT_HEIGHT * 3];
    let (x, y) = (
        a.forward_resized_bgr(&[&frame]).unwrap(),
        b.forward_resized_bgr(&[&frame]).unwrap(),
    );
    let diff = (x.embedding - y.embedding)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0, "random weights must be deterministic per seed");
}

#[test]
fn cpu_graph_batched_equals_alone_and_the_candle_graph() {
    // On a one-thread pool (as a worker with one compute thread has) the batch of three must
    // give the same bits as the default pool gives each frame alone.
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let device = Device::Cpu;
    let cpu = LaneNet::random_with(3, &device, Graph::Cpu).unwrap();
    let candle = LaneNet::random_with(3, &device, Graph::Candle).unwrap();
    let frames: Vec<Vec<u8>> = (0..3u32)
        .map(|f| {
            (0..INPUT_WIDTH * INPUT_HEIGHT * 3)
                .map(|i| ((i as u32 * (7 + f) + f * 31) % 251) as u8)
                .collect()
        })
        .collect();
    let views: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    // Both graphs are held to TF at 1e-4 above; here, on random weights and frames far from
    // the fixture's (outputs larger and more chaotic than a trained net's), only that they
    // compute the same network: a structural slip differs by the outputs' own scale.
    let relative = |a: &Tensor, b: &Tensor| {
        let scale = b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(scale > 0.0);
        max_diff(a, b) / scale
    };
    let batched = one_thread.install(|| cpu.forward_resized_bgr(&views).unwrap());
    let reference = candle.forward_resized_bgr(&views).unwrap();
    let logits = relative(&batched.binary_logits, &reference.binary_logits);
    let embedding = relative(&batched.embedding, &reference.embedding);
    println!("cpu vs candle graph, relative: logits {logits:e}, embedding {embedding:e}");
    assert!(logits <= 1e-3 && embedding <= 1e-3);
    for (i, frame) in views.iter().enumerate() {
        let alone = cpu.forward_resized_bgr(&[frame]).unwrap();
        let row = |t: &Tensor| t.narrow(0, i, 1).unwrap();
        // A frame's work is split into the same tasks whatever the batch and the thread
        // count, so its outputs are the same bits.
        assert_eq!(
            max_diff(&alone.binary_logits, &row(&batched.binary_logits)),
            0.0
        );
        assert_eq!(max_diff(&alone.embedding, &row(&batched.embedding)), 0.0);
    }
}
