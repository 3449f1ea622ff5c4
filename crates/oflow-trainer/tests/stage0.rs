//! Stage 0 on synthetic frames: training lowers the masked-image-modelling loss, a run
//! interrupted and resumed reproduces the uninterrupted one (losses and exported weights), the
//! exported folder loads through the Hugging Face path, and bad runs are refused by name.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use oflow_data::RgbImage;
use oflow_encoder::{PreprocessConfig, load_hf_dir};
use oflow_trainer::TrainError;
use oflow_trainer::schedule::Decay;
use oflow_trainer::stage0::{
    ENCODER_DIR, EncoderArch, EncoderRunOptions, EncoderStepReport, EncoderTrainConfig,
    EncoderTrainSettings, Frames, MaskedImageModelling, Provenance, TRAIN_FILE, train_encoder,
};

/// 28×28 frames (2×2 patches of 14 px): a dark floor with one colored 6-px square at a
/// position that varies with `i`.
fn frames(count: usize) -> Vec<RgbImage> {
    (0..count)
        .map(|i| {
            let mut rgb = vec![40u8; 28 * 28 * 3];
            let (x0, y0) = ((i * 5) % 22, (i * 3) % 22);
            let color = [[220, 40, 40], [40, 200, 60], [40, 80, 220]][i % 3];
            for y in y0..y0 + 6 {
                for x in x0..x0 + 6 {
                    rgb[(y * 28 + x) * 3..(y * 28 + x) * 3 + 3].copy_from_slice(&color);
                }
            }
            RgbImage {
                width: 28,
                height: 28,
                rgb,
            }
        })
        .collect()
}

fn config(steps: u64) -> EncoderTrainConfig {
    EncoderTrainConfig {
        model: EncoderArch {
            hidden_size: 16,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            mlp_ratio: 2.0,
            image_size: 28,
            patch_size: 14,
            num_register_tokens: 2,
            layerscale_value: 0.1,
        },
        objective: MaskedImageModelling {
            mask_ratio: 0.5,
            visible_weight: 0.5,
        },
        train: EncoderTrainSettings {
            steps,
            batch_size: 4,
            lr: 3e-3,
            weight_decay: 0.0,
            betas: [0.9, 0.999],
            warmup_steps: 2,
            decay: Decay::Cosine,
            min_lr_ratio: 0.1,
            grad_clip: Some(1.0),
            seed: 5,
            checkpoint_every: 4,
        },
    }
}

fn preprocess() -> PreprocessConfig {
    PreprocessConfig {
        shortest_edge: 0,
        crop: [0, 0],
        ..PreprocessConfig::default()
    }
}

fn run(
    config: &EncoderTrainConfig,
    images: &[RgbImage],
    dir: &Path,
    options: EncoderRunOptions,
) -> Result<Vec<EncoderStepReport>, TrainError> {
    let preprocess = preprocess();
    let frames = Frames {
        images,
        preprocess: &preprocess,
    };
    let mut reports = Vec::new();
    train_encoder(
        config,
        Provenance {
            resolved_config: serde_json::json!({ "data": { "test": true } }),
            metadata: BTreeMap::from([("oflow.dataset_sha256".to_string(), "abc".to_string())]),
        },
        &frames,
        dir,
        &Device::flex(),
        &options,
        |r| reports.push(r.clone()),
    )?;
    Ok(reports)
}

fn encode(dir: &Path, images: &[RgbImage]) -> Vec<f32> {
    let device = Device::flex();
    let (_, model) = load_hf_dir(&dir.join(ENCODER_DIR), &device).unwrap();
    let p = preprocess();
    let mut values = Vec::new();
    for im in images {
        values.extend(
            p.pixel_values(oflow_encoder::RgbRef {
                width: im.width,
                height: im.height,
                data: &im.rgb,
            })
            .unwrap()
            .2,
        );
    }
    let x = Tensor::<4>::from_data(TensorData::new(values, [images.len(), 3, 28, 28]), &device);
    model
        .forward(x)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
}

#[test]
fn training_lowers_the_loss_and_a_resumed_run_reproduces_the_uninterrupted_one() {
    let images = frames(24);
    let straight = tempfile::tempdir().unwrap();
    let full = run(
        &config(40),
        &images,
        straight.path(),
        EncoderRunOptions::default(),
    )
    .unwrap();
    assert_eq!(full.len(), 40);
    let first: f64 = full[..5].iter().map(|r| r.loss).sum::<f64>() / 5.0;
    let last: f64 = full[35..].iter().map(|r| r.loss).sum::<f64>() / 5.0;
    assert!(last < 0.8 * first, "loss {first} -> {last}");

    let split = tempfile::tempdir().unwrap();
    let head = run(
        &config(40),
        &images,
        split.path(),
        EncoderRunOptions {
            resume: false,
            stop_after: Some(16),
        },
    )
    .unwrap();
    assert_eq!(head.len(), 16);
    let tail = run(
        &config(40),
        &images,
        split.path(),
        EncoderRunOptions {
            resume: true,
            stop_after: None,
        },
    )
    .unwrap();
    assert_eq!(tail.first().map(|r| r.step), Some(17));
    for (a, b) in full.iter().zip(head.iter().chain(&tail)) {
        assert_eq!(a.step, b.step);
        assert!(
            (a.loss - b.loss).abs() <= 1e-6 * a.loss.abs().max(1.0),
            "step {}: {} vs {}",
            a.step,
            a.loss,
            b.loss
        );
    }
    // The exported encoders agree, and the folder is a Hugging Face DINOv2 folder.
    let a = encode(straight.path(), &images[..3]);
    let b = encode(split.path(), &images[..3]);
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(diff <= 1e-5, "exported encoders differ by {diff}");
    let metrics = std::fs::read_to_string(split.path().join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 40);
}

#[test]
fn runs_refuse_to_clobber_mix_configs_or_take_wrong_frames() {
    let images = frames(8);
    let dir = tempfile::tempdir().unwrap();
    run(
        &config(4),
        &images,
        dir.path(),
        EncoderRunOptions::default(),
    )
    .unwrap();
    let before = std::fs::read(dir.path().join(ENCODER_DIR).join("model.safetensors")).unwrap();
    let err = run(
        &config(4),
        &images,
        dir.path(),
        EncoderRunOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("--resume"), "{err}");
    let mut other = config(8);
    other.objective.mask_ratio = 0.25;
    let err = run(
        &other,
        &images,
        dir.path(),
        EncoderRunOptions {
            resume: true,
            stop_after: None,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("differs") && err.contains(TRAIN_FILE), "{err}");
    // A refused run leaves the earlier encoder as it was.
    let after = std::fs::read(dir.path().join(ENCODER_DIR).join("model.safetensors")).unwrap();
    assert_eq!(before, after);

    let wrong = vec![RgbImage {
        width: 56,
        height: 56,
        rgb: vec![0; 56 * 56 * 3],
    }];
    let fresh = tempfile::tempdir().unwrap();
    let err = run(
        &config(2),
        &wrong,
        fresh.path(),
        EncoderRunOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("frame 0 is 56x56") && err.contains("image_size is 28"),
        "{err}"
    );
    let err = run(&config(2), &[], fresh.path(), EncoderRunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("no frames"), "{err}");
}
