//! Normalization statistics per feature dimension: min, max, mean, std, q01, q99.

use serde::{Deserialize, Serialize};

/// Statistics of one vector feature, per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    /// Minimum.
    pub min: Vec<f32>,
    /// Maximum.
    pub max: Vec<f32>,
    /// Mean.
    pub mean: Vec<f32>,
    /// Population standard deviation.
    pub std: Vec<f32>,
    /// 1st percentile (linear interpolation, as numpy's default).
    pub q01: Vec<f32>,
    /// 99th percentile.
    pub q99: Vec<f32>,
    /// Frame count.
    pub count: usize,
}

/// Collects rows of a `dim`-wide feature; quantiles need the values, so it keeps them (4 bytes
/// per value: a million frames of a 32-d action is 128 MB).
#[derive(Debug, Clone)]
pub struct StatsAccumulator {
    dim: usize,
    columns: Vec<Vec<f32>>,
}

fn quantile(sorted: &[f32], q: f64) -> f32 {
    if sorted.is_empty() {
        return f32::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    (sorted[lo] as f64 * (1.0 - frac) + sorted[hi] as f64 * frac) as f32
}

impl StatsAccumulator {
    /// An empty accumulator for `dim`-wide rows.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            columns: vec![Vec::new(); dim],
        }
    }

    /// Add rows (`values.len()` must be a multiple of `dim`).
    pub fn push_rows(&mut self, values: &[f32]) {
        debug_assert_eq!(values.len() % self.dim.max(1), 0);
        for row in values.chunks_exact(self.dim) {
            for (c, v) in self.columns.iter_mut().zip(row) {
                c.push(*v);
            }
        }
    }

    /// Final statistics.
    pub fn finish(mut self) -> FeatureStats {
        let count = self.columns.first().map_or(0, Vec::len);
        let mut s = FeatureStats {
            min: Vec::with_capacity(self.dim),
            max: Vec::with_capacity(self.dim),
            mean: Vec::with_capacity(self.dim),
            std: Vec::with_capacity(self.dim),
            q01: Vec::with_capacity(self.dim),
            q99: Vec::with_capacity(self.dim),
            count,
        };
        for column in &mut self.columns {
            column.sort_by(f32::total_cmp);
            let n = column.len().max(1) as f64;
            let mean = column.iter().map(|&v| v as f64).sum::<f64>() / n;
            let var = column
                .iter()
                .map(|&v| (v as f64 - mean).powi(2))
                .sum::<f64>()
                / n;
            s.min.push(column.first().copied().unwrap_or(f32::NAN));
            s.max.push(column.last().copied().unwrap_or(f32::NAN));
            s.mean.push(mean as f32);
            s.std.push(var.sqrt() as f32);
            s.q01.push(quantile(column, 0.01));
            s.q99.push(quantile(column, 0.99));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_values() {
        let mut acc = StatsAccumulator::new(2);
        // Column 0: 0..=100; column 1: constant 5.
        let rows: Vec<f32> = (0..=100).flat_map(|i| [i as f32, 5.0]).collect();
        acc.push_rows(&rows);
        let s = acc.finish();
        assert_eq!(s.count, 101);
        assert_eq!((s.min[0], s.max[0], s.mean[0]), (0.0, 100.0, 50.0));
        assert!((s.std[0] - 29.1548).abs() < 1e-3, "{}", s.std[0]);
        assert_eq!((s.q01[0], s.q99[0]), (1.0, 99.0));
        assert_eq!((s.std[1], s.q01[1], s.q99[1]), (0.0, 5.0, 5.0));
    }
}
