//! docs/openapi.json is the document the code generates (regenerate with
//! `cargo run -- openapi > docs/openapi.json`), the server serves it at /openapi.json, and
//! every operation it documents is a route the router answers (schemathesis against the
//! live server: tests/python/test_openapi.py).

use crate::common;

#[test]
fn committed_document_is_current() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi.json");
    let committed = std::fs::read_to_string(&path).unwrap();
    assert!(
        committed == sea_serve::api::native::openapi::document_json(),
        "docs/openapi.json is stale: run `cargo run -- openapi > docs/openapi.json`"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_document_matches_the_router() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let doc = common::get_json(&c, format!("{base}/openapi.json")).await;
    let committed: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(doc, committed, "the served document is the committed one");
    // Every documented operation is routed: the router's own 404 (no route, empty body) and
    // 405 (wrong method) never answer it; a handler's 404 (`{name}` is no model) does.
    let paths = doc["paths"].as_object().unwrap();
    for (path, ops) in paths {
        for method in ops.as_object().unwrap().keys() {
            let m = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            let r = c.request(m, format!("{base}{path}")).send().await.unwrap();
            let status = r.status().as_u16();
            let body = r.text().await.unwrap();
            let handler_404 = status == 404 && body.contains("\"not_found\"");
            assert!(
                (status != 404 || handler_404) && status != 405,
                "{method} {path} is documented but not routed ({status})"
            );
            assert!(status < 500, "{method} {path}: {status} {body}");
        }
    }
    // The other way: every native and operator route the router registers is documented
    // (read from the router's source; OIP routes follow their own specification, the web
    // page and /openapi.json itself are not API).
    let router = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/server/http.rs"),
    )
    .unwrap();
    let routes: Vec<&str> = router
        .split(".route(")
        .skip(1)
        .filter_map(|r| r.split('"').nth(1))
        .filter(|p| *p != "/openapi.json")
        .collect();
    assert!(routes.len() >= 10, "{routes:?}");
    for path in routes {
        assert!(
            paths.contains_key(path),
            "{path} is routed but not documented"
        );
    }
    let statuses = doc["paths"]["/v1/affordance"]["post"]["responses"]
        .as_object()
        .unwrap();
    for code in ["200", "400", "413", "415", "422", "503", "504"] {
        assert!(statuses.contains_key(code), "{code} undocumented");
    }
    common::stop(server).await;
}
