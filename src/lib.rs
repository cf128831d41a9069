//! sea-serve: an inference server for Self-Explainable Affordance (SEA) models.
//!
//! One image in; a ranked list of intentions ("I will cut with the knife") out, each with an
//! affordance heatmap. The flow of one request, and the module that owns each step:
//!
//! ```text
//! api::http ─┐                 ┌ imaging (decode, EXIF, resize, normalise; blocking pool)
//!            ├─> engine ───────┼ batcher (bounded queue → batches → model instances, own threads)
//! (api::grpc)┘                 └ postprocess (pair scores, top-k, captions, heatmaps, PNG)
//!                                   ▲
//!                     model (bundle: manifest, ONNX sessions, tokenizer, text embeddings)
//! ```

pub mod api;
pub mod batcher;
pub mod config;
pub mod engine;
pub mod error;
pub mod eval;
pub mod imaging;
pub mod model;
pub mod ort_env;
pub mod overlay;
pub mod postprocess;
pub mod predict_cli;
pub mod server;
pub mod telemetry;

pub use error::{Result, SeaError};
