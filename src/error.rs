//! The one error type of sea-serve. Each transport maps it once: HTTP in `api::edge::http`,
//! gRPC in `api::edge::grpc`. Messages are written for the person reading them.

/// Everything that can go wrong between a request arriving and its answer leaving.
#[derive(Debug, Clone, thiserror::Error)]
pub enum SeaError {
    /// The bytes are not a decodable image (empty, truncated, not an image, zero-sized).
    #[error("{0}")]
    BadImage(String),
    /// The request is malformed (bad JSON, missing multipart field, bad base64).
    #[error("{0}")]
    BadRequest(String),
    /// Body or image larger than the configured limits.
    #[error("{0}")]
    TooLarge(String),
    /// The request's content type is not one the endpoint accepts.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// Options out of range (top_k, threshold, encodings).
    #[error("{0}")]
    BadOptions(String),
    /// An intent names an action or object the model does not know.
    #[error("{0}")]
    UnknownLabel(String),
    /// An intent names an (action, object) pair the bundle does not list (joint ranking).
    #[error("{0}")]
    UnknownPair(String),
    /// A text query that is empty or over the length limit.
    #[error("{0}")]
    BadText(String),
    /// A text query with words the model's tokenizer cannot represent.
    #[error("{0}")]
    UnknownWords(String),
    /// A text query to a bundle without a text encoder.
    #[error("{0}")]
    NoTextEncoder(String),
    /// The queue is full; retry after the given number of seconds.
    #[error("server overloaded: the request queue is full; retry after {retry_after_s}s")]
    Overloaded { retry_after_s: u32 },
    /// The request's memory (decoded image, heatmaps) does not fit the memory budget now.
    #[error(
        "server over its memory budget: the request's image and heatmaps do not fit now; retry after {retry_after_s}s"
    )]
    OverBudget { retry_after_s: u32 },
    /// The client is over its request rate or its requests in flight (fair share).
    #[error("{message}")]
    RateLimited { message: String, retry_after_s: u32 },
    /// The model is not loaded and warm yet, or the server is draining.
    #[error("{0}")]
    NotReady(String),
    /// The request's deadline passed before its answer was ready: while it was queued (then
    /// it is dropped, not computed), or while its batch or text query was computed.
    #[error("deadline exceeded {waited_ms} ms after the request was queued")]
    DeadlineExceeded { waited_ms: u64 },
    /// The frame was older than its `max_age_ms` on arrival or when a model thread took it
    /// (not computed).
    #[error("stale frame: {age_ms} ms old, older than its max_age_ms {max_age_ms}")]
    Stale { age_ms: u64, max_age_ms: u64 },
    /// A newer frame of the same stream (`latest_only`) replaced this one in the queue.
    #[error("superseded by a newer frame of this stream (latest_only)")]
    Superseded,
    /// The client did not send its request (body) within the read timeout.
    #[error("{0}")]
    ReadTimeout(String),
    /// Missing or wrong API key.
    #[error("{0}")]
    Unauthorized(String),
    /// A valid key without the scope the request needs.
    #[error("{0}")]
    Forbidden(String),
    /// A named model or version that is not served here.
    #[error("{0}")]
    NotFound(String),
    /// Model load or unload under a model control mode that does not allow it.
    #[error("{0}")]
    ModelControl(String),
    /// The model bundle is unusable; the message names the file and the problem.
    #[error("{0}")]
    Bundle(String),
    /// The ONNX Runtime library (or an execution provider) cannot be found or loaded.
    #[error("{0}")]
    Runtime(String),
    /// The model failed on a batch (ONNX Runtime returned an error, or the runner panicked);
    /// every request of that batch gets it, and the instance goes on with the next batch.
    #[error("inference failed: {0}")]
    InferenceFailed(String),
    /// A bug or a runtime failure inside the server.
    #[error("internal error: {0}")]
    Internal(String),
}

impl SeaError {
    /// Stable machine-readable code, shared by every transport.
    pub fn code(&self) -> &'static str {
        match self {
            SeaError::BadImage(_) => "undecodable_image",
            SeaError::BadRequest(_) => "bad_request",
            SeaError::TooLarge(_) => "too_large",
            SeaError::UnsupportedMediaType(_) => "unsupported_media_type",
            SeaError::BadOptions(_) => "invalid_options",
            SeaError::UnknownLabel(_) => "unknown_label",
            SeaError::UnknownPair(_) => "unknown_pair",
            SeaError::BadText(_) => "invalid_text",
            SeaError::UnknownWords(_) => "unknown_words",
            SeaError::NoTextEncoder(_) => "no_text_encoder",
            SeaError::Overloaded { .. } => "overloaded",
            SeaError::OverBudget { .. } => "over_budget",
            SeaError::RateLimited { .. } => "rate_limited",
            SeaError::NotReady(_) => "not_ready",
            SeaError::DeadlineExceeded { .. } => "deadline_exceeded",
            SeaError::Stale { .. } => "stale",
            SeaError::Superseded => "superseded",
            SeaError::ReadTimeout(_) => "request_timeout",
            SeaError::NotFound(_) => "not_found",
            SeaError::ModelControl(_) => "model_control_disabled",
            SeaError::Unauthorized(_) => "unauthorized",
            SeaError::Forbidden(_) => "forbidden",
            SeaError::Bundle(_) => "bad_bundle",
            SeaError::Runtime(_) => "runtime_unavailable",
            SeaError::InferenceFailed(_) => "inference_failed",
            SeaError::Internal(_) => "internal",
        }
    }

    /// Seconds a client should wait before retrying (HTTP `Retry-After`, gRPC `retry-after`
    /// metadata), when retrying is worth it.
    pub fn retry_after_s(&self) -> Option<u32> {
        match self {
            SeaError::Overloaded { retry_after_s }
            | SeaError::OverBudget { retry_after_s }
            | SeaError::RateLimited { retry_after_s, .. } => Some(*retry_after_s),
            SeaError::NotReady(_) => Some(1),
            _ => None,
        }
    }

    /// Wraps an ONNX Runtime (or other library) failure as an internal error.
    pub fn internal(e: impl std::fmt::Display) -> Self {
        SeaError::Internal(e.to_string())
    }
}

/// Result with [`SeaError`].
pub type Result<T, E = SeaError> = std::result::Result<T, E>;
