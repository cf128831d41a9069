//! OpenTelemetry traces (off unless `--otlp-endpoint` is given): the `tracing` spans of a
//! request — its route span, admission, preprocess, queue wait, postprocess — and one span
//! per batch linked to the requests it carried, exported over OTLP (gRPC or HTTP/protobuf)
//! by the SDK's bounded batch processor on its own thread. The client's W3C `traceparent`
//! continues into the request span. A collector that is down or slow never holds a request
//! up: spans wait in the processor's bounded queue, and the ones an export loses are counted
//! in `sea_trace_spans_dropped_total`.

use std::sync::LazyLock;
use std::time::Duration;

use axum::http::HeaderMap;
use opentelemetry::propagation::{Extractor, TextMapPropagator};
use opentelemetry::trace::{TraceContextExt, TracerProvider as _};
use opentelemetry_otlp::{Protocol, WithExportConfig};
use opentelemetry_sdk::error::OTelSdkResult;
use opentelemetry_sdk::propagation::TraceContextPropagator;
use opentelemetry_sdk::trace::{
    BatchConfigBuilder, BatchSpanProcessor, Sampler, SdkTracerProvider, SpanData, SpanExporter,
};
use prometheus::IntCounter;
use tracing_opentelemetry::OpenTelemetrySpanExt;

/// `sea_trace_spans_dropped_total`: spans an export failed to deliver (collector down,
/// refusing or slower than the export timeout). Registered by every [`super::Metrics`].
pub static SPANS_DROPPED: LazyLock<IntCounter> = LazyLock::new(|| {
    IntCounter::new(
        "sea_trace_spans_dropped_total",
        "Trace spans lost because their export failed or timed out",
    )
    .expect("valid counter")
});

/// How spans travel to the collector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum OtlpProtocol {
    /// OTLP over gRPC (port 4317 by convention).
    #[default]
    Grpc,
    /// OTLP over HTTP with protobuf bodies (port 4318, path `/v1/traces`).
    Http,
}

/// Where and how to export traces.
#[derive(Debug, Clone)]
pub struct TraceSettings {
    /// The collector's URL; `None`: no tracing at all.
    pub endpoint: Option<String>,
    pub protocol: OtlpProtocol,
    pub service_name: String,
    /// Fraction of new traces sampled (a client's sampled `traceparent` is always followed).
    pub sample_ratio: f64,
}

/// How long one export may take before its spans count as dropped.
const EXPORT_TIMEOUT: Duration = Duration::from_secs(3);
/// Spans waiting for export, at most (more are dropped by the SDK, never blocking).
const MAX_QUEUE: usize = 4096;

/// The exporter, counting what it fails to deliver.
#[derive(Debug)]
struct Counted<E>(E);

impl<E: SpanExporter> SpanExporter for Counted<E> {
    async fn export(&self, batch: Vec<SpanData>) -> OTelSdkResult {
        let n = batch.len() as u64;
        let result = self.0.export(batch).await;
        if result.is_err() {
            SPANS_DROPPED.inc_by(n);
        }
        result
    }

    fn shutdown_with_timeout(&self, timeout: Duration) -> OTelSdkResult {
        self.0.shutdown_with_timeout(timeout)
    }

    fn force_flush(&self) -> OTelSdkResult {
        self.0.force_flush()
    }

    fn set_resource(&mut self, resource: &opentelemetry_sdk::Resource) {
        self.0.set_resource(resource);
    }
}

/// The tracer provider for `settings` (call within the tokio runtime: the gRPC exporter's
/// connection lives on it); `None` when tracing is off.
pub fn provider(settings: &TraceSettings) -> anyhow::Result<Option<SdkTracerProvider>> {
    let Some(endpoint) = &settings.endpoint else {
        return Ok(None);
    };
    let builder = opentelemetry_otlp::SpanExporter::builder();
    let exporter = match settings.protocol {
        OtlpProtocol::Grpc => builder
            .with_tonic()
            .with_endpoint(endpoint)
            .with_timeout(EXPORT_TIMEOUT)
            .build()?,
        OtlpProtocol::Http => builder
            .with_http()
            .with_protocol(Protocol::HttpBinary)
            .with_endpoint(endpoint)
            .with_timeout(EXPORT_TIMEOUT)
            .build()?,
    };
    let processor = BatchSpanProcessor::builder(Counted(exporter))
        .with_batch_config(
            BatchConfigBuilder::default()
                .with_max_queue_size(MAX_QUEUE)
                .with_scheduled_delay(Duration::from_millis(500))
                .build(),
        )
        .build();
    let ratio = settings.sample_ratio.clamp(0.0, 1.0);
    let resource = opentelemetry_sdk::Resource::builder()
        .with_service_name(settings.service_name.clone())
        .build();
    Ok(Some(
        SdkTracerProvider::builder()
            .with_span_processor(processor)
            .with_sampler(Sampler::ParentBased(Box::new(Sampler::TraceIdRatioBased(
                ratio,
            ))))
            .with_resource(resource)
            .build(),
    ))
}

/// The `tracing` layer that turns spans into OpenTelemetry spans of `provider`.
pub fn layer<S>(provider: &SdkTracerProvider) -> impl tracing_subscriber::Layer<S>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    tracing_opentelemetry::layer().with_tracer(provider.tracer("sea-serve"))
}

/// Reads W3C trace context from HTTP headers (gRPC metadata are HTTP/2 headers).
struct Headers<'a>(&'a HeaderMap);

impl Extractor for Headers<'_> {
    fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(|v| v.to_str().ok())
    }

    fn keys(&self) -> Vec<&str> {
        self.0.keys().map(|k| k.as_str()).collect()
    }
}

/// Makes `span` continue the client's trace when the request carries a `traceparent`.
pub fn continue_trace(span: &tracing::Span, headers: &HeaderMap) {
    if headers.contains_key("traceparent") {
        let cx = TraceContextPropagator::new().extract(&Headers(headers));
        let _ = span.set_parent(cx);
    }
}

/// Links a batch's span to the span of one request it carries (a batch serves many
/// traces, so it is linked to them rather than parented by one).
pub fn link(batch: &tracing::Span, request: &tracing::Span) {
    let cx = request.context();
    let sc = cx.span().span_context().clone();
    if sc.is_valid() {
        batch.add_link(sc);
    }
}

/// The trace id of the current span, when it is traced.
pub fn current_trace_id() -> Option<String> {
    let cx = tracing::Span::current().context();
    let sc = cx.span().span_context().clone();
    sc.is_valid().then(|| sc.trace_id().to_string())
}
