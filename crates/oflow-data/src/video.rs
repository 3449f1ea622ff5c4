//! MP4 camera streams: demultiplexing (`re_mp4`), AV1 decoding (`re_rav1d`, a Rust port of
//! dav1d) and the YUV → RGB conversion LeRobot's decoders apply.
//!
//! A [`VideoReader`] opens one MP4 file, reads its sample table (not its media data) and
//! decodes frames on demand: asking for frames in order decodes each once, and a jump back,
//! or past the next keyframe, restarts from the nearest keyframe before the frame asked for,
//! never from the start of the file. Timestamps follow the container's edit list (the first
//! non-empty edit, and a leading empty edit as a delay), as FFmpeg presents them.
//!
//! Colour: streams that do not name their matrix (LeRobot's do not) are BT.601, limited
//! range; a stream tagged BT.709 or BT.2020 uses that matrix, and a full-range flag full
//! range. Chroma is taken from the nearest sample (no interpolation), as FFmpeg's unscaled
//! `yuv420p → rgb24` path does.
//!
//! AV1 at 8 bits per sample is decoded in Rust. H.264 and HEVC are decoded by FFmpeg's
//! libavcodec when the `ffmpeg` feature is on (module `video_ffmpeg`, behind the same
//! sample-by-sample interface), and refused naming the feature when it is off; other
//! codecs are refused by name.
//! This module knows nothing of datasets: [`crate::LeRobotDataset`] maps parquet timestamps
//! to frames.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use re_mp4::{Mp4, StsdBoxContent, TrackKind};
use re_rav1d::dav1d;

use crate::image::RgbImage;

/// Why a video could not be read or decoded (the caller adds the file, episode and camera).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct VideoError(pub String);

fn err<T>(message: impl Into<String>) -> Result<T, VideoError> {
    Err(VideoError(message.into()))
}

/// How chroma is subsampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChromaLayout {
    /// Chroma at half width and half height (`yuv420p`).
    I420,
    /// Chroma at half width (`yuv422p`).
    I422,
    /// Chroma at full size (`yuv444p`).
    I444,
    /// No chroma (`gray`).
    I400,
}

impl ChromaLayout {
    /// Chroma plane size for a `width × height` frame (rounded up, as codecs do).
    pub fn chroma_size(self, width: u32, height: u32) -> (u32, u32) {
        match self {
            ChromaLayout::I420 => (width.div_ceil(2), height.div_ceil(2)),
            ChromaLayout::I422 => (width.div_ceil(2), height),
            ChromaLayout::I444 => (width, height),
            ChromaLayout::I400 => (0, 0),
        }
    }

    fn shifts(self) -> (u32, u32) {
        match self {
            ChromaLayout::I420 => (1, 1),
            ChromaLayout::I422 => (1, 0),
            ChromaLayout::I444 | ChromaLayout::I400 => (0, 0),
        }
    }
}

/// The YUV → RGB matrix of a stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorMatrix {
    /// ITU-R BT.601 (also what untagged streams get).
    Bt601,
    /// ITU-R BT.709.
    Bt709,
    /// ITU-R BT.2020, non-constant luminance.
    Bt2020,
}

impl ColorMatrix {
    fn kr_kb(self) -> (f64, f64) {
        match self {
            ColorMatrix::Bt601 => (0.299, 0.114),
            ColorMatrix::Bt709 => (0.2126, 0.0722),
            ColorMatrix::Bt2020 => (0.2627, 0.0593),
        }
    }
}

/// One decoded frame: tight planes (no row padding), 8 bits per sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct YuvFrame {
    /// Luma width.
    pub width: u32,
    /// Luma height.
    pub height: u32,
    /// Chroma subsampling.
    pub layout: ChromaLayout,
    /// The matrix the stream names (BT.601 when it names none).
    pub matrix: ColorMatrix,
    /// Whether samples span 0–255 instead of 16–235 / 16–240.
    pub full_range: bool,
    /// `height × width` luma samples.
    pub y: Vec<u8>,
    /// Cb plane ([`ChromaLayout::chroma_size`]); empty for [`ChromaLayout::I400`].
    pub u: Vec<u8>,
    /// Cr plane; empty for [`ChromaLayout::I400`].
    pub v: Vec<u8>,
}

impl YuvFrame {
    /// Convert to RGB8 with the frame's matrix and range, nearest-neighbour chroma.
    pub fn to_rgb(&self) -> RgbImage {
        let (kr, kb) = self.matrix.kr_kb();
        let kg = 1.0 - kr - kb;
        // Scale of luma and chroma steps to full range, in 16.16 fixed point.
        let (y_scale, c_scale, y_offset) = if self.full_range {
            (1.0, 1.0, 0)
        } else {
            (255.0 / 219.0, 255.0 / 224.0, 16)
        };
        let fixed = |v: f64| (v * 65536.0).round() as i32;
        let cy = fixed(y_scale);
        let crv = fixed(2.0 * (1.0 - kr) * c_scale);
        let cbu = fixed(2.0 * (1.0 - kb) * c_scale);
        let cgu = fixed(2.0 * kb * (1.0 - kb) / kg * c_scale);
        let cgv = fixed(2.0 * kr * (1.0 - kr) / kg * c_scale);
        let (w, h) = (self.width as usize, self.height as usize);
        let (cw, _) = self.layout.chroma_size(self.width, self.height);
        let (sx, sy) = self.layout.shifts();
        let mut rgb = vec![0u8; w * h * 3];
        let clamp = |v: i32| ((v + 32768) >> 16).clamp(0, 255) as u8;
        for row in 0..h {
            let luma = &self.y[row * w..(row + 1) * w];
            let chroma_row = (row >> sy) * cw as usize;
            let out = &mut rgb[row * w * 3..(row + 1) * w * 3];
            for (col, (&y, px)) in luma.iter().zip(out.chunks_exact_mut(3)).enumerate() {
                let y = cy * (y as i32 - y_offset);
                if self.layout == ChromaLayout::I400 {
                    px.fill(clamp(y));
                    continue;
                }
                let k = chroma_row + (col >> sx);
                let (u, v) = (self.u[k] as i32 - 128, self.v[k] as i32 - 128);
                px[0] = clamp(y + crv * v);
                px[1] = clamp(y - cgu * u - cgv * v);
                px[2] = clamp(y + cbu * u);
            }
        }
        RgbImage {
            width: self.width,
            height: self.height,
            rgb,
        }
    }
}

/// A sample of the video track, in decode order.
#[derive(Debug, Clone, Copy)]
struct SampleRef {
    offset: u64,
    size: u64,
    is_sync: bool,
}

/// What decodes a track, chosen from its sample entry.
enum Codec {
    /// AV1 by `re_rav1d`, with the sequence header OBUs of the `av1C` box.
    Av1 { config_obus: Vec<u8> },
    /// H.264 or HEVC by FFmpeg's libavcodec, with the `avcC` / `hvcC` record as extradata.
    #[cfg(feature = "ffmpeg")]
    Ffmpeg {
        kind: crate::video_ffmpeg::Kind,
        extradata: Vec<u8>,
    },
}

impl Codec {
    fn start(&self) -> Result<Box<dyn SampleDecoder + Send>, VideoError> {
        match self {
            Codec::Av1 { config_obus } => Ok(Box::new(Av1Decoder::new(config_obus)?)),
            #[cfg(feature = "ffmpeg")]
            Codec::Ffmpeg { kind, extradata } => Ok(Box::new(
                crate::video_ffmpeg::FfmpegDecoder::new(*kind, extradata)?,
            )),
        }
    }
}

/// A decoder fed samples in decode order. Each picture it gives back names the sample it
/// came from; pictures come out in presentation order (after reordering, for codecs with
/// B-frames).
pub(crate) trait SampleDecoder {
    /// Feed sample `sample`'s bytes.
    fn send(&mut self, data: Vec<u8>, sample: usize) -> Result<(), VideoError>;
    /// No more samples come: give back the pictures still held.
    fn finish(&mut self) -> Result<(), VideoError>;
    /// The next picture ready, if any: its sample, and its planes when that sample is
    /// `wanted` (the others are skipped without conversion).
    fn next_picture(
        &mut self,
        wanted: usize,
    ) -> Result<Option<(usize, Option<YuvFrame>)>, VideoError>;
}

/// An open MP4 file's video track, decoded on demand.
pub struct VideoReader {
    path: PathBuf,
    file: BufReader<File>,
    width: u32,
    height: u32,
    codec_name: String,
    codec: Codec,
    samples: Vec<SampleRef>,
    /// Presentation time (s) of each shown frame, ascending.
    times: Vec<f64>,
    /// Decode-order sample of each shown frame.
    frame_sample: Vec<usize>,
    /// Shown frame of each sample (`None` for samples the edit list cuts).
    sample_frame: Vec<Option<usize>>,
    decoder: Option<Box<dyn SampleDecoder + Send>>,
    /// The keyframe the decoder started from.
    run_start: usize,
    /// The next sample to feed.
    next_sample: usize,
    /// Whether every sample up to the end has been fed.
    finished: bool,
    /// The last shown frame the decoder gave back since it started.
    shown_upto: Option<usize>,
    last: Option<(usize, YuvFrame)>,
    /// Samples fed to a decoder since the file was opened.
    fed: u64,
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader")
            .field("path", &self.path)
            .field("codec", &self.codec_name)
            .field("frames", &self.times.len())
            .finish_non_exhaustive()
    }
}

/// Codec names a user recognizes, for the refusal of what this build cannot decode.
fn codec_name(contents: &StsdBoxContent) -> String {
    match contents {
        StsdBoxContent::Av01(_) => "AV1 (av01)".into(),
        StsdBoxContent::Avc1(_) => "H.264 (avc1)".into(),
        StsdBoxContent::Hvc1(_) => "HEVC (hvc1)".into(),
        StsdBoxContent::Hev1(_) => "HEVC (hev1)".into(),
        StsdBoxContent::Vp08(_) => "VP8 (vp08)".into(),
        StsdBoxContent::Vp09(_) => "VP9 (vp09)".into(),
        StsdBoxContent::Mp4a(_) => "AAC audio (mp4a)".into(),
        StsdBoxContent::Tx3g(_) => "timed text (tx3g)".into(),
        StsdBoxContent::Unknown(fourcc) => format!("'{fourcc}'"),
    }
}

/// Why this build does not decode `codec`, and what to do about it.
fn refusal(codec: &str, contents: &StsdBoxContent) -> String {
    const REENCODE: &str = "`ffmpeg -i IN.mp4 -c:v libsvtav1 -pix_fmt yuv420p -g 2 OUT.mp4`";
    let ffmpeg_codec = matches!(
        contents,
        StsdBoxContent::Avc1(_) | StsdBoxContent::Hvc1(_) | StsdBoxContent::Hev1(_)
    );
    if ffmpeg_codec && !cfg!(feature = "ffmpeg") {
        format!(
            "the camera stream is {codec}: this build decodes AV1 only (LeRobot's default codec); \
             H.264 and HEVC need oflow built with the `ffmpeg` feature \
             (`cargo build --release --bin oflow --features ffmpeg`, with FFmpeg's libraries \
             installed: see the README), or re-encode the video to AV1: {REENCODE}"
        )
    } else if cfg!(feature = "ffmpeg") {
        format!(
            "the camera stream is {codec}: oflow decodes AV1, H.264 and HEVC; re-encode the \
             video, e.g. {REENCODE}"
        )
    } else {
        format!(
            "the camera stream is {codec}: this build decodes AV1 only (LeRobot's default \
             codec); re-encode it, e.g. {REENCODE}"
        )
    }
}

impl VideoReader {
    /// Open `path` and read its first video track's sample table.
    pub fn open(path: &Path) -> Result<Self, VideoError> {
        let file = File::open(path).map_err(|e| VideoError(format!("cannot open: {e}")))?;
        let size = file
            .metadata()
            .map_err(|e| VideoError(format!("cannot stat: {e}")))?
            .len();
        let mut reader = BufReader::new(file);
        // re_mp4 loops forever on a child box of size 0 and trusts sample counts: check the
        // box tree's framing first, so that whatever it parses is well-formed.
        let hidden = check_boxes(&mut reader, size)
            .map_err(|e| VideoError(format!("not a readable MP4 ({size} bytes): {}", e.0)))?;
        reader
            .seek(SeekFrom::Start(0))
            .map_err(|e| VideoError(format!("cannot seek: {e}")))?;
        let mut reader = Masked {
            inner: reader,
            position: 0,
            hidden,
        };
        // A corrupt box table can make a parser index out of bounds: refuse it, don't panic.
        let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            Mp4::read(&mut reader, size)
        }));
        let reader = reader.inner;
        let mp4 = match parsed {
            Ok(Ok(mp4)) => mp4,
            Ok(Err(e)) => return err(format!("not a readable MP4 ({size} bytes): {e}")),
            Err(_) => {
                return err(format!(
                    "not a readable MP4 ({size} bytes): the box table is corrupt"
                ));
            }
        };
        let Some(track) = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(TrackKind::Video))
        else {
            return err("the MP4 has no video track");
        };
        let trak = track.trak(&mp4);
        let contents = &trak.mdia.minf.stbl.stsd.contents;
        let codec_name = codec_name(contents);
        let (codec, width, height) = match contents {
            StsdBoxContent::Av01(av01) => {
                if av01.av1c.bit_depth > 8 {
                    return err(format!(
                        "the AV1 stream has {} bits per sample: oflow decodes 8-bit video only",
                        av01.av1c.bit_depth
                    ));
                }
                let config_obus = av01.av1c.config_obus.clone();
                (Codec::Av1 { config_obus }, av01.width, av01.height)
            }
            #[cfg(feature = "ffmpeg")]
            StsdBoxContent::Avc1(avc1) => {
                let extradata = avc1.avcc.raw.clone();
                let kind = crate::video_ffmpeg::Kind::H264;
                (Codec::Ffmpeg { kind, extradata }, avc1.width, avc1.height)
            }
            #[cfg(feature = "ffmpeg")]
            StsdBoxContent::Hvc1(hevc) | StsdBoxContent::Hev1(hevc) => {
                let extradata = hevc.hvcc.raw.clone();
                let kind = crate::video_ffmpeg::Kind::Hevc;
                (Codec::Ffmpeg { kind, extradata }, hevc.width, hevc.height)
            }
            _ => return err(refusal(&codec_name, contents)),
        };
        if track.samples.is_empty() {
            return err("the video track has no samples");
        }
        let samples: Vec<SampleRef> = track
            .samples
            .iter()
            .map(|s| SampleRef {
                offset: s.offset,
                size: s.size,
                is_sync: s.is_sync,
            })
            .collect();
        if let Some(bad) = samples
            .iter()
            .position(|s| s.offset.checked_add(s.size).is_none_or(|end| end > size))
        {
            return err(format!(
                "sample {bad} lies at bytes {}..{} but the file has {size} bytes: it is truncated",
                samples[bad].offset,
                samples[bad].offset.saturating_add(samples[bad].size)
            ));
        }
        let timescale = track.timescale.max(1) as f64;
        let shift = edit_shift(&mp4, trak, track) as f64;
        let mut shown: Vec<(f64, usize)> = track
            .samples
            .iter()
            .enumerate()
            .map(|(i, s)| ((s.composition_timestamp as f64 - shift) / timescale, i))
            // Samples the edit list cuts before the start are decoded as references, not shown.
            .filter(|(t, _)| *t > -1e-9)
            .collect();
        shown.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut sample_frame = vec![None; samples.len()];
        for (frame, &(_, sample)) in shown.iter().enumerate() {
            sample_frame[sample] = Some(frame);
        }
        Ok(Self {
            path: path.to_path_buf(),
            file: reader,
            width: u32::from(width),
            height: u32::from(height),
            codec_name,
            codec,
            samples,
            times: shown.iter().map(|(t, _)| t.max(0.0)).collect(),
            frame_sample: shown.iter().map(|(_, i)| *i).collect(),
            sample_frame,
            decoder: None,
            run_start: 0,
            next_sample: 0,
            finished: false,
            shown_upto: None,
            last: None,
            fed: 0,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Frame width the container declares.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Frame height the container declares.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The codec, as named in refusals (`AV1 (av01)`).
    pub fn codec(&self) -> &str {
        &self.codec_name
    }

    /// Shown frames.
    pub fn frame_count(&self) -> usize {
        self.times.len()
    }

    /// Presentation time (s) of every shown frame, ascending.
    pub fn timestamps(&self) -> &[f64] {
        &self.times
    }

    /// The frame nearest `time` (s) and its distance from it.
    pub fn nearest_frame(&self, time: f64) -> (usize, f64) {
        let i = self.times.partition_point(|&t| t < time);
        let candidates = [i.checked_sub(1), (i < self.times.len()).then_some(i)];
        candidates
            .into_iter()
            .flatten()
            .map(|k| (k, (self.times[k] - time).abs()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::INFINITY))
    }

    /// Samples fed to the decoder since the file was opened: reading every frame in order
    /// feeds each sample once; a jump back restarts from a keyframe and feeds some again.
    pub fn samples_fed(&self) -> u64 {
        self.fed
    }

    /// Decode shown frame `index` (presentation order).
    pub fn frame_yuv(&mut self, index: usize) -> Result<YuvFrame, VideoError> {
        // A corrupt stream must give an error, not a panic out of the decoder.
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.decode_frame(index))) {
            Ok(result) => result,
            Err(_) => {
                self.decoder = None;
                self.last = None;
                err(format!(
                    "the {} decoder failed on frame {index}: the stream is corrupt",
                    self.codec_name
                ))
            }
        }
    }

    fn decode_frame(&mut self, index: usize) -> Result<YuvFrame, VideoError> {
        if let Some((i, frame)) = &self.last
            && *i == index
        {
            return Ok(frame.clone());
        }
        let Some(&target) = self.frame_sample.get(index) else {
            return err(format!(
                "frame {index} asked for, the stream has {} frames",
                self.times.len()
            ));
        };
        let keyframe = (0..=target)
            .rev()
            .find(|&s| self.samples[s].is_sync)
            .unwrap_or(0);
        // Go on from where the decoder is while the frame is still to come out of it (fed
        // already and held for reordering, or ahead), unless a keyframe between here and
        // there would start closer to it.
        let to_come = self.decoder.is_some()
            && self.run_start <= target
            && self.shown_upto.is_none_or(|shown| shown < index);
        if !(to_come && self.next_sample > keyframe) {
            self.restart(keyframe)?;
        }
        loop {
            if let Some(frame) = self.take(target)? {
                return Ok(self.keep(index, frame));
            }
            if self.next_sample >= self.samples.len() {
                if !self.finished {
                    self.finished = true;
                    self.decoder.as_mut().expect("started").finish()?;
                    continue;
                }
                return err(format!(
                    "the decoder gave no picture for frame {index} (sample {target})"
                ));
            }
            let sample = self.next_sample;
            let data = self.read_sample(sample)?;
            self.next_sample += 1;
            self.decoder.as_mut().expect("started").send(data, sample)?;
            self.fed += 1;
        }
    }

    /// Decode shown frame `index` to RGB8.
    pub fn frame_rgb(&mut self, index: usize) -> Result<RgbImage, VideoError> {
        Ok(self.frame_yuv(index)?.to_rgb())
    }

    fn keep(&mut self, index: usize, frame: YuvFrame) -> YuvFrame {
        self.last = Some((index, frame.clone()));
        frame
    }

    fn restart(&mut self, keyframe: usize) -> Result<(), VideoError> {
        self.decoder = None;
        self.decoder = Some(self.codec.start()?);
        self.run_start = keyframe;
        self.next_sample = keyframe;
        self.finished = false;
        self.shown_upto = None;
        self.last = None;
        Ok(())
    }

    /// Take the decoder's ready pictures until the one of sample `target`.
    fn take(&mut self, target: usize) -> Result<Option<YuvFrame>, VideoError> {
        let decoder = self.decoder.as_mut().expect("started");
        while let Some((sample, frame)) = decoder.next_picture(target)? {
            if let Some(&Some(shown)) = self.sample_frame.get(sample) {
                self.shown_upto = Some(self.shown_upto.map_or(shown, |s| s.max(shown)));
            }
            if sample == target {
                return match frame {
                    Some(frame) => Ok(Some(frame)),
                    None => err(format!(
                        "the decoder gave sample {target} without its planes"
                    )),
                };
            }
        }
        Ok(None)
    }

    fn read_sample(&mut self, index: usize) -> Result<Vec<u8>, VideoError> {
        let s = self.samples[index];
        if s.size == 0 {
            return err(format!("sample {index} is empty"));
        }
        let mut data = vec![0; s.size as usize];
        self.file
            .seek(SeekFrom::Start(s.offset))
            .and_then(|_| self.file.read_exact(&mut data))
            .map_err(|e| {
                VideoError(format!(
                    "cannot read sample {index} at byte {}: {e}",
                    s.offset
                ))
            })?;
        Ok(data)
    }
}

/// AV1 by `re_rav1d`, one thread, no frame delay: a picture comes out per sample fed, and
/// decoding is deterministic.
struct Av1Decoder {
    decoder: dav1d::Decoder,
    /// Pictures the decoder gave back while taking more data, not yet looked at.
    ready: std::collections::VecDeque<dav1d::Picture>,
}

/// The timestamp of the `av1C` sequence header, which is not a sample.
const CONFIG_STAMP: i64 = -1;

impl Av1Decoder {
    fn new(config_obus: &[u8]) -> Result<Self, VideoError> {
        let mut settings = dav1d::Settings::new();
        settings.set_n_threads(1);
        settings.set_max_frame_delay(1);
        let decoder = dav1d::Decoder::with_settings(&settings)
            .map_err(|e| VideoError(format!("cannot start the AV1 decoder: {e}")))?;
        let mut av1 = Self {
            decoder,
            ready: Default::default(),
        };
        if !config_obus.is_empty() {
            // The sequence header from av1C; keyframes usually repeat it.
            av1.feed(config_obus.to_vec(), CONFIG_STAMP)?;
            while av1.pull()?.is_some() {}
        }
        Ok(av1)
    }

    fn feed(&mut self, data: Vec<u8>, stamp: i64) -> Result<(), VideoError> {
        let what = if stamp == CONFIG_STAMP {
            "the av1C sequence header".to_string()
        } else {
            format!("AV1 sample {stamp}")
        };
        match self.decoder.send_data(data, None, Some(stamp), None) {
            Ok(()) => Ok(()),
            Err(dav1d::Error::Again) => {
                // The decoder holds pictures to be taken first; take them and feed the rest.
                for _ in 0..1024 {
                    match self.decoder.send_pending_data() {
                        Ok(()) => return Ok(()),
                        Err(dav1d::Error::Again) => match self.decoder.get_picture() {
                            Ok(picture) => self.ready.push_back(picture),
                            Err(dav1d::Error::Again) => {}
                            Err(e) => return err(format!("AV1 decoding failed: {e}")),
                        },
                        Err(e) => return err(format!("{what} does not decode: {e}")),
                    }
                }
                err(format!("{what}: the decoder takes no more data"))
            }
            Err(e) => err(format!("{what} does not decode: {e}")),
        }
    }

    fn pull(&mut self) -> Result<Option<dav1d::Picture>, VideoError> {
        if let Some(picture) = self.ready.pop_front() {
            return Ok(Some(picture));
        }
        match self.decoder.get_picture() {
            Ok(picture) => Ok(Some(picture)),
            Err(dav1d::Error::Again) => Ok(None),
            Err(e) => err(format!("AV1 decoding failed: {e}")),
        }
    }
}

impl SampleDecoder for Av1Decoder {
    fn send(&mut self, data: Vec<u8>, sample: usize) -> Result<(), VideoError> {
        self.feed(data, sample as i64)
    }

    fn finish(&mut self) -> Result<(), VideoError> {
        // Data it could not take yet; with no frame delay nothing else is held back.
        let _ = self.decoder.send_pending_data();
        Ok(())
    }

    fn next_picture(
        &mut self,
        wanted: usize,
    ) -> Result<Option<(usize, Option<YuvFrame>)>, VideoError> {
        while let Some(picture) = self.pull()? {
            let Some(sample) = picture.timestamp().and_then(|t| usize::try_from(t).ok()) else {
                continue;
            };
            let frame = (sample == wanted)
                .then(|| av1_frame(&picture))
                .transpose()?;
            return Ok(Some((sample, frame)));
        }
        Ok(None)
    }
}

fn av1_frame(picture: &dav1d::Picture) -> Result<YuvFrame, VideoError> {
    use dav1d::{PixelLayout, PlanarImageComponent as C};
    if picture.bit_depth() != 8 {
        return err(format!(
            "the AV1 stream has {} bits per sample: oflow decodes 8-bit video only",
            picture.bit_depth()
        ));
    }
    let (width, height) = (picture.width(), picture.height());
    let layout = match picture.pixel_layout() {
        PixelLayout::I420 => ChromaLayout::I420,
        PixelLayout::I422 => ChromaLayout::I422,
        PixelLayout::I444 => ChromaLayout::I444,
        PixelLayout::I400 => ChromaLayout::I400,
    };
    let tight = |component: C, w: u32, h: u32| -> Vec<u8> {
        let plane = picture.plane(component);
        let stride = picture.stride(component) as usize;
        tight_rows(&plane, stride, w as usize, h as usize)
    };
    let y = tight(C::Y, width, height);
    let (u, v) = if layout == ChromaLayout::I400 {
        (Vec::new(), Vec::new())
    } else {
        let (cw, ch) = layout.chroma_size(width, height);
        (tight(C::U, cw, ch), tight(C::V, cw, ch))
    };
    use dav1d::pixel::{MatrixCoefficients as M, YUVRange};
    let matrix = match picture.matrix_coefficients() {
        M::BT709 => ColorMatrix::Bt709,
        M::BT2020NonConstantLuminance | M::BT2020ConstantLuminance => ColorMatrix::Bt2020,
        _ => ColorMatrix::Bt601,
    };
    Ok(YuvFrame {
        width,
        height,
        layout,
        matrix,
        full_range: picture.color_range() == YUVRange::Full,
        y,
        u,
        v,
    })
}

/// `height` rows of `width` samples out of a plane laid out `stride` bytes per row.
pub(crate) fn tight_rows(plane: &[u8], stride: usize, width: usize, height: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(width * height);
    for row in 0..height {
        out.extend_from_slice(&plane[row * stride..row * stride + width]);
    }
    out
}

/// The file as `re_mp4` reads it: the boxes at `hidden` (offsets of their type field) read
/// as `free`, which it skips. Metadata boxes (`udta`, `meta`) are hidden: nothing of them is
/// needed, and `re_mp4` loops forever on some malformed ones.
struct Masked {
    inner: BufReader<File>,
    position: u64,
    hidden: Vec<u64>,
}

impl Read for Masked {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        let (start, end) = (self.position, self.position + n as u64);
        for &at in &self.hidden {
            for (k, byte) in b"free".iter().enumerate() {
                let p = at + k as u64;
                if (start..end).contains(&p) {
                    buf[(p - start) as usize] = *byte;
                }
            }
        }
        self.position = end;
        Ok(n)
    }
}

impl Seek for Masked {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.position = self.inner.seek(to)?;
        Ok(self.position)
    }
}

/// Boxes whose payload is a sequence of boxes (after `skip` bytes of their own fields).
fn children_offset(kind: &[u8; 4]) -> Option<usize> {
    match kind {
        b"moov" | b"trak" | b"mdia" | b"minf" | b"stbl" | b"dinf" | b"edts" | b"mvex" | b"moof"
        | b"traf" | b"udta" => Some(0),
        // Full box header and entry count, then the sample entries.
        b"stsd" | b"dref" => Some(8),
        // Visual sample entries: 78 bytes of fields, then codec configuration boxes.
        b"av01" | b"avc1" | b"avc3" | b"hvc1" | b"hev1" | b"vp08" | b"vp09" => Some(78),
        // Audio sample entry: 28 bytes of fields.
        b"mp4a" => Some(28),
        _ => None,
    }
}

/// Check that every box of the file, and of each container box inside `moov`/`moof`, has a
/// size of at least its header that fits in its parent, and that no sample table promises
/// more samples than the file could hold. Returns the metadata boxes to hide from `re_mp4`.
fn check_boxes(reader: &mut BufReader<File>, size: u64) -> Result<Vec<u64>, VideoError> {
    let mut hidden = Vec::new();
    let mut at = 0u64;
    while at < size {
        let (kind, header, length) = read_header(reader, at, size)?;
        if kind == *b"moov" || kind == *b"moof" {
            if length > 64 << 20 {
                return err(format!(
                    "box '{}' at byte {at} claims {length} bytes: a sample table that large is not a camera stream",
                    String::from_utf8_lossy(&kind)
                ));
            }
            let mut body = vec![0u8; (length - header) as usize];
            reader
                .seek(SeekFrom::Start(at + header))
                .and_then(|_| reader.read_exact(&mut body))
                .map_err(|e| {
                    VideoError(format!(
                        "cannot read box '{}' at byte {at}: {e}",
                        String::from_utf8_lossy(&kind)
                    ))
                })?;
            check_children(&body, &kind, at + header, size, &mut hidden)?;
        }
        at += length;
    }
    Ok(hidden)
}

fn read_header(
    reader: &mut BufReader<File>,
    at: u64,
    size: u64,
) -> Result<([u8; 4], u64, u64), VideoError> {
    let mut head = [0u8; 16];
    let available = (size - at).min(16) as usize;
    if available < 8 {
        return err(format!(
            "{} stray bytes at byte {at}: the file is truncated",
            size - at
        ));
    }
    reader
        .seek(SeekFrom::Start(at))
        .and_then(|_| reader.read_exact(&mut head[..available]))
        .map_err(|e| VideoError(format!("cannot read a box header at byte {at}: {e}")))?;
    let kind: [u8; 4] = head[4..8].try_into().expect("4 bytes");
    let short = u64::from(u32::from_be_bytes(head[..4].try_into().expect("4 bytes")));
    let (header, length) = match short {
        0 => (8, size - at),
        1 if available == 16 => (
            16,
            u64::from_be_bytes(head[8..16].try_into().expect("8 bytes")),
        ),
        n => (8, n),
    };
    if length < header || length > size - at {
        return err(format!(
            "box '{}' at byte {at} claims {length} bytes, the file has {} from there: it is truncated or corrupt",
            String::from_utf8_lossy(&kind),
            size - at
        ));
    }
    Ok((kind, header, length))
}

/// Walk the boxes of a container's payload `body` (at file offset `base`).
fn check_children(
    body: &[u8],
    parent: &[u8; 4],
    base: u64,
    file_size: u64,
    hidden: &mut Vec<u64>,
) -> Result<(), VideoError> {
    let name = |k: &[u8]| String::from_utf8_lossy(k).into_owned();
    let Some(skip) = children_offset(parent) else {
        return Ok(());
    };
    if body.len() < skip {
        return err(format!(
            "box '{}' at byte {base} is too short for its fields",
            name(parent)
        ));
    }
    let mut at = skip;
    while at < body.len() {
        let rest = &body[at..];
        if rest.len() < 8 {
            // Trailing padding inside a sample entry is tolerated by every reader.
            if skip == 78 || skip == 28 {
                return Ok(());
            }
            return err(format!(
                "box '{}' at byte {base} ends in {} stray bytes",
                name(parent),
                rest.len()
            ));
        }
        let short = u64::from(u32::from_be_bytes(rest[..4].try_into().expect("4 bytes")));
        let kind: [u8; 4] = rest[4..8].try_into().expect("4 bytes");
        let (header, length) = match short {
            1 if rest.len() >= 16 => (
                16,
                u64::from_be_bytes(rest[8..16].try_into().expect("8 bytes")),
            ),
            n => (8, n),
        };
        if length < header || length > rest.len() as u64 {
            return err(format!(
                "box '{}' inside '{}' at byte {} claims {length} bytes, {} are left in its parent",
                name(&kind),
                name(parent),
                base + at as u64,
                rest.len()
            ));
        }
        if &kind == b"udta" || &kind == b"meta" {
            hidden.push(base + at as u64 + 4);
            at += length as usize;
            continue;
        }
        let payload = &rest[header as usize..length as usize];
        if &kind == b"stsz" && payload.len() >= 12 {
            // Full box header, constant sample size, sample count.
            let sample_size = u64::from(u32::from_be_bytes(payload[4..8].try_into().expect("4")));
            let count = u64::from(u32::from_be_bytes(payload[8..12].try_into().expect("4")));
            let table = (payload.len() as u64 - 12) / 4;
            if (sample_size == 0 && count > table) || sample_size.saturating_mul(count) > file_size
            {
                return err(format!(
                    "'stsz' at byte {} lists {count} samples, more than the file holds",
                    base + at as u64
                ));
            }
        }
        check_children(payload, &kind, base + at as u64 + header, file_size, hidden)?;
        at += length as usize;
    }
    Ok(())
}

/// Media-time units to subtract from `re_mp4`'s composition times (which start at 0) to get
/// presentation times under the track's edit list, as FFmpeg's demuxer applies it.
fn edit_shift(mp4: &Mp4, trak: &re_mp4::TrakBox, track: &re_mp4::Track) -> i64 {
    let Some(elst) = trak.edts.as_ref().and_then(|e| e.elst.as_ref()) else {
        return 0;
    };
    if !mp4.moofs.is_empty() {
        // Fragmented files: times as the fragments give them.
        return 0;
    }
    // The smallest raw composition time, which re_mp4 subtracted.
    let stbl = &trak.mdia.minf.stbl;
    // Tables longer than the track's samples (corrupt counts) are read only that far.
    let n = track.samples.len();
    let mut dts = Vec::with_capacity(n);
    let mut t = 0i64;
    'stts: for entry in &stbl.stts.entries {
        for _ in 0..entry.sample_count {
            if dts.len() == n {
                break 'stts;
            }
            dts.push(t);
            t = t.saturating_add(i64::from(entry.sample_delta));
        }
    }
    let mut offsets = Vec::with_capacity(n);
    if let Some(ctts) = &stbl.ctts {
        for entry in &ctts.entries {
            let count = (entry.sample_count as usize).min(n - offsets.len());
            offsets.extend(std::iter::repeat_n(i64::from(entry.sample_offset), count));
        }
    }
    let min_raw = dts
        .iter()
        .enumerate()
        .map(|(i, d)| d.saturating_add(offsets.get(i).copied().unwrap_or(0)))
        .min()
        .unwrap_or(0);
    let movie_scale = i64::from(mp4.moov.mvhd.timescale.max(1));
    let media_scale = track.timescale.max(1) as i64;
    let mut delay = 0i64;
    for entry in &elst.entries {
        // media_time -1 (all ones in its field width) is an empty edit: a delay.
        if entry.media_time == u64::MAX || entry.media_time == u64::from(u32::MAX) {
            delay = delay.saturating_add(
                (entry.segment_duration as i64).saturating_mul(media_scale) / movie_scale,
            );
            continue;
        }
        return (entry.media_time as i64)
            .saturating_sub(min_raw)
            .saturating_sub(delay);
    }
    -delay
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(
        layout: ChromaLayout,
        matrix: ColorMatrix,
        full_range: bool,
        y: u8,
        u: u8,
        v: u8,
    ) -> YuvFrame {
        let (cw, ch) = layout.chroma_size(2, 2);
        let n = (cw * ch) as usize;
        YuvFrame {
            width: 2,
            height: 2,
            layout,
            matrix,
            full_range,
            y: vec![y; 4],
            u: vec![u; n],
            v: vec![v; n],
        }
    }

    #[test]
    fn limited_range_bt601_maps_the_reference_colours() {
        // Black, white and the BT.601 primaries in limited range (ITU-R BT.601 tables).
        let cases = [
            ((16, 128, 128), [0, 0, 0]),
            ((235, 128, 128), [255, 255, 255]),
            ((81, 90, 240), [255, 0, 0]),
            ((145, 54, 34), [0, 255, 0]),
            ((41, 240, 110), [0, 0, 255]),
        ];
        for ((y, u, v), want) in cases {
            let rgb = frame(ChromaLayout::I420, ColorMatrix::Bt601, false, y, u, v).to_rgb();
            for (got, want) in rgb.rgb[..3].iter().zip(want) {
                assert!(
                    (*got as i32 - want).abs() <= 2,
                    "{y} {u} {v}: {:?}",
                    &rgb.rgb[..3]
                );
            }
        }
        // Full range: Y passes through on grey.
        let rgb = frame(ChromaLayout::I444, ColorMatrix::Bt709, true, 77, 128, 128).to_rgb();
        assert_eq!(&rgb.rgb[..3], &[77, 77, 77]);
        // BT.709 red differs from BT.601's reading of the same samples.
        let bt709 = frame(ChromaLayout::I420, ColorMatrix::Bt709, false, 63, 102, 240).to_rgb();
        assert!(
            bt709.rgb[0] >= 253 && bt709.rgb[1] <= 2 && bt709.rgb[2] <= 2,
            "{:?}",
            bt709.rgb
        );
        let gray = frame(ChromaLayout::I400, ColorMatrix::Bt601, false, 235, 0, 0).to_rgb();
        assert_eq!(gray.rgb, vec![255; 12]);
    }

    #[test]
    fn chroma_is_taken_from_the_nearest_sample() {
        // 4 × 2 luma, 2 × 1 chroma: columns 0-1 read chroma 0, columns 2-3 chroma 1.
        let f = YuvFrame {
            width: 4,
            height: 2,
            layout: ChromaLayout::I420,
            matrix: ColorMatrix::Bt601,
            full_range: true,
            y: vec![100; 8],
            u: vec![128, 128],
            v: vec![128, 228],
        };
        let rgb = f.to_rgb();
        let red: Vec<u8> = rgb.rgb.chunks(3).map(|p| p[0]).collect();
        assert_eq!(red[0], red[1]);
        assert_eq!(red[2], red[3]);
        assert_eq!(red[..4], red[4..]);
        assert!(red[2] > red[1] + 100, "{red:?}");
    }

    #[test]
    fn a_file_that_is_not_an_mp4_is_refused_by_its_content() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mp4");
        std::fs::write(&path, b"definitely not an mp4 file").unwrap();
        let e = VideoReader::open(&path).unwrap_err();
        assert!(e.0.contains("not a readable MP4"), "{e}");
    }
}
