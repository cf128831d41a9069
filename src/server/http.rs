//! The HTTP router of one listener and its middleware, in the order a request meets them:
//! CORS → `Connection: close` while draining → request metrics (by matched route) → API key
//! (protected routes) → handler.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderName, HeaderValue, Method, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tower_http::cors::{AllowOrigin, Any, CorsLayer};

use crate::api::native::http::DEADLINE_HEADER;
use crate::api::state::AppState;
use crate::api::{admin, native, oip, openapi};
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

/// The router over shared state: predict, model and admin routes behind the optional API
/// key; /healthz, /readyz (and /metrics unless protected) open for probes; optional CORS.
pub fn router(state: Arc<AppState>, surface: Surface) -> Router {
    let mut protected = Router::new();
    if surface != Surface::Admin {
        protected = protected
            .route("/v1/affordance", post(native::http::affordance))
            .route("/v1/model", get(native::http::model_info))
            .merge(oip::rest::protected_routes());
    }
    if surface != Surface::Public {
        protected = protected.route("/admin/reload", post(admin::reload));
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
    if state.edge.protect_metrics {
        protected = protected.route("/metrics", get(admin::metrics));
    } else {
        open = open.route("/metrics", get(admin::metrics));
    }
    let protected =
        protected.route_layer(middleware::from_fn_with_state(state.clone(), require_key));
    let app = protected
        .merge(open)
        // A route layer: only matched routes are counted (no label per unknown path).
        .route_layer(middleware::from_fn_with_state(state.clone(), count_request))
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

/// Counts every answered request by its matched route and status, with its latency.
async fn count_request(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_default();
    let resp = next.run(req).await;
    state
        .metrics
        .record_request(&route, resp.status().as_str(), started);
    resp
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

async fn require_key(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match state.edge.api_key.check(auth) {
        Ok(()) => next.run(req).await,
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
        ]);
    Some(if origins.iter().any(|o| o == "*") {
        layer.allow_origin(Any)
    } else {
        layer.allow_origin(AllowOrigin::list(
            origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()),
        ))
    })
}
