//! `POST /v1/affordance` and the probes against a real server with `models/sea-tiny`.

use crate::common;

use std::time::Duration;

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use image::{DynamicImage, ImageFormat};
use serde_json::Value;

use common::post;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn answers_every_body_form_with_captions_and_heatmaps() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let url = format!("{base}/v1/affordance");
    let img = common::golden_image();

    let (s, raw) = post(
        &c,
        &format!("{url}?top_k=3&heatmaps=all"),
        "image/jpeg",
        img.clone(),
    )
    .await;
    assert_eq!(s, 200, "{raw}");
    let preds = raw["predictions"].as_array().unwrap();
    assert_eq!(preds.len(), 3);
    assert!(preds.iter().all(|p| p["heatmap"]["encoding"] == "png"));
    let top = &preds[0];
    assert!(top["caption"].as_str().unwrap().starts_with("I will "));
    let png = B64
        .decode(top["heatmap"]["data"].as_str().unwrap())
        .unwrap();
    let map = image::load_from_memory(&png).unwrap();
    assert_eq!(
        (map.width(), map.height()),
        (
            raw["image"]["width"].as_u64().unwrap() as u32,
            raw["image"]["height"].as_u64().unwrap() as u32
        )
    );
    let scores: Vec<f64> = preds.iter().map(|p| p["score"].as_f64().unwrap()).collect();
    assert!(scores.windows(2).all(|w| w[0] >= w[1]));

    let body = serde_json::json!({"image": B64.encode(&img), "top_k": 2, "heatmap": "raw", "threshold": 0.3});
    let (s, json) = post(
        &c,
        &url,
        "application/json",
        serde_json::to_vec(&body).unwrap(),
    )
    .await;
    assert_eq!(s, 200, "{json}");
    assert_eq!(json["predictions"].as_array().unwrap().len(), 2);
    let h = &json["predictions"][0]["heatmap"];
    let floats = B64.decode(h["data"].as_str().unwrap()).unwrap();
    assert_eq!(
        floats.len() as u64,
        4 * h["width"].as_u64().unwrap() * h["height"].as_u64().unwrap()
    );
    assert_eq!(h["threshold"].as_f64().unwrap() as f32, 0.3);
    assert!(json["predictions"][1].get("heatmap").is_none());
    assert_eq!(
        json["predictions"][0]["action"],
        raw["predictions"][0]["action"]
    );

    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(img.clone()).file_name("x.jpg"),
        )
        .text("heatmap", "none");
    let r = c.post(&url).multipart(form).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let mp: Value = r.json().await.unwrap();
    assert!(mp["predictions"][0].get("heatmap").is_none());
    assert_eq!(
        mp["predictions"][0]["caption"],
        raw["predictions"][0]["caption"]
    );

    let model: Value = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(model["name"], "sea-tiny");
    assert!(model["pairs"].as_array().unwrap().len() >= 12);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn decodes_every_supported_encoding_and_applies_exif() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let url = format!("{base}/v1/affordance?heatmap=none");
    let rgb = common::gradient(64, 48);
    let dynimg = DynamicImage::ImageRgb8(rgb.clone());
    let gray16 = DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(64, 48, |x, _| {
        image::Luma([(x * 1000) as u16])
    }));
    let rgba = DynamicImage::ImageRgba8(image::ImageBuffer::from_fn(64, 48, |x, y| {
        image::Rgba([x as u8, y as u8, 9, (x * 4) as u8])
    }));
    let palette = {
        // An indexed PNG: the `png` crate writes the palette.
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, 64, 48);
        enc.set_color(png::ColorType::Indexed);
        enc.set_palette(vec![255, 0, 0, 0, 255, 0, 0, 0, 255]);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&(0..64 * 48).map(|i| (i % 3) as u8).collect::<Vec<_>>())
            .unwrap();
        drop(w);
        out
    };
    let fixtures: Vec<(&str, Vec<u8>)> = vec![
        ("jpeg baseline", common::jpeg(&rgb, false, false, None)),
        ("jpeg progressive", common::jpeg(&rgb, true, false, None)),
        ("jpeg cmyk", common::jpeg(&rgb, false, true, None)),
        ("png rgb", common::encode(&dynimg, ImageFormat::Png)),
        (
            "png gray",
            common::encode(
                &DynamicImage::ImageLuma8(dynimg.to_luma8()),
                ImageFormat::Png,
            ),
        ),
        ("png 16-bit", common::encode(&gray16, ImageFormat::Png)),
        ("png palette", palette),
        ("png alpha", common::encode(&rgba, ImageFormat::Png)),
        ("webp", common::encode(&rgba, ImageFormat::WebP)),
        ("bmp", common::encode(&dynimg, ImageFormat::Bmp)),
        ("tiff", common::encode(&dynimg, ImageFormat::Tiff)),
        ("gif", common::encode(&rgba, ImageFormat::Gif)),
    ];
    for (name, bytes) in fixtures {
        let (s, v) = post(&c, &url, "image/*", bytes).await;
        assert_eq!(s, 200, "{name}: {v}");
        assert_eq!(
            (v["image"]["width"].as_u64(), v["image"]["height"].as_u64()),
            (Some(64), Some(48)),
            "{name}"
        );
    }
    // EXIF orientation 6 (rotate 90° clockwise) swaps the displayed size.
    let (s, v) = post(
        &c,
        &url,
        "image/jpeg",
        common::jpeg(&rgb, false, false, Some(6)),
    )
    .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        (v["image"]["width"].as_u64(), v["image"]["height"].as_u64()),
        (Some(48), Some(64))
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_its_4xx_and_the_server_stays_ready() {
    let (server, base) =
        common::start(&["--max-body-bytes", "200000", "--max-pixels", "1000000"]).await;
    let c = common::http();
    let url = format!("{base}/v1/affordance");
    let img = common::golden_image();
    let truncated = img[..img.len() / 3].to_vec();
    let png = common::encode(
        &DynamicImage::ImageRgb8(common::gradient(64, 48)),
        ImageFormat::Png,
    );
    let truncated_png = png[..png.len() / 2].to_vec();
    // (name, url, content type, body, status, error code)
    type Case<'a> = (&'a str, String, &'a str, Vec<u8>, u16, &'a str);
    let cases: Vec<Case> = vec![
        (
            "empty",
            url.clone(),
            "image/jpeg",
            vec![],
            400,
            "undecodable_image",
        ),
        (
            "not an image",
            url.clone(),
            "image/jpeg",
            b"hello, world".to_vec(),
            400,
            "undecodable_image",
        ),
        (
            "truncated jpeg",
            url.clone(),
            "image/jpeg",
            truncated,
            400,
            "undecodable_image",
        ),
        (
            "truncated png",
            url.clone(),
            "image/png",
            truncated_png,
            400,
            "undecodable_image",
        ),
        (
            "bomb",
            url.clone(),
            "image/png",
            common::png_bomb(50_000, 50_000),
            413,
            "too_large",
        ),
        (
            "zero size",
            url.clone(),
            "image/png",
            common::png_bomb(0, 10),
            400,
            "undecodable_image",
        ),
        (
            "oversize body",
            url.clone(),
            "image/jpeg",
            vec![0u8; 300_000],
            413,
            "too_large",
        ),
        (
            "wrong content type",
            url.clone(),
            "text/plain",
            img.clone(),
            415,
            "unsupported_media_type",
        ),
        (
            "top_k zero",
            format!("{url}?top_k=0"),
            "image/jpeg",
            img.clone(),
            422,
            "invalid_options",
        ),
        (
            "top_k huge",
            format!("{url}?top_k=100000"),
            "image/jpeg",
            img.clone(),
            422,
            "invalid_options",
        ),
        (
            "threshold",
            format!("{url}?threshold=1.5"),
            "image/jpeg",
            img.clone(),
            422,
            "invalid_options",
        ),
        (
            "bad encoding",
            format!("{url}?heatmap=jpeg"),
            "image/jpeg",
            img.clone(),
            422,
            "invalid_options",
        ),
        (
            "unknown option",
            format!("{url}?topk=3"),
            "image/jpeg",
            img.clone(),
            422,
            "invalid_options",
        ),
        (
            "bad json",
            url.clone(),
            "application/json",
            b"{not json".to_vec(),
            400,
            "bad_request",
        ),
        (
            "json without image",
            url.clone(),
            "application/json",
            b"{\"top_k\": 3}".to_vec(),
            400,
            "bad_request",
        ),
        (
            "bad base64",
            url.clone(),
            "application/json",
            b"{\"image\": \"@@@\"}".to_vec(),
            400,
            "bad_request",
        ),
        (
            "json with a misspelt option",
            url.clone(),
            "application/json",
            format!("{{\"image\": \"{}\", \"topk\": 3}}", B64.encode(&img)).into_bytes(),
            422,
            "invalid_options",
        ),
        (
            "json option of the wrong type",
            url.clone(),
            "application/json",
            format!("{{\"image\": \"{}\", \"top_k\": true}}", B64.encode(&img)).into_bytes(),
            422,
            "invalid_options",
        ),
        (
            "non-numeric query option",
            format!("{url}?threshold=high"),
            "image/jpeg",
            img.clone(),
            422,
            "invalid_options",
        ),
    ];
    for (name, u, ctype, body, want, code) in cases {
        let (s, v) = post(&c, &u, ctype, body).await;
        assert_eq!(s, want, "{name}: {v}");
        assert_eq!(v["error"]["code"], code, "{name}: {v}");
        let message = v["error"]["message"].as_str().unwrap_or("");
        assert!(!message.is_empty(), "{name}");
        if code == "invalid_options" && !name.starts_with("top_k") {
            // The message names the offending key.
            assert!(
                ["topk", "top_k", "threshold", "heatmap"]
                    .iter()
                    .any(|k| message.contains(k)),
                "{name}: {message}"
            );
        }
    }
    let ready = c.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 200);
    let (s, _) = post(&c, &url, "image/jpeg", img).await;
    assert_eq!(s, 200, "still serving after bad input");
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn probes_and_metrics_from_start_up() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    assert_eq!(common::get_status(&c, format!("{base}/healthz")).await, 200);
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    let text = common::metrics_text(&c, &base).await;
    for family in [
        "sea_requests_total",
        "sea_request_duration_seconds",
        "sea_queue_duration_seconds",
        "sea_preprocess_duration_seconds",
        "sea_inference_duration_seconds",
        "sea_batch_size",
        "sea_queue_depth",
        "sea_model_info",
    ] {
        assert!(
            text.contains(&format!("# TYPE {family} ")),
            "{family} missing before the first request"
        );
    }
    assert_eq!(
        common::metric(
            &text,
            &common::model_info_series(&common::shipped_version())
        ),
        1.0
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_requests_form_batches() {
    let (server, base) =
        common::start(&["--max-batch-size", "8", "--max-queue-delay-us", "200000"]).await;
    let c = common::http();
    let img = common::golden_image();
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let (c, url, img) = (
            c.clone(),
            format!("{base}/v1/affordance?heatmap=none"),
            img.clone(),
        );
        tasks.push(tokio::spawn(async move {
            c.post(url)
                .header("content-type", "image/jpeg")
                .body(img)
                .send()
                .await
                .unwrap()
                .json::<Value>()
                .await
                .unwrap()
        }));
    }
    let mut max_batch = 0;
    for t in tasks {
        max_batch = max_batch.max(t.await.unwrap()["batch_size"].as_u64().unwrap());
    }
    assert!(max_batch > 1, "no batch larger than one was formed");
    let text = common::metrics_text(&c, &base).await;
    let (sum, count) = (
        common::metric(&text, "sea_batch_size_sum"),
        common::metric(&text, "sea_batch_size_count"),
    );
    assert!(
        count >= 1.0 && sum / count > 1.0,
        "mean batch size {sum}/{count} from the metrics"
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn overload_sheds_with_503_and_loses_nothing() {
    let (server, base) = common::start(&[
        "--max-batch-size",
        "1",
        "--max-queue-size",
        "2",
        "--max-queue-delay-us",
        "0",
    ])
    .await;
    let c = common::http();
    let img = common::golden_image();
    let n = 40;
    let mut tasks = Vec::new();
    for _ in 0..n {
        let (c, url, img) = (
            c.clone(),
            format!("{base}/v1/affordance?heatmap=none"),
            img.clone(),
        );
        tasks.push(tokio::spawn(async move {
            let r = c
                .post(url)
                .header("content-type", "image/jpeg")
                .body(img)
                .send()
                .await
                .unwrap();
            let retry = r.headers().get("retry-after").is_some();
            (r.status().as_u16(), retry)
        }));
    }
    let (mut ok, mut shed) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            (200, _) => ok += 1,
            (503, true) => shed += 1,
            other => panic!("unexpected answer {other:?}"),
        }
    }
    assert_eq!(ok + shed, n, "every request answered exactly once");
    assert!(
        shed > 0,
        "a queue of 2 must shed some of {n} concurrent requests"
    );
    assert!(ok > 0);
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(
        common::metric(
            &text,
            "sea_requests_total{route=\"/v1/affordance\",status=\"200\"}"
        ) as usize,
        ok
    );
    assert_eq!(
        common::metric(
            &text,
            "sea_requests_total{route=\"/v1/affordance\",status=\"503\"}"
        ) as usize,
        shed
    );
    // Shed before decoding: only accepted images were preprocessed (warm-up bypasses it).
    assert_eq!(
        common::metric(&text, "sea_preprocess_duration_seconds_count") as usize,
        ok
    );
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn deadlines_and_departed_clients_are_not_computed() {
    // A lone request waits for the batch to fill or the 1.5 s delay to pass.
    let (server, base) =
        common::start(&["--max-batch-size", "8", "--max-queue-delay-us", "1500000"]).await;
    let c = common::http();
    let img = common::golden_image();
    let r = c
        .post(format!("{base}/v1/affordance"))
        .header("content-type", "image/jpeg")
        .header("x-sea-deadline-ms", "100")
        .body(img.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "deadline_exceeded");

    // A client that gives up: its queued image is dropped, not computed.
    let quick = reqwest::Client::builder()
        .timeout(Duration::from_millis(200))
        .build()
        .unwrap();
    let gone = quick
        .post(format!("{base}/v1/affordance"))
        .header("content-type", "image/jpeg")
        .body(img)
        .send()
        .await;
    assert!(gone.is_err());
    // Counted when its batch closes (1.5 s after it was queued), having been dropped.
    common::wait_metric(&c, &base, "sea_rejected_total{reason=\"cancelled\"}", |v| {
        v >= 1.0
    })
    .await;
    let text = common::metrics_text(&c, &base).await;
    assert!(common::metric(&text, "sea_rejected_total{reason=\"deadline\"}") >= 1.0);
    assert_eq!(
        common::metric(&text, "sea_batch_size_count"),
        0.0,
        "nothing was computed"
    );
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn heatmap_size_picks_the_resolution_and_states_the_scale() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let (iw, ih) = image::load_from_memory(&img)
        .map(|i| (i.width(), i.height()))
        .unwrap();
    let ask = |size: &str| {
        c.post(format!(
            "{base}/v1/affordance?heatmap=raw&top_k=1&heatmap_size={size}"
        ))
        .header("content-type", "image/jpeg")
        .body(img.clone())
        .send()
    };
    let longer = iw.max(ih);
    let side = |v: u32| (v * 32 / longer).max(1);
    for (size, want) in [
        ("image", (iw, ih)),
        ("model", (128, 128)),
        ("grid", (8, 8)),
        ("40x30", (40, 30)),
        ("max_side=32", (side(iw), side(ih))),
        ("max_side=100000", (iw, ih)),
    ] {
        let r = ask(size).await.unwrap();
        assert_eq!(r.status(), 200, "{size}");
        let v: Value = r.json().await.unwrap();
        let h = &v["predictions"][0]["heatmap"];
        assert_eq!(
            (
                h["width"].as_u64().unwrap() as u32,
                h["height"].as_u64().unwrap() as u32
            ),
            want,
            "{size}"
        );
        let floats = B64.decode(h["data"].as_str().unwrap()).unwrap();
        assert_eq!(floats.len(), 4 * (want.0 * want.1) as usize, "{size}");
        let scale = h["scale"].as_array().unwrap();
        assert!((scale[0].as_f64().unwrap() - f64::from(iw) / f64::from(want.0)).abs() < 1e-4);
        assert!((scale[1].as_f64().unwrap() - f64::from(ih) / f64::from(want.1)).abs() < 1e-4);
        let (px, py) = (
            h["peak"]["x"].as_u64().unwrap(),
            h["peak"]["y"].as_u64().unwrap(),
        );
        assert!(
            px < u64::from(want.0) && py < u64::from(want.1),
            "{size}: peak in heatmap pixels"
        );
    }
    for bad in ["0x5", "big", "max_side=0", "99999x2"] {
        let r = ask(bad).await.unwrap();
        assert_eq!(r.status(), 422, "{bad}");
    }
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn u8_heatmaps_are_the_png_pixels_over_http_and_grpc() {
    use sea_serve::api::native::grpc::pb::{self, affordance_client::AffordanceClient};
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let ask = |heatmap: &'static str| {
        c.post(format!("{base}/v1/affordance?top_k=1&heatmap={heatmap}"))
            .header("content-type", "image/jpeg")
            .body(img.clone())
            .send()
    };
    let heatmap = |v: &Value| {
        let h = &v["predictions"][0]["heatmap"];
        let size = (h["width"].as_u64().unwrap(), h["height"].as_u64().unwrap());
        (
            h.clone(),
            size,
            B64.decode(h["data"].as_str().unwrap()).unwrap(),
        )
    };
    let png: Value = ask("png").await.unwrap().json().await.unwrap();
    let u8s: Value = ask("u8").await.unwrap().json().await.unwrap();
    let ((hp, size, file), (hu, size_u8, levels)) = (heatmap(&png), heatmap(&u8s));
    assert_eq!(hu["encoding"], "u8");
    assert_eq!(size_u8, size);
    let pixels = image::load_from_memory(&file)
        .unwrap()
        .to_luma8()
        .into_raw();
    assert_eq!(levels.len() as u64, size.0 * size.1);
    assert!(
        levels == pixels,
        "the u8 levels differ from the PNG's pixels"
    );
    assert_eq!((&hu["peak"], &hu["bbox"]), (&hp["peak"], &hp["bbox"]));

    let mut grpc = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let g = grpc
        .predict(pb::PredictRequest {
            image: img.clone(),
            top_k: 1,
            heatmap: pb::HeatmapEncoding::U8 as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let gh = g.predictions[0].heatmap.as_ref().unwrap();
    assert_eq!(gh.encoding, pb::HeatmapEncoding::U8 as i32);
    assert!(
        gh.data == pixels,
        "gRPC's u8 levels differ from the PNG's pixels"
    );
    common::stop(server).await;
}
