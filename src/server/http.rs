//! The HTTP router of one listener and its middleware, in the order a request meets them:
//! CORS → `Connection: close` while draining → `observe` (request id, trace span, metrics
//! by matched route, access log) → API key (protected routes) → handler.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use axum::body::HttpBody as _;
use axum::extract::{ConnectInfo, MatchedPath, Request, State};
use axum::http::{HeaderName, HeaderValue, Method, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tower_http::cors::{AllowOrigin, Any, CorsLayer};
use tracing::Instrument as _;

use crate::api::auth::{ClientCertificate, PriorityCeiling, Scope};
use crate::api::edge::held;
use crate::api::edge::http::DEADLINE_HEADER;
use crate::api::native::openapi;
use crate::api::state::AppState;
use crate::api::{admin, native, oip};
use crate::telemetry::request::{self, Access, REQUEST_ID_HEADER, RequestScope};
use crate::telemetry::traces;
use crate::ui;

/// Which routes a listener serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// Everything (no separate admin address).
    All,
    /// The API without `/admin/*`.
    Public,
    /// `/admin/*` with the probes and metrics.
    Admin,
}

/// The router over shared state: predict and model routes behind a key with the `predict`
/// scope, admin and repository control behind `models`, /metrics behind `metrics` when
/// protected; /healthz, /readyz (and /metrics unless protected) open for probes; optional
/// CORS. Without keys everything is open.
pub fn router(state: Arc<AppState>, surface: Surface) -> Router {
    let mut predict = Router::new();
    if surface != Surface::Admin {
        predict = predict
            .route("/v1/affordance", post(native::http::affordance))
            .route("/v1/model", get(native::http::model_info))
            .route("/v1/models", get(native::http::list_models))
            .route("/v1/server", get(native::http::server_info))
            .route("/v1/models/{name}", get(native::http::named_model_info))
            .route(
                "/v1/models/{name}/versions/{version}",
                get(native::http::version_model_info),
            )
            .route(
                "/v1/models/{name}/affordance",
                post(native::http::model_affordance),
            )
            .route("/v1/models/{name}/samples", get(native::samples::list))
            .route(
                "/v1/models/{name}/samples/{index}",
                get(native::samples::image),
            )
            .route(
                "/v1/models/{name}/versions/{version}/samples",
                get(native::samples::version_list),
            )
            .route(
                "/v1/models/{name}/versions/{version}/samples/{index}",
                get(native::samples::version_image),
            )
            .route(
                "/v1/models/{name}/versions/{version}/affordance",
                post(native::http::version_affordance),
            )
            .merge(oip::rest::protected_routes());
    }
    let mut models = Router::new();
    if surface != Surface::Public {
        models = models
            .route("/admin/reload", post(admin::reload))
            .merge(oip::rest::repository_routes());
    }
    let mut open = Router::new()
        .route("/healthz", get(admin::healthz))
        .route("/openapi.json", get(|| async { Json(openapi::document()) }))
        .route("/readyz", get(admin::readyz));
    if surface != Surface::Admin {
        open = open.merge(oip::rest::open_routes());
    }
    if state.edge.ui && surface != Surface::Admin {
        open = open.merge(ui::routes());
    }
    let mut metrics = Router::new();
    if state.edge.protect_metrics {
        metrics = metrics.route("/metrics", get(admin::metrics));
    } else {
        open = open.route("/metrics", get(admin::metrics));
    }
    // (axum refuses a route layer on a router without routes: this surface may have none.)
    let needs = |routes: Router<Arc<AppState>>, scope: Scope| match routes.has_routes() {
        true => routes.route_layer(middleware::from_fn_with_state(
            (state.clone(), scope),
            require_key,
        )),
        false => routes,
    };
    let app = needs(predict, Scope::Predict)
        .merge(needs(models, Scope::Models))
        .merge(needs(metrics, Scope::Metrics))
        .merge(open)
        // A route layer: only matched routes are counted (no label per unknown path).
        .route_layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(middleware::map_response_with_state(
            state.clone(),
            close_when_draining,
        ))
        .with_state(state.clone());
    match cors(&state.edge.cors_origins) {
        Some(layer) => app.layer(layer),
        None => app,
    }
}

/// Every matched request: its id (the client's `x-request-id` or a new one, returned on
/// the answer), its trace span (continuing the client's `traceparent`), its count and
/// latency by route and status, and its access-log line; an answer holding memory keeps it
/// until it has been sent (`api::edge::held`).
async fn observe(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_default();
    let headers = req.headers();
    let transport = if req.uri().path().starts_with("/v2/") {
        "oip-http"
    } else {
        "http"
    };
    let scope = RequestScope::new(
        transport,
        headers.get(REQUEST_ID_HEADER).map(|v| v.as_bytes()),
    );
    let bytes_in = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    let span = tracing::info_span!(
        "request",
        otel.name = %format!("{} {route}", req.method()),
        otel.kind = "server",
        http.request.method = %req.method(),
        http.route = %route,
        request_id = %scope.id,
        caller = tracing::field::Empty,
        http.response.status_code = tracing::field::Empty,
        model = tracing::field::Empty,
        image.width = tracing::field::Empty,
        image.height = tracing::field::Empty,
        top_k = tracing::field::Empty,
        priority = tracing::field::Empty,
        bytes_in,
        bytes_out = tracing::field::Empty,
    );
    traces::continue_trace(&span, headers);
    let client = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0);
    let mut resp = scope
        .clone()
        .run(next.run(req).instrument(span.clone()))
        .await;
    if let Ok(v) = HeaderValue::from_str(&scope.id) {
        resp.headers_mut().insert(REQUEST_ID_HEADER, v);
    }
    let status = resp.status();
    let bytes_out = resp.body().size_hint().exact();
    span.record("http.response.status_code", status.as_u16());
    span.record("bytes_out", bytes_out);
    let access = Access {
        transport: "http",
        route: &route,
        status: status.as_str(),
        latency: started.elapsed(),
        client,
        bytes_in,
        bytes_out,
    };
    request::finish(
        &state.metrics,
        state.edge.access_log,
        &scope,
        &span,
        &access,
    );
    held::hold_http(resp)
}

/// While draining, every answer asks the client to close its connection, so nothing new
/// is sent on a connection that is about to go.
async fn close_when_draining(State(state): State<Arc<AppState>>, mut resp: Response) -> Response {
    if state.is_draining() {
        resp.headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    resp
}

/// The key (or certificate) for the route group's scope, then, on the `predict` routes, the
/// caller's fair share (its slot is held until the handler has answered) and its key's
/// priority ceiling (a request extension).
async fn require_key(
    State((state, scope)): State<(Arc<AppState>, Scope)>,
    mut req: Request,
    next: Next,
) -> Response {
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    let certificate = req.extensions().get::<ClientCertificate>();
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.ip());
    let admitted = state
        .edge
        .keys
        .check(auth, certificate, scope)
        .and_then(|caller| match scope {
            Scope::Predict => {
                let slot = state.admit(AppState::client(caller.as_ref(), peer).as_ref())?;
                Ok((slot, caller.and_then(|c| c.priority)))
            }
            _ => Ok((None, None)),
        });
    match admitted {
        Ok((_slot, ceiling)) => {
            if let Some(c) = ceiling {
                req.extensions_mut().insert(PriorityCeiling(c));
            }
            next.run(req).await
        }
        // Each surface answers in its own error shape.
        Err(e) if req.uri().path().starts_with("/v2/") => oip::rest::OipError(e).into_response(),
        Err(e) => e.into_response(),
    }
}

fn cors(origins: &[String]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    let layer = CorsLayer::new()
        .allow_methods([Method::GET, Method::POST])
        .allow_headers([
            header::CONTENT_TYPE,
            header::AUTHORIZATION,
            HeaderName::from_static(DEADLINE_HEADER),
            HeaderName::from_static(REQUEST_ID_HEADER),
            HeaderName::from_static("traceparent"),
            HeaderName::from_static("tracestate"),
        ])
        .expose_headers([HeaderName::from_static(REQUEST_ID_HEADER)]);
    Some(if origins.iter().any(|o| o == "*") {
        layer.allow_origin(Any)
    } else {
        layer.allow_origin(AllowOrigin::list(
            origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()),
        ))
    })
}
