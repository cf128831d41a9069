//! One deadline rule for every path: the client's budget (HTTP `deadline_ms` /
//! `x-sea-deadline-ms`, `grpc-timeout`, OIP's `timeout` parameter) or else the server's
//! `--default-deadline-ms`, answered as 504 / DEADLINE_EXCEEDED (never a transport
//! CANCELLED). A batch that waits 1.5 s for company makes every deadline below pass.

use crate::common;

use std::time::Duration;

use base64::Engine as _;
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use sea_serve::api::oip::grpc::pb as oip;
use serde_json::json;
use tokio_stream::StreamExt;
use tonic::Code;

const SLOW_BATCHES: [&str; 4] = ["--max-batch-size", "8", "--max-queue-delay-us", "1500000"];

fn oip_json(img: &[u8], params: serde_json::Value) -> serde_json::Value {
    let b64 = base64::engine::general_purpose::STANDARD.encode(img);
    json!({"parameters": params,
        "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64]}]})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_default_deadline_applies_on_all_five_paths() {
    let mut args = SLOW_BATCHES.to_vec();
    args.extend(["--default-deadline-ms", "200"]);
    let (server, base) = common::start(&args).await;
    let c = common::http();
    let img = common::golden_image();

    let r = c
        .post(format!("{base}/v1/affordance"))
        .header("content-type", "image/jpeg")
        .body(img.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504, "native HTTP");
    let r = c
        .post(format!("{base}/v2/models/sea-tiny/infer"))
        .json(&oip_json(&img, json!({})))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504, "OIP REST");

    let grpc = format!("http://{}", server.grpc_addr);
    let mut native = AffordanceClient::new(common::channel(grpc.clone()).await);
    let frame = |id| pb::PredictRequest {
        image: img.clone(),
        frame_id: id,
        ..Default::default()
    };
    let e = native.predict(frame(1)).await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "native gRPC: {e}");
    let mut frames = native
        .predict_stream(tokio_stream::iter(vec![frame(7)]))
        .await
        .unwrap()
        .into_inner();
    let answer = frames.next().await.unwrap().unwrap();
    assert_eq!(answer.frame_id, 7);
    assert_eq!(
        answer.error.map(|e| e.code).as_deref(),
        Some("deadline_exceeded"),
        "PredictStream frame"
    );
    drop(frames);
    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(
        common::channel(grpc).await,
    );
    let e = o
        .model_infer(common::oip_grpc_request(&img))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "OIP gRPC: {e}");

    // One metrics layer per transport counts all of it, streams included (with latency).
    let text = common::metrics_text(&c, &base).await;
    for (series, want) in [
        (
            r#"sea_requests_total{route="/v1/affordance",status="504"}"#,
            1.0,
        ),
        (
            r#"sea_requests_total{route="/v2/models/{name}/infer",status="504"}"#,
            1.0,
        ),
        (
            r#"sea_requests_total{route="grpc:Predict",status="DeadlineExceeded"}"#,
            1.0,
        ),
        (
            r#"sea_requests_total{route="grpc:ModelInfer",status="DeadlineExceeded"}"#,
            1.0,
        ),
        (
            r#"sea_stream_frames_total{transport="grpc",status="DeadlineExceeded"}"#,
            1.0,
        ),
    ] {
        assert_eq!(common::metric(&text, series), want, "{series}");
    }
    // The stream ended when its client dropped it: counted once, with a latency.
    let series = r#"sea_request_duration_seconds_count{route="grpc:PredictStream"}"#;
    common::wait_metric(&c, &base, series, |v| v > 0.0).await;
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(common::metric(&text, series), 1.0);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_deadlines_reach_the_engine_on_oip() {
    let (server, base) = common::start(&SLOW_BATCHES).await;
    let c = common::http();
    let img = common::golden_image();
    let url = format!("{base}/v2/models/sea-tiny/infer");
    let r = c
        .post(&url)
        .header("x-sea-deadline-ms", "100")
        .json(&oip_json(&img, json!({})))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504, "x-sea-deadline-ms");
    let r = c
        .post(&url)
        .json(&oip_json(&img, json!({"timeout": 100_000})))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504, "Triton's timeout parameter (µs)");
    let v: serde_json::Value = r.json().await.unwrap();
    assert!(v["error"].as_str().unwrap().contains("deadline"), "{v}");

    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(
        common::channel(format!("http://{}", server.grpc_addr)).await,
    );
    let mut req = tonic::Request::new(common::oip_grpc_request(&img));
    req.set_timeout(Duration::from_millis(300));
    let e = o.model_infer(req).await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "grpc-timeout on OIP: {e}");
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_client_deadline_means_no_hurry_not_a_crash() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let huge = u64::MAX.to_string();
    let r = c
        .post(format!(
            "{base}/v1/affordance?heatmap=none&deadline_ms={huge}"
        ))
        .header("content-type", "image/jpeg")
        .header("x-sea-deadline-ms", &huge)
        .body(common::golden_image())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let mut req = tonic::Request::new(pb::PredictRequest {
        image: common::golden_image(),
        ..Default::default()
    });
    req.set_timeout(Duration::from_secs(u64::from(u32::MAX)));
    assert!(g.predict(req).await.is_ok());
    common::stop(server).await;
}
