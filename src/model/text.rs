//! The bundle's text side: the tokenizer and `text.onnx`, turning captions into unit-length
//! CLIP-space embeddings (every valid pair's caption at load; free-text queries later).

use std::path::Path;

use ort::session::Session;
use ort::value::TensorRef;

use super::manifest::Manifest;
use super::runtime::Runtime;
use super::session;
use crate::error::{Result, SeaError};

/// Tokenizer plus text encoder.
pub struct TextEncoder {
    tokenizer: tokenizers::Tokenizer,
    session: Session,
    context_length: usize,
    tokenizer_file: String,
    model_file: String,
}

impl TextEncoder {
    /// Opens the bundle's tokenizer and `files.text` (one intra-op thread).
    pub fn open(runtime: &Runtime, dir: &Path, m: &Manifest) -> Result<TextEncoder> {
        let spec = m
            .files
            .get("text")
            .ok_or_else(|| SeaError::Bundle("manifest.json: files has no \"text\" entry".into()))?;
        let tokenizer =
            tokenizers::Tokenizer::from_file(dir.join(&m.text.tokenizer)).map_err(|e| {
                SeaError::Bundle(format!("{}: cannot load tokenizer: {e}", m.text.tokenizer))
            })?;
        Ok(TextEncoder {
            tokenizer,
            session: session::open(runtime, dir, spec, 1)?,
            context_length: m.text.context_length,
            tokenizer_file: m.text.tokenizer.clone(),
            model_file: spec.path.clone(),
        })
    }

    /// Unit-length embeddings of `texts`, one per text, in one run of the encoder.
    pub fn embed(&mut self, texts: &[String]) -> Result<Vec<Vec<f32>>> {
        let len = self.context_length;
        let mut ids = Vec::with_capacity(texts.len() * len);
        for t in texts {
            ids.extend(token_ids(&self.tokenizer, t, len, &self.tokenizer_file)?);
        }
        let tensor = TensorRef::from_array_view(([texts.len(), len], &ids[..]))
            .map_err(SeaError::internal)?;
        let out = self
            .session
            .run(ort::inputs!["input_ids" => tensor])
            .map_err(SeaError::internal)?;
        let (shape, data) = out["text_embeds"]
            .try_extract_tensor::<f32>()
            .map_err(SeaError::internal)?;
        let dim = shape.last().copied().unwrap_or(0).max(0) as usize;
        if dim == 0 || data.len() != dim * texts.len() {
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
}

/// Token ids of `text`, exactly `len` long: the tokenizer's own truncation and padding, then
/// zero padding / truncation keeping the final token, should the file not set them.
pub fn token_ids(
    tok: &tokenizers::Tokenizer,
    text: &str,
    len: usize,
    file: &str,
) -> Result<Vec<i64>> {
    let enc = tok
        .encode(text, true)
        .map_err(|e| SeaError::Bundle(format!("{file}: cannot tokenize {text:?}: {e}")))?;
    let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i64::from(i)).collect();
    if ids.len() > len {
        let last = ids[ids.len() - 1];
        ids.truncate(len);
        ids[len - 1] = last;
    }
    ids.resize(len, 0);
    Ok(ids)
}
