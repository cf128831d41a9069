//! The bundle's example images: `GET /v1/models/{name}[/versions/{version}]/samples` lists
//! them (label, pair, size, URL) and `.../samples/{index}` sends one. They are read when the
//! bundle loads (`model::samples`) and served from memory by index, so a request names no
//! file and nothing outside the bundle's `samples` list can be read.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::http::ModelPath;
use super::types::ModelRef;
use crate::api::edge::http::ErrorBody;
use crate::api::state::AppState;
use crate::engine::ModelInfo;
use crate::error::SeaError;

/// `GET /v1/models/{name}/samples`: the model's example images.
#[derive(Debug, Serialize, ToSchema)]
pub struct SampleList {
    /// The model version they belong to.
    pub model: ModelRef,
    /// In the bundle's order; empty when it ships none.
    pub samples: Vec<SampleJson>,
}

/// One example image.
#[derive(Debug, Serialize, ToSchema)]
pub struct SampleJson {
    /// Its index, as in its URL.
    pub index: usize,
    /// What it shows, for a person (`cup (drink with)`).
    pub label: String,
    /// The action the image was taken for, when the bundle says.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action: Option<String>,
    /// The object the image was taken for, when the bundle says.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
    /// Where its bytes are: `/v1/models/{name}/versions/{version}/samples/{index}`.
    pub url: String,
    /// `image/jpeg`, `image/png` or `image/webp`.
    pub content_type: String,
    pub width: u32,
    pub height: u32,
    /// The file's size.
    pub bytes: usize,
}

/// A sample named in the path.
#[derive(Debug, Deserialize)]
pub struct SamplePath {
    pub name: String,
    #[serde(default)]
    pub version: String,
    /// Kept as text, so anything but an index in range is this handler's 404.
    pub index: String,
}

/// The example images shipped with a model's bundle (the web page offers them).
#[utoipa::path(get, path = "/v1/models/{name}/samples", tag = "model",
    params(("name" = String, Path, description = "Model name (its highest ready version)")),
    responses(
    (status = 200, description = "The model's example images (an empty list when it ships none)", body = SampleList),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 404, description = "No such model (the message names those there are)", body = ErrorBody),
    (status = 503, description = "Loading or unloading", body = ErrorBody)))]
pub async fn list(
    State(state): State<Arc<AppState>>,
    Path(m): Path<ModelPath>,
) -> Result<Json<SampleList>, SeaError> {
    let info = state.model_info(&m.name, &m.version)?;
    Ok(Json(sample_list(&info)))
}

/// One version's example images: the same fields.
#[utoipa::path(get, path = "/v1/models/{name}/versions/{version}/samples", tag = "model",
    params(
        ("name" = String, Path, description = "Model name"),
        ("version" = String, Path, description = "Version")),
    responses(
    (status = 200, description = "The model version's example images", body = SampleList),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 404, description = "No such model or version", body = ErrorBody),
    (status = 503, description = "Loading or unloading", body = ErrorBody)))]
pub async fn version_list(
    state: State<Arc<AppState>>,
    model: Path<ModelPath>,
) -> Result<Json<SampleList>, SeaError> {
    list(state, model).await
}

/// One example image's bytes, as shipped (with an `ETag`; `If-None-Match` answers 304).
#[utoipa::path(get, path = "/v1/models/{name}/samples/{index}", tag = "model",
    params(
        ("name" = String, Path, description = "Model name (its highest ready version)"),
        ("index" = String, Path, description = "The sample's index in the list (0, 1, ...)")),
    responses(
    (status = 200, description = "The image", content(
        (Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"), (Vec<u8> = "image/webp"))),
    (status = 304, description = "Unchanged since the `ETag` the request sent in `If-None-Match`"),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 404, description = "No such model, or no sample of that index", body = ErrorBody),
    (status = 503, description = "Loading or unloading", body = ErrorBody)))]
pub async fn image(
    State(state): State<Arc<AppState>>,
    Path(p): Path<SamplePath>,
    headers: HeaderMap,
) -> Result<Response, SeaError> {
    let info = state.model_info(&p.name, &p.version)?;
    let n = info.samples.len();
    let sample = p
        .index
        .parse::<usize>()
        .ok()
        // The canonical decimal only (no sign, no leading zero): one URL per sample.
        .filter(|i| i.to_string() == p.index)
        .and_then(|i| info.samples.get(i))
        .ok_or_else(|| {
            SeaError::NotFound(format!(
                "model {:?} version {:?} has no sample {:?} ({})",
                info.name,
                info.version,
                p.index,
                match n {
                    0 => "it ships none".to_string(),
                    1 => "its only one is 0".to_string(),
                    n => format!("its samples are 0 to {}", n - 1),
                }
            ))
        })?;
    let etag = HeaderValue::from_str(&sample.etag).map_err(SeaError::internal)?;
    let cache = [
        (header::ETAG, etag),
        // Behind the API key when there is one: no shared cache; revalidated on every use
        // (a reload may change the bundle under the same URL).
        (
            header::CACHE_CONTROL,
            HeaderValue::from_static("private, no-cache"),
        ),
    ];
    if matches(headers.get(header::IF_NONE_MATCH), &sample.etag) {
        return Ok((StatusCode::NOT_MODIFIED, cache).into_response());
    }
    Ok((
        cache,
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static(sample.content_type),
            ),
            (
                header::X_CONTENT_TYPE_OPTIONS,
                HeaderValue::from_static("nosniff"),
            ),
        ],
        sample.bytes.clone(),
    )
        .into_response())
}

/// One version's example image: the same answers.
#[utoipa::path(get, path = "/v1/models/{name}/versions/{version}/samples/{index}", tag = "model",
    params(
        ("name" = String, Path, description = "Model name"),
        ("version" = String, Path, description = "Version"),
        ("index" = String, Path, description = "The sample's index in the list (0, 1, ...)")),
    responses(
    (status = 200, description = "The image", content(
        (Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"), (Vec<u8> = "image/webp"))),
    (status = 304, description = "Unchanged since the `ETag` the request sent in `If-None-Match`"),
    (status = 401, description = "Missing or wrong API key", body = ErrorBody),
    (status = 403, description = "A key without the `predict` scope", body = ErrorBody),
    (status = 429, description = "Over the client's rate or requests in flight (fair share; Retry-After)", body = ErrorBody),
    (status = 404, description = "No such model or version, or no sample of that index", body = ErrorBody),
    (status = 503, description = "Loading or unloading", body = ErrorBody)))]
pub async fn version_image(
    state: State<Arc<AppState>>,
    path: Path<SamplePath>,
    headers: HeaderMap,
) -> Result<Response, SeaError> {
    image(state, path, headers).await
}

/// Whether `If-None-Match` names `etag` (or is `*`).
fn matches(if_none_match: Option<&HeaderValue>, etag: &str) -> bool {
    let Some(v) = if_none_match.and_then(|v| v.to_str().ok()) else {
        return false;
    };
    v.split(',')
        .map(|t| t.trim().trim_start_matches("W/"))
        .any(|t| t == "*" || t == etag)
}

fn sample_list(info: &ModelInfo) -> SampleList {
    let base = format!(
        "/v1/models/{}/versions/{}/samples",
        segment(&info.name),
        segment(&info.version)
    );
    SampleList {
        model: ModelRef {
            name: info.name.clone(),
            version: info.version.clone(),
        },
        samples: info
            .samples
            .iter()
            .enumerate()
            .map(|(index, s)| SampleJson {
                index,
                label: s.label.clone(),
                action: s.action.clone(),
                object: s.object.clone(),
                url: format!("{base}/{index}"),
                content_type: s.content_type.to_string(),
                width: s.width,
                height: s.height,
                bytes: s.bytes.len(),
            })
            .collect(),
    }
}

/// `s` as one URL path segment (RFC 3986: unreserved characters kept, the rest
/// percent-encoded).
fn segment(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}
