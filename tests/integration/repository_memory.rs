//! Unloading gives memory back: a spawned server's resident set after loading three versions
//! of a second model, and after unloading them.

use crate::common;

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
    let server = common::Spawned::serve(&[
        "--model-repository",
        root.to_str().unwrap(),
        "--model-control",
        "explicit",
        "--load-model",
        "alpha",
    ]);
    server.wait_ready();
    let base = server.base();
    let rss = || common::status_mib(server.child.id(), "VmRSS:");
    let c = common::http();
    let post = |verb: &str| {
        let (c, url) = (
            c.clone(),
            format!("{base}/v2/repository/models/beta/{verb}"),
        );
        async move { c.post(url).send().await.unwrap().status().as_u16() }
    };
    let answer_each_version = || async {
        for v in ["1", "2", "3"] {
            let url = format!("{base}/v1/models/beta/versions/{v}/affordance");
            let (status, _) = common::post(&c, &url, "image/jpeg", common::golden_image()).await;
            assert_eq!(status, 200);
        }
    };
    // One cycle first, so allocations that stay for the process's life are made.
    assert_eq!(post("load").await, 200);
    answer_each_version().await;
    assert_eq!(post("unload").await, 200);
    let before = rss();
    assert_eq!(post("load").await, 200);
    answer_each_version().await;
    let loaded = rss();
    assert_eq!(post("unload").await, 200);
    let after = rss();
    eprintln!("RSS MiB: before load {before:.1}, loaded {loaded:.1}, after unload {after:.1}");
    let grew = loaded - before;
    assert!(
        grew > 20.0,
        "three versions × two instances should cost memory: {grew:.1} MiB"
    );
    assert!(
        after < before + grew * RETAINED,
        "before {before:.1}, loaded {loaded:.1}, after unload {after:.1} MiB"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// The share of a load's memory that may stay resident after the unload (allocator
/// retention). Measured: 0.4 % (80.7 MiB before the load, 187.2 loaded, 81.1 after).
const RETAINED: f64 = 0.1;
