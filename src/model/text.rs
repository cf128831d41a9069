//! The bundle's text side: the tokenizer and `text.onnx`, turning captions into unit-length
//! CLIP-space embeddings (every valid pair's caption at load; intent queries later).

use std::path::Path;

use ort::session::Session;
use ort::value::TensorRef;
use tokenizers::models::ModelWrapper;

use super::manifest::Manifest;
use super::runtime::Runtime;
use super::session;
use crate::error::{Result, SeaError};

/// The bundle's tokenizer, framing every text to exactly `context_length` ids.
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    context_length: usize,
    file: String,
    /// The vocabulary's unknown-word token, if it has one (word-level vocabularies do;
    /// CLIP's byte-level BPE represents every text).
    unk: Option<String>,
}

impl Tokenizer {
    /// Loads `text.tokenizer` of the manifest.
    pub fn open(dir: &Path, m: &Manifest) -> Result<Tokenizer> {
        let file = m.text.tokenizer.clone();
        let inner = tokenizers::Tokenizer::from_file(dir.join(&file))
            .map_err(|e| SeaError::Bundle(format!("{file}: cannot load tokenizer: {e}")))?;
        let unk = match inner.get_model() {
            ModelWrapper::WordLevel(w) => Some(w.unk_token.clone()),
            ModelWrapper::WordPiece(w) => Some(w.unk_token.clone()),
            ModelWrapper::BPE(b) => b.unk_token.clone(),
            ModelWrapper::Unigram(_) => None,
        };
        Ok(Tokenizer {
            inner,
            context_length: m.text.context_length,
            file,
            unk,
        })
    }

    /// Ids per text.
    pub fn context_length(&self) -> usize {
        self.context_length
    }

    /// Ids run from 0 to this (special tokens included).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Token ids of `text`, exactly `context_length` long: the tokenizer's own truncation
    /// and padding, then zero padding / truncation keeping the final token, should the
    /// file not set them.
    pub fn ids(&self, text: &str) -> Result<Vec<i64>> {
        Ok(self.encode(text)?.0)
    }

    /// Token ids of `text` and the words of it the vocabulary does not know (each once,
    /// in order).
    pub fn encode(&self, text: &str) -> Result<(Vec<i64>, Vec<String>)> {
        let enc = self.inner.encode(text, true).map_err(|e| {
            SeaError::Bundle(format!("{}: cannot tokenize {text:?}: {e}", self.file))
        })?;
        let mut unknown: Vec<String> = Vec::new();
        if let Some(unk) = &self.unk {
            for (token, &(start, end)) in enc.get_tokens().iter().zip(enc.get_offsets()) {
                let word = text.get(start..end).unwrap_or(token).to_string();
                if token == unk && !unknown.contains(&word) {
                    unknown.push(word);
                }
            }
        }
        let len = self.context_length;
        let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i64::from(i)).collect();
        if ids.len() > len {
            let last = ids[ids.len() - 1];
            ids.truncate(len);
            ids[len - 1] = last;
        }
        ids.resize(len, 0);
        Ok((ids, unknown))
    }
}

/// The text encoder (`files.text`).
pub struct TextEncoder {
    session: Session,
    context_length: usize,
    model_file: String,
}

impl TextEncoder {
    /// Opens the bundle's `files.text` (one intra-op thread); `None` when the bundle has
    /// no text encoder.
    pub fn open(runtime: &Runtime, dir: &Path, m: &Manifest) -> Result<Option<TextEncoder>> {
        let Some(spec) = m.files.get("text") else {
            return Ok(None);
        };
        Ok(Some(TextEncoder {
            session: session::open(runtime, dir, spec, 1)?,
            context_length: m.text.context_length,
            model_file: spec.path.clone(),
        }))
    }

    /// Unit-length embeddings of the texts whose ids (`context_length` each) are packed in
    /// `ids`, in one run of the encoder.
    pub fn embed_ids(&mut self, ids: &[i64]) -> Result<Vec<Vec<f32>>> {
        let n = ids.len() / self.context_length.max(1);
        let tensor = TensorRef::from_array_view(([n, self.context_length], ids))
            .map_err(SeaError::internal)?;
        let out = self
            .session
            .run(ort::inputs!["input_ids" => tensor])
            .map_err(SeaError::internal)?;
        let (shape, data) = out["text_embeds"]
            .try_extract_tensor::<f32>()
            .map_err(SeaError::internal)?;
        let dim = shape.last().copied().unwrap_or(0).max(0) as usize;
        if dim == 0 || data.len() != dim * n {
            return Err(SeaError::Bundle(format!(
                "{}: text_embeds has an unexpected size",
                self.model_file
            )));
        }
        Ok(data
            .chunks_exact(dim)
            .map(crate::postprocess::unit)
            .collect())
    }

    /// Unit-length embeddings of `texts`, one per text, in one run of the encoder.
    pub fn embed(&mut self, tokenizer: &Tokenizer, texts: &[String]) -> Result<Vec<Vec<f32>>> {
        let mut ids = Vec::with_capacity(texts.len() * self.context_length);
        for t in texts {
            ids.extend(tokenizer.ids(t)?);
        }
        self.embed_ids(&ids)
    }
}
