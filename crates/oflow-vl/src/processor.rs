//! Eagle 2.5's processor as LeRobot's GR00T N1.5 pipeline runs it: the chat prompt, its
//! image placeholders, the token ids (left padded) and the pixel values.
//!
//! LeRobot (`GrootEagleEncodeStep` and its collate) builds one user message per sample, its
//! images first (cameras in key order) and then the instruction written as Python's
//! `str([instruction])`; renders it with the processor folder's chat template
//! (`add_generation_prompt=True`); replaces every `<image-N>` with
//! `<image N><img>` + `tokens_per_tile` × `<IMG_CONTEXT>` + `</img>` (one tile per image:
//! LeRobot passes `max_dynamic_tiles = 1` and no thumbnail); tokenizes without added tokens
//! and pads on the left with the tokenizer's pad token. Images are resized to the tile size
//! with antialiased bicubic interpolation (as torchvision's `resize` on a uint8 image),
//! then rescaled and normalized with the folder's mean and std.
//!
//! What it does not do: multi-tile images, videos, or any chat beyond LeRobot's single user
//! turn.

use std::path::{Path, PathBuf};

use crate::{Qwen2Tokenizer, VlError};

/// One sample's prompt, ready for [`crate::EagleBackbone::features`] once batched.
#[derive(Debug, Clone, PartialEq)]
pub struct EagleInputs {
    /// Token ids `[B, T]`, row-major, left padded.
    pub input_ids: Vec<i64>,
    /// `[B, T]`: 1 for a real token, 0 for padding.
    pub attention_mask: Vec<i64>,
    /// `[B, T]`.
    pub shape: [usize; 2],
}

/// The processor folder's settings and its tokenizer.
pub struct EagleProcessor {
    tokenizer: Qwen2Tokenizer,
    chat_template: String,
    image_token: String,
    image_start_token: String,
    image_end_token: String,
    tokens_per_tile: usize,
    tile: [usize; 2],
    /// Mean and std in uint8 units (transformers' fast processors fold the rescale factor
    /// into them, so normalizing is `(x − mean) / std` in f32).
    mean: [f32; 3],
    std: [f32; 3],
    pad_id: u32,
}

impl std::fmt::Debug for EagleProcessor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EagleProcessor")
            .field("image_token", &self.image_token)
            .field("tokens_per_tile", &self.tokens_per_tile)
            .field("tile", &self.tile)
            .field("pad_id", &self.pad_id)
            .finish()
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value, VlError> {
    let text = std::fs::read_to_string(path).map_err(|e| VlError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| VlError::File {
        path: path.to_path_buf(),
        message: format!("not JSON: {e}"),
    })
}

impl EagleProcessor {
    /// Read an Eagle processor folder as LeRobot caches it: the tokenizer files
    /// (see [`Qwen2Tokenizer::from_dir`]), `processor_config.json`, `preprocessor_config.json`
    /// and the chat template (`chat_template.jinja`, or `chat_template.json`'s
    /// `chat_template`, as transformers' processors look for them).
    pub fn from_dir(dir: &Path) -> Result<Self, VlError> {
        let tokenizer = Qwen2Tokenizer::from_dir(dir)?;
        let chat_template = read_chat_template(dir)?;
        let processor_path = dir.join("processor_config.json");
        let processor = read_json(&processor_path)?;
        let field_error = |path: &PathBuf, field: &str, message: String| VlError::File {
            path: path.clone(),
            message: format!("field '{field}': {message}"),
        };
        let text = |name: &str, default: &str| -> Result<String, VlError> {
            match &processor[name] {
                serde_json::Value::Null => Ok(default.to_string()),
                serde_json::Value::String(s) => Ok(s.clone()),
                other => Err(field_error(
                    &processor_path,
                    name,
                    format!("expected a string, found {other}"),
                )),
            }
        };
        let image_token = text("image_token", "<IMG_CONTEXT>")?;
        let image_start_token = text("image_start_token", "<img>")?;
        let image_end_token = text("image_end_token", "</img>")?;
        let tokens_per_tile = match &processor["tokens_per_tile"] {
            serde_json::Value::Null => 256,
            value => value.as_u64().filter(|&n| n > 0).ok_or_else(|| {
                field_error(
                    &processor_path,
                    "tokens_per_tile",
                    format!("expected a positive integer, found {value}"),
                )
            })? as usize,
        };
        for token in [&image_token, &image_start_token, &image_end_token] {
            if tokenizer.token_id(token).is_none() {
                return Err(VlError::File {
                    path: processor_path.clone(),
                    message: format!("the tokenizer in {} has no token '{token}'", dir.display()),
                });
            }
        }

        let pre_path = dir.join("preprocessor_config.json");
        let pre = read_json(&pre_path)?;
        let side = |name: &str| -> Result<usize, VlError> {
            pre["size"][name]
                .as_u64()
                .filter(|&n| n > 0)
                .map(|n| n as usize)
                .ok_or_else(|| {
                    field_error(
                        &pre_path,
                        &format!("size.{name}"),
                        format!("expected a positive integer, found {}", pre["size"][name]),
                    )
                })
        };
        let tile = [side("height")?, side("width")?];
        let triple = |name: &str, default: f64| -> Result<[f64; 3], VlError> {
            match &pre[name] {
                serde_json::Value::Null => Ok([default; 3]),
                serde_json::Value::Array(items) if items.len() == 3 => {
                    let mut out = [0.0; 3];
                    for (o, item) in out.iter_mut().zip(items) {
                        *o = item.as_f64().ok_or_else(|| {
                            field_error(&pre_path, name, format!("expected numbers, found {item}"))
                        })?;
                    }
                    Ok(out)
                }
                other => Err(field_error(
                    &pre_path,
                    name,
                    format!("expected three numbers, found {other}"),
                )),
            }
        };
        let flag = |name: &str| pre[name].as_bool().unwrap_or(true);
        let rescale = if flag("do_rescale") {
            pre["rescale_factor"].as_f64().unwrap_or(1.0 / 255.0)
        } else {
            1.0
        };
        let (mut mean, mut std) = ([0.0f32; 3], [1.0f32; 3]);
        let (mean64, std64) = if flag("do_normalize") {
            (triple("image_mean", 0.5)?, triple("image_std", 0.5)?)
        } else {
            ([0.0; 3], [1.0; 3])
        };
        for c in 0..3 {
            if std64[c] == 0.0 {
                return Err(field_error(&pre_path, "image_std", "a std of 0".into()));
            }
            mean[c] = (mean64[c] / rescale) as f32;
            std[c] = (std64[c] / rescale) as f32;
        }

        let pad_id = pad_token_id(dir, &tokenizer)?;
        Ok(Self {
            tokenizer,
            chat_template,
            image_token,
            image_start_token,
            image_end_token,
            tokens_per_tile,
            tile,
            mean,
            std,
            pad_id,
        })
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &Qwen2Tokenizer {
        &self.tokenizer
    }

    /// `[height, width]` every image is resized to.
    pub fn tile(&self) -> [usize; 2] {
        self.tile
    }

    /// The rendered prompt of one sample with `images` images and `instruction`, image
    /// placeholders expanded, as LeRobot hands it to the tokenizer.
    pub fn prompt(&self, instruction: &str, images: usize) -> Result<String, VlError> {
        let mut content: Vec<serde_json::Value> = (0..images)
            .map(|_| serde_json::json!({"type": "image"}))
            .collect();
        content.push(serde_json::json!({
            "type": "text",
            "text": python_list_repr(instruction),
        }));
        let messages = serde_json::json!([{"role": "user", "content": content}]);
        let rendered = render_chat_template(&self.chat_template, &messages)?;
        self.expand_placeholders(&rendered, images)
    }

    fn expand_placeholders(&self, text: &str, images: usize) -> Result<String, VlError> {
        let tokens = self.image_token.repeat(self.tokens_per_tile);
        let mut out = String::with_capacity(text.len() + images * tokens.len());
        let mut rest = text;
        let mut seen = 0;
        while let Some(at) = rest.find('<') {
            out.push_str(&rest[..at]);
            let tail = &rest[at..];
            match placeholder(tail) {
                Some((kind, n, len)) => {
                    if kind == "video" {
                        return Err(VlError::Config(
                            "the chat template produced a <video-N> placeholder; only images \
                             are supported"
                                .into(),
                        ));
                    }
                    if n == 0 || n > images {
                        return Err(VlError::Config(format!(
                            "the chat template produced <image-{n}> for a prompt with {images} \
                             image(s)"
                        )));
                    }
                    out.push_str(&format!(
                        "<image {n}>{}{tokens}{}",
                        self.image_start_token, self.image_end_token
                    ));
                    seen += 1;
                    rest = &tail[len..];
                }
                None => {
                    out.push('<');
                    rest = &tail[1..];
                }
            }
        }
        out.push_str(rest);
        if seen != images {
            return Err(VlError::Config(format!(
                "the chat template placed {seen} image placeholder(s) for {images} image(s)"
            )));
        }
        Ok(out)
    }

    /// Token ids of one sample (no padding).
    pub fn input_ids(&self, instruction: &str, images: usize) -> Result<Vec<u32>, VlError> {
        self.tokenizer.encode(&self.prompt(instruction, images)?)
    }

    /// A batch of samples `(instruction, image count)`, left padded to the longest.
    pub fn batch(&self, samples: &[(&str, usize)]) -> Result<EagleInputs, VlError> {
        let ids = samples
            .iter()
            .map(|(text, images)| self.input_ids(text, *images))
            .collect::<Result<Vec<_>, _>>()?;
        let t = ids.iter().map(Vec::len).max().unwrap_or(0);
        let mut input_ids = Vec::with_capacity(ids.len() * t);
        let mut attention_mask = Vec::with_capacity(ids.len() * t);
        for row in &ids {
            let pad = t - row.len();
            input_ids.extend(std::iter::repeat_n(self.pad_id as i64, pad));
            attention_mask.extend(std::iter::repeat_n(0, pad));
            input_ids.extend(row.iter().map(|&i| i as i64));
            attention_mask.extend(std::iter::repeat_n(1, row.len()));
        }
        Ok(EagleInputs {
            input_ids,
            attention_mask,
            shape: [ids.len(), t],
        })
    }

    /// One RGB8 image (`height × width × 3`, row-major) as the model's pixel values
    /// `[3, tile height, tile width]` (channel-major f32): resized to the tile with
    /// antialiased bicubic interpolation in uint8 as torchvision does on the CPU, then
    /// normalized.
    pub fn pixel_values(
        &self,
        rgb: &[u8],
        height: usize,
        width: usize,
    ) -> Result<Vec<f32>, VlError> {
        if height == 0 || width == 0 || rgb.len() != height * width * 3 {
            return Err(VlError::Shape(format!(
                "an RGB image of {height}×{width} needs {} bytes, got {}",
                height * width * 3,
                rgb.len()
            )));
        }
        let [th, tw] = self.tile;
        let mut planes: Vec<f32> = Vec::with_capacity(3 * th * tw);
        for c in 0..3 {
            let mut plane: Vec<u8> = (0..height * width).map(|p| rgb[p * 3 + c]).collect();
            // Rows first, then columns, as PyTorch's separable pass does.
            if width != tw {
                plane = resize_axis(&plane, height, width, tw, false);
            }
            if height != th {
                plane = resize_axis(&plane, height, tw, th, true);
            }
            planes.extend(
                plane
                    .into_iter()
                    .map(|v| (v as f32 - self.mean[c]) / self.std[c]),
            );
        }
        Ok(planes)
    }
}

/// `<image-N>` or `<video-N>` at the start of `text`: (kind, N, byte length).
fn placeholder(text: &str) -> Option<(&'static str, usize, usize)> {
    for kind in ["image", "video"] {
        let Some(rest) = text.strip_prefix('<').and_then(|r| r.strip_prefix(kind)) else {
            continue;
        };
        let Some(rest) = rest.strip_prefix('-') else {
            continue;
        };
        let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
        if digits == 0 || !rest[digits..].starts_with('>') {
            continue;
        }
        let n = rest[..digits].parse().unwrap_or(usize::MAX);
        return Some((kind, n, 1 + kind.len() + 1 + digits + 1));
    }
    None
}

fn read_chat_template(dir: &Path) -> Result<String, VlError> {
    let jinja = dir.join("chat_template.jinja");
    if jinja.is_file() {
        return std::fs::read_to_string(&jinja).map_err(|e| VlError::File {
            path: jinja,
            message: e.to_string(),
        });
    }
    let json = dir.join("chat_template.json");
    if json.is_file() {
        let value = read_json(&json)?;
        return value["chat_template"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| VlError::File {
                path: json.clone(),
                message: format!(
                    "field 'chat_template': expected a string, found {}",
                    value["chat_template"]
                ),
            });
    }
    Err(VlError::File {
        path: json,
        message: "missing: an Eagle processor folder holds its chat template in \
                  chat_template.json (or chat_template.jinja)"
            .into(),
    })
}

fn pad_token_id(dir: &Path, tokenizer: &Qwen2Tokenizer) -> Result<u32, VlError> {
    let path = dir.join("tokenizer_config.json");
    let config = read_json(&path)?;
    let token = match &config["pad_token"] {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Object(o) => o
            .get("content")
            .and_then(|c| c.as_str())
            .unwrap_or_default()
            .to_string(),
        other => {
            return Err(VlError::File {
                path,
                message: format!(
                    "field 'pad_token': expected a token (left padding needs one), found {other}"
                ),
            });
        }
    };
    tokenizer.token_id(&token).ok_or_else(|| VlError::File {
        path,
        message: format!("field 'pad_token': '{token}' is not in the vocabulary"),
    })
}

/// Render a Hugging Face chat template as transformers does (Jinja with `trim_blocks` and
/// `lstrip_blocks`, `add_generation_prompt=True`).
fn render_chat_template(template: &str, messages: &serde_json::Value) -> Result<String, VlError> {
    let mut env = minijinja::Environment::new();
    env.set_trim_blocks(true);
    env.set_lstrip_blocks(true);
    env.add_template("chat", template)
        .map_err(|e| VlError::Config(format!("the chat template does not parse: {e}")))?;
    let template = env.get_template("chat").expect("just added");
    template
        .render(minijinja::context! {
            messages => minijinja::Value::from_serialize(messages),
            add_generation_prompt => true,
        })
        .map_err(|e| VlError::Config(format!("rendering the chat template: {e}")))
}

/// Python's `str([text])`: a one-element list holding the string's `repr`.
pub fn python_list_repr(text: &str) -> String {
    format!("[{}]", python_str_repr(text))
}

/// Python 3's `repr` of a `str`: single quotes unless the text has a single quote and no
/// double quote; backslash escapes for the quote, `\\`, `\t`, `\n`, `\r`, other ASCII control
/// characters and non-printable code points (`\xhh`, `\uhhhh`, `\Uhhhhhhhh`).
///
/// Non-printable here means Python's `str.isprintable` is false: control, format, private
/// use and separator characters (other than the ASCII space) and the Unicode
/// noncharacters. Code points unassigned in Python's Unicode version are also
/// non-printable there; this table does not list them, so such a character (absent from
/// real instructions) would be kept as it is.
pub fn python_str_repr(text: &str) -> String {
    let quote = if text.contains('\'') && !text.contains('"') {
        '"'
    } else {
        '\''
    };
    let mut out = String::with_capacity(text.len() + 2);
    out.push(quote);
    for ch in text.chars() {
        match ch {
            '\\' => out.push_str("\\\\"),
            '\t' => out.push_str("\\t"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            c if c == quote => {
                out.push('\\');
                out.push(c);
            }
            c if (c as u32) < 0x20 || c as u32 == 0x7f => {
                out.push_str(&format!("\\x{:02x}", c as u32))
            }
            c if (c as u32) < 0x7f => out.push(c),
            c if !python_printable(c) => {
                let u = c as u32;
                if u <= 0xff {
                    out.push_str(&format!("\\x{u:02x}"));
                } else if u <= 0xffff {
                    out.push_str(&format!("\\u{u:04x}"));
                } else {
                    out.push_str(&format!("\\U{u:08x}"));
                }
            }
            c => out.push(c),
        }
    }
    out.push(quote);
    out
}

/// Python's `str.isprintable` for a non-ASCII character (see [`python_str_repr`]).
fn python_printable(c: char) -> bool {
    const NOT_PRINTABLE: &[(u32, u32)] = &[
        // Cc
        (0x80, 0x9f),
        // Zs other than the ASCII space
        (0xa0, 0xa0),
        (0x1680, 0x1680),
        (0x2000, 0x200a),
        (0x202f, 0x202f),
        (0x205f, 0x205f),
        (0x3000, 0x3000),
        // Zl, Zp
        (0x2028, 0x2029),
        // Cf
        (0xad, 0xad),
        (0x600, 0x605),
        (0x61c, 0x61c),
        (0x6dd, 0x6dd),
        (0x70f, 0x70f),
        (0x890, 0x891),
        (0x8e2, 0x8e2),
        (0x180e, 0x180e),
        (0x200b, 0x200f),
        (0x202a, 0x202e),
        (0x2060, 0x2064),
        (0x2066, 0x206f),
        (0xfeff, 0xfeff),
        (0xfff9, 0xfffb),
        (0x110bd, 0x110bd),
        (0x110cd, 0x110cd),
        (0x13430, 0x1343f),
        (0x1bca0, 0x1bca3),
        (0x1d173, 0x1d17a),
        (0xe0001, 0xe0001),
        (0xe0020, 0xe007f),
        // Co
        (0xe000, 0xf8ff),
        (0xf0000, 0xffffd),
        (0x100000, 0x10fffd),
        // noncharacters (Cn)
        (0xfdd0, 0xfdef),
    ];
    let u = c as u32;
    if u & 0xfffe == 0xfffe {
        return false;
    }
    !NOT_PRINTABLE.iter().any(|&(lo, hi)| (lo..=hi).contains(&u))
}

/// Antialiased bicubic resampling of one uint8 axis as PyTorch does it for a uint8 image on
/// the CPU (torchvision hands such images to `interpolate` unconverted; PyTorch then runs
/// Pillow's fixed-point algorithm): Keys' cubic with a = −0.5, its support widened by the
/// downscale factor, weights normalized in f64 and scaled to i16 at the largest precision
/// that fits, sums in i32 rounded at half and clipped to 0..=255. `vertical == false`
/// resamples each row (`[h, w]` → `[h, out]`), `true` each column (`[h, w]` → `[out, w]`).
fn resize_axis(plane: &[u8], h: usize, w: usize, out: usize, vertical: bool) -> Vec<u8> {
    let input = if vertical { h } else { w };
    let scale = input as f64 / out as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let invscale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let max_taps = (support as f32).ceil() as usize * 2 + 1;
    let filter = |x: f64| -> f64 {
        const A: f64 = -0.5;
        let x = x.abs();
        if x < 1.0 {
            ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
        } else if x < 2.0 {
            ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
        } else {
            0.0
        }
    };
    let mut largest = 0.0f64;
    let taps: Vec<(usize, Vec<f64>)> = (0..out)
        .map(|i| {
            let center = scale * (i as f64 + 0.5);
            let lo = ((center - support + 0.5) as i64).max(0);
            let hi = ((center + support + 0.5) as i64).min(input as i64);
            let size = (hi - lo).clamp(0, max_taps as i64) as usize;
            let lo = lo as usize;
            let mut weights: Vec<f64> = (0..size)
                .map(|j| filter(((j + lo) as f64 - center + 0.5) * invscale))
                .collect();
            let total: f64 = weights.iter().sum();
            if total != 0.0 {
                for weight in &mut weights {
                    *weight /= total;
                    largest = largest.max(*weight);
                }
            }
            (lo, weights)
        })
        .collect();
    let mut precision = 0u32;
    while precision < 22 && ((0.5 + largest * (1u64 << (precision + 1)) as f64) as i64) < 1 << 15 {
        precision += 1;
    }
    let precision = precision.max(1);
    let taps: Vec<(usize, Vec<i32>)> = taps
        .into_iter()
        .map(|(lo, weights)| {
            let fixed = weights
                .iter()
                .map(|&v| {
                    let v = v * (1u64 << precision) as f64;
                    (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i16 as i32
                })
                .collect();
            (lo, fixed)
        })
        .collect();
    let (oh, ow) = if vertical { (out, w) } else { (h, out) };
    let mut result = vec![0u8; oh * ow];
    for y in 0..oh {
        for x in 0..ow {
            let (lo, weights) = if vertical { &taps[y] } else { &taps[x] };
            let mut acc: i32 = 1 << (precision - 1);
            for (k, weight) in weights.iter().enumerate() {
                let v = if vertical {
                    plane[(lo + k) * w + x]
                } else {
                    plane[y * w + lo + k]
                };
                acc += v as i32 * weight;
            }
            result[y * ow + x] = (acc >> precision).clamp(0, 255) as u8;
        }
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_repr_quotes_and_escapes_as_python() {
        assert_eq!(python_list_repr("pick it up"), "['pick it up']");
        assert_eq!(python_str_repr("it's"), "\"it's\"");
        assert_eq!(python_str_repr("it's \"x\""), "'it\\'s \"x\"'");
        assert_eq!(
            python_str_repr("a\\b\tc\nd\re\x01\x7f"),
            "'a\\\\b\\tc\\nd\\re\\x01\\x7f'"
        );
        assert_eq!(python_str_repr("déjà 日本 🤖"), "'déjà 日本 🤖'");
        assert_eq!(
            python_str_repr("a\u{a0}b\u{200b}c\u{e000}"),
            "'a\\xa0b\\u200bc\\ue000'"
        );
        assert_eq!(python_str_repr("\u{10fffd}"), "'\\U0010fffd'");
    }

    #[test]
    fn placeholders_are_found_only_in_their_exact_form() {
        assert_eq!(placeholder("<image-12>x"), Some(("image", 12, 10)));
        assert_eq!(placeholder("<video-1>"), Some(("video", 1, 9)));
        assert_eq!(placeholder("<image 1>"), None);
        assert_eq!(placeholder("<image->"), None);
        assert_eq!(placeholder("<image-1"), None);
    }

    #[test]
    fn resizing_keeps_a_constant_and_the_same_size_is_the_identity() {
        let plane: Vec<u8> = (0..12).map(|v| v * 20).collect();
        assert_eq!(resize_axis(&plane, 3, 4, 4, false), plane);
        assert_eq!(resize_axis(&plane, 3, 4, 3, true), plane);
        let flat = vec![77u8; 6 * 10];
        assert!(resize_axis(&flat, 6, 10, 4, false).iter().all(|&v| v == 77));
        assert!(resize_axis(&flat, 6, 10, 9, true).iter().all(|&v| v == 77));
    }
}
