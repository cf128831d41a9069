//! `--record` under trouble (the recording itself is read back and replayed in
//! tests/python/test_record.py): a record that does not fit the writer's queue is dropped and
//! counted, never waited for; a failed write (the folder gone) is counted and shown in
//! `/readyz` while serving goes on, and the recorder recovers once it can write again.

use crate::common;

/// A path for the recording folder, not there yet, in a scratch folder (kept alive with it).
fn folder(name: &str) -> (common::Scratch, std::path::PathBuf) {
    let scratch = common::scratch(&format!("record-{name}"));
    let dir = scratch.join("recording");
    (scratch, dir)
}

async fn records(c: &reqwest::Client, base: &str, result: &str) -> f64 {
    common::metric(
        &common::metrics_text(c, base).await,
        &format!("sea_records_total{{result=\"{result}\"}}"),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_record_over_the_queue_is_dropped_and_the_request_answered() {
    let (_scratch, dir) = folder("full");
    let (server, base) =
        common::start(&["--record", dir.to_str().unwrap(), "--record-queue-mb", "1"]).await;
    let c = common::http();
    // A 1.5 MiB raw frame cannot fit a 1 MiB queue.
    let frame = vec![128u8; 1024 * 512 * 3];
    let url = format!("{base}/v1/affordance?pixel_format=rgb8&width=1024&height=512&heatmap=none");
    let (status, _) = common::post(&c, &url, "application/octet-stream", frame).await;
    assert_eq!(status, 200);
    assert_eq!(records(&c, &base, "dropped").await, 1.0);
    // A small one fits.
    let url = format!("{base}/v1/affordance?heatmap=none");
    let (status, _) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 200);
    common::wait_metric(&c, &base, "sea_records_total{result=\"written\"}", |n| {
        n == 1.0
    })
    .await;
    common::stop(server).await;
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
    assert_eq!(files.len(), 1, "one recording file");
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_recorder_is_counted_and_shown_while_serving_goes_on() {
    let (_scratch, dir) = folder("gone");
    let (server, base) = common::start(&["--record", dir.to_str().unwrap()]).await;
    let c = common::http();
    // The folder becomes a file: the first record's file cannot be created.
    std::fs::remove_dir(&dir).unwrap();
    std::fs::write(&dir, b"not a folder").unwrap();
    let url = format!("{base}/v1/affordance?heatmap=none");
    let (status, _) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 200, "serving goes on");
    common::wait_metric(&c, &base, "sea_records_total{result=\"failed\"}", |n| {
        n == 1.0
    })
    .await;
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(common::metric(&text, "sea_recorder_healthy"), 0.0);
    let r = c.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(
        r.status(),
        200,
        "a failing recorder does not stop readiness"
    );
    let body: serde_json::Value = r.json().await.unwrap();
    let why = body["recorder"].as_str().unwrap_or_default();
    assert!(
        why.starts_with("failing: ") && why.contains("sea-"),
        "{body}"
    );
    // Writable again: the next record is written and the detail goes.
    std::fs::remove_file(&dir).unwrap();
    std::fs::create_dir(&dir).unwrap();
    let (status, _) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
    assert_eq!(status, 200);
    common::wait_metric(&c, &base, "sea_records_total{result=\"written\"}", |n| {
        n == 1.0
    })
    .await;
    assert_eq!(
        common::metric(
            &common::metrics_text(&c, &base).await,
            "sea_recorder_healthy"
        ),
        1.0
    );
    let body: serde_json::Value = common::get_json(&c, format!("{base}/readyz")).await;
    assert!(body.get("recorder").is_none(), "{body}");
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(&dir);
}
