//! Batched K-means on burn tensors: one clustering of every frame of a `[B, L, d]` batch.
//!
//! The algorithm, shared with [`crate::reference`]:
//! 1. Greedy k-means++ (scikit-learn's): the first center is point `⌊u·L⌋`; each further
//!    center draws `local_trials` candidates with probability proportional to the squared
//!    distance to the nearest chosen center and keeps the one that lowers the potential most.
//! 2. Up to `iters` Lloyd iterations: assign every point to its nearest centroid (lowest index
//!    on ties), move each centroid to its cluster's mean, re-seed empty clusters from the points
//!    farthest from their centroid. With a `tolerance`, a frame stops once the squared centroid
//!    shift is at most `tolerance ×` the mean per-feature variance of the frame (scikit-learn's
//!    rule); stopped frames keep their centroids while the rest of the batch goes on.
//! 3. A final assignment against the final centroids gives the labels and the inertia, and
//!    clusters are renumbered by size (largest first, ties by index).
//!
//! It does not choose K, average several initializations (`n_init = 1`, as the paper's
//! per-step budget implies), or handle frames of different lengths in one batch.

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::{FactorizationError, InitDraws, default_local_trials, relocations, size_order};

/// One K-means clustering.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KMeansConfig {
    /// Number of clusters K (at most the number of points per frame).
    pub k: usize,
    /// Lloyd iterations at most (default 8, the paper's setting). 0 returns the k-means++
    /// seeding with its assignment.
    #[serde(default = "default_iters")]
    pub iters: usize,
    /// Optional early stop, relative to the frame's mean per-feature variance (scikit-learn's
    /// `tol`, whose default is 1e-4). Default: none, always run `iters` iterations.
    #[serde(default)]
    pub tolerance: Option<f64>,
    /// Seed of the k-means++ draws (default 0).
    #[serde(default)]
    pub seed: u64,
    /// Candidates per k-means++ center (default `2 + ⌊ln K⌋`, scikit-learn's greedy variant;
    /// 1 is classic k-means++).
    #[serde(default)]
    pub local_trials: Option<usize>,
}

fn default_iters() -> usize {
    8
}

impl KMeansConfig {
    /// K clusters with every other setting at its default.
    pub fn new(k: usize) -> Self {
        Self {
            k,
            iters: default_iters(),
            tolerance: None,
            seed: 0,
            local_trials: None,
        }
    }

    /// Check the settings and build the clustering.
    pub fn init(&self) -> Result<KMeans, FactorizationError> {
        if self.k == 0 {
            return Err(FactorizationError::Config(
                "k = 0: K-means needs at least one cluster".into(),
            ));
        }
        if let Some(tol) = self.tolerance
            && !(tol.is_finite() && tol >= 0.0)
        {
            return Err(FactorizationError::Config(format!(
                "tolerance = {tol}: expected a finite value >= 0"
            )));
        }
        let local_trials = self.local_trials.unwrap_or(default_local_trials(self.k));
        if local_trials == 0 {
            return Err(FactorizationError::Config(
                "local_trials = 0: k-means++ needs at least one candidate per center".into(),
            ));
        }
        Ok(KMeans {
            config: self.clone(),
            draws: InitDraws::new(self.seed, self.k, local_trials),
        })
    }
}

/// A configured K-means (no parameters; the seeding draws are fixed at init).
#[derive(Debug, Clone)]
pub struct KMeans {
    config: KMeansConfig,
    draws: InitDraws,
}

/// The clustering of a batch of frames.
#[derive(Debug, Clone)]
pub struct Clustering {
    /// Number of clusters.
    pub k: usize,
    /// `[B, K, d]`, largest cluster first.
    pub centroids: Tensor<3>,
    /// `[B, L]`, the cluster of every point (indices into `centroids`).
    pub assignments: Tensor<2, Int>,
    /// `[B]`, sum of squared distances of the points to their centroid.
    pub inertia: Tensor<1>,
    /// Points per cluster, `sizes[b][k]`, non-increasing in `k`.
    pub sizes: Vec<Vec<usize>>,
    /// Lloyd iterations each frame ran (equal to `iters` without a tolerance).
    pub iterations: Vec<usize>,
    /// `inertia_trace[i][b]`: inertia of frame `b`'s assignment at the start of iteration `i`
    /// (against the centroids that iteration started from). Non-increasing in `i`, and the
    /// final `inertia` is at most its last entry.
    pub inertia_trace: Vec<Vec<f32>>,
}

impl KMeans {
    /// The settings.
    pub fn config(&self) -> &KMeansConfig {
        &self.config
    }

    /// Cluster every frame.
    ///
    /// # Shapes
    /// `features`: `[B, L, d]` with `L >= K` → centroids `[B, K, d]`, assignments `[B, L]`,
    /// inertia `[B]`.
    pub fn forward(&self, features: Tensor<3>) -> Result<Clustering, FactorizationError> {
        let [b, l, d] = features.dims();
        let k = self.config.k;
        if b == 0 || d == 0 || l < k {
            return Err(FactorizationError::Shape(format!(
                "features are [{b}, {l}, {d}]: K-means with K = {k} needs B >= 1 frames of at least {k} points of width >= 1"
            )));
        }
        let finite = features.clone().is_finite().bool_not().any();
        if read_bool(finite, "finite check")? {
            return Err(FactorizationError::NonFinite(format!(
                "features [{b}, {l}, {d}] contain NaN or infinite values"
            )));
        }
        let device = features.device();
        let norms = features.clone().square().sum_dim(2);
        let mut centroids = self.seed(&features, &norms, &device)?;

        let tolerance = match self.config.tolerance {
            Some(tol) => {
                // Mean over features of the per-frame (population) variance, as scikit-learn.
                let mean = features.clone().mean_dim(1);
                let var = (features.clone() - mean).square().mean_dim(1).mean_dim(2);
                let var = read_f32(var, "feature variance")?;
                Some(var.iter().map(|v| tol * *v as f64).collect::<Vec<f64>>())
            }
            None => None,
        };
        let mut iterations = vec![0usize; b];
        let mut stopped = vec![false; b];
        let mut inertia_trace = Vec::with_capacity(self.config.iters);
        for _ in 0..self.config.iters {
            let (nearest, assignments) =
                squared_distances(&features, &norms, &centroids).min_dim_with_indices(2);
            inertia_trace.push(read_f32(nearest.clone().sum_dim(1), "inertia")?);
            let one_hot = one_hot(assignments, k, &device);
            let counts = one_hot.clone().sum_dim(1);
            let sums = one_hot.swap_dims(1, 2).matmul(features.clone());
            let mut updated = sums / counts.clone().swap_dims(1, 2).clamp_min(1.0);
            let counts = read_counts(counts, b, k)?;
            if counts.iter().flatten().any(|c| *c == 0) {
                updated = relocate(updated, &features, &counts, nearest, &device)?;
            }
            if stopped.iter().any(|s| *s) {
                let keep = bool_tensor(&stopped, [b, 1, 1], &device).expand([b, k, d]);
                updated = updated.mask_where(keep, centroids.clone());
            }
            let shift = match &tolerance {
                Some(_) => Some(read_f32(
                    (updated.clone() - centroids.clone())
                        .square()
                        .sum_dims(&[1, 2]),
                    "centroid shift",
                )?),
                None => None,
            };
            centroids = updated;
            for frame in 0..b {
                if stopped[frame] {
                    continue;
                }
                iterations[frame] += 1;
                if let (Some(shift), Some(limit)) = (&shift, &tolerance)
                    && shift[frame] as f64 <= limit[frame]
                {
                    stopped[frame] = true;
                }
            }
            if stopped.iter().all(|s| *s) {
                break;
            }
        }

        let (nearest, assignments) =
            squared_distances(&features, &norms, &centroids).min_dim_with_indices(2);
        let inertia = nearest.sum_dim(1).reshape([b]);
        let counts = read_counts(one_hot(assignments.clone(), k, &device).sum_dim(1), b, k)?;
        let assignments = assignments.reshape([b, l]);
        let orders: Vec<Vec<usize>> = counts.iter().map(|c| size_order(c)).collect();
        let mut order_data = Vec::with_capacity(b * k);
        let mut inverse_data = vec![0i64; b * k];
        for (frame, order) in orders.iter().enumerate() {
            for (new, &old) in order.iter().enumerate() {
                order_data.push(old as i64);
                inverse_data[frame * k + old] = new as i64;
            }
        }
        let order = Tensor::<2, Int>::from_data(TensorData::new(order_data, [b, k]), &device);
        let inverse = Tensor::<2, Int>::from_data(TensorData::new(inverse_data, [b, k]), &device);
        let centroids = centroids.gather(1, order.reshape([b, k, 1]).expand([b, k, d]));
        let assignments = inverse.gather(1, assignments);
        let sizes = counts
            .iter()
            .zip(&orders)
            .map(|(c, o)| o.iter().map(|&old| c[old]).collect())
            .collect();
        Ok(Clustering {
            k,
            centroids,
            assignments,
            inertia,
            sizes,
            iterations,
            inertia_trace,
        })
    }

    /// Greedy k-means++ seeding of every frame, `[B, K, d]`.
    fn seed(
        &self,
        features: &Tensor<3>,
        norms: &Tensor<3>,
        device: &Device,
    ) -> Result<Tensor<3>, FactorizationError> {
        let [b, l, d] = features.dims();
        let first = self.draws.first_index(l);
        let first = features.clone().slice([0..b, first..first + 1, 0..d]);
        // Squared distance of every point to its closest chosen center, [B, L].
        let mut closest = squared_distances(features, norms, &first).reshape([b, l]);
        let mut centers = vec![first];
        for trial in &self.draws.trials {
            let n = trial.len();
            let cumulative = closest.clone().cumsum(1);
            let total = cumulative.clone().slice([0..b, l - 1..l]);
            let draws: Vec<f32> = trial.iter().map(|u| *u as f32).collect();
            let thresholds = total * Tensor::<2>::from_data(TensorData::new(draws, [1, n]), device);
            // numpy's searchsorted(side = "left"): the first index whose cumulative potential
            // reaches the threshold, i.e. the number of entries below it.
            let below = cumulative
                .unsqueeze_dim::<3>(1)
                .expand([b, n, l])
                .lower(thresholds.unsqueeze_dim::<3>(2).expand([b, n, l]));
            let candidates = below.int().sum_dim(2).clamp_max(l as i64 - 1);
            let candidates = features.clone().gather(1, candidates.expand([b, n, d]));
            let with_candidate = squared_distances(features, norms, &candidates)
                .min_pair(closest.clone().unsqueeze_dim::<3>(2).expand([b, l, n]));
            let best = with_candidate.clone().sum_dim(1).argmin(2);
            closest = with_candidate
                .gather(2, best.clone().expand([b, l, 1]))
                .reshape([b, l]);
            centers.push(candidates.gather(1, best.expand([b, 1, d])));
        }
        Ok(Tensor::cat(centers, 1))
    }
}

/// `‖z‖² − 2 z·c + ‖c‖²`, clamped at 0 against rounding.
///
/// # Shapes
/// `features` `[B, L, d]`, `norms` `[B, L, 1]`, `centers` `[B, K, d]` → `[B, L, K]`.
fn squared_distances(features: &Tensor<3>, norms: &Tensor<3>, centers: &Tensor<3>) -> Tensor<3> {
    let center_norms = centers.clone().square().sum_dim(2).swap_dims(1, 2);
    let dots = features.clone().matmul(centers.clone().swap_dims(1, 2));
    (norms.clone() - dots * 2.0 + center_norms).clamp_min(0.0)
}

/// Replace the centroids of empty clusters by the points farthest from their centroid.
fn relocate(
    centroids: Tensor<3>,
    features: &Tensor<3>,
    counts: &[Vec<usize>],
    nearest: Tensor<3>,
    device: &Device,
) -> Result<Tensor<3>, FactorizationError> {
    let [b, k, d] = centroids.dims();
    let l = features.dims()[1];
    let distances = read_f32(nearest.reshape([b * l]), "distances")?;
    let mut points = vec![0i64; b * k];
    let mut replace = vec![false; b * k];
    for (frame, counts) in counts.iter().enumerate() {
        let frame_distances: Vec<f64> = distances[frame * l..(frame + 1) * l]
            .iter()
            .map(|v| *v as f64)
            .collect();
        for (cluster, point) in relocations(counts, &frame_distances) {
            points[frame * k + cluster] = point as i64;
            replace[frame * k + cluster] = true;
        }
    }
    let points = Tensor::<2, Int>::from_data(TensorData::new(points, [b, k]), device);
    let seeds = features
        .clone()
        .gather(1, points.reshape([b, k, 1]).expand([b, k, d]));
    let mask = bool_tensor(&replace, [b, k, 1], device).expand([b, k, d]);
    Ok(centroids.mask_where(mask, seeds))
}

/// `[B, L, 1]` cluster indices → `[B, L, K]` float indicators.
fn one_hot(assignments: Tensor<3, Int>, k: usize, device: &Device) -> Tensor<3> {
    let [b, l, _] = assignments.dims();
    let classes = Tensor::<1, Int>::arange(0..k as i64, device)
        .reshape([1, 1, k])
        .expand([b, l, k]);
    assignments.expand([b, l, k]).equal(classes).float()
}

fn bool_tensor(values: &[bool], shape: [usize; 3], device: &Device) -> Tensor<3, Bool> {
    Tensor::<3, Bool>::from_data(TensorData::new(values.to_vec(), shape), device)
}

fn read_f32<const D: usize>(
    tensor: Tensor<D>,
    what: &'static str,
) -> Result<Vec<f32>, FactorizationError> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| FactorizationError::Readback {
            what,
            message: format!("{e:?}"),
        })
}

/// Read a one-element bool tensor. Through an integer: backends store bools differently (the
/// CPU as bytes, wgpu as `u32`), and reading one as native bools fails on the GPU.
fn read_bool(tensor: Tensor<1, Bool>, what: &'static str) -> Result<bool, FactorizationError> {
    let values = tensor
        .int()
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .map_err(|e| FactorizationError::Readback {
            what,
            message: format!("{e:?}"),
        })?;
    Ok(values.first().is_some_and(|v| *v != 0))
}

/// Cluster sizes from a `[B, 1, K]` float count tensor.
fn read_counts(
    counts: Tensor<3>,
    b: usize,
    k: usize,
) -> Result<Vec<Vec<usize>>, FactorizationError> {
    let counts = read_f32(counts.reshape([b * k]), "cluster sizes")?;
    Ok(counts
        .chunks_exact(k)
        .map(|c| c.iter().map(|v| v.round() as usize).collect())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(data: Vec<f32>, shape: [usize; 3]) -> Tensor<3> {
        Tensor::<3>::from_data(TensorData::new(data, shape), &Device::flex())
    }

    #[test]
    fn distances_match_the_direct_formula() {
        let z = frames(vec![0.0, 0.0, 3.0, 4.0, 1.0, 1.0], [1, 3, 2]);
        let c = frames(vec![0.0, 0.0, 1.0, 1.0], [1, 2, 2]);
        let norms = z.clone().square().sum_dim(2);
        let got = read_f32(squared_distances(&z, &norms, &c), "test").unwrap();
        assert_eq!(got, vec![0.0, 2.0, 25.0, 13.0, 2.0, 0.0]);
    }

    #[test]
    fn bad_settings_and_shapes_are_refused() {
        assert!(KMeansConfig::new(0).init().is_err());
        let bad_tol = KMeansConfig {
            tolerance: Some(f64::NAN),
            ..KMeansConfig::new(2)
        };
        assert!(
            bad_tol
                .init()
                .unwrap_err()
                .to_string()
                .contains("tolerance")
        );
        let kmeans = KMeansConfig::new(4).init().unwrap();
        let err = kmeans.forward(frames(vec![0.0; 6], [1, 3, 2])).unwrap_err();
        assert!(err.to_string().contains("[1, 3, 2]"), "{err}");
        let mut nan = vec![0.0; 8];
        nan[5] = f32::INFINITY;
        let err = kmeans.forward(frames(nan, [1, 4, 2])).unwrap_err();
        assert!(matches!(err, FactorizationError::NonFinite(_)), "{err}");
    }
}
