//! The HTTP edge (axum): `POST /v1/affordance`, `GET /v1/model`, `/healthz`, `/readyz`,
//! `/metrics`. Error responses are `{"error": {"code", "message"}}` with the status from
//! [`status_of`], the single HTTP mapping of [`SeaError`].

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use bytes::Bytes;
use serde::Serialize;
use serde_json::json;
use tower_http::cors::{AllowOrigin, Any, CorsLayer};
use utoipa::ToSchema;

use super::options::ParsedOptions;
use super::state::{AppState, EdgeConfig};
use crate::engine::{HeatmapEncoding, PredictRequest, Prediction, Timing};
use crate::error::SeaError;

/// Header carrying a per-request deadline in milliseconds.
pub const DEADLINE_HEADER: &str = "x-sea-deadline-ms";

/// The HTTP status of each error.
pub fn status_of(e: &SeaError) -> StatusCode {
    match e {
        SeaError::BadImage(_) | SeaError::BadRequest(_) => StatusCode::BAD_REQUEST,
        SeaError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
        SeaError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        SeaError::BadOptions(_) => StatusCode::UNPROCESSABLE_ENTITY,
        SeaError::Overloaded { .. } | SeaError::NotReady(_) => StatusCode::SERVICE_UNAVAILABLE,
        SeaError::DeadlineExceeded { .. } => StatusCode::GATEWAY_TIMEOUT,
        SeaError::ReadTimeout(_) => StatusCode::REQUEST_TIMEOUT,
        SeaError::NotFound(_) => StatusCode::NOT_FOUND,
        SeaError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
        SeaError::Bundle(_) => StatusCode::UNPROCESSABLE_ENTITY,
        SeaError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl IntoResponse for SeaError {
    fn into_response(self) -> Response {
        let status = status_of(&self);
        let body = Json(ErrorBody {
            error: ErrorDetail {
                code: self.code().into(),
                message: self.to_string(),
            },
        });
        let mut resp = (status, body).into_response();
        let retry = match &self {
            SeaError::Overloaded { retry_after_s } => Some(*retry_after_s),
            SeaError::NotReady(_) => Some(1),
            _ => None,
        };
        if let Some(s) = retry {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        resp
    }
}

/// The body of every native error answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

/// What went wrong.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable machine code: `undecodable_image`, `bad_request`, `too_large`,
    /// `unsupported_media_type`, `invalid_options`, `overloaded`, `not_ready`,
    /// `deadline_exceeded`, `request_timeout`, `unauthorized`, `not_found`, `bad_bundle`,
    /// `internal`.
    pub code: String,
    /// For the person reading it.
    pub message: String,
}

/// A probe's answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProbeStatus {
    /// `alive`, `ready` or `not_ready`.
    pub status: String,
}

/// Which routes a listener serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// Everything (no separate admin address).
    All,
    /// The API without `/admin/*`.
    Public,
    /// `/admin/*` with the probes and metrics.
    Admin,
}

/// The router over shared state: predict, model and admin routes behind the optional API
/// key; /healthz, /readyz (and /metrics unless protected) open for probes; optional CORS.
pub fn router(state: Arc<AppState>, surface: Surface) -> Router {
    let mut protected = Router::new();
    if surface != Surface::Admin {
        protected = protected
            .route("/v1/affordance", post(affordance))
            .route("/v1/model", get(model_info))
            .merge(super::oip::rest::protected_routes());
    }
    if surface != Surface::Public {
        protected = protected.route("/admin/reload", post(reload));
    }
    let mut open = Router::new()
        .route("/healthz", get(healthz))
        .route(
            "/openapi.json",
            get(|| async { Json(super::openapi::document()) }),
        )
        .route("/readyz", get(readyz));
    if surface != Surface::Admin {
        open = open.merge(super::oip::rest::open_routes());
    }
    if state.edge.protect_metrics {
        protected = protected.route("/metrics", get(metrics));
    } else {
        open = open.route("/metrics", get(metrics));
    }
    let protected =
        protected.route_layer(middleware::from_fn_with_state(state.clone(), require_key));
    let app = protected
        .merge(open)
        .layer(middleware::map_response_with_state(
            state.clone(),
            close_when_draining,
        ))
        .with_state(state.clone());
    match cors(&state.edge.cors_origins) {
        Some(layer) => app.layer(layer),
        None => app,
    }
}

/// While draining, every answer asks the client to close its connection, so nothing new
/// is sent on a connection that is about to go.
async fn close_when_draining(State(state): State<Arc<AppState>>, mut resp: Response) -> Response {
    if state.is_draining() {
        resp.headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    resp
}

async fn require_key(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match state.edge.api_key.check(auth) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

fn cors(origins: &[String]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    let layer = CorsLayer::new()
        .allow_methods([Method::GET, Method::POST])
        .allow_headers([
            header::CONTENT_TYPE,
            header::AUTHORIZATION,
            HeaderName::from_static(DEADLINE_HEADER),
        ]);
    Some(if origins.iter().any(|o| o == "*") {
        layer.allow_origin(Any)
    } else {
        layer.allow_origin(AllowOrigin::list(
            origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()),
        ))
    })
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "probes",
    responses((status = 200, description = "Alive", body = ProbeStatus)))]
async fn healthz() -> Json<ProbeStatus> {
    Json(ProbeStatus {
        status: "alive".into(),
    })
}

/// Readiness: 200 only when the model is loaded and warm and the server is not draining.
#[utoipa::path(get, path = "/readyz", tag = "probes", responses(
    (status = 200, description = "Ready", body = ProbeStatus),
    (status = 503, description = "Loading or draining", body = ProbeStatus)))]
async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let (code, status) = if state.is_ready() {
        (StatusCode::OK, "ready")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not_ready")
    };
    let body = ProbeStatus {
        status: status.into(),
    };
    (code, Json(body)).into_response()
}

/// Prometheus text exposition of every `sea_*` metric.
#[utoipa::path(get, path = "/metrics", tag = "probes", responses(
    (status = 200, description = "Prometheus text format 0.0.4", body = String, content_type = "text/plain"),
    (status = 401, description = "Missing or wrong API key (with --protect-metrics)", body = ErrorBody)))]
async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics.render(),
    )
        .into_response()
}

/// The served model: name, version, vocabularies, valid pairs with their captions,
/// preprocessing, patch grid, heatmap β and provenance.
#[utoipa::path(get, path = "/v1/model", tag = "model", responses(
    (status = 200, description = "The model", body = Object),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 503, description = "Still loading", body = ErrorBody)))]
async fn model_info(
    State(state): State<Arc<AppState>>,
) -> Result<Json<serde_json::Value>, SeaError> {
    let engine = state
        .current_engine()
        .ok_or_else(|| SeaError::NotReady("model is still loading".into()))?;
    let m = &engine.spec.manifest;
    let pairs: Vec<_> = engine
        .spec
        .pairs
        .iter()
        .map(|p| json!({"action": m.actions[p.action].label, "object": m.objects[p.object].label, "caption": p.caption}))
        .collect();
    Ok(Json(json!({
        "name": m.name, "version": m.version, "description": m.description,
        "actions": m.actions, "objects": m.objects, "pairs": pairs,
        "preprocess": m.preprocess, "grid": m.grid, "heatmap": m.heatmap,
        "provenance": m.provenance,
    })))
}

/// `POST /admin/reload` with an optional JSON body `{"model": "<bundle dir>"}`: loads,
/// validates and warms the bundle, then swaps it in; a broken bundle is refused (422) and
/// the serving model stays.
#[utoipa::path(post, path = "/admin/reload", tag = "admin",
    request_body(content = ReloadRequest, description = "Optional; empty body reloads the current bundle", content_type = "application/json"),
    responses(
        (status = 200, description = "Swapped in: the new and the previous model", body = Object),
        (status = 400, description = "Malformed body", body = ErrorBody),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
        (status = 422, description = "Broken bundle; the old model keeps serving", body = ErrorBody),
        (status = 503, description = "No model loaded yet", body = ErrorBody)))]
async fn reload(
    State(state): State<Arc<AppState>>,
    body: Body,
) -> Result<Json<serde_json::Value>, SeaError> {
    let body = read_body(&state.edge, body).await?;
    let dir = if body.is_empty() {
        None
    } else {
        let v: serde_json::Value = serde_json::from_slice(&body)
            .map_err(|e| SeaError::BadRequest(format!("invalid JSON body: {e}")))?;
        v.get("model")
            .and_then(|m| m.as_str())
            .map(std::path::PathBuf::from)
    };
    let previous = state
        .current_engine()
        .map(|e| json!({"name": e.spec.manifest.name, "version": e.spec.manifest.version}));
    let engine = state
        .reload(dir)
        .await
        .inspect_err(|e| tracing::error!(error = %e, "reload refused"))?;
    let m = &engine.spec.manifest;
    tracing::info!(model = %m.name, version = %m.version, "reloaded");
    Ok(Json(
        json!({"model": {"name": m.name, "version": m.version, "dir": engine.spec.dir}, "previous": previous}),
    ))
}

const ROUTE: &str = "/v1/affordance";

#[utoipa::path(post, path = "/v1/affordance", tag = "affordance",
    params(
        ("top_k" = Option<u32>, Query, description = "Predictions returned (default 5, at most --max-top-k)"),
        ("threshold" = Option<f32>, Query, description = "β override in [0, 1]"),
        ("heatmap" = Option<HeatmapEncoding>, Query, description = "png (default), raw (float32 LE, base64) or none"),
        ("heatmaps" = Option<String>, Query, description = "top1 (default) or all"),
        ("deadline_ms" = Option<u64>, Query, description = "Give up after this many milliseconds (504)"),
        ("x-sea-deadline-ms" = Option<u64>, Header, description = "Same as deadline_ms"),
    ),
    request_body(description = "The image: raw bytes, multipart field `image`, or JSON with base64", content(
        (Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"), (Vec<u8> = "application/octet-stream"),
        (AffordanceForm = "multipart/form-data"), (AffordanceJson = "application/json"))),
    responses(
        (status = 200, description = "Ranked intentions with heatmaps", body = AffordanceResponse),
        (status = 400, description = "Not a decodable image or a malformed body", body = ErrorBody),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
        (status = 408, description = "The body did not arrive within the read timeout", body = ErrorBody),
        (status = 413, description = "Body or image too large", body = ErrorBody),
        (status = 415, description = "Unsupported content type", body = ErrorBody),
        (status = 422, description = "Options out of range or unknown", body = ErrorBody),
        (status = 503, description = "Overloaded (Retry-After) or not ready", body = ErrorBody),
        (status = 504, description = "Deadline exceeded", body = ErrorBody)))]
async fn affordance(State(state): State<Arc<AppState>>, req: Request) -> Response {
    let started = Instant::now();
    let resp = match predict(&state, req).await {
        Ok(p) => Json(AffordanceResponse::from(p)).into_response(),
        Err(e) => e.into_response(),
    };
    state
        .metrics
        .record_request(ROUTE, resp.status().as_str(), started);
    resp
}

async fn predict(state: &AppState, req: Request) -> Result<Prediction, SeaError> {
    let engine = state.engine()?;
    let (image, parsed) = parse_request(&state.edge, req).await?;
    let deadline_ms = parsed
        .deadline_ms
        .map(Duration::from_millis)
        .or(state.edge.default_deadline);
    let deadline = deadline_ms.map(|d| Instant::now() + d);
    engine
        .predict(PredictRequest {
            image,
            options: parsed.options,
            deadline,
        })
        .await
}

/// The whole body, within the size limit and the body-read timeout.
pub async fn read_body(edge: &EdgeConfig, body: Body) -> Result<Bytes, SeaError> {
    let limit = edge.max_body_bytes;
    let read = axum::body::to_bytes(body, limit);
    match tokio::time::timeout(edge.body_read_timeout, read).await {
        Ok(Ok(bytes)) => Ok(bytes),
        Ok(Err(e)) => {
            let over = std::error::Error::source(&e)
                .is_some_and(|s| s.is::<http_body_util::LengthLimitError>());
            Err(if over {
                SeaError::TooLarge(format!("request body exceeds {limit} bytes"))
            } else {
                SeaError::BadRequest(format!("cannot read the request body: {e}"))
            })
        }
        Err(_) => Err(SeaError::ReadTimeout(format!(
            "the request body did not arrive within {} s",
            edge.body_read_timeout.as_secs_f64()
        ))),
    }
}

/// Image bytes and options from any of the three body forms (query string, headers and
/// body; public for the fuzz target).
pub async fn parse_request(
    edge: &EdgeConfig,
    req: Request,
) -> Result<(Bytes, ParsedOptions), SeaError> {
    let mut opts = ParsedOptions::default();
    if let Some(q) = req.uri().query() {
        for (k, v) in form_urlencoded::parse(q.as_bytes()) {
            opts.set(&k, &v)?;
        }
    }
    if let Some(v) = req.headers().get(DEADLINE_HEADER) {
        let v = v.to_str().unwrap_or_default();
        opts.set("deadline_ms", v)?;
    }
    let ctype = content_type(req.headers());
    let (parts, body) = req.into_parts();
    let bytes = read_body(edge, body).await?;
    let image = if ctype.starts_with("image/") || ctype == "application/octet-stream" {
        bytes
    } else if ctype == "application/json" {
        json_body(&bytes, &mut opts)?
    } else if ctype == "multipart/form-data" {
        let req = Request::from_parts(parts, Body::from(bytes));
        multipart_body(req, &mut opts).await?
    } else {
        return Err(SeaError::UnsupportedMediaType(format!(
            "content type {ctype:?} is not accepted: send image/*, multipart/form-data with an `image` field, or application/json"
        )));
    };
    Ok((image, opts))
}

fn content_type(h: &HeaderMap) -> String {
    h.get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| {
            v.split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase()
        })
        .unwrap_or_default()
}

fn json_body(bytes: &[u8], opts: &mut ParsedOptions) -> Result<Bytes, SeaError> {
    let value: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| SeaError::BadRequest(format!("invalid JSON body: {e}")))?;
    let serde_json::Value::Object(map) = value else {
        return Err(SeaError::BadRequest(
            "JSON body must be an object with an \"image\" member".into(),
        ));
    };
    let mut image = None;
    for (k, v) in &map {
        if k == "image" {
            let s = v
                .as_str()
                .ok_or_else(|| SeaError::BadRequest("\"image\" must be a base64 string".into()))?;
            let s = s.split_once("base64,").map(|(_, d)| d).unwrap_or(s);
            image = Some(B64.decode(s.trim()).map_err(|e| {
                SeaError::BadRequest(format!("\"image\" is not valid base64: {e}"))
            })?);
        } else {
            opts.set_json(k, v)?;
        }
    }
    image
        .map(Bytes::from)
        .ok_or_else(|| SeaError::BadRequest("JSON body has no \"image\" member".into()))
}

async fn multipart_body(req: Request, opts: &mut ParsedOptions) -> Result<Bytes, SeaError> {
    let mut mp = Multipart::from_request(req, &())
        .await
        .map_err(|e| SeaError::BadRequest(format!("invalid multipart body: {e}")))?;
    let mut image = None;
    while let Some(field) = mp
        .next_field()
        .await
        .map_err(|e| SeaError::BadRequest(format!("invalid multipart body: {e}")))?
    {
        let name = field.name().unwrap_or_default().to_string();
        let data = field
            .bytes()
            .await
            .map_err(|e| SeaError::BadRequest(format!("invalid multipart field {name:?}: {e}")))?;
        if name == "image" {
            image = Some(data);
        } else {
            opts.set(&name, std::str::from_utf8(&data).unwrap_or_default().trim())?;
        }
    }
    image.ok_or_else(|| SeaError::BadRequest("multipart body has no `image` field".into()))
}

/// The options of `POST /v1/affordance`, in any body form (and the query string).
#[derive(serde::Deserialize, ToSchema)]
#[allow(dead_code)]
pub struct AffordanceOptions {
    pub top_k: Option<u32>,
    pub threshold: Option<f32>,
    pub heatmap: Option<HeatmapEncoding>,
    /// `top1` or `all`.
    pub heatmaps: Option<String>,
    pub deadline_ms: Option<u64>,
}

/// The JSON body form of `POST /v1/affordance` (documentation of what `json_body` reads;
/// options may also be given as strings).
#[derive(serde::Deserialize, ToSchema)]
#[allow(dead_code)]
pub struct AffordanceJson {
    /// The encoded image, base64.
    pub image: String,
    #[serde(flatten)]
    pub options: AffordanceOptions,
}

/// The multipart form of `POST /v1/affordance`: an `image` file part, options as fields.
#[derive(serde::Deserialize, ToSchema)]
#[allow(dead_code)]
pub struct AffordanceForm {
    #[schema(format = Binary, value_type = String)]
    pub image: Vec<u8>,
    #[serde(flatten)]
    pub options: AffordanceOptions,
}

/// The JSON body of `POST /admin/reload`.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ReloadRequest {
    /// Bundle directory to load (default: the current one, re-read from disk).
    pub model: Option<String>,
}

/// JSON body of a successful `POST /v1/affordance`.
#[derive(Debug, Serialize, ToSchema)]
pub struct AffordanceResponse {
    pub model: ModelRef,
    pub image: Size,
    pub predictions: Vec<PredictionJson>,
    pub batch_size: usize,
    pub timing_ms: Timing,
}

/// Model name and version.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelRef {
    pub name: String,
    pub version: String,
}

/// Image size after EXIF orientation.
#[derive(Debug, Serialize, ToSchema)]
pub struct Size {
    pub width: u32,
    pub height: u32,
}

/// One ranked intention.
#[derive(Debug, Serialize, ToSchema)]
pub struct PredictionJson {
    pub rank: usize,
    pub action: String,
    pub object: String,
    pub caption: String,
    pub score: f64,
    pub action_score: f64,
    pub object_score: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heatmap: Option<HeatmapJson>,
}

/// A heatmap, its data base64-encoded.
#[derive(Debug, Serialize, ToSchema)]
pub struct HeatmapJson {
    pub width: u32,
    pub height: u32,
    pub threshold: f32,
    pub encoding: HeatmapEncoding,
    pub data: String,
    pub peak: Point,
    pub bbox: Option<[u32; 4]>,
    pub coverage: f32,
}

/// A pixel position.
#[derive(Debug, Serialize, ToSchema)]
pub struct Point {
    pub x: u32,
    pub y: u32,
}

impl From<Prediction> for AffordanceResponse {
    fn from(p: Prediction) -> Self {
        AffordanceResponse {
            model: ModelRef {
                name: p.model_name,
                version: p.model_version,
            },
            image: Size {
                width: p.width,
                height: p.height,
            },
            batch_size: p.batch_size,
            timing_ms: p.timing,
            predictions: p
                .predictions
                .into_iter()
                .map(|q| PredictionJson {
                    rank: q.rank,
                    action: q.action,
                    object: q.object,
                    caption: q.caption,
                    score: q.score,
                    action_score: q.action_score,
                    object_score: q.object_score,
                    heatmap: q.heatmap.map(|h| HeatmapJson {
                        width: h.width,
                        height: h.height,
                        threshold: h.threshold,
                        encoding: h.encoding,
                        data: B64.encode(&h.data),
                        peak: Point {
                            x: h.peak.0,
                            y: h.peak.1,
                        },
                        bbox: h.bbox,
                        coverage: h.coverage,
                    }),
                })
                .collect(),
        }
    }
}
