//! `--instances 2` runs two model threads over one queue, and `--vision-file vision_int8`
//! serves the bundle's int8 network (a spawned server: its model threads are counted).

use crate::common;

use serde_json::Value;

/// The threads of process `pid` that run a model instance.
fn model_threads(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
        .filter(|name| name.starts_with("sea-model-"))
        .count()
}

async fn top1(c: &reqwest::Client, base: &str, img: &[u8]) -> (String, f64) {
    let r = c
        .post(format!("{base}/v1/affordance?heatmap=none"))
        .header("content-type", "image/jpeg")
        .body(img.to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let p = &v["predictions"][0];
    (
        p["caption"].as_str().unwrap().to_string(),
        p["score"].as_f64().unwrap(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_int8_instances_serve_the_same_answers() {
    let server = common::Spawned::serve(&["--instances", "2", "--vision-file", "vision_int8"]);
    server.wait_ready();
    let base = server.base();
    // Ready: the model is loaded and its batcher runs a named thread per instance.
    assert_eq!(
        model_threads(server.child.id()),
        2,
        "one thread per instance"
    );
    let c = common::http();
    let info = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(info["vision_file"], "vision_int8");
    assert_eq!(info["device"], "cpu");
    let img = common::golden_image();
    let answers = futures::future::join_all((0..8).map(|_| top1(&c, &base, &img))).await;
    // Same answer whichever instance and batch size (batching moves floats by ~1e-12).
    assert!(
        answers
            .windows(2)
            .all(|w| w[0].0 == w[1].0 && (w[0].1 - w[1].1).abs() < 1e-6),
        "{answers:?}"
    );
    drop(server);

    let (fp32, base32) = common::start(&[]).await;
    let (caption, score) = top1(&c, &base32, &img).await;
    assert_eq!(answers[0].0, caption, "int8 keeps the top-1 intention");
    assert!(
        (answers[0].1 - score).abs() > 1e-9,
        "and is a different network (quantised): {} vs {score}",
        answers[0].1
    );
    common::stop(fp32).await;
}
