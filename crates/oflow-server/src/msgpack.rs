//! The msgpack-numpy encoding `openpi-client` speaks: NumPy arrays travel as maps
//! `{"__ndarray__": true, "data": <bytes>, "dtype": "<f4", "shape": [..]}` and NumPy scalars
//! as `{"__npgeneric__": true, "data": v, "dtype": ".."}`.
//!
//! The marker keys are written as msgpack **bin**, because the Python side tests
//! `b"__ndarray__" in obj` and a str key would leave the array an undecoded dict. Reading is
//! lenient: bin or str keys are both accepted. This module knows nothing of policies; it turns
//! bytes into [`Item`]s and arrays back into bytes.

use std::collections::BTreeMap;

use rmpv::Value;

use crate::ProtocolError;

/// NumPy element types the server reads (`dtype.str` spellings, little-endian or `|`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `|u1`
    U8,
    /// `|i1`
    I8,
    /// `<u2`
    U16,
    /// `<i2`
    I16,
    /// `<i4`
    I32,
    /// `<i8`
    I64,
    /// `<f2`
    F16,
    /// `<f4`
    F32,
    /// `<f8`
    F64,
    /// `|b1`
    Bool,
}

impl Dtype {
    /// Parse a NumPy `dtype.str` (`"<f4"`, `"|u1"`, ...). Big-endian types are refused.
    pub fn parse(text: &str) -> Option<Self> {
        let t = text.trim_start_matches(['<', '|', '=']);
        Some(match t {
            "u1" => Self::U8,
            "i1" => Self::I8,
            "u2" => Self::U16,
            "i2" => Self::I16,
            "i4" => Self::I32,
            "i8" => Self::I64,
            "f2" => Self::F16,
            "f4" => Self::F32,
            "f8" => Self::F64,
            "b1" => Self::Bool,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::I8 | Self::Bool => 1,
            Self::U16 | Self::I16 | Self::F16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    /// NumPy's name (`uint8`, `float32`, ...), for messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::U8 => "uint8",
            Self::I8 => "int8",
            Self::U16 => "uint16",
            Self::I16 => "int16",
            Self::I32 => "int32",
            Self::I64 => "int64",
            Self::F16 => "float16",
            Self::F32 => "float32",
            Self::F64 => "float64",
            Self::Bool => "bool",
        }
    }

    /// Whether the values are numbers a float vector can hold (everything but bool).
    pub fn is_numeric(self) -> bool {
        self != Self::Bool
    }
}

/// A decoded NumPy array (C order, little-endian).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// `shape.product() * dtype.size()` raw bytes.
    pub data: Vec<u8>,
}

impl NdArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as f32 (any numeric dtype; float16 widened, f64 and integers rounded to
    /// the nearest f32).
    pub fn to_f32(&self) -> Vec<f32> {
        let d = &self.data;
        match self.dtype {
            Dtype::U8 => d.iter().map(|&v| v as f32).collect(),
            Dtype::I8 => d.iter().map(|&v| v as i8 as f32).collect(),
            Dtype::Bool => d.iter().map(|&v| (v != 0) as u8 as f32).collect(),
            Dtype::U16 => d
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]) as f32)
                .collect(),
            Dtype::I16 => d
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]]) as f32)
                .collect(),
            Dtype::F16 => d
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::I32 => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")) as f32)
                .collect(),
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
                .collect(),
        }
    }
}

/// One entry of a request.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    /// A NumPy array.
    Array(NdArray),
    /// A string (Python `str`, a NumPy `str_` scalar, or UTF-8 bytes).
    Str(String),
    /// A number (Python int/float/bool or a NumPy scalar).
    Number(f64),
    /// A list of numbers (a Python list or tuple).
    List(Vec<f64>),
    /// Anything else (nil, nested lists of other things): kept by its msgpack type name.
    Other(&'static str),
}

impl Item {
    /// What the item is, for error messages.
    pub fn describe(&self) -> String {
        match self {
            Self::Array(a) => format!("a {} array of shape {:?}", a.dtype.name(), a.shape),
            Self::Str(_) => "a string".into(),
            Self::Number(_) => "a number".into(),
            Self::List(v) => format!("a list of {} numbers", v.len()),
            Self::Other(t) => format!("a msgpack {t}"),
        }
    }
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "bool",
        Value::Integer(_) => "int",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "str",
        Value::Binary(_) => "bin",
        Value::Array(_) => "array",
        Value::Map(_) => "map",
        Value::Ext(..) => "ext",
    }
}

fn key_text(k: &Value) -> Option<&str> {
    match k {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn field<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_text(k) == Some(name))
        .map(|(_, v)| v)
}

fn number(v: &Value) -> Option<f64> {
    match v {
        Value::Integer(i) => i.as_f64(),
        Value::F32(f) => Some(*f as f64),
        Value::F64(f) => Some(*f),
        Value::Boolean(b) => Some(*b as u8 as f64),
        _ => None,
    }
}

fn read_ndarray(key: &str, map: &[(Value, Value)]) -> Result<NdArray, ProtocolError> {
    let bad = |message: String| ProtocolError::Malformed {
        key: key.to_string(),
        message,
    };
    let dtype_text = match field(map, "dtype") {
        Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
        _ => return Err(bad("an __ndarray__ without a string 'dtype'".into())),
    };
    let dtype = Dtype::parse(&dtype_text).ok_or_else(|| {
        bad(format!(
            "unsupported dtype '{dtype_text}' (expected a little-endian bool, integer or float type)"
        ))
    })?;
    let shape = match field(map, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(
                || bad("'shape' holds a value that is not a non-negative integer".into()),
            )?,
        _ => return Err(bad("an __ndarray__ without a list 'shape'".into())),
    };
    let data = match field(map, "data") {
        Some(Value::Binary(b)) => b.clone(),
        Some(other) => {
            return Err(bad(format!(
                "'data' is a msgpack {}, expected bin",
                type_name(other)
            )));
        }
        None => return Err(bad("an __ndarray__ without 'data'".into())),
    };
    let elements = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
    let needed = elements.checked_mul(dtype.size());
    if needed != Some(data.len()) {
        // Found by fuzzing: the product itself can overflow (it panicked in debug builds).
        let needed = needed.map_or_else(|| "more than 2^64".to_string(), |n| n.to_string());
        return Err(bad(format!(
            "'data' has {} bytes, shape {shape:?} of {} needs {needed}",
            data.len(),
            dtype.name(),
        )));
    }
    Ok(NdArray { dtype, shape, data })
}

fn item(key: &str, v: &Value) -> Result<Item, ProtocolError> {
    Ok(match v {
        Value::String(s) => match s.as_str() {
            Some(t) => Item::Str(t.to_string()),
            None => {
                return Err(ProtocolError::Malformed {
                    key: key.into(),
                    message: "a string that is not UTF-8".into(),
                });
            }
        },
        Value::Binary(b) => match std::str::from_utf8(b) {
            Ok(t) => Item::Str(t.to_string()),
            Err(_) => Item::Other("bin"),
        },
        Value::Map(m) if field(m, "__ndarray__").is_some() => Item::Array(read_ndarray(key, m)?),
        Value::Map(m) if field(m, "__npgeneric__").is_some() => match field(m, "data") {
            Some(Value::String(s)) => Item::Str(s.as_str().unwrap_or_default().to_string()),
            Some(d) => number(d).map(Item::Number).unwrap_or(Item::Other("map")),
            None => {
                return Err(ProtocolError::Malformed {
                    key: key.into(),
                    message: "an __npgeneric__ without 'data'".into(),
                });
            }
        },
        Value::Array(items) => match items.iter().map(number).collect::<Option<Vec<_>>>() {
            Some(values) => Item::List(values),
            None => Item::Other("array"),
        },
        other => number(other)
            .map(Item::Number)
            .unwrap_or(Item::Other(type_name(other))),
    })
}

fn flatten(
    prefix: &str,
    map: &[(Value, Value)],
    out: &mut BTreeMap<String, Item>,
) -> Result<(), ProtocolError> {
    for (k, v) in map {
        let name = key_text(k).ok_or_else(|| ProtocolError::Malformed {
            key: prefix.trim_end_matches('/').to_string(),
            message: format!("a key that is a msgpack {}, expected str", type_name(k)),
        })?;
        let full = format!("{prefix}{name}");
        match v {
            // Nested dicts (other than encoded arrays) flatten to "outer/inner" keys, the
            // spelling openpi's flat LIBERO and DROID observations already use.
            Value::Map(m)
                if field(m, "__ndarray__").is_none() && field(m, "__npgeneric__").is_none() =>
            {
                flatten(&format!("{full}/"), m, out)?
            }
            _ => {
                out.insert(full.clone(), item(&full, v)?);
            }
        }
    }
    Ok(())
}

/// Decode one request: a msgpack map whose nested maps are flattened to `a/b` keys.
///
/// # Errors
/// Bytes that are not msgpack, trailing bytes, a top level that is not a map, or a broken
/// `__ndarray__` entry (named by key).
pub fn decode_request(bytes: &[u8]) -> Result<BTreeMap<String, Item>, ProtocolError> {
    let mut reader = bytes;
    let value = rmpv::decode::read_value(&mut reader).map_err(|e| ProtocolError::NotMsgpack {
        message: e.to_string(),
    })?;
    if !reader.is_empty() {
        return Err(ProtocolError::NotMsgpack {
            message: format!("{} trailing bytes after the first value", reader.len()),
        });
    }
    let Value::Map(map) = value else {
        return Err(ProtocolError::NotMsgpack {
            message: format!(
                "the message is a msgpack {}, expected a map of observation keys",
                type_name(&value)
            ),
        });
    };
    let mut out = BTreeMap::new();
    flatten("", &map, &mut out)?;
    Ok(out)
}

/// A msgpack str.
pub fn str_value(text: &str) -> Value {
    Value::String(text.into())
}

/// A map with str keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (str_value(k), v))
            .collect(),
    )
}

/// A NumPy array as msgpack-numpy writes it: `dtype` is NumPy's `dtype.str` (`"|u1"`,
/// `"<f4"`), `data` the C-order little-endian bytes; the marker keys are bin.
pub fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), str_value(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A float32 NumPy array (`<f4`, C order) with bin marker keys.
pub fn f32_array(shape: &[usize], values: &[f32]) -> Value {
    debug_assert_eq!(shape.iter().product::<usize>(), values.len());
    ndarray(
        "<f4",
        shape,
        values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    )
}

/// Serialize a value.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to a Vec cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn array_value(dtype: &str, shape: &[u64], data: Vec<u8>, bin_keys: bool) -> Value {
        let k = |s: &str| {
            if bin_keys {
                Value::Binary(s.as_bytes().to_vec())
            } else {
                str_value(s)
            }
        };
        Value::Map(vec![
            (k("__ndarray__"), Value::Boolean(true)),
            (k("data"), Value::Binary(data)),
            (k("dtype"), str_value(dtype)),
            (
                k("shape"),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    #[test]
    fn arrays_round_trip_with_bin_marker_keys() {
        let v = f32_array(&[2, 2], &[1.0, -2.0, 0.5, 4.0]);
        let Value::Map(m) = &v else { panic!() };
        assert!(m.iter().all(|(k, _)| matches!(k, Value::Binary(_))));
        let bytes = encode(&map(vec![("actions", v)]));
        let items = decode_request(&bytes).unwrap();
        let Item::Array(a) = &items["actions"] else {
            panic!()
        };
        assert_eq!((a.dtype, a.shape.clone()), (Dtype::F32, vec![2, 2]));
        assert_eq!(a.to_f32(), vec![1.0, -2.0, 0.5, 4.0]);
    }

    #[test]
    fn nested_maps_flatten_and_str_keys_are_read() {
        let img = array_value("|u1", &[1, 2, 3], (0..6).collect(), false);
        let state = array_value(
            "<f8",
            &[2],
            [1.5f64, -3.0].map(f64::to_le_bytes).concat(),
            true,
        );
        let v = map(vec![
            ("observation", map(vec![("image", img), ("state", state)])),
            ("prompt", str_value("open the drawer")),
        ]);
        let items = decode_request(&encode(&v)).unwrap();
        assert_eq!(
            items.keys().collect::<Vec<_>>(),
            ["observation/image", "observation/state", "prompt"]
        );
        let Item::Array(s) = &items["observation/state"] else {
            panic!()
        };
        assert_eq!(s.to_f32(), vec![1.5, -3.0]);
        assert_eq!(items["prompt"], Item::Str("open the drawer".into()));
    }

    #[test]
    fn broken_input_is_named() {
        assert!(matches!(
            decode_request(&[0xc1]),
            Err(ProtocolError::NotMsgpack { .. })
        ));
        assert!(matches!(
            decode_request(&encode(&Value::from(3))),
            Err(ProtocolError::NotMsgpack { .. })
        ));
        let short = map(vec![("s", array_value("<f4", &[3], vec![0; 8], true))]);
        let err = decode_request(&encode(&short)).unwrap_err().to_string();
        assert!(err.contains("'s'") && err.contains("8 bytes"), "{err}");
        let odd = map(vec![("s", array_value(">f4", &[1], vec![0; 4], true))]);
        let err = decode_request(&encode(&odd)).unwrap_err().to_string();
        assert!(err.contains("unsupported dtype '>f4'"), "{err}");
    }

    #[test]
    fn every_dtype_converts() {
        let a = NdArray {
            dtype: Dtype::I16,
            shape: vec![2],
            data: [(-3i16).to_le_bytes(), 7i16.to_le_bytes()].concat(),
        };
        assert_eq!(a.to_f32(), vec![-3.0, 7.0]);
        let h = NdArray {
            dtype: Dtype::F16,
            shape: vec![1],
            data: half::f16::from_f32(0.5).to_le_bytes().to_vec(),
        };
        assert_eq!(h.to_f32(), vec![0.5]);
        for t in [
            "|u1", "|i1", "<u2", "<i2", "<i4", "<i8", "<f2", "<f4", "<f8", "|b1",
        ] {
            assert!(Dtype::parse(t).is_some(), "{t}");
        }
    }
}
