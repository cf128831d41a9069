//! One error type for every call: the server's machine code when it gave one, the gRPC
//! status, and how long the server asked the client to wait before retrying.

use std::time::Duration;

/// What went wrong with a call.
#[derive(Debug, Clone, thiserror::Error)]
pub enum Error {
    /// The server (or the transport on its behalf) answered with a failure.
    #[error("{code}: {message}")]
    Status {
        /// The server's machine code (`sea-error-code`), the same string as its HTTP API's.
        code: Code,
        /// The gRPC status code.
        status: tonic::Code,
        message: String,
        /// The wait the server asked for before a retry (`retry-after`), on UNAVAILABLE.
        retry_after: Option<Duration>,
    },
    /// The server is not a sea-serve that speaks `sea.v1`.
    #[error("{0}")]
    Incompatible(String),
    /// The connection could not be set up (address, TLS material, connect).
    #[error("cannot connect: {0}")]
    Connect(String),
    /// A request the client refuses to send (e.g. a raw frame shorter than its size says).
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    /// A heatmap whose bytes do not match its encoding and size.
    #[error("bad heatmap: {0}")]
    Heatmap(String),
}

impl Error {
    /// The server's machine code, or the client-side one ([`Code::Transport`] and friends).
    pub fn code(&self) -> Code {
        match self {
            Error::Status { code, .. } => code.clone(),
            Error::Incompatible(_) => Code::Incompatible,
            Error::Connect(_) => Code::Transport,
            Error::InvalidRequest(_) => Code::InvalidRequest,
            Error::Heatmap(_) => Code::BadHeatmap,
        }
    }

    /// Whether a retry of the same call may succeed (the server was busy or not ready).
    pub fn is_retryable(&self) -> bool {
        matches!(
            self,
            Error::Status {
                status: tonic::Code::Unavailable,
                ..
            }
        )
    }

    pub(crate) fn deadline(message: impl Into<String>) -> Error {
        Error::Status {
            code: Code::DeadlineExceeded,
            status: tonic::Code::DeadlineExceeded,
            message: message.into(),
            retry_after: None,
        }
    }
}

impl From<tonic::Status> for Error {
    fn from(s: tonic::Status) -> Error {
        let meta = |key| s.metadata().get(key).and_then(|v| v.to_str().ok());
        let code = match meta("sea-error-code") {
            Some(c) => Code::parse(c),
            // Not from the server's error table: the transport, a proxy, or the client's
            // own deadline.
            None => match s.code() {
                tonic::Code::DeadlineExceeded => Code::DeadlineExceeded,
                tonic::Code::Unauthenticated => Code::Unauthorized,
                tonic::Code::Unimplemented => Code::Unimplemented,
                _ => Code::Transport,
            },
        };
        let retry_after = meta("retry-after")
            .and_then(|v| v.trim().parse::<f64>().ok())
            .and_then(|s| Duration::try_from_secs_f64(s).ok()); // none if negative or huge
        Error::Status {
            code,
            status: s.code(),
            message: s.message().to_string(),
            retry_after,
        }
    }
}

macro_rules! codes {
    ($($(#[$doc:meta])* $variant:ident = $name:literal => $status:ident,)*) => {
        /// The machine code of a failure: the server's error table (`docs/http-api.md`), and a
        /// few of the client's own. Codes this client does not know yet arrive as
        /// [`Code::Other`].
        #[derive(Debug, Clone, PartialEq, Eq, Hash)]
        #[non_exhaustive]
        pub enum Code {
            $($(#[$doc])* $variant,)*
            /// A code newer than this client.
            Other(String),
        }

        impl Code {
            /// The code's string, as the server writes it.
            pub fn as_str(&self) -> &str {
                match self {
                    $(Code::$variant => $name,)*
                    Code::Other(s) => s,
                }
            }

            /// The code named `s` ([`Code::Other`] when unknown).
            pub fn parse(s: &str) -> Code {
                match s {
                    $($name => Code::$variant,)*
                    _ => Code::Other(s.to_string()),
                }
            }

            /// The gRPC status the server answers this code with on a unary call (a stream
            /// frame's error carries only the code); `Unknown` for a code newer than this client.
            pub fn status(&self) -> tonic::Code {
                match self {
                    $(Code::$variant => tonic::Code::$status,)*
                    Code::Other(_) => tonic::Code::Unknown,
                }
            }
        }
    };
}

codes! {
    UndecodableImage = "undecodable_image" => InvalidArgument,
    BadRequest = "bad_request" => InvalidArgument,
    TooLarge = "too_large" => ResourceExhausted,
    UnsupportedMediaType = "unsupported_media_type" => InvalidArgument,
    InvalidOptions = "invalid_options" => InvalidArgument,
    UnknownLabel = "unknown_label" => InvalidArgument,
    UnknownPair = "unknown_pair" => InvalidArgument,
    InvalidText = "invalid_text" => InvalidArgument,
    UnknownWords = "unknown_words" => InvalidArgument,
    NoTextEncoder = "no_text_encoder" => FailedPrecondition,
    /// The queue is full: retry after `retry_after`.
    Overloaded = "overloaded" => Unavailable,
    /// The memory budget is spent: retry after `retry_after`.
    OverBudget = "over_budget" => Unavailable,
    /// Over this client's rate or requests in flight: retry after `retry_after`.
    RateLimited = "rate_limited" => ResourceExhausted,
    NotReady = "not_ready" => Unavailable,
    DeadlineExceeded = "deadline_exceeded" => DeadlineExceeded,
    /// A frame older than its `max_age` when a model thread took it.
    Stale = "stale" => DeadlineExceeded,
    /// A `latest_only` frame replaced this one in the queue.
    Superseded = "superseded" => Aborted,
    RequestTimeout = "request_timeout" => DeadlineExceeded,
    NotFound = "not_found" => NotFound,
    ModelControlDisabled = "model_control_disabled" => FailedPrecondition,
    Unauthorized = "unauthorized" => Unauthenticated,
    Forbidden = "forbidden" => PermissionDenied,
    BadBundle = "bad_bundle" => FailedPrecondition,
    RuntimeUnavailable = "runtime_unavailable" => Internal,
    InferenceFailed = "inference_failed" => Internal,
    Internal = "internal" => Internal,
    /// Client side: no server code (connection, proxy or protocol failure).
    Transport = "transport" => Unavailable,
    /// Client side: the server does not offer the method (an older server).
    Unimplemented = "unimplemented" => Unimplemented,
    /// Client side: the server does not speak `sea.v1`.
    Incompatible = "incompatible" => FailedPrecondition,
    /// Client side: see [`Error::InvalidRequest`].
    InvalidRequest = "invalid_request" => InvalidArgument,
    /// Client side: see [`Error::Heatmap`].
    BadHeatmap = "bad_heatmap" => DataLoss,
}

impl std::fmt::Display for Code {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}
