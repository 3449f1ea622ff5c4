//! The training-free fallback encoder: each 14×14 RGB patch, scaled to [−1, 1], is projected
//! to `dim` features by a fixed Gaussian matrix drawn from a seed. It has no learned weights,
//! so the embedded demo can run where no DINOv2 checkpoint is available; it is **not** DINOv2
//! and every report that uses it must say so ([`PixelPatchEncoder::LABEL`]).

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::EncoderError;

/// Settings of the fallback encoder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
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
        }
    }
}

/// Fixed random projection of pixel patches.
#[derive(Debug, Clone)]
pub struct PixelPatchEncoder {
    config: PixelPatchConfig,
    /// `[3·P², dim]`, entries N(0, 1/(3·P²)).
    projection: Tensor<2>,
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
            projection,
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
        Ok(patches
            .matmul(self.projection.clone())
            .reshape([b, gh * gw, self.config.dim]))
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
        let a: Vec<f32> = enc.projection.clone().into_data().try_to_vec().unwrap();
        let b: Vec<f32> = again.projection.clone().into_data().try_to_vec().unwrap();
        assert_eq!(a, b);
        let other = PixelPatchConfig {
            seed: 1,
            ..Default::default()
        }
        .init(&device)
        .unwrap();
        let c: Vec<f32> = other.projection.into_data().try_to_vec().unwrap();
        assert_ne!(a, c);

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
}
