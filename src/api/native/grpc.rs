//! The native gRPC service (tonic): `sea.v1.Affordance` (Predict, PredictStream, GetModel).
//! It turns wire messages into the same [`PredictRequest`] the HTTP API builds; errors map
//! through `api::edge::grpc::status_of`.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::api::edge::f32_le_bytes;
use crate::api::edge::grpc::{client_budget, code_label, status_of};
use crate::api::state::AppState;
use crate::engine::budget::Reservation;
use crate::engine::{
    Freshness, Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, Intent, PredictOptions,
    PredictRequest, Prediction, QueryAnswer, Ranking,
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
        Ok(pb::HeatmapEncoding::RawF32) => HeatmapFormat::Raw,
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
        intent: r
            .intent
            .as_ref()
            .map(intent)
            .transpose()?
            .unwrap_or_default(),
    })
}

/// The engine's view of an `Intent` (empty strings: not given).
fn intent(i: &pb::Intent) -> Result<Intent, SeaError> {
    let given = |s: &str| (!s.is_empty()).then(|| s.to_string());
    Ok(Intent {
        action: given(&i.action),
        object: given(&i.object),
        text: given(&i.text),
        ranking: match pb::Ranking::try_from(i.ranking) {
            Ok(pb::Ranking::Joint) => Ranking::Joint,
            Ok(pb::Ranking::Heads) => Ranking::Heads,
            Err(_) => {
                return Err(SeaError::BadOptions(format!(
                    "intent.ranking {} is not defined",
                    i.ranking
                )));
            }
        },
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

/// How one message arrived: the call's budget and deadline (a stream's own deadline bounds
/// each of its frames), when it was read, and its place in its stream.
struct Arrival {
    call_budget: Option<Duration>,
    call_deadline: Option<Instant>,
    received: (SystemTime, Instant),
    /// The stream's latest frame number and this frame's.
    stream_seq: Option<(Arc<AtomicU64>, u64)>,
}

impl Arrival {
    /// A unary call's message: it arrived with its call.
    fn unary(call_budget: Option<Duration>) -> Self {
        Arrival {
            call_budget,
            call_deadline: None,
            received: (SystemTime::now(), crate::telemetry::request::arrived()),
            stream_seq: None,
        }
    }

    /// The frame's freshness: stale `max_age_ms` after its capture time (or its arrival).
    fn freshness(&self, r: &pb::PredictRequest) -> Freshness {
        let (wall, at) = self.received;
        let stale_after = (r.max_age_ms > 0).then(|| {
            let max_age = Duration::from_millis(u64::from(r.max_age_ms));
            let captured = UNIX_EPOCH + Duration::from_micros(r.capture_time_us);
            let age = match r.capture_time_us {
                0 => Duration::ZERO,
                _ => wall.duration_since(captured).unwrap_or(Duration::ZERO),
            };
            let limit = if age <= max_age {
                at + (max_age - age)
            } else {
                at.checked_sub(age - max_age).unwrap_or(at)
            };
            (limit, max_age)
        });
        Freshness {
            stale_after,
            superseded: self.stream_seq.clone(),
        }
    }
}

fn unix_us(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Answers one message, with the memory its answer holds; the deadline is the engine's rule
/// over the call's budget, no later than the call's own deadline.
async fn predict_one(
    state: &AppState,
    r: pb::PredictRequest,
    arrival: &Arrival,
) -> Result<(pb::PredictResponse, Reservation), SeaError> {
    let engine = state.engine(&r.model_name, &r.model_version)?;
    let options = request_options(&r)?;
    let deadline = match (
        engine.deadline(arrival.call_budget, arrival.received.1),
        arrival.call_deadline,
    ) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let freshness = arrival.freshness(&r);
    let frame_id = r.frame_id;
    let mut p = engine
        .predict(PredictRequest {
            image: image_input(r.image, r.raw)?,
            options,
            deadline,
            freshness,
        })
        .await?;
    let reservation = std::mem::take(&mut p.reservation);
    Ok((response(frame_id, p), reservation))
}

/// The frame's times on an answer (or an error frame).
fn stamp(
    mut resp: pb::PredictResponse,
    capture_time_us: u64,
    arrival: &Arrival,
) -> pb::PredictResponse {
    resp.capture_time_us = capture_time_us;
    resp.received_time_us = unix_us(arrival.received.0);
    resp.reply_time_us = unix_us(SystemTime::now());
    resp
}

fn heatmap_data(data: HeatmapData) -> (pb::HeatmapEncoding, Vec<u8>) {
    match data {
        HeatmapData::Png(png) => (pb::HeatmapEncoding::Png, png),
        HeatmapData::Raw(v) => (pb::HeatmapEncoding::RawF32, f32_le_bytes(&v)),
    }
}

fn heatmap(h: Heatmap) -> pb::Heatmap {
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
}

fn query(q: QueryAnswer) -> pb::Query {
    pb::Query {
        text: q.text,
        heatmap: q.heatmap.map(heatmap),
        nearest: q
            .nearest
            .into_iter()
            .map(|n| pb::NearestCaption {
                action: n.action,
                object: n.object,
                caption: n.caption,
                similarity: n.similarity,
            })
            .collect(),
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
        // Set by `stamp`.
        capture_time_us: 0,
        received_time_us: 0,
        reply_time_us: 0,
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
                known_pair: q.known_pair,
                heatmap: q.heatmap.map(heatmap),
            })
            .collect(),
        query: p.query.map(query),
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
        let arrival = Arrival::unary(client_budget(request.metadata()));
        let r = request.into_inner();
        let capture = r.capture_time_us;
        predict_one(&self.state, r, &arrival)
            .await
            .map(|(resp, reservation)| {
                let mut resp = Response::new(stamp(resp, capture, &arrival));
                resp.extensions_mut().insert(reservation);
                resp
            })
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
        let call_deadline = client_budget(request.metadata()).map(|budget| {
            crate::engine::deadline_for(budget, crate::telemetry::request::arrived())
        });
        // Frames are numbered as they are read; a `latest_only` frame raises the stream's
        // latest number, which supersedes its frames still queued.
        let latest = Arc::new(AtomicU64::new(0));
        let mut seq = 0u64;
        let frames = request.into_inner().map(move |frame| {
            seq += 1;
            let arrival = Arrival {
                call_budget: None,
                call_deadline,
                received: (SystemTime::now(), Instant::now()),
                stream_seq: Some((latest.clone(), seq)),
            };
            if let Ok(f) = &frame
                && f.latest_only
            {
                latest.fetch_max(seq, Ordering::SeqCst);
            }
            let state = state.clone();
            async move {
                let frame = frame?;
                let (id, capture) = (frame.frame_id, frame.capture_time_us);
                // A frame's memory is released once its answer message is built: one body
                // carries the whole stream, so it cannot hold a reservation per message.
                let result = predict_one(&state, frame, &arrival).await.map(|(r, _)| r);
                state
                    .metrics
                    .stream_frames
                    .with_label_values(&[&code_label(&result)])
                    .inc();
                let resp = result.unwrap_or_else(|e| error_frame(id, &e));
                Ok(stamp(resp, capture, &arrival))
            }
        });
        // `buffered` keeps order and stops pulling frames while `max_inflight` are computing.
        Ok(Response::new(Box::pin(frames.buffered(self.max_inflight))))
    }

    async fn get_model(
        &self,
        request: Request<pb::GetModelRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let r = request.into_inner();
        let m = self
            .state
            .model_info(&r.model_name, &r.model_version)
            .map_err(status_of)?;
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
            text_queries: m.text_queries,
            device: m.device.clone(),
        }))
    }
}
