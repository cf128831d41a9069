//! The gRPC server: tonic's builder with the model services behind the keys (each method's
//! scope), health for every service, reflection (`v1` and `v1alpha`, for older tools), and the observing layer
//! (request id, trace span, metrics keyed by method, access log).

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http_body::{Body, Frame};
use tokio_util::sync::CancellationToken;
use tonic_health::server::HealthReporter;
use tower::{Layer, Service};
use tracing::Instrument as _;

use super::listener::{Conn, ConnInfo};
use crate::api::auth::{PriorityCeiling, Scope};
use crate::api::edge::grpc::{scope_of, status_of};
use crate::api::edge::held::{self, HeldBody};
use crate::api::fair::StreamClient;
use crate::api::native::grpc::{AffordanceService, pb};
use crate::api::oip::grpc::{InferenceService, pb as oip_pb};
use crate::api::state::AppState;
use crate::telemetry::Metrics;
use crate::telemetry::request::{self, Access, AccessLog, REQUEST_ID_HEADER, RequestScope};
use crate::telemetry::traces;

/// Services whose methods get their own metric label (anything else is `grpc:unknown`).
const SERVICES: [&str; 5] = [
    "sea.v1.Affordance",
    "inference.GRPCInferenceService",
    "grpc.health.v1.Health",
    "grpc.reflection.v1.ServerReflection",
    "grpc.reflection.v1alpha.ServerReflection",
];

/// Health service names reported: the server as a whole and each model service.
const HEALTH_SERVICES: [&str; 3] = ["", "sea.v1.Affordance", "inference.GRPCInferenceService"];

/// gRPC settings from the flags.
#[derive(Debug, Clone, Copy)]
pub struct GrpcConfig {
    pub max_message_bytes: usize,
    pub stream_max_inflight: usize,
    /// A unary call (reading its message included) must finish within it.
    pub call_timeout: Duration,
    pub keepalive_interval: Option<Duration>,
    pub keepalive_timeout: Duration,
}

/// Reports every health service as serving or not.
pub async fn set_health(reporter: &HealthReporter, serving: bool) {
    let status = if serving {
        tonic_health::ServingStatus::Serving
    } else {
        tonic_health::ServingStatus::NotServing
    };
    for name in HEALTH_SERVICES {
        reporter.set_service_status(name, status).await;
    }
}

fn reflection() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
}

/// The gRPC server on `incoming` until `stop` (to run as a `Transport`), and its health
/// reporter (not serving yet).
pub async fn serve(
    cfg: GrpcConfig,
    state: Arc<AppState>,
    incoming: impl futures::Stream<Item = std::io::Result<Conn>> + Send + 'static,
    stop: CancellationToken,
) -> anyhow::Result<(
    HealthReporter,
    impl Future<Output = Result<(), tonic::transport::Error>> + Send + 'static,
)> {
    let (health, health_service) = tonic_health::server::health_reporter();
    set_health(&health, false).await;
    let max = cfg.max_message_bytes;
    let native = pb::affordance_server::AffordanceServer::new(AffordanceService::new(
        state.clone(),
        cfg.stream_max_inflight,
    ))
    .max_decoding_message_size(max)
    .max_encoding_message_size(max);
    let oip = oip_pb::grpc_inference_service_server::GrpcInferenceServiceServer::new(
        InferenceService::new(state.clone()),
    )
    .max_decoding_message_size(max)
    .max_encoding_message_size(max);
    let router = tonic::transport::Server::builder()
        // Streams are bounded by keepalive and their in-flight window instead.
        .timeout(cfg.call_timeout)
        .http2_keepalive_interval(cfg.keepalive_interval)
        .http2_keepalive_timeout(Some(cfg.keepalive_timeout))
        .layer(ObserveLayer {
            metrics: state.metrics.clone(),
            access_log: state.edge.access_log,
        })
        // Inside the observing layer, so a refusal is counted and logged with the request.
        .layer(KeysLayer {
            state: state.clone(),
        })
        .add_service(health_service)
        .add_service(reflection().build_v1()?)
        .add_service(reflection().build_v1alpha()?)
        .add_service(native)
        .add_service(oip);
    Ok((
        health,
        router.serve_with_incoming_shutdown(incoming, stop.cancelled_owned()),
    ))
}

/// The method whose frames count one by one against the caller's rate.
const STREAM_PATH: &str = "/sea.v1.Affordance/PredictStream";

/// Every call's key, checked for the scope its method needs ([`scope_of`]: health and
/// reflection stay open), then, for `predict` calls, the caller's fair share (a unary call
/// holds its slot until answered; a stream's frames are admitted one by one); a refusal is
/// answered here, in gRPC's shape.
#[derive(Clone)]
struct KeysLayer {
    state: Arc<AppState>,
}

impl<S> Layer<S> for KeysLayer {
    type Service = KeysService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        KeysService {
            inner,
            state: self.state.clone(),
        }
    }
}

#[derive(Clone)]
struct KeysService<S> {
    inner: S,
    state: Arc<AppState>,
}

impl<S, B, R> Service<axum::http::Request<B>> for KeysService<S>
where
    S: Service<axum::http::Request<B>, Response = axum::http::Response<R>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
    R: Default,
{
    type Response = axum::http::Response<R>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: axum::http::Request<B>) -> Self::Future {
        let scope = scope_of(req.uri().path());
        let authorization = req
            .headers()
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .map(str::to_owned);
        let certificate = req
            .extensions()
            .get::<ConnInfo>()
            .and_then(|c| c.certificate.clone());
        let keys = self.state.edge.keys.clone();
        // The service driven ready is the one to call (tower's clone-and-swap).
        let fresh = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, fresh);
        let peer = req
            .extensions()
            .get::<ConnInfo>()
            .and_then(|c| c.remote_addr)
            .map(|a| a.ip());
        let stream = req.uri().path() == STREAM_PATH;
        let state = self.state.clone();
        let mut req = req;
        // Checked in the future, which runs inside the request's scope and span.
        Box::pin(async move {
            let Some(scope) = scope else {
                return inner.call(req).await;
            };
            let caller = match keys.check(authorization.as_deref(), certificate.as_ref(), scope) {
                Ok(c) => c,
                Err(e) => return Ok(status_of(e).into_http()),
            };
            let client = AppState::client(caller.as_ref(), peer);
            if scope != Scope::Predict {
                return inner.call(req).await;
            }
            if let Some(c) = caller.and_then(|c| c.priority) {
                req.extensions_mut().insert(PriorityCeiling(c));
            }
            if stream {
                // A stream holds one slot for its life; its frames count one by one against
                // the rate (`predict_stream`).
                if let Some((client, limits)) = client {
                    let slot = match state.fair.hold(&client, limits) {
                        Ok(slot) => Arc::new(slot),
                        Err(e) => return Ok(status_of(e).into_http()),
                    };
                    req.extensions_mut().insert(StreamClient {
                        client,
                        limits,
                        slot,
                    });
                }
                return inner.call(req).await;
            }
            let _slot = match state.admit(client.as_ref()) {
                Ok(slot) => slot,
                Err(e) => return Ok(status_of(e).into_http()),
            };
            inner.call(req).await
        })
    }
}

/// The metric label of a gRPC path (`/sea.v1.Affordance/Predict` → `grpc:Predict`).
fn route_label(path: &str) -> String {
    let mut parts = path.trim_start_matches('/').splitn(2, '/');
    match (parts.next(), parts.next()) {
        (Some(service), Some(method)) if SERVICES.contains(&service) => format!("grpc:{method}"),
        _ => "grpc:unknown".to_string(),
    }
}

/// The label of a `grpc-status` value (`OK`, `InvalidArgument`, ...).
fn status_label(code: &[u8]) -> String {
    let n = std::str::from_utf8(code)
        .ok()
        .and_then(|s| s.parse::<i32>().ok());
    match n {
        Some(0) => "OK".to_string(),
        Some(n) => format!("{:?}", tonic::Code::from(n)),
        None => "Unknown".to_string(),
    }
}

/// Every call: its request id (the client's `x-request-id` metadata or a new one, returned
/// in the response headers), its trace span (continuing the client's `traceparent`), its
/// count and latency by method and final status (from the headers of a trailers-only
/// answer, or from the trailers) until the answer is complete, and its access-log line; a
/// stream counts once, when it ends. An answer holding memory keeps it until it has been
/// sent (`api::edge::held`).
#[derive(Clone)]
struct ObserveLayer {
    metrics: Arc<Metrics>,
    access_log: AccessLog,
}

impl<S> Layer<S> for ObserveLayer {
    type Service = ObserveService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        ObserveService {
            inner,
            layer: self.clone(),
        }
    }
}

#[derive(Clone)]
struct ObserveService<S> {
    inner: S,
    layer: ObserveLayer,
}

impl<S, B, R> Service<axum::http::Request<B>> for ObserveService<S>
where
    S: Service<axum::http::Request<B>, Response = axum::http::Response<R>>,
    S::Future: Send + 'static,
{
    type Response = axum::http::Response<MeteredBody<HeldBody<R>>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: axum::http::Request<B>) -> Self::Future {
        let route = route_label(req.uri().path());
        let started = Instant::now();
        let layer = self.layer.clone();
        let headers = req.headers();
        let transport = if req.uri().path().starts_with("/inference.") {
            "oip-grpc"
        } else {
            "grpc"
        };
        let scope = RequestScope::new(
            transport,
            headers.get(REQUEST_ID_HEADER).map(|v| v.as_bytes()),
        );
        let span = tracing::info_span!(
            "request",
            otel.name = %req.uri().path().trim_start_matches('/'),
            otel.kind = "server",
            rpc.system = "grpc",
            rpc.method = %route,
            request_id = %scope.id,
            caller = tracing::field::Empty,
            rpc.grpc.status = tracing::field::Empty,
            model = tracing::field::Empty,
            image.width = tracing::field::Empty,
            image.height = tracing::field::Empty,
            top_k = tracing::field::Empty,
            priority = tracing::field::Empty,
        );
        traces::continue_trace(&span, headers);
        let client = req
            .extensions()
            .get::<ConnInfo>()
            .and_then(|c| c.remote_addr);
        let answer = scope
            .clone()
            .run(self.inner.call(req).instrument(span.clone()));
        Box::pin(async move {
            let mut resp = answer.await?;
            if let Ok(v) = axum::http::HeaderValue::from_str(&scope.id) {
                resp.headers_mut().insert(REQUEST_ID_HEADER, v);
            }
            let status = resp
                .headers()
                .get("grpc-status")
                .map(|v| status_label(v.as_bytes()));
            Ok(held::hold(resp).map(|inner| MeteredBody {
                inner,
                call: Some(Call {
                    layer,
                    route,
                    started,
                    status,
                    scope,
                    span,
                    client,
                }),
            }))
        })
    }
}

struct Call {
    layer: ObserveLayer,
    route: String,
    started: Instant,
    status: Option<String>,
    scope: Arc<RequestScope>,
    span: tracing::Span,
    client: Option<std::net::SocketAddr>,
}

impl Call {
    fn record(self, fallback: &str) {
        let status = self.status.as_deref().unwrap_or(fallback);
        self.span.record("rpc.grpc.status", status);
        let access = Access {
            transport: "grpc",
            route: &self.route,
            status,
            latency: self.started.elapsed(),
            client: self.client,
            bytes_in: None,
            bytes_out: None,
        };
        let layer = &self.layer;
        request::finish(
            &layer.metrics,
            layer.access_log,
            &self.scope,
            &self.span,
            &access,
        );
    }
}

/// A response body that records its call when it ends (or is dropped: a client that left
/// mid-stream counts as `Cancelled`).
pub struct MeteredBody<B> {
    inner: B,
    call: Option<Call>,
}

impl<B: Body + Unpin> Body for MeteredBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<B::Data>, B::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(code) = frame.trailers_ref().and_then(|t| t.get("grpc-status"))
                    && let Some(call) = self.call.as_mut()
                {
                    call.status = Some(status_label(code.as_bytes()));
                }
            }
            Poll::Ready(Some(Err(_))) => {
                if let Some(call) = self.call.take() {
                    call.record("Unknown");
                }
            }
            Poll::Ready(None) => {
                if let Some(call) = self.call.take() {
                    call.record("OK");
                }
            }
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

impl<B> Drop for MeteredBody<B> {
    fn drop(&mut self) {
        if let Some(call) = self.call.take() {
            call.record("Cancelled");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_name_known_methods_only() {
        assert_eq!(route_label("/sea.v1.Affordance/Predict"), "grpc:Predict");
        assert_eq!(
            route_label("/inference.GRPCInferenceService/ModelInfer"),
            "grpc:ModelInfer"
        );
        assert_eq!(route_label("/evil.Service/x"), "grpc:unknown");
        assert_eq!(route_label("garbage"), "grpc:unknown");
        assert_eq!(status_label(b"0"), "OK");
        assert_eq!(status_label(b"3"), "InvalidArgument");
        assert_eq!(status_label(b"x"), "Unknown");
    }
}
