//! The HTTP edge shared by every HTTP surface (native API, OIP REST, admin): the one HTTP
//! mapping of [`SeaError`] ([`status_of`]), the native error body, the client's time budget
//! ([`client_budget`]), body reading within the size limit and read timeout, and the
//! content type.

use std::time::Duration;

use axum::Json;
use axum::body::Body;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use serde::Serialize;
use serde::de::DeserializeOwned;
use utoipa::ToSchema;

use crate::api::state::EdgeConfig;
use crate::error::SeaError;

/// The header carrying an HTTP client's time budget, in milliseconds (`grpc-timeout`'s
/// twin; every HTTP surface reads it).
pub const DEADLINE_HEADER: &str = "x-sea-deadline-ms";

/// The client's time budget from [`DEADLINE_HEADER`], for
/// [`crate::engine::Engine::deadline`].
pub fn client_budget(headers: &HeaderMap) -> Result<Option<Duration>, SeaError> {
    let Some(v) = headers.get(DEADLINE_HEADER) else {
        return Ok(None);
    };
    v.to_str()
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .map(|ms| Some(Duration::from_millis(ms)))
        .ok_or_else(|| SeaError::BadOptions(format!("{DEADLINE_HEADER} must be milliseconds")))
}

/// The HTTP status of each error.
pub fn status_of(e: &SeaError) -> StatusCode {
    match e {
        SeaError::BadImage(_) | SeaError::BadRequest(_) => StatusCode::BAD_REQUEST,
        SeaError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
        SeaError::RateLimited { .. } => StatusCode::TOO_MANY_REQUESTS,
        SeaError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        SeaError::BadOptions(_)
        | SeaError::UnknownLabel(_)
        | SeaError::UnknownPair(_)
        | SeaError::BadText(_)
        | SeaError::UnknownWords(_)
        | SeaError::NoTextEncoder(_) => StatusCode::UNPROCESSABLE_ENTITY,
        SeaError::Overloaded { .. } | SeaError::OverBudget { .. } | SeaError::NotReady(_) => {
            StatusCode::SERVICE_UNAVAILABLE
        }
        SeaError::DeadlineExceeded { .. } | SeaError::Stale { .. } => StatusCode::GATEWAY_TIMEOUT,
        SeaError::Superseded => StatusCode::CONFLICT,
        SeaError::ReadTimeout(_) => StatusCode::REQUEST_TIMEOUT,
        SeaError::NotFound(_) => StatusCode::NOT_FOUND,
        SeaError::ModelControl(_) => StatusCode::CONFLICT,
        SeaError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
        SeaError::Forbidden(_) => StatusCode::FORBIDDEN,
        SeaError::Bundle(_) => StatusCode::UNPROCESSABLE_ENTITY,
        SeaError::Runtime(_) | SeaError::InferenceFailed(_) | SeaError::Internal(_) => {
            StatusCode::INTERNAL_SERVER_ERROR
        }
    }
}

impl IntoResponse for SeaError {
    fn into_response(self) -> Response {
        let status = status_of(&self);
        let retry = self.retry_after_s();
        let body = Json(ErrorBody {
            error: ErrorDetail {
                code: self.code().into(),
                message: self.to_string(),
                request_id: crate::telemetry::request::current_id(),
            },
        });
        let mut resp = (status, body).into_response();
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
    /// `unsupported_media_type`, `invalid_options`, `overloaded`, `over_budget`, `not_ready`,
    /// `deadline_exceeded`, `stale`, `superseded`, `request_timeout`, `unauthorized`,
    /// `not_found`, `model_control_disabled`, `bad_bundle`,
    /// `runtime_unavailable`, `inference_failed`, `internal` (and the intent codes
    /// `unknown_label`, `unknown_pair`, `invalid_text`, `unknown_words`, `no_text_encoder`).
    pub code: String,
    /// For the person reading it.
    pub message: String,
    /// The request's id (also in the `x-request-id` header): quote it when reporting.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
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

/// The media type of a request, lower-case, without parameters ("" when absent).
pub fn content_type(h: &HeaderMap) -> String {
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

/// Deserializes `T` from JSON, naming the offending key: wrong types and unknown keys (with
/// `deny_unknown_fields`) are `invalid_options` (422), malformed syntax is `bad_request`
/// (400).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, SeaError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if inner.is_data() {
            SeaError::BadOptions(at(&path, &inner))
        } else {
            SeaError::BadRequest(format!("invalid JSON {what}: {inner}"))
        }
    })
}

/// A deserialisation error with the path of the key it is about (`top_k: invalid type ...`).
pub fn at(path: &str, e: &impl std::fmt::Display) -> String {
    if path == "." || path.is_empty() {
        e.to_string()
    } else {
        format!("{path}: {e}")
    }
}
