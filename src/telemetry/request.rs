//! One request as operators follow it: its id (the client's `x-request-id`, or a generated
//! one), what the engine did for it, its count and latency, and its access-log line. Each
//! transport opens a [`RequestScope`] around the call (`server::http` and `server::grpc` in
//! their layers) and ends it with [`finish`]; the engine records into the current scope
//! ([`record_served`]); error bodies read the id ([`current_id`]).

use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The header (and gRPC metadata key) carrying the request id, both ways.
pub const REQUEST_ID_HEADER: &str = "x-request-id";
/// The longest accepted client id; longer ones are replaced.
pub const MAX_REQUEST_ID_LEN: usize = 128;

tokio::task_local! {
    static CURRENT: Arc<RequestScope>;
}

/// What the engine did for the request's images.
#[derive(Debug, Clone, Default)]
pub struct Served {
    pub model: String,
    pub images: usize,
    /// Summed over the request's images.
    pub queue_ms: f64,
    pub inference_ms: f64,
    /// The largest batch one of its images ran in.
    pub batch_size: usize,
}

/// One request in flight.
#[derive(Debug)]
pub struct RequestScope {
    pub id: String,
    /// The transport it came on (`http`, `oip-http`, `grpc`, `oip-grpc`, `ros2`).
    pub transport: &'static str,
    /// When the transport's layer first saw the request: a client's time budget runs from
    /// here (not from when its handler got to it).
    pub arrived: Instant,
    served: Mutex<Served>,
    /// The caller's key name, once its key was checked.
    caller: std::sync::OnceLock<Arc<str>>,
}

impl RequestScope {
    /// A scope with the client's id when it is acceptable (1..=128 characters of
    /// `A-Z a-z 0-9 - _ . : / + =`), else a generated one (a UUID v4).
    pub fn new(transport: &'static str, client_id: Option<&[u8]>) -> Arc<RequestScope> {
        let id = client_id
            .filter(|v| acceptable(v))
            .and_then(|v| std::str::from_utf8(v).ok())
            .map_or_else(|| uuid::Uuid::new_v4().to_string(), str::to_string);
        Arc::new(RequestScope {
            id,
            transport,
            arrived: Instant::now(),
            served: Mutex::new(Served::default()),
            caller: std::sync::OnceLock::new(),
        })
    }

    /// Runs `f` with this scope current.
    pub async fn run<F: Future>(self: Arc<Self>, f: F) -> F::Output {
        CURRENT.scope(self, f).await
    }

    /// What was recorded so far.
    pub fn served(&self) -> Served {
        self.served.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

fn acceptable(v: &[u8]) -> bool {
    (1..=MAX_REQUEST_ID_LEN).contains(&v.len())
        && v.iter()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:/+=".contains(b))
}

/// The current request's scope (inside a transport's).
pub fn current() -> Option<Arc<RequestScope>> {
    CURRENT.try_with(Arc::clone).ok()
}

/// The current request's id (inside a transport's scope).
pub fn current_id() -> Option<String> {
    CURRENT.try_with(|s| s.id.clone()).ok()
}

/// Where the current request comes from: its id, transport and caller (a recorder's
/// facts; none outside a request).
pub fn current_origin() -> Option<(String, &'static str, Option<Arc<str>>)> {
    CURRENT
        .try_with(|s| (s.id.clone(), s.transport, s.caller.get().cloned()))
        .ok()
}

/// When the current request arrived (now, outside a request).
pub fn arrived() -> Instant {
    CURRENT
        .try_with(|s| s.arrived)
        .unwrap_or_else(|_| Instant::now())
}

/// Records the caller's key name on the current request and its span (`caller`); the key
/// itself is never recorded.
pub fn record_caller(name: Arc<str>) {
    tracing::Span::current().record("caller", &*name);
    let _ = CURRENT.try_with(|s| s.caller.set(name));
}

/// Records one image answered by the engine for the current request (no-op outside one).
pub fn record_served(model: &str, queue_ms: f64, inference_ms: f64, batch_size: usize) {
    let _ = CURRENT.try_with(|s| {
        if let Ok(mut served) = s.served.lock() {
            if served.model.is_empty() {
                served.model = model.to_string();
            }
            served.images += 1;
            served.queue_ms += queue_ms;
            served.inference_ms += inference_ms;
            served.batch_size = served.batch_size.max(batch_size);
        }
    });
}

/// The access-log line's facts besides the scope.
#[derive(Debug)]
pub struct Access<'a> {
    pub transport: &'static str,
    pub route: &'a str,
    pub status: &'a str,
    pub latency: Duration,
    pub client: Option<SocketAddr>,
    pub bytes_in: Option<u64>,
    pub bytes_out: Option<u64>,
}

/// Which requests get an access-log line (`--access-log`, `--access-log-probes`).
#[derive(Debug, Clone, Copy, Default)]
pub struct AccessLog {
    pub on: bool,
    pub probes: bool,
}

/// The end of one request, on any transport: its count and latency by route and status,
/// and its access-log line (in `span`) when `log` asks for one.
pub fn finish(
    metrics: &super::Metrics,
    log: AccessLog,
    scope: &RequestScope,
    span: &tracing::Span,
    a: &Access<'_>,
) {
    metrics.record_request(a.route, a.status, a.latency);
    if log.on && (log.probes || !is_probe(a.route)) {
        span.in_scope(|| log_access(scope, a));
    }
}

/// Writes the request's access-log line (target `sea_serve::access`, level info).
fn log_access(scope: &RequestScope, a: &Access<'_>) {
    let served = scope.served();
    tracing::info!(
        target: "sea_serve::access",
        request_id = %scope.id,
        trace_id = %super::traces::current_trace_id().unwrap_or_default(),
        transport = a.transport,
        route = a.route,
        status = a.status,
        latency_ms = a.latency.as_secs_f64() * 1e3,
        queue_ms = served.queue_ms,
        inference_ms = served.inference_ms,
        batch_size = served.batch_size,
        images = served.images,
        bytes_in = a.bytes_in,
        bytes_out = a.bytes_out,
        client = a.client.map(|c| c.to_string()),
        caller = scope.caller.get().map(|c| &**c),
        model = served.model,
        "request"
    );
}

/// Whether a route is a probe (health, readiness, metrics), left out of the access log
/// unless asked for.
pub fn is_probe(route: &str) -> bool {
    matches!(
        route,
        "/healthz" | "/readyz" | "/metrics" | "/v2/health/live" | "/v2/health/ready"
    ) || route.starts_with("grpc:Check")
        || route.starts_with("grpc:Watch")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_ids_are_kept_when_acceptable_and_replaced_otherwise() {
        assert_eq!(
            RequestScope::new("http", Some(b"abc-123_x.y:z")).id,
            "abc-123_x.y:z"
        );
        let long = [b'a'; MAX_REQUEST_ID_LEN + 1];
        for bad in [&long[..], b"", b"has space", b"semi;colon", "é".as_bytes()] {
            let id = RequestScope::new("http", Some(bad)).id.clone();
            assert_eq!(id.len(), 36, "{bad:?} gave {id}");
        }
        assert_ne!(
            RequestScope::new("http", None).id,
            RequestScope::new("http", None).id
        );
    }
}
