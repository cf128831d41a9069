//! The model repository: several models and versions in one server, addressed on every
//! transport; explicit load/unload under load; `poll` following the folder; broken
//! versions refused while the version before keeps serving.

use crate::common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use sea_serve::api::native::grpc::pb;
use sea_serve::api::native::grpc::pb::affordance_client::AffordanceClient;
use serde_json::Value;

const JPEG: &str = "image/jpeg";

/// Scores of the predictions of an answer.
fn scores(v: &Value) -> Vec<f64> {
    v["predictions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["score"].as_f64().unwrap())
        .collect()
}

async fn predict(c: &reqwest::Client, url: String) -> (u16, Value) {
    common::post(c, &url, JPEG, common::golden_image()).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn models_and_versions_are_addressed_on_every_transport() {
    let root = common::repository("addressing");
    common::add_version(&root, "alpha", "1");
    common::add_version(&root, "beta", "1");
    common::add_version(&root, "beta", "2");
    std::fs::write(
        root.join("beta/config.json"),
        r#"{"max_batch_size": 4, "version_policy": {"all": {}}}"#,
    )
    .unwrap();
    let (single, single_base) = common::start(&[]).await;
    let (server, base) = common::start_repository(&root, &["--default-model", "alpha"]).await;
    let c = common::http();

    let index = common::index(&c, &base).await;
    let keys: Vec<(&str, &str, &str)> = index
        .iter()
        .map(|((n, v), (s, _))| (n.as_str(), v.as_str(), s.as_str()))
        .collect();
    assert_eq!(
        keys,
        [
            ("alpha", "1", "READY"),
            ("beta", "1", "READY"),
            ("beta", "2", "READY")
        ]
    );

    // Every address answers as the single-model server does (the same bundle).
    let (_, reference) = predict(&c, format!("{single_base}/v1/affordance?heatmap=none")).await;
    for (url, name, version) in [
        ("/v1/affordance", "alpha", "1"),
        ("/v1/models/alpha/affordance", "alpha", "1"),
        ("/v1/models/beta/affordance", "beta", "2"),
        ("/v1/models/beta/versions/1/affordance", "beta", "1"),
    ] {
        let (status, v) = predict(&c, format!("{base}{url}?heatmap=none")).await;
        assert_eq!(status, 200, "{url}: {v}");
        assert_eq!(v["model"]["name"], name, "{url}");
        assert_eq!(v["model"]["version"], version, "{url}");
        assert_eq!(scores(&v), scores(&reference), "{url}");
    }

    // Unknown models and versions: 404 naming what there is.
    let (status, v) = predict(&c, format!("{base}/v1/models/gamma/affordance")).await;
    assert_eq!(status, 404);
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(msg.contains("alpha, beta"), "{msg}");
    let (status, v) = predict(&c, format!("{base}/v1/models/beta/versions/7/affordance")).await;
    assert_eq!(status, 404);
    assert!(
        v["error"]["message"].as_str().unwrap().contains("1, 2"),
        "{v}"
    );

    // OIP: metadata lists the ready versions; config carries the per-model overrides.
    let meta = common::get_json(&c, format!("{base}/v2/models/beta")).await;
    assert_eq!(meta["versions"], serde_json::json!(["1", "2"]));
    let config = common::get_json(&c, format!("{base}/v2/models/beta/config")).await;
    assert_eq!(config["max_batch_size"], 4);
    assert_eq!(config["version_policy"], serde_json::json!({"all": {}}));
    assert_eq!(config["input"][0]["name"], "image");
    assert_eq!(config["input"][0]["data_type"], "TYPE_STRING");
    assert_eq!(config["instance_group"][0]["kind"], "KIND_CPU");
    let alpha = common::get_json(&c, format!("{base}/v2/models/alpha/config")).await;
    assert_eq!(alpha["max_batch_size"], 8);
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/models/beta/versions/2/ready")).await,
        200
    );
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/models/beta/versions/3/ready")).await,
        503
    );

    // Native gRPC: model_name / model_version.
    let mut g = AffordanceClient::new(common::channel(server.grpc_addr).await);
    let r = g
        .predict(pb::PredictRequest {
            image: common::golden_image(),
            model_name: "beta".into(),
            model_version: "1".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (r.model_name.as_str(), r.model_version.as_str()),
        ("beta", "1")
    );
    let e = g
        .predict(pb::PredictRequest {
            image: common::golden_image(),
            model_name: "nope".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);

    // Metrics are per model and version.
    let text = common::metrics_text(&c, &base).await;
    for (m, v) in [("alpha", "1"), ("beta", "1"), ("beta", "2")] {
        let series = format!("sea_batch_size_count{{model=\"{m}\",version=\"{v}\"}}");
        assert!(common::metric(&text, &series) >= 1.0, "{series}");
        let info = format!("sea_model_info{{device=\"cpu\",name=\"{m}\",version=\"{v}\"}}");
        assert_eq!(common::metric(&text, &info), 1.0, "{info}");
    }

    // `none`: the load/unload API is refused.
    let r = c
        .post(format!("{base}/v2/repository/models/beta/unload"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    common::stop(server).await;
    common::stop(single).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn explicit_load_and_unload_under_load_lose_nothing_of_the_other_model() {
    let root = common::repository("explicit");
    common::add_version(&root, "alpha", "1");
    common::add_version(&root, "beta", "1");
    let (server, base) = common::start_repository(
        &root,
        &["--model-control", "explicit", "--load-model", "alpha"],
    )
    .await;
    let c = common::http();
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    let index = common::index(&c, &base).await;
    assert_eq!(
        index[&("beta".into(), "1".into())],
        ("UNAVAILABLE".into(), "unloaded".into())
    );
    let (status, _) = predict(&c, format!("{base}/v1/models/beta/affordance")).await;
    assert_eq!(status, 404);

    let stop = Arc::new(AtomicBool::new(false));
    // Answers with 200, by beta's hammer.
    let beta_ok = Arc::new(AtomicUsize::new(0));
    let hammer = |model: &str| {
        let (c, stop, ok) = (c.clone(), stop.clone(), beta_ok.clone());
        let url = format!("{base}/v1/models/{model}/affordance?heatmap=none");
        let counted = model == "beta";
        tokio::spawn(async move {
            let mut statuses = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let status = predict(&c, url.clone()).await.0;
                if counted && status == 200 {
                    ok.fetch_add(1, Ordering::Relaxed);
                }
                statuses.push(status);
            }
            statuses
        })
    };
    let alpha: Vec<_> = (0..3).map(|_| hammer("alpha")).collect();
    let beta = hammer("beta");
    let control = |verb: &str| {
        let url = format!("{base}/v2/repository/models/beta/{verb}");
        let c = c.clone();
        async move { c.post(url).send().await.unwrap().status().as_u16() }
    };
    for _ in 0..2 {
        assert_eq!(control("load").await, 200);
        let engine = server.state.models.engine("beta", "").unwrap();
        // Loading what is loaded changes nothing.
        assert_eq!(control("load").await, 200);
        let again = server.state.models.engine("beta", "").unwrap();
        assert!(Arc::ptr_eq(&engine, &again));
        drop((engine, again));
        // Unloaded only once beta has answered its hammer since this load.
        let from = beta_ok.load(Ordering::Relaxed);
        let until = Instant::now() + common::WAIT;
        while beta_ok.load(Ordering::Relaxed) == from {
            assert!(Instant::now() < until, "beta never answered after its load");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert_eq!(control("unload").await, 200);
        let (status, v) = predict(&c, format!("{base}/v1/models/beta/affordance")).await;
        assert_eq!(status, 404, "{v}");
    }
    stop.store(true, Ordering::Relaxed);
    for a in alpha {
        let statuses = a.await.unwrap();
        assert!(statuses.len() > 3);
        assert!(statuses.iter().all(|&s| s == 200), "{statuses:?}");
    }
    let beta = beta.await.unwrap();
    assert!(beta.contains(&200), "{beta:?}");
    assert!(beta.iter().all(|s| [200, 503, 404].contains(s)), "{beta:?}");

    // Unknown models: 404; unloading the last model is allowed and readiness says so.
    assert_eq!(control("load").await, 200);
    let r = c
        .post(format!("{base}/v2/repository/models/gamma/load"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let v: Value = r.json().await.unwrap();
    let msg = v["error"].as_str().unwrap();
    assert!(
        msg.contains("not in the repository (it has: alpha, beta)"),
        "{msg}"
    );
    for m in ["alpha", "beta"] {
        let r = c
            .post(format!("{base}/v2/repository/models/{m}/unload"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
    }
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 503);
    let ready: Value = c
        .post(format!("{base}/v2/repository/index"))
        .json(&serde_json::json!({"ready": true}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(ready, serde_json::json!([]));
    // A reload (SIGHUP's) re-reads what is served — nothing now — and loads nothing.
    assert!(server.state.reload(None, None).await.unwrap().is_empty());
    let e = server.state.reload(Some("beta"), None).await.unwrap_err();
    assert_eq!(e.code(), "not_found");
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 503);
    common::stop(server).await;
}

/// Waits until the index has `want` for (name, version), or fails after 60 s.
async fn wait_for(c: &reqwest::Client, base: &str, name: &str, version: &str, want: &str) {
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let index = common::index(c, base).await;
        let state = index
            .get(&(name.into(), version.into()))
            .map(|s| s.0.as_str());
        if state.unwrap_or("ABSENT") == want {
            return;
        }
        assert!(
            Instant::now() < until,
            "{name} {version}: waited for {want}, index {index:?}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn poll_follows_the_folder_and_refuses_broken_versions() {
    let root = common::repository("poll");
    common::add_version(&root, "gamma", "1");
    let (server, base) = common::start_repository(
        &root,
        &["--model-control", "poll", "--repository-poll-secs", "1"],
    )
    .await;
    let c = common::http();
    // A new version replaces the old one (policy: latest).
    common::add_version(&root, "gamma", "2");
    wait_for(&c, &base, "gamma", "2", "READY").await;
    wait_for(&c, &base, "gamma", "1", "UNAVAILABLE").await;
    // A broken version is refused with its reason; version 2 keeps serving.
    let broken = common::add_version(&root, "gamma", ".3");
    std::fs::write(broken.join("manifest.json"), "{ not json").unwrap();
    std::fs::rename(&broken, root.join("gamma/3")).unwrap();
    let until = Instant::now() + Duration::from_secs(60);
    let reason = loop {
        let index = common::index(&c, &base).await;
        let (state, reason) = &index[&("gamma".into(), "3".into())];
        if reason != "unloaded" {
            assert_eq!(state, "UNAVAILABLE");
            break reason.clone();
        }
        assert!(Instant::now() < until, "version 3 never tried: {index:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert!(reason.contains("manifest.json"), "{reason}");
    let (status, v) = predict(&c, format!("{base}/v1/affordance")).await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["model"]["version"], "2");
    // Removed versions: the broken one leaves the index; removing the served one brings
    // back the highest left (1), and 2 is unloaded.
    std::fs::remove_dir_all(root.join("gamma/3")).unwrap();
    wait_for(&c, &base, "gamma", "3", "ABSENT").await;
    std::fs::remove_dir_all(root.join("gamma/2")).unwrap();
    wait_for(&c, &base, "gamma", "1", "READY").await;
    wait_for(&c, &base, "gamma", "2", "ABSENT").await;
    let (status, v) = predict(&c, format!("{base}/v1/affordance")).await;
    assert_eq!(
        (status, v["model"]["version"].as_str()),
        (200, Some("1")),
        "{v}"
    );
    // A new model loads; a removed one unloads.
    common::add_version(&root, "delta", "1");
    wait_for(&c, &base, "delta", "1", "READY").await;
    std::fs::remove_dir_all(root.join("delta")).unwrap();
    wait_for(&c, &base, "delta", "1", "ABSENT").await;
    let (status, _) = predict(&c, format!("{base}/v1/models/delta/affordance")).await;
    assert_eq!(status, 404);
    // `poll` owns the folder: the load API is refused.
    let r = c
        .post(format!("{base}/v2/repository/models/gamma/load"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(&root);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn model_control_lives_on_the_admin_address_behind_the_key() {
    let root = common::repository("admin");
    common::add_version(&root, "alpha", "1");
    common::add_version(&root, "beta", "1");
    let (server, base) = common::start_repository(
        &root,
        &[
            "--model-control",
            "explicit",
            "--load-model",
            "*",
            "--require-models",
            "alpha,beta",
            "--admin-addr",
            "127.0.0.1:0",
            "--api-key",
            "k",
        ],
    )
    .await;
    let admin = format!("http://{}", server.admin_addr.unwrap());
    let c = common::http();
    let post = |url: String, key: bool| {
        let c = c.clone();
        async move {
            let mut r = c.post(url);
            if key {
                r = r.header("authorization", "Bearer k");
            }
            r.send().await.unwrap().status().as_u16()
        }
    };
    // `*` loaded both; the main address has no model control, the admin one wants the key.
    assert_eq!(post(format!("{base}/v2/repository/index"), true).await, 404);
    assert_eq!(
        post(format!("{admin}/v2/repository/index"), false).await,
        401
    );
    assert_eq!(
        post(format!("{admin}/v2/repository/index"), true).await,
        200
    );
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    // beta is required: unloading it makes the server not ready; loading it back, ready.
    let unload = format!("{admin}/v2/repository/models/beta/unload");
    assert_eq!(post(unload, true).await, 200);
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 503);
    assert_eq!(
        common::get_status(&c, format!("{base}/v2/health/ready")).await,
        503
    );
    let load = format!("{admin}/v2/repository/models/beta/load");
    assert_eq!(post(load, true).await, 200);
    assert_eq!(common::get_status(&c, format!("{base}/readyz")).await, 200);
    // Hot reload of one model of a repository swaps that model's engine only.
    let (a, b) = (
        server.state.models.engine("alpha", "").unwrap(),
        server.state.models.engine("beta", "").unwrap(),
    );
    let r = c
        .post(format!("{admin}/admin/reload"))
        .header("authorization", "Bearer k")
        .json(&serde_json::json!({"name": "beta"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    assert_eq!(
        body["models"],
        serde_json::json!([{"name": "beta", "version": "1"}])
    );
    assert!(Arc::ptr_eq(
        &a,
        &server.state.models.engine("alpha", "").unwrap()
    ));
    assert!(!Arc::ptr_eq(
        &b,
        &server.state.models.engine("beta", "").unwrap()
    ));
    drop((a, b));
    // gRPC model control is refused when the admin routes have their own address.
    let mut g = sea_serve::api::oip::grpc::pb::grpc_inference_service_client::GrpcInferenceServiceClient::new(common::channel(server.grpc_addr).await);
    let mut req = tonic::Request::new(
        sea_serve::api::oip::grpc::pb::RepositoryModelUnloadRequest {
            model_name: "beta".into(),
            ..Default::default()
        },
    );
    req.metadata_mut()
        .insert("authorization", "Bearer k".parse().unwrap());
    let e = g.repository_model_unload(req).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(&root);
}
