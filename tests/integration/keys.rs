//! Scoped keys (`--api-keys-file`): each scope allowed and refused on HTTP, native gRPC
//! (unary and stream), OIP REST and gRPC (inference and repository control), the admin
//! reload and /metrics; the access log names the caller, never the key; a key removed from
//! the file is refused after SIGHUP on the connections already open, and a broken file keeps
//! the keys in force.

use crate::common::{self, Spawned};

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use sea_serve::api::oip::grpc::pb as oip;
use tonic::Code;

const ROBOT: &str = "Bearer robot-secret";
const OPS: &str = "Bearer ops-secret";

/// A fresh folder for this test's keys file.
fn folder(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("sea-keys-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The keys file: `robot-1` may predict (its key stored as a SHA-256), `ops` may control
/// models and read metrics; `with_robot: false` leaves the robot out.
fn keys_file(with_robot: bool) -> String {
    // sha256("robot-secret")
    let robot = r#"{"name": "robot-1", "scopes": ["predict"],
        "sha256": "c41e0a08575417e41f72da96ada956b482fd9006288ab4d19eabd793548412c5"}"#;
    let ops = r#"{"name": "ops", "key": "ops-secret", "scopes": ["models", "metrics"]}"#;
    let keys = if with_robot {
        format!("{robot}, {ops}")
    } else {
        ops.to_string()
    };
    format!(r#"{{"keys": [{keys}]}}"#)
}

fn with_key<T>(message: T, authorization: &str) -> tonic::Request<T> {
    let mut req = tonic::Request::new(message);
    req.metadata_mut()
        .insert("authorization", authorization.parse().unwrap());
    req
}

/// A request's status and error code (empty on success) with `key`.
async fn status(req: reqwest::RequestBuilder, key: &str) -> (u16, String) {
    let r = req.header("authorization", key).send().await.unwrap();
    let s = r.status().as_u16();
    let v: serde_json::Value = r.json().await.unwrap_or_default();
    let code = v["error"]["code"].as_str().unwrap_or_default().to_string();
    (s, code)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_scope_is_allowed_and_refused_on_every_transport_and_reread_on_sighup() {
    let file = folder("scopes").join("keys.json");
    std::fs::write(&file, keys_file(true)).unwrap();
    let server = Spawned::serve(&[
        "--api-keys-file",
        file.to_str().unwrap(),
        "--protect-metrics",
        "--access-log",
        "true",
    ]);
    server.wait_ready();
    let base = server.base();
    let c = common::http();
    let img = common::golden_image();
    let predict = || {
        c.post(format!("{base}/v1/affordance?heatmap=none"))
            .header("content-type", "image/jpeg")
            .body(img.clone())
    };
    let oip_infer = || {
        use base64::Engine as _;
        let b64 = base64::engine::general_purpose::STANDARD.encode(&img);
        c.post(format!("{base}/v2/models/sea-tiny/infer")).json(
            &serde_json::json!({"inputs": [{"name": "image", "shape": [1],
                "datatype": "BYTES", "data": [b64]}], "outputs": [{"name": "captions"}]}),
        )
    };
    let index = || c.post(format!("{base}/v2/repository/index"));
    let reload = || c.post(format!("{base}/admin/reload"));
    let metrics = || c.get(format!("{base}/metrics"));

    // HTTP and OIP REST: (request, key) → (status, code).
    assert_eq!(status(predict(), ROBOT).await, (200, String::new()));
    assert_eq!(status(predict(), OPS).await, (403, "forbidden".into()));
    assert_eq!(
        status(predict(), "Bearer nobody").await,
        (401, "unauthorized".into())
    );
    assert_eq!(status(oip_infer(), ROBOT).await.0, 200);
    assert_eq!(status(oip_infer(), OPS).await.0, 403);
    assert_eq!(status(index(), ROBOT).await.0, 403);
    assert_eq!(status(index(), OPS).await.0, 200);
    assert_eq!(status(reload(), ROBOT).await, (403, "forbidden".into()));
    assert_eq!(status(metrics(), ROBOT).await.0, 403);
    assert_eq!(status(metrics(), OPS).await.0, 200);
    for open in ["/healthz", "/readyz"] {
        assert_eq!(common::get_status(&c, format!("{base}{open}")).await, 200);
    }

    // gRPC: native unary and stream, OIP inference and repository control; health open.
    let channel = common::channel(format!("127.0.0.1:{}", server.grpc)).await;
    let mut g = AffordanceClient::new(channel.clone());
    let request = || pb::PredictRequest {
        image: img.clone(),
        ..Default::default()
    };
    assert!(g.predict(with_key(request(), ROBOT)).await.is_ok());
    let e = g.predict(with_key(request(), OPS)).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert_eq!(e.metadata().get("sea-error-code").unwrap(), "forbidden");
    let frames = tokio_stream::iter([request()]);
    let mut answers = g
        .predict_stream(with_key(frames, ROBOT))
        .await
        .unwrap()
        .into_inner();
    assert!(answers.message().await.unwrap().is_some());
    let frames = tokio_stream::iter([request()]);
    let e = g.predict_stream(with_key(frames, OPS)).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    let mut o =
        oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(channel.clone());
    assert!(
        o.model_infer(with_key(common::oip_grpc_request(&img), ROBOT))
            .await
            .is_ok()
    );
    let e = o
        .model_infer(with_key(common::oip_grpc_request(&img), OPS))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    let e = o
        .repository_index(with_key(oip::RepositoryIndexRequest::default(), ROBOT))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(
        o.repository_index(with_key(oip::RepositoryIndexRequest::default(), OPS))
            .await
            .is_ok()
    );
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let check = tonic_health::pb::HealthCheckRequest::default();
    assert!(health.check(check.clone()).await.is_ok());

    // The access log names the caller, never the key.
    let line = server.wait_log(0, "robot-1's access-log line", |v| {
        v["fields"]["caller"] == "robot-1"
    });
    assert_eq!(line["target"], "sea_serve::access");
    assert!(!server.log().contains("robot-secret") && !server.log().contains("ops-secret"));

    // The robot's key removed, SIGHUP: refused on the connections already open.
    std::fs::write(&file, keys_file(false)).unwrap();
    let from = server.log_len();
    server.signal(libc::SIGHUP);
    server.wait_log(from, "the keys file re-read", |v| {
        v["fields"]["message"] == "keys file re-read"
    });
    assert_eq!(status(predict(), ROBOT).await, (401, "unauthorized".into()));
    let e = g.predict(with_key(request(), ROBOT)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert_eq!(status(index(), OPS).await.0, 200);

    // A broken file on /admin/reload: reported, and the keys in force stay.
    std::fs::write(&file, "{ not json").unwrap();
    let r = reload().header("authorization", OPS).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    let error = v["keys"]["error"].as_str().unwrap();
    assert!(
        error.contains("keys.json") && error.contains("not a keys file"),
        "{v}"
    );
    assert_eq!(status(index(), OPS).await.0, 200);
    assert_eq!(status(predict(), ROBOT).await.0, 401);
}

#[test]
fn a_broken_keys_file_stops_start_up_with_its_name() {
    let file = folder("broken").join("keys.json");
    std::fs::write(
        &file,
        r#"{"keys": [{"name": "a", "key": "k", "scopes": ["all"]}]}"#,
    )
    .unwrap();
    let out = common::serve_command()
        .args(["--api-keys-file", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("keys.json") && err.contains("not a keys file"),
        "{err}"
    );
}
