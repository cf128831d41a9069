//! Optional API key on predict/model/admin routes (on the main and the admin listener) and
//! on every gRPC model call (native Predict, PredictStream, GetModel; OIP ModelInfer,
//! ModelMetadata); probes stay open; CORS on preflight and on simple requests, for a list of
//! origins and for `*`.

use crate::common;

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use sea_serve::api::oip::grpc::pb as oip;
use tokio_stream::StreamExt;
use tonic::Code;

/// Refused keys: none, a wrong one, the right one without `Bearer`.
const REFUSED: [Option<&str>; 3] = [None, Some("Bearer wrong"), Some("s3cret")];
const GOOD: Option<&str> = Some("Bearer s3cret");

/// `message` as a gRPC request carrying `authorization` metadata (none: no key).
fn with_key<T>(message: T, authorization: Option<&str>) -> tonic::Request<T> {
    let mut req = tonic::Request::new(message);
    if let Some(a) = authorization {
        req.metadata_mut()
            .insert("authorization", a.parse().unwrap());
    }
    req
}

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
    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(
        common::channel(format!("http://{}", server.grpc_addr)).await,
    );
    let meta = || oip::ModelMetadataRequest {
        name: "sea-tiny".into(),
        version: String::new(),
    };
    let e = o.model_metadata(meta()).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let req = with_key(meta(), GOOD);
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
    let req = with_key(pb::GetModelRequest::default(), GOOD);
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
async fn api_key_guards_every_grpc_inference_call() {
    let (server, base) = common::start(&["--api-key", "s3cret"]).await;
    let img = common::golden_image();
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);

    // Native Predict.
    let predict = |id: u64| pb::PredictRequest {
        image: img.clone(),
        top_k: 1,
        frame_id: id,
        ..Default::default()
    };
    for auth in REFUSED {
        let e = g.predict(with_key(predict(0), auth)).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "Predict, {auth:?}: {e}");
    }
    let r = g.predict(with_key(predict(0), GOOD)).await.unwrap();
    assert_eq!(r.into_inner().predictions.len(), 1);

    // Native PredictStream: refused as a whole, before a frame is read.
    let frames = || tokio_stream::iter(vec![predict(1), predict(2)]);
    for auth in REFUSED {
        let e = g
            .predict_stream(with_key(frames(), auth))
            .await
            .unwrap_err();
        assert_eq!(
            e.code(),
            Code::Unauthenticated,
            "PredictStream, {auth:?}: {e}"
        );
    }
    let answers: Vec<pb::PredictResponse> = g
        .predict_stream(with_key(frames(), GOOD))
        .await
        .unwrap()
        .into_inner()
        .map(|r| r.unwrap())
        .collect()
        .await;
    assert_eq!(
        answers.iter().map(|r| r.frame_id).collect::<Vec<_>>(),
        [1, 2]
    );
    assert!(
        answers
            .iter()
            .all(|r| r.error.is_none() && r.predictions.len() == 1),
        "{answers:?}"
    );

    // OIP ModelInfer (one BYTES element: a 4-byte little-endian length, then the image).
    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(
        common::channel(server.grpc_addr).await,
    );
    let infer = || common::oip_grpc_request(&img);
    for auth in REFUSED {
        let e = o.model_infer(with_key(infer(), auth)).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "ModelInfer, {auth:?}: {e}");
    }
    let r = o.model_infer(with_key(infer(), GOOD)).await.unwrap();
    let r = r.into_inner();
    assert_eq!(r.model_name, "sea-tiny");
    assert!(r.outputs.iter().any(|t| t.name == "captions"), "{r:?}");

    // Refused calls are counted as such, and no frame of a refused stream was computed.
    let c = common::http();
    let text = common::metrics_text(&c, &base).await;
    for route in ["Predict", "PredictStream", "ModelInfer"] {
        let series =
            format!(r#"sea_requests_total{{route="grpc:{route}",status="Unauthenticated"}}"#);
        assert_eq!(common::metric(&text, &series), 3.0, "{series}");
    }
    assert_eq!(common::metric(&text, "sea_stream_frames_total"), 2.0);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_guards_the_admin_listener_too() {
    let (server, base) =
        common::start(&["--api-key", "s3cret", "--admin-addr", "127.0.0.1:0"]).await;
    let admin = format!("http://{}", server.admin_addr.expect("the admin listener"));
    let c = common::http();
    let post = |path: &str, auth: Option<&str>| {
        let mut r = c
            .post(format!("{admin}{path}"))
            .json(&serde_json::json!({}));
        if let Some(a) = auth {
            r = r.header("authorization", a);
        }
        r.send()
    };
    for auth in REFUSED {
        let r = post("/admin/reload", auth).await.unwrap();
        assert_eq!(r.status(), 401, "/admin/reload, {auth:?}");
        let v: serde_json::Value = r.json().await.unwrap();
        assert_eq!(v["error"]["code"], "unauthorized", "{v}");
        // The repository API lives there too, behind the same key, in OIP's error shape.
        let r = post("/v2/repository/index", auth).await.unwrap();
        assert_eq!(r.status(), 401, "/v2/repository/index, {auth:?}");
        let v: serde_json::Value = r.json().await.unwrap();
        assert!(v["error"].as_str().unwrap().contains("API key"), "{v}");
    }
    let r = post("/admin/reload", GOOD).await.unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["model"]["name"], "sea-tiny", "{v}");
    let r = post("/v2/repository/index", GOOD).await.unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v[0]["name"], "sea-tiny", "{v}");
    // Probes and metrics stay open there.
    for open in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(
            common::get_status(&c, format!("{admin}{open}")).await,
            200,
            "{open}"
        );
    }
    // The public listener keeps its own key check.
    assert_eq!(
        common::get_status(&c, format!("{base}/v1/model")).await,
        401
    );
    common::stop(server).await;
}

/// The `access-control-allow-origin` of an answer.
fn allowed_origin(r: &reqwest::Response) -> Option<String> {
    let v = r.headers().get("access-control-allow-origin")?;
    Some(v.to_str().unwrap().to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_answers_simple_requests_from_the_listed_origins() {
    let (server, base) = common::start(&[
        "--api-key",
        "s3cret",
        "--cors-origins",
        "https://ops.example,https://lab.example",
    ])
    .await;
    let c = common::http();
    let url = format!("{base}/v1/affordance?heatmap=none");
    let img = common::golden_image();
    // A GET and a POST as a page's fetch() sends them, without a preflight: the answer names
    // the origin, so the page may read it (and the request id).
    for origin in ["https://ops.example", "https://lab.example"] {
        let r = c
            .get(format!("{base}/healthz"))
            .header("origin", origin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(allowed_origin(&r).as_deref(), Some(origin));

        let r = c
            .post(&url)
            .header("origin", origin)
            .bearer_auth("s3cret")
            .header("content-type", "image/jpeg")
            .body(img.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(allowed_origin(&r).as_deref(), Some(origin));
        let exposed = r.headers()["access-control-expose-headers"]
            .to_str()
            .unwrap();
        assert!(exposed.contains("x-request-id"), "{exposed}");
    }
    // A refusal is readable too: the page can tell a missing key from a network error.
    let r = c
        .post(&url)
        .header("origin", "https://ops.example")
        .header("content-type", "image/jpeg")
        .body(img.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(allowed_origin(&r).as_deref(), Some("https://ops.example"));
    // Another origin is answered (CORS binds browsers, not the server) but not allowed to
    // read the answer.
    let r = c
        .get(format!("{base}/healthz"))
        .header("origin", "https://evil.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(allowed_origin(&r), None);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_star_allows_every_origin() {
    let (server, base) = common::start(&["--cors-origins", "*"]).await;
    let c = common::http();
    let origin = "https://anywhere.example";
    let r = c
        .get(format!("{base}/v1/model"))
        .header("origin", origin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(allowed_origin(&r).as_deref(), Some("*"));
    let url = format!("{base}/v1/affordance?heatmap=none");
    let r = c
        .post(&url)
        .header("origin", origin)
        .header("content-type", "image/jpeg")
        .body(common::golden_image())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(allowed_origin(&r).as_deref(), Some("*"));
    // The preflight of a request with a key: any origin, the methods and headers it needs.
    let r = c
        .request(reqwest::Method::OPTIONS, &url)
        .header("origin", origin)
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "authorization,content-type",
        )
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    assert_eq!(allowed_origin(&r).as_deref(), Some("*"));
    let header = |name: &str| r.headers()[name].to_str().unwrap().to_ascii_lowercase();
    assert!(header("access-control-allow-methods").contains("post"));
    let headers = header("access-control-allow-headers");
    assert!(
        headers.contains("authorization") && headers.contains("content-type"),
        "{headers}"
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
