//! Shared helpers: a real server on an ephemeral port with `models/sea-tiny`, and image
//! fixtures made in code.
#![allow(dead_code)]

use std::io::Cursor;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use image::{DynamicImage, ImageFormat, Rgb, RgbImage};
use sea_serve::api::oip::grpc::pb as oip;
use sea_serve::config::{Cli, Command, ServeArgs};
use sea_serve::server::Server;

/// The default bundle.
pub fn bundle() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/sea-tiny")
}

/// The default bundle's version, from its manifest (tests do not hard-code a release).
pub fn shipped_version() -> String {
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bundle().join("manifest.json")).unwrap()).unwrap();
    m["version"].as_str().unwrap().to_string()
}

/// `sea_model_info`'s series for the default bundle.
pub fn model_info_series(version: &str) -> String {
    format!("sea_model_info{{device=\"cpu\",name=\"sea-tiny\",version=\"{version}\"}}")
}

/// ONNX Runtime's worker threads do not spin in tests: two test threads on two cores would
/// otherwise starve each other (and the servers they talk to).
pub const SPIN_OFF: [&str; 2] = ["--ort-spinning", "false"];

/// The runtime options of in-process sessions: the CPU, no spinning (see [`SPIN_OFF`]).
pub fn runtime_options() -> sea_serve::model::runtime::RuntimeOptions {
    sea_serve::model::runtime::RuntimeOptions {
        spinning: false,
        ..Default::default()
    }
}

/// `serve` arguments as the CLI would parse them, on 127.0.0.1:0, plus `extra` flags.
pub fn serve_args(extra: &[&str]) -> ServeArgs {
    serve_args_for(&bundle(), extra)
}

/// [`serve_args`] for the bundle at `model`.
pub fn serve_args_for(model: &std::path::Path, extra: &[&str]) -> ServeArgs {
    let mut argv = vec![
        "sea-serve",
        "serve",
        "--http-addr",
        "127.0.0.1:0",
        "--grpc-addr",
        "127.0.0.1:0",
        "--model",
        model.to_str().unwrap(),
    ];
    argv.extend_from_slice(&SPIN_OFF);
    argv.extend_from_slice(extra);
    match Cli::parse_from(argv).command {
        Command::Serve(a) => *a,
        _ => unreachable!(),
    }
}

/// Starts a server and waits until the model is warm.
pub async fn start(extra: &[&str]) -> (Server, String) {
    start_with(serve_args(extra)).await
}

/// Starts a server with these arguments and waits until the model is warm.
pub async fn start_with(args: ServeArgs) -> (Server, String) {
    let mut server = Server::start(&args).await.expect("server starts");
    server.wait_loaded().await.expect("model loads");
    let base = format!("http://{}", server.http_addr);
    (server, base)
}

/// The timeout of every test client's call: far above any answer here, so reaching it is a
/// hang, reported as an error instead of a stuck test.
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(60);

/// An HTTP client whose every request times out after [`CLIENT_TIMEOUT`].
pub fn http() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(CLIENT_TIMEOUT)
        .connect_timeout(Duration::from_secs(10))
        .build()
        .unwrap()
}

/// A gRPC channel to `addr` (`host:port`, or a URL) whose every call times out after
/// [`CLIENT_TIMEOUT`].
pub async fn channel(addr: impl std::fmt::Display) -> tonic::transport::Channel {
    endpoint(addr).connect().await.unwrap()
}

/// The endpoint [`channel`] connects to, for tests that set more options.
pub fn endpoint(addr: impl std::fmt::Display) -> tonic::transport::Endpoint {
    let addr = addr.to_string();
    let url = if addr.contains("://") {
        addr
    } else {
        format!("http://{addr}")
    };
    tonic::transport::Endpoint::from_shared(url)
        .unwrap()
        .timeout(CLIENT_TIMEOUT)
        .connect_timeout(Duration::from_secs(10))
}

/// Stops a server.
pub async fn stop(server: Server) {
    server
        .shutdown(Duration::from_secs(10))
        .await
        .expect("clean shutdown");
}

/// A synthetic test scene: the first golden image of the bundle.
pub fn golden_image() -> Vec<u8> {
    std::fs::read(bundle().join("golden/case0.jpg")).expect("golden image")
}

/// A 64x48 colour gradient.
pub fn gradient(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 128])
    })
}

/// Encodes `img` with the `image` crate.
pub fn encode(img: &DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut buf = Cursor::new(Vec::new());
    img.write_to(&mut buf, format).expect("encode fixture");
    buf.into_inner()
}

/// A JPEG from `jpeg-encoder` (progressive / CMYK / EXIF orientation are its options).
pub fn jpeg(img: &RgbImage, progressive: bool, cmyk: bool, orientation: Option<u16>) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = jpeg_encoder::Encoder::new(&mut out, 90);
    enc.set_progressive(progressive);
    if let Some(o) = orientation {
        enc.add_exif_metadata(&exif_orientation(o)).unwrap();
    }
    let (w, h) = (img.width() as u16, img.height() as u16);
    if cmyk {
        let data: Vec<u8> = img
            .pixels()
            .flat_map(|p| {
                let [r, g, b] = p.0.map(|c| c as f32 / 255.0);
                let k = 1.0 - r.max(g).max(b);
                let f = |c: f32| {
                    if k < 1.0 {
                        ((1.0 - c - k) / (1.0 - k) * 255.0) as u8
                    } else {
                        0
                    }
                };
                [f(r), f(g), f(b), (k * 255.0) as u8]
            })
            .collect();
        enc.encode(&data, w, h, jpeg_encoder::ColorType::Cmyk)
            .unwrap();
    } else {
        enc.encode(img.as_raw(), w, h, jpeg_encoder::ColorType::Rgb)
            .unwrap();
    }
    out
}

/// A big-endian TIFF block holding one IFD entry: Orientation = `o`.
fn exif_orientation(o: u16) -> Vec<u8> {
    let mut t = b"MM\0\x2a\0\0\0\x08".to_vec();
    t.extend_from_slice(&1u16.to_be_bytes());
    t.extend_from_slice(&0x0112u16.to_be_bytes());
    t.extend_from_slice(&3u16.to_be_bytes());
    t.extend_from_slice(&1u32.to_be_bytes());
    t.extend_from_slice(&o.to_be_bytes());
    t.extend_from_slice(&[0, 0]);
    t.extend_from_slice(&0u32.to_be_bytes());
    t
}

/// A well-formed PNG declaring `w`x`h` RGB pixels whose IDAT holds only 1 KiB of zeros:
/// the shape of a decompression bomb (the header promises far more than the body).
pub fn png_bomb(w: u32, h: u32) -> Vec<u8> {
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    // zlib stream with one stored deflate block of 1024 zero bytes.
    let data = vec![0u8; 1024];
    let mut z = vec![0x78, 0x01, 0x01];
    z.extend_from_slice(&(data.len() as u16).to_le_bytes());
    z.extend_from_slice(&(!(data.len() as u16)).to_le_bytes());
    z.extend_from_slice(&data);
    z.extend_from_slice(&adler32(&data).to_be_bytes());
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    for (kind, body) in [(&b"IHDR"[..], ihdr), (b"IDAT", z), (b"IEND", vec![])] {
        out.extend_from_slice(&(body.len() as u32).to_be_bytes());
        let mut chunk = kind.to_vec();
        chunk.extend_from_slice(&body);
        out.extend_from_slice(&chunk);
        out.extend_from_slice(&crc32(&chunk).to_be_bytes());
    }
    out
}

fn adler32(data: &[u8]) -> u32 {
    let (mut a, mut b) = (1u32, 0u32);
    for &x in data {
        a = (a + u32::from(x)) % 65521;
        b = (b + a) % 65521;
    }
    (b << 16) | a
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A field of /proc/PID/status (`VmRSS:`, `VmHWM:`), in MiB.
pub fn status_mib(pid: u32, field: &str) -> f64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    kb / 1024.0
}

/// An OIP gRPC infer request of sea-tiny with one encoded image (Triton's raw form).
pub fn oip_grpc_request(img: &[u8]) -> oip::ModelInferRequest {
    let mut raw = (img.len() as u32).to_le_bytes().to_vec();
    raw.extend_from_slice(img);
    oip::ModelInferRequest {
        model_name: "sea-tiny".into(),
        inputs: vec![oip::model_infer_request::InferInputTensor {
            name: "image".into(),
            datatype: "BYTES".into(),
            shape: vec![1],
            ..Default::default()
        }],
        raw_input_contents: vec![raw],
        ..Default::default()
    }
}

/// The largest difference between two float slices of the same length.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Reads a metric from Prometheus text: the sum over the series of that exact name whose
/// labels include the given ones (`sea_rejected_total{reason="stale"}` sums every model).
pub fn metric(text: &str, series: &str) -> f64 {
    let (name, wanted) = split_series(series);
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (s, value) = l.rsplit_once(' ')?;
            let (n, labels) = split_series(s);
            (n == name && wanted.iter().all(|w| labels.contains(w)))
                .then(|| value.trim().parse::<f64>().ok())
                .flatten()
        })
        .sum()
}

/// Waits until the server's metric `series` (summed as [`metric`] does) satisfies `done`,
/// polling `/metrics`; fails after [`WAIT`] with the last value.
pub async fn wait_metric(
    c: &reqwest::Client,
    base: &str,
    series: &str,
    done: impl Fn(f64) -> bool,
) -> f64 {
    let until = tokio::time::Instant::now() + WAIT;
    loop {
        let value = metric(&metrics_text(c, base).await, series);
        if done(value) {
            return value;
        }
        assert!(
            tokio::time::Instant::now() < until,
            "{series} stayed at {value}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// `name{a="1",b="2"}` → (name, [a="1", b="2"]).
fn split_series(s: &str) -> (&str, Vec<&str>) {
    match s.split_once('{') {
        Some((name, rest)) => (
            name,
            rest.trim_end_matches('}')
                .split(',')
                .filter(|l| !l.is_empty())
                .collect(),
        ),
        None => (s.trim(), Vec::new()),
    }
}

/// GET `url` and its JSON body.
/// POSTs `body` with a content type: (status, JSON body or null).
pub async fn post(
    c: &reqwest::Client,
    url: &str,
    ctype: &str,
    body: Vec<u8>,
) -> (u16, serde_json::Value) {
    let r = c
        .post(url)
        .header("content-type", ctype)
        .body(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(serde_json::Value::Null))
}

/// An OIP infer request in the binary-data form: the JSON `head`, then `tail`.
pub async fn post_oip_binary(
    c: &reqwest::Client,
    url: &str,
    head: &serde_json::Value,
    tail: &[u8],
) -> reqwest::Response {
    let head = head.to_string();
    let mut body = head.clone().into_bytes();
    body.extend_from_slice(tail);
    c.post(url)
        .header("inference-header-content-length", head.len())
        .body(body)
        .send()
        .await
        .unwrap()
}

pub async fn get_json(c: &reqwest::Client, url: String) -> serde_json::Value {
    c.get(url).send().await.unwrap().json().await.unwrap()
}

/// GET `url` and its status.
pub async fn get_status(c: &reqwest::Client, url: String) -> reqwest::StatusCode {
    c.get(url).send().await.unwrap().status()
}

/// The server's Prometheus text.
pub async fn metrics_text(c: &reqwest::Client, base: &str) -> String {
    c.get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

/// A fresh, empty temporary folder named after `name`, removed when dropped (a failed test
/// too: its server's stderr is what explains it).
pub struct Scratch(tempfile::TempDir);

impl std::ops::Deref for Scratch {
    type Target = std::path::Path;

    fn deref(&self) -> &std::path::Path {
        self.0.path()
    }
}

impl AsRef<std::path::Path> for Scratch {
    fn as_ref(&self) -> &std::path::Path {
        self.0.path()
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.path().as_os_str()
    }
}

/// A [`Scratch`] folder `sea-<name>-<random>` in the system's temporary folder.
pub fn scratch(name: &str) -> Scratch {
    let dir = tempfile::Builder::new()
        .prefix(&format!("sea-{name}-"))
        .tempdir()
        .unwrap();
    Scratch(dir)
}

/// A copy of the default bundle's files in a fresh temporary folder named after `name`.
pub fn copy_bundle(name: &str) -> Scratch {
    let dst = scratch(&format!("bundle-{name}"));
    copy_bundle_files(&dst);
    dst
}

/// Copies the default bundle's top-level files and its `samples/` (the manifest lists them;
/// `golden/` is the tests' own and stays behind) into `dst`.
pub fn copy_bundle_files(dst: &std::path::Path) {
    for entry in std::fs::read_dir(bundle()).unwrap() {
        let p = entry.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, dst.join(p.file_name().unwrap())).unwrap();
        }
    }
    let samples = bundle().join("samples");
    if samples.is_dir() {
        std::fs::create_dir_all(dst.join("samples")).unwrap();
        for entry in std::fs::read_dir(samples).unwrap() {
            let p = entry.unwrap().path();
            std::fs::copy(&p, dst.join("samples").join(p.file_name().unwrap())).unwrap();
        }
    }
}

/// An empty model repository folder (removed when dropped).
pub fn repository(name: &str) -> Scratch {
    scratch(&format!("repo-{name}"))
}

/// Copies `models/sea-tiny` into `root/<model>/<version>/`, written beside it and moved in
/// (as docs/repository.md advises, so a polling server never sees half a bundle).
pub fn add_version(root: &std::path::Path, model: &str, version: &str) -> PathBuf {
    let stage = root.join(format!(".stage-{model}-{version}"));
    std::fs::create_dir_all(&stage).unwrap();
    copy_bundle_files(&stage);
    let dst = root.join(model).join(version);
    std::fs::create_dir_all(root.join(model)).unwrap();
    std::fs::rename(&stage, &dst).unwrap();
    dst
}

/// Starts a server on the repository at `root` with `extra` flags; waits for start-up.
pub async fn start_repository(root: &std::path::Path, extra: &[&str]) -> (Server, String) {
    let mut flags = vec!["--model-repository", root.to_str().unwrap()];
    flags.extend_from_slice(extra);
    start(&flags).await
}

/// The repository index: (name, version) → (state, reason).
pub async fn index(
    c: &reqwest::Client,
    base: &str,
) -> std::collections::BTreeMap<(String, String), (String, String)> {
    let v = get_json(c, format!("{base}/v1/models")).await;
    v["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            let s = |k: &str| m[k].as_str().unwrap().to_string();
            ((s("name"), s("version")), (s("state"), s("reason")))
        })
        .collect()
}

/// `sea-serve serve` from the repository root on port 0 (HTTP and gRPC), without spinning;
/// the caller adds its flags.
pub fn serve_command() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_sea-serve"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "serve",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .args(SPIN_OFF);
    c
}

/// A `sea-serve serve` process on ports it picks itself (`127.0.0.1:0`, read back from its
/// JSON log: no race with other tests for a free port), killed when dropped. Its whole log is
/// kept and printed when the test fails; every wait fails at once, with that log, when the
/// process has exited.
pub struct Spawned {
    pub child: std::process::Child,
    pub http: u16,
    pub grpc: u16,
    /// The `--admin-addr` listener's port, when there is one.
    pub admin: Option<u16>,
    log: std::sync::Arc<Log>,
}

/// A child's stderr, line by line, as it arrives; `closed` once the pipe ends (it exited).
#[derive(Default)]
struct Log {
    state: std::sync::Mutex<(Vec<String>, bool)>,
    grew: std::sync::Condvar,
}

/// How long any wait on a spawned server may take before the test fails (far above what a
/// loaded CI machine needs; reaching it is a bug, reported with the log).
pub const WAIT: Duration = Duration::from_secs(120);

impl Spawned {
    /// Starts `sea-serve serve` with `args` (from the repository root) and waits until it
    /// listens.
    pub fn serve(args: &[&str]) -> Spawned {
        Spawned::command(args, &[])
    }

    /// [`Spawned::serve`] with extra environment variables.
    pub fn command(args: &[&str], env: &[(&str, &str)]) -> Spawned {
        use std::io::BufRead;
        let mut child = serve_command()
            .args(["--log-format", "json"])
            .args(args)
            .envs(env.iter().copied())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let log = std::sync::Arc::new(Log::default());
        let stderr = child.stderr.take().unwrap();
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                sink.state.lock().unwrap().0.push(line);
                sink.grew.notify_all();
            }
            sink.state.lock().unwrap().1 = true;
            sink.grew.notify_all();
        });
        let mut server = Spawned {
            child,
            http: 0,
            grpc: 0,
            admin: None,
            log,
        };
        let listening = server.wait_log(0, "the listening line", |v| {
            v["fields"]["http_addr"].is_string()
        });
        let port = |k: &str| {
            let addr = listening["fields"][k].as_str()?.trim_start_matches("Some(");
            addr.trim_end_matches(')')
                .parse::<std::net::SocketAddr>()
                .ok()
                .map(|a| a.port())
        };
        server.http = port("http_addr").expect("the HTTP port");
        server.grpc = port("grpc_addr").expect("the gRPC port");
        server.admin = port("admin");
        server
    }

    /// `http://127.0.0.1:<http port>`.
    pub fn base(&self) -> String {
        format!("http://127.0.0.1:{}", self.http)
    }

    /// Waits until the start-up models are warm and the server reports ready.
    pub fn wait_ready(&self) {
        self.wait_log(0, "readiness", |v| {
            v["fields"]["message"] == "models warm, ready"
        });
    }

    /// The number of log lines so far (a starting point for [`Spawned::wait_log`]).
    pub fn log_len(&self) -> usize {
        self.log.state.lock().unwrap().0.len()
    }

    /// The first JSON log line from index `from` on for which `found` holds; fails the test
    /// (with the log) when the process exits first or after [`WAIT`].
    pub fn wait_log(
        &self,
        from: usize,
        what: &str,
        found: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let until = std::time::Instant::now() + WAIT;
        let mut state = self.log.state.lock().unwrap();
        let mut next = from;
        loop {
            while next < state.0.len() {
                let v = serde_json::from_str(&state.0[next]).unwrap_or_default();
                next += 1;
                if found(&v) {
                    return v;
                }
            }
            let now = std::time::Instant::now();
            let why = if state.1 {
                "sea-serve exited"
            } else if now >= until {
                "timed out"
            } else {
                state = self.log.grew.wait_timeout(state, until - now).unwrap().0;
                continue;
            };
            let log = state.0.join("\n");
            drop(state);
            panic!("{why} while waiting for {what}; its log:\n{log}");
        }
    }

    /// Everything the process has logged so far.
    pub fn log(&self) -> String {
        self.log.state.lock().unwrap().0.join("\n")
    }

    /// Sends `signal` (`libc::SIGHUP`, ...) to the process.
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child's pid; it has not been reaped (we hold `child`).
        let r = unsafe { libc::kill(self.child.id() as i32, signal) };
        assert_eq!(r, 0, "kill({}, {signal})", self.child.id());
    }

    /// Waits for the process to exit (bounded by [`WAIT`]; the log on failure).
    pub fn wait_exit(&mut self) -> std::process::ExitStatus {
        let until = std::time::Instant::now() + WAIT;
        let mut state = self.log.state.lock().unwrap();
        while !state.1 {
            let now = std::time::Instant::now();
            assert!(
                now < until,
                "sea-serve did not exit; its log:\n{}",
                state.0.join("\n")
            );
            state = self.log.grew.wait_timeout(state, until - now).unwrap().0;
        }
        drop(state);
        self.child.wait().unwrap()
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            eprintln!(
                "--- sea-serve (pid {}) log ---\n{}",
                self.child.id(),
                self.log()
            );
        }
    }
}

/// The nice values of process `pid`'s threads named `name` (Linux; `self`: this one).
pub fn nice_of_threads(pid: &str, name: &str) -> Vec<i32> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .filter_map(|t| {
            let stat = std::fs::read_to_string(t.ok()?.path().join("stat")).ok()?;
            let (comm, rest) = stat.split_once(" (")?.1.rsplit_once(") ")?;
            // After the name: state, ..., nice is the 17th field.
            (comm == name).then(|| rest.split(' ').nth(16)?.parse().ok())?
        })
        .collect()
}
