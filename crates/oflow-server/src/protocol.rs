//! What a request must hold and what the server announces: the client-key mapping
//! ([`KeyMap`]), the policy's input contract ([`InputSpec`]), the connect-time metadata, and the
//! checks that turn a decoded request into an [`Observation`] or a message naming the key and
//! what was expected. Nothing here touches sockets or models.

use std::collections::BTreeMap;

use rmpv::Value;
use serde::{Deserialize, Serialize};

use crate::ProtocolError;
use crate::msgpack::{Dtype, Item, map, str_value};

/// Which client keys carry the policy's inputs. The defaults are the keys of openpi's LIBERO
/// example client (`observation/image`, `observation/state`, `prompt`); the MetaWorld client
/// uses the same ones.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyMap {
    /// The camera image, uint8 `[H, W, 3]`.
    pub image: String,
    /// The robot state, a float vector of the policy's state length.
    pub state: String,
    /// The language instruction, a string.
    pub prompt: String,
}

impl Default for KeyMap {
    fn default() -> Self {
        Self {
            image: "observation/image".into(),
            state: "observation/state".into(),
            prompt: "prompt".into(),
        }
    }
}

/// The policy's input and output contract, as the server announces and checks it.
#[derive(Debug, Clone, PartialEq)]
pub struct InputSpec {
    /// Steps per action chunk (H).
    pub action_horizon: usize,
    /// Values per action (D).
    pub action_dim: usize,
    /// Length of the state vector.
    pub state_dim: usize,
    /// `[height, width]` the image must have, or `None` when any size is resized.
    pub image_size: Option<[usize; 2]>,
    /// The image size announced when any size is accepted.
    pub preferred_image_size: [usize; 2],
    /// Extra entries for the metadata's `policy` map (variant, file, hashes).
    pub info: Vec<(String, String)>,
}

/// One checked observation, owned (it crosses to the inference thread).
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes, row-major RGB.
    pub rgb: Vec<u8>,
    /// The state, `state_dim` values.
    pub state: Vec<f32>,
    /// The instruction.
    pub prompt: String,
}

/// The metadata sent as the first (binary) message of every connection.
///
/// `observation` maps each expected client key to `{"dtype", "shape"}` so a generic client can
/// build a request (dtype `str` and shape `[]` for the instruction; `-1` never appears: a
/// resizing encoder announces its preferred size and says `"any_size": true`).
pub fn metadata(spec: &InputSpec, keys: &KeyMap, max_batch: usize) -> Value {
    let [h, w] = spec.image_size.unwrap_or(spec.preferred_image_size);
    let shape =
        |dims: &[usize]| Value::Array(dims.iter().map(|&d| Value::from(d as u64)).collect());
    let image = map(vec![
        ("dtype", str_value("uint8")),
        ("shape", shape(&[h, w, 3])),
        ("any_size", Value::Boolean(spec.image_size.is_none())),
    ]);
    let state = map(vec![
        ("dtype", str_value("float32")),
        ("shape", shape(&[spec.state_dim])),
    ]);
    let prompt = map(vec![("dtype", str_value("str")), ("shape", shape(&[]))]);
    let observation = Value::Map(vec![
        (str_value(&keys.image), image),
        (str_value(&keys.state), state),
        (str_value(&keys.prompt), prompt),
    ]);
    let info = Value::Map(
        spec.info
            .iter()
            .map(|(k, v)| (str_value(k), str_value(v)))
            .collect(),
    );
    map(vec![
        (
            "server",
            str_value(concat!("oflow ", env!("CARGO_PKG_VERSION"))),
        ),
        ("action_horizon", Value::from(spec.action_horizon as u64)),
        ("action_dim", Value::from(spec.action_dim as u64)),
        ("observation", observation),
        ("max_batch", Value::from(max_batch as u64)),
        ("policy", info),
    ])
}

/// Check a decoded request against the contract. Keys the policy does not use are ignored
/// (clients send extras such as a wrist image).
///
/// # Errors
/// A missing key, a wrong dtype or shape, a non-finite state value or an empty prompt, each
/// naming the client key and what was expected.
pub fn observation(
    items: &BTreeMap<String, Item>,
    spec: &InputSpec,
    keys: &KeyMap,
) -> Result<Observation, ProtocolError> {
    let get = |key: &str, expected: String| {
        items.get(key).ok_or_else(|| ProtocolError::Missing {
            key: key.to_string(),
            expected,
            present: items.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    };
    let wrong = |key: &str, expected: String, found: &Item| ProtocolError::Wrong {
        key: key.to_string(),
        expected,
        found: found.describe(),
    };

    let image_expected = match spec.image_size {
        Some([h, w]) => format!("a uint8 array of shape [{h}, {w}, 3]"),
        None => "a uint8 array of shape [H, W, 3]".to_string(),
    };
    let image = get(&keys.image, image_expected.clone())?;
    let Item::Array(img) = image else {
        return Err(wrong(&keys.image, image_expected, image));
    };
    let shape_ok = img.shape.len() == 3
        && img.shape[2] == 3
        && img.shape[0] > 0
        && img.shape[1] > 0
        && spec
            .image_size
            .is_none_or(|[h, w]| img.shape[0] == h && img.shape[1] == w);
    if img.dtype != Dtype::U8 || !shape_ok {
        return Err(wrong(&keys.image, image_expected, image));
    }

    let state_expected = format!("a float array of shape [{}]", spec.state_dim);
    let state_item = get(&keys.state, state_expected.clone())?;
    let state = match state_item {
        Item::Array(a)
            if a.dtype.is_numeric() && a.len() == spec.state_dim && a.shape.len() <= 2 =>
        {
            a.to_f32()
        }
        Item::List(v) if v.len() == spec.state_dim => v.iter().map(|&x| x as f32).collect(),
        other => return Err(wrong(&keys.state, state_expected, other)),
    };
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(ProtocolError::Wrong {
            key: keys.state.clone(),
            expected: "finite values".into(),
            found: format!("{} at index {i}", state[i]),
        });
    }

    let prompt_item = get(&keys.prompt, "a non-empty string".into())?;
    let prompt = match prompt_item {
        Item::Str(s) if !s.trim().is_empty() => s.clone(),
        other => return Err(wrong(&keys.prompt, "a non-empty string".into(), other)),
    };
    Ok(Observation {
        width: img.shape[1],
        height: img.shape[0],
        rgb: img.data.clone(),
        state,
        prompt,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgpack::NdArray;

    fn spec() -> InputSpec {
        InputSpec {
            action_horizon: 16,
            action_dim: 4,
            state_dim: 3,
            image_size: Some([8, 8]),
            preferred_image_size: [8, 8],
            info: vec![],
        }
    }

    fn request() -> BTreeMap<String, Item> {
        let mut m = BTreeMap::new();
        m.insert(
            "observation/image".into(),
            Item::Array(NdArray {
                dtype: Dtype::U8,
                shape: vec![8, 8, 3],
                data: vec![7; 192],
            }),
        );
        m.insert("observation/state".into(), Item::List(vec![0.0, 1.0, 2.0]));
        m.insert("prompt".into(), Item::Str("reach the goal".into()));
        m
    }

    #[test]
    fn a_good_request_passes() {
        let obs = observation(&request(), &spec(), &KeyMap::default()).unwrap();
        assert_eq!((obs.width, obs.height, obs.rgb.len()), (8, 8, 192));
        assert_eq!(obs.state, vec![0.0, 1.0, 2.0]);
    }

    #[test]
    fn every_wrong_entry_is_named_with_what_was_expected() {
        let keys = KeyMap::default();
        let mut r = request();
        r.remove("prompt");
        let e = observation(&r, &spec(), &keys).unwrap_err().to_string();
        assert!(
            e.contains("'prompt'") && e.contains("non-empty string"),
            "{e}"
        );

        let mut r = request();
        r.insert("observation/state".into(), Item::List(vec![0.0; 5]));
        let e = observation(&r, &spec(), &keys).unwrap_err().to_string();
        assert!(
            e.contains("observation/state") && e.contains("[3]") && e.contains("5"),
            "{e}"
        );

        let mut r = request();
        r.insert(
            "observation/image".into(),
            Item::Array(NdArray {
                dtype: Dtype::F32,
                shape: vec![8, 8, 3],
                data: vec![0; 768],
            }),
        );
        let e = observation(&r, &spec(), &keys).unwrap_err().to_string();
        assert!(
            e.contains("uint8 array of shape [8, 8, 3]") && e.contains("float32"),
            "{e}"
        );

        let mut r = request();
        r.insert(
            "observation/state".into(),
            Item::List(vec![0.0, f64::NAN, 1.0]),
        );
        let e = observation(&r, &spec(), &keys).unwrap_err().to_string();
        assert!(e.contains("index 1"), "{e}");
    }

    #[test]
    fn metadata_announces_every_key() {
        let v = metadata(&spec(), &KeyMap::default(), 1);
        let text = format!("{v}");
        for k in [
            "observation/image",
            "observation/state",
            "prompt",
            "action_horizon",
        ] {
            assert!(text.contains(k), "{text}");
        }
    }
}
