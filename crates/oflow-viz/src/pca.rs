//! Principal component analysis of feature vectors (faer's symmetric eigensolver on the
//! covariance), and the usual "first three components as RGB" rendering of patch features.

use faer::{Mat, Side};

use crate::VizError;

/// A fitted PCA: mean and the leading principal axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Pca {
    dim: usize,
    mean: Vec<f64>,
    /// `components[k]` is the k-th axis (unit length, `dim` values), largest variance first.
    components: Vec<Vec<f64>>,
    /// Variance along each axis.
    variances: Vec<f64>,
    total_variance: f64,
}

impl Pca {
    /// Fit `components` axes to `data`, `n × dim` row-major. Axis signs are fixed (the
    /// largest-magnitude entry is positive) so figures do not flip between runs.
    pub fn fit(data: &[f32], dim: usize, components: usize) -> Result<Self, VizError> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(VizError::Shape(format!(
                "PCA input of {} values is not a whole number of {dim}-dimensional rows",
                data.len()
            )));
        }
        let n = data.len() / dim;
        if n < 2 || components == 0 || components > dim {
            return Err(VizError::Shape(format!(
                "PCA of {n} rows of width {dim} into {components} components: need at least 2 rows and 1..={dim} components"
            )));
        }
        let mut mean = vec![0f64; dim];
        for row in data.chunks_exact(dim) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += *v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let centered = Mat::<f64>::from_fn(n, dim, |i, j| data[i * dim + j] as f64 - mean[j]);
        let covariance = centered.transpose() * &centered * (1.0 / (n - 1) as f64);
        let eigen = covariance
            .self_adjoint_eigen(Side::Lower)
            .map_err(|e| VizError::Numeric(format!("eigendecomposition failed: {e:?}")))?;
        let (values, vectors) = (eigen.S(), eigen.U());
        // Eigenvalues come in nondecreasing order: read the last `components` backwards.
        let mut axes = Vec::with_capacity(components);
        let mut variances = Vec::with_capacity(components);
        for k in 0..components {
            let col = dim - 1 - k;
            let mut axis: Vec<f64> = (0..dim).map(|i| vectors[(i, col)]).collect();
            let pivot = axis
                .iter()
                .copied()
                .fold(0.0f64, |a, v| if v.abs() > a.abs() { v } else { a });
            if pivot < 0.0 {
                axis.iter_mut().for_each(|v| *v = -*v);
            }
            axes.push(axis);
            variances.push(values[col].max(0.0));
        }
        let total_variance = (0..dim).map(|i| values[i].max(0.0)).sum();
        Ok(Self {
            dim,
            mean,
            components: axes,
            variances,
            total_variance,
        })
    }

    /// Number of axes kept.
    pub fn len(&self) -> usize {
        self.components.len()
    }

    /// Whether no axes are kept (never true for a fitted PCA).
    pub fn is_empty(&self) -> bool {
        self.components.is_empty()
    }

    /// The k-th principal axis.
    pub fn component(&self, k: usize) -> &[f64] {
        &self.components[k]
    }

    /// Fraction of the total variance along each kept axis.
    pub fn explained_variance_ratio(&self) -> Vec<f64> {
        self.variances
            .iter()
            .map(|v| v / self.total_variance.max(f64::MIN_POSITIVE))
            .collect()
    }

    /// Coordinates of `data` (`n × dim`) on the kept axes: `n × len()` row-major.
    pub fn project(&self, data: &[f32]) -> Result<Vec<f32>, VizError> {
        if !data.len().is_multiple_of(self.dim) {
            return Err(VizError::Shape(format!(
                "cannot project {} values onto a PCA of width {}",
                data.len(),
                self.dim
            )));
        }
        let mut out = Vec::with_capacity(data.len() / self.dim * self.len());
        for row in data.chunks_exact(self.dim) {
            for axis in &self.components {
                let dot: f64 = row
                    .iter()
                    .zip(&self.mean)
                    .zip(axis)
                    .map(|((v, m), a)| (*v as f64 - m) * a)
                    .sum();
                out.push(dot as f32);
            }
        }
        Ok(out)
    }
}

/// Maps 3-component PCA coordinates to RGB with one fixed range per channel, so several
/// images (ground truth and prediction) share colors.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbRange {
    low: [f32; 3],
    high: [f32; 3],
}

impl RgbRange {
    /// Range from the 1st to the 99th percentile of each component of `projected`
    /// (`n × 3`), so a few outlier patches do not wash out the map.
    pub fn fit(projected: &[f32]) -> Self {
        let mut low = [0f32; 3];
        let mut high = [1f32; 3];
        for c in 0..3 {
            let mut values: Vec<f32> = projected.iter().skip(c).step_by(3).copied().collect();
            if values.is_empty() {
                continue;
            }
            values.sort_by(f32::total_cmp);
            let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
            low[c] = at(0.01);
            high[c] = at(0.99);
        }
        Self { low, high }
    }

    /// One RGB color per row of `projected` (`n × 3`).
    pub fn colors(&self, projected: &[f32]) -> Vec<[u8; 3]> {
        projected
            .chunks_exact(3)
            .map(|p| {
                let mut rgb = [0u8; 3];
                for c in 0..3 {
                    let span = (self.high[c] - self.low[c]).max(f32::EPSILON);
                    let x = ((p[c] - self.low[c]) / span).clamp(0.0, 1.0);
                    rgb[c] = (x * 255.0).round() as u8;
                }
                rgb
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a known plane in 5-D with tiny noise: PCA must recover the plane.
    #[test]
    fn recovers_known_axes_and_variances() {
        let a = [0.6f32, 0.8, 0.0, 0.0, 0.0];
        let b = [0.0f32, 0.0, 0.0, 1.0, 0.0];
        let mut data = Vec::new();
        let mut state = 1u64;
        let mut noise = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f32 / (1u64 << 31) as f32 - 0.5) * 1e-3
        };
        for i in 0..200 {
            let s = (i as f32 * 0.37).sin() * 3.0;
            let t = (i as f32 * 1.13).cos();
            for j in 0..5 {
                data.push(1.0 + s * a[j] + t * b[j] + noise());
            }
        }
        let pca = Pca::fit(&data, 5, 3).unwrap();
        let dot = |u: &[f64], v: &[f32]| u.iter().zip(v).map(|(x, y)| x * *y as f64).sum::<f64>();
        assert!(dot(pca.component(0), &a).abs() > 0.999);
        assert!(dot(pca.component(1), &b).abs() > 0.999);
        let ratio = pca.explained_variance_ratio();
        assert!(
            ratio[0] > ratio[1] && ratio[0] + ratio[1] > 0.9999,
            "{ratio:?}"
        );
        assert!(ratio[2] < 1e-4);
        // Projections are centered: their mean is zero.
        let projected = pca.project(&data).unwrap();
        let mean0: f32 = projected.iter().step_by(3).sum::<f32>() / 200.0;
        assert!(mean0.abs() < 1e-4);
        // Deterministic signs: the pivot entry of each axis is positive.
        for k in 0..3 {
            let axis = pca.component(k);
            let pivot = axis
                .iter()
                .copied()
                .fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m });
            assert!(pivot > 0.0);
        }
    }

    #[test]
    fn bad_shapes_are_refused() {
        assert!(Pca::fit(&[1.0, 2.0, 3.0], 2, 1).is_err());
        assert!(
            Pca::fit(&[1.0, 2.0], 2, 1)
                .unwrap_err()
                .to_string()
                .contains("at least 2 rows")
        );
        assert!(Pca::fit(&[1.0; 8], 2, 3).is_err());
    }

    #[test]
    fn colors_span_the_percentile_range() {
        let projected: Vec<f32> = (0..300).map(|i| (i % 100) as f32).collect();
        let range = RgbRange::fit(&projected);
        let colors = range.colors(&projected);
        let reds: Vec<u8> = colors.iter().map(|c| c[0]).collect();
        assert_eq!(*reds.iter().min().unwrap(), 0);
        assert_eq!(*reds.iter().max().unwrap(), 255);
    }
}
