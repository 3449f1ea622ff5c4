//! Qwen2's tokenizer against transformers' `Qwen2Tokenizer` on the tiny byte-level BPE of
//! `tests/fixtures/qwen2-tokenizer/make_fixtures.py`: prompts with Unicode, digits,
//! whitespace runs, newlines, contractions and Eagle's special tokens.

use std::path::PathBuf;

use oflow_vl::Qwen2Tokenizer;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/qwen2-tokenizer")
}

#[test]
fn ids_equal_transformers_qwen2_tokenizer() {
    let tokenizer = Qwen2Tokenizer::from_dir(&fixtures().join("tiny")).unwrap();
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("expected.json")).unwrap())
            .unwrap();
    for (token, id) in expected["special"].as_object().unwrap() {
        assert_eq!(
            tokenizer.token_id(token),
            Some(id.as_u64().unwrap() as u32),
            "{token}"
        );
    }
    for prompt in expected["prompts"].as_array().unwrap() {
        let text = prompt["text"].as_str().unwrap();
        let want: Vec<u32> = prompt["ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(tokenizer.encode(text).unwrap(), want, "{text:?}");
    }
}

#[test]
fn a_folder_without_merges_is_refused_by_file() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixtures().join("tiny/vocab.json"),
        tmp.path().join("vocab.json"),
    )
    .unwrap();
    let e = Qwen2Tokenizer::from_dir(tmp.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains("merges.txt") && e.contains("missing"), "{e}");
}
