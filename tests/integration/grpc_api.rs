//! `sea.v1.Affordance`, health and reflection over a real tonic client and server.

use crate::common;

use std::time::Duration;

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use tokio_stream::StreamExt;
use tonic::Code;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

async fn client(server: &sea_serve::server::Server) -> AffordanceClient<tonic::transport::Channel> {
    AffordanceClient::new(common::channel(server.grpc_addr).await)
}

fn frame(image: Vec<u8>, id: u64) -> pb::PredictRequest {
    pb::PredictRequest {
        image,
        frame_id: id,
        top_k: 3,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unary_matches_http_for_the_same_image() {
    let (server, base) = common::start(&[]).await;
    let img = common::golden_image();
    let g = client(&server)
        .await
        .predict(frame(img.clone(), 7))
        .await
        .unwrap()
        .into_inner();
    let h: serde_json::Value = common::http()
        .post(format!("{base}/v1/affordance?top_k=3"))
        .header("content-type", "image/jpeg")
        .body(img)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(g.frame_id, 7);
    assert_eq!(
        (g.width, g.height),
        (
            h["image"]["width"].as_u64().unwrap() as u32,
            h["image"]["height"].as_u64().unwrap() as u32
        )
    );
    assert_eq!(g.predictions.len(), 3);
    for (gp, hp) in g
        .predictions
        .iter()
        .zip(h["predictions"].as_array().unwrap())
    {
        assert_eq!(gp.caption, hp["caption"].as_str().unwrap());
        assert_eq!(
            (gp.action.as_str(), gp.object.as_str()),
            (
                hp["action"].as_str().unwrap(),
                hp["object"].as_str().unwrap()
            )
        );
        assert!((gp.score - hp["score"].as_f64().unwrap()).abs() < 1e-12);
    }
    use base64::Engine as _;
    let png = base64::engine::general_purpose::STANDARD
        .decode(h["predictions"][0]["heatmap"]["data"].as_str().unwrap())
        .unwrap();
    let gh = g.predictions[0].heatmap.as_ref().unwrap();
    assert_eq!(gh.data, png, "same heatmap bytes over both transports");
    assert_eq!(
        gh.peak.as_ref().map(|p| p.x),
        h["predictions"][0]["heatmap"]["peak"]["x"]
            .as_u64()
            .map(|x| x as u32)
    );

    // heatmap_size over gRPC: the model's input size, with the scale back to the image.
    let small = client(&server)
        .await
        .predict(pb::PredictRequest {
            heatmap_size: "model".into(),
            ..frame(common::golden_image(), 8)
        })
        .await
        .unwrap()
        .into_inner();
    let sh = small.predictions[0].heatmap.as_ref().unwrap();
    assert_eq!((sh.width, sh.height), (128, 128));
    assert!((sh.scale_x - small.width as f32 / 128.0).abs() < 1e-5);
    let e = client(&server)
        .await
        .predict(pb::PredictRequest {
            heatmap_size: "huge".into(),
            ..frame(common::golden_image(), 9)
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);

    let info = client(&server)
        .await
        .get_model(pb::GetModelRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "sea-tiny");
    assert!(info.provenance_json.contains("\"synthetic\":true"));
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_answers_in_order_and_survives_a_bad_frame() {
    let (server, _) = common::start(&["--stream-max-inflight", "4"]).await;
    let img = common::golden_image();
    let n = 60u64;
    let bad = 30u64;
    let frames: Vec<pb::PredictRequest> = (0..n)
        .map(|i| {
            if i == bad {
                frame(b"not an image".to_vec(), 1000 + i)
            } else {
                frame(img.clone(), 1000 + i)
            }
        })
        .collect();
    let mut out = client(&server)
        .await
        .predict_stream(tokio_stream::iter(frames))
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    while let Some(r) = out.next().await {
        got.push(r.unwrap());
    }
    assert_eq!(got.len() as u64, n);
    for (i, r) in got.iter().enumerate() {
        assert_eq!(
            r.frame_id,
            1000 + i as u64,
            "responses come back in request order"
        );
        if i as u64 == bad {
            let e = r
                .error
                .as_ref()
                .expect("the bad frame gets an error response");
            assert_eq!(e.code, "undecodable_image");
            assert!(r.predictions.is_empty());
        } else {
            assert!(r.error.is_none(), "frame {i}: {:?}", r.error);
            assert_eq!(r.predictions.len(), 3);
        }
    }
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn errors_map_to_grpc_codes_and_deadlines_are_honoured() {
    let (server, _) = common::start(&[
        "--max-batch-size",
        "8",
        "--max-queue-delay-us",
        "1500000",
        "--max-pixels",
        "100000",
    ])
    .await;
    let mut c = client(&server).await;
    let mut req = tonic::Request::new(frame(common::golden_image(), 1));
    req.set_timeout(Duration::from_millis(300));
    let e = c.predict(req).await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e}");

    let e = c.predict(frame(b"garbage".to_vec(), 2)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("not an image"));
    let e = c
        .predict(pb::PredictRequest {
            top_k: 10_000,
            ..frame(common::golden_image(), 3)
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = c
        .predict(frame(common::png_bomb(20_000, 20_000), 4))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_goes_not_serving_serving_not_serving() {
    // Not ready until the required model `beta` is loaded, which the test does.
    let root = common::repository("health");
    common::add_version(&root, "alpha", "1");
    common::add_version(&root, "beta", "1");
    let (server, base) = common::start_repository(
        &root,
        &[
            "--model-control",
            "explicit",
            "--load-model",
            "alpha",
            "--require-models",
            "beta",
        ],
    )
    .await;
    let channel = common::channel(server.grpc_addr).await;
    let mut health = HealthClient::new(channel);
    let mut watch = health
        .watch(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    // The next status that differs from `now` (the server may repeat one, e.g. while a
    // model loads); a hang fails after CLIENT_TIMEOUT.
    async fn next_change(
        watch: &mut tonic::Streaming<tonic_health::pb::HealthCheckResponse>,
        now: i32,
    ) -> i32 {
        let change = async {
            loop {
                let status = watch.next().await.unwrap().unwrap().status;
                if status != now {
                    return status;
                }
            }
        };
        tokio::time::timeout(common::CLIENT_TIMEOUT, change)
            .await
            .expect("a health change")
    }
    let first = watch.next().await.unwrap().unwrap().status;
    assert_eq!(
        first,
        ServingStatus::NotServing as i32,
        "not serving while a required model is not loaded"
    );
    let load = common::http()
        .post(format!("{base}/v2/repository/models/beta/load"))
        .send()
        .await
        .unwrap();
    assert_eq!(load.status(), 200);
    let second = next_change(&mut watch, first).await;
    assert_eq!(second, ServingStatus::Serving as i32);
    for service in ["sea.v1.Affordance", "inference.GRPCInferenceService"] {
        let named = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(named.status, ServingStatus::Serving as i32, "{service}");
    }
    let stopping = tokio::spawn(server.shutdown(Duration::from_secs(10)));
    let third = next_change(&mut watch, second).await;
    assert_eq!(
        third,
        ServingStatus::NotServing as i32,
        "not serving while draining"
    );
    drop(watch);
    drop(health);
    stopping.await.unwrap().unwrap();
    let _ = std::fs::remove_dir_all(&root);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_lists_every_service_on_v1_and_v1alpha() {
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let (server, _) = common::start(&[]).await;
    let channel = common::channel(server.grpc_addr).await;
    let mut c = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = c
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = resp.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("no list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"sea.v1.Affordance".to_string()),
        "{names:?}"
    );
    for service in ["grpc.health.v1.Health", "inference.GRPCInferenceService"] {
        assert!(names.contains(&service.to_string()), "{names:?}");
    }
    drop(resp);

    // The older v1alpha interface (grpcio-reflection, grpcurl < 1.8, Postman) too.
    use tonic_reflection::pb::v1alpha;
    let channel = common::channel(server.grpc_addr).await;
    let mut old = v1alpha::server_reflection_client::ServerReflectionClient::new(channel);
    let req = v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            v1alpha::server_reflection_request::MessageRequest::ListServices(String::new()),
        ),
    };
    let msg = old
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner()
        .next()
        .await
        .unwrap()
        .unwrap();
    let Some(v1alpha::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        msg.message_response
    else {
        panic!("no v1alpha list")
    };
    assert!(list.service.iter().any(|s| s.name == "sea.v1.Affordance"));
    common::stop(server).await;
}

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_stay_fresh_stale_and_superseded_frames_are_not_computed() {
    // A batch waits 1.5 s for company, so frames of one stream sit in the queue together.
    let (server, base) = common::start(&[
        "--max-batch-size",
        "8",
        "--max-queue-delay-us",
        "1500000",
        "--stream-max-inflight",
        "4",
    ])
    .await;
    let img = common::golden_image();
    let f = |id: u64, latest_only: bool| pb::PredictRequest {
        latest_only,
        ..frame(img.clone(), id)
    };
    let answers = |frames: Vec<pb::PredictRequest>| {
        let server_addr = server.grpc_addr;
        async move {
            let mut c =
                AffordanceClient::new(common::channel(format!("http://{server_addr}")).await);
            let mut s = c
                .predict_stream(tokio_stream::iter(frames))
                .await
                .unwrap()
                .into_inner();
            let mut out = Vec::new();
            while let Some(r) = s.next().await {
                out.push(r.unwrap());
            }
            out
        }
    };
    let code = |r: &pb::PredictResponse| r.error.as_ref().map(|e| e.code.clone());

    // latest_only: the third frame supersedes the two still queued.
    let out = answers(vec![f(1, true), f(2, true), f(3, true)]).await;
    let codes: Vec<_> = out.iter().map(code).collect();
    assert_eq!(
        codes,
        [Some("superseded".into()), Some("superseded".into()), None],
        "{out:?}"
    );
    assert_eq!(out[2].predictions.len(), 3);
    // Without it, the same frames are all computed (in one batch).
    let out = answers(vec![f(1, false), f(2, false), f(3, false)]).await;
    assert!(out.iter().all(|r| r.error.is_none()), "{out:?}");
    assert_eq!(out[2].batch_size, 3);

    // max_age_ms: a frame captured 5 s ago with a 1 s budget is stale; a fresh one with a
    // 10 s budget is computed; capture time is echoed with the server's times.
    let now = unix_us();
    let old = pb::PredictRequest {
        capture_time_us: now - 5_000_000,
        max_age_ms: 1000,
        ..frame(img.clone(), 7)
    };
    let fresh = pb::PredictRequest {
        capture_time_us: now,
        max_age_ms: 10_000,
        ..frame(img.clone(), 8)
    };
    let out = answers(vec![old, fresh]).await;
    assert_eq!(code(&out[0]).as_deref(), Some("stale"), "{out:?}");
    assert!(
        out[0]
            .error
            .as_ref()
            .unwrap()
            .message
            .contains("older than")
    );
    assert!(out[1].error.is_none(), "{out:?}");
    assert_eq!(out[1].capture_time_us, now);
    assert!(out[1].received_time_us >= now && out[1].reply_time_us >= out[1].received_time_us);
    assert!(out[1].reply_time_us - out[1].received_time_us < 30_000_000);
    // A frame that waits past its age in the queue is answered stale by the model thread.
    let waits = pb::PredictRequest {
        max_age_ms: 300,
        ..frame(img.clone(), 9)
    };
    let out = answers(vec![waits]).await;
    assert_eq!(code(&out[0]).as_deref(), Some("stale"), "{out:?}");

    let c = common::http();
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(
        common::metric(&text, r#"sea_rejected_total{reason="superseded"}"#),
        2.0
    );
    assert_eq!(
        common::metric(&text, r#"sea_rejected_total{reason="stale"}"#),
        2.0
    );
    common::stop(server).await;
}
