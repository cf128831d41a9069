//! OIP v2 over HTTP: `/v2`, health, model metadata and readiness, and `infer` with the JSON
//! tensor format and Triton's binary-data extension (`Inference-Header-Content-Length`,
//! `binary_data_size`, `binary_data` outputs). Errors are the protocol's `{"error": msg}`,
//! with the status of the one HTTP mapping (`api::edge::http::status_of`).

use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use bytes::Bytes;
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::{Map, Value, json};

use super::{Data, Output, Param};
use crate::api::auth::PriorityCeiling;
use crate::api::edge::held::with_reservation;
use crate::api::edge::http::{client_budget, read_body, status_of};
use crate::api::native::{SERVER_NAME, SERVER_VERSION};
use crate::api::state::AppState;
use crate::error::SeaError;
use crate::imaging::ImageInput;

const HEADER_LENGTH: &str = "inference-header-content-length";

/// An error in the protocol's shape: `{"error": "<message>"}` with the status of the one
/// HTTP mapping.
pub struct OipError(pub SeaError);

impl From<SeaError> for OipError {
    fn from(e: SeaError) -> Self {
        OipError(e)
    }
}

impl IntoResponse for OipError {
    fn into_response(self) -> Response {
        let mut resp = (
            status_of(&self.0),
            Json(match crate::telemetry::request::current_id() {
                Some(id) => json!({"error": self.0.to_string(), "request_id": id}),
                None => json!({"error": self.0.to_string()}),
            }),
        )
            .into_response();
        if let Some(s) = self.0.retry_after_s() {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        resp
    }
}

/// Routes open to probes: server metadata and health.
pub fn open_routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/v2", get(server_metadata))
        .route(
            "/v2/health/live",
            get(|| async { Json(json!({"live": true})) }),
        )
        .route("/v2/health/ready", get(server_ready))
}

/// Routes behind the API key: model metadata, readiness and inference.
pub fn protected_routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/v2/models/{name}", get(model_metadata))
        .route(
            "/v2/models/{name}/versions/{version}",
            get(model_metadata_v),
        )
        .route("/v2/models/{name}/ready", get(model_ready))
        .route(
            "/v2/models/{name}/versions/{version}/ready",
            get(model_ready_v),
        )
        .route("/v2/models/{name}/infer", post(infer))
        .route("/v2/models/{name}/versions/{version}/infer", post(infer_v))
        .route("/v2/models/{name}/config", get(model_config))
        .route(
            "/v2/models/{name}/versions/{version}/config",
            get(model_config_v),
        )
}

/// The model repository extension: index, load, unload (with the admin routes: on the
/// admin address when there is one, behind the API key).
pub fn repository_routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/v2/repository/index", post(repository_index))
        .route("/v2/repository/models/{name}/load", post(repository_load))
        .route(
            "/v2/repository/models/{name}/unload",
            post(repository_unload),
        )
}

fn config(state: &AppState, name: &str, version: &str) -> Result<Json<Value>, OipError> {
    let m = state.model_info(name, version)?;
    let c = super::model_config(&m, state.models.version_policy(&m.name));
    let tensors = |ts: &[super::ConfigTensor]| -> Vec<Value> {
        ts.iter()
            .map(|t| json!({"name": t.name, "data_type": t.data_type, "dims": t.dims}))
            .collect()
    };
    Ok(Json(json!({
        "name": c.name,
        "platform": "sea-serve",
        "backend": "sea-serve",
        "version_policy": c.version_policy,
        "max_batch_size": c.max_batch_size,
        "input": tensors(&c.inputs),
        "output": tensors(&c.outputs),
        "dynamic_batching": {
            "preferred_batch_size": [c.max_batch_size],
            "max_queue_delay_microseconds": c.max_queue_delay_us,
            "priority_levels": c.priority_levels,
            "default_priority_level": c.default_priority,
        },
        "instance_group": [{"name": c.name, "kind": c.kind, "count": c.instances}],
    })))
}

async fn model_config(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Json<Value>, OipError> {
    config(&s, &name, "")
}

async fn model_config_v(
    State(s): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
) -> Result<Json<Value>, OipError> {
    config(&s, &name, &version)
}

/// `{"ready": bool}` (optional) of `POST /v2/repository/index`.
#[derive(Deserialize, Default)]
struct IndexRequest {
    #[serde(default)]
    ready: bool,
}

/// A repository request body (empty: `T::default()`). The whole document must be valid JSON:
/// read straight into `T`, serde would skip unknown members unchecked (invalid UTF-8
/// included), so it is read as a `Value` first (found by the `repository_request` fuzzer).
fn repository_body<T: DeserializeOwned + Default>(body: &[u8], what: &str) -> Result<T, SeaError> {
    if body.is_empty() {
        return Ok(T::default());
    }
    serde_json::from_slice::<Value>(body)
        .and_then(T::deserialize)
        .map_err(|e| SeaError::BadRequest(format!("invalid {what} request JSON: {e}")))
}

/// The body of `POST /v2/repository/index` (empty, or `{"ready": bool}`): whether only ready
/// models are listed.
pub fn parse_index(body: &[u8]) -> Result<bool, SeaError> {
    Ok(repository_body::<IndexRequest>(body, "index")?.ready)
}

/// `{"parameters": {...}}` (optional) of `POST /v2/repository/models/{name}/load`.
#[derive(Deserialize, Default)]
struct LoadRequest {
    #[serde(default)]
    parameters: Map<String, Value>,
}

/// Checks the body of `POST /v2/repository/models/{name}/load` (empty, or Triton's
/// `{"parameters": {...}}`; see [`super::check_load_parameters`]).
pub fn parse_load(body: &[u8]) -> Result<(), SeaError> {
    let r: LoadRequest = repository_body(body, "load")?;
    super::check_load_parameters(r.parameters.keys().map(String::as_str))
}

async fn repository_index(
    State(s): State<Arc<AppState>>,
    body: Body,
) -> Result<Json<Value>, OipError> {
    let ready = parse_index(&read_body(&s.edge, body).await?)?;
    Ok(Json(json!(s.models.index(ready))))
}

async fn repository_load(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
    body: Body,
) -> Result<Json<Value>, OipError> {
    parse_load(&read_body(&s.edge, body).await?)?;
    let r = s.models.load(&name).await;
    s.changed();
    r?;
    Ok(Json(json!({})))
}

async fn repository_unload(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
    body: Body,
) -> Result<Json<Value>, OipError> {
    read_body(&s.edge, body).await?; // `unload_dependents`: there are none
    let r = s.models.unload(&name).await;
    s.changed();
    r?;
    Ok(Json(json!({})))
}

async fn server_metadata() -> Json<Value> {
    Json(json!({"name": SERVER_NAME, "version": SERVER_VERSION, "extensions": super::EXTENSIONS}))
}

async fn server_ready(State(state): State<Arc<AppState>>) -> Response {
    let ready = state.is_ready();
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(json!({"ready": ready}))).into_response()
}

fn metadata(state: &AppState, name: &str, version: &str) -> Result<Json<Value>, OipError> {
    let m = state.model_info(name, version)?;
    let tensors = |ts: Vec<super::TensorMeta>| -> Vec<Value> {
        ts.into_iter()
            .map(|t| json!({"name": t.name, "datatype": t.datatype, "shape": t.shape}))
            .collect()
    };
    Ok(Json(json!({
        "name": m.name,
        "versions": state.models.ready_versions(&m.name),
        "platform": "sea-serve",
        "inputs": tensors(super::inputs()),
        "outputs": tensors(super::outputs(&m)),
    })))
}

async fn model_metadata(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Json<Value>, OipError> {
    metadata(&s, &name, "")
}

async fn model_metadata_v(
    State(s): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
) -> Result<Json<Value>, OipError> {
    metadata(&s, &name, &version)
}

fn ready(state: &AppState, name: &str, version: &str) -> Response {
    let ok = state.is_model_ready(name, version);
    let status = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(json!({"name": name, "ready": ok}))).into_response()
}

async fn model_ready(State(s): State<Arc<AppState>>, Path(name): Path<String>) -> Response {
    ready(&s, &name, "")
}

async fn model_ready_v(
    State(s): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
) -> Response {
    ready(&s, &name, &version)
}

#[derive(Deserialize)]
struct InferRequest {
    #[serde(default)]
    id: Option<String>,
    #[serde(default)]
    parameters: Map<String, Value>,
    inputs: Vec<InputTensor>,
    #[serde(default)]
    outputs: Vec<RequestedOutput>,
}

#[derive(Deserialize)]
struct InputTensor {
    name: String,
    shape: Vec<i64>,
    datatype: String,
    #[serde(default)]
    parameters: Map<String, Value>,
    #[serde(default)]
    data: Option<Value>,
}

#[derive(Deserialize)]
struct RequestedOutput {
    name: String,
    #[serde(default)]
    parameters: Map<String, Value>,
}

fn param(v: &Value) -> Param {
    match v {
        Value::Bool(b) => Param::Bool(*b),
        Value::Number(n) => n
            .as_i64()
            .map(Param::Int)
            .unwrap_or(Param::Float(n.as_f64().unwrap_or(f64::NAN))),
        Value::String(s) => Param::Str(s.clone()),
        other => Param::Str(other.to_string()),
    }
}

/// JSON `data` of a BYTES input: (nested) arrays of base64 strings, one per image.
fn json_elements(data: &Value, out: &mut Vec<Bytes>) -> Result<(), SeaError> {
    match data {
        Value::Array(items) => items.iter().try_for_each(|v| json_elements(v, out)),
        Value::String(s) => {
            let b = B64.decode(s).map_err(|e| {
                SeaError::BadRequest(format!(
                    "input \"image\": data must be base64 strings ({e})"
                ))
            })?;
            out.push(b.into());
            Ok(())
        }
        _ => Err(SeaError::BadRequest(
            "input \"image\": data must be base64 strings, one per image".into(),
        )),
    }
}

/// The JSON header and the binary tail of an infer body.
fn split_body(headers: &HeaderMap, body: &Bytes) -> Result<(Bytes, Bytes), SeaError> {
    let Some(v) = headers.get(HEADER_LENGTH) else {
        return Ok((body.clone(), Bytes::new()));
    };
    let n: usize = v
        .to_str()
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .ok_or_else(|| SeaError::BadRequest(format!("{HEADER_LENGTH} must be a byte count")))?;
    if n > body.len() {
        return Err(SeaError::BadRequest(format!(
            "{HEADER_LENGTH} is {n} but the body has {} bytes",
            body.len()
        )));
    }
    Ok((body.slice(..n), body.slice(n..)))
}

/// JSON `data` of a UINT8 input: (nested) arrays of integers in 0..=255.
fn json_bytes(data: &Value, out: &mut Vec<u8>) -> Result<(), SeaError> {
    match data {
        Value::Array(items) => items.iter().try_for_each(|v| json_bytes(v, out)),
        Value::Number(n) => {
            let v = n
                .as_u64()
                .and_then(|v| u8::try_from(v).ok())
                .ok_or_else(|| {
                    SeaError::BadRequest(format!(
                        "input \"image\": UINT8 value {n} is not in 0..=255"
                    ))
                })?;
            out.push(v);
            Ok(())
        }
        _ => Err(SeaError::BadRequest(
            "input \"image\": UINT8 data must be integers".into(),
        )),
    }
}

fn images_of(req: &InferRequest, mut binary: Bytes) -> Result<Vec<ImageInput>, SeaError> {
    let [input] = req.inputs.as_slice() else {
        return Err(SeaError::BadRequest(format!(
            "the model takes exactly one input, \"image\"; the request has {}",
            req.inputs.len()
        )));
    };
    let binary_part = match input.parameters.get("binary_data_size") {
        Some(size) => {
            let n = size.as_u64().ok_or_else(|| {
                SeaError::BadRequest("binary_data_size must be a byte count".into())
            })? as usize;
            if n > binary.len() {
                return Err(SeaError::BadRequest(format!(
                    "binary_data_size is {n} but {} binary bytes follow the header",
                    binary.len()
                )));
            }
            Some(binary.split_to(n))
        }
        None => None,
    };
    if input.datatype == "UINT8" {
        let data = match (binary_part, &input.data) {
            (Some(b), _) => b,
            (None, Some(d)) => {
                let mut out = Vec::new();
                json_bytes(d, &mut out)?;
                out.into()
            }
            (None, None) => {
                return Err(SeaError::BadRequest(
                    "input \"image\" has neither data nor binary_data_size".into(),
                ));
            }
        };
        return super::raw_frames(&input.name, &input.shape, data);
    }
    let images = match binary_part {
        Some(part) => super::split_elements(&part)?,
        None => {
            let mut out = Vec::new();
            let data = input.data.as_ref().ok_or_else(|| {
                SeaError::BadRequest("input \"image\" has neither data nor binary_data_size".into())
            })?;
            json_elements(data, &mut out)?;
            out
        }
    };
    super::check_input(&input.name, &input.datatype, &input.shape, images.len())?;
    Ok(images.into_iter().map(ImageInput::from).collect())
}

/// An infer request as read from its headers and body, every client-controlled part checked:
/// the JSON header, the images it carries, its parameters and the outputs it wants.
pub struct Infer {
    request: InferRequest,
    pub images: Vec<ImageInput>,
    pub params: super::RequestParams,
    pub wanted: Vec<&'static str>,
}

/// Parses an infer body (JSON, or JSON + binary tail with `Inference-Header-Content-Length`).
pub fn parse_infer(headers: &HeaderMap, body: &Bytes) -> Result<Infer, SeaError> {
    let (head, binary) = split_body(headers, body)?;
    let request: InferRequest = serde_json::from_slice(&head)
        .map_err(|e| SeaError::BadRequest(format!("invalid inference request JSON: {e}")))?;
    let images = images_of(&request, binary)?;
    let params = super::options(
        request
            .parameters
            .iter()
            .map(|(k, v)| (k.as_str(), param(v))),
    )?;
    let names: Vec<String> = request.outputs.iter().map(|o| o.name.clone()).collect();
    let wanted = super::wanted_outputs(&names, &params.options)?;
    Ok(Infer {
        request,
        images,
        params,
        wanted,
    })
}

async fn infer(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
    req: Request,
) -> Result<Response, OipError> {
    run_infer(&s, &name, "", req).await
}

async fn infer_v(
    State(s): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
    req: Request,
) -> Result<Response, OipError> {
    run_infer(&s, &name, &version, req).await
}

async fn run_infer(
    state: &AppState,
    name: &str,
    version: &str,
    req: Request,
) -> Result<Response, OipError> {
    let engine = state.engine(name, version)?;
    let (parts, body) = req.into_parts();
    let header_budget = client_budget(&parts.headers)?;
    let ceiling = parts.extensions.get::<PriorityCeiling>().map(|c| c.0);
    let body = read_body(&state.edge, Body::new(body)).await?;
    let Infer {
        request,
        images,
        params,
        wanted,
    } = parse_infer(&parts.headers, &body)?;
    let all_binary = request
        .parameters
        .get("binary_data_output")
        .and_then(Value::as_bool)
        .unwrap_or(false);
    let binary_of = |name: &str| {
        request
            .outputs
            .iter()
            .find(|o| o.name == name)
            .and_then(|o| o.parameters.get("binary_data").and_then(Value::as_bool))
            .unwrap_or(all_binary)
    };
    let mut options = params.options;
    options.priority = options.priority.capped(ceiling);
    let deadline = engine.deadline(
        header_budget.or(params.timeout),
        crate::telemetry::request::arrived(),
        options.priority,
    );
    let (outputs, reservation) = super::infer(&engine, images, options, deadline, &wanted).await?;
    let m = engine.info();
    let mut tail = Vec::new();
    let outputs: Vec<Value> = outputs
        .into_iter()
        .map(|o| output_json(o, binary_of, &mut tail))
        .collect();
    let mut header = json!({"model_name": m.name, "model_version": m.version, "outputs": outputs});
    if let Some(id) = request.id {
        header["id"] = json!(id);
    }
    let header = serde_json::to_vec(&header).map_err(SeaError::internal)?;
    if tail.is_empty() {
        let answer = ([(header::CONTENT_TYPE, "application/json")], header);
        return Ok(with_reservation(reservation, answer));
    }
    let len = header.len();
    let mut body = header;
    body.extend_from_slice(&tail);
    let answer = ([(header::CONTENT_TYPE, "application/octet-stream")], body);
    let mut resp = with_reservation(reservation, answer);
    resp.headers_mut()
        .insert(HEADER_LENGTH, HeaderValue::from(len));
    Ok(resp)
}

fn output_json(o: Output, binary: impl Fn(&str) -> bool, tail: &mut Vec<u8>) -> Value {
    let mut v = json!({"name": o.name, "datatype": o.datatype, "shape": o.shape});
    if binary(o.name) {
        let raw = o.data.raw();
        v["parameters"] = json!({"binary_data_size": raw.len()});
        tail.extend_from_slice(&raw);
    } else {
        v["data"] = match o.data {
            Data::Bytes(items) => items
                .iter()
                .map(|b| json!(String::from_utf8_lossy(b)))
                .collect(),
            Data::Fp32(f) => json!(f),
        };
    }
    v
}
