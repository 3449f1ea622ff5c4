//! The training-free fallback encoder: each 14×14 RGB patch, scaled to [−1, 1], is projected
//! to `dim` features by a fixed Gaussian matrix drawn from a seed. It has no learned weights,
//! so the embedded demo can run where no DINOv2 checkpoint is available; it is **not** DINOv2
//! and every report that uses it must say so ([`PixelPatchEncoder::LABEL`]).
//!
//! A projection of colors alone says nothing about where a patch is, while ViT features
//! (DINOv2's, the VL backbone's) carry their position embedding: a policy cannot localize an
//! object from position-free tokens, and the mean of a K-means cluster would say which
//! colors an object has but not where it is. `position_dim > 0` appends a fixed 2-D
//! sinusoidal encoding of each patch's row and column, the fallback's counterpart of a ViT
//! position embedding.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::EncoderError;

/// Settings of the fallback encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixelPatchConfig {
    /// Patch side in pixels (14 matches DINOv2's grid).
    #[serde(default = "default_patch")]
    pub patch: usize,
    /// Feature width.
    #[serde(default = "default_dim")]
    pub dim: usize,
    /// Seed of the random projection.
    #[serde(default)]
    pub seed: u64,
    /// Width of the appended 2-D sinusoidal position encoding (a multiple of 4; default 0:
    /// none). Output width is `dim + position_dim`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub position_dim: usize,
    /// Amplitude of the position code (default 1). Below 1, K-means on the features splits by
    /// color before it splits by place, so clusters follow objects rather than image regions.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub position_scale: f32,
    /// Cells per patch side for mean-color features (default 0: the random projection). With
    /// `cells = n` a patch's features are the mean RGB (in [−1, 1]) of each of its `n × n`
    /// cells, so `dim` must be `3·n²`: a few-pixel object shifts its cell's color the same way
    /// wherever it sits, which a 16-wide random projection of 588 pixels scrambles.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub cells: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}
fn one() -> f32 {
    1.0
}
fn is_one(v: &f32) -> bool {
    *v == 1.0
}

fn default_patch() -> usize {
    14
}
fn default_dim() -> usize {
    64
}

impl Default for PixelPatchConfig {
    fn default() -> Self {
        Self {
            patch: default_patch(),
            dim: default_dim(),
            seed: 0,
            position_dim: 0,
            position_scale: 1.0,
            cells: 0,
        }
    }
}

/// Fixed random projection of pixel patches.
#[derive(Debug, Clone)]
pub struct PixelPatchEncoder {
    config: PixelPatchConfig,
    /// `[3·P², dim]`, entries N(0, 1/(3·P²)); none with `cells > 0`, whose features are
    /// mean colors.
    projection: Option<Tensor<2>>,
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl PixelPatchConfig {
    /// Build the encoder; the projection is a pure function of the seed (platform-independent
    /// integer RNG and Box-Muller in f64).
    pub fn init(&self, device: &Device) -> Result<PixelPatchEncoder, EncoderError> {
        if self.patch == 0 || self.dim == 0 {
            return Err(EncoderError::Config(format!(
                "pixel-patch encoder: patch ({}) and dim ({}) must be at least 1",
                self.patch, self.dim
            )));
        }
        if !self.position_scale.is_finite() || self.position_scale < 0.0 {
            return Err(EncoderError::Config(format!(
                "pixel-patch encoder: position_scale = {} must be finite and >= 0",
                self.position_scale
            )));
        }
        if !self.position_dim.is_multiple_of(4) {
            return Err(EncoderError::Config(format!(
                "pixel-patch encoder: position_dim = {} must be a multiple of 4 (sin and cos per axis)",
                self.position_dim
            )));
        }
        if self.cells > 0
            && (!self.patch.is_multiple_of(self.cells) || self.dim != 3 * self.cells * self.cells)
        {
            return Err(EncoderError::Config(format!(
                "pixel-patch encoder: cells = {} needs a patch side divisible by it (patch = {}) and dim = 3·cells² = {} (dim = {})",
                self.cells,
                self.patch,
                3 * self.cells * self.cells,
                self.dim
            )));
        }
        if self.cells > 0 {
            return Ok(PixelPatchEncoder {
                config: self.clone(),
                projection: None,
            });
        }
        let fan_in = 3 * self.patch * self.patch;
        let mut state = self.seed;
        let std = (1.0 / fan_in as f64).sqrt();
        let values: Vec<f32> = (0..fan_in * self.dim)
            .map(|_| {
                let u1 = ((splitmix(&mut state) >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
                let u2 = (splitmix(&mut state) >> 11) as f64 / (1u64 << 53) as f64;
                ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos() * std) as f32
            })
            .collect();
        let projection = Tensor::from_data(TensorData::new(values, [fan_in, self.dim]), device);
        Ok(PixelPatchEncoder {
            config: self.clone(),
            projection: Some(projection),
        })
    }
}

impl PixelPatchEncoder {
    /// How reports name this encoder.
    pub const LABEL: &'static str = "pixel-patch (training-free fallback, not DINOv2)";

    /// The settings.
    pub fn config(&self) -> &PixelPatchConfig {
        &self.config
    }

    /// Feature width of the output: `dim + position_dim`.
    pub fn output_dim(&self) -> usize {
        self.config.dim + self.config.position_dim
    }

    /// Patch features, row-major over the grid.
    ///
    /// # Shapes
    /// - `pixels`: `[B, 3, H, W]` in [0, 1], H and W multiples of the patch size
    /// - output: `[B, (H/P)·(W/P), dim]`
    pub fn forward(&self, pixels: Tensor<4>) -> Result<Tensor<3>, EncoderError> {
        let [b, c, h, w] = pixels.dims();
        let p = self.config.patch;
        if c != 3 || h % p != 0 || w % p != 0 || h == 0 || w == 0 {
            return Err(EncoderError::InputSize {
                height: h,
                width: w,
                patch: p,
            });
        }
        let (gh, gw) = (h / p, w / p);
        let patches = (pixels * 2.0 - 1.0)
            .reshape([b, c, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b * gh * gw, c * p * p]);
        let colors = match &self.projection {
            Some(projection) => {
                patches
                    .matmul(projection.clone())
                    .reshape([b, gh * gw, self.config.dim])
            }
            None => {
                let n = self.config.cells;
                patches
                    .reshape([b * gh * gw, c, n, p / n, n, p / n])
                    .mean_dim(5)
                    .mean_dim(3)
                    .reshape([b, gh * gw, self.config.dim])
            }
        };
        if self.config.position_dim == 0 {
            return Ok(colors);
        }
        let position = Tensor::<3>::from_data(
            TensorData::new(
                oflow_nn::embedding::grid_place_code(
                    gh,
                    gw,
                    self.config.position_dim,
                    self.config.position_scale as f64,
                ),
                [1, gh * gw, self.config.position_dim],
            ),
            &colors.device(),
        )
        .expand([b, gh * gw, self.config.position_dim]);
        Ok(Tensor::cat(vec![colors, position], 2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_patch_local() {
        let device = Device::flex();
        let enc = PixelPatchConfig::default().init(&device).unwrap();
        let again = PixelPatchConfig::default().init(&device).unwrap();
        let matrix = |e: &PixelPatchEncoder| -> Vec<f32> {
            e.projection
                .clone()
                .unwrap()
                .into_data()
                .try_to_vec()
                .unwrap()
        };
        let (a, b) = (matrix(&enc), matrix(&again));
        assert_eq!(a, b);
        let other = PixelPatchConfig {
            seed: 1,
            ..Default::default()
        }
        .init(&device)
        .unwrap();
        assert_ne!(a, matrix(&other));

        // Changing one pixel changes exactly one patch's features.
        let mut img = vec![0.5f32; 3 * 28 * 42];
        let x = Tensor::<4>::from_data(TensorData::new(img.clone(), [1, 3, 28, 42]), &device);
        img[20 * 42 + 30] = 1.0; // channel 0, row 20, col 30: patch (1, 2)
        let y = Tensor::<4>::from_data(TensorData::new(img, [1, 3, 28, 42]), &device);
        let fx: Vec<f32> = enc.forward(x).unwrap().into_data().try_to_vec().unwrap();
        let fy: Vec<f32> = enc.forward(y).unwrap().into_data().try_to_vec().unwrap();
        let changed: Vec<usize> = (0..6)
            .filter(|t| (0..64).any(|k| fx[t * 64 + k] != fy[t * 64 + k]))
            .collect();
        assert_eq!(changed, vec![5]);
        assert!(enc.forward(Tensor::zeros([1, 3, 20, 28], &device)).is_err());
    }

    #[test]
    fn position_encoding_is_appended_and_tells_patches_apart() {
        let device = Device::flex();
        let config = PixelPatchConfig {
            patch: 2,
            dim: 3,
            seed: 0,
            position_dim: 8,
            position_scale: 1.0,
            cells: 0,
        };
        let enc = config.init(&device).unwrap();
        assert_eq!(enc.output_dim(), 11);
        // A uniform image: the color features are equal everywhere, the positions are not.
        let out: Vec<f32> = enc
            .forward(Tensor::ones([2, 3, 4, 6], &device))
            .unwrap()
            .into_data()
            .try_to_vec()
            .unwrap();
        assert_eq!(out.len(), 2 * 6 * 11);
        let token = |b: usize, t: usize| &out[(b * 6 + t) * 11..(b * 6 + t + 1) * 11];
        for t in 0..6 {
            assert_eq!(token(0, t)[..3], token(0, 0)[..3]);
            assert_eq!(
                token(0, t),
                token(1, t),
                "the same for every image of a batch"
            );
            for u in 0..t {
                assert_ne!(token(0, t)[3..], token(0, u)[3..], "patches {t} and {u}");
            }
        }
        // Row 0, column 1 of a 2x3 grid: x = 0.25 for the row, 0.5 for the column.
        let p = &token(0, 1)[3..];
        let pi = std::f32::consts::PI;
        let want = [
            (pi * 0.25).sin(),
            (pi * 0.25).cos(),
            (2.0 * pi * 0.25).sin(),
            (2.0 * pi * 0.25).cos(),
            (pi * 0.5).sin(),
            (pi * 0.5).cos(),
            (2.0 * pi * 0.5).sin(),
            (2.0 * pi * 0.5).cos(),
        ];
        for (g, w) in p.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{p:?}");
        }
        // The default adds nothing and keeps the identity of existing caches.
        let plain = serde_json::to_string(&PixelPatchConfig::default()).unwrap();
        assert!(!plain.contains("position_dim"), "{plain}");
        let bad = PixelPatchConfig {
            position_dim: 6,
            ..config
        };
        assert!(
            bad.init(&device)
                .unwrap_err()
                .to_string()
                .contains("multiple of 4")
        );
    }

    #[test]
    fn mean_color_cells_average_each_cell() {
        let device = Device::flex();
        let config = PixelPatchConfig {
            patch: 4,
            dim: 12,
            cells: 2,
            ..Default::default()
        };
        let enc = config.init(&device).unwrap();
        assert!(enc.projection.is_none(), "mean colors draw no projection");
        // One 4×8 image (two patches); channel 0 of pixel (row 1, col 6) is 1, the rest 0.5.
        let mut img = vec![0.5f32; 3 * 4 * 8];
        img[8 + 6] = 1.0;
        let x = Tensor::<4>::from_data(TensorData::new(img, [1, 3, 4, 8]), &device);
        let out: Vec<f32> = enc.forward(x).unwrap().into_data().try_to_vec().unwrap();
        assert_eq!(out.len(), 2 * 12);
        // Pixels map to [−1, 1]: 0.5 → 0; the bright pixel is one of the 4 of cell (0, 1) of
        // patch 1, channel 0, so that cell's mean is 1/4 and every other feature is 0.
        let mut want = vec![0f32; 24];
        want[12 + 1] = 0.25;
        for (g, w) in out.iter().zip(&want) {
            assert!((g - w).abs() < 1e-6, "{out:?}");
        }
        let bad = PixelPatchConfig { dim: 10, ..config };
        let err = bad.init(&device).unwrap_err().to_string();
        assert!(err.contains("dim = 3·cells² = 12 (dim = 10)"), "{err}");
    }
}
