//! Flags and options a user relies on, each through the real binary (a spawned `sea-serve
//! serve`): TLS on OIP and on the admin listener, and a bad certificate or key at start-up;
//! `--max-dimension`; `--grpc-max-message-bytes`; the gRPC keepalive flags; the HTTP
//! `deadline_ms` option; SIGHUP over `--model-repository`; raw frames (`bgra8` among them)
//! on HTTP, Predict and PredictStream, and UINT8 frames on OIP gRPC; `max_age_ms` and
//! `latest_only` on PredictStream.

use crate::common;

use std::time::Duration;

use image::{DynamicImage, ImageFormat, RgbImage};
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use sea_serve::api::oip::grpc::pb as oip;
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_stream::StreamExt;
use tonic::Code;

/// `sea-serve serve` with `args`, once its models are warm.
fn ready(args: &[&str]) -> common::Spawned {
    let server = common::Spawned::serve(args);
    server.wait_ready();
    server
}

/// A native gRPC client of a spawned server.
async fn native(server: &common::Spawned) -> AffordanceClient<tonic::transport::Channel> {
    AffordanceClient::new(common::channel(format!("127.0.0.1:{}", server.grpc)).await)
}

/// Sends `frames` on one PredictStream and collects every answer (each must be a message,
/// not a failed call).
async fn answers_of(
    g: &mut AffordanceClient<tonic::transport::Channel>,
    frames: Vec<pb::PredictRequest>,
) -> Vec<pb::PredictResponse> {
    g.predict_stream(tokio_stream::iter(frames))
        .await
        .unwrap()
        .into_inner()
        .map(|r| r.unwrap())
        .collect()
        .await
}

/// An OIP gRPC client of a spawned server.
async fn oip_client(
    server: &common::Spawned,
) -> oip::grpc_inference_service_client::GrpcInferenceServiceClient<tonic::transport::Channel> {
    oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(
        common::channel(format!("127.0.0.1:{}", server.grpc)).await,
    )
}

/// An OIP gRPC request for `sea-tiny` with one `image` input of this type and shape, its
/// bytes in `raw_input_contents`.
fn oip_request(datatype: &str, shape: Vec<i64>, raw: Vec<u8>) -> oip::ModelInferRequest {
    oip::ModelInferRequest {
        model_name: "sea-tiny".into(),
        inputs: vec![oip::model_infer_request::InferInputTensor {
            name: "image".into(),
            datatype: datatype.into(),
            shape,
            ..Default::default()
        }],
        raw_input_contents: vec![raw],
        ..Default::default()
    }
}

/// One encoded image as an OIP BYTES element: a 4-byte little-endian length, then the bytes.
fn bytes_element(image: &[u8]) -> Vec<u8> {
    let mut raw = (image.len() as u32).to_le_bytes().to_vec();
    raw.extend_from_slice(image);
    raw
}

/// (caption, score) of each prediction of a native gRPC answer.
fn ranked(r: &pb::PredictResponse) -> Vec<(String, f64)> {
    r.predictions
        .iter()
        .map(|p| (p.caption.clone(), p.score))
        .collect()
}

/// `got` ranks the same captions as `want` with the same scores, to float32 precision (gRPC
/// carries scores as float32, JSON as float64).
fn assert_same(got: &[(String, f64)], want: &[(String, f64)], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: {got:?} vs {want:?}");
    for ((gc, gs), (wc, ws)) in got.iter().zip(want) {
        assert_eq!(gc, wc, "{what}");
        assert!((gs - ws).abs() < 1e-6, "{what}: {gs} vs {ws}");
    }
}

/// The golden scene's pixels, and the native HTTP answer (top 3) for a PNG of exactly those
/// pixels: what every raw frame of the scene must be answered with.
async fn scene_and_answer(c: &reqwest::Client, base: &str) -> (RgbImage, Vec<(String, f64)>) {
    let rgb = image::load_from_memory(&common::golden_image())
        .unwrap()
        .to_rgb8();
    let png = common::encode(&DynamicImage::ImageRgb8(rgb.clone()), ImageFormat::Png);
    let url = format!("{base}/v1/affordance?top_k=3&heatmap=none");
    let (status, v) = common::post(c, &url, "image/png", png).await;
    assert_eq!(status, 200, "{v}");
    (rgb, http_ranked(&v))
}

/// (caption, score) of each prediction of a native HTTP answer.
fn http_ranked(v: &Value) -> Vec<(String, f64)> {
    v["predictions"]
        .as_array()
        .unwrap_or_else(|| panic!("no predictions: {v}"))
        .iter()
        .map(|p| {
            (
                p["caption"].as_str().unwrap().to_string(),
                p["score"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// The pixels as bgra8 rows padded by `pad` bytes: (data, row stride).
fn bgra8(rgb: &RgbImage, pad: usize) -> (Vec<u8>, u32) {
    let w = rgb.width() as usize;
    let mut data = Vec::new();
    for row in rgb.as_raw().chunks_exact(3 * w) {
        data.extend(row.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0], 255]));
        data.extend(std::iter::repeat_n(7u8, pad));
    }
    (data, (4 * w + pad) as u32)
}

/// A TLS client that trusts `pem` (and only it).
fn https_client(pem: &str) -> reqwest::Client {
    reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(pem.as_bytes()).unwrap())
        .timeout(common::CLIENT_TIMEOUT)
        .connect_timeout(Duration::from_secs(10))
        .build()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_on_oip_rest_oip_grpc_and_the_admin_listener() {
    let dir = common::scratch("flags-tls");
    let (cert, key, pem) = crate::edges::certificate(&dir);
    let server = ready(&[
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--admin-addr",
        "127.0.0.1:0",
    ]);
    let admin_port = server.admin.expect("the admin listener");
    let (https, admin) = (
        format!("https://localhost:{}", server.http),
        format!("https://localhost:{admin_port}"),
    );
    let c = https_client(&pem);

    // OIP REST.
    assert_eq!(
        common::get_status(&c, format!("{https}/v2/health/ready")).await,
        200
    );
    let b64 = base64::Engine::encode(
        &base64::engine::general_purpose::STANDARD,
        common::golden_image(),
    );
    let body = json!({"inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64]}],
        "outputs": [{"name": "captions"}]});
    let r = c
        .post(format!("{https}/v2/models/sea-tiny/infer"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let caption = v["outputs"][0]["data"][0].as_str().unwrap_or_default();
    assert!(caption.starts_with("I will "), "{v}");

    // The admin listener: the same certificate.
    assert_eq!(common::get_status(&c, format!("{admin}/readyz")).await, 200);
    let r = c
        .post(format!("{admin}/admin/reload"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["model"]["name"], "sea-tiny", "{v}");

    // Plain HTTP on either TLS port gets no answer.
    for port in [server.http, admin_port] {
        let plain = common::http()
            .get(format!("http://127.0.0.1:{port}/healthz"))
            .send()
            .await;
        assert!(
            plain.is_err() || !plain.unwrap().status().is_success(),
            "plain HTTP answered on {port}"
        );
    }

    // OIP gRPC.
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&pem))
        .domain_name("localhost");
    let channel = common::endpoint(format!("https://localhost:{}", server.grpc))
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(channel);
    let r = o
        .model_infer(oip_request(
            "BYTES",
            vec![1],
            bytes_element(&common::golden_image()),
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.model_name, "sea-tiny");
    assert!(r.outputs.iter().any(|t| t.name == "captions"), "{r:?}");
    drop(server);
    std::fs::remove_dir_all(dir).unwrap();
}

/// Runs `sea-serve serve` with `flags`, which must make it exit by itself (bounded by
/// `common::WAIT`; killed and failed otherwise): its exit status and stderr.
fn exit_of(flags: &[&str]) -> (std::process::ExitStatus, String) {
    use std::io::Read;
    let mut child = common::serve_command()
        .args(flags)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stderr.read_to_string(&mut text);
        let _ = tx.send(text);
    });
    match rx.recv_timeout(common::WAIT) {
        Ok(text) => (child.wait().unwrap(), text),
        Err(_) => {
            let _ = child.kill();
            let _ = child.wait();
            panic!("sea-serve {flags:?} did not exit");
        }
    }
}

#[test]
fn a_bad_certificate_or_key_stops_start_up_with_a_clear_message() {
    let dir = common::scratch("flags-bad-tls");
    let (cert, key, _) = crate::edges::certificate(&dir.join("a"));
    let (_, other_key, _) = crate::edges::certificate(&dir.join("b"));
    let missing = dir.join("missing.pem").display().to_string();
    let corrupt = dir.join("corrupt.pem");
    std::fs::write(
        &corrupt,
        "-----BEGIN CERTIFICATE-----\n@@ not base64 @@\n-----END CERTIFICATE-----\n",
    )
    .unwrap();
    let corrupt = corrupt.display().to_string();
    // (certificate, key, what the message says, the file it names: none for a pair that
    // does not match, where both files are the user's to check).
    for (cert, key, says, names) in [
        (
            &missing,
            &key,
            "cannot read TLS certificate",
            Some(&missing),
        ),
        (
            &corrupt,
            &key,
            "not a PEM certificate chain",
            Some(&corrupt),
        ),
        // The files swapped: a key where the certificate goes, and the other way round.
        (&key, &cert, "no certificate in the file", Some(&key)),
        (
            &cert,
            &cert,
            "cannot read a PEM private key from",
            Some(&cert),
        ),
        // A pair that does not match: both files named.
        (
            &cert,
            &other_key,
            "do not form a usable pair",
            Some(&other_key),
        ),
        (&cert, &other_key, "do not form a usable pair", Some(&cert)),
    ] {
        let (status, stderr) = exit_of(&["--tls-cert", cert, "--tls-key", key]);
        let case = format!("--tls-cert {cert} --tls-key {key}");
        assert!(
            !status.success(),
            "{case}: exit {status}; stderr:\n{stderr}"
        );
        let message = stderr
            .lines()
            .find(|l| l.starts_with("sea-serve: "))
            .unwrap_or_else(|| panic!("{case}: no error line in stderr:\n{stderr}"));
        assert!(
            message.contains(says) && names.is_none_or(|f| message.contains(f.as_str())),
            "{case}: the message should say {says:?} (naming {names:?}): {message}"
        );
        assert!(
            !stderr.contains("listening"),
            "{case}: it listened before failing:\n{stderr}"
        );
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn max_dimension_refuses_a_larger_image_with_413() {
    // The golden scene is 320x240: exactly at the limit.
    let server = ready(&["--max-dimension", "320"]);
    let c = common::http();
    let url = format!("{}/v1/affordance?heatmap=none", server.base());
    let (status, v) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 200, "at the limit: {v}");
    let mut g = native(&server).await;
    for (w, h) in [(321, 16), (16, 321)] {
        let png = common::encode(
            &DynamicImage::ImageRgb8(common::gradient(w, h)),
            ImageFormat::Png,
        );
        let (status, v) = common::post(&c, &url, "image/png", png.clone()).await;
        assert_eq!(status, 413, "{w}x{h}: {v}");
        assert_eq!(v["error"]["code"], "too_large", "{v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains("320 per side"), "{message}");
        // A raw frame is checked the same way.
        let raw = format!("{url}&pixel_format=mono8&width={w}&height={h}");
        let (status, v) = common::post(
            &c,
            &raw,
            "application/octet-stream",
            vec![0; (w * h) as usize],
        )
        .await;
        assert_eq!(status, 413, "raw {w}x{h}: {v}");
        let e = g
            .predict(pb::PredictRequest {
                image: png,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "gRPC {w}x{h}: {e}");
        assert!(e.message().contains("320 per side"), "{e}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_max_message_bytes_refuses_a_larger_message() {
    const LIMIT: usize = 100_000;
    let server = ready(&["--grpc-max-message-bytes", &LIMIT.to_string()]);
    let mut g = native(&server).await;
    let with_image = |image: Vec<u8>| pb::PredictRequest {
        image,
        heatmap: pb::HeatmapEncoding::None as i32,
        ..Default::default()
    };
    let r = g.predict(with_image(common::golden_image())).await.unwrap();
    assert!(!r.into_inner().predictions.is_empty());
    // Just under the limit the message is read (and its bytes refused as no image); just over
    // it, it is refused unread. tonic answers OUT_OF_RANGE (not RESOURCE_EXHAUSTED).
    let e = g
        .predict(with_image(vec![0; LIMIT - 100]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "under the limit: {e}");
    let e = g.predict(with_image(vec![0; LIMIT + 1])).await.unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "over the limit: {e}");
    assert!(
        e.message().contains("message length too large") && e.message().contains("100000"),
        "{e}"
    );
    // OIP gRPC has the same limit.
    let mut o = oip_client(&server).await;
    let e = o
        .model_infer(oip_request("BYTES", vec![1], bytes_element(&[0; LIMIT])))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "OIP over the limit: {e}");
}

/// HTTP/2 frame types and the ACK flag (RFC 9113 §6).
const SETTINGS: u8 = 0x4;
const PING: u8 = 0x6;
const ACK: u8 = 0x1;

/// An HTTP/2 frame on stream 0.
fn h2_frame(kind: u8, flags: u8, payload: &[u8]) -> Vec<u8> {
    let mut frame = (payload.len() as u32).to_be_bytes()[1..].to_vec();
    frame.extend([kind, flags, 0, 0, 0, 0]);
    frame.extend_from_slice(payload);
    frame
}

/// A bare HTTP/2 connection to the gRPC port (the client preface and empty SETTINGS sent):
/// it answers only what the test tells it to.
async fn h2_connection(port: u16) -> tokio::net::TcpStream {
    let mut s = tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .unwrap();
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
        .await
        .unwrap();
    s.write_all(&h2_frame(SETTINGS, 0, &[])).await.unwrap();
    s
}

/// Reads frames until the server's next PING and returns its payload (acknowledging the
/// server's SETTINGS on the way), or `None` when the server closes the connection first;
/// bounded by `common::WAIT`.
async fn next_ping(s: &mut tokio::net::TcpStream) -> Option<[u8; 8]> {
    let until = tokio::time::Instant::now() + common::WAIT;
    loop {
        let mut head = [0u8; 9];
        let read = tokio::time::timeout_at(until, s.read_exact(&mut head)).await;
        if read.expect("neither a frame nor a close").is_err() {
            return None;
        }
        let len = u32::from_be_bytes([0, head[0], head[1], head[2]]) as usize;
        let mut payload = vec![0u8; len];
        let read = tokio::time::timeout_at(until, s.read_exact(&mut payload)).await;
        if read.expect("half a frame").is_err() {
            return None;
        }
        match (head[3], head[4] & ACK) {
            (SETTINGS, 0) => {
                let _ = s.write_all(&h2_frame(SETTINGS, ACK, &[])).await;
            }
            (PING, 0) => return Some(payload.try_into().expect("an 8-byte PING")),
            _ => {}
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_keepalive_pings_connections_and_closes_one_that_does_not_answer() {
    let server = ready(&[
        "--grpc-keepalive-interval-s",
        "1",
        "--grpc-keepalive-timeout-s",
        "3",
    ]);
    // It answers (tonic's client acknowledges the pings itself).
    let r = native(&server)
        .await
        .predict(pb::PredictRequest {
            image: common::golden_image(),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(!r.into_inner().predictions.is_empty());

    // A connection that acknowledges every PING is pinged again and again, not closed...
    let mut answering = h2_connection(server.grpc).await;
    // ...one that does not answer is closed.
    let mut silent = h2_connection(server.grpc).await;
    let keeps = tokio::spawn(async move {
        for n in 1..=3 {
            let Some(payload) = next_ping(&mut answering).await else {
                panic!("closed before PING {n}, though every PING was acknowledged");
            };
            answering
                .write_all(&h2_frame(PING, ACK, &payload))
                .await
                .unwrap();
        }
    });
    assert!(next_ping(&mut silent).await.is_some(), "no keepalive PING");
    assert_eq!(
        next_ping(&mut silent).await,
        None,
        "an unanswered PING closes the connection"
    );
    keeps.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_deadline_ms_query_option_gets_504_deadline_exceeded() {
    // A lone request waits 1.5 s for company: a 100 ms deadline passes first.
    let server = ready(&["--max-batch-size", "8", "--max-queue-delay-us", "1500000"]);
    let c = common::http();
    let base = server.base();
    let url = format!("{base}/v1/affordance?deadline_ms=100&heatmap=none");
    let (status, v) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 504, "{v}");
    assert_eq!(v["error"]["code"], "deadline_exceeded", "{v}");
    // The engine gave up on it (not the client, not a transport timeout).
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(
        common::metric(&text, r#"sea_rejected_total{reason="deadline"}"#),
        1.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_reloads_a_model_repository_and_serves_its_new_version() {
    let root = common::repository("flags-sighup");
    common::add_version(&root, "gamma", "1");
    let server = ready(&["--model-repository", root.to_str().unwrap()]);
    let c = common::http();
    let base = server.base();
    let version = |v: Value| v["version"].as_str().unwrap_or_default().to_string();
    let model = common::get_json(&c, format!("{base}/v1/models/gamma")).await;
    assert_eq!(version(model), "1");

    common::add_version(&root, "gamma", "2");
    let from = server.log_len();
    server.signal(libc::SIGHUP);
    let done = server.wait_log(from, "the SIGHUP reload", |v| {
        let m = v["fields"]["message"].as_str().unwrap_or("");
        m.starts_with("SIGHUP: reload")
    });
    assert_eq!(done["fields"]["message"], "SIGHUP: reloaded", "{done}");
    let models = done["fields"]["models"].as_str().unwrap_or_default();
    assert!(models.contains("gamma 2"), "{done}");

    let model = common::get_json(&c, format!("{base}/v1/models/gamma")).await;
    assert_eq!(version(model), "2");
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/models/gamma/versions/2/ready")).await,
        200
    );
    let url = format!("{base}/v1/models/gamma/affordance?heatmap=none");
    let (status, v) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["model"]["version"], "2", "{v}");
    drop(server);
    let _ = std::fs::remove_dir_all(&root);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_frames_on_predict_stream_and_bgra8_on_http_and_predict() {
    let server = ready(&[]);
    let c = common::http();
    let (rgb, want) = scene_and_answer(&c, &server.base()).await;
    let (w, h) = rgb.dimensions();
    let (bgra, stride) = bgra8(&rgb, 12);

    // bgra8 over HTTP, rows padded.
    let url = format!(
        "{}/v1/affordance?top_k=3&heatmap=none&pixel_format=bgra8&width={w}&height={h}&row_stride={stride}",
        server.base()
    );
    let (status, v) = common::post(&c, &url, "application/octet-stream", bgra.clone()).await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(http_ranked(&v), want, "bgra8 over HTTP");

    // bgra8 over unary Predict.
    let raw = |format: pb::PixelFormat, row_stride: u32, data: Vec<u8>| pb::RawImage {
        width: w,
        height: h,
        pixel_format: format as i32,
        row_stride,
        data,
    };
    let frame = |id: u64, raw: Option<pb::RawImage>, image: Vec<u8>| pb::PredictRequest {
        raw,
        image,
        frame_id: id,
        top_k: 3,
        heatmap: pb::HeatmapEncoding::None as i32,
        ..Default::default()
    };
    let bgra_frame = || raw(pb::PixelFormat::Bgra8, stride, bgra.clone());
    let mut g = native(&server).await;
    let r = g
        .predict(frame(0, Some(bgra_frame()), vec![]))
        .await
        .unwrap();
    assert_same(&ranked(&r.into_inner()), &want, "bgra8 over Predict");

    // PredictStream: rgb8 and bgra8 frames, a frame of the wrong size (answered with an
    // error, the stream goes on) and the encoded image, answered in order.
    let frames = vec![
        frame(
            1,
            Some(raw(pb::PixelFormat::Rgb8, 0, rgb.as_raw().clone())),
            vec![],
        ),
        frame(2, Some(bgra_frame()), vec![]),
        frame(3, Some(raw(pb::PixelFormat::Rgb8, 0, vec![0; 10])), vec![]),
        frame(4, None, common::golden_image()),
    ];
    let answers = answers_of(&mut g, frames).await;
    assert_eq!(
        answers.iter().map(|r| r.frame_id).collect::<Vec<_>>(),
        [1, 2, 3, 4]
    );
    for (r, what) in [(&answers[0], "rgb8 frame"), (&answers[1], "bgra8 frame")] {
        assert!(r.error.is_none(), "{what}: {r:?}");
        assert_eq!((r.width, r.height), (w, h), "{what}");
        assert_same(&ranked(r), &want, what);
    }
    let e = answers[2].error.as_ref().expect("the short frame's error");
    assert_eq!(e.code, "undecodable_image", "{e:?}");
    assert!(e.message.contains("row_stride × height"), "{e:?}");
    assert!(answers[3].error.is_none(), "{:?}", answers[3]);
    assert_eq!(answers[3].predictions.len(), 3);
}

/// An OIP BYTES tensor's elements (each a 4-byte little-endian length, then the bytes).
fn bytes_elements(mut raw: &[u8]) -> Vec<String> {
    let mut out = Vec::new();
    while raw.len() >= 4 {
        let n = u32::from_le_bytes(raw[..4].try_into().unwrap()) as usize;
        out.push(String::from_utf8(raw[4..4 + n].to_vec()).unwrap());
        raw = &raw[4 + n..];
    }
    out
}

/// The raw contents of `name` in an OIP gRPC answer.
fn output<'a>(r: &'a oip::ModelInferResponse, name: &str) -> &'a [u8] {
    let i = r
        .outputs
        .iter()
        .position(|t| t.name == name)
        .unwrap_or_else(|| panic!("no output {name}: {r:?}"));
    &r.raw_output_contents[i]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oip_grpc_takes_uint8_frames() {
    let server = ready(&[]);
    let c = common::http();
    let (rgb, want) = scene_and_answer(&c, &server.base()).await;
    let (w, h) = (i64::from(rgb.width()), i64::from(rgb.height()));
    let mut o = oip_client(&server).await;
    let asked = |mut r: oip::ModelInferRequest| {
        r.parameters.insert(
            "top_k".into(),
            oip::InferParameter {
                parameter_choice: Some(oip::infer_parameter::ParameterChoice::Int64Param(3)),
            },
        );
        r.outputs = ["captions", "scores"]
            .map(
                |name| oip::model_infer_request::InferRequestedOutputTensor {
                    name: name.into(),
                    ..Default::default()
                },
            )
            .into();
        r
    };

    // Two RGB frames [2, H, W, 3] in raw_input_contents.
    let two = [rgb.as_raw().clone(), rgb.as_raw().clone()].concat();
    let r = o
        .model_infer(asked(oip_request("UINT8", vec![2, h, w, 3], two)))
        .await
        .unwrap()
        .into_inner();
    let captions = bytes_elements(output(&r, "captions"));
    let expected: Vec<String> = want.iter().map(|(c, _)| c.clone()).collect();
    assert_eq!(captions, [expected.clone(), expected.clone()].concat());
    let scores: Vec<f32> = output(&r, "scores")
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    for (got, (_, score)) in scores.iter().zip(want.iter().chain(&want)) {
        assert!((f64::from(*got) - score).abs() < 1e-6, "{got} vs {score}");
    }

    // One RGBA frame [1, H, W, 4] in typed uint_contents.
    let rgba: Vec<u32> = rgb
        .pixels()
        .flat_map(|p| [p[0], p[1], p[2], 255].map(u32::from))
        .collect();
    let mut req = oip_request("UINT8", vec![1, h, w, 4], vec![]);
    req.raw_input_contents.clear();
    req.inputs[0].contents = Some(oip::InferTensorContents {
        uint_contents: rgba,
        ..Default::default()
    });
    let r = o.model_infer(asked(req)).await.unwrap().into_inner();
    assert_eq!(bytes_elements(output(&r, "captions")), expected);

    // The byte count must match the shape exactly.
    let e = o
        .model_infer(oip_request("UINT8", vec![1, h, w, 3], vec![0; 10]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert!(e.message().contains("needs"), "{e}");
}

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predict_stream_freshness_max_age_ms_and_latest_only() {
    // A batch closes with 2 images, or 5 s after its first: two frames of one stream are
    // computed together, and a lone frame waits in the queue.
    let server = ready(&["--max-batch-size", "2", "--max-queue-delay-us", "5000000"]);
    let (c, base) = (common::http(), server.base());
    let mut g = native(&server).await;
    let frame = |id: u64| pb::PredictRequest {
        image: common::golden_image(),
        frame_id: id,
        top_k: 3,
        heatmap: pb::HeatmapEncoding::None as i32,
        ..Default::default()
    };
    let code = |r: &pb::PredictResponse| r.error.as_ref().map(|e| e.code.clone());

    // Captured a minute ago with a 100 ms budget: stale on arrival, never computed.
    let long_ago = unix_us() - 60_000_000;
    let old = pb::PredictRequest {
        capture_time_us: long_ago,
        max_age_ms: 100,
        ..frame(1)
    };
    let answers = answers_of(&mut g, vec![old]).await;
    assert_eq!(answers.len(), 1);
    assert_eq!(code(&answers[0]).as_deref(), Some("stale"), "{answers:?}");
    let message = &answers[0].error.as_ref().unwrap().message;
    assert!(message.contains("older than"), "{message}");
    assert_eq!(answers[0].capture_time_us, long_ago, "capture time echoed");
    assert!(answers[0].predictions.is_empty());

    // A lone frame (age counted from its arrival) waits 5 s for company, past its 1 s: stale.
    let waits = pb::PredictRequest {
        max_age_ms: 1000,
        ..frame(2)
    };
    let answers = answers_of(&mut g, vec![waits]).await;
    assert_eq!(code(&answers[0]).as_deref(), Some("stale"), "{answers:?}");

    // latest_only: frame 4 supersedes frame 3, sent once frame 3 is past its arrival check
    // (preprocessed: queued). The batch [3, 4] closes at once and the model thread answers 3
    // `superseded`; had frame 3 reached the queue after 4 was read, it would be refused there,
    // and 4 computed alone after 5 s: the same answers.
    let preprocessed = "sea_preprocess_duration_seconds_count";
    let before = common::metric(&common::metrics_text(&c, &base).await, preprocessed);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut stream = g
        .predict_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let latest = |id| pb::PredictRequest {
        latest_only: true,
        ..frame(id)
    };
    tx.send(latest(3)).await.unwrap();
    common::wait_metric(&c, &base, preprocessed, |v| v > before).await;
    tx.send(latest(4)).await.unwrap();
    drop(tx);
    let mut answers = Vec::new();
    while let Some(r) = stream.next().await {
        answers.push(r.unwrap());
    }
    let codes: Vec<_> = answers.iter().map(|r| (r.frame_id, code(r))).collect();
    assert_eq!(
        codes,
        [(3, Some("superseded".into())), (4, None)],
        "{answers:?}"
    );
    assert_eq!(answers[1].predictions.len(), 3);

    // Without latest_only the same two frames are both computed, together (frame 6 is read
    // well within the 5 s that frame 5 waits for company).
    let answers = answers_of(&mut g, vec![frame(5), frame(6)]).await;
    assert!(answers.iter().all(|r| r.error.is_none()), "{answers:?}");
    assert_eq!(answers[1].batch_size, 2, "{answers:?}");

    let text = common::metrics_text(&c, &base).await;
    for (reason, want) in [("stale", 2.0), ("superseded", 1.0)] {
        let series = format!(r#"sea_rejected_total{{reason="{reason}"}}"#);
        assert_eq!(common::metric(&text, &series), want, "{series}");
    }
}
