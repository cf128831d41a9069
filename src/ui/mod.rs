//! The web page a person looks at (`GET /`): an image in, the explanation drawn over it,
//! intent queries, the model card; and the API docs (`GET /docs`, Swagger UI over
//! `/openapi.json`). Plain HTML, CSS and JavaScript compiled into the binary: no build step,
//! no request outside the server's origin. `--ui false` turns both off.
//!
//! The page holds no data, so it is served without the API key (a browser cannot attach a
//! bearer token to a navigation); every call it makes carries the key the person enters.

use axum::Router;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use utoipa_swagger_ui::{Config, SwaggerUi};

const INDEX: &str = include_str!("assets/index.html");
const SCRIPT: &str = include_str!("assets/app.js");
const STYLE: &str = include_str!("assets/style.css");

/// `/`, its script and style sheet, and `/docs`.
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    let docs =
        SwaggerUi::new("/docs").config(Config::from("/openapi.json").try_it_out_enabled(true));
    Router::new()
        .route("/", get(|| asset(INDEX, "text/html; charset=utf-8")))
        .route(
            "/ui/app.js",
            get(|| asset(SCRIPT, "text/javascript; charset=utf-8")),
        )
        .route(
            "/ui/style.css",
            get(|| asset(STYLE, "text/css; charset=utf-8")),
        )
        .merge(docs)
}

async fn asset(body: &'static str, content_type: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
            // Nothing on the page may load from, or send to, another origin.
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob: mediastream:",
            ),
        ],
        body,
    )
}
