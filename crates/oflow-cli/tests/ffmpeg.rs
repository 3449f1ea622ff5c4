//! The `oflow` binary built with `--features ffmpeg` on an H.264 dataset (High 4:4:4 with
//! B-frames): `dataset inspect --validate` decodes every frame and `dataset frame` writes one
//! that matches FFmpeg's decode. Run by `cargo xtask test` as
//! `cargo test -p oflow-cli --features ffmpeg --test ffmpeg`; without the feature this file
//! is empty (the default build's refusal is tested in `oflow-data`).
#![cfg(feature = "ffmpeg")]

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot")
}

fn oflow(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_oflow"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "oflow {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn an_h264_dataset_validates_and_gives_ffmpegs_frames() {
    let dataset = fixtures().join("video-h264-v2.1");
    let dataset = dataset.to_str().unwrap();
    let report: Value = serde_json::from_str(&oflow(&[
        "dataset",
        "inspect",
        dataset,
        "--validate",
        "--json",
    ]))
    .unwrap();
    assert_eq!(report["images_validated"], report["frames"]);

    let want: Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("video-expected-ffmpeg.json")).unwrap(),
    )
    .unwrap();
    let file = want["files"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["video"].as_str().unwrap().ends_with("episode_000001.mp4"))
        .unwrap();
    let rgb = std::fs::read(fixtures().join(file["rgb"].as_str().unwrap())).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("frame.png");
    let frame = 3;
    oflow(&[
        "dataset",
        "frame",
        dataset,
        "--episode",
        "1",
        "--frame",
        &frame.to_string(),
        "--out",
        png.to_str().unwrap(),
    ]);
    let image = oflow_data::decode_png(&std::fs::read(&png).unwrap()).unwrap();
    let size = image.rgb.len();
    let worst = image
        .rgb
        .iter()
        .zip(&rgb[frame * size..(frame + 1) * size])
        .map(|(a, b)| a.abs_diff(*b))
        .max();
    assert!(worst <= Some(3), "{worst:?}");
}
