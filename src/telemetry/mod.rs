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
    /// `sea_stream_frames_total{transport,status}`: frames of streams (gRPC `PredictStream`,
    /// ROS 2 cameras) by outcome; `DROPPED`: replaced unread by a newer frame (ROS 2).
    pub stream_frames: IntCounterVec,
    /// `sea_request_duration_seconds{route}`: whole request, as the edge sees it.
    pub request_seconds: HistogramVec,
    /// The per-model families below, labelled `{model,version}` (see [`ModelMetrics`]).
    /// `sea_queue_duration_seconds`: enqueue → batch start.
    queue_seconds: HistogramVec,
    /// `sea_preprocess_duration_seconds`: decode + resize + normalise.
    preprocess_seconds: HistogramVec,
    /// `sea_inference_duration_seconds`: one batch in ONNX Runtime.
    inference_seconds: HistogramVec,
    /// `sea_postprocess_duration_seconds`: scores, captions, heatmaps.
    postprocess_seconds: HistogramVec,
    /// `sea_batch_size`: images per executed batch.
    batch_size: HistogramVec,
    /// `sea_queue_depth`: images waiting now.
    queue_depth: IntGaugeVec,
    /// `sea_rejected_total{reason}`: overloaded, over_budget, deadline, cancelled, stale,
    /// superseded.
    rejected: IntCounterVec,
    /// `sea_priority_queue_depth{priority}`: images waiting now, by priority level.
    level_depth: IntGaugeVec,
    /// `sea_priority_queue_duration_seconds{priority}`: enqueue → batch start, by level.
    level_queue_seconds: HistogramVec,
    /// `sea_priority_rejected_total{priority,reason}`: requests of a level not computed, by
    /// reason (those of `sea_rejected_total`).
    level_rejected: IntCounterVec,
    /// `sea_text_cache_total{result}`: text embeddings looked up in the cache (hit, miss).
    text_cache: IntCounterVec,
    /// `sea_text_encoded_total`: texts run through the text encoder.
    text_encoded: IntCounterVec,
    /// `sea_preempted_batches_total`: batches of lower levels stopped for a level-1 image.
    preempted_batches: IntCounterVec,
    /// `sea_text_encode_duration_seconds`: one run of the text encoder.
    text_encode_seconds: HistogramVec,
    /// `sea_inference_failures_total{kind}`: batches the model failed on (`error`: ONNX
    /// Runtime returned one, `panic`: the runner panicked and was contained).
    inference_failures: IntCounterVec,
    /// `sea_instances_up`: model instances taking batches (an instance whose rebuild after a
    /// failed batch failed is down).
    instances_up: IntGaugeVec,
    /// `sea_instance_rebuilds_total{result}`: instances rebuilt after a failed batch (ok,
    /// failed).
    instance_rebuilds: IntCounterVec,
    /// `sea_model_info{name,version,device}` = 1 for each model version being served.
    model_info: IntGaugeVec,
    /// `sea_ready`: 1 when every required model is warm, every required link is up and the
    /// server is not draining.
    pub ready: IntGauge,
    /// `sea_memory_budget_bytes`: the budget for request data (`--memory-budget-mb`).
    pub memory_budget: IntGauge,
    /// `sea_memory_reserved_bytes`: what requests hold of it now, until their answers are
    /// sent (a stream frame's, until its answer message is built; set when scraped).
    pub memory_reserved: IntGauge,
    /// `sea_connections{listener}`: open connections.
    pub connections: IntGaugeVec,
    /// `sea_connections_rejected_total{listener}`: connections turned away at the limit.
    pub connections_rejected: IntCounterVec,
    /// `sea_client_rejections_total{client,reason}`: requests and frames refused by fair
    /// share (`rate`, `in_flight`), by client name (`unnamed` for clients known by address).
    pub client_rejections: IntCounterVec,
    /// `sea_client_in_flight{client}`: a named client's prediction requests being answered,
    /// under `--client-max-in-flight` (named clients only).
    pub client_in_flight: IntGaugeVec,
    /// `sea_records_total{result}`: predictions offered to the recorder (`--record`), by
    /// result: `written`, `dropped` (its queue was full), `failed` (a write failed).
    pub records: IntCounterVec,
    /// `sea_record_bytes_total`: bytes of MCAP messages written.
    pub record_bytes: IntCounter,
    /// `sea_recorder_healthy`: 1 while records are written (or no recorder), 0 after a
    /// failed write until the next one succeeds.
    pub recorder_healthy: IntGauge,
}

const LATENCY_BUCKETS: [f64; 16] = [
    0.0005, 0.001, 0.002, 0.004, 0.008, 0.015, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5,
    10.0,
];

/// The labels of every per-model family.
const MODEL: &[&str] = &["model", "version"];
const REJECT_REASONS: [&str; 6] = [
    "overloaded",
    "over_budget",
    "deadline",
    "cancelled",
    "stale",
    "superseded",
];
/// The priority levels' labels (at most `engine::priority::MAX_LEVELS`).
const LEVELS: [&str; 8] = ["1", "2", "3", "4", "5", "6", "7", "8"];
const LEVEL: &[&str] = &["model", "version", "priority"];
const FAILURE_KINDS: [&str; 2] = ["error", "panic"];
const CACHE_RESULTS: [&str; 2] = ["hit", "miss"];
const REBUILD_RESULTS: [&str; 2] = ["ok", "failed"];

/// A counter family with these labels.
fn counter(name: &str, help: &str, labels: &[&str]) -> IntCounterVec {
    IntCounterVec::new(Opts::new(name, help), labels).expect("valid counter")
}

/// A gauge family with these labels.
fn gauge(name: &str, help: &str, labels: &[&str]) -> IntGaugeVec {
    IntGaugeVec::new(Opts::new(name, help), labels).expect("valid gauge")
}

/// A latency histogram of one model version.
fn histogram(name: &str, help: &str) -> HistogramVec {
    HistogramVec::new(
        HistogramOpts::new(name, help).buckets(LATENCY_BUCKETS.to_vec()),
        MODEL,
    )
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
        let requests = counter(
            "sea_requests_total",
            "Requests by route and status",
            &["route", "status"],
        );
        let request_seconds = HistogramVec::new(
            HistogramOpts::new("sea_request_duration_seconds", "Request latency by route")
                .buckets(LATENCY_BUCKETS.to_vec()),
            &["route"],
        )
        .expect("valid histogram");
        let stream_frames = counter(
            "sea_stream_frames_total",
            "Frames of streams (gRPC PredictStream, ROS 2 cameras), by transport and status",
            &["transport", "status"],
        );
        let batch_size = HistogramVec::new(
            HistogramOpts::new("sea_batch_size", "Images per executed batch").buckets(vec![
                1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0,
            ]),
            MODEL,
        )
        .expect("valid histogram");
        let rejected = counter(
            "sea_rejected_total",
            "Requests not computed, by reason",
            &["model", "version", "reason"],
        );
        let level_rejected = counter(
            "sea_priority_rejected_total",
            "Requests not computed, by priority level and reason",
            &["model", "version", "priority", "reason"],
        );
        let level_queue_seconds = HistogramVec::new(
            HistogramOpts::new(
                "sea_priority_queue_duration_seconds",
                "Time from enqueue to batch start, by priority level",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            LEVEL,
        )
        .expect("valid histogram");
        let text_cache = counter(
            "sea_text_cache_total",
            "Text embedding cache lookups, by result (hit, miss)",
            &["model", "version", "result"],
        );
        let inference_failures = counter(
            "sea_inference_failures_total",
            "Batches the model failed on, by kind (error, panic)",
            &["model", "version", "kind"],
        );
        let instances_up = gauge("sea_instances_up", "Model instances taking batches", MODEL);
        let instance_rebuilds = counter(
            "sea_instance_rebuilds_total",
            "Instances rebuilt after a failed batch, by result (ok, failed)",
            &["model", "version", "result"],
        );
        let model_info = gauge(
            "sea_model_info",
            "The model versions being served",
            &["name", "version", "device"],
        );
        let connections = gauge(
            "sea_connections",
            "Open connections by listener",
            &["listener"],
        );
        let connections_rejected = counter(
            "sea_connections_rejected_total",
            "Connections turned away at the connection limit, by listener",
            &["listener"],
        );
        let client_rejections = counter(
            "sea_client_rejections_total",
            "Requests and stream frames refused by fair share, by client and reason",
            &["client", "reason"],
        );
        let client_in_flight = gauge(
            "sea_client_in_flight",
            "A named client's requests being answered (fair share)",
            &["client"],
        );
        let records = counter(
            "sea_records_total",
            "Predictions offered to the recorder, by result (written, dropped, failed)",
            &["result"],
        );
        let m = Metrics {
            records,
            record_bytes: IntCounter::new(
                "sea_record_bytes_total",
                "Bytes of MCAP messages written",
            )
            .expect("valid counter"),
            recorder_healthy: IntGauge::new(
                "sea_recorder_healthy",
                "1 while the recorder writes (or there is none), 0 after a failed write",
            )
            .expect("valid gauge"),
            client_rejections,
            client_in_flight,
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
            queue_depth: gauge(
                "sea_queue_depth",
                "Images waiting in the batcher queue",
                MODEL,
            ),
            rejected,
            level_depth: gauge(
                "sea_priority_queue_depth",
                "Images waiting in the batcher queue, by priority level",
                LEVEL,
            ),
            level_queue_seconds,
            level_rejected,
            text_cache,
            inference_failures,
            preempted_batches: counter(
                "sea_preempted_batches_total",
                "Batches of lower priority levels stopped for a level-1 image (their images were queued again)",
                MODEL,
            ),
            text_encoded: counter(
                "sea_text_encoded_total",
                "Texts run through the text encoder",
                MODEL,
            ),
            text_encode_seconds: histogram(
                "sea_text_encode_duration_seconds",
                "One run of the text encoder",
            ),
            instances_up,
            instance_rebuilds,
            model_info,
            ready: IntGauge::new("sea_ready", "1 when ready to serve").expect("valid gauge"),
            memory_budget: IntGauge::new(
                "sea_memory_budget_bytes",
                "Memory budget for request data (--memory-budget-mb)",
            )
            .expect("valid gauge"),
            memory_reserved: IntGauge::new(
                "sea_memory_reserved_bytes",
                "Memory reserved by requests in flight, until their answers are sent",
            )
            .expect("valid gauge"),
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
            Box::new(m.level_depth.clone()),
            Box::new(m.level_queue_seconds.clone()),
            Box::new(m.level_rejected.clone()),
            Box::new(m.rejected.clone()),
            Box::new(m.text_cache.clone()),
            Box::new(m.inference_failures.clone()),
            Box::new(m.text_encoded.clone()),
            Box::new(m.preempted_batches.clone()),
            Box::new(m.text_encode_seconds.clone()),
            Box::new(m.instances_up.clone()),
            Box::new(m.instance_rebuilds.clone()),
            Box::new(m.model_info.clone()),
            Box::new(m.ready.clone()),
            Box::new(m.memory_budget.clone()),
            Box::new(m.memory_reserved.clone()),
            Box::new(m.connections.clone()),
            Box::new(m.connections_rejected.clone()),
            Box::new(m.client_rejections.clone()),
            Box::new(m.client_in_flight.clone()),
            Box::new(traces::SPANS_DROPPED.clone()),
            Box::new(m.records.clone()),
            Box::new(m.record_bytes.clone()),
            Box::new(m.recorder_healthy.clone()),
        ];
        for c in collectors {
            m.registry.register(c).expect("unique metric names");
        }
        for (route, ok) in ROUTES {
            m.requests.with_label_values(&[route, ok]);
            m.request_seconds.with_label_values(&[route]);
        }
        m.stream_frames.with_label_values(&["grpc", "OK"]);
        for result in ["written", "dropped", "failed"] {
            m.records.with_label_values(&[result]);
        }
        m.recorder_healthy.set(1);
        for listener in ["http", "grpc"] {
            m.connections.with_label_values(&[listener]);
            m.connections_rejected.with_label_values(&[listener]);
        }
        m
    }

    /// The series of one loaded model version, created now (so scrapers see them before its
    /// first request); [`Metrics::forget_model`] removes them on unload.
    pub fn model(&self, model: &str, version: &str, device: &str) -> ModelMetrics {
        let l = [model, version];
        for r in REJECT_REASONS {
            self.rejected.with_label_values(&[model, version, r]);
        }
        for k in FAILURE_KINDS {
            self.inference_failures
                .with_label_values(&[model, version, k]);
        }
        for r in CACHE_RESULTS {
            self.text_cache.with_label_values(&[model, version, r]);
        }
        for r in REBUILD_RESULTS {
            self.instance_rebuilds
                .with_label_values(&[model, version, r]);
        }
        self.model_info
            .with_label_values(&[model, version, device])
            .set(1);
        ModelMetrics {
            labels: [model.to_string(), version.to_string()],
            device: device.to_string(),
            queue_seconds: self.queue_seconds.with_label_values(&l),
            preprocess_seconds: self.preprocess_seconds.with_label_values(&l),
            inference_seconds: self.inference_seconds.with_label_values(&l),
            postprocess_seconds: self.postprocess_seconds.with_label_values(&l),
            batch_size: self.batch_size.with_label_values(&l),
            queue_depth: self.queue_depth.with_label_values(&l),
            text_encoded: self.text_encoded.with_label_values(&l),
            preempted_batches: self.preempted_batches.with_label_values(&l),
            instances_up: self.instances_up.with_label_values(&l),
            instance_rebuilds: self.instance_rebuilds.clone(),
            text_encode_seconds: self.text_encode_seconds.with_label_values(&l),
            rejected: self.rejected.clone(),
            level_depth: self.level_depth.clone(),
            level_queue_seconds: self.level_queue_seconds.clone(),
            level_rejected: self.level_rejected.clone(),
            text_cache: self.text_cache.clone(),
            inference_failures: self.inference_failures.clone(),
        }
    }

    /// Removes every series of an unloaded model version.
    pub fn forget_model(&self, m: &ModelMetrics) {
        let [model, version] = [m.labels[0].as_str(), m.labels[1].as_str()];
        let l = [model, version];
        let _ = self
            .model_info
            .remove_label_values(&[model, version, &m.device]);
        for h in [
            &self.queue_seconds,
            &self.preprocess_seconds,
            &self.inference_seconds,
            &self.postprocess_seconds,
            &self.batch_size,
            &self.text_encode_seconds,
        ] {
            let _ = h.remove_label_values(&l);
        }
        let _ = self.queue_depth.remove_label_values(&l);
        let _ = self.instances_up.remove_label_values(&l);
        let _ = self.text_encoded.remove_label_values(&l);
        let _ = self.preempted_batches.remove_label_values(&l);
        for level in LEVELS {
            let _ = self
                .level_depth
                .remove_label_values(&[model, version, level]);
            let _ = self
                .level_queue_seconds
                .remove_label_values(&[model, version, level]);
            for r in REJECT_REASONS {
                let _ = self
                    .level_rejected
                    .remove_label_values(&[model, version, level, r]);
            }
        }
        for (vec, extras) in [
            (&self.rejected, &REJECT_REASONS[..]),
            (&self.inference_failures, &FAILURE_KINDS[..]),
            (&self.text_cache, &CACHE_RESULTS[..]),
            (&self.instance_rebuilds, &REBUILD_RESULTS[..]),
        ] {
            for e in extras {
                let _ = vec.remove_label_values(&[model, version, e]);
            }
        }
    }

    /// Counts one finished request of `route` with its status and latency (through
    /// [`request::finish`] only).
    fn record_request(&self, route: &str, status: &str, latency: std::time::Duration) {
        self.requests.with_label_values(&[route, status]).inc();
        self.request_seconds
            .with_label_values(&[route])
            .observe(latency.as_secs_f64());
    }

    /// Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        let _ = prometheus::TextEncoder::new().encode(&self.registry.gather(), &mut buf);
        String::from_utf8(buf).unwrap_or_default()
    }
}

/// The series of one model version, handed to its engine, batcher and text encoder.
#[derive(Clone)]
pub struct ModelMetrics {
    labels: [String; 2],
    device: String,
    pub queue_seconds: Histogram,
    pub preprocess_seconds: Histogram,
    pub inference_seconds: Histogram,
    pub postprocess_seconds: Histogram,
    pub batch_size: Histogram,
    pub queue_depth: IntGauge,
    pub text_encoded: IntCounter,
    pub preempted_batches: IntCounter,
    pub text_encode_seconds: Histogram,
    pub instances_up: IntGauge,
    instance_rebuilds: IntCounterVec,
    rejected: IntCounterVec,
    level_depth: IntGaugeVec,
    level_queue_seconds: HistogramVec,
    level_rejected: IntCounterVec,
    text_cache: IntCounterVec,
    inference_failures: IntCounterVec,
}

impl ModelMetrics {
    fn child(&self, vec: &IntCounterVec, extra: &str) -> IntCounter {
        vec.with_label_values(&[self.labels[0].as_str(), self.labels[1].as_str(), extra])
    }

    /// `sea_rejected_total{reason}` of this model version.
    pub fn rejected(&self, reason: &str) -> IntCounter {
        self.child(&self.rejected, reason)
    }

    /// `sea_priority_queue_depth` of one level (`level`: its number) of this model version.
    pub fn level_depth(&self, level: &str) -> IntGauge {
        let [model, version] = &self.labels;
        self.level_depth.with_label_values(&[model, version, level])
    }

    /// `sea_priority_queue_duration_seconds` of one level of this model version.
    pub fn level_queue_seconds(&self, level: &str) -> Histogram {
        let [model, version] = &self.labels;
        self.level_queue_seconds
            .with_label_values(&[model, version, level])
    }

    /// `sea_priority_rejected_total{reason}` of one level of this model version.
    pub fn level_rejected(&self, level: &str, reason: &str) -> IntCounter {
        let [model, version] = &self.labels;
        self.level_rejected
            .with_label_values(&[model, version, level, reason])
    }

    /// The per-level series of levels `1..=count`, created now (so scrapers see them).
    pub fn create_levels(&self, count: usize) {
        for level in &LEVELS[..count.min(LEVELS.len())] {
            self.level_depth(level);
            self.level_queue_seconds(level);
            for r in REJECT_REASONS {
                self.level_rejected(level, r);
            }
        }
    }

    /// `sea_text_cache_total{result}` of this model version.
    pub fn text_cache(&self, result: &str) -> IntCounter {
        self.child(&self.text_cache, result)
    }

    /// `sea_instance_rebuilds_total{result}` of this model version.
    pub fn instance_rebuilds(&self, result: &str) -> IntCounter {
        self.child(&self.instance_rebuilds, result)
    }

    /// `sea_inference_failures_total{kind}` of this model version.
    pub fn inference_failures(&self, kind: &str) -> IntCounter {
        self.child(&self.inference_failures, kind)
    }

    /// Series of a model outside any server (`sea-serve predict`, `eval`, unit tests).
    pub fn detached() -> ModelMetrics {
        Metrics::new().model("detached", "0", "cpu")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
