//! Quality against scikit-learn on the committed fixtures (`tests/fixtures/kmeans`, made by
//! `make_fixtures.py` there): at every K, the total inertia over a fixture's frames must be at
//! most 1.10 × the median of scikit-learn's totals over 5 seeds (`n_init = 1`, k-means++,
//! `max_iter = 8`). Totals, not single frames, because single-seed K-means is noisy.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use oflow_factorization::FactorizerConfig;
use safetensors::{Dtype, SafeTensors};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/kmeans")
        .join(name)
}

fn check(name: &str) {
    let path = fixture(name);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let features = file.tensor("features").unwrap();
    assert_eq!(features.dtype(), Dtype::F32);
    let shape: [usize; 3] = features.shape().try_into().unwrap();
    let values: Vec<f32> = features
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let totals = file.tensor("sklearn_total_inertia").unwrap();
    assert_eq!(totals.dtype(), Dtype::F64);
    let seeds = totals.shape()[1];
    let totals: Vec<f64> = totals
        .data()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();

    let config = FactorizerConfig::default();
    let features = Tensor::<3>::from_data(TensorData::new(values, shape), &Device::flex());
    let out = config.init().unwrap().forward(features).unwrap();
    for (level, clustering) in out.levels.iter().enumerate() {
        let ours: f64 = clustering
            .inertia
            .clone()
            .into_data()
            .convert::<f64>()
            .try_to_vec::<f64>()
            .unwrap()
            .iter()
            .sum();
        let mut theirs = totals[level * seeds..(level + 1) * seeds].to_vec();
        theirs.sort_by(f64::total_cmp);
        let median = theirs[seeds / 2];
        println!(
            "{name} K = {}: ours {ours:.6} vs sklearn median {median:.6} (ratio {:.4}; seeds {theirs:?})",
            clustering.k,
            ours / median.max(f64::MIN_POSITIVE)
        );
        assert!(
            ours <= 1.10 * median + 1e-6,
            "{name} K = {}: total inertia {ours} exceeds 1.10 × sklearn's median {median}",
            clustering.k
        );
    }
}

#[test]
fn blob_features_match_sklearn_quality() {
    check("blobs.safetensors");
}

#[test]
fn simulator_latents_match_sklearn_quality() {
    check("sim-latents.safetensors");
}
