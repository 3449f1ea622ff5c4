//! Load TOML configs into typed structs, with errors that name the file, the line and the
//! offending field (serde's message already says what was expected).

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// Errors from reading a config file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The config file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML or does not match the expected structure.
    #[error("invalid config {path}: {message}")]
    Parse {
        /// The config file.
        path: PathBuf,
        /// toml's message: line, column, field and what was expected.
        message: String,
    },
    /// The value could not be turned back into TOML.
    #[error("cannot serialize config: {0}")]
    Serialize(String),
}

/// Read and parse a TOML file. Unknown fields are refused when the target type says
/// `#[serde(deny_unknown_fields)]`, which every oflow config does.
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    parse_toml(&text, path)
}

/// Parse TOML text; `origin` is only used in error messages.
pub fn parse_toml<T: DeserializeOwned>(text: &str, origin: &Path) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: origin.to_path_buf(),
        // toml's message spans several lines (it quotes the source); keep it on one.
        message: e
            .to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" "),
    })
}

/// Serialize a resolved config, e.g. to save it beside a run or inside a checkpoint.
pub fn to_toml_string<T: serde::Serialize>(value: &T) -> Result<String, ConfigError> {
    toml::to_string_pretty(value).map_err(|e| ConfigError::Serialize(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize, serde::Serialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        steps: u32,
        #[serde(default)]
        name: String,
    }

    #[test]
    fn parses_and_round_trips() {
        let demo: Demo = parse_toml("steps = 3\nname = 'x'", Path::new("demo.toml")).unwrap();
        assert_eq!(demo.steps, 3);
        let text = to_toml_string(&demo).unwrap();
        assert_eq!(parse_toml::<Demo>(&text, Path::new("again")).unwrap(), demo);
    }

    #[test]
    fn errors_name_the_file_and_field() {
        let err = parse_toml::<Demo>("steps = 'many'", Path::new("configs/x.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("configs/x.toml") && err.contains("steps"),
            "{err}"
        );
        assert!(!err.contains('\n'), "one line: {err}");
        let err = parse_toml::<Demo>("steps = 1\nstep = 2", Path::new("y.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("step"), "{err}");
        let err = load_toml::<Demo>(Path::new("/nonexistent/z.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/z.toml"), "{err}");
    }
}
