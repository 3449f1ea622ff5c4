//! Writing camera streams as AV1 in MP4: RGB → YUV 4:2:0 (BT.601, limited range, the
//! colour space LeRobot's untagged streams are read in), AV1 encoding with `rav1e` (pure
//! Rust, one thread, deterministic), and a plain (unfragmented) MP4 with one video track.
//!
//! The file is written as frames arrive: `ftyp`, then the `mdat` box grows, and
//! [`Av1Mp4Writer::finish`] patches its size and appends the sample table (`moov`). A file
//! that was not finished has no `moov` and is refused by readers, never misread.
//!
//! This module knows nothing of datasets; [`crate::DatasetWriter`] decides where the files go
//! and which frame starts an episode.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use rav1e::prelude::{
    ChromaSampling, Config, Context, EncoderConfig, EncoderStatus, FrameParameters, FrameType,
    FrameTypeOverride, PixelRange, Rational, SpeedSettings,
};

use crate::error::DataError;

/// AV1 encoder settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Av1Options {
    /// rav1e quantizer, 0 (finest) to 255; default 80: on the simulator's frames it costs
    /// 1.5 dB of mean PSNR beyond what 4:2:0 chroma itself loses (36.0 against 37.5 dB;
    /// docs/BENCHMARKS.md), at a quarter of quantizer 0's size.
    pub quantizer: u8,
    /// rav1e speed preset, 0 (slowest) to 10; default 10.
    pub speed: u8,
    /// At most this many frames between keyframes; default 2 (LeRobot's `g = 2`, so any
    /// frame decodes after at most one other).
    pub keyframe_interval: u32,
}

impl Default for Av1Options {
    fn default() -> Self {
        Self {
            quantizer: 80,
            speed: 10,
            keyframe_interval: 2,
        }
    }
}

/// One encoded sample in the file.
struct Sample {
    size: u32,
    sync: bool,
}

/// An MP4 file being written, one AV1 track.
pub struct Av1Mp4Writer {
    path: PathBuf,
    file: BufWriter<File>,
    width: u32,
    height: u32,
    fps: u32,
    context: Context<u8>,
    mdat_start: u64,
    written: u64,
    samples: Vec<Sample>,
    frames_sent: u64,
}

impl std::fmt::Debug for Av1Mp4Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Av1Mp4Writer")
            .field("path", &self.path)
            .field("frames", &self.frames_sent)
            .finish_non_exhaustive()
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DataError + '_ {
    move |source| DataError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// BT.601 limited-range YUV 4:2:0 planes of an RGB8 image; chroma from each 2 × 2 block's mean.
pub fn rgb_to_yuv420(width: u32, height: u32, rgb: &[u8]) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let (w, h) = (width as usize, height as usize);
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let mut y = vec![0u8; w * h];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        let (r, g, b) = (px[0] as i32, px[1] as i32, px[2] as i32);
        y[i] = (((66 * r + 129 * g + 25 * b + 128) >> 8) + 16) as u8;
    }
    let mut u = vec![0u8; cw * ch];
    let mut v = vec![0u8; cw * ch];
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut r, mut g, mut b, mut n) = (0i32, 0i32, 0i32, 0i32);
            for yy in 2 * cy..(2 * cy + 2).min(h) {
                for xx in 2 * cx..(2 * cx + 2).min(w) {
                    let p = (yy * w + xx) * 3;
                    r += rgb[p] as i32;
                    g += rgb[p + 1] as i32;
                    b += rgb[p + 2] as i32;
                    n += 1;
                }
            }
            let (r, g, b) = ((r + n / 2) / n, (g + n / 2) / n, (b + n / 2) / n);
            u[cy * cw + cx] = (((-38 * r - 74 * g + 112 * b + 128) >> 8) + 128) as u8;
            v[cy * cw + cx] = (((112 * r - 94 * g - 18 * b + 128) >> 8) + 128) as u8;
        }
    }
    (y, u, v)
}

impl Av1Mp4Writer {
    /// Start `path` (created or truncated) for `width × height` frames at `fps`.
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
        fps: u32,
        options: Av1Options,
    ) -> Result<Self, DataError> {
        if width < 2 || height < 2 || !width.is_multiple_of(2) || !height.is_multiple_of(2) {
            return Err(DataError::Invalid(format!(
                "{}: AV1 4:2:0 video needs an even width and height of at least 2, got {width}x{height}",
                path.display()
            )));
        }
        if fps == 0 || options.keyframe_interval == 0 {
            return Err(DataError::Invalid(format!(
                "{}: fps ({fps}) and keyframe_interval ({}) must be at least 1",
                path.display(),
                options.keyframe_interval
            )));
        }
        let encoder = EncoderConfig {
            width: width as usize,
            height: height as usize,
            time_base: Rational::new(1, u64::from(fps)),
            bit_depth: 8,
            chroma_sampling: ChromaSampling::Cs420,
            pixel_range: PixelRange::Limited,
            min_key_frame_interval: 0,
            max_key_frame_interval: u64::from(options.keyframe_interval),
            // No frame reordering: one shown frame per sample, in order.
            low_latency: true,
            quantizer: options.quantizer as usize,
            min_quantizer: 0,
            speed_settings: SpeedSettings::from_preset(options.speed.min(10)),
            ..Default::default()
        };
        let context: Context<u8> = Config::new()
            .with_encoder_config(encoder)
            .with_threads(1)
            .new_context()
            .map_err(|e| DataError::Invalid(format!("{}: AV1 encoder: {e}", path.display())))?;
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        let mut file = BufWriter::new(File::create(path).map_err(io_err(path))?);
        let mut head = Vec::new();
        boxed(&mut head, b"ftyp", |b| {
            b.extend_from_slice(b"isom");
            b.extend_from_slice(&0x200u32.to_be_bytes());
            for brand in [b"isom", b"iso6", b"av01", b"mp41"] {
                b.extend_from_slice(brand);
            }
        });
        let mdat_start = head.len() as u64;
        // A 64-bit mdat header; its size is patched by finish().
        head.extend_from_slice(&1u32.to_be_bytes());
        head.extend_from_slice(b"mdat");
        head.extend_from_slice(&0u64.to_be_bytes());
        file.write_all(&head).map_err(io_err(path))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            width,
            height,
            fps,
            context,
            mdat_start,
            written: 0,
            samples: Vec::new(),
            frames_sent: 0,
        })
    }

    /// Encode one RGB8 frame; `keyframe` forces a keyframe (an episode's first frame).
    pub fn push_rgb(&mut self, rgb: &[u8], keyframe: bool) -> Result<(), DataError> {
        let want = (self.width * self.height * 3) as usize;
        if rgb.len() != want {
            return Err(DataError::Invalid(format!(
                "{}: frame {} has {} bytes, expected {want} ({}x{} RGB)",
                self.path.display(),
                self.frames_sent,
                rgb.len(),
                self.width,
                self.height
            )));
        }
        let (y, u, v) = rgb_to_yuv420(self.width, self.height, rgb);
        let mut frame = self.context.new_frame();
        let (w, cw) = (self.width as usize, self.width.div_ceil(2) as usize);
        frame.planes[0].copy_from_raw_u8(&y, w, 1);
        frame.planes[1].copy_from_raw_u8(&u, cw, 1);
        frame.planes[2].copy_from_raw_u8(&v, cw, 1);
        let params = FrameParameters {
            frame_type_override: if keyframe {
                FrameTypeOverride::Key
            } else {
                FrameTypeOverride::No
            },
            ..Default::default()
        };
        self.context
            .send_frame((frame, params))
            .map_err(|e| self.encoder_error(e))?;
        self.frames_sent += 1;
        self.drain()
    }

    fn encoder_error(&self, e: EncoderStatus) -> DataError {
        DataError::Invalid(format!(
            "{}: AV1 encoder failed at frame {}: {e}",
            self.path.display(),
            self.frames_sent
        ))
    }

    fn drain(&mut self) -> Result<(), DataError> {
        loop {
            match self.context.receive_packet() {
                Ok(packet) => {
                    let data = strip_temporal_delimiter(&packet.data);
                    self.file.write_all(data).map_err(io_err(&self.path))?;
                    self.written += data.len() as u64;
                    self.samples.push(Sample {
                        size: data.len() as u32,
                        sync: packet.frame_type == FrameType::KEY,
                    });
                }
                Err(EncoderStatus::Encoded) => continue,
                Err(EncoderStatus::NeedMoreData | EncoderStatus::LimitReached) => return Ok(()),
                Err(e) => return Err(self.encoder_error(e)),
            }
        }
    }

    /// Frames pushed so far.
    pub fn frames(&self) -> u64 {
        self.frames_sent
    }

    /// Duration (s) of the frames pushed so far.
    pub fn duration_s(&self) -> f64 {
        self.frames_sent as f64 / self.fps as f64
    }

    /// Bytes of encoded video so far.
    pub fn bytes(&self) -> u64 {
        self.written
    }

    /// Flush the encoder, write the sample table and close the file.
    pub fn finish(mut self) -> Result<PathBuf, DataError> {
        self.context.flush();
        self.drain()?;
        if self.samples.len() as u64 != self.frames_sent {
            return Err(DataError::Invalid(format!(
                "{}: the AV1 encoder gave {} packets for {} frames",
                self.path.display(),
                self.samples.len(),
                self.frames_sent
            )));
        }
        let av1c = self.context.container_sequence_header();
        let moov = self.moov(&av1c);
        let path = self.path.clone();
        self.file.write_all(&moov).map_err(io_err(&path))?;
        let mdat_size = 16 + self.written;
        self.file
            .seek(SeekFrom::Start(self.mdat_start + 8))
            .and_then(|_| self.file.write_all(&mdat_size.to_be_bytes()))
            .and_then(|_| self.file.flush())
            .map_err(io_err(&path))?;
        self.file.get_ref().sync_all().map_err(io_err(&path))?;
        Ok(path)
    }

    fn moov(&self, av1c: &[u8]) -> Vec<u8> {
        let n = self.samples.len() as u32;
        // Media time in 1/(1000 fps) s: a frame lasts 1000 units, timestamps are exact.
        let timescale = self.fps * 1000;
        let media_duration = n * 1000;
        let movie_duration = (u64::from(n) * 1000 / u64::from(self.fps)) as u32;
        let (w, h) = (self.width, self.height);
        let mut out = Vec::new();
        boxed(&mut out, b"moov", |moov| {
            full_box(moov, b"mvhd", 0, 0, |b| {
                put32(b, &[0, 0, 1000, movie_duration, 0x0001_0000]);
                b.extend_from_slice(&0x0100u16.to_be_bytes());
                b.extend_from_slice(&[0; 10]);
                unity_matrix(b);
                b.extend_from_slice(&[0; 24]);
                put32(b, &[2]);
            });
            boxed(moov, b"trak", |trak| {
                full_box(trak, b"tkhd", 0, 3, |b| {
                    put32(b, &[0, 0, 1, 0, movie_duration, 0, 0]);
                    b.extend_from_slice(&[0; 8]); // layer, alternate group, volume, reserved
                    unity_matrix(b);
                    put32(b, &[w << 16, h << 16]);
                });
                boxed(trak, b"mdia", |mdia| {
                    full_box(mdia, b"mdhd", 0, 0, |b| {
                        put32(b, &[0, 0, timescale, media_duration]);
                        b.extend_from_slice(&0x55C4u16.to_be_bytes()); // "und"
                        b.extend_from_slice(&[0; 2]);
                    });
                    full_box(mdia, b"hdlr", 0, 0, |b| {
                        put32(b, &[0]);
                        b.extend_from_slice(b"vide");
                        b.extend_from_slice(&[0; 12]);
                        b.extend_from_slice(b"VideoHandler\0");
                    });
                    boxed(mdia, b"minf", |minf| {
                        full_box(minf, b"vmhd", 0, 1, |b| b.extend_from_slice(&[0; 8]));
                        boxed(minf, b"dinf", |dinf| {
                            full_box(dinf, b"dref", 0, 0, |b| {
                                put32(b, &[1]);
                                full_box(b, b"url ", 0, 1, |_| {});
                            });
                        });
                        boxed(minf, b"stbl", |stbl| self.stbl(stbl, av1c));
                    });
                });
            });
        });
        out
    }

    fn stbl(&self, stbl: &mut Vec<u8>, av1c: &[u8]) {
        let (w, h) = (self.width as u16, self.height as u16);
        let n = self.samples.len() as u32;
        full_box(stbl, b"stsd", 0, 0, |b| {
            put32(b, &[1]);
            boxed(b, b"av01", |e| {
                e.extend_from_slice(&[0; 6]);
                e.extend_from_slice(&1u16.to_be_bytes()); // data reference index
                e.extend_from_slice(&[0; 16]);
                e.extend_from_slice(&w.to_be_bytes());
                e.extend_from_slice(&h.to_be_bytes());
                put32(e, &[0x0048_0000, 0x0048_0000, 0]);
                e.extend_from_slice(&1u16.to_be_bytes()); // frame count
                let mut name = [0u8; 32];
                let label = b"oflow AV1";
                name[0] = label.len() as u8;
                name[1..=label.len()].copy_from_slice(label);
                e.extend_from_slice(&name);
                e.extend_from_slice(&0x0018u16.to_be_bytes());
                e.extend_from_slice(&0xFFFFu16.to_be_bytes());
                boxed(e, b"av1C", |c| c.extend_from_slice(av1c));
            });
        });
        full_box(stbl, b"stts", 0, 0, |b| put32(b, &[1, n, 1000]));
        full_box(stbl, b"stss", 0, 0, |b| {
            let sync: Vec<u32> = (1..=n)
                .filter(|&i| self.samples[i as usize - 1].sync)
                .collect();
            put32(b, &[sync.len() as u32]);
            put32(b, &sync);
        });
        // All samples in one chunk, right after the mdat header.
        full_box(stbl, b"stsc", 0, 0, |b| put32(b, &[1, 1, n, 1]));
        full_box(stbl, b"stsz", 0, 0, |b| {
            put32(b, &[0, n]);
            let sizes: Vec<u32> = self.samples.iter().map(|s| s.size).collect();
            put32(b, &sizes);
        });
        full_box(stbl, b"co64", 0, 0, |b| {
            put32(b, &[1]);
            b.extend_from_slice(&(self.mdat_start + 16).to_be_bytes());
        });
    }
}

/// AV1-in-ISOBMFF samples carry no temporal delimiter OBU; rav1e's packets start with one.
fn strip_temporal_delimiter(data: &[u8]) -> &[u8] {
    // OBU header: type 2 (temporal delimiter), has_size_field, size 0.
    data.strip_prefix(&[0x12, 0x00]).unwrap_or(data)
}

fn put32(out: &mut Vec<u8>, values: &[u32]) {
    for v in values {
        out.extend_from_slice(&v.to_be_bytes());
    }
}

fn unity_matrix(out: &mut Vec<u8>) {
    put32(
        out,
        &[0x0001_0000, 0, 0, 0, 0x0001_0000, 0, 0, 0, 0x4000_0000],
    );
}

fn boxed(out: &mut Vec<u8>, kind: &[u8; 4], body: impl FnOnce(&mut Vec<u8>)) {
    let start = out.len();
    out.extend_from_slice(&[0; 4]);
    out.extend_from_slice(kind);
    body(out);
    let size = (out.len() - start) as u32;
    out[start..start + 4].copy_from_slice(&size.to_be_bytes());
}

fn full_box(
    out: &mut Vec<u8>,
    kind: &[u8; 4],
    version: u8,
    flags: u32,
    body: impl FnOnce(&mut Vec<u8>),
) {
    boxed(out, kind, |b| {
        b.extend_from_slice(&((u32::from(version) << 24) | flags).to_be_bytes());
        body(b);
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::video::VideoReader;

    fn scene(w: u32, h: u32, f: u32) -> Vec<u8> {
        let mut rgb = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                // Moves 2 px a frame: edges stay on the 2 x 2 chroma grid, so 4:2:0 itself
                // costs little and the PSNR measures the codec.
                let inside = (x + 2 * f) % w < 12 && (20..32).contains(&y);
                rgb.extend_from_slice(&if inside {
                    [210, 40, 40]
                } else {
                    [(60 + x) as u8, (90 + y) as u8, 120]
                });
            }
        }
        rgb
    }

    fn psnr(a: &[u8], b: &[u8]) -> f64 {
        let mse = a
            .iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
    }

    #[test]
    fn written_files_decode_to_the_frames_with_their_timestamps_and_keyframes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v/cam.mp4");
        let (w, h) = (64, 48);
        let mut writer = Av1Mp4Writer::create(&path, w, h, 10, Av1Options::default()).unwrap();
        let frames: Vec<Vec<u8>> = (0..7).map(|f| scene(w, h, f)).collect();
        for (f, rgb) in frames.iter().enumerate() {
            // An "episode" starts at frame 3, off the 2-frame keyframe grid.
            writer.push_rgb(rgb, f == 0 || f == 3).unwrap();
        }
        assert!(writer.push_rgb(&frames[0][1..], false).is_err());
        writer.finish().unwrap();
        let mut reader = VideoReader::open(&path).unwrap();
        assert_eq!(
            (reader.width(), reader.height(), reader.frame_count()),
            (w, h, 7)
        );
        for (f, t) in reader.timestamps().iter().enumerate() {
            assert!((t - f as f64 / 10.0).abs() < 1e-12, "{f}: {t}");
        }
        let mut worst = f64::INFINITY;
        for (f, rgb) in frames.iter().enumerate() {
            worst = worst.min(psnr(&reader.frame_rgb(f).unwrap().rgb, rgb));
        }
        assert!(worst > 35.0, "PSNR {worst:.1} dB");
        // The forced keyframe lets frame 3 decode without frames 0-2.
        let direct = VideoReader::open(&path).unwrap().frame_yuv(3).unwrap();
        assert_eq!(direct, reader.frame_yuv(3).unwrap());
    }

    #[test]
    fn odd_sizes_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let e = Av1Mp4Writer::create(&dir.path().join("a.mp4"), 15, 8, 10, Av1Options::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("even width and height") && e.contains("15x8"),
            "{e}"
        );
    }

    #[test]
    fn rgb_to_yuv_inverts_the_decoder_on_grey_and_primaries() {
        for rgb in [
            [0u8, 0, 0],
            [255, 255, 255],
            [128, 128, 128],
            [255, 0, 0],
            [0, 0, 255],
        ] {
            let image: Vec<u8> = rgb.iter().copied().cycle().take(2 * 2 * 3).collect();
            let (y, u, v) = rgb_to_yuv420(2, 2, &image);
            let frame = crate::video::YuvFrame {
                width: 2,
                height: 2,
                layout: crate::video::ChromaLayout::I420,
                matrix: crate::video::ColorMatrix::Bt601,
                full_range: false,
                y,
                u,
                v,
            };
            let back = frame.to_rgb().rgb;
            for (a, b) in back[..3].iter().zip(rgb) {
                assert!(a.abs_diff(b) <= 2, "{rgb:?} -> {:?}", &back[..3]);
            }
        }
    }
}
