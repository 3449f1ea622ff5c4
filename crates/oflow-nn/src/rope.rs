//! Rotary position embeddings over several axes (3D for video tokens: frame, row, column).
//!
//! The head dimension is split into one even-sized segment per axis (FAR splits 64 as
//! 16 + 24 + 24). Within a segment of size `s`, dimension `j < s/2` is rotated together with
//! `j + s/2` by the angle `pos·θ^(−2j/s)` (the "rotate half" layout). Rotations preserve dot
//! products up to the relative position, so cached keys stay valid as new frames arrive.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Rotary embedding settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeConfig {
    /// Dimensions per axis (each even); their sum is the head dimension.
    pub axes: Vec<usize>,
    /// Base θ of the frequencies (default 10000).
    pub theta: f64,
}

/// Precomputed rotation for a fixed list of token positions.
#[derive(Debug, Clone)]
pub struct RopeTables {
    cos: Tensor<2>,
    sin: Tensor<2>,
    /// `x·rotate_half` puts `−x[j + s/2]` at `j` and `x[j − s/2]` at `j + s/2` per segment.
    rotate_half: Tensor<2>,
}

impl RopeConfig {
    /// Head dimension covered.
    pub fn head_dim(&self) -> usize {
        self.axes.iter().sum()
    }

    /// Tables for tokens at `positions` (one coordinate per axis each).
    pub fn tables(&self, positions: &[Vec<usize>], device: &Device) -> RopeTables {
        let hd = self.head_dim();
        let mut cos = Vec::with_capacity(positions.len() * hd);
        let mut sin = Vec::with_capacity(positions.len() * hd);
        for pos in positions {
            assert_eq!(pos.len(), self.axes.len(), "one coordinate per RoPE axis");
            for (&s, &p) in self.axes.iter().zip(pos) {
                let half = s / 2;
                for j in 0..s {
                    let i = j % half;
                    let angle = p as f64 * self.theta.powf(-2.0 * i as f64 / s as f64);
                    cos.push(angle.cos() as f32);
                    sin.push(angle.sin() as f32);
                }
            }
        }
        let mut rot = vec![0f32; hd * hd];
        let mut offset = 0;
        for &s in &self.axes {
            let half = s / 2;
            for j in 0..half {
                // out[j] = −x[j + half]; out[j + half] = x[j]  (row = input index, col = output)
                rot[(offset + j + half) * hd + offset + j] = -1.0;
                rot[(offset + j) * hd + offset + j + half] = 1.0;
            }
            offset += s;
        }
        let n = positions.len();
        RopeTables {
            cos: Tensor::from_data(TensorData::new(cos, [n, hd]), device),
            sin: Tensor::from_data(TensorData::new(sin, [n, hd]), device),
            rotate_half: Tensor::from_data(TensorData::new(rot, [hd, hd]), device),
        }
    }
}

/// Positions of video tokens `(frame, row, col)`, frame-major then row-major, for frames
/// `first_frame..first_frame + frames`.
pub fn video_positions(
    first_frame: usize,
    frames: usize,
    rows: usize,
    cols: usize,
) -> Vec<Vec<usize>> {
    let mut out = Vec::with_capacity(frames * rows * cols);
    for f in first_frame..first_frame + frames {
        for r in 0..rows {
            for c in 0..cols {
                out.push(vec![f, r, c]);
            }
        }
    }
    out
}

impl RopeTables {
    /// Rotate queries or keys.
    ///
    /// # Shapes
    /// `x`: `[B, H, T, head_dim]` with T the number of positions of the tables.
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, h, t, hd] = x.dims();
        let rotated = x
            .clone()
            .reshape([b * h * t, hd])
            .matmul(self.rotate_half.clone())
            .reshape([b, h, t, hd]);
        x * self.cos.clone().unsqueeze::<4>() + rotated * self.sin.clone().unsqueeze::<4>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// q·k after rotation depends only on the position difference.
    #[test]
    fn scores_depend_on_relative_position_only() {
        let device = Device::flex();
        let config = RopeConfig {
            axes: vec![4, 6, 6],
            theta: 10000.0,
        };
        let q = Tensor::<4>::random([1, 1, 1, 16], Distribution::Normal(0.0, 1.0), &device);
        let k = Tensor::<4>::random([1, 1, 1, 16], Distribution::Normal(0.0, 1.0), &device);
        let score = |pq: Vec<usize>, pk: Vec<usize>| {
            let rq = config.tables(&[pq], &device).apply(q.clone());
            let rk = config.tables(&[pk], &device).apply(k.clone());
            (rq * rk).sum().into_scalar::<f32>()
        };
        let a = score(vec![3, 1, 2], vec![1, 0, 5]);
        let b = score(vec![7, 4, 2], vec![5, 3, 5]);
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        let c = score(vec![3, 1, 2], vec![2, 0, 5]);
        assert!((a - c).abs() > 1e-3, "a different offset changes the score");
        // Position zero is the identity; norms are preserved everywhere.
        let x0 = config.tables(&[vec![0, 0, 0]], &device).apply(q.clone());
        assert!((x0 - q.clone()).abs().max().into_scalar::<f32>() < 1e-6);
        let x = config.tables(&[vec![9, 2, 11]], &device).apply(q.clone());
        let (n1, n2) = (
            x.square().sum().into_scalar::<f32>(),
            q.square().sum().into_scalar::<f32>(),
        );
        assert!((n1 - n2).abs() < 1e-4);
    }

    #[test]
    fn video_positions_are_frame_then_row_major() {
        let p = video_positions(2, 2, 1, 2);
        assert_eq!(
            p,
            vec![vec![2, 0, 0], vec![2, 0, 1], vec![3, 0, 0], vec![3, 0, 1]]
        );
    }
}
