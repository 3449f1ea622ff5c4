//! Stage I end to end on a tiny cache: training lowers the loss, an interrupted and resumed
//! run reproduces the uninterrupted loss curve, and bad situations stop with clear errors.

use std::path::Path;

use burn::tensor::Device;
use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset};
use oflow_encoder::{EncoderSpec, ImageEncoder, PixelPatchConfig};
use oflow_foresight::ForesightConfig;
use oflow_latents::{EncodeOptions, LatentCache, LatentDtype, encode_dataset};
use oflow_trainer::stage1::{ForesightTrainConfig, RunOptions, StepReport, TrainSettings};
use oflow_trainer::{TrainError, train_foresight};

/// Episodes of a square moving right at a constant speed: predictable dynamics.
fn cache(dir: &Path, length: usize) -> LatentCache {
    let spec = DatasetSpec {
        fps: 10,
        robot_type: "test".into(),
        cameras: vec![CameraSpec {
            name: "top".into(),
            height: 28,
            width: 28,
        }],
        state_names: vec!["x".into()],
        action_names: vec!["dx".into()],
        environment_state_names: vec![],
    };
    let data = dir.join("data");
    let mut writer = DatasetWriter::create(&data, spec, false).unwrap();
    for e in 0..3 {
        let frames: Vec<FrameRecord> = (0..length)
            .map(|f| {
                let mut rgb = vec![20u8; 28 * 28 * 3];
                let x0 = (f + 2 * e) % 20;
                for y in 8..16 {
                    for x in x0..x0 + 8 {
                        rgb[(y * 28 + x) * 3] = 240;
                    }
                }
                FrameRecord {
                    images: vec![rgb],
                    state: vec![f as f32],
                    action: vec![1.0],
                    environment_state: vec![],
                }
            })
            .collect();
        writer.add_episode("push", &frames).unwrap();
    }
    writer.finish().unwrap();
    let device = Device::flex();
    let encoder = ImageEncoder::from_spec(
        &EncoderSpec::PixelPatch(PixelPatchConfig {
            patch: 14,
            dim: 8,
            seed: 0,
            position_dim: 0,
            position_scale: 1.0,
            cells: 0,
        }),
        &device,
    )
    .unwrap();
    let out = dir.join("latents");
    let options = EncodeOptions {
        dtype: LatentDtype::F32,
        ..Default::default()
    };
    let dataset = LeRobotDataset::open(&data).unwrap();
    encode_dataset(&dataset, &encoder, &device, &out, &options, |_| {}).unwrap();
    LatentCache::open(&out).unwrap()
}

fn config(steps: u64) -> ForesightTrainConfig {
    ForesightTrainConfig {
        model: ForesightConfig {
            latent_dim: 8,
            grid: [2, 2],
            hidden: 32,
            layers: 2,
            heads: 2,
            mlp_ratio: 2.0,
            rope_axes: [4, 6, 6],
            rope_theta: 10000.0,
            freq_dim: 32,
            eps: 1e-6,
        },
        objective: Default::default(),
        rollout: Default::default(),
        train: TrainSettings {
            steps,
            batch_size: 4,
            tube_frames: 3,
            stride: 2,
            lr: 1e-3,
            weight_decay: 0.0,
            betas: [0.9, 0.999],
            eps: 1e-8,
            warmup_steps: 2,
            decay: Default::default(),
            min_lr_ratio: 0.1,
            grad_clip: Some(1.0),
            accumulation: 2,
            seed: 3,
            checkpoint_every: 4,
            ema_decay: None,
        },
    }
}

fn run(
    config: &ForesightTrainConfig,
    cache: &LatentCache,
    dir: &Path,
    options: RunOptions,
) -> Result<Vec<StepReport>, TrainError> {
    let mut reports = Vec::new();
    train_foresight(
        config,
        serde_json::json!({ "data": { "cache": "test" } }),
        cache,
        dir,
        &Device::flex(),
        &options,
        |r| reports.push(r.clone()),
    )?;
    Ok(reports)
}

#[test]
fn resumed_run_reproduces_the_uninterrupted_loss_curve() {
    resume_reproduces(None);
}

#[test]
fn ema_runs_save_the_average_and_resume_exactly() {
    let tmp = resume_reproduces(Some(0.5));
    let read = |dir: &str, file: &str| {
        let path = tmp.path().join(dir).join(file);
        let meta = oflow_foresight::checkpoint::read_metadata(&path).unwrap();
        let (model, _) = oflow_foresight::checkpoint::load(&path, &Device::flex()).unwrap();
        let w: Vec<f32> = model.blocks[0]
            .attn
            .qkv
            .weight
            .val()
            .into_data()
            .try_to_vec()
            .unwrap();
        (meta, w)
    };
    let (meta, averaged) = read("split", "foresight.safetensors");
    assert_eq!(meta["oflow.weights"], "ema 0.5");
    let (raw_meta, raw) = read("split", "foresight_train.safetensors");
    assert_eq!(raw_meta["oflow.weights"], "raw");
    assert_ne!(
        averaged, raw,
        "the average must differ from the last weights"
    );
    // The resumed average equals the uninterrupted one.
    let (_, whole) = read("whole", "foresight.safetensors");
    let diff = whole
        .iter()
        .zip(&averaged)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(diff <= 1e-6, "EMA after resume differs by {diff}");
    // A corrupted raw-weights file is refused on resume.
    let mut c = config(12);
    c.train.ema_decay = Some(0.5);
    std::fs::write(
        tmp.path().join("split/foresight_train.safetensors"),
        b"junk",
    )
    .unwrap();
    let cache = LatentCache::open(&tmp.path().join("latents")).unwrap();
    let err = run(
        &c,
        &cache,
        &tmp.path().join("split"),
        RunOptions {
            resume: true,
            stop_after: None,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("foresight_train.safetensors"), "{err}");
}

/// Train 12 steps straight and 8 + 4 with a resume; the loss curves must agree. Returns the
/// folder holding `whole/`, `split/` and the cache `latents/`.
fn resume_reproduces(ema_decay: Option<f64>) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let cache = cache(tmp.path(), 12);
    let mut config = config(12);
    config.train.ema_decay = ema_decay;
    let whole = run(
        &config,
        &cache,
        &tmp.path().join("whole"),
        RunOptions::default(),
    )
    .unwrap();
    assert_eq!(whole.len(), 12);
    let first: f64 = whole[..3].iter().map(|r| r.loss).sum::<f64>() / 3.0;
    let last: f64 = whole[9..].iter().map(|r| r.loss).sum::<f64>() / 3.0;
    assert!(
        last < first,
        "training must lower the loss: {first} -> {last}"
    );

    let split = tmp.path().join("split");
    let interrupted = RunOptions {
        resume: false,
        stop_after: Some(8),
    };
    let head = run(&config, &cache, &split, interrupted).unwrap();
    assert_eq!(head.len(), 8);
    let resume = RunOptions {
        resume: true,
        stop_after: None,
    };
    let tail = run(&config, &cache, &split, resume).unwrap();
    assert_eq!(tail.first().map(|r| r.step), Some(9));
    for (a, b) in whole.iter().zip(head.iter().chain(&tail)) {
        assert_eq!(a.step, b.step);
        let rel = (a.loss - b.loss).abs() / a.loss.abs().max(1e-12);
        assert!(
            rel <= 1e-5,
            "step {}: {} vs {} (rel {rel})",
            a.step,
            a.loss,
            b.loss
        );
        assert_eq!(a.lr, b.lr);
    }
    // metrics.jsonl of the resumed run has exactly one line per step.
    let lines = std::fs::read_to_string(split.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 12);
    // The checkpoint records what a reader needs.
    let meta =
        oflow_foresight::checkpoint::read_metadata(&split.join("foresight.safetensors")).unwrap();
    assert_eq!(meta["oflow.step"], "12");
    assert!(meta["oflow.encoder"].contains("not DINOv2"));
    assert!(meta["oflow.normalization"].contains("mean"));
    assert!(meta["oflow.config"].contains("\"cache\":\"test\""));
    tmp
}

#[test]
fn runs_refuse_to_clobber_or_mix_and_stop_on_non_finite_loss() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = cache(tmp.path(), 12);
    let dir = tmp.path().join("run");
    run(&config(4), &cache, &dir, RunOptions::default()).unwrap();
    // Starting over an existing run is refused; resuming with another config too.
    let err = run(&config(4), &cache, &dir, RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("--resume"), "{err}");
    let mut other = config(8);
    other.train.lr = 5e-4;
    let err = run(
        &other,
        &cache,
        &dir,
        RunOptions {
            resume: true,
            stop_after: None,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("[train]") && err.contains("differs"), "{err}");
    // A checkpoint paired with another step's optimizer state is refused.
    std::fs::write(dir.join("optimizer.bin"), b"junk").unwrap();
    let err = run(
        &config(8),
        &cache,
        &dir,
        RunOptions {
            resume: true,
            stop_after: None,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("do not belong to step 4"), "{err}");

    // An absurd learning rate blows the weights up; the run stops before writing them.
    let mut wild = config(6);
    wild.train.lr = 1e30;
    wild.train.grad_clip = None;
    wild.train.warmup_steps = 0;
    wild.train.checkpoint_every = 1;
    let err = run(
        &wild,
        &cache,
        &tmp.path().join("wild"),
        RunOptions::default(),
    )
    .unwrap_err();
    match &err {
        TrainError::NonFinite {
            step, checkpoint, ..
        } => {
            assert!(*step >= 2, "step 1 starts from finite weights");
            let (path, saved) = checkpoint
                .as_ref()
                .expect("earlier steps were checkpointed");
            assert_eq!(*saved, step - 1);
            let meta = oflow_foresight::checkpoint::read_metadata(path).unwrap();
            assert_eq!(meta["oflow.step"], saved.to_string());
        }
        other => panic!("expected a non-finite loss, got {other}"),
    }
    assert!(err.to_string().contains("last good checkpoint"), "{err}");
    // Without any checkpoint yet, the message does not point at one.
    wild.train.checkpoint_every = 100;
    let err = run(
        &wild,
        &cache,
        &tmp.path().join("wild2"),
        RunOptions::default(),
    )
    .unwrap_err();
    assert!(
        err.to_string()
            .contains("no checkpoint had been written yet"),
        "{err}"
    );
}

#[test]
fn short_episodes_and_mismatched_caches_are_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = cache(tmp.path(), 4);
    let err = run(
        &config(2),
        &cache,
        &tmp.path().join("r"),
        RunOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("0 of 3 episodes are usable") && err.contains("longest has 4 frames"),
        "{err}"
    );
    let mut wide = config(2);
    wide.model.latent_dim = 16;
    let err = run(&wide, &cache, &tmp.path().join("r2"), RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("latent_dim 16") && err.contains("width 8"),
        "{err}"
    );
}
