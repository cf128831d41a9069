//! The binary as a user runs it: `sea-serve predict` (the README's quick start) and
//! `sea-serve serve` reloading its bundle on SIGHUP (one, and a storm of them while the bundle
//! is rewritten and requests flow).

use crate::common;

use std::process::Command;
use std::time::Duration;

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

    let dir = common::scratch("predict");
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
    let c = common::http();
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

/// The version `/v1/model` reports (one request of a blocking client).
fn model_version(server: &common::Spawned) -> String {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let url = format!("{}/v1/model", server.base());
    let v = rt.block_on(common::get_json(&common::http(), url));
    v["version"].as_str().unwrap().to_string()
}

/// `sea-serve serve` on `bundle`, once it is ready.
fn serve(bundle: &std::path::Path) -> common::Spawned {
    let server = common::Spawned::serve(&["--model", bundle.to_str().unwrap()]);
    server.wait_ready();
    server
}

/// Sends SIGHUP to a ready server and waits for the reload it starts to be logged as done
/// (or failed): the log line. Once the server is ready a SIGHUP is never refused (it was when
/// it arrived between readiness and the start-up task's end).
fn reload(server: &common::Spawned) -> serde_json::Value {
    let from = server.log_len();
    server.signal(libc::SIGHUP);
    let line = server.wait_log(from, "the SIGHUP reload", |v| {
        let m = v["fields"]["message"].as_str().unwrap_or("");
        m.starts_with("SIGHUP")
    });
    let message = line["fields"]["message"].as_str().unwrap();
    assert!(
        message.starts_with("SIGHUP: reload"),
        "a ready server refused SIGHUP: {line}"
    );
    line
}

/// SIGTERM, then the exit status must be a success.
fn terminate(mut server: common::Spawned) {
    server.signal(libc::SIGTERM);
    let status = server.wait_exit();
    assert!(
        status.success(),
        "exit after SIGTERM: {status}; its log:\n{}",
        server.log()
    );
}

#[test]
fn sighup_reloads_the_bundle_from_disk() {
    let bundle = common::copy_bundle("sighup");
    let server = serve(&bundle);
    assert_eq!(model_version(&server), common::shipped_version());

    let path = bundle.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["version"] = "0.0.1-reloaded".into();
    std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
    let done = reload(&server);
    assert_eq!(done["fields"]["message"], "SIGHUP: reloaded", "{done}");
    assert_eq!(model_version(&server), "0.0.1-reloaded");
    terminate(server);
    let _ = std::fs::remove_dir_all(&bundle);
}

#[test]
fn sighup_during_start_up_is_refused_not_fatal() {
    // Many warm-up runs make the load window long enough to land signals in it.
    for _ in 0..3 {
        let server = common::Spawned::serve(&["--warmup-runs", "100"]);
        // Signals handled from the moment the listeners are bound (the first byte could be
        // served), until the models are warm.
        let mut sent = 0;
        while !server.log().contains("models warm, ready") {
            server.signal(libc::SIGHUP);
            sent += 1;
            // Pacing only: signals that arrive together are delivered once.
            std::thread::sleep(Duration::from_millis(5));
        }
        let log = server.log();
        assert!(
            log.contains("SIGHUP before the start-up models are loaded: refused"),
            "{sent} SIGHUPs during the load, none refused; its log:\n{log}"
        );
        // It serves, and a SIGHUP now reloads.
        assert_eq!(model_version(&server), common::shipped_version());
        assert_eq!(reload(&server)["fields"]["message"], "SIGHUP: reloaded");
        terminate(server);
    }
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
        let c = common::http();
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
    let server = serve(&bundle);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let clients: Vec<_> = (0..2)
        .map(|_| {
            let (u, s) = (
                format!("{}/v1/affordance?heatmap=none", server.base()),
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
    // 30 signals, the manifest rewritten before each, broken every third time (those
    // reloads are refused and the serving version stays); every third signal waits for its
    // reload to finish, the others land while one runs.
    for i in 0..30 {
        let text = if i % 3 == 2 {
            "{ broken".to_string()
        } else {
            with_version(&format!("0.{}.0", 4 + i % 3))
        };
        std::fs::write(&path, text).unwrap();
        if i % 3 == 0 {
            reload(&server);
        } else {
            server.signal(libc::SIGHUP);
        }
    }
    std::fs::write(&path, with_version("0.9.0")).unwrap();
    let from = server.log_len();
    server.signal(libc::SIGHUP);
    server.wait_log(from, "the reload to 0.9.0", |v| {
        v["fields"]["message"] == "SIGHUP: reloaded"
            && v["fields"]["models"]
                .as_str()
                .is_some_and(|m| m.contains("0.9.0"))
    });
    assert_eq!(model_version(&server), "0.9.0");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for c in clients {
        let (ok, other) = c.join().unwrap();
        assert!(ok > 0);
        assert!(
            other.is_empty(),
            "requests failed during the storm: {other:?}"
        );
    }
    terminate(server);
    let _ = std::fs::remove_dir_all(&bundle);
}
