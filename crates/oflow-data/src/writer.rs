//! Writing LeRobot datasets, the way LeRobot's Python stack lays them out: v2.1 with PNG
//! images in parquet ([`DatasetWriter::create`]), or v3.0 with AV1 video
//! ([`DatasetWriter::create_video`]: all episodes back to back in one data file and one MP4
//! per camera, each rolled over at LeRobot's default file sizes).
//!
//! The dataset is built in a hidden staging folder beside the target and renamed into place
//! by [`DatasetWriter::finish`]; until then no complete-looking dataset exists at the target,
//! and an existing dataset there is only replaced when the caller allowed it.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, RecordBatch,
    StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use oflow_core::artifact::{StagedDir, write_atomic};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

use crate::error::DataError;
use crate::image::encode_png;
use crate::stats::StatsAccumulator;
use crate::video_writer::{Av1Mp4Writer, Av1Options};
use crate::{ACTION_KEY, ENV_STATE_KEY, IMAGE_PREFIX, STATE_KEY};

/// Episodes per `chunk-XXX` folder (LeRobot's default).
const CHUNKS_SIZE: usize = 1000;
const DATA_PATH: &str = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
const V30_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const V30_VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
const V30_EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";

/// Where a v3.0 dataset closes a data or video file and starts the next one: once the file has
/// passed this many MB (2^20 bytes), after a whole episode, as LeRobot's writer does. Recorded
/// in `info.json` as `data_files_size_in_mb` / `video_files_size_in_mb`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FileSizes {
    /// Parquet data files (LeRobot's `DEFAULT_DATA_FILE_SIZE_IN_MB`, 100).
    pub data_files_size_in_mb: f64,
    /// MP4 files, per camera (LeRobot's `DEFAULT_VIDEO_FILE_SIZE_IN_MB`, 200).
    pub video_files_size_in_mb: f64,
}

impl Default for FileSizes {
    fn default() -> Self {
        Self {
            data_files_size_in_mb: 100.0,
            video_files_size_in_mb: 200.0,
        }
    }
}

/// A size for `info.json`: an integer when it is whole, as LeRobot writes them.
fn size_json(mb: f64) -> Value {
    if mb.fract() == 0.0 && mb < 9e15 {
        json!(mb as u64)
    } else {
        json!(mb)
    }
}

/// One camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraSpec {
    /// Camera name; the feature is `observation.images.<name>`.
    pub name: String,
    /// Image height.
    pub height: u32,
    /// Image width.
    pub width: u32,
}

/// What every frame of the dataset holds.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    /// Frames per second.
    pub fps: u32,
    /// Robot name for info.json.
    pub robot_type: String,
    /// Cameras, in column order.
    pub cameras: Vec<CameraSpec>,
    /// Names of the state dimensions.
    pub state_names: Vec<String>,
    /// Names of the action dimensions.
    pub action_names: Vec<String>,
    /// Names of the privileged scene-state dimensions (`observation.environment_state`, as
    /// LeRobot calls it); empty: the dataset has no such column.
    pub environment_state_names: Vec<String>,
}

/// One frame to write: raw RGB8 images (one per camera), state and action.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// `height * width * 3` bytes per camera, in [`DatasetSpec::cameras`] order.
    pub images: Vec<Vec<u8>>,
    /// State vector.
    pub state: Vec<f32>,
    /// Action taken at this frame.
    pub action: Vec<f32>,
    /// Privileged scene state, [`DatasetSpec::environment_state_names`] long (empty when the
    /// dataset has none).
    pub environment_state: Vec<f32>,
}

/// Builds a dataset episode by episode.
pub struct DatasetWriter {
    staged: StagedDir,
    spec: DatasetSpec,
    tasks: Vec<String>,
    episodes_jsonl: String,
    stats_jsonl: String,
    episodes: usize,
    frames: usize,
    video: Option<Box<VideoLayout>>,
}

/// The state of a v3.0 video dataset being written.
struct VideoLayout {
    options: Av1Options,
    sizes: FileSizes,
    /// Current data file: (chunk, file, writer).
    data: Option<(usize, usize, ArrowWriter<File>)>,
    next_data_file: usize,
    /// Current MP4 of each camera: (chunk, file, writer).
    cameras: Vec<Option<(usize, usize, Av1Mp4Writer)>>,
    next_video_file: Vec<usize>,
    episodes: EpisodeRows,
    /// Dataset-wide statistics by feature key (cameras: one accumulator per channel).
    stats: Vec<(String, Vec<StatsAccumulator>)>,
}

/// The columns of `meta/episodes/*.parquet`, a row per episode.
#[derive(Default)]
struct EpisodeRows {
    index: Vec<i64>,
    tasks: Vec<String>,
    length: Vec<i64>,
    data_chunk: Vec<i64>,
    data_file: Vec<i64>,
    from_index: Vec<i64>,
    to_index: Vec<i64>,
    /// Per camera.
    videos: Vec<VideoSpans>,
}

/// One camera's `videos/{key}/...` columns: chunk, file, from_timestamp, to_timestamp.
type VideoSpans = (Vec<i64>, Vec<i64>, Vec<f64>, Vec<f64>);

fn vector_stats_json(acc: StatsAccumulator) -> Value {
    let s = acc.finish();
    json!({"min": s.min, "max": s.max, "mean": s.mean, "std": s.std, "count": [s.count]})
}

impl DatasetWriter {
    /// Start a dataset at `out`. An existing `out` is refused unless `overwrite`; even then it
    /// stays intact until [`finish`](Self::finish) succeeds.
    pub fn create(out: &Path, spec: DatasetSpec, overwrite: bool) -> Result<Self, DataError> {
        if spec.fps == 0 {
            return Err(DataError::Invalid("fps must be at least 1".into()));
        }
        let staged = StagedDir::new(out, overwrite)?;
        for dir in ["meta", "data"] {
            let p = staged.path().join(dir);
            std::fs::create_dir_all(&p).map_err(DataError::io(p))?;
        }
        Ok(Self {
            staged,
            spec,
            tasks: Vec::new(),
            episodes_jsonl: String::new(),
            stats_jsonl: String::new(),
            episodes: 0,
            frames: 0,
            video: None,
        })
    }

    /// Start a LeRobot v3.0 dataset at `out` whose cameras are AV1 video (`videos/{key}/...`),
    /// the layout LeRobot 0.4 writes. Each episode starts on a keyframe. Camera sizes must be
    /// even (4:2:0).
    pub fn create_video(
        out: &Path,
        spec: DatasetSpec,
        overwrite: bool,
        options: Av1Options,
    ) -> Result<Self, DataError> {
        if let Some(cam) = spec.cameras.iter().find(|c| {
            !c.width.is_multiple_of(2) || !c.height.is_multiple_of(2) || c.width < 2 || c.height < 2
        }) {
            return Err(DataError::Invalid(format!(
                "camera '{}' is {}x{}: AV1 4:2:0 video needs an even width and height",
                cam.name, cam.width, cam.height
            )));
        }
        let mut writer = Self::create(out, spec, overwrite)?;
        let n = writer.spec.cameras.len();
        let mut stats: Vec<(String, Vec<StatsAccumulator>)> = writer
            .spec
            .cameras
            .iter()
            .map(|c| {
                (
                    format!("{IMAGE_PREFIX}{}", c.name),
                    (0..3).map(|_| StatsAccumulator::new(1)).collect(),
                )
            })
            .collect();
        for (key, dim) in writer.vector_features() {
            stats.push((key.to_string(), vec![StatsAccumulator::new(dim)]));
        }
        for key in [
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        ] {
            stats.push((key.to_string(), vec![StatsAccumulator::new(1)]));
        }
        writer.video = Some(Box::new(VideoLayout {
            options,
            sizes: FileSizes::default(),
            data: None,
            next_data_file: 0,
            cameras: (0..n).map(|_| None).collect(),
            next_video_file: vec![0; n],
            episodes: EpisodeRows {
                videos: vec![Default::default(); n],
                ..Default::default()
            },
            stats,
        }));
        Ok(writer)
    }

    /// Start new data and video files at other sizes than LeRobot's defaults (before the
    /// first episode; v3.0 video datasets only).
    pub fn with_file_sizes(mut self, sizes: FileSizes) -> Result<Self, DataError> {
        for (name, mb) in [
            ("data_files_size_in_mb", sizes.data_files_size_in_mb),
            ("video_files_size_in_mb", sizes.video_files_size_in_mb),
        ] {
            if !(mb.is_finite() && mb > 0.0) {
                return Err(DataError::Invalid(format!(
                    "{name} is {mb}: expected a positive number of MB"
                )));
            }
        }
        if self.episodes > 0 {
            return Err(DataError::Invalid(
                "file sizes are set before the first episode".into(),
            ));
        }
        let Some(layout) = self.video.as_mut() else {
            return Err(DataError::Invalid(
                "file sizes apply to v3.0 video datasets (DatasetWriter::create_video); \
                 v2.1 writes a file per episode"
                    .into(),
            ));
        };
        layout.sizes = sizes;
        Ok(self)
    }

    /// The float vector features and their widths, in column order.
    fn vector_features(&self) -> Vec<(&'static str, usize)> {
        let s = &self.spec;
        let mut out = vec![
            (STATE_KEY, s.state_names.len()),
            (ACTION_KEY, s.action_names.len()),
        ];
        if !s.environment_state_names.is_empty() {
            out.push((ENV_STATE_KEY, s.environment_state_names.len()));
        }
        out
    }

    /// Episodes written so far.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    fn task_index(&mut self, task: &str) -> usize {
        match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.tasks.len() - 1
            }
        }
    }

    fn check_frame(&self, episode: usize, f: usize, frame: &FrameRecord) -> Result<(), DataError> {
        let bad =
            |what: String| DataError::Invalid(format!("episode {episode}, frame {f}: {what}"));
        if frame.images.len() != self.spec.cameras.len() {
            return Err(bad(format!(
                "{} images given, the dataset has {} cameras",
                frame.images.len(),
                self.spec.cameras.len()
            )));
        }
        for (image, cam) in frame.images.iter().zip(&self.spec.cameras) {
            let want = (cam.height * cam.width * 3) as usize;
            if image.len() != want {
                return Err(bad(format!(
                    "image '{}{}' has {} bytes, expected {want} ({}x{} RGB)",
                    IMAGE_PREFIX,
                    cam.name,
                    image.len(),
                    cam.width,
                    cam.height
                )));
            }
        }
        if frame.state.len() != self.spec.state_names.len() {
            return Err(bad(format!(
                "'{STATE_KEY}' has {} values, expected {}",
                frame.state.len(),
                self.spec.state_names.len()
            )));
        }
        if frame.action.len() != self.spec.action_names.len() {
            return Err(bad(format!(
                "'{ACTION_KEY}' has {} values, expected {}",
                frame.action.len(),
                self.spec.action_names.len()
            )));
        }
        if frame.environment_state.len() != self.spec.environment_state_names.len() {
            return Err(bad(format!(
                "'{ENV_STATE_KEY}' has {} values, expected {}",
                frame.environment_state.len(),
                self.spec.environment_state_names.len()
            )));
        }
        if let Some(v) = frame
            .state
            .iter()
            .chain(&frame.action)
            .chain(&frame.environment_state)
            .find(|v| !v.is_finite())
        {
            return Err(bad(format!(
                "non-finite value {v} in state, action or environment state"
            )));
        }
        Ok(())
    }

    /// Write one episode (at least one frame) performing `task`.
    pub fn add_episode(&mut self, task: &str, frames: &[FrameRecord]) -> Result<(), DataError> {
        let episode = self.episodes;
        if frames.is_empty() {
            return Err(DataError::Invalid(format!(
                "episode {episode} has no frames"
            )));
        }
        for (f, frame) in frames.iter().enumerate() {
            self.check_frame(episode, f, frame)?;
        }
        let task_index = self.task_index(task) as i64;
        let n = frames.len();
        let mut fields = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::new();
        let mut stats = serde_json::Map::new();

        let image_fields = Fields::from(vec![
            Field::new("bytes", DataType::Binary, true),
            Field::new("path", DataType::Utf8, true),
        ]);
        let mut dataset_rows: Vec<(String, Vec<Vec<f32>>)> = Vec::new();
        for (c, cam) in self.spec.cameras.iter().enumerate() {
            let key = format!("{IMAGE_PREFIX}{}", cam.name);
            let mut pngs = Vec::with_capacity(n);
            let mut channel = [
                StatsAccumulator::new(1),
                StatsAccumulator::new(1),
                StatsAccumulator::new(1),
            ];
            let mut channel_values: Vec<Vec<f32>> = vec![Vec::new(); 3];
            for frame in frames {
                let rgb = &frame.images[c];
                if self.video.is_none() {
                    pngs.push(encode_png(cam.width, cam.height, rgb).map_err(|e| {
                        DataError::Invalid(format!("episode {episode}, '{key}': {e}"))
                    })?);
                }
                for (k, acc) in channel.iter_mut().enumerate() {
                    let values: Vec<f32> = rgb
                        .iter()
                        .skip(k)
                        .step_by(3)
                        .map(|&v| v as f32 / 255.0)
                        .collect();
                    acc.push_rows(&values);
                    if self.video.is_some() {
                        channel_values[k].extend(values);
                    }
                }
            }
            if self.video.is_some() {
                dataset_rows.push((key.clone(), channel_values));
            }
            if self.video.is_none() {
                let paths: Vec<String> = (0..n).map(|f| format!("frame_{f:06}.png")).collect();
                let bytes = BinaryArray::from_iter_values(pngs.iter());
                let image = StructArray::new(
                    image_fields.clone(),
                    vec![
                        Arc::new(bytes) as ArrayRef,
                        Arc::new(StringArray::from(paths)),
                    ],
                    None,
                );
                fields.push(Field::new(
                    &key,
                    DataType::Struct(image_fields.clone()),
                    true,
                ));
                columns.push(Arc::new(image));
            }
            // LeRobot stores image stats per channel with shape [3, 1, 1].
            let per_channel: Vec<_> = channel.into_iter().map(StatsAccumulator::finish).collect();
            let nest = |f: fn(&crate::FeatureStats) -> f32| -> Value {
                Value::Array(per_channel.iter().map(|s| json!([[f(s)]])).collect())
            };
            stats.insert(
                key,
                json!({
                    "min": nest(|s| s.min[0]), "max": nest(|s| s.max[0]),
                    "mean": nest(|s| s.mean[0]), "std": nest(|s| s.std[0]),
                    "count": [n],
                }),
            );
        }
        for (key, dim, get) in [
            (
                STATE_KEY,
                self.spec.state_names.len(),
                (|f: &FrameRecord| &f.state) as fn(&FrameRecord) -> &Vec<f32>,
            ),
            (
                ACTION_KEY,
                self.spec.action_names.len(),
                |f: &FrameRecord| &f.action,
            ),
            (
                ENV_STATE_KEY,
                self.spec.environment_state_names.len(),
                |f: &FrameRecord| &f.environment_state,
            ),
        ] {
            if dim == 0 && key == ENV_STATE_KEY {
                continue;
            }
            let values: Vec<f32> = frames.iter().flat_map(|f| get(f).iter().copied()).collect();
            let mut acc = StatsAccumulator::new(dim);
            acc.push_rows(&values);
            dataset_rows.push((key.to_string(), vec![values.clone()]));
            stats.insert(key.to_string(), vector_stats_json(acc));
            let item = Arc::new(Field::new("item", DataType::Float32, true));
            let list = FixedSizeListArray::try_new(
                item.clone(),
                dim as i32,
                Arc::new(Float32Array::from(values)),
                None,
            )
            .map_err(|e| DataError::Invalid(format!("episode {episode}, '{key}': {e}")))?;
            fields.push(Field::new(
                key,
                DataType::FixedSizeList(item, dim as i32),
                true,
            ));
            columns.push(Arc::new(list));
        }
        let fps = self.spec.fps as f32;
        let timestamps: Vec<f32> = (0..n).map(|f| f as f32 / fps).collect();
        let first = self.frames as i64;
        let ints: [(&str, Vec<i64>); 4] = [
            ("frame_index", (0..n as i64).collect()),
            ("episode_index", vec![episode as i64; n]),
            ("index", (first..first + n as i64).collect()),
            ("task_index", vec![task_index; n]),
        ];
        let mut acc = StatsAccumulator::new(1);
        acc.push_rows(&timestamps);
        dataset_rows.push(("timestamp".into(), vec![timestamps.clone()]));
        stats.insert("timestamp".into(), vector_stats_json(acc));
        fields.push(Field::new("timestamp", DataType::Float32, true));
        columns.push(Arc::new(Float32Array::from(timestamps)));
        for (name, values) in ints {
            let mut acc = StatsAccumulator::new(1);
            let as_f32: Vec<f32> = values.iter().map(|&v| v as f32).collect();
            acc.push_rows(&as_f32);
            dataset_rows.push((name.into(), vec![as_f32]));
            stats.insert(name.into(), vector_stats_json(acc));
            fields.push(Field::new(name, DataType::Int64, true));
            columns.push(Arc::new(Int64Array::from(values)));
        }

        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| DataError::Invalid(format!("episode {episode}: {e}")))?;
        if self.video.is_some() {
            self.add_video_episode(task, frames, batch, dataset_rows)?;
            self.episodes += 1;
            self.frames += n;
            return Ok(());
        }
        let rel = PathBuf::from(format!(
            "data/chunk-{:03}/episode_{episode:06}.parquet",
            episode / CHUNKS_SIZE
        ));
        let path = self.staged.path().join(&rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(DataError::io(parent))?;
        }
        let parquet_err = |e: parquet::errors::ParquetError| DataError::Parquet {
            at: crate::error::Location {
                path: path.clone(),
                episode: Some(episode),
                column: None,
            },
            message: e.to_string(),
        };
        let file = File::create(&path).map_err(DataError::io(&path))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let mut writer = ArrowWriter::try_new(file, schema, Some(props)).map_err(parquet_err)?;
        writer.write(&batch).map_err(parquet_err)?;
        writer.close().map_err(parquet_err)?;

        self.episodes_jsonl
            .push_str(&json!({"episode_index": episode, "tasks": [task], "length": n}).to_string());
        self.episodes_jsonl.push('\n');
        self.stats_jsonl
            .push_str(&json!({"episode_index": episode, "stats": stats}).to_string());
        self.stats_jsonl.push('\n');
        self.episodes += 1;
        self.frames += n;
        Ok(())
    }

    /// v3.0: append the episode's rows to the current data file and its frames to each
    /// camera's MP4 (a keyframe first), starting new files past LeRobot's sizes.
    fn add_video_episode(
        &mut self,
        task: &str,
        frames: &[FrameRecord],
        batch: RecordBatch,
        dataset_rows: Vec<(String, Vec<Vec<f32>>)>,
    ) -> Result<(), DataError> {
        let episode = self.episodes;
        let first = self.frames as i64;
        let n = frames.len();
        let staged = self.staged.path().to_path_buf();
        let fps = self.spec.fps;
        let layout = self.video.as_mut().expect("video layout");
        let rolled = |bytes: u64, limit_mb: f64| bytes as f64 >= limit_mb * 1024.0 * 1024.0;
        let sizes = layout.sizes;
        if layout
            .data
            .as_ref()
            .is_some_and(|(_, _, w)| rolled(w.bytes_written() as u64, sizes.data_files_size_in_mb))
            && let Some((_, _, w)) = layout.data.take()
        {
            w.close()
                .map_err(|e| DataError::Invalid(format!("closing a data file: {e}")))?;
        }
        if layout.data.is_none() {
            let file_index = layout.next_data_file;
            layout.next_data_file += 1;
            let (chunk, file) = (file_index / CHUNKS_SIZE, file_index % CHUNKS_SIZE);
            let path = staged.join(fill_v30(V30_DATA_PATH, "", chunk, file));
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(DataError::io(parent))?;
            }
            let handle = File::create(&path).map_err(DataError::io(&path))?;
            let props = WriterProperties::builder()
                .set_compression(Compression::SNAPPY)
                .build();
            let writer = ArrowWriter::try_new(handle, batch.schema(), Some(props))
                .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
            layout.data = Some((chunk, file, writer));
        }
        let (chunk, file, writer) = layout.data.as_mut().expect("opened");
        writer
            .write(&batch)
            // One row group per episode, as LeRobot's writer makes them.
            .and_then(|_| writer.flush())
            .map_err(|e| DataError::Invalid(format!("episode {episode}: data file: {e}")))?;
        let rows = &mut layout.episodes;
        rows.index.push(episode as i64);
        rows.tasks.push(task.to_string());
        rows.length.push(n as i64);
        rows.data_chunk.push(*chunk as i64);
        rows.data_file.push(*file as i64);
        rows.from_index.push(first);
        rows.to_index.push(first + n as i64);

        for (c, cam) in self.spec.cameras.iter().enumerate() {
            let key = format!("{IMAGE_PREFIX}{}", cam.name);
            if layout.cameras[c]
                .as_ref()
                .is_some_and(|(_, _, w)| rolled(w.bytes(), sizes.video_files_size_in_mb))
                && let Some((_, _, w)) = layout.cameras[c].take()
            {
                w.finish()?;
            }
            if layout.cameras[c].is_none() {
                let file_index = layout.next_video_file[c];
                layout.next_video_file[c] += 1;
                let (chunk, file) = (file_index / CHUNKS_SIZE, file_index % CHUNKS_SIZE);
                let path = staged.join(fill_v30(V30_VIDEO_PATH, &key, chunk, file));
                let writer =
                    Av1Mp4Writer::create(&path, cam.width, cam.height, fps, layout.options)?;
                layout.cameras[c] = Some((chunk, file, writer));
            }
            let (chunk, file, writer) = layout.cameras[c].as_mut().expect("opened");
            let from = writer.duration_s();
            for (f, frame) in frames.iter().enumerate() {
                writer.push_rgb(&frame.images[c], f == 0)?;
            }
            let to = writer.duration_s();
            let spans = &mut rows.videos[c];
            spans.0.push(*chunk as i64);
            spans.1.push(*file as i64);
            spans.2.push(from);
            spans.3.push(to);
        }
        for (key, values) in dataset_rows {
            let (_, accs) = layout
                .stats
                .iter_mut()
                .find(|(k, _)| *k == key)
                .expect("a statistic per feature");
            for (acc, v) in accs.iter_mut().zip(&values) {
                acc.push_rows(v);
            }
        }
        Ok(())
    }

    /// Put an extra file into `meta/` (e.g. provenance of generated data); LeRobot ignores
    /// files it does not know.
    pub fn write_meta_file(&self, name: &str, bytes: &[u8]) -> Result<(), DataError> {
        if name.contains('/') || name.contains("..") {
            return Err(DataError::Invalid(format!(
                "meta file name '{name}' must be a plain file name"
            )));
        }
        Ok(write_atomic(
            &self.staged.path().join("meta").join(name),
            bytes,
        )?)
    }

    /// Write the metadata and move the dataset into place.
    pub fn finish(mut self) -> Result<PathBuf, DataError> {
        let features = self.features_json();
        if let Some(layout) = self.video.take() {
            return self.finish_video(*layout, features);
        }
        let s = &self.spec;
        let info = json!({
            "codebase_version": "v2.1",
            "robot_type": s.robot_type,
            "total_episodes": self.episodes,
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "total_videos": 0,
            "total_chunks": self.episodes.div_ceil(CHUNKS_SIZE),
            "chunks_size": CHUNKS_SIZE,
            "fps": s.fps,
            "splits": {"train": format!("0:{}", self.episodes)},
            "data_path": DATA_PATH,
            "video_path": null,
            "features": features,
        });
        let meta = self.staged.path().join("meta");
        let text = serde_json::to_string_pretty(&info).expect("JSON value");
        write_atomic(&meta.join("info.json"), text.as_bytes())?;
        let tasks: String = self
            .tasks
            .iter()
            .enumerate()
            .map(|(i, t)| json!({"task_index": i, "task": t}).to_string() + "\n")
            .collect();
        write_atomic(&meta.join("tasks.jsonl"), tasks.as_bytes())?;
        write_atomic(&meta.join("episodes.jsonl"), self.episodes_jsonl.as_bytes())?;
        write_atomic(
            &meta.join("episodes_stats.jsonl"),
            self.stats_jsonl.as_bytes(),
        )?;
        Ok(self.staged.commit()?)
    }

    /// v3.0: close the files, then write `meta/episodes`, `meta/tasks.parquet`,
    /// `meta/stats.json` and `info.json`.
    fn finish_video(
        self,
        mut layout: VideoLayout,
        features: serde_json::Map<String, Value>,
    ) -> Result<PathBuf, DataError> {
        let staged = self.staged.path().to_path_buf();
        let sizes = layout.sizes;
        if let Some((_, _, writer)) = layout.data.take() {
            writer
                .close()
                .map_err(|e| DataError::Invalid(format!("closing a data file: {e}")))?;
        }
        for camera in layout.cameras.iter_mut() {
            if let Some((_, _, writer)) = camera.take() {
                writer.finish()?;
            }
        }
        let rows = &layout.episodes;
        let int = |v: &[i64]| Arc::new(Int64Array::from(v.to_vec())) as ArrayRef;
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for task in &rows.tasks {
            tasks.values().append_value(task);
            tasks.append(true);
        }
        let zeros = vec![0i64; rows.index.len()];
        let mut columns: Vec<(String, ArrayRef)> = vec![
            ("episode_index".into(), int(&rows.index)),
            ("tasks".into(), Arc::new(tasks.finish())),
            ("length".into(), int(&rows.length)),
            ("data/chunk_index".into(), int(&rows.data_chunk)),
            ("data/file_index".into(), int(&rows.data_file)),
            ("dataset_from_index".into(), int(&rows.from_index)),
            ("dataset_to_index".into(), int(&rows.to_index)),
        ];
        for (cam, (chunk, file, from, to)) in self.spec.cameras.iter().zip(&rows.videos) {
            let key = format!("{IMAGE_PREFIX}{}", cam.name);
            columns.push((format!("videos/{key}/chunk_index"), int(chunk)));
            columns.push((format!("videos/{key}/file_index"), int(file)));
            columns.push((
                format!("videos/{key}/from_timestamp"),
                Arc::new(Float64Array::from(from.clone())),
            ));
            columns.push((
                format!("videos/{key}/to_timestamp"),
                Arc::new(Float64Array::from(to.clone())),
            ));
        }
        columns.push(("meta/episodes/chunk_index".into(), int(&zeros)));
        columns.push(("meta/episodes/file_index".into(), int(&zeros)));
        let batch = RecordBatch::try_from_iter(columns)
            .map_err(|e| DataError::Invalid(format!("meta/episodes: {e}")))?;
        write_parquet(&staged.join(V30_EPISODES_PATH), &batch)?;

        // LeRobot reads tasks.parquet with pandas, the task string as the index.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null},
            ],
            "attributes": {},
            "creator": {"library": "oflow", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.3.3",
        });
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ])
        .with_metadata(HashMap::from([("pandas".to_string(), pandas.to_string())]));
        let batch = RecordBatch::try_new(
            Arc::new(schema),
            vec![
                int(&(0..self.tasks.len() as i64).collect::<Vec<_>>()),
                Arc::new(StringArray::from(self.tasks.clone())),
            ],
        )
        .map_err(|e| DataError::Invalid(format!("meta/tasks.parquet: {e}")))?;
        write_parquet(&staged.join("meta/tasks.parquet"), &batch)?;

        let mut stats = serde_json::Map::new();
        for (key, accs) in layout.stats {
            let value = if accs.len() == 3 {
                // A camera: per channel, shaped [3, 1, 1] as LeRobot stores image stats.
                let per: Vec<_> = accs.into_iter().map(StatsAccumulator::finish).collect();
                let nest = |f: fn(&crate::FeatureStats) -> f32| -> Value {
                    Value::Array(per.iter().map(|s| json!([[f(s)]])).collect())
                };
                json!({"min": nest(|s| s.min[0]), "max": nest(|s| s.max[0]),
                       "mean": nest(|s| s.mean[0]), "std": nest(|s| s.std[0]),
                       "count": [per[0].count]})
            } else {
                vector_stats_json(accs.into_iter().next().expect("one accumulator"))
            };
            stats.insert(key, value);
        }
        let meta = staged.join("meta");
        let text = serde_json::to_string_pretty(&Value::Object(stats)).expect("JSON value");
        write_atomic(&meta.join("stats.json"), text.as_bytes())?;

        let s = &self.spec;
        let info = json!({
            "codebase_version": "v3.0",
            "robot_type": s.robot_type,
            "total_episodes": self.episodes,
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": size_json(sizes.data_files_size_in_mb),
            "video_files_size_in_mb": size_json(sizes.video_files_size_in_mb),
            "fps": s.fps,
            "splits": {"train": format!("0:{}", self.episodes)},
            "data_path": V30_DATA_PATH,
            "video_path": V30_VIDEO_PATH,
            "features": features,
        });
        let text = serde_json::to_string_pretty(&info).expect("JSON value");
        write_atomic(&meta.join("info.json"), text.as_bytes())?;
        Ok(self.staged.commit()?)
    }

    /// info.json's `features`: cameras as `image` (v2.1) or `video` with its `info` block.
    fn features_json(&self) -> serde_json::Map<String, Value> {
        let s = &self.spec;
        let mut features = serde_json::Map::new();
        for cam in &s.cameras {
            let key = format!("{IMAGE_PREFIX}{}", cam.name);
            let feature = if self.video.is_some() {
                json!({
                    "dtype": "video",
                    "shape": [cam.height, cam.width, 3],
                    "names": ["height", "width", "channels"],
                    "info": {
                        "video.height": cam.height,
                        "video.width": cam.width,
                        "video.codec": "av1",
                        "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false,
                        "video.fps": s.fps,
                        "video.channels": 3,
                        "has_audio": false,
                    },
                })
            } else {
                json!({"dtype": "image", "shape": [cam.height, cam.width, 3], "names": ["height", "width", "channel"]})
            };
            features.insert(key, feature);
        }
        features.insert(
            STATE_KEY.into(),
            json!({"dtype": "float32", "shape": [s.state_names.len()], "names": s.state_names}),
        );
        features.insert(
            ACTION_KEY.into(),
            json!({"dtype": "float32", "shape": [s.action_names.len()], "names": s.action_names}),
        );
        if !s.environment_state_names.is_empty() {
            features.insert(
                ENV_STATE_KEY.into(),
                json!({"dtype": "float32", "shape": [s.environment_state_names.len()], "names": s.environment_state_names}),
            );
        }
        features.insert(
            "timestamp".into(),
            json!({"dtype": "float32", "shape": [1], "names": null}),
        );
        for name in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(
                name.into(),
                json!({"dtype": "int64", "shape": [1], "names": null}),
            );
        }
        features
    }
}

/// A v3.0 path template filled for camera `key` (empty for data files).
fn fill_v30(template: &str, key: &str, chunk: usize, file: usize) -> String {
    template
        .replace("{video_key}", key)
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
}

/// One parquet file holding `batch` (snappy, as LeRobot writes its metadata), with `batch`'s
/// schema metadata also as the file's key-value metadata, where pandas looks for it.
fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), DataError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(DataError::io(parent))?;
    }
    let fail = |e: parquet::errors::ParquetError| DataError::Parquet {
        at: crate::error::Location {
            path: path.to_path_buf(),
            episode: None,
            column: None,
        },
        message: e.to_string(),
    };
    let file = File::create(path).map_err(DataError::io(path))?;
    let mut kv: Vec<_> = batch
        .schema()
        .metadata()
        .iter()
        .map(|(k, v)| parquet::file::metadata::KeyValue::new(k.clone(), v.clone()))
        .collect();
    kv.sort_by(|a, b| a.key.cmp(&b.key));
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata((!kv.is_empty()).then_some(kv))
        .build();
    let mut writer = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(fail)?;
    writer.write(batch).map_err(fail)?;
    writer.close().map_err(fail)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{LeRobotDataset, Version};

    fn spec(width: u32, height: u32) -> DatasetSpec {
        DatasetSpec {
            fps: 10,
            robot_type: "test".into(),
            cameras: vec![CameraSpec {
                name: "top".into(),
                height,
                width,
            }],
            state_names: vec!["x".into(), "y".into()],
            action_names: vec!["dx".into()],
            environment_state_names: vec![],
        }
    }

    fn frame(e: usize, f: usize) -> FrameRecord {
        let (w, h) = (32usize, 24usize);
        let mut rgb = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let block = (x / 8 + y / 8 + f / 2 + e) % 3;
                rgb.extend_from_slice(&[
                    (40 + 80 * block) as u8,
                    (60 + 2 * y) as u8,
                    (30 + 3 * x) as u8,
                ]);
            }
        }
        FrameRecord {
            images: vec![rgb],
            state: vec![e as f32, f as f32],
            action: vec![0.5],
            environment_state: vec![],
        }
    }

    fn write_video(out: &Path, lengths: &[usize]) {
        let mut writer =
            DatasetWriter::create_video(out, spec(32, 24), false, Av1Options::default()).unwrap();
        for (e, &n) in lengths.iter().enumerate() {
            let frames: Vec<_> = (0..n).map(|f| frame(e, f)).collect();
            writer
                .add_episode(["push it", "reach it"][e % 2], &frames)
                .unwrap();
        }
        writer.finish().unwrap();
    }

    #[test]
    fn video_datasets_read_back_as_v30_with_every_frame_near_its_rendering() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("v");
        let lengths = [5, 3, 6];
        write_video(&out, &lengths);
        let dataset = LeRobotDataset::open(&out).unwrap();
        assert_eq!(dataset.version(), Version::V3_0);
        assert_eq!(dataset.num_frames(), 14);
        assert_eq!(dataset.tasks(), ["push it", "reach it"]);
        assert_eq!(dataset.video_keys(), ["observation.images.top"]);
        let mut from = 0.0;
        for (e, &n) in lengths.iter().enumerate() {
            let meta = &dataset.episodes()[e];
            let span = &meta.videos["observation.images.top"];
            assert!((span.from_timestamp - from).abs() < 1e-12, "{e}: {span:?}");
            from += n as f64 / 10.0;
            let episode = dataset.read_episode(e).unwrap();
            assert_eq!(
                episode.vector("observation.state").unwrap().row(n - 1),
                &[e as f32, (n - 1) as f32]
            );
            for f in 0..n {
                let got = episode.image("observation.images.top", f).unwrap();
                let want = &frame(e, f).images[0];
                let mse = got
                    .rgb
                    .iter()
                    .zip(want)
                    .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
                    .sum::<f64>()
                    / want.len() as f64;
                let psnr = 10.0 * (255.0f64.powi(2) / mse.max(1e-9)).log10();
                assert!(psnr > 35.0, "episode {e} frame {f}: {psnr:.1} dB");
            }
        }
        let stats: Value =
            serde_json::from_slice(&std::fs::read(out.join("meta/stats.json")).unwrap()).unwrap();
        assert_eq!(
            stats["observation.images.top"]["count"],
            json!([14 * 32 * 24])
        );
        assert_eq!(stats["observation.state"]["max"], json!([2.0, 5.0]));
        // LeRobot's reader finds the task string as the pandas index.
        use parquet::file::reader::{FileReader, SerializedFileReader};
        let tasks =
            SerializedFileReader::new(File::open(out.join("meta/tasks.parquet")).unwrap()).unwrap();
        let kv = tasks
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .unwrap();
        let pandas = kv.iter().find(|kv| kv.key == "pandas").unwrap();
        let pandas: Value = serde_json::from_str(pandas.value.as_deref().unwrap()).unwrap();
        assert_eq!(pandas["index_columns"], json!(["task"]));
    }

    /// Tiny sizes make every episode start new data and video files: the reader follows each
    /// episode to its files, and `from_timestamp` restarts at 0 in each new MP4.
    #[test]
    fn v30_files_roll_over_at_their_sizes_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("v");
        let sizes = FileSizes {
            data_files_size_in_mb: 0.001,
            video_files_size_in_mb: 0.0001,
        };
        let mut writer =
            DatasetWriter::create_video(&out, spec(32, 24), false, Av1Options::default())
                .unwrap()
                .with_file_sizes(sizes)
                .unwrap();
        let lengths = [5, 3, 6, 4];
        for (e, &n) in lengths.iter().enumerate() {
            let frames: Vec<_> = (0..n).map(|f| frame(e, f)).collect();
            writer.add_episode("push it", &frames).unwrap();
        }
        writer.finish().unwrap();
        let count = |sub: &str| std::fs::read_dir(out.join(sub)).unwrap().count();
        assert!(count("data/chunk-000") > 1, "one data file");
        assert!(
            count("videos/observation.images.top/chunk-000") > 1,
            "one video file"
        );
        let info: Value =
            serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["data_files_size_in_mb"], json!(0.001));
        let dataset = LeRobotDataset::open(&out).unwrap();
        let mut files = std::collections::BTreeSet::new();
        for (e, &n) in lengths.iter().enumerate() {
            let meta = &dataset.episodes()[e];
            let span = &meta.videos["observation.images.top"];
            if files.insert(span.file.clone()) {
                assert_eq!(span.from_timestamp, 0.0, "episode {e} opens {span:?}");
            }
            let episode = dataset.read_episode(e).unwrap();
            assert_eq!(
                episode.vector("observation.state").unwrap().row(n - 1),
                &[e as f32, (n - 1) as f32]
            );
            for f in 0..n {
                let got = episode.image("observation.images.top", f).unwrap();
                let want = &frame(e, f).images[0];
                let mse = got
                    .rgb
                    .iter()
                    .zip(want)
                    .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
                    .sum::<f64>()
                    / want.len() as f64;
                let psnr = 10.0 * (255.0f64.powi(2) / mse.max(1e-9)).log10();
                assert!(psnr > 35.0, "episode {e} frame {f}: {psnr:.1} dB");
            }
        }
        assert!(files.len() > 1);
        assert_eq!(dataset.validate_images().unwrap(), 18);

        let e = DatasetWriter::create_video(
            &dir.path().join("w"),
            spec(32, 24),
            false,
            Av1Options::default(),
        )
        .unwrap()
        .with_file_sizes(FileSizes {
            data_files_size_in_mb: 0.0,
            ..sizes
        })
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("data_files_size_in_mb is 0"), "{e}");
    }

    #[test]
    fn the_same_episodes_write_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        write_video(&a, &[4, 3]);
        write_video(&b, &[4, 3]);
        let files = |root: &Path| -> Vec<(String, Vec<u8>)> {
            let mut out = Vec::new();
            let mut stack = vec![root.to_path_buf()];
            while let Some(dir) = stack.pop() {
                for entry in std::fs::read_dir(dir).unwrap() {
                    let path = entry.unwrap().path();
                    if path.is_dir() {
                        stack.push(path);
                    } else {
                        let rel = path.strip_prefix(root).unwrap().display().to_string();
                        out.push((rel, std::fs::read(&path).unwrap()));
                    }
                }
            }
            out.sort();
            out
        };
        let (fa, fb) = (files(&a), files(&b));
        assert_eq!(
            fa.len(),
            6,
            "{:?}",
            fa.iter().map(|f| &f.0).collect::<Vec<_>>()
        );
        for ((name, x), (_, y)) in fa.iter().zip(&fb) {
            assert!(x == y, "{name} differs between two identical runs");
        }
    }

    #[test]
    fn odd_camera_sizes_are_refused_before_anything_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("odd");
        let e = DatasetWriter::create_video(&out, spec(33, 24), false, Av1Options::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("'top' is 33x24") && e.contains("even"), "{e}");
        assert!(!out.exists());
    }
}
