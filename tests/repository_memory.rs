//! Unloading gives memory back: this process's resident set after loading a second model,
//! and after unloading it (its own test binary, so no other test shares the process).

mod common;

/// This process's resident set, in MiB (Linux `/proc`).
fn rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    kb / 1024.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unload_frees_the_sessions() {
    let root = common::repository("memory");
    common::add_version(&root, "alpha", "1");
    for v in ["1", "2", "3"] {
        common::add_version(&root, "beta", v);
    }
    std::fs::write(
        root.join("beta/config.json"),
        r#"{"instances": 2, "version_policy": {"all": {}}}"#,
    )
    .unwrap();
    let (server, base) = common::start_repository(
        &root,
        &["--model-control", "explicit", "--load-model", "alpha"],
    )
    .await;
    let c = reqwest::Client::new();
    let post = |verb: &str| {
        let (c, url) = (
            c.clone(),
            format!("{base}/v2/repository/models/beta/{verb}"),
        );
        async move { c.post(url).send().await.unwrap().status().as_u16() }
    };
    // One cycle first, so allocations that stay for the process's life are made.
    assert_eq!(post("load").await, 200);
    assert_eq!(post("unload").await, 200);
    let before = rss_mib();
    assert_eq!(post("load").await, 200);
    for v in ["1", "2", "3"] {
        let url = format!("{base}/v1/models/beta/versions/{v}/affordance");
        let (status, _) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
        assert_eq!(status, 200);
    }
    let loaded = rss_mib();
    assert_eq!(post("unload").await, 200);
    let after = rss_mib();
    eprintln!("RSS MiB: before load {before:.1}, loaded {loaded:.1}, after unload {after:.1}");
    let grew = loaded - before;
    assert!(
        grew > 20.0,
        "three versions × two instances should cost memory: {grew:.1} MiB"
    );
    // Generous: at least half of what the load took comes back.
    assert!(
        after < before + grew / 2.0,
        "before {before:.1}, loaded {loaded:.1}, after unload {after:.1} MiB"
    );
    common::stop(server).await;
    let _ = std::fs::remove_dir_all(&root);
}
