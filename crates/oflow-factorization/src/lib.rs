//! Object-aware scene factorization for OFlow: each latent frame's patch features are
//! clustered with K-means at several granularities (K ∈ {1, 2, 4, 8} by default), and the
//! centroids of all levels form the frame's prototype tokens `S = C₁ ∪ C₂ ∪ C₄ ∪ C₈`.
//!
//! [`KMeans`] clusters a batch of frames `[B, L, d]` at once on whatever burn device holds the
//! features: distances through a matmul (`‖z‖² − 2 z·c + ‖c‖²`), Lloyd iterations with an
//! optional tolerance stop, seeded greedy k-means++ initialization (scikit-learn's variant),
//! empty clusters re-seeded from the farthest points, and centroids ordered by cluster size.
//! Every frame draws the same random numbers whatever its position in the batch, so a frame's
//! result does not depend on what it is batched with, and on CPU backends the output is
//! bit-identical across runs and thread counts. [`Factorizer`] runs one [`KMeans`] per level
//! and concatenates the prototypes; [`reference`](mod@reference) is a plain faer implementation of the same
//! algorithm in f64 that the tests check the tensor version against.
//!
//! What it does not do: learn anything (there are no parameters or gradients), de-normalize
//! latents (callers pass features in the space they want clustered; OFlow uses the raw
//! DINOv2 space), or add the policy-side frame and level embeddings.
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Tensor};
//! use oflow_factorization::FactorizerConfig;
//!
//! let device = Device::flex();
//! // Two frames of four 2-d patch features: two tight pairs each.
//! let features = Tensor::<3>::from_floats(
//!     [
//!         [[0.0, 0.0], [0.1, 0.0], [5.0, 5.0], [5.1, 5.0]],
//!         [[1.0, 1.0], [1.0, 1.1], [-3.0, 0.0], [-3.0, 0.1]],
//!     ],
//!     &device,
//! );
//! let factorizer = FactorizerConfig { levels: vec![1, 2], ..Default::default() }.init().unwrap();
//! let out = factorizer.forward(features).unwrap();
//! // One token for K = 1 plus two for K = 2, per frame.
//! assert_eq!(out.prototypes.dims(), [2, 3, 2]);
//! assert_eq!(out.token_levels, vec![0, 1, 1]);
//! // The two pairs are found exactly: the K = 2 inertia is 2 · 2 · 0.05².
//! let inertia = out.levels[1].inertia.clone().into_data().try_to_vec::<f32>().unwrap();
//! assert!(inertia.iter().all(|i| (i - 0.01).abs() < 1e-5));
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub mod hierarchy;
pub mod kmeans;
pub mod reference;

pub use hierarchy::{Factorization, Factorizer, FactorizerConfig};
pub use kmeans::{Clustering, KMeans, KMeansConfig};

/// What can go wrong when factorizing.
#[derive(Debug, thiserror::Error)]
pub enum FactorizationError {
    /// A configuration value out of range.
    #[error("invalid factorization config: {0}")]
    Config(String),
    /// Input of the wrong shape for the configured clustering.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// NaN or infinite features.
    #[error("{0}")]
    NonFinite(String),
    /// A tensor could not be read back from the device.
    #[error("reading {what} from the device: {message}")]
    Readback {
        /// Which tensor.
        what: &'static str,
        /// The backend's message.
        message: String,
    },
}

/// The random numbers one clustering draws, identical for every frame of a batch.
///
/// `first` picks the first center (`⌊first · L⌋`); `trials[c − 1]` are the uniform draws that
/// place the candidates of center `c` on the cumulative potential, as in scikit-learn's greedy
/// k-means++.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct InitDraws {
    pub first: f64,
    pub trials: Vec<Vec<f64>>,
}

/// scikit-learn's default number of local trials for greedy k-means++: `2 + ⌊ln K⌋`.
pub(crate) fn default_local_trials(k: usize) -> usize {
    2 + (k as f64).ln().floor() as usize
}

impl InitDraws {
    /// The stream of level `k` under `seed`: one ChaCha8 stream per K so that levels are
    /// independent of each other and of which other levels are configured.
    pub(crate) fn new(seed: u64, k: usize, local_trials: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(k as u64);
        let first = rng.random::<f64>();
        let trials = (1..k)
            .map(|_| (0..local_trials).map(|_| rng.random::<f64>()).collect())
            .collect();
        Self { first, trials }
    }

    /// Index of the first center among `l` points.
    pub(crate) fn first_index(&self, l: usize) -> usize {
        ((self.first * l as f64) as usize).min(l - 1)
    }
}

/// Order of clusters for the output: larger clusters first, ties by the pre-sort index.
/// `order[new] = old`.
pub(crate) fn size_order(counts: &[usize]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..counts.len()).collect();
    order.sort_by(|&a, &b| counts[b].cmp(&counts[a]).then(a.cmp(&b)));
    order
}

/// Pick a replacement point for each empty cluster: the points farthest from their assigned
/// centroid, farthest first, ties by point index; the j-th empty cluster (in index order) gets
/// the j-th farthest point. Returns `(cluster, point)` pairs.
pub(crate) fn relocations(counts: &[usize], distances: &[f64]) -> Vec<(usize, usize)> {
    let empty: Vec<usize> = (0..counts.len()).filter(|&k| counts[k] == 0).collect();
    if empty.is_empty() {
        return Vec::new();
    }
    let mut points: Vec<usize> = (0..distances.len()).collect();
    points.sort_by(|&a, &b| distances[b].total_cmp(&distances[a]).then(a.cmp(&b)));
    empty.into_iter().zip(points).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_per_level_and_reproducible() {
        let a = InitDraws::new(7, 4, default_local_trials(4));
        assert_eq!(a, InitDraws::new(7, 4, 3));
        assert_eq!(a.trials.len(), 3);
        assert!(a.trials.iter().all(|t| t.len() == 3));
        assert_ne!(a.first, InitDraws::new(7, 8, 4).first);
        assert_ne!(a.first, InitDraws::new(8, 4, 3).first);
        assert_eq!(InitDraws::new(0, 1, 2).trials.len(), 0);
    }

    #[test]
    fn local_trials_follow_sklearn() {
        let got: Vec<usize> = [1, 2, 4, 8, 12].map(default_local_trials).to_vec();
        assert_eq!(got, vec![2, 2, 3, 4, 4]);
    }

    #[test]
    fn size_order_breaks_ties_by_index() {
        assert_eq!(size_order(&[2, 5, 2, 7]), vec![3, 1, 0, 2]);
    }

    #[test]
    fn relocation_takes_farthest_points_in_order() {
        let pairs = relocations(&[3, 0, 2, 0], &[0.5, 2.0, 2.0, 0.1, 9.0]);
        assert_eq!(pairs, vec![(1, 4), (3, 1)]);
        assert!(relocations(&[1, 1], &[0.0, 0.0]).is_empty());
    }
}
