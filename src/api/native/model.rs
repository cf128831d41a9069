//! `GET /v1/model` and `/v1/models/{name}`'s answer: the served model as the native API
//! publishes it, translated from [`ModelInfo`] — its own schema, so the bundle manifest's
//! format stays free to change.

use serde::Serialize;
use utoipa::ToSchema;

use crate::engine::ModelInfo;

/// The served model.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelJson {
    pub name: String,
    pub version: String,
    /// The bundle's own description (for `sea-tiny`: trained on synthetic data).
    pub description: String,
    pub actions: Vec<LabelJson>,
    pub objects: Vec<LabelJson>,
    /// The (action, object) pairs the model ranks, with their captions.
    pub pairs: Vec<PairJson>,
    pub preprocess: PreprocessJson,
    /// The patch grid the model's heatmaps come at.
    pub grid: GridJson,
    pub heatmap: HeatmapDefaultsJson,
    /// How the model was made (training data, metrics, commit), as its bundle states it.
    #[schema(value_type = Object)]
    pub provenance: serde_json::Value,
    /// The bundle's vision file in use (`vision`, `vision_int8`, ...).
    pub vision_file: String,
    /// The execution provider in use (`cpu`, `cuda:0`, `tensorrt:0`).
    pub device: String,
    /// Why `--device auto` fell back to the CPU, when it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub device_fallback: Option<String>,
    /// Whether free-text intent queries (`text=`) can be answered.
    pub text_queries: bool,
    pub serving: ServingJson,
}

/// A vocabulary entry: its AGD20K label and the phrase captions use.
#[derive(Debug, Serialize, ToSchema)]
pub struct LabelJson {
    pub label: String,
    pub phrase: String,
}

/// One ranked pair and its caption.
#[derive(Debug, Serialize, ToSchema)]
pub struct PairJson {
    pub action: String,
    pub object: String,
    pub caption: String,
}

/// How an image becomes the model's input.
#[derive(Debug, Serialize, ToSchema)]
pub struct PreprocessJson {
    pub width: u32,
    pub height: u32,
    /// The resize filter.
    pub resize: String,
    pub keep_aspect: bool,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub channel_order: String,
    pub layout: String,
    pub scale: f32,
}

/// Patch rows and columns.
#[derive(Debug, Serialize, ToSchema)]
pub struct GridJson {
    pub height: usize,
    pub width: usize,
}

/// The heatmap's default β and how it is upsampled from the grid.
#[derive(Debug, Serialize, ToSchema)]
pub struct HeatmapDefaultsJson {
    pub beta: f32,
    pub upsample: String,
}

/// How the model is batched and how many instances run it.
#[derive(Debug, Serialize, ToSchema)]
pub struct ServingJson {
    pub max_batch_size: usize,
    pub max_queue_delay_us: u64,
    pub max_queue_size: usize,
    pub instances: usize,
    /// Priority levels, 1 (highest) to this; a request asking none gets `default_priority`.
    pub priority_levels: u8,
    pub default_priority: u8,
}

impl From<&ModelInfo> for ModelJson {
    fn from(m: &ModelInfo) -> Self {
        let labels = |v: &[crate::model::manifest::Label]| {
            v.iter()
                .map(|l| LabelJson {
                    label: l.label.clone(),
                    phrase: l.phrase.clone(),
                })
                .collect()
        };
        let p = &m.preprocess;
        ModelJson {
            name: m.name.clone(),
            version: m.version.clone(),
            description: m.description.clone(),
            actions: labels(&m.actions),
            objects: labels(&m.objects),
            pairs: m
                .pairs
                .iter()
                .map(|p| PairJson {
                    action: p.action.clone(),
                    object: p.object.clone(),
                    caption: p.caption.clone(),
                })
                .collect(),
            preprocess: PreprocessJson {
                width: p.width,
                height: p.height,
                resize: p.resize.clone(),
                keep_aspect: p.keep_aspect,
                mean: p.mean,
                std: p.std,
                channel_order: p.channel_order.clone(),
                layout: p.layout.clone(),
                scale: p.scale,
            },
            grid: GridJson {
                height: m.grid.height,
                width: m.grid.width,
            },
            heatmap: HeatmapDefaultsJson {
                beta: m.heatmap.beta,
                upsample: m.heatmap.upsample.clone(),
            },
            provenance: m.provenance.clone(),
            vision_file: m.vision_file.clone(),
            device: m.device.clone(),
            device_fallback: m.device_fallback.clone(),
            text_queries: m.text_queries,
            serving: ServingJson {
                max_batch_size: m.serving.max_batch_size,
                max_queue_delay_us: m.serving.max_queue_delay_us,
                max_queue_size: m.serving.max_queue_size,
                instances: m.serving.instances,
                priority_levels: m.serving.priority_levels,
                default_priority: m.serving.default_priority,
            },
        }
    }
}
