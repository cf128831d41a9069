//! docs/openapi.json is the document the code generates (regenerate with
//! `cargo run -- openapi > docs/openapi.json`), and the server serves it at /openapi.json.
//! (schemathesis against the live server: models/tests/test_openapi.py.)

mod common;

#[test]
fn committed_document_is_current() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi.json");
    let committed = std::fs::read_to_string(&path).unwrap();
    assert!(
        committed == sea_serve::api::openapi::document_json(),
        "docs/openapi.json is stale: run `cargo run -- openapi > docs/openapi.json`"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_document_lists_the_native_routes() {
    let (server, base) = common::start(&[]).await;
    let c = reqwest::Client::new();
    let doc = common::get_json(&c, format!("{base}/openapi.json")).await;
    assert_eq!(
        doc,
        serde_json::to_value(sea_serve::api::openapi::document()).unwrap()
    );
    for path in [
        "/v1/affordance",
        "/v1/model",
        "/admin/reload",
        "/healthz",
        "/readyz",
        "/metrics",
    ] {
        assert!(doc["paths"][path].is_object(), "{path} missing");
    }
    let statuses = doc["paths"]["/v1/affordance"]["post"]["responses"]
        .as_object()
        .unwrap();
    for code in ["200", "400", "413", "415", "422", "503", "504"] {
        assert!(statuses.contains_key(code), "{code} undocumented");
    }
    common::stop(server).await;
}
