//! The engine: the one place that knows the order of work for a request
//! ([`pipeline`]: option and intent checks → memory reservation (`budget`) → admission →
//! preprocess (off the async workers, at its level's OS priority: `cpu`) → enqueue
//! (`batcher`), beside it a text query's embedding (`texts`) → await → ranking under the
//! intent (`intent`) → postprocess (`answer`, as preprocess, its maps in parallel on
//! rayon)) and the rules every transport shares: option limits,
//! intents, deadlines, priority levels ([`priority`]), streams of frames and their freshness ([`stream`]) and the model's
//! metadata ([`ModelInfo`]).
//! Every edge and `sea-serve predict` call [`Engine::predict`] (a stream's frames go through
//! [`stream::Stream`]); `sea-serve eval` calls [`Engine::infer`]. Answers are values
//! ([`types`]): wire encodings (base64, little-endian floats, schemas) belong to the edges.
//!
//! Arrows run one way: `stream` uses `pipeline`, which uses the other parts; `types` (the
//! values) sits below all of them but `batcher`, `intent` and `priority`.

mod answer;
pub mod batcher;
pub mod budget;
pub mod cpu;
mod info;
pub mod intent;
mod pipeline;
pub mod priority;
pub mod record;
pub mod stream;
mod texts;
mod types;

pub use batcher::Freshness;
pub use info::{ModelInfo, PairInfo, Serving};
pub use intent::{Intent, Ranking};
pub use pipeline::{Engine, EngineConfig, ModelSettings, Shared, deadline_for};
pub use priority::{Ask, Levels, Priority};
pub use types::{
    Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, HeatmapSize, ModelId, Nearest,
    PairPrediction, PredictOptions, PredictRequest, Prediction, QueryAnswer, RawOutput, Timing,
};
