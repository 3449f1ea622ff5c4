//! H.264 and HEVC camera streams: decoded bit-exact with FFmpeg when the `ffmpeg` feature is
//! on (`cargo test -p oflow-data --features ffmpeg`), refused by name, with the feature to
//! build, when it is off. The fixtures and PyAV's decode of them come from
//! `tests/fixtures/lerobot/make_video_fixtures.py`.

use std::path::PathBuf;

use oflow_data::video::VideoReader;
use serde_json::Value;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot")
}

fn expected() -> Value {
    let path = fixtures().join("video-expected-ffmpeg.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn files(want: &Value) -> Vec<&Value> {
    want["files"].as_array().unwrap().iter().collect()
}

fn video_path(file: &Value) -> PathBuf {
    fixtures()
        .join(file["dataset"].as_str().unwrap())
        .join(file["video"].as_str().unwrap())
}

/// Every sample is fed once when the frames are read in order, B-frames or not.
#[test]
fn reading_in_order_feeds_each_sample_once() {
    let path = fixtures().join("video-v3.0/videos/observation.images.top/chunk-000/file-000.mp4");
    let mut reader = VideoReader::open(&path).unwrap();
    for f in 0..reader.frame_count() {
        reader.frame_yuv(f).unwrap();
    }
    assert_eq!(reader.samples_fed(), reader.frame_count() as u64);
}

#[cfg(not(feature = "ffmpeg"))]
#[test]
fn h264_and_hevc_are_refused_naming_the_feature_that_reads_them() {
    for file in files(&expected()) {
        let e = VideoReader::open(&video_path(file))
            .unwrap_err()
            .to_string();
        assert!(
            (e.contains("H.264 (avc1)") || e.contains("HEVC (hev1)"))
                && e.contains("`ffmpeg` feature")
                && e.contains("--features ffmpeg"),
            "{e}"
        );
    }
}

#[cfg(feature = "ffmpeg")]
mod ffmpeg {
    use oflow_data::LeRobotDataset;
    use oflow_data::video::{ChromaLayout, VideoReader};
    use serde_json::Value;

    use super::{expected, files, fixtures, video_path};

    fn rgb_of(file: &Value) -> Vec<u8> {
        std::fs::read(fixtures().join(file["rgb"].as_str().unwrap())).unwrap()
    }

    /// H.264 High 4:4:4 and High 4:2:0 and HEVC Main, all with B-frames, edit lists and
    /// composition offsets.
    #[test]
    fn planes_are_bit_exact_with_ffmpeg_and_rgb_within_3() {
        let want = expected();
        let mut worst = 0u8;
        let mut layouts = Vec::new();
        for file in files(&want) {
            let path = video_path(file);
            let (w, h) = (
                file["width"].as_u64().unwrap() as usize,
                file["height"].as_u64().unwrap() as usize,
            );
            let chroma = match file["pix_fmt"].as_str().unwrap() {
                "yuv444p" => w * h,
                "yuv420p" => w.div_ceil(2) * h.div_ceil(2),
                other => panic!("{other}"),
            };
            let (yuv_size, rgb_size) = (w * h + 2 * chroma, w * h * 3);
            assert!(file["b_frames"].as_u64().unwrap() > 0, "{}", path.display());
            let yuv = std::fs::read(fixtures().join(file["yuv"].as_str().unwrap())).unwrap();
            let rgb = rgb_of(file);
            let mut reader = VideoReader::open(&path).unwrap();
            let n = file["frames"].as_u64().unwrap() as usize;
            assert_eq!(reader.frame_count(), n, "{}", path.display());
            assert_eq!((reader.width() as usize, reader.height() as usize), (w, h));
            for (got, want) in reader
                .timestamps()
                .iter()
                .zip(file["timestamps"].as_array().unwrap())
            {
                let want = want.as_f64().unwrap();
                assert!(
                    (got - want).abs() < 1e-9,
                    "{}: {got} vs {want}",
                    path.display()
                );
            }
            for f in 0..n {
                let frame = reader.frame_yuv(f).unwrap();
                layouts.push(frame.layout);
                let planes = [frame.y.as_slice(), &frame.u, &frame.v].concat();
                assert!(
                    planes == yuv[f * yuv_size..(f + 1) * yuv_size],
                    "{} frame {f}: YUV planes differ from FFmpeg's",
                    path.display()
                );
                let image = frame.to_rgb();
                for (a, b) in image.rgb.iter().zip(&rgb[f * rgb_size..(f + 1) * rgb_size]) {
                    worst = worst.max(a.abs_diff(*b));
                }
            }
            // Reordered frames are still each decoded once in a sequential read.
            assert_eq!(reader.samples_fed(), n as u64, "{}", path.display());
        }
        assert!(layouts.contains(&ChromaLayout::I444) && layouts.contains(&ChromaLayout::I420));
        eprintln!("H.264 / HEVC: RGB differs from PyAV's rgb24 by up to {worst}");
        assert!(worst <= 3, "RGB differs from PyAV's rgb24 by up to {worst}");
    }

    #[test]
    fn b_frame_streams_give_the_same_frames_in_any_order() {
        for file in files(&expected()) {
            let path = video_path(file);
            let mut reader = VideoReader::open(&path).unwrap();
            let n = reader.frame_count();
            let in_order: Vec<_> = (0..n).map(|f| reader.frame_yuv(f).unwrap()).collect();
            let mut order: Vec<usize> = (0..n).rev().collect();
            order.extend([0, n - 1, 2, 1, 3, 3, n / 2]);
            for f in order {
                assert_eq!(
                    reader.frame_yuv(f).unwrap(),
                    in_order[f],
                    "{} frame {f}",
                    path.display()
                );
            }
        }
    }

    #[test]
    fn an_h264_dataset_reads_like_the_av1_one() {
        let want = expected();
        let key = want["key"].as_str().unwrap();
        let dataset = LeRobotDataset::open(&fixtures().join("video-h264-v2.1")).unwrap();
        assert_eq!(dataset.video_keys(), vec![key.to_string()]);
        let mut total = 0;
        for file in files(&want)
            .into_iter()
            .filter(|f| f["dataset"] == "video-h264-v2.1")
        {
            let video = file["video"].as_str().unwrap();
            let e: usize = video
                .rsplit_once("episode_")
                .and_then(|(_, rest)| rest.strip_suffix(".mp4"))
                .unwrap()
                .parse()
                .unwrap();
            let rgb = rgb_of(file);
            let episode = dataset.read_episode(e).unwrap();
            let n = file["frames"].as_u64().unwrap() as usize;
            for f in 0..n {
                let image = episode.image(key, f).unwrap();
                let size = image.rgb.len();
                let worst = image
                    .rgb
                    .iter()
                    .zip(&rgb[f * size..(f + 1) * size])
                    .map(|(a, b)| a.abs_diff(*b))
                    .max();
                assert!(worst <= Some(3), "episode {e} frame {f}: {worst:?}");
            }
            total += n;
        }
        assert_eq!(dataset.validate_images().unwrap(), total);
    }

    /// Damaged media data gives frames or an error naming the sample, never a crash.
    #[test]
    fn damaged_h264_and_hevc_data_never_crash() {
        let dir = tempfile::tempdir().unwrap();
        for file in files(&expected()) {
            let original = std::fs::read(video_path(file)).unwrap();
            // The media data: the payload of the 'mdat' box (the sample table stays intact).
            let at = original.windows(4).position(|w| w == b"mdat").unwrap();
            let size = u32::from_be_bytes(original[at - 4..at].try_into().unwrap()) as usize;
            let (mdat, end) = (at + 4, at - 4 + size);
            for case in 0..24u64 {
                let mut bytes = original.clone();
                let mut state = case.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
                for _ in 0..1 + case % 8 {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    let at = mdat + (state as usize) % (end - mdat);
                    bytes[at] ^= (state >> 32) as u8 | 1;
                }
                let path = dir.path().join("damaged.mp4");
                std::fs::write(&path, &bytes).unwrap();
                let mut reader = VideoReader::open(&path).unwrap();
                for f in 0..reader.frame_count() {
                    if let Err(e) = reader.frame_yuv(f) {
                        let e = e.to_string();
                        assert!(e.contains("sample") || e.contains("frame"), "{e}");
                    }
                }
            }
        }
    }
}
