//! The gRPC edge shared by every gRPC service (native `sea.v1`, OIP): the one gRPC mapping
//! of [`SeaError`] ([`status_of`]), the client's time budget from `grpc-timeout`
//! ([`client_budget`]), and the scope each method needs ([`scope_of`]).

use std::time::Duration;

use tonic::metadata::{MetadataMap, MetadataValue};
use tonic::{Code, Status};

use crate::api::auth::Scope;
use crate::error::SeaError;

/// The gRPC status of each error, with its machine code in `sea-error-code` metadata and,
/// when it is worth retrying, the wait in `retry-after` (seconds, as HTTP's header).
pub fn status_of(e: SeaError) -> Status {
    let mut metadata = MetadataMap::new();
    metadata.insert("sea-error-code", MetadataValue::from_static(e.code()));
    if let Some(s) = e.retry_after_s() {
        metadata.insert("retry-after", MetadataValue::from(s));
    }
    let status = code_of(&e);
    Status::with_metadata(status, e.to_string(), metadata)
}

/// The gRPC code of each error.
fn code_of(e: &SeaError) -> Code {
    match e {
        SeaError::BadImage(_)
        | SeaError::BadRequest(_)
        | SeaError::BadOptions(_)
        | SeaError::UnknownLabel(_)
        | SeaError::UnknownPair(_)
        | SeaError::BadText(_)
        | SeaError::UnknownWords(_)
        | SeaError::UnsupportedMediaType(_) => Code::InvalidArgument,
        SeaError::NoTextEncoder(_) => Code::FailedPrecondition,
        SeaError::TooLarge(_) | SeaError::RateLimited { .. } => Code::ResourceExhausted,
        SeaError::Overloaded { .. } | SeaError::OverBudget { .. } | SeaError::NotReady(_) => {
            Code::Unavailable
        }
        SeaError::DeadlineExceeded { .. } | SeaError::Stale { .. } | SeaError::ReadTimeout(_) => {
            Code::DeadlineExceeded
        }
        SeaError::Superseded => Code::Aborted,
        SeaError::NotFound(_) => Code::NotFound,
        SeaError::ModelControl(_) => Code::FailedPrecondition,
        SeaError::Unauthorized(_) => Code::Unauthenticated,
        SeaError::Forbidden(_) => Code::PermissionDenied,
        SeaError::Bundle(_) => Code::FailedPrecondition,
        SeaError::Runtime(_) | SeaError::InferenceFailed(_) | SeaError::Internal(_) => {
            Code::Internal
        }
    }
}

/// The status label a result is counted under (`OK`, `InvalidArgument`, ...).
pub fn code_label<T>(result: &Result<T, SeaError>) -> String {
    match result {
        Ok(_) => "OK".to_string(),
        Err(e) => format!("{:?}", code_of(e)),
    }
}

/// The client's time budget (`grpc-timeout`), for [`crate::engine::Engine::deadline`].
pub fn client_budget(metadata: &MetadataMap) -> Option<Duration> {
    metadata
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

/// Parses a `grpc-timeout` value ("100m", "2S", ...).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    let (num, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = num.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The scope a gRPC method (`/package.Service/Method`) needs; none for health and
/// reflection, which stay open for probes and tools.
pub fn scope_of(path: &str) -> Option<Scope> {
    let mut parts = path.trim_start_matches('/').splitn(2, '/');
    match (
        parts.next().unwrap_or_default(),
        parts.next().unwrap_or_default(),
    ) {
        (
            "grpc.health.v1.Health"
            | "grpc.reflection.v1.ServerReflection"
            | "grpc.reflection.v1alpha.ServerReflection",
            _,
        ) => None,
        ("inference.GRPCInferenceService", method) if method.starts_with("Repository") => {
            Some(Scope::Models)
        }
        _ => Some(Scope::Predict),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_units() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse_grpc_timeout("x"), None);
        assert_eq!(parse_grpc_timeout(""), None);
    }

    #[test]
    fn methods_need_their_scope() {
        let oip = "/inference.GRPCInferenceService";
        assert_eq!(scope_of("/sea.v1.Affordance/Predict"), Some(Scope::Predict));
        assert_eq!(scope_of(&format!("{oip}/ModelInfer")), Some(Scope::Predict));
        assert_eq!(
            scope_of(&format!("{oip}/RepositoryModelLoad")),
            Some(Scope::Models)
        );
        assert_eq!(
            scope_of(&format!("{oip}/RepositoryIndex")),
            Some(Scope::Models)
        );
        assert_eq!(scope_of("/grpc.health.v1.Health/Watch"), None);
        assert_eq!(
            scope_of("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"),
            None
        );
        assert_eq!(scope_of("/unknown.Service/X"), Some(Scope::Predict));
    }
}
