//! Reading LeRobot v2.1 and v3.0 datasets, one episode at a time.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};

use crate::error::{DataError, Location};
use crate::image::{RgbImage, decode_png};
use crate::info::{FeatureInfo, InfoJson, format_template};
use crate::page_check::check_page_sizes;
use crate::video::VideoReader;

/// LeRobot's default `tolerance_s`: a parquet timestamp must have a video frame closer than
/// this (s).
pub const VIDEO_TOLERANCE_S: f64 = 1e-4;

/// The on-disk format version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    /// One parquet file per episode, JSON-lines metadata.
    V2_1,
    /// Multi-episode parquet files, parquet metadata.
    V3_0,
}

impl Version {
    /// `v2.1` or `v3.0`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Version::V2_1 => "v2.1",
            Version::V3_0 => "v3.0",
        }
    }
}

/// Per-episode metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// Episode index.
    pub index: usize,
    /// Frame count.
    pub length: usize,
    /// Task strings of the episode.
    pub tasks: Vec<String>,
    /// Parquet file holding its frames, relative to the root.
    pub data_file: PathBuf,
    /// Where each video camera's frames of the episode are, by feature key.
    pub videos: BTreeMap<String, VideoSpan>,
}

/// Where one camera's frames of an episode sit in a video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    /// The MP4 file, relative to the root.
    pub file: PathBuf,
    /// Time (s) in the file of the episode's timestamp 0: 0 in v2.1 (a file per episode), the
    /// episode's `videos/{key}/from_timestamp` in v3.0.
    pub from_timestamp: f64,
}

/// The frames of one camera in an episode: PNG bytes from parquet, or frames of a video file
/// decoded when asked for.
#[derive(Clone)]
enum CameraFrames {
    Png(Vec<Vec<u8>>),
    Video {
        file: PathBuf,
        /// The video frame of each row.
        frames: Vec<usize>,
        reader: Arc<Mutex<VideoReader>>,
    },
}

impl std::fmt::Debug for CameraFrames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CameraFrames::Png(frames) => write!(f, "Png({} frames)", frames.len()),
            CameraFrames::Video { file, frames, .. } => {
                write!(f, "Video({}, {} frames)", file.display(), frames.len())
            }
        }
    }
}

impl CameraFrames {
    fn len(&self) -> usize {
        match self {
            CameraFrames::Png(frames) => frames.len(),
            CameraFrames::Video { frames, .. } => frames.len(),
        }
    }
}

/// A float vector feature of one episode: `len × dim`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct VectorColumn {
    /// Values per frame.
    pub dim: usize,
    /// `len * dim` values.
    pub data: Vec<f32>,
}

impl VectorColumn {
    /// Frame count.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The values of frame `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// One episode's frames, with images still PNG- or video-encoded (decoded on demand: video
/// frames asked for in order are decoded once each, forward from a keyframe).
#[derive(Debug, Clone)]
pub struct Episode {
    /// Episode index.
    pub index: usize,
    /// Frame count.
    pub length: usize,
    /// Per-frame task index.
    pub task_index: Vec<i64>,
    /// Per-frame timestamps (s).
    pub timestamps: Vec<f32>,
    vectors: BTreeMap<String, VectorColumn>,
    images: BTreeMap<String, CameraFrames>,
    source: PathBuf,
}

impl Episode {
    /// A float vector feature (`observation.state`, `action`, ...).
    pub fn vector(&self, key: &str) -> Result<&VectorColumn, DataError> {
        self.vectors.get(key).ok_or_else(|| {
            DataError::Invalid(format!(
                "episode {} has no vector feature '{key}' (has: {})",
                self.index,
                self.vectors.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }

    /// Keys of the vector features read.
    pub fn vector_keys(&self) -> impl Iterator<Item = &str> {
        self.vectors.keys().map(String::as_str)
    }

    /// Keys of the image features read.
    pub fn image_keys(&self) -> impl Iterator<Item = &str> {
        self.images.keys().map(String::as_str)
    }

    fn camera(&self, key: &str, frame: usize) -> Result<&CameraFrames, DataError> {
        let camera = self.images.get(key).ok_or_else(|| {
            DataError::Invalid(format!(
                "episode {} has no image feature '{key}'",
                self.index
            ))
        })?;
        if frame >= camera.len() {
            return Err(DataError::Invalid(format!(
                "episode {} has {} frames, asked for frame {frame}",
                self.index,
                camera.len()
            )));
        }
        Ok(camera)
    }

    /// Whether camera `key` is a video stream (else PNG in parquet).
    pub fn is_video(&self, key: &str) -> bool {
        matches!(self.images.get(key), Some(CameraFrames::Video { .. }))
    }

    /// The PNG bytes of camera `key` at `frame` (an error for a video camera, which has none).
    pub fn image_png(&self, key: &str, frame: usize) -> Result<&[u8], DataError> {
        match self.camera(key, frame)? {
            CameraFrames::Png(frames) => Ok(&frames[frame]),
            CameraFrames::Video { file, .. } => Err(DataError::Invalid(format!(
                "episode {}, camera '{key}' is a video stream ({}): it has no PNG bytes; \
                 decode it with Episode::image",
                self.index,
                file.display()
            ))),
        }
    }

    /// Decode camera `key` at `frame` to RGB8.
    pub fn image(&self, key: &str, frame: usize) -> Result<RgbImage, DataError> {
        match self.camera(key, frame)? {
            CameraFrames::Png(frames) => {
                decode_png(&frames[frame]).map_err(|message| DataError::Image {
                    at: Location {
                        path: self.source.clone(),
                        episode: Some(self.index),
                        column: Some(key.to_string()),
                    },
                    frame,
                    message,
                })
            }
            CameraFrames::Video {
                file,
                frames,
                reader,
            } => {
                let mut reader = reader.lock().unwrap_or_else(|p| p.into_inner());
                let index = frames[frame];
                let time = reader.timestamps()[index];
                reader.frame_rgb(index).map_err(|e| DataError::Video {
                    at: at(file, Some(self.index), Some(key)),
                    message: format!(
                        "frame {frame} (video frame {index} at {time:.4} s): {}",
                        e.0
                    ),
                })
            }
        }
    }
}

/// An opened dataset: metadata in memory, frames read per episode.
#[derive(Debug, Clone)]
pub struct LeRobotDataset {
    root: PathBuf,
    info: InfoJson,
    version: Version,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
}

fn read_json_file(path: &Path) -> Result<serde_json::Value, DataError> {
    let text = std::fs::read_to_string(path).map_err(DataError::io(path))?;
    serde_json::from_str(&text).map_err(|e| DataError::Json {
        path: path.to_path_buf(),
        line: String::new(),
        message: format!("invalid JSON: {e}"),
    })
}

fn read_jsonl<T: serde::de::DeserializeOwned>(
    path: &Path,
    root: &Path,
) -> Result<Vec<T>, DataError> {
    if !path.exists() {
        return Err(DataError::MissingMeta {
            path: path.to_path_buf(),
            root: root.to_path_buf(),
        });
    }
    let text = std::fs::read_to_string(path).map_err(DataError::io(path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            oflow_core::config::parse_json(l).map_err(|message| DataError::Json {
                path: path.to_path_buf(),
                line: format!(" on line {}", i + 1),
                message,
            })
        })
        .collect()
}

#[derive(serde::Deserialize)]
struct TaskLine {
    #[serde(deserialize_with = "crate::info::whole::usize")]
    task_index: usize,
    task: String,
}

#[derive(serde::Deserialize)]
struct EpisodeLine {
    #[serde(deserialize_with = "crate::info::whole::usize")]
    episode_index: usize,
    #[serde(default)]
    tasks: Vec<String>,
    #[serde(deserialize_with = "crate::info::whole::usize")]
    length: usize,
}

fn at(path: &Path, episode: Option<usize>, column: Option<&str>) -> Location {
    Location {
        path: path.to_path_buf(),
        episode,
        column: column.map(str::to_string),
    }
}

fn parquet_err(
    path: &Path,
    episode: Option<usize>,
) -> impl Fn(parquet::errors::ParquetError) -> DataError + '_ {
    move |e| DataError::Parquet {
        at: at(path, episode, None),
        message: e.to_string(),
    }
}

/// Run `read` (a parquet read of `path`), turning a panic inside the parquet and arrow crates
/// (they have known ones on corrupt files) into an error that names the file, so that no
/// panic escapes this crate's API.
fn guard<T>(
    path: &Path,
    episode: Option<usize>,
    read: impl FnOnce() -> Result<T, DataError>,
) -> Result<T, DataError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)).unwrap_or_else(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(DataError::Parquet {
            at: at(path, episode, None),
            message: format!(
                "the parquet reader panicked ({message}): the file is corrupt in a way the \
                 parquet crate does not check (worth reporting upstream with the file)"
            ),
        })
    })
}

/// Read `columns` of `path` (all rows, or `rows = (skip, take)`), selected by root index.
fn read_columns(
    path: &Path,
    episode: Option<usize>,
    columns: &[&str],
    rows: Option<(usize, usize)>,
) -> Result<Vec<(String, Vec<ArrayRef>)>, DataError> {
    guard(path, episode, || {
        read_columns_unguarded(path, episode, columns, rows)
    })
}

fn read_columns_unguarded(
    path: &Path,
    episode: Option<usize>,
    columns: &[&str],
    rows: Option<(usize, usize)>,
) -> Result<Vec<(String, Vec<ArrayRef>)>, DataError> {
    let file = File::open(path).map_err(DataError::io(path))?;
    let file_len = file.metadata().map_err(DataError::io(path))?.len();
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file.try_clone().map_err(DataError::io(path))?)
            .map_err(parquet_err(path, episode))?;
    let schema = builder.schema().clone();
    let mut indices = Vec::with_capacity(columns.len());
    for c in columns {
        let i = schema.index_of(c).map_err(|_| DataError::MissingColumn {
            at: at(path, episode, Some(c)),
        })?;
        indices.push(i);
    }
    // parquet reserves what a page header claims before it can tell the header is corrupt.
    let leaves = builder.parquet_schema();
    check_page_sizes(&file, file_len, builder.metadata(), |leaf| {
        leaf < leaves.num_columns() && indices.contains(&leaves.get_column_root_idx(leaf))
    })
    .map_err(|message| DataError::Parquet {
        at: at(path, episode, None),
        message,
    })?;
    let mask = ProjectionMask::roots(builder.parquet_schema(), indices.iter().copied());
    let mut builder = builder.with_projection(mask).with_batch_size(4096);
    if let Some((skip, take)) = rows {
        builder = builder.with_row_selection(RowSelection::from(vec![
            RowSelector::skip(skip),
            RowSelector::select(take),
        ]));
    }
    let reader = builder.build().map_err(parquet_err(path, episode))?;
    let mut out: Vec<(String, Vec<ArrayRef>)> = columns
        .iter()
        .map(|c| (c.to_string(), Vec::new()))
        .collect();
    // The projected batch keeps the file's column order; map names back.
    for batch in reader {
        let batch: RecordBatch = batch.map_err(|e| DataError::Parquet {
            at: at(path, episode, None),
            message: e.to_string(),
        })?;
        for (name, arrays) in &mut out {
            let column = batch
                .column_by_name(name)
                .ok_or_else(|| DataError::MissingColumn {
                    at: at(path, episode, Some(name)),
                })?;
            arrays.push(column.clone());
        }
    }
    Ok(out)
}

fn type_name(t: &DataType) -> String {
    format!("{t}")
}

/// Append the float values of a primitive float array.
fn push_floats(array: &dyn Array, out: &mut Vec<f32>) -> bool {
    if let Some(a) = array.as_primitive_opt::<Float32Type>() {
        out.extend(a.values().iter());
        true
    } else if let Some(a) = array.as_primitive_opt::<Float64Type>() {
        out.extend(a.values().iter().map(|&v| v as f32));
        true
    } else {
        false
    }
}

/// The rows of a variable-length list column (`list` or `large_list`), if it is one.
fn list_rows(array: &ArrayRef) -> Option<Vec<ArrayRef>> {
    if let Some(list) = array.as_list_opt::<i32>() {
        Some((0..list.len()).map(|i| list.value(i)).collect())
    } else {
        array
            .as_list_opt::<i64>()
            .map(|list| (0..list.len()).map(|i| list.value(i)).collect())
    }
}

/// Decode a float vector column (fixed-size list, list, large list, or a bare float column
/// for 1-element features) and check every row has `dim` values.
fn vector_values(arrays: &[ArrayRef], dim: usize, loc: &Location) -> Result<Vec<f32>, DataError> {
    let mut data = Vec::new();
    let mut row = 0usize;
    let bad = |found: String| DataError::Column {
        at: loc.clone(),
        expected: format!("a float32 vector of {dim} values per frame"),
        found,
    };
    for array in arrays {
        if let Some(list) = array.as_fixed_size_list_opt() {
            if list.value_length() as usize != dim {
                return Err(bad(format!("fixed_size_list of {}", list.value_length())));
            }
            for i in 0..list.len() {
                if !push_floats(list.value(i).as_ref(), &mut data) {
                    return Err(bad(type_name(array.data_type())));
                }
            }
        } else if let Some(rows) = list_rows(array) {
            for (i, value) in rows.into_iter().enumerate() {
                if value.len() != dim {
                    return Err(bad(format!(
                        "a list of {} values at row {}",
                        value.len(),
                        row + i
                    )));
                }
                if !push_floats(value.as_ref(), &mut data) {
                    return Err(bad(type_name(array.data_type())));
                }
            }
        } else if dim == 1 && push_floats(array.as_ref(), &mut data) {
        } else {
            return Err(bad(type_name(array.data_type())));
        }
        row += array.len();
    }
    Ok(data)
}

fn int_values(arrays: &[ArrayRef], loc: &Location) -> Result<Vec<i64>, DataError> {
    let mut out = Vec::new();
    for array in arrays {
        if let Some(a) = array.as_primitive_opt::<Int64Type>() {
            out.extend(a.values().iter());
        } else if let Some(a) = array.as_primitive_opt::<Int32Type>() {
            out.extend(a.values().iter().map(|&v| v as i64));
        } else {
            return Err(DataError::Column {
                at: loc.clone(),
                expected: "int64".into(),
                found: type_name(array.data_type()),
            });
        }
    }
    Ok(out)
}

/// PNG bytes of an image column (`struct<bytes: binary, path: string>`); a null `bytes`
/// falls back to the file at `path`, relative to the dataset root.
fn image_values(
    arrays: &[ArrayRef],
    loc: &Location,
    root: &Path,
) -> Result<Vec<Vec<u8>>, DataError> {
    let mut out = Vec::new();
    let expected = "struct<bytes: binary, path: string> (an image embedded in parquet)";
    for array in arrays {
        let s = array.as_struct_opt().ok_or_else(|| DataError::Column {
            at: loc.clone(),
            expected: expected.into(),
            found: type_name(array.data_type()),
        })?;
        let bytes = s.column_by_name("bytes").ok_or_else(|| DataError::Column {
            at: loc.clone(),
            expected: expected.into(),
            found: type_name(array.data_type()),
        })?;
        let paths = s
            .column_by_name("path")
            .and_then(|p| p.as_string_opt::<i32>().cloned());
        for i in 0..s.len() {
            let cell: Option<&[u8]> = if let Some(b) = bytes.as_binary_opt::<i32>() {
                (!b.is_null(i)).then(|| b.value(i))
            } else if let Some(b) = bytes.as_binary_opt::<i64>() {
                (!b.is_null(i)).then(|| b.value(i))
            } else {
                return Err(DataError::Column {
                    at: loc.clone(),
                    expected: expected.into(),
                    found: type_name(array.data_type()),
                });
            };
            match cell {
                Some(b) => out.push(b.to_vec()),
                None => {
                    let rel = paths
                        .as_ref()
                        .filter(|p| !p.is_null(i))
                        .map(|p| p.value(i).to_string())
                        .ok_or_else(|| DataError::Column {
                            at: loc.clone(),
                            expected: "image bytes or a path".into(),
                            found: format!("both null at row {}", out.len()),
                        })?;
                    let file = root.join(&rel);
                    out.push(std::fs::read(&file).map_err(DataError::io(file))?);
                }
            }
        }
    }
    Ok(out)
}

impl LeRobotDataset {
    /// Open a dataset root: reads and checks metadata, not frames.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let info_path = root.join("meta/info.json");
        if !info_path.exists() {
            return Err(DataError::MissingMeta {
                path: info_path,
                root: root.to_path_buf(),
            });
        }
        let value = read_json_file(&info_path)?;
        let info: InfoJson =
            oflow_core::config::from_json_value(value).map_err(|message| DataError::Json {
                path: info_path.clone(),
                line: String::new(),
                message,
            })?;
        let version = match info.codebase_version.as_str() {
            "v2.1" | "v2.0" => Version::V2_1,
            "v3.0" => Version::V3_0,
            other => {
                return Err(DataError::UnsupportedVersion {
                    path: info_path,
                    found: other.to_string(),
                });
            }
        };
        let (tasks, episodes) = match version {
            Version::V2_1 => Self::read_meta_v21(root, &info)?,
            Version::V3_0 => Self::read_meta_v30(root, &info)?,
        };
        if episodes.len() != info.total_episodes {
            return Err(DataError::Inconsistent {
                path: info_path,
                message: format!(
                    "total_episodes is {} but the episode metadata lists {}",
                    info.total_episodes,
                    episodes.len()
                ),
            });
        }
        let frames: usize = episodes.iter().map(|e| e.length).sum();
        if frames != info.total_frames {
            return Err(DataError::Inconsistent {
                path: info_path,
                message: format!(
                    "total_frames is {} but the episode lengths sum to {frames}",
                    info.total_frames
                ),
            });
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
            version,
            tasks,
            episodes,
        })
    }

    fn read_meta_v21(
        root: &Path,
        info: &InfoJson,
    ) -> Result<(Vec<String>, Vec<EpisodeMeta>), DataError> {
        let tasks_path = root.join("meta/tasks.jsonl");
        let mut lines: Vec<TaskLine> = read_jsonl(&tasks_path, root)?;
        lines.sort_by_key(|t| t.task_index);
        let tasks: Vec<String> = lines.into_iter().map(|t| t.task).collect();
        let episodes_path = root.join("meta/episodes.jsonl");
        let mut lines: Vec<EpisodeLine> = read_jsonl(&episodes_path, root)?;
        lines.sort_by_key(|e| e.episode_index);
        let chunk = info.chunks_size.max(1);
        let video_keys = video_feature_keys(info);
        let episodes = lines
            .into_iter()
            .map(|e| {
                let values = [
                    ("episode_chunk", e.episode_index / chunk),
                    ("episode_index", e.episode_index),
                ];
                let mut videos = BTreeMap::new();
                for key in &video_keys {
                    let file = video_file(root, info, key, &values)?;
                    videos.insert(
                        key.clone(),
                        VideoSpan {
                            file,
                            from_timestamp: 0.0,
                        },
                    );
                }
                let rel = format_template(
                    &info.data_path,
                    &[
                        ("episode_chunk", e.episode_index / chunk),
                        ("episode_index", e.episode_index),
                    ],
                )
                .map_err(|message| DataError::Inconsistent {
                    path: root.join("meta/info.json"),
                    message,
                })?;
                Ok(EpisodeMeta {
                    index: e.episode_index,
                    length: e.length,
                    tasks: e.tasks,
                    data_file: PathBuf::from(rel),
                    videos,
                })
            })
            .collect::<Result<Vec<_>, DataError>>()?;
        Ok((tasks, episodes))
    }

    fn read_meta_v30(
        root: &Path,
        info: &InfoJson,
    ) -> Result<(Vec<String>, Vec<EpisodeMeta>), DataError> {
        let tasks_path = root.join("meta/tasks.parquet");
        if !tasks_path.exists() {
            return Err(DataError::MissingMeta {
                path: tasks_path,
                root: root.to_path_buf(),
            });
        }
        // The task string is the pandas index: named `task` (lerobot ≥ 0.5) or unnamed.
        let task_column = guard(&tasks_path, None, || {
            let file = File::open(&tasks_path).map_err(DataError::io(&tasks_path))?;
            let builder = ParquetRecordBatchReaderBuilder::try_new(file)
                .map_err(parquet_err(&tasks_path, None))?;
            let schema = builder.schema();
            ["task", "__index_level_0__"]
                .into_iter()
                .find(|c| schema.index_of(c).is_ok())
                .ok_or_else(|| DataError::MissingColumn {
                    at: at(&tasks_path, None, Some("task")),
                })
        })?;
        let columns = read_columns(&tasks_path, None, &["task_index", task_column], None)?;
        let indices = int_values(&columns[0].1, &at(&tasks_path, None, Some("task_index")))?;
        let mut names = Vec::new();
        for array in &columns[1].1 {
            let s = array
                .as_string_opt::<i32>()
                .ok_or_else(|| DataError::Column {
                    at: at(&tasks_path, None, Some(task_column)),
                    expected: "string".into(),
                    found: type_name(array.data_type()),
                })?;
            names.extend((0..s.len()).map(|i| s.value(i).to_string()));
        }
        let mut pairs: Vec<(i64, String)> = indices.into_iter().zip(names).collect();
        pairs.sort();
        let tasks = pairs.into_iter().map(|(_, t)| t).collect();

        let meta_dir = root.join("meta/episodes");
        let mut files = Vec::new();
        collect_parquet(&meta_dir, &mut files).map_err(DataError::io(&meta_dir))?;
        files.sort();
        if files.is_empty() {
            return Err(DataError::MissingMeta {
                path: meta_dir.join("chunk-000/file-000.parquet"),
                root: root.to_path_buf(),
            });
        }
        let mut episodes = Vec::new();
        for file in files {
            let video_keys = video_feature_keys(info);
            let video_columns: Vec<[String; 3]> = video_keys
                .iter()
                .map(|k| {
                    ["chunk_index", "file_index", "from_timestamp"]
                        .map(|c| format!("videos/{k}/{c}"))
                })
                .collect();
            let mut names = vec![
                "episode_index",
                "tasks",
                "length",
                "data/chunk_index",
                "data/file_index",
            ];
            names.extend(video_columns.iter().flatten().map(String::as_str));
            let cols = read_columns(&file, None, &names, None)?;
            let mut spans: Vec<(Vec<i64>, Vec<i64>, Vec<f64>)> = Vec::new();
            for (v, [c, f, t]) in video_columns.iter().enumerate() {
                let base = 5 + 3 * v;
                spans.push((
                    int_values(&cols[base].1, &at(&file, None, Some(c)))?,
                    int_values(&cols[base + 1].1, &at(&file, None, Some(f)))?,
                    f64_values(&cols[base + 2].1, &at(&file, None, Some(t)))?,
                ));
            }
            let index = int_values(&cols[0].1, &at(&file, None, Some("episode_index")))?;
            let length = int_values(&cols[2].1, &at(&file, None, Some("length")))?;
            let chunk = int_values(&cols[3].1, &at(&file, None, Some("data/chunk_index")))?;
            let file_index = int_values(&cols[4].1, &at(&file, None, Some("data/file_index")))?;
            let mut tasks: Vec<Vec<String>> = Vec::new();
            for array in &cols[1].1 {
                let list = array
                    .as_list_opt::<i32>()
                    .ok_or_else(|| DataError::Column {
                        at: at(&file, None, Some("tasks")),
                        expected: "list<string>".into(),
                        found: type_name(array.data_type()),
                    })?;
                for i in 0..list.len() {
                    let v = list.value(i);
                    let s = v.as_string_opt::<i32>().ok_or_else(|| DataError::Column {
                        at: at(&file, None, Some("tasks")),
                        expected: "list<string>".into(),
                        found: type_name(array.data_type()),
                    })?;
                    tasks.push((0..s.len()).map(|j| s.value(j).to_string()).collect());
                }
            }
            for k in 0..index.len() {
                let rel = format_template(
                    &info.data_path,
                    &[
                        ("chunk_index", chunk[k] as usize),
                        ("file_index", file_index[k] as usize),
                    ],
                )
                .map_err(|message| DataError::Inconsistent {
                    path: root.join("meta/info.json"),
                    message,
                })?;
                let mut videos = BTreeMap::new();
                for (key, (chunks, files, from)) in video_keys.iter().zip(&spans) {
                    let values = [
                        ("chunk_index", chunks[k] as usize),
                        ("file_index", files[k] as usize),
                    ];
                    videos.insert(
                        key.clone(),
                        VideoSpan {
                            file: video_file(root, info, key, &values)?,
                            from_timestamp: from[k],
                        },
                    );
                }
                episodes.push(EpisodeMeta {
                    index: index[k] as usize,
                    length: length[k] as usize,
                    tasks: tasks.get(k).cloned().unwrap_or_default(),
                    data_file: PathBuf::from(rel),
                    videos,
                });
            }
        }
        episodes.sort_by_key(|e| e.index);
        Ok((tasks, episodes))
    }

    /// The dataset root.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Parsed `meta/info.json`.
    pub fn info(&self) -> &InfoJson {
        &self.info
    }

    /// Format version.
    pub fn version(&self) -> Version {
        self.version
    }

    /// Frames per second.
    pub fn fps(&self) -> u32 {
        self.info.fps
    }

    /// Task strings by task index.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// Episode count.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Frame count.
    pub fn num_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.length).sum()
    }

    /// Metadata of every episode, by position.
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    /// Features by key.
    pub fn features(&self) -> &BTreeMap<String, FeatureInfo> {
        &self.info.features
    }

    /// Keys of the camera features: images embedded in parquet and video streams.
    pub fn image_keys(&self) -> Vec<String> {
        self.features()
            .iter()
            .filter(|(_, f)| f.is_image() || f.is_video())
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// Keys of the camera features stored as video files.
    pub fn video_keys(&self) -> Vec<String> {
        video_feature_keys(&self.info)
    }

    /// Keys of float vector features (state, action, ...), excluding `timestamp`.
    pub fn vector_keys(&self) -> Vec<String> {
        self.features()
            .iter()
            .filter(|(k, f)| {
                k.as_str() != "timestamp" && (f.dtype == "float32" || f.dtype == "float64")
            })
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// The shape info.json declares for `key`.
    pub fn feature(&self, key: &str) -> Result<&FeatureInfo, DataError> {
        self.features().get(key).ok_or_else(|| {
            DataError::Invalid(format!(
                "{}: no feature '{key}' (features: {})",
                self.root.join("meta/info.json").display(),
                self.features()
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
    }

    /// Read episode at position `i` with all vector and image features.
    pub fn read_episode(&self, i: usize) -> Result<Episode, DataError> {
        self.read_episode_with(i, true)
    }

    /// Read episode at position `i` without images (for statistics and action windows).
    pub fn read_episode_vectors(&self, i: usize) -> Result<Episode, DataError> {
        self.read_episode_with(i, false)
    }

    fn read_episode_with(&self, i: usize, images: bool) -> Result<Episode, DataError> {
        let meta = self.episodes.get(i).ok_or_else(|| {
            DataError::Invalid(format!(
                "episode position {i} is out of range: the dataset has {} episodes",
                self.episodes.len()
            ))
        })?;
        let path = self.root.join(&meta.data_file);
        let e = Some(meta.index);
        let rows = match self.version {
            Version::V2_1 => None,
            Version::V3_0 => Some(self.locate_rows(&path, meta)?),
        };
        let vector_keys = self.vector_keys();
        let (image_keys, video_keys) = if images {
            let parquet: Vec<String> = self
                .features()
                .iter()
                .filter(|(_, f)| f.is_image())
                .map(|(k, _)| k.clone())
                .collect();
            (parquet, self.video_keys())
        } else {
            (Vec::new(), Vec::new())
        };
        let mut columns: Vec<&str> =
            vec!["episode_index", "frame_index", "timestamp", "task_index"];
        columns.extend(vector_keys.iter().map(String::as_str));
        columns.extend(image_keys.iter().map(String::as_str));
        let data = read_columns(&path, e, &columns, rows)?;
        let get = |name: &str| &data.iter().find(|(n, _)| n == name).expect("requested").1;

        let episode_index = int_values(get("episode_index"), &at(&path, e, Some("episode_index")))?;
        let length = episode_index.len();
        if length != meta.length {
            return Err(DataError::Inconsistent {
                path: path.clone(),
                message: format!(
                    "episode {} has {length} rows but its metadata says length {}",
                    meta.index, meta.length
                ),
            });
        }
        if let Some(bad) = episode_index.iter().find(|&&v| v != meta.index as i64) {
            return Err(DataError::Inconsistent {
                path: path.clone(),
                message: format!("episode {}: a row has episode_index {bad}", meta.index),
            });
        }
        let frame_index = int_values(get("frame_index"), &at(&path, e, Some("frame_index")))?;
        if let Some((k, v)) = frame_index
            .iter()
            .enumerate()
            .find(|(k, v)| **v != *k as i64)
        {
            return Err(DataError::Inconsistent {
                path: path.clone(),
                message: format!(
                    "episode {}: row {k} has frame_index {v}, expected {k}",
                    meta.index
                ),
            });
        }
        let timestamps = vector_values(get("timestamp"), 1, &at(&path, e, Some("timestamp")))?;
        let task_index = int_values(get("task_index"), &at(&path, e, Some("task_index")))?;
        let mut vectors = BTreeMap::new();
        for key in &vector_keys {
            let dim = self.info.features[key].numel();
            let data = vector_values(get(key), dim, &at(&path, e, Some(key)))?;
            vectors.insert(key.clone(), VectorColumn { dim, data });
        }
        let mut image_map = BTreeMap::new();
        for key in &image_keys {
            let frames = image_values(get(key), &at(&path, e, Some(key)), &self.root)?;
            image_map.insert(key.clone(), CameraFrames::Png(frames));
        }
        for key in &video_keys {
            image_map.insert(key.clone(), self.open_video(meta, key, &timestamps)?);
        }
        Ok(Episode {
            index: meta.index,
            length,
            task_index,
            timestamps,
            vectors,
            images: image_map,
            source: path,
        })
    }

    /// Open camera `key`'s video for `meta`'s episode and find the frame of every row: the one
    /// nearest `from_timestamp + timestamp`, refused beyond [`VIDEO_TOLERANCE_S`].
    fn open_video(
        &self,
        meta: &EpisodeMeta,
        key: &str,
        timestamps: &[f32],
    ) -> Result<CameraFrames, DataError> {
        let span = meta
            .videos
            .get(key)
            .ok_or_else(|| DataError::Inconsistent {
                path: self.root.join("meta"),
                message: format!(
                    "episode {} has no video span for camera '{key}'",
                    meta.index
                ),
            })?;
        let file = self.root.join(&span.file);
        let fail = |message: String| DataError::Video {
            at: at(&file, Some(meta.index), Some(key)),
            message,
        };
        if !file.exists() {
            return Err(fail(
                "the video file is missing (info.json's video_path names it)".into(),
            ));
        }
        let reader = VideoReader::open(&file).map_err(|e| fail(e.0))?;
        let shape = &self.info.features[key].shape;
        if shape.len() == 3
            && (shape[0], shape[1]) != (reader.height() as usize, reader.width() as usize)
        {
            return Err(fail(format!(
                "the stream is {}x{} but info.json's shape {:?} says {}x{} (width x height)",
                reader.width(),
                reader.height(),
                shape,
                shape[1],
                shape[0]
            )));
        }
        let mut frames = Vec::with_capacity(timestamps.len());
        for (row, &ts) in timestamps.iter().enumerate() {
            let time = span.from_timestamp + ts as f64;
            let (index, distance) = reader.nearest_frame(time);
            // LeRobot accepts a frame strictly closer than its tolerance.
            if distance.is_nan() || distance >= VIDEO_TOLERANCE_S {
                let nearest = reader
                    .timestamps()
                    .get(index)
                    .map(|t| {
                        format!(
                            "the nearest video frame ({index} of {}) is at {t:.6} s",
                            reader.frame_count()
                        )
                    })
                    .unwrap_or_else(|| "the stream has no frames".into());
                return Err(fail(format!(
                    "frame {row} (timestamp {ts:.6} s, {time:.6} s into the file): {nearest}, \
                     {distance:.6} s away; LeRobot's tolerance is {VIDEO_TOLERANCE_S} s \
                     (the video and the parquet timestamps disagree)"
                )));
            }
            frames.push(index);
        }
        Ok(CameraFrames::Video {
            file,
            frames,
            reader: Arc::new(Mutex::new(reader)),
        })
    }

    /// Rows of a v3.0 multi-episode file that hold `meta`'s episode, from its
    /// `episode_index` column (small, read alone).
    fn locate_rows(&self, path: &Path, meta: &EpisodeMeta) -> Result<(usize, usize), DataError> {
        let e = Some(meta.index);
        let cols = read_columns(path, e, &["episode_index"], None)?;
        let all = int_values(&cols[0].1, &at(path, e, Some("episode_index")))?;
        let start = all
            .iter()
            .position(|&v| v == meta.index as i64)
            .ok_or_else(|| DataError::Inconsistent {
                path: path.to_path_buf(),
                message: format!("no rows for episode {}", meta.index),
            })?;
        let count = all[start..]
            .iter()
            .take_while(|&&v| v == meta.index as i64)
            .count();
        Ok((start, count))
    }

    /// Decode every image of every episode (a full integrity check; slow on big datasets).
    pub fn validate_images(&self) -> Result<usize, DataError> {
        let mut n = 0;
        for i in 0..self.num_episodes() {
            let episode = self.read_episode(i)?;
            let keys: Vec<String> = episode.image_keys().map(str::to_string).collect();
            for key in keys {
                let shape = &self.info.features[&key].shape;
                for f in 0..episode.length {
                    let image = episode.image(&key, f)?;
                    if shape.len() == 3
                        && (image.height as usize, image.width as usize) != (shape[0], shape[1])
                    {
                        return Err(DataError::Column {
                            at: at(&episode.source, Some(episode.index), Some(&key)),
                            expected: format!(
                                "{}x{} images (info.json shape {:?})",
                                shape[1], shape[0], shape
                            ),
                            found: format!("{}x{} at frame {f}", image.width, image.height),
                        });
                    }
                    n += 1;
                }
            }
        }
        Ok(n)
    }
}

/// Keys of the features stored as video files.
fn video_feature_keys(info: &InfoJson) -> Vec<String> {
    info.features
        .iter()
        .filter(|(_, f)| f.is_video())
        .map(|(k, _)| k.clone())
        .collect()
}

/// The video file of camera `key` from info.json's `video_path` template.
fn video_file(
    root: &Path,
    info: &InfoJson,
    key: &str,
    values: &[(&str, usize)],
) -> Result<PathBuf, DataError> {
    let info_path = root.join("meta/info.json");
    let template = info
        .video_path
        .as_deref()
        .ok_or_else(|| DataError::Inconsistent {
            path: info_path.clone(),
            message: format!(
                "feature '{key}' has dtype \"video\" but video_path is null: expected a template such as \
                 \"videos/{{video_key}}/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.mp4\""
            ),
        })?;
    // The camera key is a string, the other placeholders numbers.
    let template = template.replace("{video_key}", key);
    format_template(&template, values)
        .map(PathBuf::from)
        .map_err(|message| DataError::Inconsistent {
            path: info_path,
            message: format!("video_path: {message}"),
        })
}

/// f64 values of a float column (v3.0's `from_timestamp`; f32 would lose the tolerance in
/// long files).
fn f64_values(arrays: &[ArrayRef], loc: &Location) -> Result<Vec<f64>, DataError> {
    let mut out = Vec::new();
    for array in arrays {
        if let Some(a) = array.as_primitive_opt::<Float64Type>() {
            out.extend(a.values().iter());
        } else if let Some(a) = array.as_primitive_opt::<Float32Type>() {
            out.extend(a.values().iter().map(|&v| v as f64));
        } else {
            return Err(DataError::Column {
                at: loc.clone(),
                expected: "float64".into(),
                found: type_name(array.data_type()),
            });
        }
    }
    Ok(out)
}

fn collect_parquet(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_parquet(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "parquet") {
            out.push(path);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_inside_a_parquet_read_becomes_an_error_naming_the_file() {
        let path = Path::new("data/chunk-000/episode_000004.parquet");
        let err = guard::<()>(path, Some(4), || panic!("index {} out of bounds", 3)).unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(err, DataError::Parquet { .. })
                && text.contains("episode_000004.parquet")
                && text.contains("episode 4")
                && text.contains("panicked (index 3 out of bounds)"),
            "{text}"
        );
        // A static message, and reads that return normally, pass through.
        let err = guard::<()>(path, None, || panic!("static")).unwrap_err();
        assert!(err.to_string().contains("(static)"), "{err}");
        assert_eq!(guard(path, None, || Ok(7)).unwrap(), 7);
    }
}
