//! Qwen2's byte-level BPE tokenizer, as Eagle 2.5 (GR00T N1.5's backbone) uses it: read from
//! a tokenizer folder's `vocab.json`, `merges.txt` and `tokenizer_config.json` (its
//! `added_tokens_decoder`), run by the `tokenizers` crate with the pipeline transformers'
//! `Qwen2Tokenizer` applies: NFC, added tokens split out first, Qwen2's pre-tokenization
//! regex, byte-level mapping, BPE merges.
//!
//! What it does not do: build Eagle's chat prompt, its image placeholders or padding (that is
//! [`crate::processor`]), or decode ids back to text.

use std::path::{Path, PathBuf};

use tokenizers::models::bpe::BPE;
use tokenizers::normalizers::unicode::NFC;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::pre_tokenizers::split::{Split, SplitPattern};
use tokenizers::{AddedToken, SplitDelimiterBehavior, Tokenizer};

use crate::VlError;

/// Qwen2's pre-tokenization pattern (transformers' `PRETOKENIZE_REGEX`).
const PRETOKENIZE_REGEX: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";

/// A loaded tokenizer.
pub struct Qwen2Tokenizer {
    inner: Tokenizer,
}

impl std::fmt::Debug for Qwen2Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Qwen2Tokenizer")
            .field("vocab", &self.inner.get_vocab_size(true))
            .finish()
    }
}

impl Qwen2Tokenizer {
    /// Read `dir/vocab.json`, `dir/merges.txt` and the added tokens of
    /// `dir/tokenizer_config.json`. An added token whose id would differ from the one the
    /// config declares (ids must follow the vocabulary without gaps, as Qwen's do) is refused.
    pub fn from_dir(dir: &Path) -> Result<Self, VlError> {
        let file = |name: &str| -> Result<PathBuf, VlError> {
            let path = dir.join(name);
            if path.is_file() {
                Ok(path)
            } else {
                Err(VlError::File {
                    path,
                    message: "missing: a Qwen2 tokenizer folder holds vocab.json, merges.txt \
                              and tokenizer_config.json"
                        .into(),
                })
            }
        };
        let (vocab, merges, config) = (
            file("vocab.json")?,
            file("merges.txt")?,
            file("tokenizer_config.json")?,
        );
        let bpe = BPE::from_file(&vocab.to_string_lossy(), &merges.to_string_lossy())
            .build()
            .map_err(|e| VlError::File {
                path: vocab.clone(),
                message: format!("with merges.txt: {e}"),
            })?;
        let mut inner = Tokenizer::new(bpe);
        inner.with_normalizer(Some(NFC));
        let split = Split::new(
            SplitPattern::Regex(PRETOKENIZE_REGEX.into()),
            SplitDelimiterBehavior::Isolated,
            false,
        )
        .map_err(|e| VlError::Config(format!("Qwen2's pre-tokenization pattern: {e}")))?;
        inner.with_pre_tokenizer(Some(Sequence::new(vec![
            split.into(),
            ByteLevel::new(false, false, false).into(),
        ])));
        inner.with_decoder(Some(ByteLevel::default()));

        let text = std::fs::read_to_string(&config).map_err(|e| VlError::File {
            path: config.clone(),
            message: e.to_string(),
        })?;
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| VlError::File {
            path: config.clone(),
            message: format!("not JSON: {e}"),
        })?;
        let field = |what: String| VlError::File {
            path: config.clone(),
            message: what,
        };
        let mut added: Vec<(u32, AddedToken)> = Vec::new();
        if let Some(map) = value["added_tokens_decoder"].as_object() {
            for (id, token) in map {
                let id: u32 = id.parse().map_err(|_| {
                    field(format!(
                        "field 'added_tokens_decoder': key '{id}' is not a token id"
                    ))
                })?;
                let content = token["content"].as_str().ok_or_else(|| {
                    field(format!(
                        "field 'added_tokens_decoder.{id}.content': expected a string"
                    ))
                })?;
                let flag = |name: &str| token[name].as_bool().unwrap_or(false);
                let special = flag("special");
                let token = AddedToken::from(content.to_string(), special)
                    .lstrip(flag("lstrip"))
                    .rstrip(flag("rstrip"))
                    .single_word(flag("single_word"))
                    .normalized(token["normalized"].as_bool().unwrap_or(!special));
                added.push((id, token));
            }
        }
        added.sort_by_key(|(id, _)| *id);
        for (id, token) in added {
            let content = token.content.clone();
            if token.special {
                inner.add_special_tokens(&[token]);
            } else {
                inner.add_tokens(&[token]);
            }
            let got = inner.token_to_id(&content);
            if got != Some(id) {
                return Err(field(format!(
                    "field 'added_tokens_decoder.{id}': '{content}' would get id {got:?}: added \
                     token ids must follow the vocabulary in order"
                )));
            }
        }
        Ok(Self { inner })
    }

    /// The ids of `text`, without any tokens added around it (transformers'
    /// `add_special_tokens=False`, which Eagle's processor uses on its rendered prompt).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, VlError> {
        let encoding = self
            .inner
            .encode(text, false)
            .map_err(|e| VlError::Config(format!("tokenizing: {e}")))?;
        Ok(encoding.get_ids().to_vec())
    }

    /// The id of a token (e.g. `<IMG_CONTEXT>`), if the vocabulary or the added tokens have it.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }
}
