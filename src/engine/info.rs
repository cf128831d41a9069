//! The served model's metadata, built once per load and translated by every transport
//! (native HTTP and gRPC, OIP REST and gRPC) — never assembled per edge.

use std::sync::Arc;

use serde::Serialize;

use crate::model::ModelSpec;
use crate::model::manifest::{Grid, HeatmapSpec, Label, Preprocess};
use crate::model::samples::Sample;

/// One valid (action, object) pair and its caption.
#[derive(Debug, Clone, Serialize)]
pub struct PairInfo {
    pub action: String,
    pub object: String,
    pub caption: String,
}

/// What a client may know about the served model.
#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    pub name: String,
    pub version: String,
    /// The bundle's own description (for `sea-tiny`: trained on synthetic data).
    pub description: String,
    pub actions: Vec<Label>,
    pub objects: Vec<Label>,
    pub pairs: Vec<PairInfo>,
    pub preprocess: Preprocess,
    pub grid: Grid,
    /// Default β and the upsampling method.
    pub heatmap: HeatmapSpec,
    pub provenance: serde_json::Value,
    /// The manifest's vision file in use (`vision`, `vision_int8`, ...).
    pub vision_file: String,
    /// The execution provider in use (`cpu`, `cuda:0`, `tensorrt:0`).
    pub device: String,
    /// Why `--device auto` fell back to the CPU, when it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub device_fallback: Option<String>,
    /// Whether free-text intent queries can be answered (the bundle ships `text.onnx`).
    pub text_queries: bool,
    /// How it is batched and how many instances run it.
    pub serving: Serving,
    /// The bundle's example images (`GET /v1/models/{name}/samples`), bytes in memory.
    #[serde(skip)]
    pub samples: Arc<[Sample]>,
}

/// The batcher's settings and the instances of a loaded model (the flags, with the model's
/// `config.json` overrides).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Serving {
    pub max_batch_size: usize,
    pub max_queue_delay_us: u64,
    pub max_queue_size: usize,
    pub instances: usize,
    /// Priority levels (1 is the highest) and the level of requests that ask none.
    pub priority_levels: u8,
    pub default_priority: u8,
}

impl ModelInfo {
    /// The metadata of a loaded bundle.
    pub fn of(spec: &ModelSpec) -> ModelInfo {
        let m = &spec.manifest;
        ModelInfo {
            name: m.name.clone(),
            version: m.version.clone(),
            description: m.description.clone(),
            actions: m.actions.clone(),
            objects: m.objects.clone(),
            pairs: spec
                .pairs
                .iter()
                .map(|p| PairInfo {
                    action: m.actions[p.action].label.clone(),
                    object: m.objects[p.object].label.clone(),
                    caption: p.caption.clone(),
                })
                .collect(),
            preprocess: m.preprocess.clone(),
            grid: m.grid,
            heatmap: m.heatmap.clone(),
            provenance: m.provenance.clone(),
            vision_file: spec.vision_file.clone(),
            device: spec.device.name(),
            device_fallback: spec.device_fallback.clone(),
            text_queries: spec.has_text_encoder,
            serving: Serving::default(),
            samples: spec.samples.clone(),
        }
    }

    /// The model's input size (width, height).
    pub fn input_size(&self) -> (u32, u32) {
        (self.preprocess.width, self.preprocess.height)
    }
}
