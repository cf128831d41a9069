//! The memory budget holds for any request mix: maximum-size images, raw frames and
//! `heatmaps=all` requests at high concurrency keep the server's peak resident set (read from
//! /proc) within the stated budget above its idle size, and every request is answered —
//! computed, or refused with `over_budget` / `overloaded`; afterwards the budget is whole.

use crate::common;

use std::time::{Duration, Instant};

const BUDGET_MB: u64 = 300;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_request_mix_stays_within_the_memory_budget_and_nothing_is_lost() {
    let server = common::Spawned::serve(&[
        "--max-pixels",
        "12000000",
        "--max-queue-size",
        "256",
        "--memory-budget-mb",
        &BUDGET_MB.to_string(),
        "--access-log",
        "false",
    ]);
    server.wait_ready();
    let base = server.base();
    let c = common::http();
    // The maximum image (12 MP), and a 1080p raw frame.
    let big = common::encode(
        &image::DynamicImage::ImageRgb8(common::gradient(4000, 3000)),
        image::ImageFormat::Jpeg,
    );
    let frame = vec![128u8; 1920 * 1080 * 3];
    let kinds: [(&str, &str, &[u8]); 3] = [
        ("big-values", "heatmap=raw", &big),
        ("big-png", "heatmap=png", &big),
        (
            "frame-all",
            "pixel_format=rgb8&width=1920&height=1080&heatmap=raw&heatmaps=all&top_k=5",
            &frame,
        ),
    ];
    // One of each, alone: each is computed (the budget fits any one of them).
    let one_of_each = || async {
        for (kind, query, body) in kinds {
            let ctype = if kind == "frame-all" {
                "application/octet-stream"
            } else {
                "image/jpeg"
            };
            let url = format!("{base}/v1/affordance?{query}");
            let (s, v) = common::post(&c, &url, ctype, body.to_vec()).await;
            assert_eq!(s, 200, "{kind}: {v}");
        }
    };
    one_of_each().await; // and warms the server
    let idle = common::status_mib(server.child.id(), "VmRSS:");
    let mut tasks = Vec::new();
    for i in 0..24 {
        let (kind, query, body) = kinds[i % 3];
        let (c, url, body) = (
            c.clone(),
            format!("{base}/v1/affordance?{query}"),
            body.to_vec(),
        );
        let ctype = if kind == "frame-all" {
            "application/octet-stream"
        } else {
            "image/jpeg"
        };
        tasks.push(tokio::spawn(async move {
            // Three requests, each retried up to four times when refused.
            let mut out = Vec::new();
            for _ in 0..3 {
                for _ in 0..5 {
                    let r = c
                        .post(&url)
                        .header("content-type", ctype)
                        .body(body.clone());
                    let r = r.send().await.expect("every request is answered");
                    let status = r.status().as_u16();
                    let v: serde_json::Value = r.json().await.expect("a JSON answer");
                    let code = v["error"]["code"].as_str().unwrap_or("").to_string();
                    out.push((kind, status, code));
                    if status == 200 {
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(300)).await;
                }
            }
            out
        }));
    }
    let mut answers = Vec::new();
    for t in tasks {
        answers.extend(t.await.unwrap());
    }
    let peak = common::status_mib(server.child.id(), "VmHWM:");
    let metrics = common::metrics_text(&c, &base).await;
    // After the flood, the whole budget is free again: each kind is computed alone.
    one_of_each().await;
    drop(server);

    let done = |k: &str| {
        answers
            .iter()
            .filter(|(kind, s, _)| *kind == k && *s == 200)
            .count()
    };
    eprintln!(
        "{} answers; computed: big-values {}, big-png {}, frame-all {}",
        answers.len(),
        done("big-values"),
        done("big-png"),
        done("frame-all")
    );
    let over = answers.iter().filter(|a| a.2 == "over_budget").count();
    eprintln!(
        "idle RSS {idle:.0} MiB, peak {peak:.0} MiB, budget {BUDGET_MB} MiB, {over} refused over budget"
    );
    for (kind, status, code) in &answers {
        let refused = *status == 503 && (code == "over_budget" || code == "overloaded");
        assert!(*status == 200 || refused, "{kind}: {status} {code}");
    }
    assert!(
        answers.iter().any(|(_, s, _)| *s == 200),
        "nothing computed in the mix"
    );
    assert!(over > 0, "the mix never reached the budget");
    assert_eq!(
        common::metric(&metrics, "sea_rejected_total{reason=\"over_budget\"}") as usize,
        over
    );
    // What the budget promises: the peak stays within it above idle. Outside its accounting
    // (docs/reliability.md): bodies of requests not yet admitted, and freed memory the
    // allocator keeps; measured with this 300 MiB budget, peaks of 145–185 MiB over idle
    // (1.3 GiB without a budget).
    assert!(
        peak < idle + BUDGET_MB as f64,
        "peak {peak:.0} MiB over idle {idle:.0} + budget {BUDGET_MB}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn heatmaps_are_capped_and_a_request_over_the_whole_budget_is_413() {
    let (server, base) =
        common::start(&["--memory-budget-mb", "10", "--max-heatmap-pixels", "1000"]).await;
    let c = common::http();
    // 320×240 golden scene: its image-sized heatmap is scaled down to ≤ 1000 pixels.
    let url = format!("{base}/v1/affordance?heatmap=raw");
    let (status, v) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 200, "{v}");
    let h = &v["predictions"][0]["heatmap"];
    let (w, hh) = (h["width"].as_u64().unwrap(), h["height"].as_u64().unwrap());
    assert!(w * hh <= 1000 && w * hh > 900, "{w}x{hh}");
    assert_eq!((w, hh), (36, 27));
    assert!(
        (h["scale"][0].as_f64().unwrap() - 320.0 / 36.0).abs() < 1e-4,
        "{h}"
    );
    // An explicit size over the cap is refused, naming the flag.
    let url = format!("{base}/v1/affordance?heatmap_size=100x100");
    let (status, v) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 422, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("--max-heatmap-pixels")
    );
    // 4 MP decode (28 MB) can never fit a 10 MiB budget: 413 saying what to shrink.
    let big = common::encode(
        &image::DynamicImage::ImageRgb8(common::gradient(2000, 2000)),
        image::ImageFormat::Jpeg,
    );
    let (status, v) = common::post(&c, &format!("{base}/v1/affordance"), "image/jpeg", big).await;
    assert_eq!(status, 413, "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("--memory-budget-mb"),
        "{v}"
    );
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    common::stop(server).await;
}

/// An answer holds its reservation until it has been sent: a client that has not read a
/// 55 MB native answer (or a 20 MB OIP one) keeps its memory reserved
/// (`sea_memory_reserved_bytes`), and reading it to the end releases it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_answer_holds_its_memory_until_the_client_has_read_it() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (server, base) = common::start(&["--memory-budget-mb", "400"]).await;
    let c = common::http();
    let reserved = |text: &str| common::metric(text, "sea_memory_reserved_bytes");
    let budget = common::metric(
        &common::metrics_text(&c, &base).await,
        "sea_memory_budget_bytes",
    );
    assert_eq!(budget, (400u64 << 20) as f64);

    // Five raw 1080p heatmaps of the golden scene: ~11 MB of base64 each; through OIP, one
    // FP32 [1, 1080, 1920] tensor as JSON numbers (~20 MB): far more than the loopback socket
    // buffers hold.
    let image = common::golden_image();
    let oip = {
        use base64::Engine as _;
        let b64 = base64::engine::general_purpose::STANDARD.encode(&image);
        serde_json::json!({"parameters": {"heatmap_size": "1920x1080"},
            "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64]}],
            "outputs": [{"name": "heatmap"}]})
        .to_string()
        .into_bytes()
    };
    let requests = [
        (
            "/v1/affordance?heatmap=raw&heatmaps=all&top_k=5&heatmap_size=1920x1080",
            "image/jpeg",
            image,
            50_000_000,
            200e6,
        ),
        // At least the tensor's 8 MB of floats (as JSON text, longer: its length follows the
        // model's values, 14.4 MB with sea-tiny 0.3.0, 15+ MB with 0.2.0).
        (
            "/v2/models/sea-tiny/infer",
            "application/json",
            oip,
            10_000_000,
            8e6,
        ),
    ];
    for (path, ctype, body, at_least, held_at_least) in requests {
        let head = format!(
            "POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: {ctype}\r\ncontent-length: {}\r\n\r\n",
            body.len()
        );
        let mut conn = tokio::net::TcpStream::connect(server.http_addr)
            .await
            .unwrap();
        conn.write_all(head.as_bytes()).await.unwrap();
        conn.write_all(&body).await.unwrap();
        let mut first = [0u8; 12];
        conn.read_exact(&mut first).await.unwrap();
        assert_eq!(&first, b"HTTP/1.1 200", "{path}");
        // The answer is computed and being sent; the client reads nothing more for now.
        let held = reserved(&common::metrics_text(&c, &base).await);
        assert!(
            held > held_at_least,
            "{path}: reserved while unread: {held}"
        );

        let mut rest = Vec::new();
        let header_end = loop {
            let mut buf = vec![0u8; 1 << 20];
            let n = conn.read(&mut buf).await.unwrap();
            assert!(n > 0, "closed before the headers ended");
            rest.extend_from_slice(&buf[..n]);
            if let Some(i) = rest.windows(4).position(|w| w == b"\r\n\r\n") {
                break i + 4;
            }
        };
        let headers = String::from_utf8_lossy(&rest[..header_end]).to_ascii_lowercase();
        let length: usize = headers
            .lines()
            .find_map(|l| l.strip_prefix("content-length:"))
            .expect("a content-length")
            .trim()
            .parse()
            .unwrap();
        assert!(length > at_least, "{path}: {length}");
        let mut body = rest.split_off(header_end);
        while body.len() < length {
            let mut buf = vec![0u8; 1 << 20];
            let n = conn.read(&mut buf).await.unwrap();
            assert!(n > 0, "closed mid-answer");
            body.extend_from_slice(&buf[..n]);
        }
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert!(
            v["predictions"].is_array() || v["outputs"].is_array(),
            "{path}"
        );
        // Released once the connection took the last frame (before the client read it all).
        let until = Instant::now() + common::WAIT;
        loop {
            let now = reserved(&common::metrics_text(&c, &base).await);
            if now == 0.0 {
                break;
            }
            assert!(
                Instant::now() < until,
                "{path}: still reserved after the answer was read: {now}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    common::stop(server).await;
}

/// A gRPC call (`message` encoded) on a bare HTTP/2 connection that reads the answer only
/// when asked: the response, once its headers arrived (the answer is computed).
async fn grpc_unread(
    addr: std::net::SocketAddr,
    path: &str,
    message: Vec<u8>,
) -> hyper::Response<hyper::body::Incoming> {
    use http_body_util::Full;
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    // HTTP/2's initial windows (64 KiB), fixed: what is not read is not sent.
    let (mut sender, conn) =
        hyper::client::conn::http2::Builder::new(hyper_util::rt::TokioExecutor::new())
            .initial_stream_window_size(65_535)
            .initial_connection_window_size(65_535)
            .adaptive_window(false)
            .handshake(hyper_util::rt::TokioIo::new(tcp))
            .await
            .unwrap();
    tokio::spawn(conn);
    // gRPC framing: uncompressed, length-prefixed.
    let mut body = vec![0u8];
    body.extend_from_slice(&(message.len() as u32).to_be_bytes());
    body.extend_from_slice(&message);
    let request = hyper::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(Full::new(bytes::Bytes::from(body)))
        .unwrap();
    let answer = sender.send_request(request);
    tokio::time::timeout(common::CLIENT_TIMEOUT, answer)
        .await
        .expect("the answer's headers")
        .unwrap()
}

/// gRPC answers (native and OIP) hold their reservation until sent, as HTTP ones do: an
/// unread answer of 1080p heatmaps keeps its memory reserved; reading it releases it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_answers_hold_their_memory_until_the_client_has_read_them() {
    use http_body_util::BodyExt;
    use prost::Message as _;
    use sea_serve::api::native::grpc::pb;
    use sea_serve::api::oip::grpc::pb as oip;
    let (server, base) = common::start(&["--memory-budget-mb", "400"]).await;
    let c = common::http();
    let reserved = || {
        let (c, base) = (c.clone(), base.clone());
        async move {
            common::metric(
                &common::metrics_text(&c, &base).await,
                "sea_memory_reserved_bytes",
            )
        }
    };
    let image = common::golden_image();
    let native = pb::PredictRequest {
        image: image.clone(),
        heatmap: pb::HeatmapEncoding::RawF32 as i32,
        heatmap_size: "1920x1080".into(),
        ..Default::default()
    };
    let size = oip::InferParameter {
        parameter_choice: Some(oip::infer_parameter::ParameterChoice::StringParam(
            "1920x1080".into(),
        )),
    };
    let infer = oip::ModelInferRequest {
        parameters: [("heatmap_size".to_string(), size)].into(),
        ..common::oip_grpc_request(&image)
    };
    // One raw 1080p map, one FP32 [1, 1080, 1920] tensor: 8 MB each (under the 16 MiB
    // message limit), far over the stream's window.
    for (path, message, at_least) in [
        ("/sea.v1.Affordance/Predict", native.encode_to_vec(), 8e6),
        (
            "/inference.GRPCInferenceService/ModelInfer",
            infer.encode_to_vec(),
            8e6,
        ),
    ] {
        let answer = grpc_unread(server.grpc_addr, path, message).await;
        assert_eq!(answer.status(), 200, "{path}");
        let held = reserved().await;
        assert!(held > at_least, "{path}: reserved while unread: {held}");
        let body = answer.into_body().collect().await.unwrap();
        let trailers = body.trailers().cloned().unwrap_or_default();
        assert_eq!(
            trailers.get("grpc-status").map(|v| v.as_bytes()),
            Some(&b"0"[..]),
            "{path}"
        );
        assert!(body.to_bytes().len() as f64 > at_least, "{path}");
        let until = Instant::now() + common::WAIT;
        while reserved().await != 0.0 {
            assert!(
                Instant::now() < until,
                "{path}: still reserved after the answer was read"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    common::stop(server).await;
}
