//! Hot reload: under load a reload loses no request; a broken bundle is refused and the
//! serving model stays.

use crate::common;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reload_under_load_loses_nothing_and_refuses_broken_bundles() {
    let (server, base) = common::start(&["--max-queue-size", "256"]).await;
    let c = common::http();
    // A second bundle: the same files with another version, to see the swap happen.
    let v2 = common::copy_bundle("reload-v2");
    let mut m: Value =
        serde_json::from_str(&std::fs::read_to_string(v2.join("manifest.json")).unwrap()).unwrap();
    m["version"] = "reload-test".into();
    std::fs::write(v2.join("manifest.json"), m.to_string()).unwrap();

    let stop = Arc::new(AtomicBool::new(false));
    // Answers by model version, as the clients get them.
    let answered = Arc::new(Mutex::new(BTreeMap::<String, usize>::new()));
    let img = common::golden_image();
    let mut clients = Vec::new();
    for _ in 0..4 {
        let (c, url, img, stop, answered) = (
            c.clone(),
            format!("{base}/v1/affordance?heatmap=none"),
            img.clone(),
            stop.clone(),
            answered.clone(),
        );
        clients.push(tokio::spawn(async move {
            let (mut ok, mut failed, mut versions) =
                (0, Vec::new(), std::collections::BTreeSet::new());
            while !stop.load(Ordering::Relaxed) {
                let r = c
                    .post(&url)
                    .header("content-type", "image/jpeg")
                    .body(img.clone())
                    .send()
                    .await
                    .unwrap();
                let status = r.status().as_u16();
                let v: Value = r.json().await.unwrap();
                if status == 200 {
                    ok += 1;
                    let version = v["model"]["version"].as_str().unwrap().to_string();
                    *answered.lock().unwrap().entry(version.clone()).or_default() += 1;
                    versions.insert(version);
                } else {
                    failed.push(v);
                }
            }
            (ok, failed, versions)
        }));
    }
    // Each reload happens with requests flowing: a few answered since the last step.
    let answers_flow = |version: String| {
        let answered = answered.clone();
        async move {
            let seen = |a: &Mutex<BTreeMap<String, usize>>| {
                a.lock().unwrap().get(&version).copied().unwrap_or(0)
            };
            let from = seen(&answered);
            let until = tokio::time::Instant::now() + common::WAIT;
            while seen(&answered) < from + 3 {
                assert!(
                    tokio::time::Instant::now() < until,
                    "no answers from {version}"
                );
                tokio::time::sleep(std::time::Duration::from_millis(10)).await;
            }
        }
    };
    answers_flow(common::shipped_version()).await;
    let r = c
        .post(format!("{base}/admin/reload"))
        .json(&json!({"model": v2.to_str().unwrap()}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["model"]["version"], "reload-test");
    assert_eq!(
        body["previous"]["version"],
        common::shipped_version().as_str()
    );
    answers_flow("reload-test".into()).await;

    let broken = std::env::temp_dir().join("sea-no-such-bundle");
    let r = c
        .post(format!("{base}/admin/reload"))
        .json(&json!({"model": broken}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let err: Value = r.json().await.unwrap();
    assert_eq!(err["error"]["code"], "bad_bundle");
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("manifest.json"),
        "{err}"
    );

    // A body the parser does not understand reloads nothing (it used to reload the
    // current bundle): wrong types and misspelt keys are 422 naming the key.
    for (body, key) in [
        (json!({"model": 5}), "model"),
        (json!({"modle": "x"}), "modle"),
    ] {
        let r = c
            .post(format!("{base}/admin/reload"))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 422, "{body}");
        let err: Value = r.json().await.unwrap();
        assert_eq!(err["error"]["code"], "invalid_options", "{err}");
        assert!(
            err["error"]["message"].as_str().unwrap().contains(key),
            "{err}"
        );
    }

    let r = c.post(format!("{base}/admin/reload")).send().await.unwrap(); // the current (v2) again
    assert_eq!(r.status(), 200);
    answers_flow("reload-test".into()).await;
    stop.store(true, Ordering::Relaxed);
    let (mut ok, mut versions) = (0, std::collections::BTreeSet::new());
    for t in clients {
        let (n, failed, v) = t.await.unwrap();
        assert!(
            failed.is_empty(),
            "requests failed across reloads: {failed:?}"
        );
        ok += n;
        versions.extend(v);
    }
    assert!(ok > 0);
    assert!(
        versions.contains(&common::shipped_version()) && versions.contains("reload-test"),
        "{versions:?}"
    );
    let model: Value = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(model["version"], "reload-test");
    let text = common::metrics_text(&c, &base).await;
    assert_eq!(
        common::metric(&text, &common::model_info_series("reload-test")),
        1.0
    );
    let stale: Vec<&str> = text
        .lines()
        .filter(|l| l.contains(&format!("version=\"{}\"", common::shipped_version())))
        .collect();
    assert!(
        stale.is_empty(),
        "the old model's info series is gone: {stale:?}"
    );
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(&v2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reload_while_draining_is_refused_and_the_model_stays() {
    let (server, base) = common::start(&[]).await;
    server.state.start_draining();
    let e = server.state.reload(None, None).await.unwrap_err();
    assert_eq!(e.code(), "not_ready", "{e}");
    let c = common::http();
    let model = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(model["version"], common::shipped_version().as_str());
    common::stop(server).await;
}
