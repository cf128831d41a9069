//! The OpenAPI 3 document of the native HTTP API, generated from the handlers' and wire
//! types' annotations (utoipa). Served at `/openapi.json`, printed by `sea-serve openapi`,
//! committed as docs/openapi.json (tests/integration/openapi.rs keeps it current). The Open Inference
//! Protocol routes follow their own published specification (docs/oip.md).

use utoipa::OpenApi;

use crate::api::admin::{self, ProbeStatus, ReloadRequest};
use crate::api::edge::http::{ErrorBody, ErrorDetail};

use super::model::{
    GridJson, HeatmapDefaultsJson, LabelJson, ModelJson, PairJson, PreprocessJson, ServingJson,
};
use super::types::{
    AffordanceForm, AffordanceJson, AffordanceOptions, AffordanceResponse, HeatmapEncoding,
    HeatmapJson, HeatmapsParam, ModelRef, NearestJson, Point, PredictionJson, QueryJson, Size,
    TimingMs,
};
use super::{http, samples};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "sea-serve",
        description = "Self-Explainable Affordance inference: one egocentric image in, ranked intentions (captions) with affordance heatmaps out.",
        license(name = "Apache-2.0")
    ),
    paths(
        http::affordance,
        http::model_affordance,
        http::model_info,
        http::named_model_info,
        http::version_model_info,
        http::version_affordance,
        http::list_models,
        http::server_info,
        samples::list,
        samples::version_list,
        samples::image,
        samples::version_image,
        admin::reload,
        admin::healthz,
        admin::readyz,
        admin::metrics
    ),
    components(schemas(
        AffordanceResponse, ModelRef, Size, PredictionJson, HeatmapJson, Point, TimingMs, QueryJson,
        NearestJson,
        HeatmapEncoding, HeatmapsParam, ErrorBody, ErrorDetail, ProbeStatus, AffordanceJson,
        AffordanceForm, AffordanceOptions, ReloadRequest, http::ModelList, http::ServerJson,
        crate::repository::IndexEntry, ModelJson, LabelJson, PairJson, PreprocessJson, GridJson,
        HeatmapDefaultsJson, ServingJson, samples::SampleList, samples::SampleJson
    )),
    tags(
        (name = "affordance", description = "Predictions"),
        (name = "model", description = "The served models"),
        (name = "admin", description = "Hot reload (may live on --admin-addr)"),
        (name = "probes", description = "Health, readiness and metrics")
    )
)]
struct ApiDoc;

/// The document.
pub fn document() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// The document as committed in docs/openapi.json (pretty JSON, trailing newline).
pub fn document_json() -> String {
    let mut s = document()
        .to_pretty_json()
        .expect("serialisable OpenAPI document");
    s.push('\n');
    s
}
