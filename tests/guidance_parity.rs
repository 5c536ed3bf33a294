//! LaneNet network parity with the public TensorFlow graph (fixtures from
//! `tools/lanenet/make_parity_fixtures.py`: random weights incl. EMA shadows and BN statistics,
//! TuSimple and OpenLKA frames).

use candle_core::{DType, Device, Tensor};
use lkalert::guidance::{network::binary_argmax, LaneNet, INPUT_HEIGHT, INPUT_WIDTH};

const FIXTURES: &str = "tests/fixtures/lanenet";

fn load(name: &str) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(format!("{FIXTURES}/{name}"), &Device::Cpu).unwrap()
}

#[test]
fn network_matches_tensorflow() {
    let lanenet = LaneNet::load(
        format!("{FIXTURES}/weights_f16.safetensors").as_ref(),
        &Device::Cpu,
    )
    .unwrap();
    let tf = load("parity_tf.safetensors");
    let frames = tf["input_bgr"].dim(0).unwrap();
    let inputs: Vec<Vec<u8>> = (0..frames)
        .map(|i| {
            tf["input_bgr"]
                .get(i)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<u8>()
                .unwrap()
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
    let max_diff = |a: &Tensor, b: &Tensor| {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let logits_diff = max_diff(&nhwc(&out.binary_logits), &tf["binary_logits_rows"]);
    let embedding_diff = max_diff(&nhwc(&out.embedding), &tf["embedding_rows"]);
    println!("max |logits - tf| = {logits_diff:e}, max |embedding - tf| = {embedding_diff:e}");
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
