//! Dataset errors. Every variant names the file and, where it applies, the episode, the
//! column and what was expected.

use std::path::PathBuf;

/// Where in a dataset something went wrong.
#[derive(Debug, Clone)]
pub struct Location {
    /// The file.
    pub path: PathBuf,
    /// The episode, when known.
    pub episode: Option<usize>,
    /// The column, when known.
    pub column: Option<String>,
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some(e) = self.episode {
            write!(f, ": episode {e}")?;
        }
        if let Some(c) = &self.column {
            write!(f, ", column '{c}'")?;
        }
        Ok(())
    }
}

/// Errors from reading or writing datasets.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A required metadata file is absent.
    #[error("{path} is missing: is {root} a LeRobot dataset? (expected meta/info.json)")]
    MissingMeta {
        /// The missing file.
        path: PathBuf,
        /// The dataset root.
        root: PathBuf,
    },
    /// A JSON metadata file is malformed or holds a value of the wrong type or range.
    #[error("{path}{line}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// " on line N" for JSON-lines files.
        line: String,
        /// What is wrong: `invalid JSON: …` for text that does not parse, else the field,
        /// the value found and what was expected (`field `total_frames`: invalid value: …`).
        message: String,
    },
    /// `codebase_version` is not one this crate reads.
    #[error("{path}: codebase_version '{found}' is not supported: expected v2.1 or v3.0")]
    UnsupportedVersion {
        /// info.json.
        path: PathBuf,
        /// The version found.
        found: String,
    },
    /// The parquet file is truncated, corrupt or unreadable.
    #[error("{at}: cannot read parquet: {message}")]
    Parquet {
        /// Where.
        at: Location,
        /// The parquet/arrow message.
        message: String,
    },
    /// A column declared in info.json (or required) is absent from the file.
    #[error("{at}: column is missing from the file")]
    MissingColumn {
        /// Where.
        at: Location,
    },
    /// A column has the wrong arrow type or shape.
    #[error("{at}: expected {expected}, found {found}")]
    Column {
        /// Where.
        at: Location,
        /// What info.json or the format requires.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// An image cell is not a decodable PNG.
    #[error("{at}, frame {frame}: image is not a valid PNG: {message}")]
    Image {
        /// Where.
        at: Location,
        /// The frame within the episode.
        frame: usize,
        /// The decoder's message.
        message: String,
    },
    /// A camera's video file is missing, unreadable, in a codec this build does not decode,
    /// or disagrees with info.json or the parquet timestamps.
    #[error("{at}: {message}")]
    Video {
        /// The video file, the episode and the camera.
        at: Location,
        /// What is wrong, with the frame and timestamp where one applies.
        message: String,
    },
    /// Metadata disagree with each other or with the data.
    #[error("{path}: {message}")]
    Inconsistent {
        /// The file where the disagreement shows.
        path: PathBuf,
        /// What disagrees.
        message: String,
    },
    /// Bad arguments from the caller (unknown feature, episode index out of range, ...).
    #[error("{0}")]
    Invalid(String),
    /// Atomic output failed.
    #[error(transparent)]
    Artifact(#[from] oflow_core::ArtifactError),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> DataError {
        let path = path.into();
        move |source| DataError::Io { path, source }
    }
}
