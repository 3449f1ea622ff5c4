//! Bicubic resampling weights exactly as PyTorch's `F.interpolate(mode="bicubic",
//! align_corners=False)` computes them with `size=` given, with and without `antialias`.
//!
//! DINOv2 resizes its trained grid of position embeddings to the input's patch grid. The
//! registers model of transformers uses `antialias=True` (a Pillow-style filter: Keys cubic
//! with a = −0.5, support widened by the downsampling factor, weights renormalized); the plain
//! `Dinov2Model` uses `antialias=False` (Keys a = −0.75, four taps, border taps clamped). burn's
//! `interpolate` reproduces neither, so the weights are built here as dense `[n_out, n_in]`
//! matrices in f64 and applied separably.

/// Which PyTorch bicubic variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bicubic {
    /// `antialias=False`: Keys cubic a = −0.75, taps clamped at the border.
    Plain,
    /// `antialias=True`: Keys cubic a = −0.5, support `2·max(scale, 1)`, renormalized.
    Antialias,
}

fn cubic(x: f64, a: f64) -> f64 {
    let x = x.abs();
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// Resampling matrix `[n_out][n_in]`: `out[i] = Σ_j w[i][j] · in[j]`.
pub fn bicubic_weights(n_in: usize, n_out: usize, mode: Bicubic) -> Vec<Vec<f64>> {
    let scale = n_in as f64 / n_out as f64;
    let mut w = vec![vec![0.0; n_in]; n_out];
    match mode {
        Bicubic::Plain => {
            for (i, row) in w.iter_mut().enumerate() {
                let src = (i as f64 + 0.5) * scale - 0.5;
                let x0 = src.floor();
                let t = src - x0;
                let taps = [
                    cubic(t + 1.0, -0.75),
                    cubic(t, -0.75),
                    cubic(1.0 - t, -0.75),
                    cubic(2.0 - t, -0.75),
                ];
                for (k, weight) in taps.iter().enumerate() {
                    let j = (x0 as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
                    row[j] += weight;
                }
            }
        }
        Bicubic::Antialias => {
            let fscale = scale.max(1.0);
            let support = 2.0 * fscale;
            for (i, row) in w.iter_mut().enumerate() {
                let center = (i as f64 + 0.5) * scale;
                // `int()` truncation as in ATen / Pillow (arguments are non-negative here
                // except `center - support + 0.5`, clamped at 0 right after).
                let lo = ((center - support + 0.5).trunc() as i64).max(0) as usize;
                let hi = ((center + support + 0.5).trunc() as i64).min(n_in as i64) as usize;
                let mut total = 0.0;
                for (j, cell) in row.iter_mut().enumerate().take(hi).skip(lo) {
                    let v = cubic((j as f64 - center + 0.5) / fscale, -0.5);
                    *cell = v;
                    total += v;
                }
                if total != 0.0 {
                    row[lo..hi].iter_mut().for_each(|v| *v /= total);
                }
            }
        }
    }
    w
}

/// Resize a `[h_in, w_in, channels]` grid (row-major) to `[h_out, w_out, channels]`.
pub fn resize_grid(
    grid: &[f32],
    (h_in, w_in): (usize, usize),
    (h_out, w_out): (usize, usize),
    channels: usize,
    mode: Bicubic,
) -> Vec<f32> {
    assert_eq!(grid.len(), h_in * w_in * channels, "grid size");
    let wy = bicubic_weights(h_in, h_out, mode);
    let wx = bicubic_weights(w_in, w_out, mode);
    // Rows first, then columns, in f64.
    let mut tmp = vec![0.0f64; h_out * w_in * channels];
    for (a, wrow) in wy.iter().enumerate() {
        for (i, &wv) in wrow.iter().enumerate() {
            if wv == 0.0 {
                continue;
            }
            let src = &grid[i * w_in * channels..(i + 1) * w_in * channels];
            let dst = &mut tmp[a * w_in * channels..(a + 1) * w_in * channels];
            for (d, s) in dst.iter_mut().zip(src) {
                *d += wv * *s as f64;
            }
        }
    }
    let mut out = vec![0.0f32; h_out * w_out * channels];
    for a in 0..h_out {
        for (b, wcol) in wx.iter().enumerate() {
            let dst = &mut out[(a * w_out + b) * channels..(a * w_out + b + 1) * channels];
            let mut acc = vec![0.0f64; channels];
            for (j, &wv) in wcol.iter().enumerate() {
                if wv == 0.0 {
                    continue;
                }
                let src = &tmp[(a * w_in + j) * channels..(a * w_in + j + 1) * channels];
                for (x, s) in acc.iter_mut().zip(src) {
                    *x += wv * s;
                }
            }
            for (d, x) in dst.iter_mut().zip(acc) {
                *d = x as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_identity_and_rows_sum_to_one() {
        for mode in [Bicubic::Plain, Bicubic::Antialias] {
            let w = bicubic_weights(5, 5, mode);
            for (i, row) in w.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    assert!(
                        (v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12,
                        "{mode:?}"
                    );
                }
            }
            for (n_in, n_out) in [(4, 3), (4, 6), (37, 16), (16, 37)] {
                for row in bicubic_weights(n_in, n_out, mode) {
                    assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn antialias_downsampling_widens_the_support() {
        // 37 -> 16: scale 2.3125, so each output mixes about 2·2·2.3 ≈ 9 inputs.
        let w = bicubic_weights(37, 16, Bicubic::Antialias);
        let taps = w[8].iter().filter(|v| **v != 0.0).count();
        assert!(taps >= 8, "{taps}");
        let plain = bicubic_weights(37, 16, Bicubic::Plain);
        assert!(plain[8].iter().filter(|v| **v != 0.0).count() <= 4);
    }
}
