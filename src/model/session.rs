//! ONNX Runtime sessions behind typed calls: nothing above this module touches `ort` types.

use std::path::Path;

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, TensorRef, ValueType};

use super::manifest::{Dim, FileSpec};
use crate::error::{Result, SeaError};

/// Opens `dir/spec.path` and checks its inputs/outputs against the manifest's declaration.
pub fn open(dir: &Path, spec: &FileSpec, intra_threads: usize) -> Result<Session> {
    let path = dir.join(&spec.path);
    let shown = spec.path.as_str();
    if !path.is_file() {
        return Err(SeaError::Bundle(format!(
            "{shown}: missing from the bundle"
        )));
    }
    let env = crate::ort_env::environment(None)?;
    let fail = |e: String| SeaError::Bundle(format!("{shown}: {e}"));
    let session = Session::builder(&env)
        .map_err(|e| fail(e.to_string()))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(|e| fail(e.to_string()))?
        .with_intra_threads(intra_threads)
        .map_err(|e| fail(e.to_string()))?
        .with_inter_threads(1)
        .map_err(|e| fail(e.to_string()))?
        .commit_from_file(&path)
        .map_err(|e| fail(format!("cannot load ONNX model: {e}")))?;
    check_signature(&session, spec)?;
    Ok(session)
}

fn dtype_name(t: TensorElementType) -> &'static str {
    match t {
        TensorElementType::Float32 => "float32",
        TensorElementType::Int64 => "int64",
        _ => "other",
    }
}

fn check_signature(session: &Session, spec: &FileSpec) -> Result<()> {
    let outlets = session.inputs().iter().chain(session.outputs());
    let actual: Vec<(&str, &ValueType)> = outlets.map(|o| (o.name(), o.dtype())).collect();
    for t in spec.inputs.iter().chain(&spec.outputs) {
        let Some((_, vt)) = actual.iter().find(|(n, _)| *n == t.name) else {
            let names: Vec<&str> = actual.iter().map(|(n, _)| *n).collect();
            return Err(SeaError::Bundle(format!(
                "{}: no tensor named {:?} (the model has {names:?})",
                spec.path, t.name
            )));
        };
        let (Some(ty), Some(shape)) = (vt.tensor_type(), vt.tensor_shape()) else {
            return Err(SeaError::Bundle(format!(
                "{}: {} is not a tensor",
                spec.path, t.name
            )));
        };
        if dtype_name(ty) != t.dtype {
            return Err(SeaError::Bundle(format!(
                "{}: {} is {}, the manifest says {}",
                spec.path,
                t.name,
                dtype_name(ty),
                t.dtype
            )));
        }
        let dims: &[i64] = shape;
        let mismatch = dims.len() != t.shape.len()
            || dims
                .iter()
                .zip(&t.shape)
                .any(|(d, m)| matches!(m, Dim::Fixed(n) if *d >= 0 && d != n));
        if mismatch {
            return Err(SeaError::Bundle(format!(
                "{}: {} has shape {dims:?}, the manifest says {:?}",
                spec.path, t.name, t.shape
            )));
        }
    }
    Ok(())
}

/// Output of the vision model for a batch, row-major, `batch` rows each.
pub struct VisionOutput {
    pub batch: usize,
    pub action_logits: Vec<f32>,
    pub object_logits: Vec<f32>,
    pub patch_embeds: Vec<f32>,
}

/// One vision session (not thread-safe: one batch at a time, `&mut self`).
pub struct VisionSession {
    session: Session,
    /// Floats per image in the input tensor (3·H·W).
    pub input_len: usize,
    shape: [usize; 3],
}

impl VisionSession {
    /// Wraps a checked session; `shape` is [3, H, W].
    pub fn new(session: Session, shape: [usize; 3]) -> Self {
        VisionSession {
            session,
            input_len: shape.iter().product(),
            shape,
        }
    }

    /// Runs `batch` images packed in `input` (batch × 3 × H × W floats).
    pub fn run(&mut self, input: &[f32], batch: usize) -> Result<VisionOutput> {
        let [c, h, w] = self.shape;
        let tensor =
            TensorRef::from_array_view(([batch, c, h, w], input)).map_err(SeaError::internal)?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => tensor])
            .map_err(SeaError::internal)?;
        let take = |name: &str| -> Result<Vec<f32>> {
            let (_, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(SeaError::internal)?;
            Ok(data.to_vec())
        };
        Ok(VisionOutput {
            batch,
            action_logits: take("action_logits")?,
            object_logits: take("object_logits")?,
            patch_embeds: take("patch_embeds")?,
        })
    }
}

/// Runs the text encoder once over token ids [n, len] → embeddings [n, dim].
pub fn embed_text(
    session: &mut Session,
    ids: &[i64],
    n: usize,
    len: usize,
) -> Result<(Vec<f32>, usize)> {
    let tensor = TensorRef::from_array_view(([n, len], ids)).map_err(SeaError::internal)?;
    let outputs = session
        .run(ort::inputs!["input_ids" => tensor])
        .map_err(SeaError::internal)?;
    let (shape, data) = outputs["text_embeds"]
        .try_extract_tensor::<f32>()
        .map_err(SeaError::internal)?;
    let dim = shape.last().copied().unwrap_or(0).max(0) as usize;
    Ok((data.to_vec(), dim))
}
