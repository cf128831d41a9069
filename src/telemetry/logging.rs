//! Log output for every command (`serve`, `predict`, `eval`): `tracing` to stderr, human
//! lines or one JSON object per line, filtered by `RUST_LOG` (default `info`); with a tracer
//! provider, the same spans also go to OpenTelemetry (`traces`).

use opentelemetry_sdk::trace::SdkTracerProvider;
use tracing_subscriber::filter::LevelFilter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer, Registry};

type Boxed = Box<dyn Layer<Registry> + Send + Sync>;

/// Starts `tracing` output: one JSON object per line with `json`, else human lines; spans
/// at info level and above also to `traces` when given.
pub fn init(json: bool, traces: Option<&SdkTracerProvider>) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,ort=warn".into());
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    let fmt: Boxed = if json {
        fmt.json().with_filter(filter).boxed()
    } else {
        fmt.with_filter(filter).boxed()
    };
    let mut layers = vec![fmt];
    if let Some(p) = traces {
        layers.push(
            super::traces::layer(p)
                .with_filter(LevelFilter::INFO)
                .boxed(),
        );
    }
    let _ = tracing_subscriber::registry().with(layers).try_init();
}
