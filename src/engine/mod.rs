//! The engine: the one place that knows the order of work for a request
//! ([`pipeline`]: option and intent checks → memory reservation (`budget`) → admission →
//! preprocess (blocking pool) → enqueue (`batcher`), beside it a text query's embedding
//! (`texts`) → await → ranking under the intent (`intent`) → postprocess (`answer`, blocking
//! pool)) and the rules every transport shares: option limits, intents, deadlines, streams
//! of frames and their freshness ([`stream`]) and the model's metadata ([`ModelInfo`]).
//! Every edge and `sea-serve predict` call [`Engine::predict`] (a stream's frames go through
//! [`stream::Stream`]); `sea-serve eval` calls [`Engine::infer`]. Answers are values
//! ([`types`]): wire encodings (base64, little-endian floats, schemas) belong to the edges.
//!
//! Arrows run one way: `pipeline` and `stream` use the other parts; `types` (a leaf) is
//! used by all of them.

mod answer;
pub mod batcher;
pub mod budget;
mod info;
pub mod intent;
mod pipeline;
pub mod stream;
mod texts;
mod types;

pub use batcher::Freshness;
pub use info::{ModelInfo, PairInfo, Serving};
pub use intent::{Intent, Ranking};
pub use pipeline::{Engine, deadline_for};
pub use types::{
    EngineConfig, Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, HeatmapSize, ModelId,
    ModelSettings, Nearest, PairPrediction, PredictOptions, PredictRequest, Prediction,
    QueryAnswer, RawOutput, Shared, Timing,
};
