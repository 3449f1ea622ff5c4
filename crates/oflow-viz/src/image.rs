//! RGB canvases for figures: patch-grid maps, nearest-neighbour upscaling, grids of panels
//! and PNG encoding.

use crate::VizError;

/// An RGB8 image, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A uniformly colored image.
    pub fn filled(width: usize, height: usize, color: [u8; 3]) -> Self {
        Self {
            width,
            height,
            rgb: color.repeat(width * height),
        }
    }

    /// Wrap RGB bytes, checking their count.
    pub fn from_rgb(width: usize, height: usize, rgb: Vec<u8>) -> Result<Self, VizError> {
        if rgb.len() != width * height * 3 {
            return Err(VizError::Shape(format!(
                "{} bytes for a {width}x{height} RGB image, expected {}",
                rgb.len(),
                width * height * 3
            )));
        }
        Ok(Self { width, height, rgb })
    }

    /// One pixel per patch: `colors` row-major over a `rows × cols` grid.
    pub fn from_patch_colors(
        rows: usize,
        cols: usize,
        colors: &[[u8; 3]],
    ) -> Result<Self, VizError> {
        if colors.len() != rows * cols {
            return Err(VizError::Shape(format!(
                "{} patch colors for a {rows}x{cols} grid",
                colors.len()
            )));
        }
        Ok(Self {
            width: cols,
            height: rows,
            rgb: colors.iter().flatten().copied().collect(),
        })
    }

    /// Nearest-neighbour resize (patch maps stay blocky, as they should).
    pub fn resize_nearest(&self, width: usize, height: usize) -> Self {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            let sy = y * self.height / height.max(1);
            for x in 0..width {
                let sx = x * self.width / width.max(1);
                let p = (sy * self.width + sx) * 3;
                rgb.extend_from_slice(&self.rgb[p..p + 3]);
            }
        }
        Self { width, height, rgb }
    }

    /// Copy `other` with its top-left corner at (x, y), clipped to this image.
    pub fn blit(&mut self, other: &Image, x: usize, y: usize) {
        for row in 0..other.height.min(self.height.saturating_sub(y)) {
            let n = other.width.min(self.width.saturating_sub(x));
            let dst = ((y + row) * self.width + x) * 3;
            let src = row * other.width * 3;
            self.rgb[dst..dst + n * 3].copy_from_slice(&other.rgb[src..src + n * 3]);
        }
    }

    /// Encode as PNG.
    pub fn to_png(&self) -> Result<Vec<u8>, VizError> {
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .map_err(|e| VizError::Encode(e.to_string()))?;
        writer
            .write_image_data(&self.rgb)
            .map_err(|e| VizError::Encode(e.to_string()))?;
        writer
            .finish()
            .map_err(|e| VizError::Encode(e.to_string()))?;
        Ok(out)
    }
}

/// Twelve well-separated colors for categorical maps such as cluster labels (Tableau 10 plus
/// olive and cyan); [`categorical`] cycles through them.
pub const CATEGORICAL: [[u8; 3]; 12] = [
    [78, 121, 167],
    [242, 142, 43],
    [225, 87, 89],
    [118, 183, 178],
    [89, 161, 79],
    [237, 201, 72],
    [176, 122, 161],
    [255, 157, 167],
    [156, 117, 95],
    [186, 176, 172],
    [188, 189, 34],
    [23, 190, 207],
];

/// The color of category `i` (cycling after 12).
pub fn categorical(i: usize) -> [u8; 3] {
    CATEGORICAL[i % CATEGORICAL.len()]
}

impl Image {
    /// `(1 − alpha)·self + alpha·over`, pixel by pixel; both images must have the same size.
    pub fn blend(&self, over: &Image, alpha: f32) -> Result<Image, VizError> {
        if (self.width, self.height) != (over.width, over.height) {
            return Err(VizError::Shape(format!(
                "blending a {}x{} image over a {}x{} one",
                over.width, over.height, self.width, self.height
            )));
        }
        let alpha = alpha.clamp(0.0, 1.0);
        let rgb = self
            .rgb
            .iter()
            .zip(&over.rgb)
            .map(|(a, b)| ((1.0 - alpha) * *a as f32 + alpha * *b as f32).round() as u8)
            .collect();
        Ok(Image {
            width: self.width,
            height: self.height,
            rgb,
        })
    }
}

/// Lay panels out in rows (each row left to right) with `gap` pixels of `background`
/// between and around them. Rows may have different lengths and panels different sizes.
pub fn panel_grid(rows: &[Vec<Image>], gap: usize, background: [u8; 3]) -> Image {
    let row_heights: Vec<usize> = rows
        .iter()
        .map(|r| r.iter().map(|p| p.height).max().unwrap_or(0))
        .collect();
    let width = rows
        .iter()
        .map(|r| r.iter().map(|p| p.width + gap).sum::<usize>() + gap)
        .max()
        .unwrap_or(gap);
    let height = row_heights.iter().map(|h| h + gap).sum::<usize>() + gap;
    let mut canvas = Image::filled(width, height, background);
    let mut y = gap;
    for (row, h) in rows.iter().zip(&row_heights) {
        let mut x = gap;
        for panel in row {
            canvas.blit(panel, x, y);
            x += panel.width + gap;
        }
        y += h + gap;
    }
    canvas
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blending_mixes_and_checks_sizes() {
        let black = Image::filled(2, 1, [0, 0, 0]);
        let white = Image::filled(2, 1, [255, 255, 255]);
        assert_eq!(black.blend(&white, 0.5).unwrap().rgb, vec![128; 6]);
        assert_eq!(black.blend(&white, 0.0).unwrap(), black);
        assert!(black.blend(&Image::filled(1, 1, [0, 0, 0]), 0.5).is_err());
        assert_eq!(categorical(13), CATEGORICAL[1]);
    }

    #[test]
    fn patch_maps_upscale_blockwise_and_grids_place_panels() {
        let map = Image::from_patch_colors(1, 2, &[[255, 0, 0], [0, 0, 255]]).unwrap();
        let big = map.resize_nearest(4, 2);
        assert_eq!(&big.rgb[0..3], &[255, 0, 0]);
        assert_eq!(&big.rgb[3 * 3..3 * 4], &[0, 0, 255]);
        let grid = panel_grid(&[vec![big.clone(), big.clone()], vec![big]], 1, [9, 9, 9]);
        assert_eq!((grid.width, grid.height), (1 + 5 + 5, 1 + 3 + 3));
        assert_eq!(&grid.rgb[0..3], &[9, 9, 9]);
        let at =
            |x: usize, y: usize| &grid.rgb[(y * grid.width + x) * 3..(y * grid.width + x) * 3 + 3];
        assert_eq!(at(1, 1), &[255, 0, 0]);
        assert_eq!(at(6, 1), &[255, 0, 0]);
        assert_eq!(at(4, 4), &[0, 0, 255]);
        assert!(grid.to_png().unwrap().starts_with(b"\x89PNG"));
        assert!(Image::from_rgb(2, 2, vec![0; 5]).is_err());
    }
}
