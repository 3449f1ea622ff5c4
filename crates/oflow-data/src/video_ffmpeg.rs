//! H.264 and HEVC decoding by FFmpeg's libavcodec (the `ffmpeg` feature), behind the same
//! sample-by-sample interface as the AV1 decoder.
//!
//! Only the decoder comes from FFmpeg: `re_mp4` still reads the container, so sample tables,
//! edit lists and timestamps are handled once for every codec. Each sample is sent with its
//! decode-order index as its timestamp; libavcodec hands frames back in presentation order
//! (it reorders B-frames) carrying that index, which is how [`crate::video::VideoReader`]
//! finds the frame it asked for. One thread, so decoding uses one core and is deterministic.
//!
//! What this module does not do: demux, scale or convert colour (that is
//! [`crate::video::YuvFrame::to_rgb`]'s job, shared with AV1), or decode more than 8 bits per
//! sample.

use ffmpeg_next as ff;

use crate::video::{ChromaLayout, ColorMatrix, SampleDecoder, VideoError, YuvFrame, tight_rows};

/// The codecs this module decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    /// H.264 / AVC (`avc1`), any profile libavcodec decodes: High with B-frames, High 4:4:4.
    H264,
    /// HEVC / H.265 (`hvc1`, `hev1`).
    Hevc,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::H264 => "H.264",
            Kind::Hevc => "HEVC",
        }
    }
}

/// An open libavcodec decoder.
pub(crate) struct FfmpegDecoder {
    kind: Kind,
    decoder: ff::decoder::Video,
    frame: ff::frame::Video,
}

fn failure(what: impl std::fmt::Display, e: ff::Error) -> VideoError {
    VideoError(format!("{what}: {e} (FFmpeg's libavcodec)"))
}

impl FfmpegDecoder {
    /// Open a decoder for `kind` with the sample entry's configuration record (`avcC` /
    /// `hvcC`, which carries the parameter sets) as extradata.
    pub(crate) fn new(kind: Kind, extradata: &[u8]) -> Result<Self, VideoError> {
        let id = match kind {
            Kind::H264 => ff::codec::Id::H264,
            Kind::Hevc => ff::codec::Id::HEVC,
        };
        let Some(codec) = ff::decoder::find(id) else {
            return Err(VideoError(format!(
                "the FFmpeg libavcodec this program is linked with has no {} decoder",
                kind.name()
            )));
        };
        let mut context = ff::codec::Context::new_with_codec(codec);
        context.set_threading(ff::codec::threading::Config {
            kind: ff::codec::threading::Type::None,
            ..ff::codec::threading::Config::count(1)
        });
        let size = i32::try_from(extradata.len()).map_err(|_| {
            VideoError(format!(
                "the {} configuration record has {} bytes",
                kind.name(),
                extradata.len()
            ))
        })?;
        // SAFETY: the context was just allocated and is not open yet; libavcodec takes
        // ownership of an av_malloc'ed extradata buffer (freed with the context), which must
        // be followed by AV_INPUT_BUFFER_PADDING_SIZE zero bytes.
        unsafe {
            let raw = context.as_mut_ptr();
            let padded = extradata.len() + ff::ffi::AV_INPUT_BUFFER_PADDING_SIZE as usize;
            let buffer = ff::ffi::av_mallocz(padded) as *mut u8;
            if buffer.is_null() {
                return Err(VideoError(format!(
                    "cannot allocate {padded} bytes for the {} configuration record",
                    kind.name()
                )));
            }
            std::ptr::copy_nonoverlapping(extradata.as_ptr(), buffer, extradata.len());
            (*raw).extradata = buffer;
            (*raw).extradata_size = size;
        }
        let decoder = context
            .decoder()
            .open_as(codec)
            .and_then(|opened| opened.video())
            .map_err(|e| failure(format_args!("cannot start the {} decoder", kind.name()), e))?;
        Ok(Self {
            kind,
            decoder,
            frame: ff::frame::Video::empty(),
        })
    }

    fn planes(&self) -> Result<YuvFrame, VideoError> {
        use ff::format::Pixel as P;
        let frame = &self.frame;
        let (layout, jpeg) = match frame.format() {
            P::YUV420P => (ChromaLayout::I420, false),
            P::YUVJ420P => (ChromaLayout::I420, true),
            P::YUV422P => (ChromaLayout::I422, false),
            P::YUVJ422P => (ChromaLayout::I422, true),
            P::YUV444P => (ChromaLayout::I444, false),
            P::YUVJ444P => (ChromaLayout::I444, true),
            P::GRAY8 => (ChromaLayout::I400, false),
            other => {
                return Err(VideoError(format!(
                    "the {} stream decodes to pixel format {other:?}: oflow reads 8-bit planar \
                     YUV (yuv420p, yuv422p, yuv444p) or gray only",
                    self.kind.name()
                )));
            }
        };
        let (width, height) = (frame.width(), frame.height());
        let y = tight_rows(
            frame.data(0),
            frame.stride(0),
            width as usize,
            height as usize,
        );
        let (u, v) = if layout == ChromaLayout::I400 {
            (Vec::new(), Vec::new())
        } else {
            let (cw, ch) = layout.chroma_size(width, height);
            let plane =
                |i: usize| tight_rows(frame.data(i), frame.stride(i), cw as usize, ch as usize);
            (plane(1), plane(2))
        };
        use ff::color::{Range, Space};
        let matrix = match frame.color_space() {
            Space::BT709 => ColorMatrix::Bt709,
            Space::BT2020NCL | Space::BT2020CL => ColorMatrix::Bt2020,
            _ => ColorMatrix::Bt601,
        };
        Ok(YuvFrame {
            width,
            height,
            layout,
            matrix,
            full_range: jpeg || frame.color_range() == Range::JPEG,
            y,
            u,
            v,
        })
    }
}

impl SampleDecoder for FfmpegDecoder {
    fn send(&mut self, data: Vec<u8>, sample: usize) -> Result<(), VideoError> {
        let mut packet = ff::Packet::copy(&data);
        let stamp = sample as i64;
        packet.set_pts(Some(stamp));
        packet.set_dts(Some(stamp));
        match self.decoder.send_packet(&packet) {
            Ok(()) => Ok(()),
            // Frames are taken after every packet, so the decoder never stays full; a
            // decoding error in one sample is reported with that sample.
            Err(e) => Err(failure(
                format_args!("{} sample {sample} does not decode", self.kind.name()),
                e,
            )),
        }
    }

    fn finish(&mut self) -> Result<(), VideoError> {
        match self.decoder.send_eof() {
            Ok(()) | Err(ff::Error::Eof) => Ok(()),
            Err(e) => Err(failure(
                format_args!("the {} decoder cannot be drained", self.kind.name()),
                e,
            )),
        }
    }

    fn next_picture(
        &mut self,
        wanted: usize,
    ) -> Result<Option<(usize, Option<YuvFrame>)>, VideoError> {
        loop {
            match self.decoder.receive_frame(&mut self.frame) {
                Ok(()) => {}
                Err(ff::Error::Eof) => return Ok(None),
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {
                    return Ok(None);
                }
                Err(e) => {
                    return Err(failure(
                        format_args!("{} decoding failed", self.kind.name()),
                        e,
                    ));
                }
            }
            let Some(sample) = self.frame.pts().and_then(|t| usize::try_from(t).ok()) else {
                continue;
            };
            let planes = (sample == wanted).then(|| self.planes()).transpose()?;
            return Ok(Some((sample, planes)));
        }
    }
}
