//! `meta/info.json`: the dataset's self-description.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// One feature (column) as info.json describes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureInfo {
    /// `float32`, `int64`, `image`, `video`, `string`, ...
    pub dtype: String,
    /// Shape per frame: `[D]` for vectors, `[H, W, C]` for images, `[1]` for scalars.
    pub shape: Vec<usize>,
    /// Dimension names (a list, a map, or null).
    #[serde(default)]
    pub names: Value,
    /// Keys this crate does not interpret (e.g. `info` of video features), kept on rewrite.
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

impl FeatureInfo {
    /// Product of the shape.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Image stored in parquet.
    pub fn is_image(&self) -> bool {
        self.dtype == "image"
    }

    /// Image stored as an external video file.
    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }
}

/// `meta/info.json` (the keys shared by v2.1 and v3.0; others are kept in `extra`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InfoJson {
    /// `v2.1` or `v3.0`.
    pub codebase_version: String,
    /// Robot name.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Episode count.
    pub total_episodes: usize,
    /// Frame count over all episodes.
    pub total_frames: usize,
    /// Distinct task count.
    pub total_tasks: usize,
    /// Episodes per chunk folder.
    pub chunks_size: usize,
    /// Frames per second.
    pub fps: u32,
    /// Named splits, e.g. `{"train": "0:50"}`.
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    /// Data file path template, relative to the root.
    pub data_path: String,
    /// Video file path template, if any feature is a video.
    #[serde(default)]
    pub video_path: Option<String>,
    /// Features by key.
    pub features: BTreeMap<String, FeatureInfo>,
    /// Version-specific keys (`total_chunks`, `data_files_size_in_mb`, ...).
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// Fill a LeRobot path template such as `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.
pub(crate) fn format_template(template: &str, values: &[(&str, usize)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(start) = rest.find('{') {
        out.push_str(&rest[..start]);
        let end = rest[start..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in path template '{template}'"))?
            + start;
        let field = &rest[start + 1..end];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("unknown placeholder '{name}' in path template '{template}'"))?;
        // Python's `{name:06d}`: an optional zero flag and width, then `d`.
        let digits = spec.strip_suffix('d').unwrap_or(spec);
        let width: usize = if digits.is_empty() {
            0
        } else {
            digits.parse().map_err(|_| {
                format!(
                    "format spec '{spec}' of '{name}' in path template '{template}': expected a width such as 03d"
                )
            })?
        };
        // A usize has at most 20 digits; a wider field is a corrupt template, not a path.
        if width > 20 {
            return Err(format!(
                "format spec '{spec}' of '{name}' in path template '{template}': width {width}, expected at most 20"
            ));
        }
        out.push_str(&format!("{value:0width$}"));
        rest = &rest[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python_format() {
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            format_template(t, &[("episode_chunk", 1), ("episode_index", 1042)]).unwrap(),
            "data/chunk-001/episode_001042.parquet"
        );
        assert!(format_template("{nope}", &[]).unwrap_err().contains("nope"));
        assert_eq!(format_template("e{i}", &[("i", 7)]).unwrap(), "e7");
        // Found by the fuzz harness: a width past what `format!` takes panicked.
        let err = format_template("{i:4294967297}", &[("i", 1)]).unwrap_err();
        assert!(
            err.contains("width 4294967297, expected at most 20"),
            "{err}"
        );
        let err = format_template("{i:x6d}", &[("i", 1)]).unwrap_err();
        assert!(err.contains("format spec 'x6d'"), "{err}");
    }
}
