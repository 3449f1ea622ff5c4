//! LeRobot-format demonstration datasets: read v2.1 and v3.0, write v2.1 (PNG frames) and
//! v3.0 (AV1 video), plus the training windows (stage I frame tubes, stage II action chunks)
//! and normalization statistics.
//!
//! Cameras are PNG bytes embedded in parquet (`struct<bytes: binary, path: string>`) or MP4
//! files (AV1, decoded in Rust by [`video`], bit-exact with FFmpeg's libdav1d; H.264 and HEVC
//! through FFmpeg's libavcodec with the `ffmpeg` feature; a row's frame is the one nearest its
//! timestamp, within LeRobot's `tolerance_s`), vectors
//! are `fixed_size_list<float32>` (plain `list<float>` is accepted too), scalar columns are
//! `timestamp` (float32) and `frame_index`, `episode_index`, `index`, `task_index` (int64), as
//! the Python stack writes them. Columns are selected by root index, since LeRobot's column
//! names contain dots. Episodes are read one at a time, so a dataset larger than memory is fine.
//!
//! Corrupt files give errors that name the file, never panics or runaway allocations: panics
//! inside the parquet, MP4 and AV1 crates are caught at this crate's boundary, an MP4's box
//! tree is checked before it is parsed, and a parquet column's page headers are checked
//! against the file before the parquet crate reserves the sizes they claim.
//!
//! This crate knows nothing about simulators, models or training loops.
//!
//! # On-disk layout (v2.1, as written here)
//!
//! ```text
//! DIR/meta/info.json              codebase_version "v2.1", fps, features, data_path, ...
//! DIR/meta/tasks.jsonl            {"task_index": 0, "task": "push the red block ..."}
//! DIR/meta/episodes.jsonl         {"episode_index": 0, "tasks": [...], "length": 57}
//! DIR/meta/episodes_stats.jsonl   {"episode_index": 0, "stats": {feature: {min, max, mean, std, count}}}
//! DIR/data/chunk-000/episode_000000.parquet
//! ```
//!
//! # Example
//!
//! ```
//! use oflow_data::{CameraSpec, DatasetSpec, DatasetWriter, FrameRecord, LeRobotDataset};
//!
//! let dir = tempfile::tempdir().unwrap();
//! let out = dir.path().join("demo");
//! let spec = DatasetSpec {
//!     fps: 10,
//!     robot_type: "example".into(),
//!     cameras: vec![CameraSpec { name: "top".into(), height: 4, width: 4 }],
//!     state_names: vec!["x".into(), "y".into()],
//!     action_names: vec!["dx".into()],
//!     environment_state_names: vec![],
//! };
//! let mut writer = DatasetWriter::create(&out, spec, false).unwrap();
//! let frames: Vec<FrameRecord> = (0..3)
//!     .map(|f| FrameRecord {
//!         images: vec![vec![f as u8; 4 * 4 * 3]],
//!         state: vec![f as f32, 1.0],
//!         action: vec![0.5],
//!         environment_state: vec![],
//!     })
//!     .collect();
//! writer.add_episode("reach the red marker", &frames).unwrap();
//! writer.finish().unwrap();
//!
//! let dataset = LeRobotDataset::open(&out).unwrap();
//! assert_eq!((dataset.num_episodes(), dataset.num_frames()), (1, 3));
//! let episode = dataset.read_episode(0).unwrap();
//! assert_eq!(episode.vector("observation.state").unwrap().row(2), &[2.0, 1.0]);
//! assert_eq!(episode.image("observation.images.top", 1).unwrap().rgb[0], 1);
//! ```

mod error;
mod identity;
mod image;
mod info;
mod page_check;
mod reader;
mod stats;
pub mod video;
#[cfg(feature = "ffmpeg")]
mod video_ffmpeg;
pub mod video_writer;
mod windows;
mod writer;

pub use error::DataError;
pub use identity::DatasetIdentity;
pub use image::{RgbImage, decode_png, encode_png};
pub use info::{FeatureInfo, InfoJson};
pub use reader::{
    Episode, EpisodeMeta, LeRobotDataset, VIDEO_TOLERANCE_S, VectorColumn, Version, VideoSpan,
};
pub use stats::{FeatureStats, StatsAccumulator};
pub use windows::{
    ActionChunk, ChunkIndex, TubeIndex, action_chunk, chunk_samples, tube_samples, usable_episodes,
};
pub use writer::{CameraSpec, DatasetSpec, DatasetWriter, FileSizes, FrameRecord};

/// Feature key of the state vector.
pub const STATE_KEY: &str = "observation.state";
/// Feature key of the privileged scene state (LeRobot's name), when a dataset records one.
pub const ENV_STATE_KEY: &str = "observation.environment_state";
/// Feature key of the action vector.
pub const ACTION_KEY: &str = "action";
/// Prefix of camera feature keys.
pub const IMAGE_PREFIX: &str = "observation.images.";
