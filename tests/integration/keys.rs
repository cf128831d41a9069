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
fn folder(name: &str) -> common::Scratch {
    common::scratch(&format!("keys-{name}"))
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
    let dir = folder("scopes");
    let file = dir.join("keys.json");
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
    let dir = folder("broken");
    let file = dir.join("keys.json");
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

/// A CA and PEM files in a folder: the server's certificate for `localhost` and key, and
/// client identities (certificate + key PEM) by name — `arm` (CN `robot-arm-1`, from the
/// CA), `stranger` (the same CN from another CA), `expired` (from the CA, expired).
struct Pki {
    ca: String,
    ca_path: String,
    server_cert: String,
    server_key: String,
    clients: std::collections::HashMap<&'static str, String>,
}

impl Pki {
    /// A ready server with TLS, client certificates from this CA and an access log.
    fn serve(&self, extra: &[&str]) -> Spawned {
        let mut args = vec![
            "--tls-cert",
            &self.server_cert,
            "--tls-key",
            &self.server_key,
            "--tls-client-ca",
            &self.ca_path,
            "--access-log",
            "true",
        ];
        args.extend(extra);
        let server = Spawned::serve(&args);
        server.wait_ready();
        server
    }
}

fn pki(dir: &std::path::Path) -> Pki {
    let issuer = || {
        let mut params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        rcgen::CertifiedIssuer::self_signed(params, rcgen::KeyPair::generate().unwrap()).unwrap()
    };
    let (ca, other_ca) = (issuer(), issuer());
    let leaf = |cn: &str, by: &rcgen::CertifiedIssuer<'_, rcgen::KeyPair>, expired: bool| {
        let key = rcgen::KeyPair::generate().unwrap();
        let mut params = rcgen::CertificateParams::new(vec![cn.to_string()]).unwrap();
        params.distinguished_name = rcgen::DistinguishedName::new();
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, cn);
        if expired {
            params.not_before = rcgen::date_time_ymd(2020, 1, 1);
            params.not_after = rcgen::date_time_ymd(2021, 1, 1);
        }
        let cert = params.signed_by(&key, by).unwrap();
        (cert.pem(), key.serialize_pem())
    };
    std::fs::create_dir_all(dir).unwrap();
    let (cert, key) = leaf("localhost", &ca, false);
    let (server_cert, server_key) = (dir.join("server.pem"), dir.join("server.key"));
    std::fs::write(&server_cert, cert).unwrap();
    std::fs::write(&server_key, key).unwrap();
    let ca_path = dir.join("ca.pem");
    std::fs::write(&ca_path, ca.pem()).unwrap();
    let identity = |(c, k): (String, String)| format!("{c}{k}");
    let clients = [
        ("arm", identity(leaf("robot-arm-1", &ca, false))),
        ("stranger", identity(leaf("robot-arm-1", &other_ca, false))),
        ("expired", identity(leaf("robot-arm-1", &ca, true))),
    ]
    .into();
    Pki {
        ca: ca.pem(),
        ca_path: ca_path.display().to_string(),
        server_cert: server_cert.display().to_string(),
        server_key: server_key.display().to_string(),
        clients,
    }
}

fn https_client(pki: &Pki, identity: Option<&str>) -> reqwest::Client {
    let mut b = reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(pki.ca.as_bytes()).unwrap())
        .timeout(common::CLIENT_TIMEOUT);
    if let Some(name) = identity {
        let pem = pki.clients[name].as_bytes();
        b = b.identity(reqwest::Identity::from_pem(pem).unwrap());
    }
    b.build().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_certificates_are_verified_name_the_caller_and_carry_scopes() {
    let dir = folder("mtls");
    let pki = pki(&dir);
    let keys = dir.join("keys.json");
    std::fs::write(
        &keys,
        r#"{"keys": [{"name": "arm", "certificate": "robot-arm-1", "scopes": ["predict"]},
                     {"name": "ops", "key": "ops-secret", "scopes": ["models"]}]}"#,
    )
    .unwrap();
    let server = pki.serve(&[
        "--api-keys-file",
        keys.to_str().unwrap(),
        "--admin-addr",
        "127.0.0.1:0",
    ]);
    let https = format!("https://localhost:{}", server.http);
    let predict = |c: &reqwest::Client| {
        c.post(format!("{https}/v1/affordance?heatmap=none"))
            .header("content-type", "image/jpeg")
            .body(common::golden_image())
            .send()
    };
    let arm = https_client(&pki, Some("arm"));
    assert_eq!(predict(&arm).await.unwrap().status(), 200);
    // Model control lives on the admin listener (mutual TLS there too).
    let index = format!(
        "https://localhost:{}/v2/repository/index",
        server.admin.unwrap()
    );
    let r = arm.post(&index).send().await.unwrap();
    assert_eq!(r.status(), 403, "the certificate's entry lacks `models`");
    let r = arm
        .post(&index)
        .header("authorization", OPS)
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.status(),
        200,
        "a key beside the certificate is what counts"
    );
    // Refused in the handshake: no certificate, another CA's, an expired one.
    for who in [None, Some("stranger"), Some("expired")] {
        let r = predict(&https_client(&pki, who)).await;
        assert!(r.is_err(), "{who:?}: {r:?}");
    }
    // The admin listener's reload on the same terms; without a certificate, no handshake.
    let admin = format!("https://localhost:{}/admin/reload", server.admin.unwrap());
    let r = arm
        .post(&admin)
        .header("authorization", OPS)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{:?}", r.text().await);
    let r = arm.post(&admin).send().await.unwrap();
    assert_eq!(r.status(), 403, "the certificate's entry lacks `models`");
    for who in [None, Some("stranger")] {
        let r = https_client(&pki, who).post(&admin).send().await;
        assert!(r.is_err(), "admin, {who:?}: {r:?}");
    }
    server.wait_log(0, "the certificate's caller in the access log", |v| {
        v["fields"]["caller"] == "arm" && v["fields"]["route"] == "/v1/affordance"
    });

    // gRPC on the same terms.
    let tls = |who: Option<&str>| {
        let mut t = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(&pki.ca))
            .domain_name("localhost");
        if let Some(name) = who {
            t = t.identity(tonic::transport::Identity::from_pem(
                &pki.clients[name],
                &pki.clients[name],
            ));
        }
        common::endpoint(format!("https://localhost:{}", server.grpc))
            .tls_config(t)
            .unwrap()
    };
    let channel = tls(Some("arm")).connect().await.unwrap();
    let request = pb::PredictRequest {
        image: common::golden_image(),
        ..Default::default()
    };
    let mut g = AffordanceClient::new(channel.clone());
    assert!(g.predict(request.clone()).await.is_ok());
    let mut o = oip::grpc_inference_service_client::GrpcInferenceServiceClient::new(channel);
    let e = o
        .repository_index(oip::RepositoryIndexRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    let refused = match tls(Some("stranger")).connect().await {
        Err(_) => true,
        Ok(c) => AffordanceClient::new(c).predict(request).await.is_err(),
    };
    assert!(refused, "another CA's certificate");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn optional_client_certificates_let_others_in_and_name_those_who_have_one() {
    let dir = folder("mtls-optional");
    let pki = pki(&dir);
    let server = pki.serve(&["--tls-client-auth", "optional"]);
    let url = format!("https://localhost:{}/v1/model", server.http);
    for who in [None, Some("arm")] {
        let r = https_client(&pki, who).get(&url).send().await.unwrap();
        assert_eq!(r.status(), 200, "{who:?}");
    }
    // A certificate it cannot verify is still refused.
    assert!(
        https_client(&pki, Some("stranger"))
            .get(&url)
            .send()
            .await
            .is_err()
    );
    server.wait_log(0, "the certificate's name in the access log", |v| {
        v["fields"]["caller"] == "robot-arm-1"
    });
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fair_share_holds_each_client_to_its_rate_and_requests_in_flight() {
    let dir = folder("fair");
    let file = dir.join("keys.json");
    std::fs::write(
        &file,
        r#"{"keys": [{"name": "robot-1", "key": "robot-secret", "scopes": ["predict"]},
                     {"name": "bulk", "key": "bulk-secret", "scopes": ["predict", "metrics"],
                      "rate": 0.01, "burst": 2}]}"#,
    )
    .unwrap();
    // A default rate the robot never reaches here; the bulk job's own is far lower.
    let (server, base) = common::start(&[
        "--api-keys-file",
        file.to_str().unwrap(),
        "--client-rate",
        "1000",
        "--client-max-in-flight",
        "1",
    ])
    .await;
    let c = common::http();
    let img = common::golden_image();
    let predict = |key: &str| {
        c.post(format!("{base}/v1/affordance?heatmap=none"))
            .header("content-type", "image/jpeg")
            .header("authorization", key)
            .body(img.clone())
    };
    // The bulk key's burst of 2, then 429 with Retry-After; the robot is not held back.
    const BULK: &str = "Bearer bulk-secret";
    for _ in 0..2 {
        assert_eq!(status(predict(BULK), BULK).await.0, 200);
    }
    let r = predict(BULK).send().await.unwrap();
    assert_eq!(r.status(), 429);
    let wait: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(wait >= 1, "{wait}");
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "rate_limited");
    assert!(
        v["error"]["message"].as_str().unwrap().contains("\"bulk\""),
        "{v}"
    );
    for _ in 0..5 {
        assert_eq!(status(predict(ROBOT), ROBOT).await.0, 200);
    }

    // One request in flight: a second one from the robot is refused while the first's body
    // has not arrived (it is admitted on its head); once the first is answered, it is.
    // The first is sent by hand: its head and half its body, the rest held back.
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    let mut first = tokio::net::TcpStream::connect(server.http_addr)
        .await
        .unwrap();
    let head = format!(
        "POST /v1/affordance?heatmap=none HTTP/1.1\r\nhost: localhost\r\nauthorization: {ROBOT}\r\n\
         content-type: image/jpeg\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        img.len()
    );
    first.write_all(head.as_bytes()).await.unwrap();
    first.write_all(&img[..img.len() / 2]).await.unwrap();
    let holding = r#"sea_client_in_flight{client="robot-1"}"#;
    common::wait_metric(&c, &base, holding, |n| n == 1.0).await;
    let (s2, refused) = status(predict(ROBOT), ROBOT).await;
    assert_eq!(s2, 429);
    assert_eq!(refused, "rate_limited");
    first.write_all(&img[img.len() / 2..]).await.unwrap();
    let mut answer = String::new();
    tokio::time::timeout(common::CLIENT_TIMEOUT, first.read_to_string(&mut answer))
        .await
        .unwrap()
        .unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer:.200}");
    common::wait_metric(&c, &base, holding, |n| n == 0.0).await;
    assert_eq!(status(predict(ROBOT), ROBOT).await.0, 200);

    // A stream holds one slot for its whole life: a unary call of the robot's is refused
    // while its stream is open, and admitted once the stream has ended.
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let unary = || pb::PredictRequest {
        image: img.clone(),
        ..Default::default()
    };
    let (more, frames) = tokio::sync::mpsc::channel::<pb::PredictRequest>(1);
    let frames = tokio_stream::wrappers::ReceiverStream::new(frames);
    let mut open = g
        .predict_stream(with_key(frames, ROBOT))
        .await
        .unwrap()
        .into_inner();
    common::wait_metric(&c, &base, holding, |n| n == 1.0).await;
    let e = g.predict(with_key(unary(), ROBOT)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    drop(more);
    assert!(open.message().await.unwrap().is_none());
    common::wait_metric(&c, &base, holding, |n| n == 0.0).await;
    assert!(g.predict(with_key(unary(), ROBOT)).await.is_ok());

    // gRPC: a stream's frames count one by one against the bulk key's (spent) rate.
    let frames = tokio_stream::iter([pb::PredictRequest {
        image: img.clone(),
        frame_id: 7,
        ..Default::default()
    }]);
    let mut answers = g
        .predict_stream(with_key(frames, BULK))
        .await
        .unwrap()
        .into_inner();
    let a = answers.message().await.unwrap().unwrap();
    let e = a.error.expect("the frame is refused");
    assert_eq!((a.frame_id, e.code.as_str()), (7, "rate_limited"));
    assert!(answers.message().await.unwrap().is_none());
    let bulk_holding = r#"sea_client_in_flight{client="bulk"}"#;
    common::wait_metric(&c, &base, bulk_holding, |n| n == 0.0).await;
    let e = g.predict(with_key(unary(), BULK)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(e.metadata().get("retry-after").is_some());

    let text = common::metrics_text(&c, &base).await;
    let series = |client: &str, reason: &str| {
        format!(r#"sea_client_rejections_total{{client="{client}",reason="{reason}"}}"#)
    };
    assert_eq!(
        common::metric(&text, &series("bulk", "rate")),
        3.0,
        "{text}"
    );
    assert!(common::metric(&text, &series("robot-1", "in_flight")) >= 2.0);
    common::stop(server).await;
}
