//! End-to-end cache tests: both encoders feed it, values round-trip, identities are enforced,
//! and bad input never replaces a good cache.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use oflow_data::{
    CameraSpec, DatasetIdentity, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset,
};
use oflow_encoder::{EncoderSpec, ImageEncoder, PixelPatchConfig, PreprocessConfig, RgbRef};
use oflow_latents::{EncodeOptions, LatentCache, LatentDtype, LatentError, encode_dataset};

/// A dataset of `episodes` episodes with `side`² frames of a moving bright square.
fn write_dataset(dir: &Path, side: u32, episodes: usize, shift: usize) -> LeRobotDataset {
    let spec = DatasetSpec {
        fps: 10,
        robot_type: "test".into(),
        cameras: vec![CameraSpec {
            name: "top".into(),
            height: side,
            width: side,
        }],
        state_names: vec!["x".into()],
        action_names: vec!["dx".into()],
        environment_state_names: vec![],
    };
    let mut writer = DatasetWriter::create(dir, spec, true).unwrap();
    for e in 0..episodes {
        let frames: Vec<FrameRecord> = (0..5 + e)
            .map(|f| {
                let mut rgb = vec![30u8; (side * side * 3) as usize];
                let x0 = (f * 3 + e + shift) % (side as usize - 8);
                for y in 4..12 {
                    for x in x0..x0 + 8 {
                        let p = (y * side as usize + x) * 3;
                        rgb[p..p + 3].copy_from_slice(&[220, 40 + 20 * e as u8, 90]);
                    }
                }
                FrameRecord {
                    images: vec![rgb],
                    state: vec![f as f32],
                    action: vec![0.1],
                    environment_state: vec![],
                }
            })
            .collect();
        writer.add_episode("reach", &frames).unwrap();
    }
    writer.finish().unwrap();
    LeRobotDataset::open(dir).unwrap()
}

fn pixel_patch(seed: u64, device: &Device) -> ImageEncoder {
    ImageEncoder::from_spec(
        &EncoderSpec::PixelPatch(PixelPatchConfig {
            patch: 14,
            dim: 16,
            seed,
            position_dim: 0,
            position_scale: 1.0,
            cells: 0,
        }),
        device,
    )
    .unwrap()
}

fn direct_latents(
    dataset: &LeRobotDataset,
    encoder: &ImageEncoder,
    device: &Device,
    position: usize,
) -> Vec<f32> {
    let episode = dataset.read_episode(position).unwrap();
    let images: Vec<_> = (0..episode.length)
        .map(|f| episode.image("observation.images.top", f).unwrap())
        .collect();
    let refs: Vec<_> = images
        .iter()
        .map(|im| RgbRef {
            width: im.width,
            height: im.height,
            data: &im.rgb,
        })
        .collect();
    encoder
        .encode(&refs, device)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
}

fn assert_close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= tol, "max abs difference {worst} > {tol}");
}

/// A one-episode 28×28 dataset and its default (f16, pixel-patch seed 0) cache.
struct Fixture {
    tmp: tempfile::TempDir,
    device: Device,
    dataset: LeRobotDataset,
    encoder: ImageEncoder,
    out: PathBuf,
}

fn default_cache() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let dataset = write_dataset(&tmp.path().join("data"), 28, 1, 0);
    let encoder = pixel_patch(0, &device);
    let out = tmp.path().join("cache");
    encode_dataset(
        &dataset,
        &encoder,
        &device,
        &out,
        &EncodeOptions::default(),
        |_| {},
    )
    .unwrap();
    Fixture {
        tmp,
        device,
        dataset,
        encoder,
        out,
    }
}

#[test]
fn pixel_patch_cache_round_trips_and_records_statistics() {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let dataset = write_dataset(&tmp.path().join("data"), 56, 3, 0);
    let encoder = pixel_patch(0, &device);
    let out = tmp.path().join("cache");
    let options = EncodeOptions {
        dtype: LatentDtype::F32,
        batch: 2,
        ..Default::default()
    };
    let mut last = None;
    let manifest = encode_dataset(&dataset, &encoder, &device, &out, &options, |p| {
        last = Some(p)
    })
    .unwrap();
    let last = last.unwrap();
    assert_eq!(
        (last.episodes_done, last.frames_done),
        (3, dataset.num_frames())
    );
    assert_eq!(manifest.grid, [4, 4]);
    assert_eq!(manifest.frames, 5 + 6 + 7);

    let cache = LatentCache::open(&out).unwrap();
    cache.check_encoder(encoder.identity()).unwrap();
    cache
        .check_dataset(&DatasetIdentity::of(&dataset).unwrap())
        .unwrap();
    let mut all = Vec::new();
    for position in 0..3 {
        let expected = direct_latents(&dataset, &encoder, &device, position);
        let mut episode = cache.episode(dataset.episodes()[position].index).unwrap();
        let frames: Vec<usize> = (0..episode.len()).collect();
        let cached = episode.frames(&frames).unwrap();
        // f32 storage is exact; the batch split (2 here, whole episode there) moves matmul
        // rounding by a few ulps.
        assert_close(&cached, &expected, 1e-5);
        all.extend(cached);
    }
    // Channel statistics equal a direct computation.
    let dim = manifest.dim;
    for c in [0, 7, 15] {
        let values: Vec<f64> = all.iter().skip(c).step_by(dim).map(|v| *v as f64).collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64;
        assert!((manifest.channel_mean[c] as f64 - mean).abs() < 1e-5);
        assert!((manifest.channel_std[c] as f64 - var.sqrt()).abs() < 1e-5);
    }
}

#[test]
fn f16_cache_is_within_half_precision() {
    let Fixture {
        tmp: _tmp,
        device,
        dataset,
        encoder,
        out,
    } = default_cache();
    let expected = direct_latents(&dataset, &encoder, &device, 0);
    let mut episode = LatentCache::open(&out).unwrap().episode(0).unwrap();
    let cached = episode.frames(&[0, 1, 2, 3, 4]).unwrap();
    let size = std::fs::metadata(out.join("episodes/episode_000000.safetensors"))
        .unwrap()
        .len();
    assert!(
        size < (expected.len() * 4) as u64,
        "f16 shard of {size} bytes"
    );
    for (a, b) in cached.iter().zip(&expected) {
        assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "{a} vs {b}");
    }
}

#[test]
fn mismatched_encoder_or_dataset_is_refused_naming_both() {
    let Fixture {
        tmp,
        device,
        dataset: _dataset,
        encoder,
        out,
    } = default_cache();
    let other = write_dataset(&tmp.path().join("other"), 28, 1, 5);
    let cache = LatentCache::open(&out).unwrap();

    let err = cache
        .check_encoder(pixel_patch(1, &device).identity())
        .unwrap_err();
    let text = err.to_string();
    let cached = &encoder.identity().digest()[..12];
    let asked = &pixel_patch(1, &device).identity().digest()[..12];
    assert!(matches!(err, LatentError::EncoderMismatch { .. }));
    assert!(
        text.contains(cached) && text.contains(asked) && text.contains("cache"),
        "{text}"
    );

    let err = cache
        .check_dataset(&DatasetIdentity::of(&other).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("dataset 'data'") && err.contains("dataset 'other'"),
        "{err}"
    );
}

#[test]
fn failed_or_refused_runs_keep_the_earlier_cache() {
    let Fixture {
        tmp,
        device,
        dataset,
        encoder,
        out,
    } = default_cache();
    let before = std::fs::read(out.join("manifest.json")).unwrap();

    // Without --overwrite the run is refused up front.
    let err = encode_dataset(
        &dataset,
        &encoder,
        &device,
        &out,
        &EncodeOptions::default(),
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("already exists"), "{err}");

    // With --overwrite but an unknown camera it fails, and the old cache survives.
    let options = EncodeOptions {
        camera: Some("observation.images.wrist".into()),
        overwrite: true,
        ..Default::default()
    };
    let err = encode_dataset(&dataset, &encoder, &device, &out, &options, |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("observation.images.wrist") && err.contains("observation.images.top"),
        "{err}"
    );
    assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), before);
    let leftovers: Vec<PathBuf> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "staging folders left: {leftovers:?}");
}

#[test]
fn truncated_shards_and_foreign_manifests_are_refused_by_name() {
    let Fixture {
        tmp,
        device: _device,
        dataset: _dataset,
        encoder: _encoder,
        out,
    } = default_cache();

    let shard = out.join("episodes/episode_000000.safetensors");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() - 10]).unwrap();
    let err = LatentCache::open(&out)
        .unwrap()
        .episode(0)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("episode_000000.safetensors") && err.contains("truncated"),
        "{err}"
    );

    let manifest = out.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(
        &manifest,
        text.replace("\"format_version\": 1", "\"format_version\": 9"),
    )
    .unwrap();
    let err = LatentCache::open(&out).unwrap_err().to_string();
    assert!(
        err.contains("manifest.json") && err.contains("format_version"),
        "{err}"
    );

    let err = LatentCache::open(&tmp.path().join("data"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("not found") && err.contains("encode-dataset"),
        "{err}"
    );
}

#[test]
fn tiny_dinov2_feeds_the_cache_on_sim_sized_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let dataset = write_dataset(&tmp.path().join("data"), 112, 1, 0);
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/dinov2/registers-tiny");
    let spec = EncoderSpec::Dinov2 {
        weights,
        preprocess: PreprocessConfig {
            shortest_edge: 0,
            crop: [0, 0],
            ..Default::default()
        },
    };
    let encoder = ImageEncoder::from_spec(&spec, &device).unwrap();
    let out = tmp.path().join("cache");
    let options = EncodeOptions {
        dtype: LatentDtype::F32,
        batch: 3,
        ..Default::default()
    };
    let manifest = encode_dataset(&dataset, &encoder, &device, &out, &options, |_| {}).unwrap();
    // 112 px at patch 14: the native 8×8 grid (the 4×4 trained position grid is upsampled).
    assert_eq!((manifest.grid, manifest.dim), ([8, 8], 32));
    assert_eq!(manifest.encoder.kind, "dinov2");
    assert!(manifest.encoder.weights_sha256.is_some());
    let expected = direct_latents(&dataset, &encoder, &device, 0);
    let mut episode = LatentCache::open(&out).unwrap().episode(0).unwrap();
    let cached = episode.frames(&(0..5).collect::<Vec<_>>()).unwrap();
    assert_close(&cached, &expected, 1e-5);
    // A pixel-patch encoder of the same width is not mistaken for it.
    let fallback = pixel_patch(0, &device);
    assert!(
        LatentCache::open(&out)
            .unwrap()
            .check_encoder(fallback.identity())
            .is_err()
    );
}
