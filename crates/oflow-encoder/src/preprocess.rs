//! Image preprocessing equal to Hugging Face's `BitImageProcessor` (PIL backend) as DINOv2
//! checkpoints configure it: resize the shortest edge to 256 with Pillow's BICUBIC filter on
//! 8-bit pixels, center-crop 224×224, rescale by 1/255, normalize with the ImageNet mean/std.
//!
//! The resize reproduces Pillow's fixed-point arithmetic (22-bit weights, a horizontal pass
//! into an 8-bit intermediate image, then a vertical pass), so it matches Pillow bit for bit
//! rather than approximately: a float resize rounded once at the end differs by up to 16
//! levels on hard edges.

use serde::{Deserialize, Serialize};

/// Preprocessing settings (defaults: the DINOv2 hub `preprocessor_config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreprocessConfig {
    /// Resize so the shorter side has this many pixels (`size.shortest_edge`); 0 skips it.
    pub shortest_edge: u32,
    /// Center crop `[height, width]`; `[0, 0]` skips it.
    pub crop: [u32; 2],
    /// Per-channel mean subtracted after rescaling to [0, 1].
    pub mean: [f32; 3],
    /// Per-channel standard deviation divided by.
    pub std: [f32; 3],
    /// Whether to apply `mean`/`std` (false leaves values in [0, 1]).
    pub normalize: bool,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        Self {
            shortest_edge: 256,
            crop: [224, 224],
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            normalize: true,
        }
    }
}

/// A borrowed RGB8 image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, Copy)]
pub struct RgbRef<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes.
    pub data: &'a [u8],
}

/// Errors from preprocessing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PreprocessError {
    /// The pixel buffer does not match the declared size.
    #[error("image buffer has {found} bytes, expected {expected} for {width}x{height} RGB")]
    BadBuffer {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// `width * height * 3`.
        expected: usize,
        /// Actual length.
        found: usize,
    },
    /// The image is smaller than the crop after resizing.
    #[error("image of {width}x{height} after resizing is smaller than the {crop_w}x{crop_h} crop")]
    TooSmall {
        /// Width after resizing.
        width: u32,
        /// Height after resizing.
        height: u32,
        /// Crop width.
        crop_w: u32,
        /// Crop height.
        crop_h: u32,
    },
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic_filter(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: per output index, the first input
/// index and the fixed-point weights.
fn coefficients(n_in: usize, n_out: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = n_in as f64 / n_out as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    (0..n_out)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(n_in as i64) as usize;
            let weights: Vec<f64> = (lo..hi)
                .map(|j| bicubic_filter((j as f64 - center + 0.5) / filterscale))
                .collect();
            let total: f64 = weights.iter().sum();
            let fixed = weights
                .iter()
                .map(|w| {
                    let w = if total != 0.0 { w / total } else { *w };
                    let v = w * (1u32 << PRECISION_BITS) as f64;
                    // C's (int) truncation after ±0.5: round half away from zero.
                    (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i32
                })
                .collect();
            (lo, fixed)
        })
        .collect()
}

fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resize RGB8 with Pillow's BICUBIC filter, bit-exact with `Image.resize((w, h), BICUBIC)`.
pub fn resize_bicubic(
    image: RgbRef<'_>,
    width: u32,
    height: u32,
) -> Result<Vec<u8>, PreprocessError> {
    check(image)?;
    let (w_in, h_in) = (image.width as usize, image.height as usize);
    let (w_out, h_out) = (width as usize, height as usize);
    let round = 1i32 << (PRECISION_BITS - 1);
    // Horizontal pass (skipped when the width is unchanged), into 8-bit.
    let horizontal: Vec<u8> = if w_out == w_in {
        image.data.to_vec()
    } else {
        let coeffs = coefficients(w_in, w_out);
        let mut out = vec![0u8; h_in * w_out * 3];
        for y in 0..h_in {
            let row = &image.data[y * w_in * 3..(y + 1) * w_in * 3];
            for (x, (lo, k)) in coeffs.iter().enumerate() {
                for c in 0..3 {
                    let mut acc = round;
                    for (t, kv) in k.iter().enumerate() {
                        acc += row[(lo + t) * 3 + c] as i32 * kv;
                    }
                    out[(y * w_out + x) * 3 + c] = clip8(acc);
                }
            }
        }
        out
    };
    if h_out == h_in {
        return Ok(horizontal);
    }
    let coeffs = coefficients(h_in, h_out);
    let mut out = vec![0u8; h_out * w_out * 3];
    for (y, (lo, k)) in coeffs.iter().enumerate() {
        for x in 0..w_out * 3 {
            let mut acc = round;
            for (t, kv) in k.iter().enumerate() {
                acc += horizontal[(lo + t) * w_out * 3 + x] as i32 * kv;
            }
            out[y * w_out * 3 + x] = clip8(acc);
        }
    }
    Ok(out)
}

fn check(image: RgbRef<'_>) -> Result<(), PreprocessError> {
    let expected = image.width as usize * image.height as usize * 3;
    if image.data.len() != expected {
        return Err(PreprocessError::BadBuffer {
            width: image.width,
            height: image.height,
            expected,
            found: image.data.len(),
        });
    }
    Ok(())
}

/// Output size of the shortest-edge resize, as transformers computes it: the long side is
/// `int(edge · long / short)` (truncated).
pub fn shortest_edge_size(width: u32, height: u32, edge: u32) -> (u32, u32) {
    let (short, long) = if width <= height {
        (width, height)
    } else {
        (height, width)
    };
    let new_long = (edge as f64 * long as f64 / short as f64) as u32;
    if width <= height {
        (edge, new_long)
    } else {
        (new_long, edge)
    }
}

impl PreprocessConfig {
    /// The 8-bit image after resize and crop, `[height, width, 3]`.
    pub fn resize_and_crop(
        &self,
        image: RgbRef<'_>,
    ) -> Result<(u32, u32, Vec<u8>), PreprocessError> {
        check(image)?;
        let (mut w, mut h, mut data) = (image.width, image.height, image.data.to_vec());
        if self.shortest_edge > 0 {
            let (nw, nh) = shortest_edge_size(w, h, self.shortest_edge);
            data = resize_bicubic(
                RgbRef {
                    width: w,
                    height: h,
                    data: &data,
                },
                nw,
                nh,
            )?;
            (w, h) = (nw, nh);
        }
        let [ch, cw] = self.crop;
        if ch > 0 && cw > 0 {
            if w < cw || h < ch {
                return Err(PreprocessError::TooSmall {
                    width: w,
                    height: h,
                    crop_w: cw,
                    crop_h: ch,
                });
            }
            let (top, left) = ((h - ch) / 2, (w - cw) / 2);
            let mut out = Vec::with_capacity((ch * cw * 3) as usize);
            for y in top..top + ch {
                let start = ((y * w + left) * 3) as usize;
                out.extend_from_slice(&data[start..start + (cw * 3) as usize]);
            }
            (w, h, data) = (cw, ch, out);
        }
        Ok((w, h, data))
    }

    /// `pixel_values` of one image, channel-first `[3, H, W]`, as f32.
    pub fn pixel_values(&self, image: RgbRef<'_>) -> Result<(u32, u32, Vec<f32>), PreprocessError> {
        let (w, h, data) = self.resize_and_crop(image)?;
        let plane = (w * h) as usize;
        let mut out = vec![0f32; 3 * plane];
        let inv = 1.0f64 / 255.0;
        for (p, px) in data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                // Rescale in f64 then cast (numpy's `astype(float64) * (1/255)`), normalize in f32.
                let x = (px[c] as f64 * inv) as f32;
                out[c * plane + p] = if self.normalize {
                    (x - self.mean[c]) / self.std[c]
                } else {
                    x
                };
            }
        }
        Ok((w, h, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shortest_edge_truncates_like_transformers() {
        assert_eq!(shortest_edge_size(432, 320, 256), (345, 256));
        assert_eq!(shortest_edge_size(640, 480, 256), (341, 256));
        assert_eq!(shortest_edge_size(150, 212, 256), (256, 361));
    }

    #[test]
    fn constant_image_stays_constant_and_bad_buffers_are_refused() {
        let data = vec![77u8; 10 * 7 * 3];
        let out = resize_bicubic(
            RgbRef {
                width: 10,
                height: 7,
                data: &data,
            },
            23,
            4,
        )
        .unwrap();
        assert!(out.iter().all(|&v| v == 77));
        let err = resize_bicubic(
            RgbRef {
                width: 10,
                height: 7,
                data: &data[1..],
            },
            5,
            5,
        )
        .unwrap_err();
        assert!(err.to_string().contains("expected 210"), "{err}");
    }
}
