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
    #[serde(deserialize_with = "whole::usizes")]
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
    #[serde(deserialize_with = "whole::usize")]
    pub total_episodes: usize,
    /// Frame count over all episodes.
    #[serde(deserialize_with = "whole::usize")]
    pub total_frames: usize,
    /// Distinct task count.
    #[serde(deserialize_with = "whole::usize")]
    pub total_tasks: usize,
    /// Episodes per chunk folder.
    #[serde(deserialize_with = "whole::usize")]
    pub chunks_size: usize,
    /// Frames per second.
    #[serde(deserialize_with = "whole::u32")]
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

/// Whole numbers as LeRobot's writers and converters store them: a JSON integer, or a float
/// with no fractional part (`30.0`, which Python's `json` and LeRobot's reader take where an
/// integer is meant). A fraction, a negative number or one out of range is refused by value.
pub(crate) mod whole {
    use std::fmt;
    use std::marker::PhantomData;

    use serde::de::{Deserialize, Deserializer, Error, Unexpected, Visitor};

    struct Whole<T>(PhantomData<T>);

    impl<T: TryFrom<u64>> Visitor<'_> for Whole<T> {
        type Value = T;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            let name = std::any::type_name::<T>();
            write!(f, "{name} (a whole number; 30.0 reads as 30)")
        }

        fn visit_u64<E: Error>(self, v: u64) -> Result<T, E> {
            T::try_from(v).map_err(|_| E::invalid_value(Unexpected::Unsigned(v), &self))
        }

        fn visit_i64<E: Error>(self, v: i64) -> Result<T, E> {
            match u64::try_from(v) {
                Ok(v) => self.visit_u64(v),
                Err(_) => Err(E::invalid_value(Unexpected::Signed(v), &self)),
            }
        }

        fn visit_f64<E: Error>(self, v: f64) -> Result<T, E> {
            // Integral and exactly representable: 2^53 is where f64 stops counting by one.
            if v.fract() == 0.0 && (0.0..=9_007_199_254_740_992.0).contains(&v) {
                self.visit_u64(v as u64)
            } else {
                Err(E::invalid_value(Unexpected::Float(v), &self))
            }
        }
    }

    /// One whole number, for `Vec`s of them.
    struct Item(usize);

    impl<'de> Deserialize<'de> for Item {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            d.deserialize_any(Whole(PhantomData)).map(Item)
        }
    }

    pub(crate) fn usize<'de, D: Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
        d.deserialize_any(Whole(PhantomData))
    }

    pub(crate) fn u32<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
        d.deserialize_any(Whole(PhantomData))
    }

    pub(crate) fn usizes<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<usize>, D::Error> {
        let items = Vec::<Item>::deserialize(d)?;
        Ok(items.into_iter().map(|i| i.0).collect())
    }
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

    fn info_with(fps: &str, frames: &str, shape: &str) -> Result<InfoJson, String> {
        oflow_core::config::parse_json(&format!(
            r#"{{"codebase_version": "v2.1", "total_episodes": 1, "total_frames": {frames},
                "total_tasks": 1, "chunks_size": 1000.0, "fps": {fps},
                "data_path": "data/e{{episode_index}}.parquet",
                "features": {{"observation.state": {{"dtype": "float32", "shape": {shape}}}}}}}"#
        ))
    }

    #[test]
    fn integral_floats_read_as_whole_numbers_and_fractions_are_refused_by_field() {
        let info = info_with("30.0", "429.0", "[2.0]").unwrap();
        assert_eq!(
            (info.fps, info.total_frames, info.chunks_size),
            (30, 429, 1000)
        );
        assert_eq!(info.features["observation.state"].shape, vec![2]);
        // Written back as integers.
        let text = serde_json::to_string(&info).unwrap();
        assert!(
            text.contains("\"fps\":30,") && text.contains("\"shape\":[2]"),
            "{text}"
        );

        let e = info_with("29.97", "429", "[2]").unwrap_err();
        assert!(
            e.contains("field `fps`")
                && e.contains("floating point `29.97`")
                && e.contains("expected u32"),
            "{e}"
        );
        let e = info_with("30", "-3", "[2]").unwrap_err();
        assert!(
            e.contains("field `total_frames`") && e.contains("integer `-3`"),
            "{e}"
        );
        let e = info_with("30", "3", "[2.5]").unwrap_err();
        assert!(
            e.contains("observation.state.shape[0]") && e.contains("2.5"),
            "{e}"
        );
        let e = info_with("4294967296", "3", "[2]").unwrap_err();
        assert!(e.contains("field `fps`") && e.contains("4294967296"), "{e}");
    }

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
