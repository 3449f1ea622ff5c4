//! A plain CPU implementation of exactly the algorithm of [`crate::kmeans`], one frame at a
//! time in f64 on faer matrices. It is the yardstick the tensor version is tested against
//! (same draws, same tie rules), not a fast path: use [`crate::KMeans`] for work.

use faer::Mat;

use crate::{
    FactorizationError, InitDraws, KMeansConfig, default_local_trials, relocations, size_order,
};

/// One frame's clustering.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceClustering {
    /// `K × d`, row-major, largest cluster first.
    pub centroids: Vec<f64>,
    /// Cluster of every point.
    pub assignments: Vec<usize>,
    /// Points per cluster.
    pub sizes: Vec<usize>,
    /// Sum of squared distances to the assigned centroids.
    pub inertia: f64,
    /// Lloyd iterations run.
    pub iterations: usize,
    /// Inertia at the start of each iteration.
    pub inertia_trace: Vec<f64>,
}

/// Cluster every frame of `features` (`[B, L, d]`, row-major).
pub fn kmeans(
    features: &[f32],
    shape: [usize; 3],
    config: &KMeansConfig,
) -> Result<Vec<ReferenceClustering>, FactorizationError> {
    let [b, l, d] = shape;
    if features.len() != b * l * d {
        return Err(FactorizationError::Shape(format!(
            "{} values for features of shape [{b}, {l}, {d}]",
            features.len()
        )));
    }
    if b == 0 || d == 0 || l < config.k {
        return Err(FactorizationError::Shape(format!(
            "features are [{b}, {l}, {d}]: K-means with K = {} needs B >= 1 frames of at least {} points of width >= 1",
            config.k, config.k
        )));
    }
    config.init()?;
    let trials = config
        .local_trials
        .unwrap_or(default_local_trials(config.k));
    let draws = InitDraws::new(config.seed, config.k, trials);
    Ok(features
        .chunks_exact(l * d)
        .map(|frame| {
            let z = Mat::<f64>::from_fn(l, d, |i, j| frame[i * d + j] as f64);
            cluster_frame(&z, config, &draws)
        })
        .collect())
}

fn cluster_frame(z: &Mat<f64>, config: &KMeansConfig, draws: &InitDraws) -> ReferenceClustering {
    let (l, d) = (z.nrows(), z.ncols());
    let k = config.k;
    let norms: Vec<f64> = (0..l)
        .map(|i| (0..d).map(|j| z[(i, j)] * z[(i, j)]).sum())
        .collect();

    // Greedy k-means++.
    let first = draws.first_index(l);
    let mut centers = Mat::<f64>::from_fn(1, d, |_, j| z[(first, j)]);
    let mut closest: Vec<f64> = distances(z, &norms, &centers)
        .col(0)
        .iter()
        .copied()
        .collect();
    for trial in &draws.trials {
        let mut cumulative = Vec::with_capacity(l);
        let mut running = 0.0;
        for c in &closest {
            running += c;
            cumulative.push(running);
        }
        let total = running;
        let candidates: Vec<usize> = trial
            .iter()
            .map(|u| {
                let threshold = u * total;
                cumulative
                    .iter()
                    .filter(|c| **c < threshold)
                    .count()
                    .min(l - 1)
            })
            .collect();
        let candidate_rows = Mat::<f64>::from_fn(candidates.len(), d, |r, j| z[(candidates[r], j)]);
        let dist = distances(z, &norms, &candidate_rows);
        let mut best: Option<(f64, usize)> = None;
        for t in 0..candidates.len() {
            let potential: f64 = (0..l).map(|i| dist[(i, t)].min(closest[i])).sum();
            if best.is_none_or(|(p, _)| potential < p) {
                best = Some((potential, t));
            }
        }
        let (_, t) = best.expect("at least one candidate");
        for (i, c) in closest.iter_mut().enumerate() {
            *c = c.min(dist[(i, t)]);
        }
        let grown = Mat::<f64>::from_fn(centers.nrows() + 1, d, |r, j| {
            if r < centers.nrows() {
                centers[(r, j)]
            } else {
                z[(candidates[t], j)]
            }
        });
        centers = grown;
    }

    let limit = config.tolerance.map(|tol| {
        let mean_var: f64 = (0..d)
            .map(|j| {
                let mean = (0..l).map(|i| z[(i, j)]).sum::<f64>() / l as f64;
                (0..l).map(|i| (z[(i, j)] - mean).powi(2)).sum::<f64>() / l as f64
            })
            .sum::<f64>()
            / d as f64;
        tol * mean_var
    });
    let mut inertia_trace = Vec::new();
    let mut iterations = 0;
    for _ in 0..config.iters {
        let (assignments, nearest) = assign(z, &norms, &centers);
        inertia_trace.push(nearest.iter().sum());
        let mut counts = vec![0usize; k];
        let mut sums = Mat::<f64>::zeros(k, d);
        for (i, &a) in assignments.iter().enumerate() {
            counts[a] += 1;
            for j in 0..d {
                sums[(a, j)] += z[(i, j)];
            }
        }
        let mut updated = Mat::<f64>::from_fn(k, d, |c, j| sums[(c, j)] / counts[c].max(1) as f64);
        for (cluster, point) in relocations(&counts, &nearest) {
            for j in 0..d {
                updated[(cluster, j)] = z[(point, j)];
            }
        }
        let shift: f64 = (0..k)
            .flat_map(|c| (0..d).map(move |j| (c, j)))
            .map(|(c, j)| (updated[(c, j)] - centers[(c, j)]).powi(2))
            .sum();
        centers = updated;
        iterations += 1;
        if limit.is_some_and(|limit| shift <= limit) {
            break;
        }
    }

    let (assignments, nearest) = assign(z, &norms, &centers);
    let mut counts = vec![0usize; k];
    for &a in &assignments {
        counts[a] += 1;
    }
    let order = size_order(&counts);
    let mut inverse = vec![0usize; k];
    for (new, &old) in order.iter().enumerate() {
        inverse[old] = new;
    }
    ReferenceClustering {
        centroids: order
            .iter()
            .flat_map(|&old| (0..d).map(move |j| (old, j)))
            .map(|(old, j)| centers[(old, j)])
            .collect(),
        assignments: assignments.iter().map(|a| inverse[*a]).collect(),
        sizes: order.iter().map(|&old| counts[old]).collect(),
        inertia: nearest.iter().sum(),
        iterations,
        inertia_trace,
    }
}

/// `L × K` squared distances `‖z‖² − 2 z·c + ‖c‖²`, clamped at 0.
fn distances(z: &Mat<f64>, norms: &[f64], centers: &Mat<f64>) -> Mat<f64> {
    let dots = z * centers.transpose();
    let center_norms: Vec<f64> = (0..centers.nrows())
        .map(|r| (0..centers.ncols()).map(|j| centers[(r, j)].powi(2)).sum())
        .collect();
    Mat::from_fn(z.nrows(), centers.nrows(), |i, c| {
        (norms[i] - 2.0 * dots[(i, c)] + center_norms[c]).max(0.0)
    })
}

/// Nearest center of every point (lowest index on ties) and its squared distance.
fn assign(z: &Mat<f64>, norms: &[f64], centers: &Mat<f64>) -> (Vec<usize>, Vec<f64>) {
    let dist = distances(z, norms, centers);
    (0..z.nrows())
        .map(|i| {
            let mut best = (0, dist[(i, 0)]);
            for c in 1..centers.nrows() {
                if dist[(i, c)] < best.1 {
                    best = (c, dist[(i, c)]);
                }
            }
            best
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_pairs_are_split_exactly() {
        let z = [0.0, 0.0, 0.2, 0.0, 4.0, 4.0, 4.0, 4.2];
        let out = kmeans(&z, [1, 4, 2], &KMeansConfig::new(2)).unwrap();
        let c = &out[0];
        // f32 inputs: 0.2 is not exact.
        assert!((c.inertia - 0.04).abs() < 1e-6, "{}", c.inertia);
        assert_eq!(c.sizes, vec![2, 2]);
        assert_eq!(c.assignments[0], c.assignments[1]);
        assert_ne!(c.assignments[0], c.assignments[2]);
    }

    #[test]
    fn mismatched_lengths_are_refused() {
        let err = kmeans(&[0.0; 5], [1, 3, 2], &KMeansConfig::new(1)).unwrap_err();
        assert!(err.to_string().contains("5 values"), "{err}");
    }
}
