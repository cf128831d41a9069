//! Intent queries (`action`, `object`, `text`, `ranking`) on a real server with `sea-tiny`:
//! real expectations from the bundle's own pairs, captions and golden logits.

use crate::common;

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use ndarray::ArrayD;
use ndarray_npy::read_npy;
use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use serde_json::{Value, json};
use tonic::Code;

/// `POST /v1/affordance` of the golden image with `params` in the query string.
async fn ask(c: &reqwest::Client, base: &str, img: &[u8], params: &[(&str, &str)]) -> (u16, Value) {
    let r = c
        .post(format!("{base}/v1/affordance"))
        .query(params)
        .header("content-type", "image/jpeg")
        .body(img.to_vec())
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.json().await.unwrap())
}

fn floats(heatmap: &Value) -> Vec<f32> {
    assert_eq!(heatmap["encoding"], "raw");
    B64.decode(heatmap["data"].as_str().unwrap())
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn pairs_of(v: &Value) -> Vec<(String, String)> {
    v["predictions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["action"].as_str().unwrap().to_string(),
                p["object"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// An OIP REST infer request of `img` (binary BYTES input) with `parameters` and `outputs`.
async fn oip(
    c: &reqwest::Client,
    base: &str,
    img: &[u8],
    parameters: Value,
    outputs: Value,
) -> reqwest::Response {
    let mut body = (img.len() as u32).to_le_bytes().to_vec();
    body.extend_from_slice(img);
    let mut head = json!({
        "inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                    "parameters": {"binary_data_size": body.len()}}],
        "parameters": parameters,
    });
    if !outputs.is_null() {
        head["outputs"] = outputs;
    }
    common::post_oip_binary(c, &format!("{base}/v2/models/sea-tiny/infer"), &head, &body).await
}

fn manifest() -> Value {
    serde_json::from_str(&std::fs::read_to_string(common::bundle().join("manifest.json")).unwrap())
        .unwrap()
}

/// (action label, object label, caption) of every pair, from the server's model endpoint.
async fn model_pairs(c: &reqwest::Client, base: &str) -> Vec<(String, String, String)> {
    let m = common::get_json(c, format!("{base}/v1/model")).await;
    m["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let s = |k: &str| p[k].as_str().unwrap().to_string();
            (s("action"), s("object"), s("caption"))
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_captions_text_locates_exactly_where_its_pair_does() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let pairs = model_pairs(&c, &base).await;
    assert_eq!(pairs.len(), manifest()["pairs"].as_array().unwrap().len());
    for (action, object, caption) in &pairs {
        let (status, v) = ask(
            &c,
            &base,
            &img,
            &[
                ("action", action),
                ("object", object),
                ("text", caption),
                ("heatmap", "raw"),
                ("heatmap_size", "model"),
            ],
        )
        .await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(pairs_of(&v), vec![(action.clone(), object.clone())]);
        let own = floats(&v["predictions"][0]["heatmap"]);
        let query = floats(&v["query"]["heatmap"]);
        let diff = common::max_abs_diff(&own, &query);
        assert!(diff <= 1e-5, "{caption}: heatmaps differ by {diff}");
        let first = &v["query"]["nearest"][0];
        assert_eq!(first["caption"], caption.as_str());
        assert!(first["similarity"].as_f64().unwrap() >= 0.999, "{first}");
        assert_eq!(v["query"]["nearest"].as_array().unwrap().len(), 5);
    }
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn action_and_object_filter_the_ranking_without_reordering_it() {
    let (server, base) = common::start(&["--max-top-k", "200"]).await;
    let c = common::http();
    let img = common::golden_image();
    let (_, all) = ask(&c, &base, &img, &[("top_k", "200"), ("heatmap", "none")]).await;
    let all = pairs_of(&all);
    assert_eq!(all.len(), model_pairs(&c, &base).await.len());
    for action in ["open", "hold", "pour"] {
        // The display phrase is accepted as well as the label.
        let (status, v) = ask(&c, &base, &img, &[("action", action), ("top_k", "200")]).await;
        assert_eq!(status, 200, "{v}");
        let want: Vec<_> = all.iter().filter(|(a, _)| a == action).cloned().collect();
        assert!(!want.is_empty());
        assert_eq!(pairs_of(&v), want, "action={action}");
        assert!(v["predictions"][0]["heatmap"].is_object());
    }
    let (_, v) = ask(
        &c,
        &base,
        &img,
        &[("action", "cut with"), ("object", "knife")],
    )
    .await;
    assert_eq!(pairs_of(&v), vec![("cut_with".into(), "knife".into())]);
    assert_eq!(v["predictions"][0]["known_pair"], true);
    let (_, v) = ask(&c, &base, &img, &[("object", "bottle"), ("top_k", "200")]).await;
    let want: Vec<_> = all.iter().filter(|(_, o)| o == "bottle").cloned().collect();
    assert_eq!(pairs_of(&v), want);
    common::stop(server).await;
}

fn npy(name: &str) -> Vec<f32> {
    let a: ArrayD<f32> = read_npy(common::bundle().join("golden").join(name)).expect(name);
    a.iter().copied().collect()
}

fn argmax(v: &[f32]) -> usize {
    (0..v.len()).fold(0, |best, i| if v[i] > v[best] { i } else { best })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ranking_heads_is_each_heads_argmax_even_for_unlisted_pairs() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let m = manifest();
    let label = |kind: &str, i: usize| m[kind][i]["label"].as_str().unwrap().to_string();
    let index: Value = serde_json::from_str(
        &std::fs::read_to_string(common::bundle().join("golden/index.json")).unwrap(),
    )
    .unwrap();
    for case in index["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let img = std::fs::read(
            common::bundle()
                .join("golden")
                .join(case["image"].as_str().unwrap()),
        )
        .unwrap();
        let a = argmax(&npy(&format!("{name}.action_logits.npy")));
        let o = argmax(&npy(&format!("{name}.object_logits.npy")));
        let (status, v) = ask(&c, &base, &img, &[("ranking", "heads"), ("top_k", "1")]).await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(
            pairs_of(&v),
            vec![(label("actions", a), label("objects", o))],
            "{name}"
        );
    }
    // A pair the bundle does not list is composed, captioned and located.
    let img = common::golden_image();
    let (status, v) = ask(
        &c,
        &base,
        &img,
        &[
            ("ranking", "heads"),
            ("action", "pour"),
            ("object", "knife"),
            ("heatmap_size", "grid"),
        ],
    )
    .await;
    assert_eq!(status, 200, "{v}");
    let p = &v["predictions"][0];
    assert_eq!(p["known_pair"], false);
    assert_eq!(p["caption"], "I will pour the knife");
    assert_eq!(p["heatmap"]["width"], 8);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn repeated_texts_come_from_a_bounded_cache() {
    let (server, base) = common::start(&["--text-cache-size", "2"]).await;
    let c = common::http();
    let img = common::golden_image();
    let encoded = |t: &str| common::metric(t, "sea_text_encoded_total");
    let hits = |t: &str| common::metric(t, "sea_text_cache_total{result=\"hit\"}");
    let texts = [
        "I will hold the knife",
        "I will pour the bottle",
        "I will open the book",
    ];
    let m0 = common::metrics_text(&c, &base).await;
    ask(&c, &base, &img, &[("text", texts[0])]).await;
    let m1 = common::metrics_text(&c, &base).await;
    assert_eq!(encoded(&m1) - encoded(&m0), 1.0);
    // The same text again (differently spaced: the same tokens): no encoder run.
    let (status, v) = ask(&c, &base, &img, &[("text", "  I will hold   the knife ")]).await;
    assert_eq!(status, 200, "{v}");
    let m2 = common::metrics_text(&c, &base).await;
    assert_eq!(encoded(&m2), encoded(&m1));
    assert_eq!(hits(&m2) - hits(&m1), 1.0);
    // Two more texts evict the first from a cache of two.
    ask(&c, &base, &img, &[("text", texts[1])]).await;
    ask(&c, &base, &img, &[("text", texts[2])]).await;
    ask(&c, &base, &img, &[("text", texts[0])]).await;
    let m3 = common::metrics_text(&c, &base).await;
    assert_eq!(encoded(&m3) - encoded(&m2), 3.0);
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn images_with_and_without_text_share_batches_and_bad_texts_fail_alone() {
    // Batches close after 1 s, so concurrent requests meet in one.
    let (server, base) =
        common::start(&["--max-queue-delay-us", "1000000", "--max-batch-size", "8"]).await;
    let c = common::http();
    let img = common::golden_image();
    let plain: &[(&str, &str)] = &[];
    let text: &[(&str, &str)] = &[("text", "I will beat the drum")];
    let bad: &[(&str, &str)] = &[("text", "I will beat the flux capacitor")];
    let (a, b, t, x) = tokio::join!(
        ask(&c, &base, &img, plain),
        ask(&c, &base, &img, plain),
        ask(&c, &base, &img, text),
        ask(&c, &base, &img, bad),
    );
    for (status, v) in [&a, &b, &t] {
        assert_eq!(*status, 200, "{v}");
        assert_eq!(v["batch_size"], 3, "{v}");
    }
    assert_eq!(pairs_of(&a.1), pairs_of(&t.1));
    assert_eq!(x.0, 422);
    assert_eq!(x.1["error"]["code"], "unknown_words");
    assert!(
        x.1["error"]["message"]
            .as_str()
            .unwrap()
            .contains("\"flux\", \"capacitor\"")
    );
    common::stop(server).await;
}

/// Every bad intent with its HTTP status and code.
fn bad_intents() -> Vec<(Vec<(&'static str, String)>, &'static str)> {
    let s = |v: &str| v.to_string();
    vec![
        (vec![("action", s("pur"))], "unknown_label"),
        (vec![("object", s("spaceship"))], "unknown_label"),
        (
            vec![("action", s("pour")), ("object", s("knife"))],
            "unknown_pair",
        ),
        (vec![("text", s("   "))], "invalid_text"),
        (vec![("text", "a ".repeat(300))], "invalid_text"),
        (vec![("text", s("flux capacitor"))], "unknown_words"),
        (vec![("ranking", s("sideways"))], "invalid_options"),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_intents_are_refused_on_every_transport_with_their_code() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let mut grpc = AffordanceClient::new(common::channel(server.grpc_addr).await);
    for (params, code) in bad_intents() {
        let query: Vec<(&str, &str)> = params.iter().map(|(k, v)| (*k, v.as_str())).collect();
        let (status, v) = ask(&c, &base, &img, &query).await;
        assert_eq!(
            (status, v["error"]["code"].as_str()),
            (422, Some(code)),
            "{params:?}"
        );
        let message = v["error"]["message"].as_str().unwrap().to_string();
        if code == "unknown_label" {
            assert!(message.contains("valid:"), "{message}");
        }

        // gRPC: the same message under INVALID_ARGUMENT (a stream frame carries the code).
        let get = |k: &str| params.iter().find(|(n, _)| *n == k).map(|(_, v)| v.clone());
        let ranking = match get("ranking").as_deref() {
            Some("sideways") => 7,
            _ => pb::Ranking::Joint as i32,
        };
        let req = pb::PredictRequest {
            image: img.clone(),
            intent: Some(pb::Intent {
                action: get("action").unwrap_or_default(),
                object: get("object").unwrap_or_default(),
                text: get("text").unwrap_or_default(),
                ranking,
            }),
            ..Default::default()
        };
        let status = grpc.predict(req.clone()).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{params:?}");
        let mut frames = grpc
            .predict_stream(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let frame = frames.message().await.unwrap().unwrap();
        if code != "invalid_options" {
            assert_eq!(frame.error.unwrap().code, code, "{params:?}");
            assert_eq!(status.message(), message);
        }

        // OIP: request parameters of the same names.
        let parameters: serde_json::Map<String, Value> = params
            .iter()
            .map(|(k, v)| (k.to_string(), json!(v)))
            .collect();
        let r = oip(&c, &base, &img, Value::Object(parameters), Value::Null).await;
        assert_eq!(r.status().as_u16(), 422, "{params:?}");
    }
    common::stop(server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn intents_over_grpc_and_oip_answer_as_http_does() {
    let (server, base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let (_, h) = ask(
        &c,
        &base,
        &img,
        &[
            ("object", "bottle"),
            ("text", "I will hold the bottle"),
            ("heatmap", "raw"),
            ("heatmap_size", "model"),
        ],
    )
    .await;
    let mut grpc = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let g = grpc
        .predict(pb::PredictRequest {
            image: img.clone(),
            heatmap: pb::HeatmapEncoding::RawF32 as i32,
            heatmap_size: "model".into(),
            intent: Some(pb::Intent {
                object: "bottle".into(),
                text: "I will hold the bottle".into(),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let grpc_pairs: Vec<_> = g
        .predictions
        .iter()
        .map(|p| (p.action.clone(), p.object.clone()))
        .collect();
    assert_eq!(grpc_pairs, pairs_of(&h));
    assert!(g.predictions.iter().all(|p| p.known_pair));
    let q = g.query.unwrap();
    assert_eq!(q.nearest[0].caption, h["query"]["nearest"][0]["caption"]);
    let gq: Vec<f32> = q
        .heatmap
        .unwrap()
        .data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(gq, floats(&h["query"]["heatmap"]));

    // OIP: the same filter, and the query's heatmap as its own output.
    let r = oip(
        &c,
        &base,
        &img,
        json!({"object": "bottle", "text": "I will hold the bottle"}),
        json!([{"name": "objects"}, {"name": "query_heatmap"}]),
    )
    .await;
    assert_eq!(r.status().as_u16(), 200);
    let v: Value = r.json().await.unwrap();
    let outputs = v["outputs"].as_array().unwrap();
    assert_eq!(
        outputs[0]["data"].as_array().unwrap().len(),
        grpc_pairs.len()
    );
    assert!(
        outputs[0]["data"]
            .as_array()
            .unwrap()
            .iter()
            .all(|o| o == "bottle")
    );
    assert_eq!(outputs[1]["name"], "query_heatmap");
    let oq: Vec<f32> = outputs[1]["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(oq, gq);
    // Without text, every listed output may still be asked for: query_heatmap is empty.
    let r = oip(
        &c,
        &base,
        &img,
        json!({}),
        json!([{"name": "heatmap"}, {"name": "query_heatmap"}]),
    )
    .await;
    assert_eq!(r.status().as_u16(), 200);
    let v: Value = r.json().await.unwrap();
    let query = &v["outputs"][1];
    assert_eq!(query["name"], "query_heatmap");
    assert_eq!(query["shape"], json!([1, 0, 0]), "{query}");
    assert_eq!(query["data"], json!([]));
    assert_eq!(v["outputs"][0]["shape"], json!([1, 128, 128]));
    common::stop(server).await;
}

/// A copy of `sea-tiny` without `text.onnx`: its caption embeddings shipped as
/// `text.caption_embeds` instead (what `python -m sea.bundle strip-text` writes).
fn bundle_without_text_encoder() -> common::Scratch {
    use sea_serve::model::manifest::Manifest;
    use sea_serve::model::runtime::Runtime;
    use sea_serve::model::text::{TextEncoder, Tokenizer};
    let dir = common::copy_bundle("no-text-encoder");
    let m = Manifest::load(&dir).unwrap();
    let runtime = Runtime::init(&common::runtime_options()).unwrap();
    let tokenizer = Tokenizer::open(&dir, &m).unwrap();
    let captions: Vec<String> = m
        .pairs
        .iter()
        .map(|(a, o)| m.caption(m.action_index(a).unwrap(), m.object_index(o).unwrap()))
        .collect();
    let mut encoder = TextEncoder::open(&runtime, &dir, &m).unwrap().unwrap();
    let embeds = encoder.embed(&tokenizer, &captions).unwrap();
    let bytes: Vec<u8> = embeds
        .iter()
        .flatten()
        .flat_map(|f| f.to_le_bytes())
        .collect();
    std::fs::write(dir.join("caption_embeds.f32"), bytes).unwrap();
    std::fs::remove_file(dir.join("text.onnx")).unwrap();
    let mut v = manifest();
    v["files"].as_object_mut().unwrap().remove("text");
    v["text"]["caption_embeds"] = "caption_embeds.f32".into();
    std::fs::write(dir.join("manifest.json"), v.to_string()).unwrap();
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bundle_without_a_text_encoder_serves_all_but_free_text() {
    let dir = bundle_without_text_encoder();
    let (server, base) = common::start_with(common::serve_args_for(&dir, &[])).await;
    let (full, full_base) = common::start(&[]).await;
    let c = common::http();
    let img = common::golden_image();
    let info = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(info["text_queries"], false);
    let info = common::get_json(&c, format!("{full_base}/v1/model")).await;
    assert_eq!(info["text_queries"], true);
    let raw: &[(&str, &str)] = &[("heatmap", "raw"), ("heatmaps", "all"), ("action", "open")];
    let (status, v) = ask(&c, &base, &img, raw).await;
    assert_eq!(status, 200, "{v}");
    let (_, want) = ask(&c, &full_base, &img, raw).await;
    assert_eq!(pairs_of(&v), pairs_of(&want));
    for (p, q) in v["predictions"]
        .as_array()
        .unwrap()
        .iter()
        .zip(want["predictions"].as_array().unwrap())
    {
        // The shipped embeddings are made unit length again on load, which can move a
        // float by an ulp (measured ≤ 2.4e-7 in the maps).
        let worst = common::max_abs_diff(&floats(&p["heatmap"]), &floats(&q["heatmap"]));
        assert!(worst <= 1e-6, "heatmaps differ by {worst}");
    }
    let refused: [&[(&str, &str)]; 2] = [
        &[("text", "I will open the book")],
        &[
            ("ranking", "heads"),
            ("action", "pour"),
            ("object", "knife"),
        ],
    ];
    for params in refused {
        let (status, v) = ask(&c, &base, &img, params).await;
        assert_eq!(
            (status, v["error"]["code"].as_str()),
            (422, Some("no_text_encoder")),
            "{v}"
        );
    }
    // Without a heatmap an unlisted pair needs no encoder.
    let (status, _) = ask(
        &c,
        &base,
        &img,
        &[
            ("ranking", "heads"),
            ("action", "pour"),
            ("object", "knife"),
            ("heatmap", "none"),
        ],
    )
    .await;
    assert_eq!(status, 200);
    let mut grpc = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let status = grpc
        .predict(pb::PredictRequest {
            image: img.clone(),
            intent: Some(pb::Intent {
                text: "I will open the book".into(),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition);
    let r = oip(
        &c,
        &base,
        &img,
        json!({"text": "I will open the book"}),
        Value::Null,
    )
    .await;
    assert_eq!(r.status().as_u16(), 422);
    common::stop(server).await;
    common::stop(full).await;
    let _ = std::fs::remove_dir_all(dir);
}
