//! The native HTTP API: `POST /v1/affordance` (raw image, multipart or JSON + base64) of
//! the default model and `POST /v1/models/{name}[/versions/{version}]/affordance` of a named
//! one; `GET /v1/model`, `GET /v1/models/{name}[/versions/{version}]`, `GET /v1/models` and
//! `GET /v1/server`.
//! Errors are [`SeaError`]'s one HTTP mapping (`api::edge::http`).

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::response::Response;
use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::model::ModelJson;
use super::types::{
    AffordanceForm, AffordanceJson, AffordanceOptions, AffordanceResponse, parse_json_body,
    parse_pairs,
};
use crate::api::auth::PriorityCeiling;
use crate::api::edge::held::with_reservation;
use crate::api::edge::http::{ErrorBody, client_budget, content_type, read_body};
use crate::api::state::{AppState, EdgeConfig};
use crate::engine::PredictRequest;
use crate::error::SeaError;
use crate::imaging::ImageInput;
use crate::repository::IndexEntry;

/// The served model: name, version, description, vocabularies, valid pairs with their
/// captions, preprocessing, patch grid, heatmap β, provenance, vision file and device.
#[utoipa::path(get, path = "/v1/model", tag = "model", responses(
    (status = 200, description = "The model", body = ModelJson),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 503, description = "Still loading", body = ErrorBody)))]
pub async fn model_info(State(state): State<Arc<AppState>>) -> Result<Json<ModelJson>, SeaError> {
    Ok(Json(ModelJson::from(state.model_info("", "")?.as_ref())))
}

/// A model named in the path, `/v1/models/{name}[/versions/{version}]/...` (no version:
/// the highest ready one).
#[derive(Debug, Default, Deserialize)]
pub struct ModelPath {
    pub name: String,
    #[serde(default)]
    pub version: String,
}

/// A named model's metadata (the fields of `GET /v1/model`).
#[utoipa::path(get, path = "/v1/models/{name}", tag = "model",
    params(("name" = String, Path, description = "Model name (a repository folder)")),
    responses(
    (status = 200, description = "The model", body = ModelJson),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 404, description = "No such model (the message names those there are)", body = ErrorBody),
    (status = 503, description = "Loading or unloading", body = ErrorBody)))]
pub async fn named_model_info(
    State(state): State<Arc<AppState>>,
    Path(m): Path<ModelPath>,
) -> Result<Json<ModelJson>, SeaError> {
    Ok(Json(ModelJson::from(
        state.model_info(&m.name, &m.version)?.as_ref(),
    )))
}

/// One version of a named model: the same fields.
#[utoipa::path(get, path = "/v1/models/{name}/versions/{version}", tag = "model",
    params(
        ("name" = String, Path, description = "Model name (a repository folder)"),
        ("version" = String, Path, description = "Version (a folder under the model's)")),
    responses(
    (status = 200, description = "The model version", body = ModelJson),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 404, description = "No such model or version (the message names those there are)", body = ErrorBody),
    (status = 503, description = "Loading or unloading", body = ErrorBody)))]
pub async fn version_model_info(
    state: State<Arc<AppState>>,
    model: Path<ModelPath>,
) -> Result<Json<ModelJson>, SeaError> {
    named_model_info(state, model).await
}

/// `GET /v1/server`: what a client checks on connect.
#[derive(Debug, Serialize, ToSchema)]
pub struct ServerJson {
    /// `sea-serve`.
    pub name: &'static str,
    /// The server's release, e.g. `0.1.0`.
    pub version: &'static str,
    /// The native API versions it speaks (`sea.v1`).
    pub api_versions: Vec<&'static str>,
}

/// The server's name, release and API versions.
#[utoipa::path(get, path = "/v1/server", tag = "model", responses(
    (status = 200, description = "The server", body = ServerJson),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody)))]
pub async fn server_info() -> Json<ServerJson> {
    Json(ServerJson {
        name: super::SERVER_NAME,
        version: super::SERVER_VERSION,
        api_versions: super::API_VERSIONS.to_vec(),
    })
}

/// `GET /v1/models`: every model version in the repository and its state.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelList {
    /// The model of `/v1/affordance`, when there is one.
    pub default: Option<String>,
    pub models: Vec<IndexEntry>,
}

/// Every model version on disk or served, with its state (`READY`, `LOADING`,
/// `UNLOADING`, `UNAVAILABLE` and why).
#[utoipa::path(get, path = "/v1/models", tag = "model", responses(
    (status = 200, description = "The repository's models", body = ModelList),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody)))]
pub async fn list_models(State(state): State<Arc<AppState>>) -> Json<ModelList> {
    Json(ModelList {
        default: state.models.default_name().ok(),
        models: state.models.index(false),
    })
}

#[utoipa::path(post, path = "/v1/affordance", tag = "affordance",
    params(
        ("top_k" = Option<u32>, Query, description = "Predictions returned (default 5, at most --max-top-k)"),
        ("threshold" = Option<f32>, Query, description = "β override in [0, 1]"),
        ("heatmap" = Option<super::types::HeatmapEncoding>, Query, description = "png (default), raw (float32 LE, base64; raw_f32 is a synonym), u8 (the PNG's 8-bit pixels, not deflated, base64) or none"),
        ("heatmaps" = Option<super::types::HeatmapsParam>, Query, description = "top1 (default) or all"),
        ("heatmap_size" = Option<String>, Query, description = "image (default), model, grid, WxH or max_side=N"),
        ("pixel_format" = Option<String>, Query, description = "Raw frame (application/octet-stream body): rgb8, bgr8, rgba8, bgra8, mono8, yuv422 (UYVY) or yuv422_yuy2 (YUV: BT.601 limited range, even width)"),
        ("width" = Option<u32>, Query, description = "Raw frame width"),
        ("height" = Option<u32>, Query, description = "Raw frame height"),
        ("row_stride" = Option<u32>, Query, description = "Raw frame bytes per row (default: packed)"),
        ("deadline_ms" = Option<u64>, Query, description = "Give up after this many milliseconds (504)"),
        ("priority" = Option<u32>, Query, description = "Priority level, 1 (highest) to --priority-levels; a key's ceiling lowers it"),
        ("x-sea-deadline-ms" = Option<u64>, Header, description = "The time budget in milliseconds; wins over deadline_ms"),
    ),
    request_body(description = "The image: encoded bytes (or a raw frame with pixel_format, width, height), multipart field `image`, or JSON with base64", content(
        (Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"), (Vec<u8> = "application/octet-stream"),
        (AffordanceForm = "multipart/form-data"), (AffordanceJson = "application/json"))),
    responses(
        (status = 200, description = "Ranked intentions with heatmaps", body = AffordanceResponse),
        (status = 400, description = "Not a decodable image or a malformed body", body = ErrorBody),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
        (status = 408, description = "The body did not arrive within the read timeout", body = ErrorBody),
        (status = 413, description = "Body or image too large", body = ErrorBody),
        (status = 415, description = "Unsupported content type", body = ErrorBody),
        (status = 422, description = "Options out of range, of the wrong type, or unknown", body = ErrorBody),
        (status = 503, description = "Overloaded (Retry-After) or not ready", body = ErrorBody),
        (status = 504, description = "Deadline exceeded", body = ErrorBody)))]
pub async fn affordance(
    State(state): State<Arc<AppState>>,
    req: Request,
) -> Result<Response, SeaError> {
    predict(&state, &ModelPath::default(), req).await
}

/// `POST /v1/affordance` for a named model (and version): the same parameters, bodies and
/// answers.
#[utoipa::path(post, path = "/v1/models/{name}/affordance", tag = "affordance",
    params(("name" = String, Path, description = "Model name (its highest ready version)")),
    request_body(description = "As for /v1/affordance", content(
        (Vec<u8> = "image/jpeg"), (AffordanceJson = "application/json"))),
    responses(
        (status = 200, description = "Ranked intentions with heatmaps", body = AffordanceResponse),
        (status = 400, description = "Not a decodable image or a malformed body", body = ErrorBody),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
        (status = 404, description = "No such model or version", body = ErrorBody),
        (status = 413, description = "Body or image too large", body = ErrorBody),
        (status = 415, description = "Unsupported content type", body = ErrorBody),
        (status = 422, description = "Options out of range, of the wrong type, or unknown", body = ErrorBody),
        (status = 503, description = "Overloaded, loading or unloading", body = ErrorBody),
        (status = 504, description = "Deadline exceeded", body = ErrorBody)))]
pub async fn model_affordance(
    State(state): State<Arc<AppState>>,
    Path(model): Path<ModelPath>,
    req: Request,
) -> Result<Response, SeaError> {
    predict(&state, &model, req).await
}

/// `POST /v1/affordance` for one version of a named model.
#[utoipa::path(post, path = "/v1/models/{name}/versions/{version}/affordance", tag = "affordance",
    params(
        ("name" = String, Path, description = "Model name"),
        ("version" = String, Path, description = "Version")),
    request_body(description = "As for /v1/affordance", content(
        (Vec<u8> = "image/jpeg"), (AffordanceJson = "application/json"))),
    responses(
        (status = 200, description = "Ranked intentions with heatmaps", body = AffordanceResponse),
        (status = 400, description = "Not a decodable image or a malformed body", body = ErrorBody),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
        (status = 404, description = "No such model or version", body = ErrorBody),
        (status = 413, description = "Body or image too large", body = ErrorBody),
        (status = 415, description = "Unsupported content type", body = ErrorBody),
        (status = 422, description = "Options out of range, of the wrong type, or unknown", body = ErrorBody),
        (status = 503, description = "Overloaded, loading or unloading", body = ErrorBody),
        (status = 504, description = "Deadline exceeded", body = ErrorBody)))]
pub async fn version_affordance(
    state: State<Arc<AppState>>,
    model: Path<ModelPath>,
    req: Request,
) -> Result<Response, SeaError> {
    model_affordance(state, model, req).await
}

async fn predict(state: &AppState, model: &ModelPath, req: Request) -> Result<Response, SeaError> {
    let engine = state.engine(&model.name, &model.version)?;
    let ceiling = req.extensions().get::<PriorityCeiling>().map(|c| c.0);
    let (image, options) = parse_request(&state.edge, req).await?;
    let mut engine_options = options.to_engine()?;
    engine_options.priority = engine_options.priority.capped(ceiling);
    let deadline = engine.deadline(
        options.deadline_ms.map(Duration::from_millis),
        crate::telemetry::request::arrived(),
        engine_options.priority,
    );
    let (prediction, reservation) = engine
        .predict(PredictRequest {
            image,
            options: engine_options,
            deadline,
            freshness: Default::default(),
        })
        .await?;
    let answer = Json(AffordanceResponse::from(prediction));
    Ok(with_reservation(reservation, answer))
}

/// Image bytes and options from any of the three body forms plus the query string and the
/// deadline header, which wins over a `deadline_ms` option (public for the fuzz target).
pub async fn parse_request(
    edge: &EdgeConfig,
    req: Request,
) -> Result<(ImageInput, AffordanceOptions), SeaError> {
    let budget = client_budget(req.headers())?;
    let (image, mut opts) = parse_body(edge, req).await?;
    if let Some(budget) = budget {
        opts.deadline_ms = Some(budget.as_millis() as u64);
    }
    Ok((image, opts))
}

/// Image bytes and options from any of the three body forms plus the query string.
async fn parse_body(
    edge: &EdgeConfig,
    req: Request,
) -> Result<(ImageInput, AffordanceOptions), SeaError> {
    let query: Vec<(String, String)> = req
        .uri()
        .query()
        .map(|q| form_urlencoded::parse(q.as_bytes()).into_owned().collect())
        .unwrap_or_default();
    let opts = parse_pairs(query.iter().map(|(k, v)| (k.as_str(), v.as_str())))?;
    let ctype = content_type(req.headers());
    let (parts, body) = req.into_parts();
    let bytes = read_body(edge, body).await?;
    if ctype == "application/octet-stream" && opts.describes_raw_frame() {
        let raw = opts.raw_frame(bytes)?;
        return Ok((ImageInput::Raw(raw), opts));
    }
    if opts.describes_raw_frame() {
        return Err(SeaError::BadRequest(
            "raw frames (pixel_format, width, height) are sent as application/octet-stream".into(),
        ));
    }
    if ctype.starts_with("image/") || ctype == "application/octet-stream" {
        Ok((bytes.into(), opts))
    } else if ctype == "application/json" {
        let body = parse_json_body(&bytes)?;
        let s = body.image.as_str();
        let s = s.split_once("base64,").map(|(_, d)| d).unwrap_or(s);
        let image = B64
            .decode(s.trim())
            .map_err(|e| SeaError::BadRequest(format!("\"image\" is not valid base64: {e}")))?;
        Ok((image.into(), opts.merge(body.options)))
    } else if ctype == "multipart/form-data" {
        let req = Request::from_parts(parts, Body::from(bytes));
        let form = multipart_body(req).await?;
        Ok((form.image.into(), opts.merge(form.options)))
    } else {
        Err(SeaError::UnsupportedMediaType(format!(
            "content type {ctype:?} is not accepted: send image/*, multipart/form-data with an `image` field, or application/json"
        )))
    }
}

async fn multipart_body(req: Request) -> Result<AffordanceForm, SeaError> {
    let bad = |e: axum::extract::multipart::MultipartError| {
        SeaError::BadRequest(format!("invalid multipart body: {e}"))
    };
    let mut mp = Multipart::from_request(req, &())
        .await
        .map_err(|e| SeaError::BadRequest(format!("invalid multipart body: {e}")))?;
    let mut image = None;
    let mut fields = Vec::new();
    while let Some(field) = mp.next_field().await.map_err(bad)? {
        let name = field.name().unwrap_or_default().to_string();
        let data = field
            .bytes()
            .await
            .map_err(|e| SeaError::BadRequest(format!("invalid multipart field {name:?}: {e}")))?;
        if name == "image" {
            image = Some(data);
        } else {
            fields.push((name, String::from_utf8_lossy(&data).into_owned()));
        }
    }
    let options = parse_pairs(fields.iter().map(|(k, v)| (k.as_str(), v.as_str())))?;
    let image =
        image.ok_or_else(|| SeaError::BadRequest("multipart body has no `image` field".into()))?;
    Ok(AffordanceForm { image, options })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(header: Option<&str>, query: &str) -> Request {
        let mut r = Request::builder()
            .method("POST")
            .uri(format!("/v1/affordance?{query}"))
            .header("content-type", "image/jpeg");
        if let Some(h) = header {
            r = r.header("x-sea-deadline-ms", h);
        }
        r.body(Body::from(vec![0u8; 4])).unwrap()
    }

    #[tokio::test]
    async fn the_deadline_header_wins_over_the_option_and_must_be_milliseconds() {
        let edge = EdgeConfig {
            max_body_bytes: 1 << 10,
            body_read_timeout: Duration::from_secs(5),
            ..EdgeConfig::default()
        };
        let deadline = |header: Option<&'static str>, query: &'static str| {
            let edge = edge.clone();
            async move {
                parse_request(&edge, request(header, query))
                    .await
                    .map(|(_, o)| o.deadline_ms)
            }
        };
        assert_eq!(deadline(None, "deadline_ms=300").await.unwrap(), Some(300));
        assert_eq!(
            deadline(Some("100"), "deadline_ms=300").await.unwrap(),
            Some(100)
        );
        assert_eq!(deadline(Some("100"), "").await.unwrap(), Some(100));
        let e = deadline(Some("soon"), "").await.unwrap_err();
        assert!(matches!(e, SeaError::BadOptions(_)), "{e:?}");
        assert!(e.to_string().contains("x-sea-deadline-ms"), "{e}");
    }
}
