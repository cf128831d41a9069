// Included (hidden lines) by the crate's doc examples so that `cargo test --workspace` runs
// them against a real server; not part of the library. Starts the workspace's `sea-serve`
// binary (which `cargo test --workspace` builds for the server's own tests) on models/sea-tiny,
// on a gRPC port it picks itself, waits until the model is warm, and kills it when dropped.

/// A running `sea-serve serve`; `url` is its gRPC address.
struct DocServer {
    child: std::process::Child,
    url: String,
}

impl Drop for DocServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts the server with `args` and waits (at most 120 s) until it is ready; panics with its
/// log if it exits or times out first.
fn doc_server(args: &[&str]) -> DocServer {
    use std::io::BufRead;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(|t| root.join(t))
        .unwrap_or_else(|| root.join("target"));
    // The most recently built profile's binary (`cargo test` or `cargo test --release`).
    let binary = ["debug", "release"]
        .iter()
        .map(|p| target.join(p).join("sea-serve"))
        .filter_map(|b| Some((b.metadata().ok()?.modified().ok()?, b)))
        .max()
        .map(|(_, b)| b)
        .expect("no sea-serve binary under target/: run `cargo test --workspace`");
    let mut child = std::process::Command::new(&binary)
        .current_dir(&root)
        .args(["serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
        .args(["--log-format", "json", "--ort-spinning", "false"])
        .args(args)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e}", binary.display()));
    let (lines, log) = std::sync::mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = lines.send(line); // after readiness nobody listens: the pipe is drained
        }
    });
    let (mut seen, mut url) = (Vec::new(), None);
    let until = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let wait = until.saturating_duration_since(std::time::Instant::now());
        let Ok(line) = log.recv_timeout(wait) else {
            panic!("sea-serve exited or timed out before ready; its log:\n{}", seen.join("\n"));
        };
        if let Some((_, rest)) = line.split_once("\"grpc_addr\":\"") {
            url = rest.split('"').next().map(|addr| format!("http://{addr}"));
        }
        if line.contains("\"models warm, ready\"") {
            break;
        }
        seen.push(line);
    }
    DocServer {
        url: url.expect("the listening line names grpc_addr"),
        child,
    }
}
