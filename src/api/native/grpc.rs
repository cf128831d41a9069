//! The native gRPC service (tonic): `sea.v1.Affordance` (Predict, PredictStream, GetModel).
//! It turns wire messages into the same [`PredictRequest`] the HTTP API builds; errors map
//! through `api::edge::grpc::status_of`.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::api::edge::f32_le_bytes;
use crate::api::edge::grpc::{client_budget, code_label, status_of};
use crate::api::state::AppState;
use crate::engine::{
    HeatmapData, HeatmapFormat, HeatmapScope, PredictOptions, PredictRequest, Prediction,
};
use crate::error::SeaError;
use crate::imaging::{ImageInput, PixelFormat, RawImage};

/// Generated messages and services, and the descriptor set for reflection.
pub mod pb {
    tonic::include_proto!("sea.v1");
    /// Encoded `FileDescriptorSet` of proto/sea/v1 (for server reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/sea_descriptor.bin"));
}

use pb::affordance_server::Affordance;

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
        Ok(pb::HeatmapEncoding::Png) => HeatmapFormat::Png,
        Ok(pb::HeatmapEncoding::RawF32) => HeatmapFormat::Values,
        Ok(pb::HeatmapEncoding::None) => HeatmapFormat::None,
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
        heatmap_size: r.heatmap_size.parse()?,
    })
}

/// The encoded bytes or the raw frame of a request (exactly one of them).
fn image_input(image: Vec<u8>, raw: Option<pb::RawImage>) -> Result<ImageInput, SeaError> {
    let Some(raw) = raw else {
        return Ok(image.into());
    };
    if !image.is_empty() {
        return Err(SeaError::BadRequest(
            "send either image (encoded bytes) or raw (a frame), not both".into(),
        ));
    }
    let format = match pb::PixelFormat::try_from(raw.pixel_format) {
        Ok(pb::PixelFormat::Rgb8) => PixelFormat::Rgb8,
        Ok(pb::PixelFormat::Bgr8) => PixelFormat::Bgr8,
        Ok(pb::PixelFormat::Rgba8) => PixelFormat::Rgba8,
        Ok(pb::PixelFormat::Bgra8) => PixelFormat::Bgra8,
        Ok(pb::PixelFormat::Mono8) => PixelFormat::Mono8,
        _ => {
            return Err(SeaError::BadOptions(format!(
                "raw.pixel_format {} is not a pixel format (RGB8, BGR8, RGBA8, BGRA8, MONO8)",
                raw.pixel_format
            )));
        }
    };
    Ok(ImageInput::Raw(RawImage {
        width: raw.width,
        height: raw.height,
        format,
        row_stride: raw.row_stride,
        data: raw.data.into(),
    }))
}

/// Answers one message; the deadline is the engine's rule over the call's budget, no
/// later than `call_deadline` (a stream's own deadline bounds each of its frames).
async fn predict_one(
    state: &AppState,
    r: pb::PredictRequest,
    call_budget: Option<std::time::Duration>,
    call_deadline: Option<Instant>,
) -> Result<pb::PredictResponse, SeaError> {
    let engine = state.engine()?;
    let options = request_options(&r)?;
    let deadline = match (engine.deadline(call_budget), call_deadline) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let frame_id = r.frame_id;
    let p = engine
        .predict(PredictRequest {
            image: image_input(r.image, r.raw)?,
            options,
            deadline,
        })
        .await?;
    Ok(response(frame_id, p))
}

fn heatmap_data(data: HeatmapData) -> (pb::HeatmapEncoding, Vec<u8>) {
    match data {
        HeatmapData::Png(png) => (pb::HeatmapEncoding::Png, png),
        HeatmapData::Values(v) => (pb::HeatmapEncoding::RawF32, f32_le_bytes(&v)),
    }
}

fn response(frame_id: u64, p: Prediction) -> pb::PredictResponse {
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
                heatmap: q.heatmap.map(|h| {
                    let (encoding, data) = heatmap_data(h.data);
                    pb::Heatmap {
                        width: h.width,
                        height: h.height,
                        threshold: h.threshold,
                        encoding: encoding as i32,
                        data,
                        peak: Some(pb::Point {
                            x: h.peak.0,
                            y: h.peak.1,
                        }),
                        bbox: h.bbox.map(|b| b.to_vec()).unwrap_or_default(),
                        coverage: h.coverage,
                        scale_x: h.scale.0,
                        scale_y: h.scale.1,
                    }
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

/// Response stream of `PredictStream`.
pub type FrameStream = Pin<Box<dyn Stream<Item = Result<pb::PredictResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Affordance for AffordanceService {
    async fn predict(
        &self,
        request: Request<pb::PredictRequest>,
    ) -> Result<Response<pb::PredictResponse>, Status> {
        let budget = client_budget(request.metadata());
        predict_one(&self.state, request.into_inner(), budget, None)
            .await
            .map(Response::new)
            .map_err(status_of)
    }

    type PredictStreamStream = FrameStream;

    async fn predict_stream(
        &self,
        request: Request<Streaming<pb::PredictRequest>>,
    ) -> Result<Response<FrameStream>, Status> {
        let state = self.state.clone();
        // The call's own deadline (if any) bounds every frame; each frame also gets the
        // server's default budget from when it is read.
        let call_deadline = client_budget(request.metadata())
            .and_then(|b| state.engine().ok().and_then(|e| e.deadline(Some(b))));
        let frames = request.into_inner().map(move |frame| {
            let state = state.clone();
            async move {
                let frame = frame?;
                let id = frame.frame_id;
                let result = predict_one(&state, frame, None, call_deadline).await;
                state
                    .metrics
                    .stream_frames
                    .with_label_values(&[&code_label(&result)])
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
        let m = self.state.model_info().map_err(status_of)?;
        let label = |l: &crate::model::manifest::Label| pb::Label {
            label: l.label.clone(),
            phrase: l.phrase.clone(),
        };
        let (input_width, input_height) = m.input_size();
        Ok(Response::new(pb::ModelInfo {
            name: m.name.clone(),
            version: m.version.clone(),
            description: m.description.clone(),
            actions: m.actions.iter().map(label).collect(),
            objects: m.objects.iter().map(label).collect(),
            pairs: m
                .pairs
                .iter()
                .map(|p| pb::Pair {
                    action: p.action.clone(),
                    object: p.object.clone(),
                    caption: p.caption.clone(),
                })
                .collect(),
            input_width,
            input_height,
            default_threshold: m.heatmap.beta,
            provenance_json: m.provenance.to_string(),
        }))
    }
}
