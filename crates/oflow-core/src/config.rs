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

/// Parse JSON text into `T`. The error names the field (a path such as
/// `features.observation.state.shape[0]`), what was found and what was expected, and the line
/// and column: serde_json's own message says what but not which field.
pub fn parse_json<T: DeserializeOwned>(text: &str) -> Result<T, String> {
    let mut de = serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut de).map_err(field_message)?;
    de.end().map_err(|e| format!("invalid JSON: {e}"))?;
    Ok(value)
}

/// [`parse_json`] for an already parsed JSON value (e.g. one section of checkpoint metadata);
/// the field path is relative to `value`.
pub fn from_json_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, String> {
    serde_path_to_error::deserialize(value).map_err(field_message)
}

fn field_message(e: serde_path_to_error::Error<serde_json::Error>) -> String {
    let path = e.path().to_string();
    let inner = e.into_inner();
    match inner.classify() {
        serde_json::error::Category::Syntax | serde_json::error::Category::Eof => {
            format!("invalid JSON: {inner}")
        }
        _ if path == "." => inner.to_string(),
        _ => format!("field `{path}`: {inner}"),
    }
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
    fn json_errors_name_the_field_the_value_and_the_expectation() {
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Feature {
            shape: Vec<usize>,
        }
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Info {
            total_frames: usize,
            features: std::collections::BTreeMap<String, Feature>,
        }
        let err = parse_json::<Info>(r#"{"total_frames": -3, "features": {}}"#).unwrap_err();
        assert!(
            err.starts_with("field `total_frames`: invalid value: integer `-3`, expected usize"),
            "{err}"
        );
        let err = parse_json::<Info>(
            "{\"total_frames\": 3,\n \"features\": {\"action\": {\"shape\": [2, \"x\"]}}}",
        )
        .unwrap_err();
        assert!(
            err.contains("field `features.action.shape[1]`")
                && err.contains("invalid type: string \"x\"")
                && err.contains("line 2"),
            "{err}"
        );
        // Syntax errors and trailing text have no field; serde_json's message stays.
        assert!(
            parse_json::<Info>("{")
                .unwrap_err()
                .starts_with("invalid JSON: EOF")
        );
        assert!(
            parse_json::<Vec<u8>>("[1] x")
                .unwrap_err()
                .starts_with("invalid JSON: trailing characters")
        );
        let value = serde_json::json!({"total_frames": 1, "features": {"a": {"shape": -1}}});
        let err = from_json_value::<Info>(value).unwrap_err();
        assert!(
            err.starts_with("field `features.a.shape`: invalid type"),
            "{err}"
        );
        assert_eq!(
            parse_json::<Info>(r#"{"total_frames": 2, "features": {}}"#)
                .unwrap()
                .total_frames,
            2
        );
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
