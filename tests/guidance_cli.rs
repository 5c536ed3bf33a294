//! `lkalert guidance` end to end on one real frame: files, sizes and the JSON summary.

use std::process::Command;

#[test]
fn guidance_cli_writes_images_and_summary() {
    let out = std::env::temp_dir().join(format!("lkalert-guidance-cli-{}", std::process::id()));
    let frame = "tests/fixtures/lanenet/openlka_frame_0004.png";
    let status = Command::new(env!("CARGO_BIN_EXE_lkalert"))
        .args([
            "guidance",
            "--frame",
            frame,
            "--weights",
            "tests/fixtures/lanenet/weights_f16.safetensors",
        ])
        .args(["--style", "openlka", "--jpeg", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    for (file, size) in [
        ("binary_openlka_frame_0004.png", (640, 480)),
        ("instance_openlka_frame_0004.jpg", (640, 480)),
    ] {
        let img = image::open(out.join(file)).unwrap();
        assert_eq!((img.width(), img.height()), size, "{file}");
    }
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("summary_openlka_frame_0004.json")).unwrap(),
    )
    .unwrap();
    let s = &summary["summary"];
    assert!(s["lane_pixels"].as_u64().unwrap() > 0);
    assert!(
        s["coverage_left"].as_f64().unwrap() > 0.0 && s["coverage_right"].as_f64().unwrap() > 0.0
    );

    let missing = Command::new(env!("CARGO_BIN_EXE_lkalert"))
        .args([
            "guidance",
            "--frame",
            "no/such/frame.jpg",
            "--style",
            "plain",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no/such/frame.jpg"));
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn device_flag_names_the_device_and_refuses_cuda_without_it() {
    if candle_core::utils::cuda_is_available() {
        return; // a CUDA build runs there instead
    }
    let out = Command::new(env!("CARGO_BIN_EXE_lkalert"))
        .args(["guidance", "--device", "cuda:0", "--frame"])
        .arg("tests/fixtures/lanenet/openlka_frame_0004.png")
        .arg("--out")
        .arg(std::env::temp_dir().join("lkalert-guidance-cuda"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("built without CUDA"), "{stderr}");
    let out = Command::new(env!("CARGO_BIN_EXE_lkalert"))
        .args(["serve", "--device", "tpu"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a device"));
}
