//! Checkpoints round-trip, and every kind of bad file is refused naming the file and the fault.

use std::collections::BTreeMap;

use burn::tensor::{Device, Distribution, Tensor};
use oflow_foresight::ForesightConfig;
use oflow_foresight::checkpoint::{self, KEY_CONFIG};

fn tiny() -> ForesightConfig {
    ForesightConfig {
        latent_dim: 6,
        grid: [2, 3],
        hidden: 32,
        layers: 2,
        heads: 2,
        mlp_ratio: 2.0,
        rope_axes: [4, 6, 6],
        rope_theta: 10000.0,
        freq_dim: 16,
        eps: 1e-6,
    }
}

fn meta(config: &ForesightConfig) -> BTreeMap<String, String> {
    BTreeMap::from([
        (
            KEY_CONFIG.to_string(),
            serde_json::json!({ "model": config, "train": { "steps": 10 } }).to_string(),
        ),
        ("oflow.step".to_string(), "7".to_string()),
    ])
}

#[test]
fn round_trip_keeps_weights_and_metadata() {
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("foresight.safetensors");
    let model = tiny().init(&device).unwrap();
    std::fs::write(&path, checkpoint::to_bytes(&model, &meta(&tiny())).unwrap()).unwrap();
    let (loaded, metadata) = checkpoint::load(&path, &device).unwrap();
    assert_eq!(metadata["oflow.step"], "7");
    assert_eq!(metadata["oflow.kind"], "foresight");
    assert_eq!(loaded.config(), &tiny());
    let x = Tensor::<4>::random([1, 2, 6, 6], Distribution::Normal(0.0, 1.0), &device);
    let a = model.x_embedder.forward(x.clone());
    let b = loaded.x_embedder.forward(x);
    assert_eq!(a.into_data(), b.into_data());
}

/// Replace `from` by `to` (same length, so every offset in the file stays valid).
fn patch(bytes: &[u8], from: &str, to: &str) -> Vec<u8> {
    assert_eq!(from.len(), to.len());
    let at = bytes
        .windows(from.len())
        .position(|w| w == from.as_bytes())
        .unwrap_or_else(|| panic!("'{from}' not in the file"));
    let mut out = bytes.to_vec();
    out[at..at + to.len()].copy_from_slice(to.as_bytes());
    out
}

#[test]
fn bad_checkpoints_are_refused_by_name() {
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let model = tiny().init(&device).unwrap();
    let good = checkpoint::to_bytes(&model, &meta(&tiny())).unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let err = |p: &std::path::Path| checkpoint::load(p, &device).unwrap_err().to_string();

    let truncated = write("truncated.safetensors", &good[..good.len() / 2]);
    let e = err(&truncated);
    assert!(
        e.contains("truncated.safetensors") && e.contains("truncated"),
        "{e}"
    );

    let p = write(
        "kind.safetensors",
        &patch(&good, "\"foresight\"", "\"policyxxx\""),
    );
    let e = err(&p);
    assert!(
        e.contains("kind.safetensors") && e.contains("not a foresight checkpoint"),
        "{e}"
    );

    let p = write(
        "version.safetensors",
        &patch(
            &good,
            "\"oflow.format_version\":\"1\"",
            "\"oflow.format_version\":\"9\"",
        ),
    );
    let e = err(&p);
    assert!(e.contains("format_version") && e.contains("'9'"), "{e}");

    // A config that disagrees with the tensors: one more layer than was saved.
    let mut wider = meta(&tiny());
    wider.insert(
        KEY_CONFIG.into(),
        serde_json::json!({ "model": ForesightConfig { layers: 3, ..tiny() } }).to_string(),
    );
    let bytes = checkpoint::to_bytes(
        &ForesightConfig {
            layers: 3,
            ..tiny()
        }
        .init(&device)
        .unwrap(),
        &wider,
    )
    .unwrap();
    // The saver refuses metadata that disagrees with the model it saves...
    assert!(
        checkpoint::to_bytes(&model, &wider)
            .unwrap_err()
            .to_string()
            .contains("differs")
    );
    // ...and the loader names tensors the config expects but the file lacks, and extras.
    let renamed = patch(&bytes, "blocks.2.mlp.fc1.weight", "blocks.9.mlp.fc1.weight");
    let p = write("mismatch.safetensors", &renamed);
    let e = err(&p);
    assert!(
        e.contains("blocks.2.mlp.fc1.weight") && e.contains("missing"),
        "{e}"
    );
    assert!(
        e.contains("blocks.9.mlp.fc1.weight") && e.contains("not part of"),
        "{e}"
    );

    let e = err(&dir.path().join("absent.safetensors"));
    assert!(e.contains("absent.safetensors"), "{e}");
}
