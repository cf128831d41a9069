//! The gRPC edge shared by every gRPC service (native `sea.v1`, OIP): the one gRPC mapping
//! of [`SeaError`] ([`status_of`]), the client's time budget from `grpc-timeout`
//! ([`client_budget`]), and the API key check.

use std::time::Duration;

use tonic::Status;
use tonic::metadata::MetadataMap;

use crate::api::auth::ApiKey;
use crate::error::SeaError;

/// The gRPC status of each error.
pub fn status_of(e: SeaError) -> Status {
    let msg = e.to_string();
    match e {
        SeaError::BadImage(_)
        | SeaError::BadRequest(_)
        | SeaError::BadOptions(_)
        | SeaError::UnknownLabel(_)
        | SeaError::UnknownPair(_)
        | SeaError::BadText(_)
        | SeaError::UnknownWords(_)
        | SeaError::UnsupportedMediaType(_) => Status::invalid_argument(msg),
        SeaError::NoTextEncoder(_) => Status::failed_precondition(msg),
        SeaError::TooLarge(_) => Status::resource_exhausted(msg),
        SeaError::Overloaded { .. } | SeaError::OverBudget { .. } | SeaError::NotReady(_) => {
            Status::unavailable(msg)
        }
        SeaError::DeadlineExceeded { .. } | SeaError::Stale { .. } | SeaError::ReadTimeout(_) => {
            Status::deadline_exceeded(msg)
        }
        SeaError::Superseded => Status::aborted(msg),
        SeaError::NotFound(_) => Status::not_found(msg),
        SeaError::ModelControl(_) => Status::failed_precondition(msg),
        SeaError::Unauthorized(_) => Status::unauthenticated(msg),
        SeaError::Bundle(_) => Status::failed_precondition(msg),
        SeaError::Runtime(_) | SeaError::InferenceFailed(_) | SeaError::Internal(_) => {
            Status::internal(msg)
        }
    }
}

/// The status label a result is counted under (`OK`, `InvalidArgument`, ...).
pub fn code_label<T>(result: &Result<T, SeaError>) -> String {
    match result {
        Ok(_) => "OK".to_string(),
        Err(e) => format!("{:?}", status_of(e.clone()).code()),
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

/// The interceptor of the model services: the `authorization` metadata must carry the key.
pub fn require_key(
    key: ApiKey,
) -> impl Fn(tonic::Request<()>) -> Result<tonic::Request<()>, Status> + Clone {
    move |req| {
        let auth = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        key.check(auth).map(|()| req).map_err(status_of)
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
}
