//! Operators' routes: liveness and readiness probes, Prometheus metrics, and the hot
//! reload of the bundle.

use std::collections::BTreeMap;
use std::sync::Arc;

use axum::Json;
use axum::body::Body;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::edge::http::{ErrorBody, parse_json, read_body};
use super::state::AppState;
use crate::error::SeaError;

/// The JSON body of `POST /admin/reload`.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReloadRequest {
    /// Bundle directory to serve instead of the current one (a lone `--model` bundle only;
    /// default: the current folders, re-read from disk).
    pub model: Option<String>,
    /// The model to reload (default: every served model).
    pub name: Option<String>,
}

/// A probe's answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProbeStatus {
    /// `alive`, `ready` or `not_ready`.
    pub status: String,
    /// With `--record`, while records cannot be written: why (serving goes on).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorder: Option<String>,
    /// Each transport's link to its network, for transports that have one (`ros2`: the
    /// Zenoh routers and peers): `up: ...` or `down: ...`. Readiness waits for a link only
    /// when told to (`--ros-require-link`).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub links: BTreeMap<String, String>,
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "probes",
    responses((status = 200, description = "Alive", body = ProbeStatus)))]
pub async fn healthz() -> Json<ProbeStatus> {
    Json(ProbeStatus {
        status: "alive".into(),
        recorder: None,
        links: BTreeMap::new(),
    })
}

/// Readiness: 200 only when every required model is loaded and warm, every required
/// transport link is up, and the server is not draining.
#[utoipa::path(get, path = "/readyz", tag = "probes", responses(
    (status = 200, description = "Ready", body = ProbeStatus),
    (status = 503, description = "Loading, draining, or a required transport link down", body = ProbeStatus)))]
pub async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let (code, status) = if state.is_ready() {
        (StatusCode::OK, "ready")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not_ready")
    };
    let body = ProbeStatus {
        status: status.into(),
        recorder: state
            .models
            .recorder()
            .and_then(|r| r.health().err())
            .map(|why| format!("failing: {why}")),
        links: state
            .links()
            .into_iter()
            .map(|(transport, l)| {
                let state = if l.up { "up" } else { "down" };
                (transport.to_string(), format!("{state}: {}", l.detail))
            })
            .collect(),
    };
    (code, Json(body)).into_response()
}

/// Prometheus text exposition of every `sea_*` metric.
#[utoipa::path(get, path = "/metrics", tag = "probes", responses(
    (status = 200, description = "Prometheus text format 0.0.4", body = String, content_type = "text/plain"),
    (status = 401, description = "Missing or wrong API key (with --protect-metrics)", body = ErrorBody),
    (status = 403, description = "A key without the `metrics` scope (with --protect-metrics)", body = ErrorBody)))]
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let budget = state.models.memory_budget();
    let gauge = |bytes: u64| i64::try_from(bytes).unwrap_or(i64::MAX);
    state.metrics.memory_budget.set(gauge(budget.total()));
    state.metrics.memory_reserved.set(gauge(budget.in_use()));
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics.render(),
    )
        .into_response()
}

/// `POST /admin/reload` with an optional JSON body `{"name": "<model>"}` (default: every
/// served model) or, for a lone bundle, `{"model": "<bundle dir>"}`: loads, validates and
/// warms the bundles again, then swaps them in; a broken bundle is refused (422) and the
/// serving version stays.
#[utoipa::path(post, path = "/admin/reload", tag = "admin",
    request_body(content = ReloadRequest, description = "Optional; empty body reloads the current bundle", content_type = "application/json"),
    responses(
        (status = 200, description = "Swapped in: `models` reloaded; `model` and `previous`, the default model after and before; `keys`, the keys file re-read (`{\"keys\": n}` or `{\"error\": ...}`; null without one)", body = Object),
        (status = 400, description = "Malformed body", body = ErrorBody),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `models` scope", body = ErrorBody),
        (status = 422, description = "Broken bundle, or an unknown key or wrong type in the body; the old model keeps serving", body = ErrorBody),
        (status = 503, description = "No model loaded yet", body = ErrorBody)))]
pub async fn reload(
    State(state): State<Arc<AppState>>,
    body: Body,
) -> Result<Json<serde_json::Value>, SeaError> {
    let body = read_body(&state.edge, body).await?;
    let request: ReloadRequest = if body.is_empty() {
        ReloadRequest::default()
    } else {
        parse_json(&body, "body")?
    };
    // Then the keys file (a small local file, read in place): a broken one keeps the keys
    // in force and is reported, and the models reload all the same.
    let keys = match state.reload_keys() {
        None => json!(null),
        Some(Ok(n)) => json!({"keys": n}),
        Some(Err(e)) => json!({"error": e}),
    };
    let id = |m: &crate::engine::ModelInfo| json!({"name": m.name, "version": m.version});
    let previous = state.model_info("", "").ok().map(|m| id(&m));
    let reloaded = state
        .reload(
            request.name.as_deref(),
            request.model.map(std::path::PathBuf::from),
        )
        .await
        .inspect_err(|e| tracing::error!(error = %e, "reload refused"))?;
    let models: Vec<serde_json::Value> = reloaded.iter().map(|m| id(m)).collect();
    tracing::info!(models = ?models, "reloaded");
    // `model` and `previous`: the default model after and before (when there is one).
    let model = state.model_info("", "").ok().map(|m| id(&m));
    Ok(Json(
        json!({"model": model, "previous": previous, "models": models, "keys": keys}),
    ))
}
