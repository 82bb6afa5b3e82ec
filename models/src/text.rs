//! The instruction tokenizer: a Hugging Face `tokenizer.json`, padded or
//! truncated to the backbone's fixed token length.

use std::path::Path;

use tokenizers::Tokenizer;

use crate::error::{InputError, PackageError};
use crate::manifest::TokenizerSection;

/// Turns instructions into the `[L]` int64 ids the backbone takes.
pub struct InstructionTokenizer {
    inner: Tokenizer,
    max_tokens: usize,
    pad_id: i64,
    max_bytes: usize,
}

impl std::fmt::Debug for InstructionTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InstructionTokenizer").field("max_tokens", &self.max_tokens).finish()
    }
}

impl InstructionTokenizer {
    /// Loads `path` (the package's tokenizer file).
    pub fn load(path: &Path, section: &TokenizerSection) -> Result<Self, PackageError> {
        let inner = Tokenizer::from_file(path).map_err(|e| PackageError::Tokenizer { path: path.to_owned(), message: e.to_string() })?;
        Ok(Self { inner, max_tokens: section.max_tokens, pad_id: section.pad_id, max_bytes: section.max_instruction_bytes })
    }

    /// Token length L.
    pub fn max_tokens(&self) -> usize {
        self.max_tokens
    }

    /// Longest accepted instruction in bytes.
    pub fn max_bytes(&self) -> usize {
        self.max_bytes
    }

    /// Writes `max_tokens` ids for `text` into `out` (truncated, then padded with `pad_id`).
    pub fn encode_into(&self, text: &str, field: &str, out: &mut [i64]) -> Result<(), InputError> {
        if text.len() > self.max_bytes {
            return Err(InputError::new(field, format!("instruction is {} bytes, at most {} allowed", text.len(), self.max_bytes)));
        }
        if text.trim().is_empty() {
            return Err(InputError::new(field, "instruction is empty"));
        }
        let encoding = self.inner.encode(text, false).map_err(|e| InputError::new(field, format!("cannot tokenize: {e}")))?;
        out.fill(self.pad_id);
        for (slot, id) in out.iter_mut().zip(encoding.get_ids()) {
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
