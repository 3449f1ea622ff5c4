//! The probe over a real dataset and latent cache: a quantity the images encode linearly is
//! recovered on held-out episodes, a random one is not, an absent one is skipped, tasks are
//! split apart, and a dataset without `observation.environment_state` (or a cache of other
//! data) is refused by name.

use std::path::Path;

use burn::tensor::Device;
use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset};
use oflow_encoder::{EncoderSpec, ImageEncoder, PixelPatchConfig};
use oflow_latents::{EncodeOptions, LatentCache, encode_dataset};
use oflow_probe::{ProbeError, ProbeOptions, probe};

const NAMES: [&str; 7] = [
    "seen_x",
    "seen_y",
    "noise_x",
    "noise_y",
    "hidden_x",
    "hidden_y",
    "hidden_present",
];

/// One 28×28 camera, one state and one action entry, and these environment-state names.
fn spec(environment_state_names: Vec<String>) -> DatasetSpec {
    DatasetSpec {
        fps: 10,
        robot_type: "test".into(),
        cameras: vec![CameraSpec {
            name: "top".into(),
            height: 28,
            width: 28,
        }],
        state_names: vec!["s".into()],
        action_names: vec!["a".into()],
        environment_state_names,
    }
}

/// Two tasks of `episodes` episodes each; the image's red level is `seen_x` and its green
/// level `seen_y` (so pixel-patch latents hold them linearly); `noise` is independent of the
/// image; `hidden` is never present.
fn dataset(dir: &Path, episodes: usize, with_env_state: bool) -> LeRobotDataset {
    let spec = spec(if with_env_state {
        NAMES.iter().map(|s| s.to_string()).collect()
    } else {
        vec![]
    });
    let mut writer = DatasetWriter::create(dir, spec, true).unwrap();
    let mut rng = 7u64;
    let mut next = move || {
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (rng >> 40) as f32 / (1u64 << 24) as f32
    };
    for task in ["task a", "task b"] {
        for _ in 0..episodes {
            let frames: Vec<FrameRecord> = (0..12)
                .map(|_| {
                    let (x, y) = (next(), next());
                    let (r, g) = ((x * 255.0).round() as u8, (y * 255.0).round() as u8);
                    let rgb = [r, g, 100].repeat(28 * 28);
                    let env = [
                        r as f32 / 255.0,
                        g as f32 / 255.0,
                        next(),
                        next(),
                        0.0,
                        0.0,
                        0.0,
                    ];
                    FrameRecord {
                        images: vec![rgb],
                        state: vec![0.0],
                        action: vec![0.0],
                        environment_state: if with_env_state { env.to_vec() } else { vec![] },
                    }
                })
                .collect();
            writer.add_episode(task, &frames).unwrap();
        }
    }
    writer.finish().unwrap();
    LeRobotDataset::open(dir).unwrap()
}

fn cache(dataset: &LeRobotDataset, out: &Path) -> LatentCache {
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
    let options = EncodeOptions {
        dtype: oflow_latents::LatentDtype::F32,
        ..Default::default()
    };
    encode_dataset(dataset, &encoder, &device, out, &options, |_| {}).unwrap();
    LatentCache::open(out).unwrap()
}

#[test]
fn linear_quantities_are_found_on_held_out_episodes_and_noise_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(&dir.path().join("data"), 10, true);
    let cache = cache(&data, &dir.path().join("cache"));
    let report = probe(&data, &cache, &ProbeOptions::default()).unwrap();
    assert_eq!(report.features, 2 * 2 * 8);
    assert_eq!(
        report
            .tasks
            .iter()
            .map(|t| t.task.as_str())
            .collect::<Vec<_>>(),
        ["task a", "task b"]
    );
    for task in &report.tasks {
        // 10 episodes: 6 train, 2 validation, 2 test, disjoint and in order.
        assert_eq!(task.episodes.each_ref().map(Vec::len), [6, 2, 2]);
        let all: Vec<usize> = task.episodes.iter().flatten().copied().collect();
        assert!(all.windows(2).all(|w| w[0] < w[1]), "{all:?}");
        let get = |q: &str| task.quantities.iter().find(|p| p.quantity == q).unwrap();
        let seen = get("seen");
        assert!(seen.test_r2 > 0.99, "{seen:?}");
        assert_eq!(seen.frames, [72, 24, 24]);
        let noise = get("noise");
        assert!(noise.test_r2 < 0.3, "{noise:?}");
        assert_eq!(
            task.skipped,
            vec![("hidden".to_string(), "absent in this task".to_string())]
        );
    }
}

#[test]
fn a_dataset_without_environment_state_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(&dir.path().join("data"), 3, false);
    let cache = cache(&data, &dir.path().join("cache"));
    let err = probe(&data, &cache, &ProbeOptions::default()).unwrap_err();
    assert!(
        matches!(err, ProbeError::NoEnvironmentState { .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("observation.environment_state"),
        "{err}"
    );
}

#[test]
fn a_cache_of_other_data_and_too_few_episodes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(&dir.path().join("data"), 2, true);
    let other = dataset(&dir.path().join("other"), 3, false);
    let other_cache = cache(&other, &dir.path().join("other-cache"));
    let err = probe(&data, &other_cache, &ProbeOptions::default()).unwrap_err();
    assert!(matches!(err, ProbeError::Latents(_)), "{err}");
    let own = cache(&data, &dir.path().join("cache"));
    let err = probe(&data, &own, &ProbeOptions::default()).unwrap_err();
    assert!(err.to_string().contains("at least 3"), "{err}");
}

/// One task whose instruction names which of two image quantities is the target: the red level
/// ("take the red one") or the green level ("take the green one").
fn named_dataset(dir: &Path, episodes: usize) -> LeRobotDataset {
    let spec = spec(vec!["target_x".into(), "target_y".into()]);
    let mut writer = DatasetWriter::create(dir, spec, true).unwrap();
    let mut rng = 11u64;
    let mut next = move || {
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (rng >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut provenance = Vec::new();
    for e in 0..episodes {
        let red = e % 2 == 0;
        let frames: Vec<FrameRecord> = (0..12)
            .map(|_| {
                let (r, g, b) = (next(), next(), next());
                let q = |v: f32| (v * 255.0).round() as u8;
                let rgb = [q(r), q(g), q(b)].repeat(28 * 28);
                // x is the named level, y the other one.
                let (x, y) = if red { (q(r), q(g)) } else { (q(g), q(r)) };
                FrameRecord {
                    images: vec![rgb],
                    state: vec![0.0],
                    action: vec![0.0],
                    environment_state: vec![x as f32 / 255.0, y as f32 / 255.0],
                }
            })
            .collect();
        let instruction = format!("take the {} one", if red { "red" } else { "green" });
        writer.add_episode(&instruction, &frames).unwrap();
        provenance.push(serde_json::json!({ "episode_index": e, "task": "take" }));
    }
    writer.finish().unwrap();
    std::fs::write(
        dir.join("meta/oflow_sim.json"),
        serde_json::json!({ "episodes": provenance }).to_string(),
    )
    .unwrap();
    LeRobotDataset::open(dir).unwrap()
}

#[test]
fn conditioning_on_the_instruction_finds_the_named_quantity() {
    let tmp = tempfile::tempdir().unwrap();
    let data = named_dataset(&tmp.path().join("data"), 20);
    let cache = cache(&data, &tmp.path().join("cache"));
    let plain = probe(&data, &cache, &ProbeOptions::default()).unwrap();
    let conditioned = probe(
        &data,
        &cache,
        &ProbeOptions {
            condition_on_instruction: true,
            ..ProbeOptions::default()
        },
    )
    .unwrap();
    assert!(!plain.instruction_conditioned && conditioned.instruction_conditioned);
    let r2 = |r: &oflow_probe::ProbeReport| {
        assert_eq!(r.tasks.len(), 1, "one task despite two instructions");
        r.tasks[0].quantities[0].test_r2
    };
    // Without the instruction the target is (red, green) half the time and (green, red)
    // otherwise: no single linear map fits both.
    assert!(r2(&plain) < 0.5, "unconditioned R² {}", r2(&plain));
    assert!(
        r2(&conditioned) > 0.95,
        "conditioned R² {}",
        r2(&conditioned)
    );
}
