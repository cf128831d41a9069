//! Connection-level protection on real listeners: slow-loris header and body timeouts, the
//! gRPC first-bytes timeout, the connection limit, TLS on both servers and the separate
//! admin address.

use crate::common;

use std::time::{Duration, Instant};

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Reads until the peer closes (or `limit` after `t0` passes); returns what arrived and
/// when, after `t0`, it closed.
async fn read_until_closed(
    s: &mut TcpStream,
    t0: Instant,
    limit: Duration,
) -> (String, Option<Duration>) {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout_at((t0 + limit).into(), s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => {
                return (String::from_utf8_lossy(&got).into(), Some(t0.elapsed()));
            }
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => return (String::from_utf8_lossy(&got).into(), None),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_clients_are_cut_off_and_the_server_keeps_serving() {
    let (server, base) =
        common::start(&["--header-read-timeout-s", "1", "--body-read-timeout-s", "1"]).await;

    // Half a request head, then silence: closed after the header-read timeout.
    let t0 = Instant::now();
    let mut head = TcpStream::connect(server.http_addr).await.unwrap();
    head.write_all(b"POST /v1/affordance HTTP/1.1\r\nhost: x\r\n")
        .await
        .unwrap();
    // A connection that never sends a byte.
    let mut idle = TcpStream::connect(server.http_addr).await.unwrap();
    // A full head, then 10 of 1000 body bytes: 408 after the body-read timeout.
    let mut body = TcpStream::connect(server.http_addr).await.unwrap();
    body.write_all(b"POST /v1/affordance HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: 1000\r\n\r\n0123456789")
        .await
        .unwrap();
    // gRPC: a connection that never sends the HTTP/2 preface.
    let mut grpc_idle = TcpStream::connect(server.grpc_addr).await.unwrap();

    for (name, s) in [
        ("head", &mut head),
        ("idle", &mut idle),
        ("grpc", &mut grpc_idle),
    ] {
        let (_, closed) = read_until_closed(s, t0, Duration::from_secs(30)).await;
        let closed = closed.unwrap_or_else(|| panic!("{name}: connection still open after 30 s"));
        assert!(
            closed >= Duration::from_millis(900),
            "{name}: closed too early ({closed:?})"
        );
    }
    let (answer, closed) = read_until_closed(&mut body, t0, Duration::from_secs(30)).await;
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("request_timeout"), "{answer}");
    assert!(closed.is_some());

    let ok = common::http()
        .post(format!("{base}/v1/affordance"))
        .header("content-type", "image/jpeg")
        .body(common::golden_image())
        .send()
        .await
        .unwrap();
    assert_eq!(ok.status(), 200);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_limit_are_turned_away_with_503() {
    let (server, base) = common::start(&["--max-connections", "2"]).await;
    let held = [
        TcpStream::connect(server.http_addr).await.unwrap(),
        TcpStream::connect(server.http_addr).await.unwrap(),
    ];
    let open = || {
        server
            .state
            .metrics
            .connections
            .with_label_values(&["http"])
            .get()
    };
    wait_until("both connections accepted", || open() == 2).await;
    // Turned away at once (the two held connections stay open: it did not wait for a slot).
    let mut third = TcpStream::connect(server.http_addr).await.unwrap();
    let (answer, closed) =
        read_until_closed(&mut third, Instant::now(), Duration::from_secs(30)).await;
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(
        answer.contains("retry-after: 1") && answer.contains("\"overloaded\""),
        "{answer}"
    );
    assert!(
        closed.is_some(),
        "the server closes the connection it turned away"
    );
    drop(held);
    wait_until("the held connections closed", || open() == 0).await;
    let c = common::http();
    let text = common::metrics_text(&c, &base).await;
    assert!(common::metric(&text, r#"sea_connections_rejected_total{listener="http"}"#) >= 1.0);
    common::stop(server).await;
}

/// A self-signed certificate for `localhost` in PEM files; returns (cert path, key path, cert PEM).
pub(crate) fn certificate(dir: &std::path::Path) -> (String, String, String) {
    let c = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, c.cert.pem()).unwrap();
    std::fs::write(&key, c.signing_key.serialize_pem()).unwrap();
    (
        cert.display().to_string(),
        key.display().to_string(),
        c.cert.pem(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_on_http_and_grpc() {
    let dir = common::scratch("tls");
    let (cert, key, pem) = certificate(&dir);
    let (server, _) = common::start(&["--tls-cert", &cert, "--tls-key", &key]).await;
    let https = format!("https://localhost:{}", server.http_addr.port());
    let c = reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(pem.as_bytes()).unwrap())
        .timeout(common::CLIENT_TIMEOUT)
        .build()
        .unwrap();
    let r = c
        .post(format!("{https}/v1/affordance?top_k=1"))
        .header("content-type", "image/jpeg")
        .body(common::golden_image())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // Plain HTTP on the TLS port does not get an answer.
    let plain = common::http()
        .get(format!("http://{}/healthz", server.http_addr))
        .send()
        .await;
    assert!(plain.is_err() || !plain.unwrap().status().is_success());

    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&pem))
        .domain_name("localhost");
    let channel = common::endpoint(format!("https://localhost:{}", server.grpc_addr.port()))
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let reply = AffordanceClient::new(channel)
        .predict(pb::PredictRequest {
            image: common::golden_image(),
            top_k: 1,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.predictions.len(), 1);
    common::stop(server).await;
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_routes_live_only_on_the_admin_address() {
    let (server, base) = common::start(&["--admin-addr", "127.0.0.1:0"]).await;
    let admin = format!("http://{}", server.admin_addr.expect("admin listener"));
    let c = common::http();
    let on_public = c.post(format!("{base}/admin/reload")).send().await.unwrap();
    assert_eq!(on_public.status(), 404);
    let on_admin = c
        .post(format!("{admin}/admin/reload"))
        .send()
        .await
        .unwrap();
    assert_eq!(on_admin.status(), 200);
    assert_eq!(common::get_status(&c, format!("{admin}/readyz")).await, 200);
    assert_eq!(
        common::get_status(&c, format!("{admin}/v1/model")).await,
        404
    );
    assert_eq!(
        common::get_status(&c, format!("{base}/v1/model")).await,
        200
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_during_the_drain_get_503_and_connection_close_not_a_reset() {
    let (server, _) = common::start(&["--drain-grace-ms", "2000"]).await;
    let mut conn = TcpStream::connect(server.http_addr).await.unwrap();
    conn.write_all(b"GET /readyz HTTP/1.1\r\nhost: x\r\n\r\n")
        .await
        .unwrap();
    let mut buf = [0u8; 4096];
    let n = conn.read(&mut buf).await.unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));

    let state = server.state.clone();
    let drain = tokio::spawn(server.shutdown(Duration::from_secs(10)));
    wait_until("the drain", || state.is_draining()).await;
    let image = common::golden_image();
    let head = format!(
        "POST /v1/affordance HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: {}\r\n\r\n",
        image.len()
    );
    conn.write_all(head.as_bytes()).await.unwrap();
    conn.write_all(&image).await.unwrap();
    let (answer, closed) =
        read_until_closed(&mut conn, Instant::now(), Duration::from_secs(30)).await;
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(
        answer.contains("connection: close") && answer.contains("not_ready"),
        "{answer}"
    );
    assert!(
        closed.is_some(),
        "the server closes the connection after its answer"
    );
    drain.await.unwrap().unwrap();
}

/// Waits until `done` holds, polling (bounded by `common::WAIT`).
async fn wait_until(what: &str, done: impl Fn() -> bool) {
    let until = Instant::now() + common::WAIT;
    while !done() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}
