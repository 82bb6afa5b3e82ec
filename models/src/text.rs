//! The instruction tokenizer: a Hugging Face `tokenizer.json`, with or without
//! the special tokens of its post-processor as the manifest says, padded to the
//! backbone's fixed token length. An instruction longer than that is refused
//! unless the manifest opts into truncation (see `models/FORMAT.md`).

use std::path::Path;

use tokenizers::{PostProcessor, Tokenizer, TruncationParams};

use crate::error::{InputError, PackageError};
use crate::manifest::TokenizerSection;

/// Turns instructions into the `[L]` int64 ids the backbone takes.
pub struct InstructionTokenizer {
    inner: Tokenizer,
    max_tokens: usize,
    pad_id: i64,
    max_bytes: usize,
    add_special_tokens: bool,
    /// Special tokens the post-processor adds to one sequence (0 without `add_special_tokens`).
    special_tokens: usize,
    truncate: bool,
}

impl std::fmt::Debug for InstructionTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InstructionTokenizer")
            .field("max_tokens", &self.max_tokens)
            .field("add_special_tokens", &self.add_special_tokens)
            .field("special_tokens", &self.special_tokens)
            .field("truncate", &self.truncate)
            .finish()
    }
}

impl InstructionTokenizer {
    /// Loads `path` (the package's tokenizer file). The manifest decides length and
    /// padding: any `truncation` or `padding` saved in the file is dropped.
    pub fn load(path: &Path, section: &TokenizerSection) -> Result<Self, PackageError> {
        let tokenizer_error = |message: String| PackageError::Tokenizer { path: path.to_owned(), message };
        let mut inner = Tokenizer::from_file(path).map_err(|e| tokenizer_error(e.to_string()))?;
        inner.with_padding(None);
        let special_tokens = if section.add_special_tokens { inner.get_post_processor().map_or(0, |p| p.added_tokens(false)) } else { 0 };
        if special_tokens >= section.max_tokens {
            return Err(PackageError::Invalid {
                path: path.to_owned(),
                section: "tokenizer".into(),
                message: format!(
                    "the post-processor adds {special_tokens} special token(s), which leaves no room for the instruction in \
                     max_tokens = {} (manifest.toml); raise max_tokens, or set add_special_tokens = false if the model was \
                     trained without them",
                    section.max_tokens
                ),
            });
        }
        // With special tokens, the library truncates the instruction before adding them,
        // so they stay in place; otherwise `encode_into` keeps the first L ids, which is
        // the same thing.
        let truncation = (section.truncate && special_tokens > 0)
            .then(|| TruncationParams { max_length: section.max_tokens, ..TruncationParams::default() });
        inner.with_truncation(truncation).map_err(|e| tokenizer_error(e.to_string()))?;
        Ok(Self {
            inner,
            max_tokens: section.max_tokens,
            pad_id: section.pad_id,
            max_bytes: section.max_instruction_bytes,
            add_special_tokens: section.add_special_tokens,
            special_tokens,
            truncate: section.truncate,
        })
    }

    /// Token length L.
    pub fn max_tokens(&self) -> usize {
        self.max_tokens
    }

    /// Longest accepted instruction in bytes.
    pub fn max_bytes(&self) -> usize {
        self.max_bytes
    }

    /// Writes `max_tokens` ids for `text` into `out` (`max_tokens` long), padded with
    /// `pad_id`. An instruction of more than `max_tokens` ids (special tokens
    /// included) is refused, or cut to fit where the manifest sets `truncate`.
    pub fn encode_into(&self, text: &str, field: &str, out: &mut [i64]) -> Result<(), InputError> {
        // Same checks, in the same order, as the server's `validate::instruction`.
        if text.trim().is_empty() {
            return Err(InputError::new(field, "instruction is empty"));
        }
        if text.len() > self.max_bytes {
            return Err(InputError::new(field, format!("instruction is {} bytes, at most {} allowed", text.len(), self.max_bytes)));
        }
        let encoding =
            self.inner.encode(text, self.add_special_tokens).map_err(|e| InputError::new(field, format!("cannot tokenize: {e}")))?;
        let ids = encoding.get_ids();
        if ids.len() > self.max_tokens && !self.truncate {
            let special = match self.special_tokens {
                0 => String::new(),
                n => format!(" (counting the {n} special token(s) the tokenizer adds)"),
            };
            return Err(InputError::new(
                field,
                format!("instruction is {} tokens, the model takes at most {}{special}; shorten it", ids.len(), self.max_tokens),
            ));
        }
        out.fill(self.pad_id);
        for (slot, id) in out.iter_mut().zip(ids) {
            *slot = i64::from(*id);
        }
        Ok(())
    }

    /// Allocating form of [`encode_into`](Self::encode_into).
    pub fn encode(&self, text: &str, field: &str) -> Result<Vec<i64>, InputError> {
        let mut out = vec![self.pad_id; self.max_tokens];
        self.encode_into(text, field, &mut out)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A BERT-style WordLevel tokenizer: `[CLS] words [SEP]` through a
    /// `TemplateProcessing` post-processor, ids `[PAD]` 0, `[UNK]` 1, `[CLS]` 2, `[SEP]` 3.
    const BERT_LIKE: &str = r#"{
      "version": "1.0",
      "truncation": {"direction": "Right", "max_length": 4, "strategy": "LongestFirst", "stride": 0},
      "padding": null,
      "added_tokens": [
        {"id": 0, "content": "[PAD]", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
        {"id": 1, "content": "[UNK]", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
        {"id": 2, "content": "[CLS]", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
        {"id": 3, "content": "[SEP]", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}
      ],
      "normalizer": {"type": "Lowercase"},
      "pre_tokenizer": {"type": "Whitespace"},
      "post_processor": {
        "type": "TemplateProcessing",
        "single": [{"SpecialToken": {"id": "[CLS]", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                   {"SpecialToken": {"id": "[SEP]", "type_id": 0}}],
        "pair": [{"SpecialToken": {"id": "[CLS]", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                 {"SpecialToken": {"id": "[SEP]", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}},
                 {"SpecialToken": {"id": "[SEP]", "type_id": 1}}],
        "special_tokens": {
          "[CLS]": {"id": "[CLS]", "ids": [2], "tokens": ["[CLS]"]},
          "[SEP]": {"id": "[SEP]", "ids": [3], "tokens": ["[SEP]"]}
        }
      },
      "decoder": null,
      "model": {"type": "WordLevel", "unk_token": "[UNK]",
                "vocab": {"[PAD]": 0, "[UNK]": 1, "[CLS]": 2, "[SEP]": 3, "shape": 4, "the": 5, "rice": 6, "ball": 7}}
    }"#;

    fn section(max_tokens: usize, add_special_tokens: bool, truncate: bool) -> TokenizerSection {
        TokenizerSection { file: "tokenizer.json".into(), max_tokens, pad_id: 0, max_instruction_bytes: 512, add_special_tokens, truncate }
    }

    fn load(max_tokens: usize, add_special_tokens: bool, truncate: bool) -> Result<InstructionTokenizer, PackageError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokenizer.json");
        std::fs::write(&path, BERT_LIKE).unwrap();
        InstructionTokenizer::load(&path, &section(max_tokens, add_special_tokens, truncate))
    }

    #[test]
    fn special_tokens_come_from_the_post_processor_when_asked_for() {
        let with = load(8, true, false).unwrap();
        assert_eq!(with.encode("Shape the rice ball", "instruction").unwrap(), [2, 4, 5, 6, 7, 3, 0, 0]);
        let without = load(8, false, false).unwrap();
        assert_eq!(without.encode("Shape the rice ball", "instruction").unwrap(), [4, 5, 6, 7, 0, 0, 0, 0]);
    }

    #[test]
    fn an_instruction_longer_than_max_tokens_is_refused_with_its_length() {
        // The file's own truncation (max_length 4) is ignored: 6 ids do not fit in 5.
        let tok = load(5, true, false).unwrap();
        let err = tok.encode("shape the rice ball", "open.instruction").unwrap_err();
        assert_eq!(err.field, "open.instruction");
        assert!(err.message.contains("6 tokens, the model takes at most 5"), "{err}");
        assert!(err.message.contains("2 special token(s)"), "{err}");
        // Exactly L fits.
        assert_eq!(tok.encode("shape the rice", "instruction").unwrap(), [2, 4, 5, 6, 3]);
        let plain = load(3, false, false).unwrap();
        let err = plain.encode("shape the rice ball", "instruction").unwrap_err();
        assert_eq!(err.to_string(), "instruction: instruction is 4 tokens, the model takes at most 3; shorten it");
    }

    #[test]
    fn truncation_is_opt_in_and_keeps_the_special_tokens() {
        let tok = load(4, true, true).unwrap();
        assert_eq!(tok.encode("shape the rice ball", "instruction").unwrap(), [2, 4, 5, 3]);
        let plain = load(3, false, true).unwrap();
        assert_eq!(plain.encode("shape the rice ball", "instruction").unwrap(), [4, 5, 6]);
    }

    #[test]
    fn max_tokens_must_leave_room_after_the_special_tokens() {
        let msg = load(2, true, false).unwrap_err().to_string();
        assert!(msg.contains("tokenizer.json") && msg.contains("max_tokens = 2") && msg.contains("add_special_tokens"), "{msg}");
        // Without them, two ids are enough.
        assert_eq!(load(2, false, false).unwrap().encode("rice ball", "instruction").unwrap(), [6, 7]);
    }
}
