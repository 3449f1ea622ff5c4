//! Writing LeRobot v2.1 datasets, the way LeRobot's Python stack lays them out.
//!
//! The dataset is built in a hidden staging folder beside the target and renamed into place
//! by [`DatasetWriter::finish`]; until then no complete-looking dataset exists at the target,
//! and an existing dataset there is only replaced when the caller allowed it.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray,
    StructArray,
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
use crate::{ACTION_KEY, ENV_STATE_KEY, IMAGE_PREFIX, STATE_KEY};

/// Episodes per `chunk-XXX` folder (LeRobot's default).
const CHUNKS_SIZE: usize = 1000;
const DATA_PATH: &str = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";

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

/// Builds a v2.1 dataset episode by episode.
pub struct DatasetWriter {
    staged: StagedDir,
    spec: DatasetSpec,
    tasks: Vec<String>,
    episodes_jsonl: String,
    stats_jsonl: String,
    episodes: usize,
    frames: usize,
}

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
        })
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
        for (c, cam) in self.spec.cameras.iter().enumerate() {
            let key = format!("{IMAGE_PREFIX}{}", cam.name);
            let mut pngs = Vec::with_capacity(n);
            let mut channel = [
                StatsAccumulator::new(1),
                StatsAccumulator::new(1),
                StatsAccumulator::new(1),
            ];
            for frame in frames {
                let rgb = &frame.images[c];
                pngs.push(
                    encode_png(cam.width, cam.height, rgb).map_err(|e| {
                        DataError::Invalid(format!("episode {episode}, '{key}': {e}"))
                    })?,
                );
                for (k, acc) in channel.iter_mut().enumerate() {
                    let values: Vec<f32> = rgb
                        .iter()
                        .skip(k)
                        .step_by(3)
                        .map(|&v| v as f32 / 255.0)
                        .collect();
                    acc.push_rows(&values);
                }
            }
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
        stats.insert("timestamp".into(), vector_stats_json(acc));
        fields.push(Field::new("timestamp", DataType::Float32, true));
        columns.push(Arc::new(Float32Array::from(timestamps)));
        for (name, values) in ints {
            let mut acc = StatsAccumulator::new(1);
            acc.push_rows(&values.iter().map(|&v| v as f32).collect::<Vec<_>>());
            stats.insert(name.into(), vector_stats_json(acc));
            fields.push(Field::new(name, DataType::Int64, true));
            columns.push(Arc::new(Int64Array::from(values)));
        }

        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| DataError::Invalid(format!("episode {episode}: {e}")))?;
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
    pub fn finish(self) -> Result<PathBuf, DataError> {
        let s = &self.spec;
        let mut features = serde_json::Map::new();
        for cam in &s.cameras {
            features.insert(
                format!("{IMAGE_PREFIX}{}", cam.name),
                json!({"dtype": "image", "shape": [cam.height, cam.width, 3], "names": ["height", "width", "channel"]}),
            );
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
}
