//! Optional API key on predict/model/admin routes and gRPC; probes stay open; CORS.

use crate::common;

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_guards_predictions_and_admin_but_not_probes() {
    let (server, base) = common::start(&[
        "--api-key",
        "s3cret",
        "--cors-origins",
        "https://ops.example",
    ])
    .await;
    let c = common::http();
    let url = format!("{base}/v1/affordance?heatmap=none");
    let img = common::golden_image();
    let post = |auth: Option<&str>| {
        let mut r = c
            .post(&url)
            .header("content-type", "image/jpeg")
            .body(img.clone());
        if let Some(a) = auth {
            r = r.header("authorization", a);
        }
        r.send()
    };
    for (auth, want) in [
        (None, 401),
        (Some("Bearer wrong"), 401),
        (Some("s3cret"), 401),
        (Some("Bearer s3cret"), 200),
    ] {
        let r = post(auth).await.unwrap();
        assert_eq!(r.status(), want, "{auth:?}");
        if want == 401 {
            let v: serde_json::Value = r.json().await.unwrap();
            assert_eq!(v["error"]["code"], "unauthorized");
        }
    }
    assert_eq!(
        c.post(format!("{base}/admin/reload"))
            .send()
            .await
            .unwrap()
            .status(),
        401
    );
    assert_eq!(
        common::get_status(&c, format!("{base}/v1/model")).await,
        401
    );
    for open in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(
            common::get_status(&c, format!("{base}{open}")).await,
            200,
            "{open}"
        );
    }

    // CORS preflight from an allowed origin, and none for another.
    let pre = |origin: &str| {
        c.request(reqwest::Method::OPTIONS, &url)
            .header("origin", origin)
            .header("access-control-request-method", "POST")
            .header(
                "access-control-request-headers",
                "authorization,content-type",
            )
            .send()
    };
    let r = pre("https://ops.example").await.unwrap();
    assert_eq!(
        r.headers().get("access-control-allow-origin").unwrap(),
        "https://ops.example"
    );
    let r = pre("https://evil.example").await.unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());

    // OIP REST: inference and model metadata need the key; its health routes stay open.
    let oip = serde_json::json!({"inputs": [{"name": "image", "shape": [1], "datatype": "BYTES",
        "data": [base64::Engine::encode(&base64::engine::general_purpose::STANDARD, &img)]}]});
    let infer = format!("{base}/v2/models/sea-tiny/infer");
    let r = c.post(&infer).json(&oip).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let v: serde_json::Value = r.json().await.unwrap();
    assert!(v["error"].as_str().unwrap().contains("API key"), "{v}");
    let r = c
        .post(&infer)
        .bearer_auth("s3cret")
        .json(&oip)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/models/sea-tiny")).await,
        401
    );
    for open in ["/v2", "/v2/health/live", "/v2/health/ready"] {
        assert_eq!(
            common::get_status(&c, format!("{base}{open}")).await,
            200,
            "{open}"
        );
    }
    // OIP gRPC: the same key in metadata.
    use sea_serve::api::oip::grpc::pb as oip;
    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(
        common::channel(format!("http://{}", server.grpc_addr)).await,
    );
    let meta = || oip::ModelMetadataRequest {
        name: "sea-tiny".into(),
        version: String::new(),
    };
    let e = o.model_metadata(meta()).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let mut req = tonic::Request::new(meta());
    req.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    assert_eq!(
        o.model_metadata(req).await.unwrap().into_inner().name,
        "sea-tiny"
    );

    // gRPC: the affordance service needs the key in metadata; health stays open.
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let e = g
        .get_model(pb::GetModelRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let mut req = tonic::Request::new(pb::GetModelRequest::default());
    req.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    assert_eq!(
        g.get_model(req).await.unwrap().into_inner().name,
        "sea-tiny"
    );
    let channel = common::channel(server.grpc_addr).await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let s = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    assert_eq!(
        s.into_inner().status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_can_be_protected_too() {
    let (server, base) = common::start(&["--api-key", "k", "--protect-metrics"]).await;
    let c = common::http();
    assert_eq!(common::get_status(&c, format!("{base}/metrics")).await, 401);
    let r = c
        .get(format!("{base}/metrics"))
        .header("authorization", "Bearer k")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    common::stop(server).await;
}
