//! Dataset write and read throughput (frames/s) on 112×112 RGB frames with a 6-d state and a
//! 3-d action, in 100-frame episodes; and AV1 video decoding on one thread at 112×112 and
//! 224×224 (100-frame files encoded with LeRobot's settings, committed under
//! `tests/fixtures/lerobot/video-bench/`). Run with `cargo xtask bench data` (release build).

use std::path::Path;
use std::time::Instant;

use oflow_data::video::VideoReader;
use oflow_data::video_writer::Av1Options;

use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset};

fn main() {
    let (episodes, length, size) = (40usize, 100usize, 112u32);
    // Smooth synthetic images (gradients plus a moving square) compress like rendered frames.
    let frames: Vec<FrameRecord> = (0..length)
        .map(|f| {
            let mut rgb = vec![0u8; (size * size * 3) as usize];
            for y in 0..size as usize {
                for x in 0..size as usize {
                    let i = (y * size as usize + x) * 3;
                    let inside = (x + f) % 112 < 10 && y > 40 && y < 50;
                    rgb[i] = if inside { 220 } else { (x + y) as u8 };
                    rgb[i + 1] = 180;
                    rgb[i + 2] = (y * 2) as u8;
                }
            }
            FrameRecord {
                images: vec![rgb],
                state: vec![f as f32; 6],
                action: vec![0.5; 3],
                environment_state: vec![],
            }
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let spec = DatasetSpec {
        fps: 10,
        robot_type: "bench".into(),
        cameras: vec![CameraSpec {
            name: "top".into(),
            height: size,
            width: size,
        }],
        state_names: (0..6).map(|i| format!("s{i}")).collect(),
        action_names: (0..3).map(|i| format!("a{i}")).collect(),
        environment_state_names: vec![],
    };
    let start = Instant::now();
    let mut writer = DatasetWriter::create(&out, spec.clone(), false).unwrap();
    for _ in 0..episodes {
        writer.add_episode("bench", &frames).unwrap();
    }
    writer.finish().unwrap();
    let write = start.elapsed().as_secs_f64();
    let total = (episodes * length) as f64;

    // The same episodes as LeRobot v3.0 with AV1 video (`oflow sim collect --video`).
    let video_out = dir.path().join("bench-video");
    let start = Instant::now();
    let mut writer =
        DatasetWriter::create_video(&video_out, spec.clone(), false, Av1Options::default())
            .unwrap();
    for _ in 0..episodes / 4 {
        writer.add_episode("bench", &frames).unwrap();
    }
    writer.finish().unwrap();
    let write_video = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let video = LeRobotDataset::open(&video_out).unwrap();
    for i in 0..video.num_episodes() {
        let episode = video.read_episode(i).unwrap();
        for f in 0..episode.length {
            std::hint::black_box(episode.image("observation.images.top", f).unwrap());
        }
    }
    let read_video = start.elapsed().as_secs_f64();
    let video_total = (episodes / 4 * length) as f64;

    let start = Instant::now();
    let dataset = LeRobotDataset::open(&out).unwrap();
    let mut decoded = 0usize;
    for i in 0..dataset.num_episodes() {
        let episode = dataset.read_episode(i).unwrap();
        for f in 0..episode.length {
            decoded += episode
                .image("observation.images.top", f)
                .unwrap()
                .rgb
                .len();
        }
    }
    let read = start.elapsed().as_secs_f64();
    assert!(decoded > 0);
    let start = Instant::now();
    for i in 0..dataset.num_episodes() {
        std::hint::black_box(dataset.read_episode_vectors(i).unwrap());
    }
    let vectors = start.elapsed().as_secs_f64();
    println!("| operation | frames/s |");
    println!("|---|---|");
    println!("| write (PNG encode + parquet) | {:.0} |", total / write);
    println!("| read + PNG decode | {:.0} |", total / read);
    println!("| read state/action only | {:.0} |", total / vectors);
    println!(
        "| write v3.0 + AV1 video (rav1e, one thread, quantizer 80) | {:.0} |",
        video_total / write_video
    );
    println!(
        "| read v3.0 + AV1 decode + RGB (through `Episode::image`) | {:.0} |",
        video_total / read_video
    );

    let videos =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot/video-bench");
    for size in [112, 224] {
        let path = videos.join(format!("{size}.mp4"));
        let (yuv, rgb) = (decode_rate(&path, false), decode_rate(&path, true));
        println!("| AV1 {size}×{size} decode, one thread (YUV planes) | {yuv:.0} |");
        println!("| AV1 {size}×{size} decode + RGB, one thread | {rgb:.0} |");
    }
}

/// Frames per second decoding every frame of `path` in order, the median of 5 passes after
/// one warm-up (each pass opens the file afresh, as reading an episode does).
fn decode_rate(path: &Path, to_rgb: bool) -> f64 {
    let mut rates = Vec::new();
    for pass in 0..6 {
        let start = Instant::now();
        let mut reader = VideoReader::open(path).unwrap();
        let n = reader.frame_count();
        for f in 0..n {
            let frame = reader.frame_yuv(f).unwrap();
            if to_rgb {
                std::hint::black_box(frame.to_rgb());
            } else {
                std::hint::black_box(frame);
            }
        }
        if pass > 0 {
            rates.push(n as f64 / start.elapsed().as_secs_f64());
        }
    }
    rates.sort_by(f64::total_cmp);
    rates[rates.len() / 2]
}
