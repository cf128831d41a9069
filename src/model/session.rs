//! ONNX Runtime sessions behind typed calls: nothing above `model` touches `ort` types.
//! [`VisionSession`] is the [`Runner`] the batcher drives.

use std::path::Path;
use std::sync::Arc;

use ort::session::{RunOptions, Session};
use ort::value::{TensorElementType, TensorRef, ValueType};

use super::manifest::{Dim, FileSpec};
use super::outputs::{self, BatchOutput, ImageOutput};
use super::runtime::Runtime;
use super::{Interrupt, Runner};
use crate::error::{Result, SeaError};

/// Opens `dir/spec.path` on `runtime` and checks its inputs/outputs against the manifest's
/// declaration.
pub fn open(
    runtime: &Runtime,
    dir: &Path,
    spec: &FileSpec,
    intra_threads: usize,
) -> Result<Session> {
    let path = dir.join(&spec.path);
    let shown = spec.path.as_str();
    if !path.is_file() {
        return Err(SeaError::Bundle(format!(
            "{shown}: missing from the bundle"
        )));
    }
    let session = runtime.session(&path, intra_threads)?;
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

/// Opens a checked vision session (the same file and options every time).
type Reopen = Box<dyn FnMut() -> Result<Session> + Send>;

/// One vision session (not thread-safe: one batch at a time, `&mut self`).
pub struct VisionSession {
    session: Session,
    reopen: Reopen,
    /// Every run's options: their terminate flag is the [`Interrupt`].
    options: Arc<RunOptions>,
    /// Floats per image in the input tensor (3·H·W).
    input_len: usize,
    shape: [usize; 3],
}

impl VisionSession {
    /// Opens a session with `reopen` (kept to rebuild it); `shape` is [3, H, W].
    pub fn new(
        mut reopen: impl FnMut() -> Result<Session> + Send + 'static,
        shape: [usize; 3],
    ) -> Result<Self> {
        Ok(VisionSession {
            session: reopen()?,
            reopen: Box::new(reopen),
            options: Arc::new(RunOptions::new().map_err(SeaError::internal)?),
            input_len: shape.iter().product(),
            shape,
        })
    }

    /// Runs `batch` images packed in `input` (batch × 3 × H × W floats).
    pub fn run_batch(&mut self, input: &[f32], batch: usize) -> Result<BatchOutput> {
        let [c, h, w] = self.shape;
        let tensor =
            TensorRef::from_array_view(([batch, c, h, w], input)).map_err(SeaError::internal)?;
        let out = self
            .session
            .run_with_options(ort::inputs![outputs::IMAGE => tensor], &*self.options)
            .map_err(SeaError::internal)?;
        let take = |name: &str| -> Result<Vec<f32>> {
            let (_, data) = out[name]
                .try_extract_tensor::<f32>()
                .map_err(SeaError::internal)?;
            Ok(data.to_vec())
        };
        let [a, o, p] = outputs::OUTPUTS;
        Ok(BatchOutput {
            batch,
            tensors: [take(a)?, take(o)?, take(p)?],
        })
    }
}

impl Runner for VisionSession {
    type Output = ImageOutput;

    fn input_len(&self) -> usize {
        self.input_len
    }

    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<ImageOutput>> {
        Ok(self.run_batch(input, batch)?.split())
    }

    /// A fresh session from the bundle's file, warmed with one image.
    fn rebuild(&mut self) -> Result<()> {
        let mut fresh = VisionSession {
            session: (self.reopen)()?,
            reopen: Box::new(|| Err(SeaError::Internal("not reopened".into()))),
            options: Arc::new(RunOptions::new().map_err(SeaError::internal)?),
            input_len: self.input_len,
            shape: self.shape,
        };
        fresh.run_batch(&vec![0.0; self.input_len], 1)?;
        self.session = fresh.session;
        Ok(())
    }

    fn interrupt(&self) -> Option<Arc<dyn Interrupt>> {
        Some(self.options.clone())
    }
}

/// ONNX Runtime's terminate flag (`OrtRunOptions`, checked between operators).
impl Interrupt for RunOptions {
    fn stop(&self) {
        let _ = self.terminate();
    }

    fn reset(&self) {
        let _ = self.unterminate();
    }
}
