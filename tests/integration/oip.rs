//! Open Inference Protocol v2 over REST: the JSON tensor form with base64 images, the
//! binary-data extension, and each malformed request's 4xx in the protocol's error shape.
//! (tritonclient against the binary: tests/python/test_oip_tritonclient.py.)

use crate::common;

use base64::Engine as _;
use serde_json::{Value, json};

fn prefixed(images: &[&[u8]]) -> Vec<u8> {
    images
        .iter()
        .flat_map(|i| {
            (i.len() as u32)
                .to_le_bytes()
                .into_iter()
                .chain(i.iter().copied())
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_and_binary_infer_agree_and_bad_requests_get_4xx() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let url = format!("{base}/v2/models/sea-tiny/infer");
    let img = common::golden_image();

    // JSON only: base64 image, JSON outputs.
    let b64 = base64::engine::general_purpose::STANDARD.encode(&img);
    let body = json!({"id": "a", "parameters": {"top_k": 2},
        "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64]}],
        "outputs": [{"name": "captions"}, {"name": "scores"}]});
    let r = c.post(&url).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["id"], "a");
    assert_eq!(j["outputs"][0]["shape"], json!([1, 2]));
    let caption = j["outputs"][0]["data"][0].as_str().unwrap().to_string();
    assert!(caption.starts_with("I will "));

    // Binary extension both ways.
    let raw = prefixed(&[&img]);
    let head = json!({"parameters": {"top_k": 2, "binary_data_output": true},
        "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "parameters": {"binary_data_size": raw.len()}}],
        "outputs": [{"name": "captions"}, {"name": "scores"}]});
    let r = common::post_oip_binary(&c, &url, &head, &raw).await;
    assert_eq!(r.status(), 200);
    let n: usize = r.headers()["inference-header-content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let bytes = r.bytes().await.unwrap();
    let h: Value = serde_json::from_slice(&bytes[..n]).unwrap();
    let captions_len = h["outputs"][0]["parameters"]["binary_data_size"]
        .as_u64()
        .unwrap() as usize;
    let tail = &bytes[n..];
    let first = u32::from_le_bytes(tail[..4].try_into().unwrap()) as usize;
    assert_eq!(std::str::from_utf8(&tail[4..4 + first]).unwrap(), caption);
    let scores = &tail[captions_len..];
    assert_eq!(scores.len(), 2 * 4);
    let s0 = f32::from_le_bytes(scores[..4].try_into().unwrap());
    assert!((s0 as f64 - j["outputs"][1]["data"][0].as_f64().unwrap()).abs() < 1e-6);

    // heatmap_size: the grid (8x8) instead of the model size; per-image sizes are refused.
    let sized = |size: &str| {
        json!({"parameters": {"heatmap_size": size},
        "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64.clone()]}],
        "outputs": [{"name": "heatmap"}]})
    };
    let r = c.post(&url).json(&sized("grid")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["outputs"][0]["shape"], json!([1, 8, 8]));
    assert_eq!(j["outputs"][0]["data"].as_array().unwrap().len(), 64);
    let r = c
        .post(&url)
        .json(&sized("max_side=64"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);

    // Malformed requests: status and {"error": message}.
    let input = |shape: Value, datatype: &str, data: Value| json!({"inputs": [{"name": "image", "shape": shape, "datatype": datatype, "data": data}]});
    let cases = [
        (
            input(json!([2]), "BYTES", json!([b64.clone()])),
            400,
            "shape",
        ),
        (
            input(json!([1]), "FP32", json!([b64.clone()])),
            400,
            "BYTES",
        ),
        (input(json!([1]), "BYTES", json!(["%%%"])), 400, "base64"),
        (
            input(
                json!([1]),
                "BYTES",
                json!([base64::engine::general_purpose::STANDARD.encode(b"no")]),
            ),
            400,
            "not an image",
        ),
        (json!({"inputs": []}), 400, "exactly one input"),
        (
            json!({"inputs": [{"name": "pixels", "shape": [1], "datatype": "BYTES", "data": [b64.clone()]}]}),
            400,
            "unknown input",
        ),
        (
            json!({"parameters": {"top_k": 0}, "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64.clone()]}]}),
            422,
            "top_k",
        ),
        (
            json!({"outputs": [{"name": "logits"}], "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES", "data": [b64.clone()]}]}),
            400,
            "unknown output",
        ),
    ];
    for (body, status, says) in cases {
        let r = c.post(&url).json(&body).send().await.unwrap();
        assert_eq!(r.status(), status, "{body}");
        let e: Value = r.json().await.unwrap();
        assert!(
            e["error"].as_str().unwrap().contains(says),
            "{e} should mention {says}"
        );
    }
    let r = c
        .post(&url)
        .header("inference-header-content-length", "999999")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let r = c
        .post(format!("{base}/v2/models/other/infer"))
        .json(&json!({"inputs": []}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/models/sea-tiny/versions/9.9/ready")).await,
        503
    );
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/models/sea-tiny/ready")).await,
        200
    );
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/health/ready")).await,
        200
    );
    common::stop(server).await;
}
