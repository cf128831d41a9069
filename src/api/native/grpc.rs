//! The native gRPC service (tonic): `sea.v1.Affordance` (Predict, PredictStream, GetModel,
//! ListModels, GetServer).
//! It turns wire messages into the same [`PredictRequest`] the HTTP API builds; errors map
//! through `api::edge::grpc::status_of`.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use futures::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::api::auth::PriorityCeiling;
use crate::api::edge::f32_le_bytes;
use crate::api::edge::grpc::{client_budget, code_label, status_of};
use crate::api::fair::StreamClient;
use crate::api::state::AppState;
use crate::engine::stream::{Arrival, Frame, Stream, Work};
use crate::engine::{
    Ask, Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, Intent, PredictOptions, Prediction,
    QueryAnswer, Ranking, deadline_for,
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
        Ok(pb::HeatmapEncoding::U8) => HeatmapFormat::U8,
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
        priority: Ask::level(Some(u64::from(r.priority)))?,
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
        Ok(pb::PixelFormat::Yuv422) => PixelFormat::Uyvy,
        Ok(pb::PixelFormat::Yuv422Yuy2) => PixelFormat::Yuyv,
        _ => {
            return Err(SeaError::BadOptions(format!(
                "raw.pixel_format {} is not a pixel format (RGB8, BGR8, RGBA8, BGRA8, MONO8, YUV422, YUV422_YUY2)",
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

/// The work of one message: its model's engine, its image and its options.
/// A message's work, its priority capped at the caller's `ceiling`.
fn work(state: &AppState, r: pb::PredictRequest, ceiling: Option<u8>) -> Result<Work, SeaError> {
    let engine = state.engine(&r.model_name, &r.model_version)?;
    let mut options = request_options(&r)?;
    options.priority = options.priority.capped(ceiling);
    Ok(Work {
        engine,
        image: image_input(r.image, r.raw)?,
        options,
    })
}

/// A message's capture time (`capture_time_us`, 0: none) and `max_age_ms` (0: none).
fn freshness_fields(r: &pb::PredictRequest) -> (Option<SystemTime>, Option<Duration>) {
    let captured = (r.capture_time_us > 0)
        .then(|| UNIX_EPOCH.checked_add(Duration::from_micros(r.capture_time_us)))
        .flatten();
    let max_age = (r.max_age_ms > 0).then(|| Duration::from_millis(u64::from(r.max_age_ms)));
    (captured, max_age)
}

/// A stream's message as the engine's frame (tagged with its id and capture time).
fn frame(state: &AppState, r: pb::PredictRequest, ceiling: Option<u8>) -> Frame<(u64, u64)> {
    let (captured, max_age) = freshness_fields(&r);
    Frame {
        tag: (r.frame_id, r.capture_time_us),
        latest_only: r.latest_only,
        max_age,
        captured,
        work: work(state, r, ceiling),
    }
}

/// The times echoed on every answer: the client's capture time and the server's receive
/// and reply times.
struct Times {
    capture_time_us: u64,
    received: SystemTime,
    replied: SystemTime,
}

fn unix_us(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

fn heatmap_data(data: HeatmapData) -> (pb::HeatmapEncoding, Vec<u8>) {
    match data {
        HeatmapData::Png(png) => (pb::HeatmapEncoding::Png, png),
        HeatmapData::Raw(v) => (pb::HeatmapEncoding::RawF32, f32_le_bytes(&v)),
        HeatmapData::U8(v) => (pb::HeatmapEncoding::U8, v),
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

fn response(frame_id: u64, p: Prediction, times: &Times) -> pb::PredictResponse {
    pb::PredictResponse {
        frame_id,
        model_name: p.model_name,
        model_version: p.model_version,
        width: p.width,
        height: p.height,
        batch_size: p.batch_size as u32,
        capture_time_us: times.capture_time_us,
        received_time_us: unix_us(times.received),
        reply_time_us: unix_us(times.replied),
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

/// A stream's answer to a frame that failed (the stream goes on).
fn error_frame(frame_id: u64, e: &SeaError, times: &Times) -> pb::PredictResponse {
    pb::PredictResponse {
        frame_id,
        error: Some(pb::Error {
            code: e.code().to_string(),
            message: e.to_string(),
        }),
        capture_time_us: times.capture_time_us,
        received_time_us: unix_us(times.received),
        reply_time_us: unix_us(times.replied),
        ..Default::default()
    }
}

/// Response stream of `PredictStream`.
pub type FrameStream =
    Pin<Box<dyn futures::Stream<Item = Result<pb::PredictResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Affordance for AffordanceService {
    async fn predict(
        &self,
        request: Request<pb::PredictRequest>,
    ) -> Result<Response<pb::PredictResponse>, Status> {
        let budget = client_budget(request.metadata());
        let arrival = Arrival::of_call();
        let ceiling = request.extensions().get::<PriorityCeiling>().map(|c| c.0);
        let r = request.into_inner();
        let (frame_id, capture_time_us) = (r.frame_id, r.capture_time_us);
        let (captured, max_age) = freshness_fields(&r);
        let work = work(&self.state, r, ceiling).map_err(status_of)?;
        let deadline = work
            .engine
            .deadline(budget, arrival.at, work.options.priority);
        let (p, reservation) = work
            .predict(deadline, arrival.freshness(captured, max_age))
            .await
            .map_err(status_of)?;
        let times = Times {
            capture_time_us,
            received: arrival.wall,
            replied: SystemTime::now(),
        };
        let mut resp = Response::new(response(frame_id, p, &times));
        resp.extensions_mut().insert(reservation);
        Ok(resp)
    }

    type PredictStreamStream = FrameStream;

    /// Translation only: messages become the engine's frames (`engine::stream` keeps the
    /// stream's rules) and its answers become messages, in order.
    async fn predict_stream(
        &self,
        request: Request<Streaming<pb::PredictRequest>>,
    ) -> Result<Response<FrameStream>, Status> {
        // The call's own deadline (if any) bounds every frame.
        let deadline = client_budget(request.metadata())
            .map(|budget| deadline_for(budget, crate::telemetry::request::arrived()));
        let stream = Stream {
            deadline,
            max_inflight: self.max_inflight,
        };
        let state = self.state.clone();
        // Its slot (fair share) lives as long as this closure: the stream's life.
        let client = request.extensions().get::<StreamClient>().cloned();
        let ceiling = request.extensions().get::<PriorityCeiling>().map(|c| c.0);
        let frames = request.into_inner().map(move |message| {
            message.map(|r| {
                let mut f = frame(&state, r, ceiling);
                if let (Some(c), Ok(_)) = (&client, &f.work)
                    && let Err(e) = state.fair.admit_frame(&c.client, c.limits)
                {
                    f.work = Err(e);
                }
                f
            })
        });
        let metrics = self.state.metrics.clone();
        let answers = stream.answers(frames).map(move |answered| {
            let a = answered?;
            metrics
                .stream_frames
                .with_label_values(&["grpc", &code_label(&a.result)])
                .inc();
            let (frame_id, capture_time_us) = a.tag;
            let times = Times {
                capture_time_us,
                received: a.received,
                replied: a.replied,
            };
            Ok(match a.result {
                Ok(p) => response(frame_id, p, &times),
                Err(e) => error_frame(frame_id, &e, &times),
            })
            // `a.reservation` is released here, with the message built.
        });
        Ok(Response::new(Box::pin(answers)))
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

    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ModelList>, Status> {
        let models = self.state.models.index(false);
        Ok(Response::new(pb::ModelList {
            default_model: self.state.models.default_name().unwrap_or_default(),
            models: models
                .into_iter()
                .map(|m| pb::ModelVersion {
                    name: m.name,
                    version: m.version,
                    state: m.state,
                    reason: m.reason,
                })
                .collect(),
        }))
    }

    async fn get_server(
        &self,
        _request: Request<pb::GetServerRequest>,
    ) -> Result<Response<pb::ServerInfo>, Status> {
        use crate::api::native::{API_VERSIONS, SERVER_NAME, SERVER_VERSION};
        Ok(Response::new(pb::ServerInfo {
            name: SERVER_NAME.into(),
            version: SERVER_VERSION.into(),
            api_versions: API_VERSIONS.iter().map(|v| v.to_string()).collect(),
        }))
    }
}
