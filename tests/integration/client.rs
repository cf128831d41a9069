//! The Rust client (`clients/rust`, crate `sea-client`) against a real server: encoded and
//! raw frames of every pixel format, intent queries, streams (in order, stale and superseded
//! frames typed), heatmaps as arrays, retries that honour `retry-after`, deadlines, API keys,
//! TLS, client certificates and the version check on connect.

use std::time::{Duration, SystemTime};

use futures::StreamExt;
use image::{DynamicImage, ImageFormat, RgbImage};
use sea_client::{
    Client, Code, Error, Frame, HeatmapEncoding, Image, Options, PixelFormat, RawImage,
    StreamOptions,
};

use crate::common;

fn url(server: &sea_serve::server::Server) -> String {
    format!("http://{}", server.grpc_addr)
}

async fn client(server: &sea_serve::server::Server) -> Client {
    Client::builder(url(server))
        .timeout(common::CLIENT_TIMEOUT)
        .connect()
        .await
        .expect("the client connects")
}

/// The golden image's pixels.
fn golden_rgb() -> RgbImage {
    image::load_from_memory(&common::golden_image())
        .unwrap()
        .into_rgb8()
}

/// The same pixels in `format`, rows padded by 5 bytes.
fn raw(rgb: &RgbImage, format: PixelFormat) -> RawImage {
    let (w, h) = rgb.dimensions();
    let stride = w * format.channels() + 5;
    let mut data = Vec::with_capacity((stride * h) as usize);
    for row in rgb.rows() {
        for p in row {
            let [r, g, b] = p.0;
            match format {
                PixelFormat::Rgb8 => data.extend([r, g, b]),
                PixelFormat::Bgr8 => data.extend([b, g, r]),
                PixelFormat::Rgba8 => data.extend([r, g, b, 255]),
                PixelFormat::Bgra8 => data.extend([b, g, r, 255]),
                PixelFormat::Mono8 => data.push(r),
                // Lossy (chroma shared by two pixels): not among the formats compared here.
                PixelFormat::Yuv422 | PixelFormat::Yuv422Yuy2 => unreachable!("{format:?}"),
            }
        }
        data.extend([0xAB; 5]);
    }
    RawImage::new(w, h, format, stride, data).unwrap()
}

fn exact() -> Options {
    Options::new().top_k(3).heatmap(HeatmapEncoding::RawF32)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predicts_encoded_and_raw_frames_of_every_format_alike() {
    let (server, _) = common::start(&[]).await;
    let c = client(&server).await;
    assert_eq!(c.server_info().name, "sea-serve");
    assert_eq!(c.server_info().version, env!("CARGO_PKG_VERSION"));

    let jpeg = c
        .predict(
            Image::encoded(common::golden_image()),
            Options::new().top_k(3),
        )
        .await
        .unwrap();
    assert_eq!(
        (jpeg.model_name.as_str(), jpeg.intentions.len()),
        ("sea-tiny", 3)
    );
    assert!(jpeg.intentions[0].caption.starts_with("I will "));
    let map = jpeg.intentions[0].heatmap.as_ref().expect("top-1 heatmap");
    let values = map.values().unwrap();
    assert_eq!(values.dim(), (jpeg.height as usize, jpeg.width as usize));
    assert!(values.iter().all(|v| (0.0..=1.0).contains(v)));
    let (px, py) = map.peak.unwrap();
    assert_eq!(
        values[[py as usize, px as usize]],
        values.fold(0.0, |m, v| v.max(m))
    );
    assert_eq!(
        map.to_image(px, py),
        (px as f32, py as f32),
        "image-size map: scale 1"
    );
    assert!(
        jpeg.intentions[1].heatmap.is_none(),
        "top-1 only by default"
    );

    // The same pixels, raw in each layout or as a PNG, give the same answer; mono8 as the
    // PNG of its gray image.
    let rgb = golden_rgb();
    let png = |img: DynamicImage| Image::encoded(common::encode(&img, ImageFormat::Png));
    let color = c
        .predict(png(DynamicImage::ImageRgb8(rgb.clone())), exact())
        .await
        .unwrap();
    let gray_rgb = image::GrayImage::from_fn(rgb.width(), rgb.height(), |x, y| {
        image::Luma([rgb.get_pixel(x, y).0[0]])
    });
    let gray = c
        .predict(png(DynamicImage::ImageLuma8(gray_rgb.clone())), exact())
        .await
        .unwrap();
    for format in [
        PixelFormat::Rgb8,
        PixelFormat::Bgr8,
        PixelFormat::Rgba8,
        PixelFormat::Bgra8,
        PixelFormat::Mono8,
    ] {
        let want = if format == PixelFormat::Mono8 {
            &gray
        } else {
            &color
        };
        let got = c.predict(raw(&rgb, format), exact()).await.unwrap();
        assert_same(&got, want, &format!("{format:?}"));
    }
    // image buffers convert without a copy into packed frames.
    let got = c.predict(rgb.clone(), exact()).await.unwrap();
    assert_same(&got, &color, "RgbImage");
    let got = c.predict(gray_rgb, exact()).await.unwrap();
    assert_same(&got, &gray, "GrayImage");

    // 8-bit maps: the float values rounded to 1/255; as an image, value × 255.
    let u8 = c
        .predict(rgb.clone(), exact().heatmap(HeatmapEncoding::U8))
        .await
        .unwrap();
    let (a, b) = (
        heatmap(&u8).values().unwrap(),
        heatmap(&color).values().unwrap(),
    );
    let worst = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(
        worst <= 0.5 / 255.0 + 1e-6,
        "u8 vs float maps differ by {worst}"
    );
    let levels = heatmap(&u8).image().unwrap();
    assert_eq!(levels.dimensions(), (u8.width, u8.height));
    assert_eq!(
        heatmap(&color).image().unwrap(),
        levels,
        "float map as 8-bit levels"
    );

    // A client-side size check, before anything is sent.
    let short = RawImage::new(4, 4, PixelFormat::Rgb8, 12, vec![0; 47]).unwrap_err();
    assert_eq!(short.code(), Code::InvalidRequest, "{short}");
    // A server error: the server's machine code, typed.
    let e = c
        .predict(Image::encoded(b"not an image".to_vec()), Options::new())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::UndecodableImage, "{e}");
    assert!(matches!(
        e,
        Error::Status {
            status: tonic::Code::InvalidArgument,
            ..
        }
    ));
    common::stop(server).await;
}

fn heatmap(a: &sea_client::Answer) -> &sea_client::Heatmap {
    a.intentions[0].heatmap.as_ref().expect("a heatmap")
}

fn assert_same(got: &sea_client::Answer, want: &sea_client::Answer, what: &str) {
    let captions = |a: &sea_client::Answer| -> Vec<String> {
        a.intentions.iter().map(|i| i.caption.clone()).collect()
    };
    assert_eq!(captions(got), captions(want), "{what}");
    let (g, w) = (
        heatmap(got).values().unwrap(),
        heatmap(want).values().unwrap(),
    );
    assert_eq!(g.dim(), w.dim(), "{what}");
    let worst = g
        .iter()
        .zip(w.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(worst < 1e-5, "{what}: heatmaps differ by {worst}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn intent_queries_and_model_metadata() {
    let (server, _) = common::start(&[]).await;
    let c = client(&server).await;
    let img = || Image::encoded(common::golden_image());
    let a = c
        .predict(
            img(),
            Options::new()
                .top_k(5)
                .action("pour")
                .text("I will hold the bottle"),
        )
        .await
        .unwrap();
    assert!(!a.intentions.is_empty() && a.intentions.iter().all(|i| i.action == "pour"));
    let q = a.query.expect("the text query's answer");
    assert_eq!(q.nearest[0].caption, "I will hold the bottle");
    assert!(q.nearest[0].similarity >= 0.999);
    assert!(q.heatmap.is_some());
    let e = c
        .predict(img(), Options::new().action("fly"))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::UnknownLabel, "{e}");
    // Priority levels: two by default.
    let low = c.predict(img(), Options::new().priority(2)).await.unwrap();
    assert!(!low.intentions.is_empty());
    let e = c
        .predict(img(), Options::new().priority(3))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidOptions, "{e}");
    // A grid-size map: its pixels' centres in image pixels (half-pixel centres).
    let grid = c
        .predict(img(), Options::new().heatmap_size("grid"))
        .await
        .unwrap();
    let map = grid.intentions[0].heatmap.as_ref().unwrap();
    assert!(map.width < grid.width && map.scale.0 > 1.0, "{map:?}");
    assert_eq!(
        map.values().unwrap().dim(),
        (map.height as usize, map.width as usize)
    );
    assert_eq!(
        map.to_image(0, 0),
        (map.scale.0 / 2.0 - 0.5, map.scale.1 / 2.0 - 0.5)
    );

    let info = c.model(None).await.unwrap();
    assert_eq!(info.name, "sea-tiny");
    assert!(
        info.pairs
            .iter()
            .any(|p| p.caption == "I will hold the bottle")
    );
    let (models, default) = c.models().await.unwrap();
    assert_eq!(default, "sea-tiny");
    assert_eq!(models.len(), 1);
    assert_eq!(
        (models[0].name.as_str(), models[0].state.as_str()),
        ("sea-tiny", "READY")
    );
    let e = c.model(Some("nope")).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e}");
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_answer_in_order_with_stale_and_superseded_frames_typed_and_deadlines_hold() {
    // A batch waits 1.5 s for company, so frames of one stream sit in the queue together.
    let (server, _) = common::start(&[
        "--max-batch-size",
        "8",
        "--max-queue-delay-us",
        "1500000",
        "--stream-max-inflight",
        "4",
    ])
    .await;
    let c = client(&server).await;
    let frames = |n: usize| {
        let rgb = golden_rgb();
        futures::stream::iter((0..n).map(move |_| Frame::now(rgb.clone())))
    };
    let collect = |options: StreamOptions, frames| {
        let c = c.clone();
        async move {
            let answers = c.stream(frames, options).await.unwrap();
            answers.map(|a| a.unwrap()).collect::<Vec<_>>().await
        }
    };
    // latest_only: the third frame supersedes the two still queued; ids are the frames' order.
    let latest = StreamOptions {
        latest_only: true,
        options: Options::new().top_k(2),
        ..Default::default()
    };
    let out = collect(latest, frames(3).boxed()).await;
    assert_eq!(
        out.iter().map(|a| a.frame_id).collect::<Vec<_>>(),
        [0, 1, 2]
    );
    assert!(out[0].is_superseded() && out[1].is_superseded(), "{out:?}");
    let last = out[2]
        .result
        .as_ref()
        .expect("the latest frame is computed");
    assert_eq!(last.intentions.len(), 2);
    assert!(out[2].capture_time_us > 0 && last.capture_time_us == out[2].capture_time_us);

    // max_age: a frame captured a minute ago is stale; a fresh one (own id) is computed.
    let minute_ago = SystemTime::now() - Duration::from_secs(60);
    let old = Frame::new(golden_rgb()).id(70).captured_at(minute_ago);
    let fresh = Frame::now(Image::encoded(common::golden_image())).id(71);
    let aged = StreamOptions {
        max_age: Some(Duration::from_secs(30)),
        ..Default::default()
    };
    let out = collect(aged, futures::stream::iter([old, fresh]).boxed()).await;
    assert_eq!(out.iter().map(|a| a.frame_id).collect::<Vec<_>>(), [70, 71]);
    assert!(out[0].is_stale(), "{out:?}");
    assert!(out[1].result.is_ok(), "{out:?}");

    // A lone request waits 1.5 s in the queue for company: past a 300 ms deadline.
    let e = c
        .predict(
            golden_rgb(),
            Options::new().timeout(Duration::from_millis(300)),
        )
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e}");
    assert!(matches!(
        e,
        Error::Status {
            status: tonic::Code::DeadlineExceeded,
            ..
        }
    ));
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unavailable_is_retried_after_the_servers_wait_within_the_deadline() {
    let (server, base) = common::start(&[]).await;
    let c = client(&server).await;
    let http = common::http();
    let over_budget = "sea_rejected_total{reason=\"over_budget\"}";
    // The whole memory budget held: a request waits for it, then is refused UNAVAILABLE with
    // retry-after 1 s. Released after that refusal, the client's retry is computed.
    let budget = server.state.models.memory_budget();
    let held = budget
        .reserve(budget.total(), None, sea_serve::engine::Priority::TOP)
        .await
        .unwrap();
    let call = tokio::spawn({
        let c = c.clone();
        async move {
            c.predict(
                Image::encoded(common::golden_image()),
                Options::new().top_k(1),
            )
            .await
        }
    });
    common::wait_metric(&http, &base, over_budget, |v| v >= 1.0).await;
    drop(held);
    let answer = call.await.unwrap().expect("the retry is answered");
    assert_eq!(answer.intentions.len(), 1);

    // No retries: the refusal itself, with the server's code and wait.
    let held = budget
        .reserve(budget.total(), None, sea_serve::engine::Priority::TOP)
        .await
        .unwrap();
    let once = Client::builder(url(&server))
        .retries(0)
        .connect()
        .await
        .unwrap();
    let e = once
        .predict(Image::encoded(common::golden_image()), Options::new())
        .await
        .unwrap_err();
    match &e {
        Error::Status {
            code: Code::OverBudget,
            status: tonic::Code::Unavailable,
            retry_after: Some(wait),
            ..
        } => assert_eq!(*wait, Duration::from_secs(1)),
        other => panic!("{other:?}"),
    }
    // A deadline shorter than the server's wait: the refusal, without a retry past it.
    let before = common::metric(&common::metrics_text(&http, &base).await, over_budget);
    let e = c
        .predict(
            Image::encoded(common::golden_image()),
            Options::new().timeout(Duration::from_millis(500)),
        )
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::OverBudget, "{e}");
    let after = common::metric(&common::metrics_text(&http, &base).await, over_budget);
    assert_eq!(after, before + 1.0, "one attempt");
    drop(held);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_keys_tls_and_the_version_check() {
    let (server, _) = common::start(&["--api-key", "s3cret"]).await;
    let e = Client::connect(url(&server)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthorized, "{e}");
    let e = Client::builder(url(&server))
        .api_key("wrong")
        .connect()
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthorized, "{e}");
    let c = Client::builder(url(&server))
        .api_key("s3cret")
        .connect()
        .await
        .unwrap();
    let a = c
        .predict(
            Image::encoded(common::golden_image()),
            Options::new().top_k(1),
        )
        .await
        .unwrap();
    assert_eq!(a.intentions.len(), 1);
    common::stop(server).await;

    let dir = common::scratch("client-tls");
    let (cert, key, pem) = crate::edges::certificate(&dir);
    let (server, _) = common::start(&["--tls-cert", &cert, "--tls-key", &key]).await;
    let https = format!("https://localhost:{}", server.grpc_addr.port());
    let c = Client::builder(&https)
        .ca_pem(pem.clone())
        .connect()
        .await
        .unwrap();
    let a = c
        .predict(golden_rgb(), Options::new().top_k(1))
        .await
        .unwrap();
    assert_eq!(a.intentions.len(), 1);
    // Without the CA, the public roots do not trust a self-signed certificate.
    let e = Client::connect(&https).await.unwrap_err();
    assert_eq!(e.code(), Code::Transport, "{e:?}");
    // TLS material with an http:// URL is refused, never sent in plaintext.
    let e = Client::builder(url(&server))
        .ca_pem(pem)
        .connect()
        .await
        .unwrap_err();
    assert!(
        matches!(e, Error::Connect(ref m) if m.contains("https://")),
        "{e:?}"
    );
    common::stop(server).await;

    // Not a sea-serve: a gRPC server without sea.v1 (only the standard health service) fails
    // the version check with a clear message.
    let other =
        tonic::transport::Server::builder().add_service(tonic_health::server::health_reporter().1);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let serving = tokio::spawn(
        other.serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    let e = Client::connect(format!("http://{addr}")).await.unwrap_err();
    assert_eq!(e.code(), Code::Incompatible, "{e}");
    assert!(e.to_string().contains("GetServer"), "{e}");
    serving.abort();
}

/// A CA and two certificates it signed: the server's (for `localhost`) and a client's, each
/// as (cert PEM, key PEM); and the CA's PEM.
fn ca_and_leaves() -> (String, (String, String), (String, String)) {
    let mut params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    let ca =
        rcgen::CertifiedIssuer::self_signed(params, rcgen::KeyPair::generate().unwrap()).unwrap();
    let leaf = |name: &str| {
        let key = rcgen::KeyPair::generate().unwrap();
        let cert = rcgen::CertificateParams::new(vec![name.to_string()])
            .unwrap()
            .signed_by(&key, &ca)
            .unwrap();
        (cert.pem(), key.serialize_pem())
    };
    (ca.pem(), leaf("localhost"), leaf("robot-7"))
}

/// The client certificate reaches a server that requires one (mutual TLS). sea-serve's own
/// listener asks for none yet, so the real `sea.v1` service of a started server is put behind
/// a tonic listener that demands a certificate from the test's CA.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_certificates_reach_a_server_that_requires_them() {
    use sea_serve::api::native::grpc::{
        AffordanceService, pb::affordance_server::AffordanceServer,
    };
    use tonic::transport::{Certificate, Identity, ServerTlsConfig};
    let (server, _) = common::start(&[]).await;
    let (ca, (server_cert, server_key), (client_cert, client_key)) = ca_and_leaves();
    let tls = ServerTlsConfig::new()
        .identity(Identity::from_pem(&server_cert, &server_key))
        .client_ca_root(Certificate::from_pem(&ca));
    let service = AffordanceServer::new(AffordanceService::new(server.state.clone(), 4));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let serving = tokio::spawn(
        tonic::transport::Server::builder()
            .tls_config(tls)
            .unwrap()
            .add_service(service)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    let https = format!("https://localhost:{port}");
    let builder = || {
        Client::builder(&https)
            .ca_pem(ca.clone())
            .timeout(common::CLIENT_TIMEOUT)
    };
    let c = builder()
        .identity(client_cert, client_key)
        .connect()
        .await
        .expect("connects with the client certificate");
    let a = c
        .predict(golden_rgb(), Options::new().top_k(1))
        .await
        .unwrap();
    assert_eq!(a.intentions.len(), 1);
    // Without a certificate the handshake is refused: nothing is answered.
    let e = builder().connect().await.unwrap_err();
    assert_eq!(e.code(), Code::Transport, "{e:?}");
    serving.abort();
    common::stop(server).await;
}

#[allow(dead_code)] // its `main`
#[path = "../../clients/rust/examples/robot_client.rs"]
mod robot_client;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_robot_client_example_streams_a_folder() {
    let (server, _) = common::start(&[]).await;
    let folder = common::bundle().join("golden");
    let lines = robot_client::run(folder.to_str().unwrap(), &url(&server), Some("pour".into()))
        .await
        .unwrap();
    let images = std::fs::read_dir(&folder)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "jpg")
        })
        .count();
    let frames: Vec<_> = lines.iter().filter(|l| l.starts_with("frame ")).collect();
    assert_eq!(frames.len(), images, "{lines:#?}");
    // Every computed frame ranks only pouring, its best intention located in the image.
    let answered = lines.iter().filter(|l| l.starts_with("  1. ")).count();
    assert!(answered >= 1, "{lines:#?}");
    assert!(
        lines
            .iter()
            .filter(|l| l.starts_with("  "))
            .all(|l| l.contains("I will pour")),
        "{lines:#?}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("  1. ") && l.contains(" at ("))
    );
    common::stop(server).await;
}
