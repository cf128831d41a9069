//! sea-serve: an inference server for Self-Explainable Affordance (SEA) models.
//!
//! One image in; a ranked list of intentions ("I will cut with the knife") out, each with an
//! affordance heatmap. The flow of one request, and the module that owns each step:
//!
//! ```text
//! server (listeners, router, gRPC services, middleware: auth, metrics)
//!   └─> api (native HTTP + gRPC, OIP v2, admin; api::edge maps errors once per transport)
//!         └─> engine (admission, deadline, preprocess → queue → postprocess; ModelInfo)
//!               ├─ imaging      decode, EXIF, resize, normalise (engine::cpu, off the async workers)
//!               ├─ engine::batcher  bounded queue → batches → model instances (own threads)
//!               │     └─> model (Runner: sessions, outputs, text, runtime = ONNX Runtime + device)
//!               ├─ postprocess  pair scores, top-k, cosine maps, heatmaps, PNG
//!               └─ engine::record → record (`--record`: MCAP files; read by `replay`)
//! ```

pub mod alloc;
pub mod api;
pub mod config;
pub mod engine;
pub mod error;
pub mod eval;
pub mod imaging;
pub mod model;
pub mod overlay;
pub mod postprocess;
pub mod predict_cli;
pub mod record;
pub mod replay;
pub mod repository;
pub mod server;
pub mod telemetry;
pub mod thread_priority;
pub mod ui;

pub use error::{Result, SeaError};
