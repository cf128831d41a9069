//! Priority levels end to end: a level-2 flood (HTTP and OIP) never takes level 1's
//! reserved places (gRPC requests at level 1, one at a time, are all admitted); a key's
//! ceiling lowers what its requests ask; a level's policy can wait instead of refusing, and
//! give a default deadline; a level that does not exist is refused on every transport; a
//! lower level's decodes and maps run on threads at a lower OS priority while level 1 is
//! active, and its images join only batches within its `max_batch_size`.

use base64::Engine as _;
use serde_json::json;
use tonic::Code;

use crate::common;
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use sea_serve::api::oip::grpc::pb as oip;
use sea_serve::api::oip::grpc::pb::grpc_inference_service_client::GrpcInferenceServiceClient;

fn frame(image: Vec<u8>, priority: u32) -> pb::PredictRequest {
    pb::PredictRequest {
        image,
        priority,
        heatmap: pb::HeatmapEncoding::None as i32,
        ..Default::default()
    }
}

fn oip_json(img: &[u8], priority: i64) -> serde_json::Value {
    let b64 = base64::engine::general_purpose::STANDARD.encode(img);
    json!({"parameters": {"priority": priority},
        "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64]}]})
}

/// `POST /v1/affordance?heatmap=none{query}` of `img`.
fn affordance(c: &reqwest::Client, base: &str, query: &str, img: &[u8]) -> reqwest::RequestBuilder {
    c.post(format!("{base}/v1/affordance?heatmap=none{query}"))
        .header("content-type", "image/jpeg")
        .body(img.to_vec())
}

/// `sea_priority_queue_duration_seconds_count` of one level: images of it computed.
fn computed(text: &str, level: u8) -> f64 {
    common::metric(
        text,
        &format!("sea_priority_queue_duration_seconds_count{{priority=\"{level}\"}}"),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_flood_at_level_two_never_takes_the_places_held_for_level_one() {
    // 4 places, 1 held for level 1; one image at a time.
    let (server, base) = common::start(&[
        "--max-batch-size",
        "1",
        "--max-queue-size",
        "4",
        "--priority-reserved-percent",
        "25",
    ])
    .await;
    let c = common::http();
    let img = common::golden_image();
    // Eight clients send level-2 images back to back (HTTP and OIP) until told to stop.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut flood = Vec::new();
    for i in 0..8 {
        let (c, img, base, stop) = (c.clone(), img.clone(), base.clone(), stop.clone());
        flood.push(tokio::spawn(async move {
            let (mut ok, mut shed) = (0, 0);
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let r = if i % 2 == 0 {
                    affordance(&c, &base, "&priority=2", &img)
                } else {
                    c.post(format!("{base}/v2/models/sea-tiny/infer"))
                        .json(&oip_json(&img, 2))
                };
                match r.send().await.unwrap().status().as_u16() {
                    200 => ok += 1,
                    503 => shed += 1,
                    other => panic!("unexpected status {other}"),
                }
            }
            (ok, shed)
        }));
    }
    // Level 1 asks one image at a time while the flood runs: a place is always left.
    let mut robot = AffordanceClient::new(common::channel(server.grpc_addr).await);
    // (Once the flood is being shed.)
    common::wait_metric(
        &c,
        &base,
        "sea_priority_rejected_total{priority=\"2\"}",
        |n| n >= 1.0,
    )
    .await;
    for _ in 0..20 {
        let answer = robot.predict(frame(img.clone(), 1)).await;
        assert!(answer.is_ok(), "level 1 refused: {answer:?}");
    }
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let (mut ok, mut shed) = (0, 0);
    for t in flood {
        let (o, s) = t.await.unwrap();
        ok += o;
        shed += s;
    }
    assert!(ok > 0, "level 2 progressed");
    assert!(shed > 0, "eight clients over 3 places must shed some");
    let text = common::metrics_text(&c, &base).await;
    let rejected = |level: u8| {
        common::metric(
            &text,
            &format!("sea_priority_rejected_total{{priority=\"{level}\",reason=\"overloaded\"}}"),
        )
    };
    assert_eq!(rejected(2) as usize, shed);
    assert_eq!(rejected(1), 0.0);
    assert_eq!(computed(&text, 1), 20.0);
    assert_eq!(computed(&text, 2) as usize, ok);
    // Level 2's batches that level 1 stopped (`--preempt`, on by default) are not failures
    // (and their images, queued again, are among those computed once each, above).
    let preempted = common::metric(&text, "sea_preempted_batches_total");
    assert_eq!(
        common::metric(&text, "sea_inference_failures_total"),
        0.0,
        "{preempted} batches were stopped"
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_keys_ceiling_lowers_what_its_requests_ask() {
    let dir = common::scratch("priority-keys");
    let file = dir.join("keys.json");
    std::fs::write(
        &file,
        r#"{"keys": [
            {"name": "bulk", "key": "bulk-secret", "scopes": ["predict"], "priority": 2},
            {"name": "robot", "key": "robot-secret", "scopes": ["predict"]}
        ]}"#,
    )
    .unwrap();
    let (server, base) = common::start(&["--api-keys-file", file.to_str().unwrap()]).await;
    let c = common::http();
    let img = common::golden_image();
    let ask = |key: &'static str, query: &'static str| {
        let (c, img, base) = (c.clone(), img.clone(), base.clone());
        async move {
            affordance(&c, &base, query, &img)
                .header("authorization", format!("Bearer {key}"))
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };
    // The bulk key asks level 1 (and nothing): both run at its ceiling, level 2.
    assert_eq!(ask("bulk-secret", "&priority=1").await, 200);
    assert_eq!(ask("bulk-secret", "").await, 200);
    // OIP and gRPC are capped the same way.
    let r = c
        .post(format!("{base}/v2/models/sea-tiny/infer"))
        .header("authorization", "Bearer bulk-secret")
        .json(&oip_json(&img, 1))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut req = tonic::Request::new(frame(img.clone(), 1));
    req.metadata_mut()
        .insert("authorization", "Bearer bulk-secret".parse().unwrap());
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    g.predict(req).await.unwrap();
    let text = common::metrics_text(&c, &base).await;
    assert_eq!((computed(&text, 1), computed(&text, 2)), (0.0, 4.0));
    // The robot key gets what it asks, and the default (1) otherwise.
    assert_eq!(ask("robot-secret", "&priority=1").await, 200);
    assert_eq!(ask("robot-secret", "&priority=2").await, 200);
    assert_eq!(ask("robot-secret", "").await, 200);
    let text = common::metrics_text(&c, &base).await;
    assert_eq!((computed(&text, 1), computed(&text, 2)), (2.0, 5.0));
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_level_that_waits_when_full_answers_every_request_of_a_burst() {
    // Level 2 may hold one place and waits for it; level 1 refuses when full (default).
    let (server, base) = common::start(&[
        "--max-batch-size",
        "1",
        "--queue-policy",
        "2:max_queue_size=1,when_full=wait",
    ])
    .await;
    let c = common::http();
    let img = common::golden_image();
    let mut burst = Vec::new();
    for _ in 0..12 {
        let (c, img, base) = (c.clone(), img.clone(), base.clone());
        burst.push(tokio::spawn(async move {
            affordance(&c, &base, "&priority=2&deadline_ms=60000", &img)
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }));
    }
    for t in burst {
        assert_eq!(
            t.await.unwrap(),
            200,
            "a waiting level answers, never sheds"
        );
    }
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(computed(&text, 2), 12.0);
    assert_eq!(
        common::metric(&text, "sea_priority_rejected_total{priority=\"2\"}"),
        0.0
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_levels_default_deadline_applies_and_unknown_levels_are_refused_everywhere() {
    let (server, base) = common::start(&["--queue-policy", "2:default_deadline_ms=1"]).await;
    let c = common::http();
    let img = common::golden_image();
    let post = |query: &'static str| {
        let (c, img, base) = (c.clone(), img.clone(), base.clone());
        async move {
            common::post(
                &c,
                &format!("{base}/v1/affordance?heatmap=none{query}"),
                "image/jpeg",
                img,
            )
            .await
        }
    };
    // Level 2's 1 ms default deadline cannot be met; level 1 has none.
    let (status, body) = post("&priority=2").await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (504, Some("deadline_exceeded"))
    );
    assert_eq!(post("&priority=1").await.0, 200);
    // A client's own deadline wins over the level's.
    assert_eq!(post("&priority=2&deadline_ms=60000").await.0, 200);
    // Level 3 does not exist (two levels by default).
    let (status, body) = post("&priority=3").await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (422, Some("invalid_options"))
    );
    let r = c
        .post(format!("{base}/v2/models/sea-tiny/infer"))
        .json(&oip_json(&img, 3))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let e = g.predict(frame(img.clone(), 3)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    let mut request = common::oip_grpc_request(&img);
    request.parameters.insert(
        "priority".into(),
        oip::InferParameter {
            parameter_choice: Some(oip::infer_parameter::ParameterChoice::Int64Param(3)),
        },
    );
    let mut o = GrpcInferenceServiceClient::new(common::channel(server.grpc_addr).await);
    let e = o.model_infer(request).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    common::stop(server).await;
}

/// The nice value of each thread of process `pid` whose name starts with `prefix`.
#[cfg(target_os = "linux")]
fn nice_of_threads(pid: u32, prefix: &str) -> Vec<i64> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .filter_map(|t| {
            let dir = t.ok()?.path();
            let name = std::fs::read_to_string(dir.join("comm")).ok()?;
            name.starts_with(prefix).then(|| thread_nice(&dir))
        })
        .collect()
}

/// Field 19 of `/proc/.../stat` (the 17th after the command's closing parenthesis).
#[cfg(target_os = "linux")]
fn thread_nice(dir: &std::path::Path) -> i64 {
    let stat = std::fs::read_to_string(dir.join("stat")).unwrap();
    let after = &stat[stat.rfind(')').unwrap() + 1..];
    after.split_whitespace().nth(16).unwrap().parse().unwrap()
}

#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lower_levels_work_runs_at_a_lower_os_priority_in_batches_within_its_bound() {
    let server = common::Spawned::serve(&[
        "--lower-priority-nice",
        "7",
        "--max-batch-size",
        "8",
        "--max-queue-delay-us",
        "50000",
        "--queue-policy",
        "2:max_batch_size=1",
    ]);
    server.wait_ready();
    let (base, pid) = (server.base(), server.child.id());
    let own = thread_nice(std::path::Path::new(&format!("/proc/{pid}")));
    let c = common::http();
    let img = common::golden_image();
    // Level 2 alone: its work runs at the process's priority.
    let r = affordance(&c, &base, "&priority=2", &img)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        nice_of_threads(pid, "sea-lower-").is_empty(),
        "no lower-level threads while level 1 is idle"
    );
    // Beside level 1 (active for 2 s after its work), at a lower one: each level-2
    // request of the burst follows a level-1 one of its own.
    let burst = (0..6).map(|_| {
        let (c, img, base) = (c.clone(), img.clone(), base.clone());
        async move {
            let r = affordance(&c, &base, "&priority=1", &img)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
            let r = affordance(&c, &base, "&priority=2", &img)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
            r.json::<serde_json::Value>().await.unwrap()["batch_size"]
                .as_u64()
                .unwrap()
        }
    });
    let sizes = futures::future::join_all(burst).await;
    assert!(
        sizes.iter().all(|&n| n == 1),
        "level 2's batches: {sizes:?}"
    );
    // Its decodes and maps ran on the lower levels' threads, 7 below the process.
    let lower = nice_of_threads(pid, "sea-lower-");
    assert!(!lower.is_empty(), "no sea-lower- thread");
    assert!(
        lower.iter().all(|&n| n == (own + 7).min(19)),
        "nice of the lower levels' threads {lower:?}, of the process {own}"
    );
}
