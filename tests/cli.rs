//! The binary as a user runs it: `sea-serve predict` (the README's quick start) and
//! `sea-serve serve` reloading its bundle on SIGHUP (one, and a storm of them while the bundle
//! is rewritten and requests flow).

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_sea-serve");

fn repo() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn golden() -> String {
    common::bundle()
        .join("golden/case0.jpg")
        .display()
        .to_string()
}

#[test]
fn predict_prints_json_and_writes_the_overlay() {
    let out = Command::new(BIN)
        .current_dir(repo())
        .args(["predict", "--default-top-k", "2", "--json", &golden()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // --default-top-k is honoured (it used to be ignored in favour of predict's own 5).
    assert_eq!(v["predictions"].as_array().unwrap().len(), 2, "{v}");
    assert_eq!(v["predictions"][0]["action"], "beat");
    assert_eq!(v["predictions"][0]["object"], "drum");
    assert_eq!(v["predictions"][0]["heatmap"]["encoding"], "raw");

    let dir = std::env::temp_dir().join(format!("sea-predict-{}", std::process::id()));
    let out = Command::new(BIN)
        .current_dir(repo())
        .args(["predict", "--top-k", "3", "--overlay"])
        .arg(&dir)
        .arg(golden())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("1. I will beat the drum"), "{text}");
    assert!(text.contains("3. "), "{text}");
    let overlay = image::open(dir.join("case0.overlay.png")).unwrap();
    let input = image::open(golden()).unwrap();
    assert_eq!(
        (overlay.width(), overlay.height()),
        (input.width(), input.height())
    );
    let _ = std::fs::remove_dir_all(&dir);

    let out = Command::new(BIN)
        .current_dir(repo())
        .args(["predict", "no-such-file.jpg"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-file.jpg"));
}

#[test]
fn a_missing_runtime_library_is_its_own_error() {
    let out = Command::new(BIN)
        .current_dir(repo())
        .args([
            "predict",
            "--ort-lib",
            "/nonexistent/libonnxruntime.so",
            &golden(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("ONNX Runtime library not found") && err.contains("/nonexistent/"),
        "{err}"
    );
    assert!(
        !err.contains("bundle"),
        "not reported as a bundle problem: {err}"
    );
}

#[test]
fn a_gpu_device_the_runtime_cannot_provide_fails_start_up_naming_what_is_missing() {
    // This machine's library is the CPU build (scripts/setup-ort.sh): no CUDA, no TensorRT.
    for (device, provider) in [("cuda", "CUDA"), ("tensorrt:1", "TensorRT")] {
        let out = Command::new(BIN)
            .current_dir(repo())
            .args(["predict", "--device", device, &golden()])
            .output()
            .unwrap();
        assert!(
            !out.status.success(),
            "--device {device} must not fall back"
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&format!("has no {provider} execution provider"))
                && err.contains("libonnxruntime.so")
                && err.contains("setup-ort.sh --gpu"),
            "{err}"
        );
    }
    let out = Command::new(BIN)
        .current_dir(repo())
        .args(["predict", "--device", "gpu", &golden()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("expected cpu, cuda[:N], tensorrt[:N] or auto")
    );
}

#[test]
fn gpu_provider_options_are_for_gpu_devices_only() {
    let run = |args: &[&str]| {
        let out = Command::new(BIN)
            .current_dir(repo())
            .arg("predict")
            .args(args)
            .arg(golden())
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} must fail here");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    // Taken with a GPU device: start-up then fails on the missing provider, as without them.
    let err = run(&[
        "--device",
        "cuda",
        "--gpu-mem-limit-mb",
        "512",
        "--cudnn-conv-algo-search",
        "heuristic",
    ]);
    assert!(err.contains("has no CUDA execution provider"), "{err}");
    // Refused on the CPU, not ignored.
    let err = run(&["--device", "cpu", "--gpu-mem-limit-mb", "512"]);
    assert!(err.contains("configure a GPU provider"), "{err}");
    let err = run(&["--cudnn-conv-algo-search", "fastest"]);
    assert!(err.contains("exhaustive, heuristic, default"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn device_auto_falls_back_to_the_cpu_and_says_so() {
    let (server, base) = common::start(&["--device", "auto"]).await;
    let c = reqwest::Client::new();
    let m = common::get_json(&c, format!("{base}/v1/model")).await;
    assert_eq!(m["device"], "cpu");
    assert!(
        m["device_fallback"].as_str().unwrap().contains("CUDA"),
        "{m}"
    );
    let metrics = common::metrics_text(&c, &base).await;
    assert_eq!(
        common::metric(
            &metrics,
            &common::model_info_series(&common::shipped_version())
        ),
        1.0
    );
    let (server2, base2) = common::start(&[]).await;
    let m = common::get_json(&c, format!("{base2}/v1/model")).await;
    assert_eq!(m["device"], "cpu");
    assert!(
        m.get("device_fallback").is_none(),
        "--device cpu is not a fall back"
    );
    common::stop(server).await;
    common::stop(server2).await;
}

fn model_version(url: &str) -> Option<String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let r = reqwest::get(url).await.ok()?;
        let v: serde_json::Value = r.json().await.ok()?;
        v["version"].as_str().map(str::to_string)
    })
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} {pid}");
}

fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    let until = Instant::now() + Duration::from_secs(60);
    while !done() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `sea-serve serve` on `bundle` and free ports, once it answers: (process, HTTP port).
fn serve(bundle: &std::path::Path) -> common::Spawned {
    let server = common::Spawned::serve(&["--model", bundle.to_str().unwrap()]);
    let url = format!("http://127.0.0.1:{}/v1/model", server.http);
    wait_for("the server", || model_version(&url).is_some());
    server
}

#[test]
fn sighup_reloads_the_bundle_from_disk() {
    let bundle = common::copy_bundle("sighup");
    let mut server = serve(&bundle);
    let http = server.http;
    let url = format!("http://127.0.0.1:{http}/v1/model");
    assert_eq!(model_version(&url), Some(common::shipped_version()));

    let path = bundle.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["version"] = "0.3.0".into();
    std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
    signal(server.child.id(), "-HUP");
    wait_for("the reload", || {
        model_version(&url).as_deref() == Some("0.3.0")
    });

    signal(server.child.id(), "-TERM");
    let status = server.child.wait().unwrap();
    assert!(status.success(), "exit after SIGTERM: {status}");
    let _ = std::fs::remove_dir_all(&bundle);
}

/// Sends predictions until `stop`; returns (answered 200, the other answers).
fn predict_until(
    url: String,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> (usize, Vec<String>) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let c = reqwest::Client::new();
        let img = common::golden_image();
        let (mut ok, mut other) = (0, Vec::new());
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            match c
                .post(&url)
                .header("content-type", "image/jpeg")
                .body(img.clone())
                .send()
                .await
            {
                Ok(r) if r.status() == 200 => ok += 1,
                Ok(r) => other.push(format!(
                    "{}: {}",
                    r.status(),
                    r.text().await.unwrap_or_default()
                )),
                Err(e) => other.push(e.to_string()),
            }
        }
        (ok, other)
    })
}

#[test]
fn a_sighup_storm_while_the_bundle_is_rewritten_loses_no_request() {
    let bundle = common::copy_bundle("sighup-storm");
    let mut server = serve(&bundle);
    let http = server.http;
    let url = format!("http://127.0.0.1:{http}/v1/model");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let clients: Vec<_> = (0..2)
        .map(|_| {
            let (u, s) = (
                format!("http://127.0.0.1:{http}/v1/affordance?heatmap=none"),
                stop.clone(),
            );
            std::thread::spawn(move || predict_until(u, s))
        })
        .collect();
    let path = bundle.join("manifest.json");
    let good = std::fs::read_to_string(&path).unwrap();
    let with_version = |v: &str| {
        let mut m: serde_json::Value = serde_json::from_str(&good).unwrap();
        m["version"] = v.into();
        serde_json::to_string(&m).unwrap()
    };
    // 30 signals 20 ms apart; the manifest is rewritten between them, broken every third
    // time (those reloads are refused and the serving version stays).
    for i in 0..30 {
        let text = if i % 3 == 2 {
            "{ broken".to_string()
        } else {
            with_version(&format!("0.{}.0", 4 + i % 3))
        };
        std::fs::write(&path, text).unwrap();
        signal(server.child.id(), "-HUP");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::fs::write(&path, with_version("0.9.0")).unwrap();
    signal(server.child.id(), "-HUP");
    wait_for("the last reload", || {
        model_version(&url).as_deref() == Some("0.9.0")
    });
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for c in clients {
        let (ok, other) = c.join().unwrap();
        assert!(ok > 0);
        assert!(
            other.is_empty(),
            "requests failed during the storm: {other:?}"
        );
    }
    signal(server.child.id(), "-TERM");
    let status = server.child.wait().unwrap();
    assert!(status.success(), "exit after SIGTERM: {status}");
    let _ = std::fs::remove_dir_all(&bundle);
}
