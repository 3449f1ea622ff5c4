//! The `oflow` binary end to end: collect a dataset, inspect it, render, evaluate the expert,
//! and refuse bad input with a one-line error and a non-zero exit.

use std::process::{Command, Output};

use oflow_tests::oflow_bin;
use serde_json::Value;

fn oflow(args: &[&str]) -> Output {
    Command::new(oflow_bin())
        .args(args)
        .output()
        .expect("run oflow")
}

fn ok_json(args: &[&str]) -> Value {
    let out = oflow(args);
    assert!(
        out.status.success(),
        "oflow {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "oflow {args:?} printed non-JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn err_line(args: &[&str]) -> String {
    let out = oflow(args);
    assert!(!out.status.success(), "oflow {args:?} should fail");
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
    assert!(
        !stderr.contains("panicked"),
        "oflow {args:?} panicked: {stderr}"
    );
    assert_eq!(
        stderr.lines().count(),
        1,
        "one-line error expected: {stderr}"
    );
    stderr
}

#[test]
fn collect_inspect_render_and_eval() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let data_s = data.to_str().unwrap();
    let summary = ok_json(&[
        "sim",
        "collect",
        "--task",
        "reach,conveyor-pick",
        "--episodes",
        "3",
        "--seed",
        "5",
        "--out",
        data_s,
        "--json",
    ]);
    assert_eq!(summary["episodes"], 6);

    let sheet = dir.path().join("sheet.png");
    let report = ok_json(&[
        "dataset",
        "inspect",
        data_s,
        "--json",
        "--validate",
        "--contact-sheet",
        sheet.to_str().unwrap(),
    ]);
    assert_eq!(report["episodes"], 6);
    assert_eq!(report["frames"], summary["frames"]);
    assert_eq!(report["codebase_version"], "v2.1");
    assert!(report["tasks"].as_u64().unwrap() >= 2);
    assert_eq!(
        report["features"]["observation.images.top"]["shape"],
        serde_json::json!([112, 112, 3])
    );
    assert_eq!(
        report["features"]["observation.state"]["shape"],
        serde_json::json!([6])
    );
    assert_eq!(
        report["stats"]["action"]["min"].as_array().unwrap().len(),
        3
    );
    assert_eq!(report["images_validated"], report["frames"]);
    assert!(std::fs::read(&sheet).unwrap().starts_with(b"\x89PNG"));

    // Existing output is refused without --overwrite and left intact.
    let err = err_line(&[
        "sim",
        "collect",
        "--task",
        "reach",
        "--episodes",
        "1",
        "--out",
        data_s,
    ]);
    assert!(
        err.contains("already exists") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(
        ok_json(&["dataset", "inspect", data_s, "--json"])["episodes"],
        6
    );
    ok_json(&[
        "sim",
        "collect",
        "--task",
        "push",
        "--episodes",
        "1",
        "--out",
        data_s,
        "--overwrite",
        "--json",
    ]);
    assert_eq!(
        ok_json(&["dataset", "inspect", data_s, "--json"])["episodes"],
        1
    );

    let gif = dir.path().join("ep.gif");
    let out = oflow(&[
        "sim",
        "render",
        "--task",
        "handover",
        "--seed",
        "2",
        "--out",
        gif.to_str().unwrap(),
        "--perturbation",
        "light",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));

    let eval = ok_json(&[
        "sim",
        "eval-expert",
        "--task",
        "pick-place",
        "--episodes",
        "10",
        "--perturbation",
        "camera",
        "--json",
    ]);
    let task = &eval["tasks"]["pick-place"];
    assert_eq!(task["episodes"], 10);
    let (lo, hi) = (
        task["ci95"][0].as_f64().unwrap(),
        task["ci95"][1].as_f64().unwrap(),
    );
    let success = task["success"].as_f64().unwrap();
    assert!(lo <= success && success <= hi && success >= 0.9, "{eval}");

    let tasks = oflow(&["sim", "tasks"]);
    let listing = String::from_utf8(tasks.stdout).unwrap();
    assert_eq!(listing.lines().count(), 5);
    assert!(listing.lines().next().unwrap().starts_with("reach "));
}

#[test]
fn bad_input_gets_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x").to_str().unwrap().to_string();
    let err = err_line(&[
        "sim",
        "collect",
        "--task",
        "stack",
        "--episodes",
        "1",
        "--out",
        &out,
    ]);
    assert!(err.contains("unknown task 'stack'"), "{err}");
    let err = err_line(&[
        "sim",
        "render",
        "--task",
        "reach",
        "--out",
        &out,
        "--perturbation",
        "fog",
    ]);
    assert!(err.contains("unknown perturbation 'fog'"), "{err}");
    let err = err_line(&["dataset", "inspect", dir.path().to_str().unwrap()]);
    assert!(err.contains("meta/info.json"), "{err}");

    let fixtures =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot/corrupt");
    let err = err_line(&[
        "dataset",
        "inspect",
        fixtures.join("truncated-v2.1").to_str().unwrap(),
    ]);
    assert!(
        err.contains("episode_000001.parquet") && err.contains("episode 1"),
        "{err}"
    );
    let err = err_line(&[
        "dataset",
        "inspect",
        "--validate",
        fixtures.join("bad-png-v2.1").to_str().unwrap(),
    ]);
    assert!(
        err.contains("observation.images.top") && err.contains("frame 2"),
        "{err}"
    );
    assert!(
        !std::path::Path::new(&out).exists(),
        "failed commands leave no output"
    );

    // A metadata value of the wrong type or range names its field, the value and what was
    // expected (not just "invalid JSON").
    let good = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot/v2.1");
    for (file, from, to, needles) in [
        (
            "info.json",
            "\"total_frames\": ",
            "\"total_frames\": -3, \"was\": ",
            &[
                "info.json",
                "field `total_frames`",
                "integer `-3`",
                "expected usize",
            ][..],
        ),
        (
            "episodes.jsonl",
            "\"length\": 7",
            "\"length\": \"seven\"",
            &[
                "episodes.jsonl on line 2",
                "field `length`",
                "string \"seven\"",
            ][..],
        ),
    ] {
        let root = dir.path().join(format!("bad-{file}"));
        oflow_tests::copy_tree(&good, &root);
        let path = root.join("meta").join(file);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(from), "{file} has no {from}");
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
        let err = err_line(&["dataset", "inspect", root.to_str().unwrap()]);
        assert!(needles.iter().all(|n| err.contains(n)), "{file}: {err}");
    }
}

#[test]
fn device_check_runs_on_cpu_and_names_missing_backends() {
    let report = ok_json(&[
        "device", "check", "--device", "flex", "--size", "64", "--json",
    ]);
    assert_eq!(report["device"], "flex");
    assert!(report["gflops"].as_f64().unwrap() > 0.0);
    let err = err_line(&["device", "check", "--device", "cuda:0"]);
    assert!(err.contains("--features cuda"), "{err}");
    let err = err_line(&["device", "check", "--device", "tpu"]);
    assert!(err.contains("unknown device 'tpu'"), "{err}");
}

#[test]
fn encoder_features_match_transformers_end_to_end() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/dinov2");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("features.safetensors");
    let run = oflow(&[
        "encoder",
        "features",
        "--weights",
        fixtures.join("registers-tiny").to_str().unwrap(),
        "--pixels",
        fixtures.join("inputs.safetensors").to_str().unwrap(),
        "--pixels-key",
        "pixel_values_84x70",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let got = std::fs::read(&out).unwrap();
    let got = safetensors::SafeTensors::deserialize(&got).unwrap();
    let want = std::fs::read(fixtures.join("registers-tiny/io.safetensors")).unwrap();
    let want = safetensors::SafeTensors::deserialize(&want).unwrap();
    let floats = |v: safetensors::tensor::TensorView<'_>| -> (Vec<usize>, Vec<f32>) {
        let data = v
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (v.shape().to_vec(), data)
    };
    let (shape, hidden) = floats(got.tensor("last_hidden_state").unwrap());
    let (want_shape, reference) = floats(want.tensor("last_hidden_state_84x70").unwrap());
    assert_eq!(shape, want_shape);
    let err = hidden
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(err <= 1e-4, "max abs error {err}");
    let (patch_shape, _) = floats(got.tensor("patch_tokens").unwrap());
    assert_eq!(patch_shape, vec![2, 30, 32]);

    let err = err_line(&[
        "encoder",
        "features",
        "--weights",
        dir.path().to_str().unwrap(),
        "--pixels",
        "x",
        "--out",
        "y",
    ]);
    assert!(err.contains("config.json"), "{err}");
}

#[test]
fn encode_dataset_with_both_encoders_and_inspect_the_caches() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let data = data.to_str().unwrap();
    ok_json(&[
        "sim",
        "collect",
        "--task",
        "conveyor-pick",
        "--episodes",
        "1",
        "--out",
        data,
        "--json",
    ]);
    for (config, dim, kind) in [
        ("pixel-patch.toml", 64, "pixel-patch"),
        ("dinov2-tiny-fixture.toml", 32, "dinov2"),
    ] {
        let encoder = root.join("configs/encoders").join(config);
        let cache = dir.path().join(format!("cache-{kind}"));
        let args = [
            "encode-dataset",
            "--dataset",
            data,
            "--encoder",
            encoder.to_str().unwrap(),
            "--out",
            cache.to_str().unwrap(),
        ];
        let run = oflow(&args);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let manifest = ok_json(&["cache", "inspect", cache.to_str().unwrap(), "--json"]);
        assert_eq!(manifest["grid"], serde_json::json!([8, 8]), "{config}");
        assert_eq!(manifest["dim"], dim);
        assert_eq!(manifest["encoder"]["kind"], kind);
        assert_eq!(manifest["dtype"], "f16");
        assert!(manifest.get("channel_mean").is_none());
        // An existing cache is never replaced silently.
        let err = err_line(&args);
        assert!(
            err.contains("already exists") && err.contains("--overwrite"),
            "{err}"
        );
    }
    let err = err_line(&[
        "encode-dataset",
        "--dataset",
        data,
        "--encoder",
        root.join("configs/encoders/dinov2-base.toml")
            .to_str()
            .unwrap(),
        "--out",
        dir.path().join("c").to_str().unwrap(),
    ]);
    assert!(
        err.contains("dinov2-with-registers-base") && err.contains("does not exist"),
        "{err}"
    );
}

/// `sim collect --video` writes LeRobot v3.0 with AV1, and every reader of datasets takes it as
/// it takes PNG frames: inspect --validate, dataset frame, encode-dataset.
#[test]
fn video_datasets_collect_inspect_and_encode_like_png_ones() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = tempfile::tempdir().unwrap();
    let (png, video) = (dir.path().join("png"), dir.path().join("video"));
    for (out, extra) in [(&png, None), (&video, Some("--video"))] {
        let mut args = vec!["sim", "collect", "--task", "push", "--episodes", "2"];
        args.extend(["--out", out.to_str().unwrap(), "--json"]);
        args.extend(extra);
        ok_json(&args);
    }
    let report = ok_json(&[
        "dataset",
        "inspect",
        video.to_str().unwrap(),
        "--validate",
        "--json",
    ]);
    assert_eq!(report["codebase_version"], "v3.0");
    assert_eq!(
        report["features"]["observation.images.top"]["dtype"],
        "video"
    );
    assert_eq!(report["images_validated"], report["frames"]);
    // The decoded frame is the rendering, up to the codec and 4:2:0 chroma.
    let mut frames = Vec::new();
    for data in [&png, &video] {
        let out = dir.path().join(format!(
            "{}.png",
            data.file_name().unwrap().to_str().unwrap()
        ));
        let run = oflow(&[
            "dataset",
            "frame",
            data.to_str().unwrap(),
            "--episode",
            "1",
            "--frame",
            "3",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        frames.push(oflow_data::decode_png(&std::fs::read(&out).unwrap()).unwrap());
    }
    let mse = frames[0]
        .rgb
        .iter()
        .zip(&frames[1].rgb)
        .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
        .sum::<f64>()
        / frames[0].rgb.len() as f64;
    let psnr = 10.0 * (255.0f64.powi(2) / mse.max(1e-9)).log10();
    assert!(psnr > 30.0, "PSNR {psnr:.1} dB");
    let err = err_line(&[
        "dataset",
        "frame",
        video.to_str().unwrap(),
        "--episode",
        "1",
        "--frame",
        "999",
        "--out",
        dir.path().join("x.png").to_str().unwrap(),
    ]);
    assert!(err.contains("asked for frame 999"), "{err}");
    let encoder = root.join("configs/encoders/pixel-patch.toml");
    let cache = dir.path().join("cache");
    let run = oflow(&[
        "encode-dataset",
        "--dataset",
        video.to_str().unwrap(),
        "--encoder",
        encoder.to_str().unwrap(),
        "--out",
        cache.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let manifest = ok_json(&["cache", "inspect", cache.to_str().unwrap(), "--json"]);
    assert_eq!(manifest["grid"], serde_json::json!([8, 8]));
}

/// Run a figure command twice (`--out` a.png, then b.png): both runs must succeed, print
/// `expect` on stderr and write the same bytes. Returns the decoded figure.
fn figure_twice(dir: &std::path::Path, args: &[&str], expect: &str) -> oflow_data::RgbImage {
    let mut figures = Vec::new();
    for name in ["a.png", "b.png"] {
        let out = dir.join(name);
        let mut full = args.to_vec();
        full.extend(["--out", out.to_str().unwrap()]);
        let run = oflow(&full);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(run.status.success(), "{stderr}");
        assert!(stderr.contains(expect), "{stderr}");
        figures.push(std::fs::read(&out).unwrap());
    }
    assert_eq!(
        figures[0], figures[1],
        "same inputs must give the same figure"
    );
    oflow_data::decode_png(&figures[0]).unwrap()
}

/// One rendered simulator frame of `task` as `dir/frame.png`.
fn render_frame(dir: &std::path::Path, task: &str) -> std::path::PathBuf {
    let frame = dir.join("frame.png");
    let run = oflow(&[
        "sim",
        "render",
        "--task",
        task,
        "--frames",
        "1",
        "--out",
        frame.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    frame
}

#[test]
fn encoder_pca_maps_are_deterministic_figures() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = tempfile::tempdir().unwrap();
    let frame = render_frame(dir.path(), "pick-place");
    let encoder = root.join("configs/encoders/dinov2-tiny-fixture.toml");
    let frame_s = frame.to_str().unwrap();
    let image = figure_twice(
        dir.path(),
        &[
            "encoder",
            "pca",
            "--encoder",
            encoder.to_str().unwrap(),
            "--image",
            frame_s,
            frame_s,
        ],
        "explained variance",
    );
    // Two rows of [112 px view | 8x8 map upscaled to 112 px] with 4 px gaps.
    assert_eq!(
        (image.width, image.height),
        (4 + 112 + 4 + 112 + 4, 4 + 112 + 4 + 112 + 4)
    );
    let err = err_line(&[
        "encoder",
        "pca",
        "--weights",
        "/no/such/dir",
        "--image",
        "x.png",
        "--out",
        "y.png",
    ]);
    assert!(
        err.contains("/no/such/dir") && err.contains("does not exist"),
        "{err}"
    );
}

const TINY_STAGE1: &str = r#"
[data]
sim = { tasks = ["conveyor-pick"], episodes = 3, seed = 0, image_size = 56 }

[encoder]
kind = "pixel-patch"
patch = 14
dim = 16

[model]
latent_dim = 16
grid = [4, 4]
hidden = 32
layers = 1
heads = 2
rope_axes = [4, 6, 6]
freq_dim = 32

[objective]
clean_history = 1

[rollout]
frames = 2
steps = 2

[train]
steps = 4
batch_size = 2
tube_frames = 3
stride = 4
lr = 1e-3
checkpoint_every = 2
ema_decay = 0.9
"#;

#[test]
fn train_foresight_then_evaluate_against_baselines() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY_STAGE1).unwrap();
    let run_dir = dir.path().join("run");
    let args = [
        "train-foresight",
        "--config",
        config.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ];
    let out = oflow(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for file in [
        "foresight.safetensors",
        "optimizer.bin",
        "config.toml",
        "metrics.jsonl",
        "loss.png",
        "latents/manifest.json",
        "data/meta/info.json",
    ] {
        assert!(run_dir.join(file).exists(), "{file} missing");
    }
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 4);
    // The resolved config is a loadable config.
    let resolved = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(
        resolved.contains("[model]") && resolved.contains("pixel-patch"),
        "{resolved}"
    );

    // A finished run is not overwritten; --resume of a finished run is a no-op that succeeds.
    let err = err_line(&args);
    assert!(err.contains("--resume"), "{err}");
    let mut resume = args.to_vec();
    resume.push("--resume");
    let out = oflow(&resume);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let checkpoint = run_dir.join("foresight.safetensors");
    let report = ok_json(&[
        "foresight",
        "eval",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--dataset",
        run_dir.join("data").to_str().unwrap(),
        "--json",
    ]);
    for key in ["model_mse", "copy_last_mse", "linear_mse", "model_cos"] {
        let values = report[key]
            .as_array()
            .unwrap_or_else(|| panic!("{key}: {report}"));
        assert_eq!(values.len(), 2, "{key}");
        assert!(values.iter().all(|v| v.as_f64().unwrap().is_finite()));
    }
    assert!(report["starts"].as_u64().unwrap() > 0);
    assert_eq!(report["weights"], "ema 0.9");
    assert!(run_dir.join("foresight_train.safetensors").exists());
    // The paper's T ablation: --steps overrides the checkpoint's Euler steps.
    let (ckpt, data) = (checkpoint.to_str().unwrap(), run_dir.join("data"));
    let data = data.to_str().unwrap();
    let on_run = |command: &'static str, extra: &[&'static str]| {
        let mut args = vec![
            "foresight",
            command,
            "--checkpoint",
            ckpt,
            "--dataset",
            data,
        ];
        args.extend_from_slice(extra);
        args
    };
    let one_step = ok_json(&on_run("eval", &["--steps", "1", "--json"]));
    assert_eq!(one_step["rollout"]["steps"], 1);
    assert_eq!(one_step["copy_last_mse"], report["copy_last_mse"]);
    let err = err_line(&on_run("eval", &["--steps", "0"]));
    assert!(err.contains("--steps 0"), "{err}");

    // The figure: 3 rows (frames, PCA of truth, PCA of prediction) of M + 1 = 3 panels.
    let figure = dir.path().join("viz.png");
    let figure_s = figure.to_str().unwrap().to_string();
    let mut viz = on_run("viz", &[]);
    viz.extend(["--out", figure_s.as_str()]);
    let out = oflow(&viz);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let image = oflow_data::decode_png(&std::fs::read(&figure).unwrap()).unwrap();
    assert_eq!(
        (image.width, image.height),
        (4 + 3 * (56 + 4), 4 + 3 * (56 + 4))
    );
    let mut late = on_run("viz", &["--start", "1000"]);
    late.extend(["--out", figure_s.as_str()]);
    let err = err_line(&late);
    assert!(err.contains("--start"), "{err}");

    // Bad checkpoints and configs fail with one line naming the file.
    let bytes = std::fs::read(&checkpoint).unwrap();
    let truncated = dir.path().join("cut.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let err = err_line(&[
        "foresight",
        "eval",
        "--checkpoint",
        truncated.to_str().unwrap(),
        "--dataset",
        "x",
    ]);
    assert!(err.contains("cut.safetensors"), "{err}");
    // Reusing RUN/data collected with other simulator settings is refused.
    let other = dir.path().join("other.toml");
    std::fs::write(&other, TINY_STAGE1.replace("episodes = 3", "episodes = 4")).unwrap();
    let err = err_line(&[
        "train-foresight",
        "--config",
        other.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--resume",
    ]);
    assert!(
        err.contains("3 episodes") && err.contains("4 episodes"),
        "{err}"
    );
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        TINY_STAGE1.replace("layers = 1", "layers = 1\nlayerz = 2"),
    )
    .unwrap();
    let err = err_line(&[
        "train-foresight",
        "--config",
        bad.to_str().unwrap(),
        "--run-dir",
        dir.path().join("r2").to_str().unwrap(),
    ]);
    assert!(err.contains("bad.toml") && err.contains("layerz"), "{err}");
}

#[test]
fn factorize_writes_every_level_and_refuses_bad_features() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let input = root.join("tests/fixtures/kmeans/blobs.safetensors");
    let input_s = input.to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("clusters.safetensors");
    let args = [
        "factorize",
        "--features",
        input_s,
        "--k",
        "1,2,4,8",
        "--iters",
        "8",
        "--out",
    ];
    let run = oflow(&[&args[..], &[out.to_str().unwrap()]].concat());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(stderr.contains("ms/frame"), "{stderr}");
    let bytes = std::fs::read(&out).unwrap();
    // The same command again writes the same bytes (metadata included).
    let again = dir.path().join("again.safetensors");
    let run = oflow(&[&args[..], &[again.to_str().unwrap()]].concat());
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        std::fs::read(&again).unwrap() == bytes,
        "two runs wrote different bytes"
    );
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for k in [1usize, 2, 4, 8] {
        assert_eq!(
            file.tensor(&format!("centroids_k{k}")).unwrap().shape(),
            [16, k, 32]
        );
        assert_eq!(
            file.tensor(&format!("assignments_k{k}")).unwrap().shape(),
            [16, 256]
        );
        assert_eq!(file.tensor(&format!("inertia_k{k}")).unwrap().shape(), [16]);
        assert_eq!(
            file.tensor(&format!("sizes_k{k}")).unwrap().shape(),
            [16, k]
        );
    }
    // Every label indexes a centroid of its level.
    let labels = file.tensor("assignments_k8").unwrap();
    assert!(labels.data().chunks_exact(8).all(|b| {
        let v = i64::from_le_bytes(b.try_into().unwrap());
        (0..8).contains(&v)
    }));

    // Bad input: a missing tensor (listing what is there), a wrong rank, K above L, and the
    // output path pointing at the input, which is refused before anything is written.
    let bad = dir.path().join("bad.safetensors");
    let bad_s = bad.to_str().unwrap();
    let err = err_line(&[
        "factorize",
        "--features",
        input_s,
        "--key",
        "latents",
        "--out",
        bad_s,
    ]);
    assert!(
        err.contains("no tensor 'latents'") && err.contains("features"),
        "{err}"
    );
    let err = err_line(&[
        "factorize",
        "--features",
        input_s,
        "--key",
        "sklearn_total_inertia",
        "--out",
        bad_s,
    ]);
    assert!(err.contains("expected [B, L, d]"), "{err}");
    let err = err_line(&[
        "factorize",
        "--features",
        input_s,
        "--k",
        "300",
        "--out",
        bad_s,
    ]);
    assert!(err.contains("K = 300"), "{err}");
    assert!(!bad.exists(), "a refused run wrote its output");
    let err = err_line(&[
        "factorize",
        "--features",
        input_s,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(err.contains("pass --overwrite"), "{err}");
    let run = oflow(&[
        "factorize",
        "--features",
        input_s,
        "--k",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--overwrite",
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let bytes = std::fs::read(&out).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert!(file.tensor("centroids_k2").is_ok() && file.tensor("centroids_k8").is_err());
    let before = std::fs::read(&input).unwrap();
    let err = err_line(&["factorize", "--features", input_s, "--out", input_s]);
    assert!(err.contains("is the input file"), "{err}");
    assert_eq!(std::fs::read(&input).unwrap(), before);
}

#[test]
fn factorize_viz_draws_one_panel_per_k() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = tempfile::tempdir().unwrap();
    let frame = render_frame(dir.path(), "conveyor-pick");
    let encoder = root.join("configs/encoders/pixel-patch.toml");
    let image = figure_twice(
        dir.path(),
        &[
            "factorize",
            "viz",
            "--image",
            frame.to_str().unwrap(),
            "--encoder",
            encoder.to_str().unwrap(),
            "--k",
            "2,4,6,8,12",
        ],
        "K=12: sizes",
    );
    // Six panels (input + five K) of the 112 px view drawn at 224 px under a 14 px caption.
    assert_eq!(
        (image.width, image.height),
        (4 + 6 * (224 + 4), 4 + 224 + 14 + 4)
    );
}

/// `oflow factorize masks`: one entry per task, each frame's best cluster never above the patch
/// grid's ceiling (a cluster is a union of patches), the object's size as rendered, and bad
/// settings refused by name.
#[test]
fn factorize_masks_scores_clusters_under_the_patch_ceiling() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let encoder = root.join("configs/encoders/pixel-patch.toml");
    let encoder_s = encoder.to_str().unwrap();
    let report = ok_json(&[
        "factorize",
        "masks",
        "--encoder",
        encoder_s,
        "--task",
        "reach,handover",
        "--episodes",
        "2",
        "--every",
        "2",
        "--k",
        "2,8",
        "--json",
    ]);
    let tasks = report["tasks"].as_array().unwrap();
    assert_eq!(tasks.len(), 2);
    for (t, name) in tasks.iter().zip(["reach", "handover"]) {
        assert_eq!(t["task"], name);
        assert!(t["frames"].as_u64().unwrap() > 4, "{t}");
        let (iou, ceiling) = (
            t["mean_iou"].as_f64().unwrap(),
            t["mean_patch_ceiling"].as_f64().unwrap(),
        );
        assert!(iou > 0.0 && iou <= ceiling + 1e-12 && ceiling < 1.0, "{t}");
        assert!(
            t["covered"].as_f64().unwrap() <= t["ceiling_covered"].as_f64().unwrap(),
            "{t}"
        );
        for k in ["2", "8"] {
            assert!(
                t["mean_iou_per_k"][k].as_f64().unwrap() <= iou + 1e-12,
                "{t}"
            );
        }
        // A 0.03 m marker or ball at 112 px: about 35 pixels (fewer while the gripper hides it).
        let px = t["mean_object_pixels"].as_f64().unwrap();
        assert!((15.0..45.0).contains(&px), "{t}");
    }
    let refused = |flag: &str, value: &str| {
        err_line(&[
            "factorize",
            "masks",
            "--encoder",
            encoder_s,
            "--task",
            "reach",
            flag,
            value,
        ])
    };
    let err = refused("--threshold", "1.5");
    assert!(err.contains("--threshold 1.5"), "{err}");
    let err = refused("--k", "0");
    assert!(err.contains("--k [0]"), "{err}");
}

/// `oflow probe` on what `oflow sim collect` and `encode-dataset` write: one entry per task with
/// the task's quantities (reach: gripper and goal, no object; handover: no goal; 10 episodes so
/// that the validation and test splits hold two goals each), and a dataset
/// without `observation.environment_state` refused by name.
#[test]
fn probe_reads_the_simulators_environment_state_and_refuses_data_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let cache = dir.path().join("cache");
    let (data_s, cache_s) = (data.to_str().unwrap(), cache.to_str().unwrap());
    ok_json(&[
        "sim",
        "collect",
        "--task",
        "reach,handover",
        "--episodes",
        "10",
        "--seed",
        "40",
        "--out",
        data_s,
        "--json",
    ]);
    let out = oflow(&[
        "encode-dataset",
        "--dataset",
        data_s,
        "--encoder",
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs/encoders/pixel-patch.toml")
            .to_str()
            .unwrap(),
        "--out",
        cache_s,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = ok_json(&["probe", "--dataset", data_s, "--cache", cache_s, "--json"]);
    let tasks = report["tasks"].as_array().unwrap();
    let names = |t: &Value, key: &str| -> Vec<String> {
        t[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|q| {
                q.get("quantity")
                    .unwrap_or(&q[0])
                    .as_str()
                    .unwrap()
                    .to_string()
            })
            .collect()
    };
    assert_eq!(tasks[0]["task"], "reach");
    assert_eq!(names(&tasks[0], "quantities"), ["gripper", "goal"]);
    assert_eq!(names(&tasks[0], "skipped"), ["object"]);
    assert_eq!(tasks[1]["task"], "handover");
    assert_eq!(names(&tasks[1], "quantities"), ["gripper", "object"]);
    assert_eq!(names(&tasks[1], "skipped"), ["goal"]);
    for q in tasks
        .iter()
        .flat_map(|t| t["quantities"].as_array().unwrap())
    {
        assert!(q["test_r2"].as_f64().unwrap().is_finite(), "{q}");
    }

    // The LeRobot v2.1 fixture records no environment state.
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot/v2.1");
    let line = err_line(&[
        "probe",
        "--dataset",
        fixture.to_str().unwrap(),
        "--cache",
        cache_s,
    ]);
    assert!(line.contains("observation.environment_state"), "{line}");
}

/// `--inject-tasks` confines the injected noise to the tasks it names: the other tasks'
/// episodes are byte-identical to a clean collection of the same seeds, the named task's are
/// not, the dataset records which tasks were injected, and a task that is not collected is
/// refused by name.
#[test]
fn injection_applies_only_to_the_tasks_named() {
    let dir = tempfile::tempdir().unwrap();
    let collect = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "sim",
            "collect",
            "--task",
            "pick-place,handover",
            "--episodes",
            "2",
            "--seed",
            "3",
            "--size",
            "32",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        ok_json(&args);
        out
    };
    let clean = collect("clean", &[]);
    let injected = collect(
        "injected",
        &["--inject-grip-slip", "0.5", "--inject-tasks", "handover"],
    );
    // Episodes 0-1 are pick-place, 2-3 handover (tasks in the order given).
    let episode = |root: &std::path::Path, k: usize| {
        std::fs::read(root.join(format!("data/chunk-000/episode_{k:06}.parquet"))).unwrap()
    };
    for k in 0..2 {
        assert!(
            episode(&clean, k) == episode(&injected, k),
            "pick-place episode {k} changed"
        );
    }
    assert!(
        (2..4).any(|k| episode(&clean, k) != episode(&injected, k)),
        "the handover episodes got no injected slip"
    );
    let meta: Value =
        serde_json::from_slice(&std::fs::read(injected.join("meta/oflow_sim.json")).unwrap())
            .unwrap();
    assert_eq!(meta["injection"]["tasks"], serde_json::json!(["handover"]));
    let err = err_line(&[
        "sim",
        "collect",
        "--task",
        "handover",
        "--episodes",
        "1",
        "--inject-grip-slip",
        "0.5",
        "--inject-tasks",
        "reach",
        "--out",
        dir.path().join("refused").to_str().unwrap(),
    ]);
    assert!(
        err.contains("--inject-tasks names reach") && err.contains("--task handover"),
        "{err}"
    );
    assert!(!dir.path().join("refused").exists());
}

/// `oflow vl features` on a sharded GR00T N1.5-layout checkpoint (the tiny one of
/// `tests/fixtures/eagle/`) gives the reference backbone features; bad inputs are named.
#[test]
fn vl_features_of_a_groot_checkpoint_match_the_reference() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/eagle/tiny");
    let io = fixtures.join("io.safetensors");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("features.safetensors");
    let groot = fixtures.join("groot");
    let args = |inputs: &std::path::Path| -> Vec<String> {
        [
            "vl",
            "features",
            "--checkpoint",
            groot.to_str().unwrap(),
            "--eagle",
            fixtures.to_str().unwrap(),
            "--inputs",
            inputs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]
        .map(String::from)
        .to_vec()
    };
    let run = |a: &[String]| oflow(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let done = run(&args(&io));
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let read = |path: &std::path::Path, name: &str| -> (Vec<usize>, Vec<u8>) {
        let bytes = std::fs::read(path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let v = st.tensor(name).unwrap();
        (v.shape().to_vec(), v.data().to_vec())
    };
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let (shape, got) = read(&out, "backbone_features");
    let (want_shape, want) = read(&io, "backbone_features_bf16_weights");
    assert_eq!(shape, want_shape);
    let (_, mask) = read(&out, "backbone_attention_mask");
    assert_eq!(mask, read(&io, "attention_mask").1);
    let d = shape[2];
    let mask: Vec<i64> = mask
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let worst = f32s(&got)
        .iter()
        .zip(f32s(&want))
        .enumerate()
        .filter(|(i, _)| mask[i / d] == 1)
        .map(|(_, (a, b))| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-4, "{worst}");

    // Inputs without input_ids: the file and the tensor are named, and no output is written.
    let partial = dir.path().join("partial.safetensors");
    let bytes = std::fs::read(&io).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let views: Vec<_> = st
        .tensors()
        .into_iter()
        .filter(|(name, _)| name != "input_ids")
        .collect();
    safetensors::serialize_to_file(views, None, &partial).unwrap();
    std::fs::remove_file(&out).unwrap();
    let a = args(&partial);
    let e = err_line(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        e.contains("partial.safetensors") && e.contains("no tensor 'input_ids'"),
        "{e}"
    );
    assert!(!out.exists());
}

#[test]
fn vl_features_from_images_and_a_prompt_match_lerobots_pipeline() {
    let set =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/eagle-processor/tiny-28");
    let eagle = set.join("eagle");
    let expected = set.join("expected.safetensors");
    let read = |path: &std::path::Path, name: &str| -> (Vec<usize>, Vec<u8>) {
        let bytes = std::fs::read(path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let v = st.tensor(name).unwrap();
        (v.shape().to_vec(), v.data().to_vec())
    };
    let i64s = |b: &[u8]| -> Vec<i64> {
        b.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };

    // `vl tokenize --json`: LeRobot's ids for sample 0 (two images).
    let done = oflow(&[
        "vl",
        "tokenize",
        "--eagle",
        eagle.to_str().unwrap(),
        "--prompt",
        "pick up the red block",
        "--images",
        "2",
        "--json",
    ]);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let printed: serde_json::Value = serde_json::from_slice(&done.stdout).unwrap();
    let ids: Vec<i64> = printed["input_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert_eq!(ids, i64s(&read(&expected, "single_input_ids").1));
    assert!(
        printed["prompt"]
            .as_str()
            .unwrap()
            .contains("<image 2><img><IMG_CONTEXT>")
    );

    // `vl features --image … --prompt …` equals LeRobot's features for that sample.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("features.safetensors");
    let camera = |i: usize| set.join(format!("images/camera{i}.png"));
    let (c0, c1) = (camera(0), camera(1));
    let done = oflow(&[
        "vl",
        "features",
        "--checkpoint",
        set.join("groot").to_str().unwrap(),
        "--eagle",
        eagle.to_str().unwrap(),
        "--image",
        c0.to_str().unwrap(),
        c1.to_str().unwrap(),
        "--prompt",
        "pick up the red block",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let (shape, got) = read(&out, "backbone_features");
    let (want_shape, want) = read(&expected, "single_backbone_features");
    assert_eq!(shape, want_shape);
    let worst = f32s(&got)
        .iter()
        .zip(f32s(&want))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-4, "{worst}");

    // A prompt without its images is refused by clap, naming the missing argument.
    let refused = oflow(&[
        "vl",
        "features",
        "--checkpoint",
        set.join("groot").to_str().unwrap(),
        "--eagle",
        eagle.to_str().unwrap(),
        "--prompt",
        "pick",
        "--out",
        out.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && e.contains("--image"), "{e}");
}
