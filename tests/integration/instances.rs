//! `--instances 2` runs two model threads over one queue, `--vision-file vision_int8`
//! serves the bundle's int8 network, and `--lower-priority-instance` adds one for the lower
//! levels whose ONNX Runtime threads run at a lower OS priority (spawned servers: their
//! threads are counted).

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
    top1_at(c, base, img, 1).await
}

async fn top1_at(c: &reqwest::Client, base: &str, img: &[u8], priority: u8) -> (String, f64) {
    let r = c
        .post(format!(
            "{base}/v1/affordance?heatmap=none&priority={priority}"
        ))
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

#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lower_priority_instance_answers_lower_levels_on_threads_at_the_lower_nice() {
    let server = common::Spawned::serve(&[
        "--lower-priority-instance",
        "true",
        "--lower-priority-nice",
        "9",
        "--intra-threads",
        "2",
    ]);
    server.wait_ready();
    let pid = server.child.id().to_string();
    assert_eq!(
        model_threads(server.child.id()),
        2,
        "sea-model-0 and sea-model-lower"
    );
    let own = common::nice_of_threads(&pid, "sea-model-0");
    let lowered = common::nice_of_threads(&pid, "sea-model-lower");
    let ort = common::nice_of_threads(&pid, "sea-ort");
    let lower_ort = common::nice_of_threads(&pid, "sea-lower-ort");
    assert_eq!(own.len(), 1);
    assert_eq!(
        ort, own,
        "the other instance's ONNX Runtime thread, at its priority"
    );
    let want = (own[0] + 9).min(19);
    assert_eq!(lowered, [want], "the lower instance's thread");
    assert!(
        !lower_ort.is_empty() && lower_ort.iter().all(|n| *n == want),
        "its ONNX Runtime threads: {lower_ort:?}"
    );
    let c = common::http();
    let base = server.base();
    let info = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(info["serving"]["instances"], 2, "{info}");
    // Both levels answered, the same.
    let img = common::golden_image();
    let top = top1_at(&c, &base, &img, 1).await;
    let bulk = top1_at(&c, &base, &img, 2).await;
    assert_eq!(top.0, bulk.0);
    assert!((top.1 - bulk.1).abs() < 1e-6, "{top:?} {bulk:?}");
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(
        common::metric(
            &text,
            "sea_priority_queue_duration_seconds_count{priority=\"2\"}"
        ),
        1.0
    );
}
