//! Log output for every command (`serve`, `predict`, `eval`): `tracing` to stderr, human
//! lines or one JSON object per line, filtered by `RUST_LOG` (default `info`).

/// Starts `tracing` output: one JSON object per line with `json`, else human lines.
pub fn init(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,ort=warn".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}
