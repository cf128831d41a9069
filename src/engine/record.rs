//! What the engine hands a recorder (`--record`) for each prediction it samples: the input
//! exactly as received, the options, the answer (its top-1 heatmap only) or the error, and
//! where the request came from. The recorder itself (MCAP files, a writer thread) lives
//! outside the engine (`crate::record`); the engine only sees [`Recorder`], which never
//! blocks.

use std::sync::Arc;
use std::time::{Duration, SystemTime};

use super::types::{PairPrediction, PredictOptions, Prediction};
use crate::error::SeaError;
use crate::imaging::ImageInput;

/// Where records go. `offer` must not block: a recorder that cannot keep up drops the
/// record and counts it.
pub trait Recorder: Send + Sync + std::fmt::Debug {
    /// Whether the next prediction is recorded (`--record-sample`).
    fn sample(&self) -> bool;
    /// Takes one record.
    fn offer(&self, record: Record);
    /// `Err` with why, while records cannot be written (readiness detail).
    fn health(&self) -> Result<(), String>;
}

/// One prediction as it was asked and answered.
#[derive(Debug)]
pub struct Record {
    /// The request's id, transport and caller (none outside a transport's request).
    pub request_id: Option<String>,
    pub transport: Option<&'static str>,
    pub client: Option<Arc<str>>,
    /// The level it ran at (0: the options asked none that exists).
    pub priority: u8,
    pub model_name: String,
    pub model_version: String,
    pub received: SystemTime,
    /// From `received` to the answer (or error).
    pub duration: Duration,
    pub image: ImageInput,
    pub options: PredictOptions,
    /// The answer, its heatmaps dropped but the top-1's; or the error.
    pub result: Result<Prediction, SeaError>,
}

/// The answer as recorded: only the top intention keeps its heatmap, the text query none.
pub fn trimmed(p: &Prediction) -> Prediction {
    let predictions = p
        .predictions
        .iter()
        .enumerate()
        .map(|(rank, i)| PairPrediction {
            rank: i.rank,
            action: i.action.clone(),
            object: i.object.clone(),
            caption: i.caption.clone(),
            score: i.score,
            action_score: i.action_score,
            object_score: i.object_score,
            known_pair: i.known_pair,
            heatmap: if rank == 0 { i.heatmap.clone() } else { None },
        })
        .collect();
    Prediction {
        model_name: p.model_name.clone(),
        model_version: p.model_version.clone(),
        width: p.width,
        height: p.height,
        predictions,
        query: None,
        batch_size: p.batch_size,
        timing: p.timing,
    }
}
