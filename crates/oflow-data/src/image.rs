//! PNG encoding and decoding of RGB8 frames.

use std::io::Cursor;

/// A decoded RGB8 image, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes.
    pub rgb: Vec<u8>,
}

/// Encode RGB8 pixels as PNG (fast compression: datasets are written once per frame).
pub fn encode_png(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, String> {
    if rgb.len() != (width * height * 3) as usize {
        return Err(format!(
            "expected {} bytes for a {width}x{height} RGB image, got {}",
            width * height * 3,
            rgb.len()
        ));
    }
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().map_err(|e| e.to_string())?;
    writer.write_image_data(rgb).map_err(|e| e.to_string())?;
    writer.finish().map_err(|e| e.to_string())?;
    Ok(out)
}

/// Decode a PNG to RGB8; gray, gray+alpha, RGBA, palette and 16-bit images are converted
/// (alpha is dropped).
pub fn decode_png(bytes: &[u8]) -> Result<RgbImage, String> {
    if !bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        let head: Vec<u8> = bytes.iter().take(8).copied().collect();
        return Err(format!("missing PNG signature (starts with {head:02x?})"));
    }
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| e.to_string())?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| "image too large".to_string())?;
    let mut buf = vec![0; size];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width, info.height);
    let pixels = (w * h) as usize;
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf.chunks_exact(2).flat_map(|p| [p[0]; 3]).collect(),
        png::ColorType::Indexed => return Err("palette image was not expanded".into()),
    };
    if rgb.len() != pixels * 3 {
        return Err(format!(
            "decoded {} bytes, expected {}",
            rgb.len(),
            pixels * 3
        ));
    }
    Ok(RgbImage {
        width: w,
        height: h,
        rgb,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_refusals() {
        let rgb: Vec<u8> = (0..5 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let png = encode_png(5, 3, &rgb).unwrap();
        let back = decode_png(&png).unwrap();
        assert_eq!((back.width, back.height), (5, 3));
        assert_eq!(back.rgb, rgb);
        assert!(encode_png(5, 3, &rgb[1..]).is_err());
        let err = decode_png(b"not a png").unwrap_err();
        assert!(err.contains("signature"), "{err}");
        assert!(decode_png(&png[..png.len() / 2]).is_err());
    }
}
