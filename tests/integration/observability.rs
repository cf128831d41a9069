//! Request ids end to end (HTTP, gRPC, OIP: echoed, generated, replaced when unacceptable,
//! in error bodies) and the structured access log of the real binary.

use crate::common;

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use serde_json::Value;

async fn post_with_id(
    c: &reqwest::Client,
    url: &str,
    id: Option<&str>,
    body: Vec<u8>,
) -> reqwest::Response {
    let mut r = c.post(url).header("content-type", "image/jpeg").body(body);
    if let Some(id) = id {
        r = r.header("x-request-id", id);
    }
    r.send().await.unwrap()
}

fn header_id(r: &reqwest::Response) -> String {
    r.headers()["x-request-id"].to_str().unwrap().to_string()
}

fn is_uuid(s: &str) -> bool {
    s.len() == 36 && s.chars().filter(|&c| c == '-').count() == 4
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_ids_round_trip_on_every_transport() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let predict = format!("{base}/v1/affordance?heatmap=none");

    // HTTP: kept, generated, replaced; and in error bodies.
    let r = post_with_id(&c, &predict, Some("robot-7.frame:42"), img.clone()).await;
    assert_eq!(
        (r.status().as_u16(), header_id(&r)),
        (200, "robot-7.frame:42".into())
    );
    let r = post_with_id(&c, &predict, None, img.clone()).await;
    assert!(is_uuid(&header_id(&r)));
    let long = "x".repeat(129);
    for bad in [long.as_str(), "two words", "semi;colon"] {
        let r = post_with_id(&c, &predict, Some(bad), img.clone()).await;
        let id = header_id(&r);
        assert!(is_uuid(&id), "{bad:?} was replaced by {id:?}");
    }
    let r = post_with_id(&c, &predict, Some("bad-image-1"), b"not an image".to_vec()).await;
    assert_eq!(header_id(&r), "bad-image-1");
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["request_id"], "bad-image-1");
    assert_eq!(body["error"]["code"], "undecodable_image");

    // OIP REST: the header, and the id in its error body.
    let r = c
        .post(format!("{base}/v2/models/sea-tiny/infer"))
        .header("x-request-id", "oip-1")
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!((r.status().as_u16(), header_id(&r)), (400, "oip-1".into()));
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["request_id"], "oip-1");

    // gRPC: response metadata, on answers and on errors.
    let mut grpc = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let mut req = tonic::Request::new(pb::PredictRequest {
        image: img.clone(),
        ..Default::default()
    });
    req.metadata_mut()
        .insert("x-request-id", "grpc-1".parse().unwrap());
    let resp = grpc.predict(req).await.unwrap();
    assert_eq!(resp.metadata().get("x-request-id").unwrap(), "grpc-1");
    let mut req = tonic::Request::new(pb::PredictRequest {
        image: b"not an image".to_vec(),
        ..Default::default()
    });
    req.metadata_mut()
        .insert("x-request-id", "grpc-2".parse().unwrap());
    let status = grpc.predict(req).await.unwrap_err();
    assert_eq!(status.metadata().get("x-request-id").unwrap(), "grpc-2");
    let resp = grpc
        .predict(pb::PredictRequest {
            image: img,
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(is_uuid(
        resp.metadata()
            .get("x-request-id")
            .unwrap()
            .to_str()
            .unwrap()
    ));
    common::stop(server).await;
}

#[test]
fn the_access_log_has_one_json_line_per_request_without_probes() {
    let mut server = common::Spawned::serve(&[]);
    server.wait_ready();
    let (base, grpc) = (server.base(), server.grpc);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let c = common::http();
        let r = post_with_id(
            &c,
            &format!("{base}/v1/affordance?heatmap=none"),
            Some("log-1"),
            common::golden_image(),
        )
        .await;
        assert_eq!(r.status(), 200);
        let r = post_with_id(
            &c,
            &format!("{base}/v1/affordance"),
            Some("log-2"),
            b"nope".to_vec(),
        )
        .await;
        assert_eq!(r.status(), 400);
        common::get_status(&c, format!("{base}/healthz")).await;
        let mut grpc = AffordanceClient::new(common::channel(format!("127.0.0.1:{grpc}")).await);
        let mut req = tonic::Request::new(pb::PredictRequest {
            image: common::golden_image(),
            ..Default::default()
        });
        req.metadata_mut()
            .insert("x-request-id", "log-3".parse().unwrap());
        grpc.predict(req).await.unwrap();
    });
    drop(rt); // closes the client connections, so the drain does not wait for them
    // SIGTERM: the server drains and exits; its whole log is in.
    server.signal(libc::SIGTERM);
    assert!(server.wait_exit().success());
    let lines: Vec<Value> = server
        .log()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["target"] == "sea_serve::access")
        .collect();
    let by_id = |id: &str| {
        lines
            .iter()
            .find(|v| v["fields"]["request_id"] == id)
            .unwrap_or_else(|| panic!("no access line for {id} in {lines:?}"))["fields"]
            .clone()
    };
    let ok = by_id("log-1");
    assert_eq!(ok["transport"], "http");
    assert_eq!(ok["route"], "/v1/affordance");
    assert_eq!(ok["status"], "200");
    assert_eq!(ok["model"], "sea-tiny");
    assert_eq!(ok["batch_size"], 1);
    assert_eq!(ok["images"], 1);
    assert!(ok["latency_ms"].as_f64().unwrap() > 0.0);
    assert!(ok["inference_ms"].as_f64().unwrap() > 0.0);
    assert!(ok["queue_ms"].as_f64().is_some());
    assert!(ok["client"].as_str().unwrap().starts_with("127.0.0.1:"));
    assert_eq!(ok["bytes_in"], common::golden_image().len());
    assert!(ok["bytes_out"].as_u64().unwrap() > 0);
    assert!(ok.get("trace_id").is_some());
    assert_eq!(by_id("log-2")["status"], "400");
    let g = by_id("log-3");
    assert_eq!(
        (
            g["transport"].as_str(),
            g["route"].as_str(),
            g["status"].as_str()
        ),
        (Some("grpc"), Some("grpc:Predict"), Some("OK"))
    );
    assert_eq!(g["model"], "sea-tiny");
    assert!(
        lines.iter().all(|v| v["fields"]["route"] != "/healthz"),
        "probes are left out"
    );
    assert_eq!(lines.len(), 3, "{lines:?}");
}
