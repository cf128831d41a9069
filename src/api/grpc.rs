//! The gRPC edge (tonic): `sea.v1.Affordance` (Predict, PredictStream, GetModel). It turns
//! wire messages into the same [`PredictRequest`] the HTTP edge builds, and [`status_of`] is
//! the single gRPC mapping of [`SeaError`].

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::state::AppState;
use crate::engine::{HeatmapEncoding, HeatmapScope, PredictOptions, PredictRequest, Prediction};
use crate::error::SeaError;

/// Generated messages and services, and the descriptor set for reflection.
pub mod pb {
    tonic::include_proto!("sea.v1");
    /// Encoded `FileDescriptorSet` of proto/sea/v1 (for server reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/sea_descriptor.bin"));
}

use pb::affordance_server::Affordance;

/// The gRPC status of each error.
pub fn status_of(e: SeaError) -> Status {
    let msg = e.to_string();
    match e {
        SeaError::BadImage(_)
        | SeaError::BadRequest(_)
        | SeaError::BadOptions(_)
        | SeaError::UnsupportedMediaType(_) => Status::invalid_argument(msg),
        SeaError::TooLarge(_) => Status::resource_exhausted(msg),
        SeaError::Overloaded { .. } | SeaError::NotReady(_) => Status::unavailable(msg),
        SeaError::DeadlineExceeded { .. } | SeaError::ReadTimeout(_) => {
            Status::deadline_exceeded(msg)
        }
        SeaError::NotFound(_) => Status::not_found(msg),
        SeaError::Unauthorized(_) => Status::unauthenticated(msg),
        SeaError::Bundle(_) => Status::failed_precondition(msg),
        SeaError::Internal(_) => Status::internal(msg),
    }
}

/// The status label a finished call is counted under (`OK`, `InvalidArgument`, ...).
pub fn code_label<T>(result: &Result<T, SeaError>) -> String {
    match result {
        Ok(_) => "OK".to_string(),
        Err(e) => format!("{:?}", status_of(e.clone()).code()),
    }
}

/// Parses a `grpc-timeout` value ("100m", "2S", ...).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    let (num, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = num.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The service over shared state.
pub struct AffordanceService {
    state: Arc<AppState>,
    /// Frames of one stream computed at once.
    max_inflight: usize,
}

impl AffordanceService {
    /// A service answering through `state`'s engine.
    pub fn new(state: Arc<AppState>, max_inflight: usize) -> Self {
        AffordanceService {
            state,
            max_inflight: max_inflight.max(1),
        }
    }
}

/// The engine options of a gRPC request (enums checked; ranges are the engine's job).
pub fn request_options(r: &pb::PredictRequest) -> Result<PredictOptions, SeaError> {
    let heatmap = match pb::HeatmapEncoding::try_from(r.heatmap) {
        Ok(pb::HeatmapEncoding::Png) => HeatmapEncoding::Png,
        Ok(pb::HeatmapEncoding::RawF32) => HeatmapEncoding::Raw,
        Ok(pb::HeatmapEncoding::None) => HeatmapEncoding::None,
        Err(_) => {
            return Err(SeaError::BadOptions(format!(
                "heatmap encoding {} is not defined",
                r.heatmap
            )));
        }
    };
    let heatmaps = match pb::HeatmapScope::try_from(r.heatmaps) {
        Ok(pb::HeatmapScope::Top1) => HeatmapScope::Top1,
        Ok(pb::HeatmapScope::All) => HeatmapScope::All,
        Err(_) => {
            return Err(SeaError::BadOptions(format!(
                "heatmap scope {} is not defined",
                r.heatmaps
            )));
        }
    };
    let top_k = (r.top_k > 0).then_some(r.top_k as usize);
    Ok(PredictOptions {
        top_k,
        threshold: r.threshold,
        heatmap,
        heatmaps,
        heatmap_size: None,
    })
}

async fn predict_one(
    state: &AppState,
    r: pb::PredictRequest,
    deadline: Option<Instant>,
) -> Result<pb::PredictResponse, SeaError> {
    let engine = state.engine()?;
    let options = request_options(&r)?;
    let frame_id = r.frame_id;
    let p = engine
        .predict(PredictRequest {
            image: r.image.into(),
            options,
            deadline,
        })
        .await?;
    Ok(response(frame_id, p))
}

fn response(frame_id: u64, p: Prediction) -> pb::PredictResponse {
    let encoding = |e: HeatmapEncoding| match e {
        HeatmapEncoding::Png => pb::HeatmapEncoding::Png,
        HeatmapEncoding::Raw => pb::HeatmapEncoding::RawF32,
        HeatmapEncoding::None => pb::HeatmapEncoding::None,
    } as i32;
    pb::PredictResponse {
        frame_id,
        model_name: p.model_name,
        model_version: p.model_version,
        width: p.width,
        height: p.height,
        batch_size: p.batch_size as u32,
        timing: Some(pb::Timing {
            queue_ms: p.timing.queue,
            preprocess_ms: p.timing.preprocess,
            inference_ms: p.timing.inference,
            postprocess_ms: p.timing.postprocess,
        }),
        error: None,
        predictions: p
            .predictions
            .into_iter()
            .map(|q| pb::Intention {
                rank: q.rank as u32,
                action: q.action,
                object: q.object,
                caption: q.caption,
                score: q.score,
                action_score: q.action_score,
                object_score: q.object_score,
                heatmap: q.heatmap.map(|h| pb::Heatmap {
                    width: h.width,
                    height: h.height,
                    threshold: h.threshold,
                    encoding: encoding(h.encoding),
                    data: h.data,
                    peak: Some(pb::Point {
                        x: h.peak.0,
                        y: h.peak.1,
                    }),
                    bbox: h.bbox.map(|b| b.to_vec()).unwrap_or_default(),
                    coverage: h.coverage,
                }),
            })
            .collect(),
    }
}

fn error_frame(frame_id: u64, e: &SeaError) -> pb::PredictResponse {
    pb::PredictResponse {
        frame_id,
        error: Some(pb::Error {
            code: e.code().to_string(),
            message: e.to_string(),
        }),
        ..Default::default()
    }
}

/// The engine deadline of a call. tonic's transport cancels a call at its `grpc-timeout`
/// with status CANCELLED; the engine gives up a little earlier (5%, at most 5 ms) so that
/// the client gets the DEADLINE_EXCEEDED the gRPC spec asks for.
fn deadline_of<T>(req: &Request<T>, default: Option<Duration>) -> Option<Instant> {
    let from_header = req
        .metadata()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout);
    from_header
        .or(default)
        .map(|d| Instant::now() + d - (d / 20).min(Duration::from_millis(5)))
}

/// Response stream of `PredictStream`.
pub type FrameStream = Pin<Box<dyn Stream<Item = Result<pb::PredictResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Affordance for AffordanceService {
    async fn predict(
        &self,
        request: Request<pb::PredictRequest>,
    ) -> Result<Response<pb::PredictResponse>, Status> {
        let started = Instant::now();
        let deadline = deadline_of(&request, self.state.edge.default_deadline);
        let result = predict_one(&self.state, request.into_inner(), deadline).await;
        self.state
            .metrics
            .record_request("grpc:Predict", &code_label(&result), started);
        result.map(Response::new).map_err(status_of)
    }

    type PredictStreamStream = FrameStream;

    async fn predict_stream(
        &self,
        request: Request<Streaming<pb::PredictRequest>>,
    ) -> Result<Response<FrameStream>, Status> {
        let state = self.state.clone();
        let frames = request.into_inner().map(move |frame| {
            let state = state.clone();
            async move {
                let frame = frame?;
                let id = frame.frame_id;
                let deadline = state.edge.default_deadline.map(|d| Instant::now() + d);
                let result = predict_one(&state, frame, deadline).await;
                state
                    .metrics
                    .requests
                    .with_label_values(&["grpc:PredictStream", &code_label(&result)])
                    .inc();
                Ok(result.unwrap_or_else(|e| error_frame(id, &e)))
            }
        });
        // `buffered` keeps order and stops pulling frames while `max_inflight` are computing.
        Ok(Response::new(Box::pin(frames.buffered(self.max_inflight))))
    }

    async fn get_model(
        &self,
        _: Request<pb::GetModelRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let engine = self
            .state
            .current_engine()
            .ok_or_else(|| status_of(SeaError::NotReady("model is still loading".into())))?;
        let spec = &engine.spec;
        let m = &spec.manifest;
        let label = |l: &crate::model::manifest::Label| pb::Label {
            label: l.label.clone(),
            phrase: l.phrase.clone(),
        };
        Ok(Response::new(pb::ModelInfo {
            name: m.name.clone(),
            version: m.version.clone(),
            description: m.description.clone(),
            actions: m.actions.iter().map(label).collect(),
            objects: m.objects.iter().map(label).collect(),
            pairs: spec
                .pairs
                .iter()
                .map(|p| pb::Pair {
                    action: m.actions[p.action].label.clone(),
                    object: m.objects[p.object].label.clone(),
                    caption: p.caption.clone(),
                })
                .collect(),
            input_width: m.preprocess.width,
            input_height: m.preprocess.height,
            default_threshold: m.heatmap.beta,
            provenance_json: m.provenance.to_string(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_units() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse_grpc_timeout("x"), None);
        assert_eq!(parse_grpc_timeout(""), None);
    }
}
