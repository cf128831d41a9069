//! Raw camera frames in: the same pixels as a PNG and as a raw buffer (rgb8, bgr8, rgba8
//! with row padding, mono8) give identical predictions over HTTP, gRPC and OIP; sizes are
//! checked exactly; YUV 4:2:2 is taken over gRPC.

use crate::common;

use image::{DynamicImage, ImageFormat};
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use serde_json::{Value, json};

/// The golden scene's pixels: (PNG bytes, RGB bytes, width, height).
fn scene() -> (Vec<u8>, Vec<u8>, u32, u32) {
    let rgb = image::load_from_memory(&common::golden_image())
        .unwrap()
        .to_rgb8();
    let (w, h) = rgb.dimensions();
    let png = common::encode(&DynamicImage::ImageRgb8(rgb.clone()), ImageFormat::Png);
    (png, rgb.into_raw(), w, h)
}

/// (caption, score) of every prediction, and the top heatmap's peak.
fn answer(v: &Value) -> (Vec<(String, f64)>, Value) {
    let p = v["predictions"].as_array().unwrap();
    let ranked = p
        .iter()
        .map(|x| {
            (
                x["caption"].as_str().unwrap().to_string(),
                x["score"].as_f64().unwrap(),
            )
        })
        .collect();
    (ranked, p[0]["heatmap"]["peak"].clone())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_frames_answer_exactly_as_the_same_pixels_in_a_png() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let (png, rgb, w, h) = scene();
    let url = |q: &str| format!("{base}/v1/affordance?top_k=3&{q}");
    let (s, v) = common::post(&c, &url(""), "image/png", png.clone()).await;
    assert_eq!(s, 200, "{v}");
    let want = answer(&v);
    assert_eq!(v["image"], json!({"width": w, "height": h}));

    let bgr: Vec<u8> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    let stride = w * 4 + 12; // rgba8 rows padded by 12 bytes
    let mut rgba = Vec::new();
    for row in rgb.chunks_exact(3 * w as usize) {
        rgba.extend(row.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]));
        rgba.extend([7u8; 12]);
    }
    for (query, body) in [
        (
            format!("pixel_format=rgb8&width={w}&height={h}"),
            rgb.clone(),
        ),
        (format!("pixel_format=bgr8&width={w}&height={h}"), bgr),
        (
            format!("pixel_format=rgba8&width={w}&height={h}&row_stride={stride}"),
            rgba,
        ),
    ] {
        let (s, v) = common::post(&c, &url(&query), "application/octet-stream", body).await;
        assert_eq!(s, 200, "{query}: {v}");
        assert_eq!(answer(&v), want, "{query}");
        assert_eq!(v["image"], json!({"width": w, "height": h}));
    }

    // mono8 against the same gray pixels as a PNG.
    let gray = image::load_from_memory(&common::golden_image())
        .unwrap()
        .to_luma8();
    let gray_png = common::encode(&DynamicImage::ImageLuma8(gray.clone()), ImageFormat::Png);
    let (_, v) = common::post(&c, &url(""), "image/png", gray_png).await;
    let (s, m) = common::post(
        &c,
        &url(&format!("pixel_format=mono8&width={w}&height={h}")),
        "application/octet-stream",
        gray.into_raw(),
    )
    .await;
    assert_eq!(s, 200);
    assert_eq!(answer(&m), answer(&v), "mono8");

    // Sizes are checked exactly; the message names the mismatch.
    for (query, body, status, says) in [
        (
            format!("pixel_format=rgb8&width={w}&height={h}"),
            rgb[1..].to_vec(),
            400,
            "row_stride × height",
        ),
        (
            format!("pixel_format=rgb8&width={w}&height={h}&row_stride=3"),
            rgb.clone(),
            400,
            "below width × bytes per pixel",
        ),
        (
            format!("pixel_format=yuv&width={w}&height={h}"),
            rgb.clone(),
            422,
            "pixel_format",
        ),
        (
            format!("width={w}&height={h}"),
            rgb.clone(),
            422,
            "pixel_format",
        ),
        (
            format!("pixel_format=rgb8&width=0&height={h}"),
            vec![],
            400,
            "zero size",
        ),
    ] {
        let (s, v) = common::post(&c, &url(&query), "application/octet-stream", body).await;
        assert_eq!(s, status, "{query}: {v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(says), "{query}: {message}");
    }
    let (s, _) = common::post(
        &c,
        &url("pixel_format=rgb8&width=2&height=2"),
        "image/jpeg",
        png.clone(),
    )
    .await;
    assert_eq!(s, 400, "raw-frame options on an encoded image");

    // gRPC RawImage.
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let raw = |data: Vec<u8>| pb::RawImage {
        width: w,
        height: h,
        pixel_format: pb::PixelFormat::Rgb8 as i32,
        row_stride: 0,
        data,
    };
    let r = g
        .predict(pb::PredictRequest {
            raw: Some(raw(rgb.clone())),
            top_k: 3,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let got: Vec<(String, f64)> = r
        .predictions
        .iter()
        .map(|p| (p.caption.clone(), p.score))
        .collect();
    // (JSON floats come back within an ulp: serde_json's default parser is not exact.)
    assert_eq!(got.len(), want.0.len());
    for ((gc, gs), (wc, ws)) in got.iter().zip(&want.0) {
        assert_eq!(gc, wc, "gRPC raw frame");
        assert!((gs - ws).abs() < 1e-12, "gRPC raw frame: {gs} vs {ws}");
    }
    let e = g
        .predict(pb::PredictRequest {
            image: png.clone(),
            raw: Some(raw(rgb.clone())),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    let e = g
        .predict(pb::PredictRequest {
            raw: Some(raw(rgb[..10].to_vec())),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("row_stride × height"),
        "{}",
        e.message()
    );
    // Packed YUV 4:2:2 reaches the one conversion every transport shares (its pixels are
    // checked in `imaging::raw`, and against ROS 2 and HTTP in test_ros2.py).
    for (format, width, ok) in [
        (pb::PixelFormat::Yuv422, 4, true),
        (pb::PixelFormat::Yuv422Yuy2, 4, true),
        (pb::PixelFormat::Yuv422, 3, false),
    ] {
        let frame = pb::RawImage {
            width,
            height: 4,
            pixel_format: format as i32,
            row_stride: 0,
            data: vec![128; 2 * width as usize * 4],
        };
        let r = g
            .predict(pb::PredictRequest {
                raw: Some(frame),
                ..Default::default()
            })
            .await;
        match (ok, r) {
            (true, Ok(r)) => assert!(!r.into_inner().predictions.is_empty()),
            (false, Err(e)) => {
                assert_eq!(e.code(), tonic::Code::InvalidArgument);
                assert!(e.message().contains("even"), "{}", e.message());
            }
            (_, r) => panic!("{format:?} width {width}: {r:?}"),
        }
    }

    // OIP: UINT8 [B, H, W, C], binary and JSON data.
    let oip = format!("{base}/v2/models/sea-tiny/infer");
    let two: Vec<u8> = [rgb.clone(), rgb.clone()].concat();
    let head = json!({"parameters": {"top_k": 3},
        "inputs": [{"name": "image", "shape": [2, h, w, 3], "datatype": "UINT8",
                    "parameters": {"binary_data_size": two.len()}}],
        "outputs": [{"name": "captions"}, {"name": "scores"}]});
    let r = common::post_oip_binary(&c, &oip, &head, &two).await;
    assert_eq!(r.status(), 200);
    let j: Value = r.json().await.unwrap();
    let captions: Vec<&str> = j["outputs"][0]["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let expected: Vec<&str> = want.0.iter().map(|(c, _)| c.as_str()).collect();
    assert_eq!(captions, [expected.clone(), expected].concat());
    let tiny = json!({"inputs": [{"name": "image", "shape": [1, 1, 2, 3], "datatype": "UINT8",
        "data": [[0, 10, 20, 30, 40, 250]]}]});
    let r = c.post(&oip).json(&tiny).send().await.unwrap();
    assert_eq!(r.status(), 200, "JSON UINT8 data");
    for (bad, says) in [
        (
            json!({"inputs": [{"name": "image", "shape": [1, 1, 2, 3], "datatype": "UINT8", "data": [1, 2, 3]}]}),
            "needs 6 bytes",
        ),
        (
            json!({"inputs": [{"name": "image", "shape": [1, 1, 1, 2], "datatype": "UINT8", "data": [1, 2]}]}),
            "channels",
        ),
        (
            json!({"inputs": [{"name": "image", "shape": [1, 1, 1, 1], "datatype": "UINT8", "data": [300]}]}),
            "0..=255",
        ),
    ] {
        let r = c.post(&oip).json(&bad).send().await.unwrap();
        assert_eq!(r.status(), 400, "{bad}");
        let e: Value = r.json().await.unwrap();
        assert!(e["error"].as_str().unwrap().contains(says), "{e}");
    }
    common::stop(server).await;
}
