//! Prometheus metrics, all names in one place. Every family is registered (and the common
//! label sets created) at start-up, so scrapers see them before the first request. Request
//! counts and latencies are recorded by one layer per transport (`server::http`,
//! `server::grpc`), keyed by the matched route or gRPC method. Log output: `logging`.

pub mod logging;
pub mod request;
pub mod traces;

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry,
};

/// The server's metrics.
pub struct Metrics {
    pub registry: Registry,
    /// `sea_requests_total{route,status}`: HTTP by matched route (`/v2/models/{name}/infer`),
    /// gRPC by method (`grpc:Predict`); a stream counts once, with its final status.
    pub requests: IntCounterVec,
    /// `sea_stream_frames_total{status}`: frames answered on `PredictStream`.
    pub stream_frames: IntCounterVec,
    /// `sea_request_duration_seconds{route}`: whole request, as the edge sees it.
    pub request_seconds: HistogramVec,
    /// `sea_queue_duration_seconds`: enqueue → batch start.
    pub queue_seconds: Histogram,
    /// `sea_preprocess_duration_seconds`: decode + resize + normalise.
    pub preprocess_seconds: Histogram,
    /// `sea_inference_duration_seconds`: one batch in ONNX Runtime.
    pub inference_seconds: Histogram,
    /// `sea_postprocess_duration_seconds`: scores, captions, heatmaps.
    pub postprocess_seconds: Histogram,
    /// `sea_batch_size`: images per executed batch.
    pub batch_size: Histogram,
    /// `sea_queue_depth`: images waiting now.
    pub queue_depth: IntGauge,
    /// `sea_rejected_total{reason}`: overloaded, deadline, cancelled, stale, superseded.
    pub rejected: IntCounterVec,
    /// `sea_text_cache_total{result}`: text embeddings looked up in the cache (hit, miss).
    pub text_cache: IntCounterVec,
    /// `sea_text_encoded_total`: texts run through the text encoder.
    pub text_encoded: IntCounter,
    /// `sea_text_encode_duration_seconds`: one run of the text encoder.
    pub text_encode_seconds: Histogram,
    /// `sea_inference_failures_total{kind}`: batches the model failed on (`error`: ONNX
    /// Runtime returned one, `panic`: the runner panicked and was contained).
    pub inference_failures: IntCounterVec,
    /// `sea_model_info{name,version,device}` = 1 for the model being served.
    pub model_info: IntGaugeVec,
    /// `sea_ready`: 1 when the model is warm and the server is not draining.
    pub ready: IntGauge,
    /// `sea_connections{listener}`: open connections.
    pub connections: IntGaugeVec,
    /// `sea_connections_rejected_total{listener}`: connections turned away at the limit.
    pub connections_rejected: IntCounterVec,
}

const LATENCY_BUCKETS: [f64; 16] = [
    0.0005, 0.001, 0.002, 0.004, 0.008, 0.015, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5,
    10.0,
];

fn histogram(name: &str, help: &str) -> Histogram {
    Histogram::with_opts(HistogramOpts::new(name, help).buckets(LATENCY_BUCKETS.to_vec()))
        .expect("valid histogram")
}

/// (route, success status) pairs pre-created in the request counters.
pub const ROUTES: [(&str, &str); 5] = [
    ("/v1/affordance", "200"),
    ("/v2/models/{name}/infer", "200"),
    ("grpc:ModelInfer", "OK"),
    ("grpc:Predict", "OK"),
    ("grpc:PredictStream", "OK"),
];

impl Metrics {
    /// Creates and registers every metric.
    pub fn new() -> Self {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new("sea_requests_total", "Requests by route and status"),
            &["route", "status"],
        )
        .expect("valid counter");
        let request_seconds = HistogramVec::new(
            HistogramOpts::new("sea_request_duration_seconds", "Request latency by route")
                .buckets(LATENCY_BUCKETS.to_vec()),
            &["route"],
        )
        .expect("valid histogram");
        let stream_frames = IntCounterVec::new(
            Opts::new(
                "sea_stream_frames_total",
                "Frames answered on PredictStream, by status",
            ),
            &["status"],
        )
        .expect("valid counter");
        let batch_size = Histogram::with_opts(
            HistogramOpts::new("sea_batch_size", "Images per executed batch").buckets(vec![
                1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0,
            ]),
        )
        .expect("valid histogram");
        let rejected = IntCounterVec::new(
            Opts::new("sea_rejected_total", "Requests not computed, by reason"),
            &["reason"],
        )
        .expect("valid counter");
        let text_cache = IntCounterVec::new(
            Opts::new(
                "sea_text_cache_total",
                "Text embedding cache lookups, by result (hit, miss)",
            ),
            &["result"],
        )
        .expect("valid counter");
        let inference_failures = IntCounterVec::new(
            Opts::new(
                "sea_inference_failures_total",
                "Batches the model failed on, by kind (error, panic)",
            ),
            &["kind"],
        )
        .expect("valid counter");
        let model_info = IntGaugeVec::new(
            Opts::new("sea_model_info", "The model being served"),
            &["name", "version", "device"],
        )
        .expect("valid gauge");
        let connections = IntGaugeVec::new(
            Opts::new("sea_connections", "Open connections by listener"),
            &["listener"],
        )
        .expect("valid gauge");
        let connections_rejected = IntCounterVec::new(
            Opts::new(
                "sea_connections_rejected_total",
                "Connections turned away at the connection limit, by listener",
            ),
            &["listener"],
        )
        .expect("valid counter");
        let m = Metrics {
            requests,
            stream_frames,
            connections,
            connections_rejected,
            request_seconds,
            queue_seconds: histogram(
                "sea_queue_duration_seconds",
                "Time from enqueue to batch start",
            ),
            preprocess_seconds: histogram(
                "sea_preprocess_duration_seconds",
                "Decode, resize and normalise",
            ),
            inference_seconds: histogram(
                "sea_inference_duration_seconds",
                "ONNX Runtime time per batch",
            ),
            postprocess_seconds: histogram(
                "sea_postprocess_duration_seconds",
                "Scores, captions and heatmaps",
            ),
            batch_size,
            queue_depth: IntGauge::new("sea_queue_depth", "Images waiting in the batcher queue")
                .expect("valid gauge"),
            rejected,
            text_cache,
            inference_failures,
            text_encoded: IntCounter::new(
                "sea_text_encoded_total",
                "Texts run through the text encoder",
            )
            .expect("valid counter"),
            text_encode_seconds: histogram(
                "sea_text_encode_duration_seconds",
                "One run of the text encoder",
            ),
            model_info,
            ready: IntGauge::new("sea_ready", "1 when ready to serve").expect("valid gauge"),
            registry,
        };
        let collectors: Vec<Box<dyn prometheus::core::Collector>> = vec![
            Box::new(m.requests.clone()),
            Box::new(m.stream_frames.clone()),
            Box::new(m.request_seconds.clone()),
            Box::new(m.queue_seconds.clone()),
            Box::new(m.preprocess_seconds.clone()),
            Box::new(m.inference_seconds.clone()),
            Box::new(m.postprocess_seconds.clone()),
            Box::new(m.batch_size.clone()),
            Box::new(m.queue_depth.clone()),
            Box::new(m.rejected.clone()),
            Box::new(m.text_cache.clone()),
            Box::new(m.inference_failures.clone()),
            Box::new(m.text_encoded.clone()),
            Box::new(m.text_encode_seconds.clone()),
            Box::new(m.model_info.clone()),
            Box::new(m.ready.clone()),
            Box::new(m.connections.clone()),
            Box::new(m.connections_rejected.clone()),
            Box::new(traces::SPANS_DROPPED.clone()),
        ];
        for c in collectors {
            m.registry.register(c).expect("unique metric names");
        }
        for (route, ok) in ROUTES {
            m.requests.with_label_values(&[route, ok]);
            m.request_seconds.with_label_values(&[route]);
        }
        m.stream_frames.with_label_values(&["OK"]);
        for kind in ["error", "panic"] {
            m.inference_failures.with_label_values(&[kind]);
        }
        for result in ["hit", "miss"] {
            m.text_cache.with_label_values(&[result]);
        }
        for listener in ["http", "grpc"] {
            m.connections.with_label_values(&[listener]);
            m.connections_rejected.with_label_values(&[listener]);
        }
        for reason in ["overloaded", "deadline", "cancelled", "stale", "superseded"] {
            m.rejected.with_label_values(&[reason]);
        }
        m
    }

    /// Counts one finished request of `route` with its status and latency since `started`
    /// (called by the transports' observe layers only).
    pub fn record_request(&self, route: &str, status: &str, started: std::time::Instant) {
        self.requests.with_label_values(&[route, status]).inc();
        self.request_seconds
            .with_label_values(&[route])
            .observe(started.elapsed().as_secs_f64());
    }

    /// Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        let _ = prometheus::TextEncoder::new().encode(&self.registry.gather(), &mut buf);
        String::from_utf8(buf).unwrap_or_default()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
