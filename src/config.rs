//! Command line and environment configuration: every setting is a `--flag` and a `SEA_*`
//! variable; the doc comments are the `--help` text. The model, repository, edge and trace
//! flags become plain settings structs here ([`ModelArgs::settings`],
//! [`ServeArgs::model_settings`], [`ServeArgs::repository`], [`ServeArgs::edge`],
//! [`ServeArgs::traces`]); `server` reads its listener and gRPC settings from [`ServeArgs`]
//! itself, and the commands take their `*Args`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::api::auth::KeyRing;
use crate::api::fair::Limits;
use crate::api::ros2::settings::Ros2Args;
use crate::api::state::EdgeConfig;
use crate::engine::batcher::BatcherConfig;
use crate::engine::budget::{MemoryBudget, request_bytes};
use crate::engine::cpu::{self, CpuWork};
use crate::engine::priority::QueuePolicy;
use crate::engine::{EngineConfig, HeatmapFormat, HeatmapScope, Levels, ModelSettings, Shared};
use crate::imaging::ImageLimits;
use crate::model::LoadOptions;
use crate::model::runtime::{ConvSearch, DeviceChoice, GpuOptions, RuntimeOptions};
use crate::record::RecordSettings;
use crate::repository::{ModelControl, RepositorySettings, Source};
use crate::telemetry::request::AccessLog;
use crate::telemetry::traces::{OtlpProtocol, TraceSettings};

/// sea-serve: Self-Explainable Affordance inference server.
#[derive(Debug, Parser)]
#[command(version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// What to run.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve the model over HTTP (and gRPC).
    Serve(Box<ServeArgs>),
    /// Predict intentions and heatmaps for image files, through the same engine.
    Predict(PredictArgs),
    /// Score a bundle on an AGD20K-layout test split (KLD/SIM/NSS, T_a@k, T_o@k).
    Eval(EvalArgs),
    /// Print the OpenAPI 3 document of the native HTTP API (docs/openapi.json).
    Openapi,
    /// Run a recording (`serve --record`) through a model and report what changed; exits
    /// non-zero when something did.
    Replay(ReplayArgs),
}

/// Settings of the model runtime, shared by every command.
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Model bundle directory (see docs/model-bundle.md).
    #[arg(
        long,
        alias = "bundle",
        env = "SEA_MODEL",
        default_value = "models/sea-tiny"
    )]
    pub model: PathBuf,
    /// Vision file key in the manifest's `files` (e.g. `vision_int8`).
    #[arg(long, env = "SEA_VISION_FILE", default_value = "vision")]
    pub vision_file: String,
    /// Path to libonnxruntime.so (otherwise ./.ort, then next to the executable).
    #[arg(long, env = "SEA_ORT_LIB")]
    pub ort_lib: Option<PathBuf>,
    /// Execution provider: `cpu`, `cuda[:N]`, `tensorrt[:N]` (start-up fails when it cannot
    /// be used) or `auto` (CUDA on GPU 0 if possible, else the CPU, logged).
    #[arg(long, env = "SEA_DEVICE", default_value = "cpu")]
    pub device: DeviceChoice,
    /// GPU devices: cap on ONNX Runtime's CUDA memory arena per instance, in MiB (0: no
    /// cap); with a cap the arena grows by what is needed instead of doubling.
    #[arg(long, env = "SEA_GPU_MEM_LIMIT_MB", default_value_t = 0)]
    pub gpu_mem_limit_mb: u64,
    /// GPU devices: how cuDNN picks convolution algorithms.
    #[arg(long, env = "SEA_CUDNN_CONV_ALGO_SEARCH", value_enum, default_value_t = ConvSearch::Exhaustive)]
    pub cudnn_conv_algo_search: ConvSearch,
    /// Model instances (ONNX Runtime sessions), each running one batch at a time.
    #[arg(long, env = "SEA_INSTANCES", default_value_t = 1)]
    pub instances: usize,
    /// ONNX Runtime intra-op threads per instance (0: cores / instances).
    #[arg(long, env = "SEA_INTRA_THREADS", default_value_t = 0)]
    pub intra_threads: usize,
    /// Whether ONNX Runtime's intra-op threads spin (busy-wait) for work between operators:
    /// lower latency on cores of its own; `false` leaves idle cores to decoding, heatmaps and
    /// other processes (the tests run with `false`).
    #[arg(long, env = "SEA_ORT_SPINNING", default_value_t = true, action = clap::ArgAction::Set)]
    pub ort_spinning: bool,
    /// Warm-up inferences per instance before the server reports ready.
    #[arg(long, env = "SEA_WARMUP_RUNS", default_value_t = 1)]
    pub warmup_runs: usize,
    /// Largest batch the batcher forms.
    #[arg(long, env = "SEA_MAX_BATCH_SIZE", default_value_t = 8)]
    pub max_batch_size: usize,
    /// Longest wait, in microseconds from a batch's first image, before the batch closes.
    /// 0 (Triton's default): take what is queued when an instance is free, never wait.
    #[arg(long, env = "SEA_MAX_QUEUE_DELAY_US", default_value_t = 0)]
    pub max_queue_delay_us: u64,
    /// Images that may wait in the queue; beyond it requests are rejected at once (503).
    #[arg(long, env = "SEA_MAX_QUEUE_SIZE", default_value_t = 64)]
    pub max_queue_size: usize,
    /// Largest accepted image, in decoded pixels (width × height), checked before decoding.
    #[arg(long, env = "SEA_MAX_PIXELS", default_value_t = 40_000_000)]
    pub max_pixels: u64,
    /// Largest accepted image side, in pixels.
    #[arg(long, env = "SEA_MAX_DIMENSION", default_value_t = 16_384)]
    pub max_dimension: u32,
    /// Largest top_k a request may ask for.
    #[arg(long, env = "SEA_MAX_TOP_K", default_value_t = 50)]
    pub max_top_k: usize,
    /// Default number of predictions returned.
    #[arg(long, env = "SEA_DEFAULT_TOP_K", default_value_t = 5)]
    pub default_top_k: usize,
    /// Text embeddings kept for intent queries (`text`, `ranking=heads`); 0: no cache.
    #[arg(long, env = "SEA_TEXT_CACHE_SIZE", default_value_t = 1024)]
    pub text_cache_size: usize,
    /// Longest `text` query accepted, in bytes.
    #[arg(long, env = "SEA_MAX_TEXT_BYTES", default_value_t = 512)]
    pub max_text_bytes: usize,
    /// Largest heatmap rendered, in pixels (4 MP: 1920×1080 is not scaled): image-sized
    /// heatmaps of bigger images are scaled down to it, keeping the aspect (their `scale`
    /// says so); a larger `WxH` is refused.
    #[arg(long, env = "SEA_MAX_HEATMAP_PIXELS", default_value_t = 4_194_304)]
    pub max_heatmap_pixels: u64,
    /// Memory for request data — decoded images and heatmaps as answered — shared by every
    /// request and model, MiB; a request that does not fit now is refused (503
    /// `over_budget`). 0: four images at --max-pixels (docs/reliability.md).
    #[arg(long, env = "SEA_MEMORY_BUDGET_MB", default_value_t = 0)]
    pub memory_budget_mb: u64,
    /// Priority levels, 1 (highest) to N (at most 8); a request asks one with `priority`
    /// (docs/fleet.md).
    #[arg(long, env = "SEA_PRIORITY_LEVELS", default_value_t = 2)]
    pub priority_levels: u8,
    /// The level of requests that ask none.
    #[arg(long, env = "SEA_DEFAULT_PRIORITY", default_value_t = 1)]
    pub default_priority: u8,
    /// Percent of each model's queue and of the memory budget that only level 1 may take,
    /// so a flood at lower levels never takes the last place from it (with one level: none).
    #[arg(long, env = "SEA_PRIORITY_RESERVED_PERCENT", default_value_t = 25)]
    pub priority_reserved_percent: u8,
    /// A level's queue policy, `LEVEL:key=value,...` with keys `max_queue_size`,
    /// `default_deadline_ms`, `when_full=reject|wait` and `max_batch_size` (the largest batch
    /// its images join); repeat for more levels (a model's config.json
    /// `priority_queue_policy` overrides it).
    #[arg(long = "queue-policy", env = "SEA_QUEUE_POLICY", value_delimiter = ';', value_parser = QueuePolicy::parse_flag)]
    pub queue_policies: Vec<(u8, QueuePolicy)>,
    /// How much lower the OS priority (Linux nice) of the threads that decode and render
    /// for levels below 1 is while level 1 is active (a level-1 request within 2 s), 1 to
    /// 19, so a bulk job's CPU work yields the cores to level 1's; 0: every level's at the
    /// process's priority. Also the lower-levels instance's (`--lower-priority-instance`).
    #[arg(long, env = "SEA_LOWER_PRIORITY_NICE", default_value_t = cpu::DEFAULT_LOWER_NICE,
          value_parser = clap::value_parser!(u8).range(0..=19))]
    pub lower_priority_nice: u8,
    /// Whether a level-1 image queued while every instance computes stops a batch that
    /// holds only lower levels (its images go back to the queue's front and run again; the
    /// batch that next holds one of them runs to its end), so a robot's frame does not wait
    /// for a bulk job's batch. With a lower-levels instance, only while it is down.
    #[arg(long, env = "SEA_PREEMPT", default_value_t = true, action = clap::ArgAction::Set)]
    pub preempt: bool,
    /// One more instance of each model with two or more levels, for the levels below 1
    /// only, whose thread and ONNX Runtime threads run at `--lower-priority-nice`; the other
    /// instances then take level 1 only (each side takes the other's levels while none of
    /// its own is up), so a bulk job's inference yields the cores to a robot's frames.
    /// Costs one more session's memory per model; nothing is preempted while it is up.
    #[arg(long, env = "SEA_LOWER_PRIORITY_INSTANCE", default_value_t = false, action = clap::ArgAction::Set)]
    pub lower_priority_instance: bool,
}

/// Log output format.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines.
    Human,
    /// One JSON object per line.
    Json,
}

/// `sea-serve serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// A model repository in Triton's layout, `DIR/<name>/<version>/` bundle folders (with an
    /// optional `DIR/<name>/config.json`); served instead of the lone bundle of --model.
    #[arg(long, env = "SEA_MODEL_REPOSITORY")]
    pub model_repository: Option<PathBuf>,
    /// Model control: `none` (load everything at start-up), `explicit` (--load-model at
    /// start-up, then the load/unload API), `poll` (follow the repository folder).
    #[arg(long, env = "SEA_MODEL_CONTROL", value_enum, default_value_t = ModelControl::None)]
    pub model_control: ModelControl,
    /// `explicit`: a model to load at start-up (repeatable, or comma-separated; `*`: all).
    #[arg(long = "load-model", env = "SEA_LOAD_MODEL", value_delimiter = ',')]
    pub load_models: Vec<String>,
    /// The model of the routes that name none (`/v1/affordance`, gRPC requests with an empty
    /// `model_name`). Unset: the only model, when there is one.
    #[arg(long, env = "SEA_DEFAULT_MODEL")]
    pub default_model: Option<String>,
    /// Models readiness waits for (comma-separated). Unset: those loaded at start-up.
    #[arg(long, env = "SEA_REQUIRE_MODELS", value_delimiter = ',')]
    pub require_models: Option<Vec<String>>,
    /// `poll`: seconds between reads of the repository folder.
    #[arg(long, env = "SEA_REPOSITORY_POLL_SECS", default_value_t = 15)]
    pub repository_poll_secs: u64,
    /// HTTP listen address.
    #[arg(long, env = "SEA_HTTP_ADDR", default_value = "0.0.0.0:8080")]
    pub http_addr: SocketAddr,
    /// gRPC listen address.
    #[arg(long, env = "SEA_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,
    /// Largest gRPC message in bytes (both directions).
    #[arg(long, env = "SEA_GRPC_MAX_MESSAGE_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub grpc_max_message_bytes: usize,
    /// HTTP/2 keepalive ping interval for gRPC connections, seconds (0: off).
    #[arg(long, env = "SEA_GRPC_KEEPALIVE_INTERVAL_S", default_value_t = 30)]
    pub grpc_keepalive_interval_s: u64,
    /// Seconds to wait for a keepalive ping's answer before closing the connection.
    #[arg(long, env = "SEA_GRPC_KEEPALIVE_TIMEOUT_S", default_value_t = 10)]
    pub grpc_keepalive_timeout_s: u64,
    /// Frames of one PredictStream computed at once; the server stops reading beyond it.
    #[arg(long, env = "SEA_STREAM_MAX_INFLIGHT", default_value_t = 4)]
    pub stream_max_inflight: usize,
    /// Bearer token required on predict, model and admin routes (HTTP `Authorization:
    /// Bearer <key>`, gRPC `authorization` metadata): one key with every scope, named
    /// `api-key`. Unset (and no --api-keys-file): no authentication.
    #[arg(long, env = "SEA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Named keys with scopes (`predict`, `models`, `metrics`), JSON, keys in clear or as
    /// SHA-256 (docs/fleet.md); re-read on SIGHUP and /admin/reload.
    #[arg(long, env = "SEA_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// Fair share: requests (and stream frames) per second each client may send, on the
    /// prediction routes of HTTP, gRPC and OIP; a client is its key's or certificate's name,
    /// else its address. A keys-file entry may set its own (`rate`). Unset: no limit.
    #[arg(long, env = "SEA_CLIENT_RATE")]
    pub client_rate: Option<f64>,
    /// Requests a client may send at once above --client-rate (default: one second's worth;
    /// at least 0.001/s).
    #[arg(long, env = "SEA_CLIENT_BURST", requires = "client_rate")]
    pub client_burst: Option<u32>,
    /// Prediction requests each client may have in flight (a stream holds one for its whole
    /// life; its frames count against the rate). Unset: no limit.
    #[arg(long, env = "SEA_CLIENT_MAX_IN_FLIGHT")]
    pub client_max_in_flight: Option<usize>,
    /// Also require a key (scope `metrics`) on /metrics (probes /healthz and /readyz always
    /// stay open); `--metrics-auth` is the same flag.
    #[arg(
        long,
        alias = "metrics-auth",
        env = "SEA_PROTECT_METRICS",
        default_value_t = false
    )]
    pub protect_metrics: bool,
    /// Serve the web page at `/` and the API docs (Swagger UI) at `/docs`.
    #[arg(long, env = "SEA_UI", default_value_t = true, action = clap::ArgAction::Set)]
    pub ui: bool,
    /// Origins allowed by CORS on the HTTP API (comma-separated, `*` for any). Unset: CORS off.
    #[arg(long, env = "SEA_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
    /// Separate address for the admin routes (`/admin/*`, plus probes and metrics); when
    /// set, the main HTTP address no longer serves `/admin/*`.
    #[arg(long, env = "SEA_ADMIN_ADDR")]
    pub admin_addr: Option<SocketAddr>,
    /// Open connections per listener; beyond it new connections are turned away at once
    /// (plain HTTP with a 503 JSON answer).
    #[arg(long, env = "SEA_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Seconds a connection has for its TLS handshake and first bytes, and an HTTP/1
    /// request for its whole head (slow-loris guard).
    #[arg(long, env = "SEA_HEADER_READ_TIMEOUT_S", default_value_t = 10)]
    pub header_read_timeout_s: u64,
    /// Seconds an HTTP request body has to arrive completely (408 after it), and a gRPC
    /// unary call has to be answered, reading its message included (`CANCELLED` after it).
    #[arg(long, env = "SEA_BODY_READ_TIMEOUT_S", default_value_t = 30)]
    pub body_read_timeout_s: u64,
    /// TLS certificate chain (PEM) for every listener; needs --tls-key. Unset: plain TCP.
    #[arg(long, env = "SEA_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) matching --tls-cert.
    #[arg(long, env = "SEA_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// CA certificates (PEM) that client certificates must chain to (mutual TLS on every
    /// listener); the certificate's subject CN names the client. Needs --tls-cert.
    #[arg(long, env = "SEA_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// With --tls-client-ca: `required` refuses a handshake without a client certificate,
    /// `optional` lets it in (keys then decide).
    #[arg(long, env = "SEA_TLS_CLIENT_AUTH", value_enum, default_value_t = ClientAuthMode::Required, requires = "tls_client_ca")]
    pub tls_client_auth: ClientAuthMode,
    /// Largest request body in bytes (HTTP).
    #[arg(long, env = "SEA_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Record every prediction (input as received, options, answer with its top-1 heatmap,
    /// who asked and how) into rotating MCAP files in this folder: it stores camera images
    /// (docs/fleet.md). Off by default.
    #[arg(long, env = "SEA_RECORD")]
    pub record: Option<PathBuf>,
    /// Fraction of predictions recorded, evenly spread, in (0, 1].
    #[arg(long, env = "SEA_RECORD_SAMPLE", default_value_t = 1.0)]
    pub record_sample: f64,
    /// A recording file is finished and a new one started past this many bytes.
    #[arg(long, env = "SEA_RECORD_FILE_BYTES", default_value_t = 256 << 20)]
    pub record_file_bytes: u64,
    /// ... or past this many seconds.
    #[arg(long, env = "SEA_RECORD_FILE_SECONDS", default_value_t = 3600)]
    pub record_file_seconds: u64,
    /// The most the folder's recordings may take; the oldest files are deleted beyond it
    /// (0: no cap).
    #[arg(long, env = "SEA_RECORD_MAX_BYTES", default_value_t = 8 << 30)]
    pub record_max_bytes: u64,
    /// Memory for records waiting to be written, MiB; beyond it records are dropped and
    /// counted, never waited for.
    #[arg(long, env = "SEA_RECORD_QUEUE_MB", default_value_t = 64)]
    pub record_queue_mb: u64,
    /// Deadline applied to requests that bring none, in milliseconds (0: none).
    #[arg(long, env = "SEA_DEFAULT_DEADLINE_MS", default_value_t = 0)]
    pub default_deadline_ms: u64,
    /// Seconds to finish in-flight requests after SIGTERM/SIGINT before exiting.
    #[arg(long, env = "SEA_DRAIN_TIMEOUT_S", default_value_t = 30)]
    pub drain_timeout_s: u64,
    /// Milliseconds open HTTP connections stay after SIGTERM, so requests already on their
    /// way get an answer (503 "shutting down", `Connection: close`) rather than a reset.
    #[arg(long, env = "SEA_DRAIN_GRACE_MS", default_value_t = 500)]
    pub drain_grace_ms: u64,
    /// Log format.
    #[arg(long, env = "SEA_LOG_FORMAT", value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,
    /// One log line per request (target `sea_serve::access`, level info).
    #[arg(long, env = "SEA_ACCESS_LOG", default_value_t = true, action = clap::ArgAction::Set)]
    pub access_log: bool,
    /// Also log health, readiness and metrics probes in the access log.
    #[arg(long, env = "SEA_ACCESS_LOG_PROBES", default_value_t = false)]
    pub access_log_probes: bool,
    /// OpenTelemetry collector to export traces to (e.g. http://127.0.0.1:4317 for gRPC,
    /// http://127.0.0.1:4318/v1/traces for HTTP). Unset: no tracing.
    #[arg(long, env = "SEA_OTLP_ENDPOINT")]
    pub otlp_endpoint: Option<String>,
    /// OTLP transport.
    #[arg(long, env = "SEA_OTLP_PROTOCOL", value_enum, default_value_t = OtlpProtocol::Grpc)]
    pub otlp_protocol: OtlpProtocol,
    /// `service.name` of the exported spans.
    #[arg(long, env = "SEA_OTLP_SERVICE_NAME", default_value = "sea-serve")]
    pub otlp_service_name: String,
    /// Fraction of new traces sampled, 0..=1 (a client's sampled `traceparent` is followed).
    #[arg(long, env = "SEA_TRACE_SAMPLE_RATIO", default_value_t = 1.0)]
    pub trace_sample_ratio: f64,
    #[command(flatten)]
    pub ros2: Ros2Args,
}

/// `sea-serve predict`.
#[derive(Debug, Clone, Args)]
pub struct PredictArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Image files.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Predictions per image (default: --default-top-k).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Write `<stem>.overlay.png` (heatmap of the top prediction over the image) here.
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Print JSON (the HTTP response body) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Whether a client certificate is required (`--tls-client-auth`).
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum ClientAuthMode {
    Required,
    Optional,
}

/// What `sea-serve eval --intent` conditions on.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
#[value(rename_all = "lower")]
pub enum EvalIntent {
    /// The ground-truth action.
    Action,
}

/// Test split of an AGD20K-layout dataset.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
#[value(rename_all = "lower")]
pub enum Split {
    Seen,
    Unseen,
}

impl Split {
    /// The folder name AGD20K uses.
    pub fn folder(self) -> &'static str {
        match self {
            Split::Seen => "Seen",
            Split::Unseen => "Unseen",
        }
    }
}

/// `sea-serve replay`.
#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// The bundle is `--model`; the model flags apply as for `serve` (`--vision-file
    /// vision_int8` replays against the int8 network).
    #[command(flatten)]
    pub model: ModelArgs,
    /// MCAP files `serve --record` wrote.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Largest change of a recorded intention's score that is not reported.
    #[arg(long, default_value_t = 0.001)]
    pub tolerance: f64,
    /// Smallest IoU of the top-1 heatmaps (their pixels of at least 0.5) not reported.
    #[arg(long, default_value_t = 0.9)]
    pub min_iou: f64,
}

/// `sea-serve eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// The bundle is `--model` (alias `--bundle`); the model flags apply as for `serve`.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Dataset root holding `Seen/` and/or `Unseen/` in AGD20K's layout.
    #[arg(long)]
    pub data: PathBuf,
    /// Which test split to score.
    #[arg(long, value_enum, ignore_case = true, default_value_t = Split::Seen)]
    pub split: Split,
    /// Also score the map of the ground-truth (action, object) pair (LOCATE's protocol).
    #[arg(long)]
    pub gt_intent: bool,
    /// Also score the map of the best pair given the ground-truth action (`action`: the
    /// robot knows what it wants to do; the server's `action=` intent query).
    #[arg(long, value_enum)]
    pub intent: Option<EvalIntent>,
    /// Print the full report (overall, per action, per image) as JSON instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Write overlay pictures of the N images with the worst top-1 KLD into DIR.
    #[arg(long, num_args = 2, value_names = ["N", "DIR"])]
    pub worst: Option<Vec<String>>,
    /// Score only the first N images (in folder order).
    #[arg(long)]
    pub limit: Option<usize>,
}

impl ModelArgs {
    /// Intra-op threads per instance after resolving 0 to an even share of the cores.
    pub fn resolved_intra_threads(&self) -> usize {
        if self.intra_threads > 0 {
            self.intra_threads
        } else {
            (num_cpus::get() / self.instances.max(1)).max(1)
        }
    }

    /// The priority levels and their queue policies (`--priority-levels`, ...).
    pub fn levels(&self) -> anyhow::Result<Levels> {
        Levels::new(
            self.priority_levels,
            self.default_priority,
            self.priority_reserved_percent,
            &self.queue_policies,
        )
        .map_err(anyhow::Error::msg)
    }

    /// Runtime, load and engine settings (no default deadline: `serve` adds one).
    pub fn settings(&self) -> anyhow::Result<ModelSettings> {
        let levels = self.levels()?;
        Ok(ModelSettings {
            runtime: RuntimeOptions {
                library: self.ort_lib.clone(),
                device: self.device,
                spinning: self.ort_spinning,
                gpu: GpuOptions {
                    memory_limit: (self.gpu_mem_limit_mb > 0)
                        .then_some(self.gpu_mem_limit_mb << 20),
                    conv_search: self.cudnn_conv_algo_search,
                },
            },
            load: LoadOptions {
                instances: self.instances.max(1),
                intra_threads: self.resolved_intra_threads(),
                vision_file: self.vision_file.clone(),
                warmup_runs: self.warmup_runs.max(1),
                lower_instance: self
                    .lower_priority_instance
                    .then_some(self.lower_priority_nice),
            },
            engine: EngineConfig {
                limits: ImageLimits {
                    max_pixels: self.max_pixels,
                    max_dimension: self.max_dimension,
                },
                batcher: BatcherConfig {
                    max_batch_size: self.max_batch_size.max(1),
                    max_queue_delay: Duration::from_micros(self.max_queue_delay_us),
                    max_queue_size: self.max_queue_size.max(1),
                    levels,
                    preempt: self.preempt,
                },
                default_top_k: self.default_top_k,
                max_top_k: self.max_top_k,
                default_deadline: None,
                text_cache_size: self.text_cache_size,
                max_text_bytes: self.max_text_bytes,
                max_heatmap_pixels: self.max_heatmap_pixels.max(1),
            },
            shared: Shared {
                budget: Arc::new(MemoryBudget::with_levels(
                    self.memory_budget_bytes(),
                    &levels,
                )),
                cpu: Arc::new(CpuWork::new(self.lower_priority_nice)),
                instances_changed: Default::default(),
                recorder: None,
            },
        })
    }

    /// `--memory-budget-mb`, or by default room for four images of `--max-pixels` decoding
    /// at once (with their top-1 PNG heatmaps at the heatmap limit).
    pub fn memory_budget_bytes(&self) -> u64 {
        if self.memory_budget_mb > 0 {
            return self.memory_budget_mb << 20;
        }
        let one = request_bytes(
            self.max_pixels,
            self.max_heatmap_pixels.min(self.max_pixels),
            HeatmapFormat::Png,
            HeatmapScope::Top1,
            1,
            false,
        );
        4 * one
    }
}

impl ServeArgs {
    /// The model settings with the server's default deadline.
    pub fn model_settings(&self) -> anyhow::Result<ModelSettings> {
        let mut s = self.model.settings()?;
        s.engine.default_deadline =
            (self.default_deadline_ms > 0).then(|| Duration::from_millis(self.default_deadline_ms));
        Ok(s)
    }

    /// The recorder's settings, with `--record`.
    pub fn record(&self) -> Option<RecordSettings> {
        Some(RecordSettings {
            dir: self.record.clone()?,
            sample: self.record_sample,
            file_bytes: self.record_file_bytes.max(1 << 20),
            file_age: Duration::from_secs(self.record_file_seconds.max(1)),
            max_bytes: self.record_max_bytes,
            queue_bytes: self.record_queue_mb.max(1) << 20,
        })
    }

    /// The served models: the repository folder, or the lone bundle of `--model`.
    pub fn repository(&self) -> anyhow::Result<RepositorySettings> {
        Ok(RepositorySettings {
            source: match &self.model_repository {
                Some(dir) => Source::Folder(dir.clone()),
                None => Source::Bundle(self.model.model.clone()),
            },
            control: self.model_control,
            startup_models: self.load_models.clone(),
            default_model: self.default_model.clone(),
            required: self.require_models.clone(),
            poll_interval: Duration::from_secs(self.repository_poll_secs.max(1)),
            unload_timeout: Duration::from_secs(self.drain_timeout_s),
            model: self.model_settings()?,
        })
    }

    /// What is served, for log lines and errors.
    pub fn models_path(&self) -> &std::path::Path {
        self.model_repository
            .as_deref()
            .unwrap_or(&self.model.model)
    }

    /// Where traces go (nowhere without `--otlp-endpoint`).
    pub fn traces(&self) -> TraceSettings {
        TraceSettings {
            endpoint: self.otlp_endpoint.clone(),
            protocol: self.otlp_protocol,
            service_name: self.otlp_service_name.clone(),
            sample_ratio: self.trace_sample_ratio,
        }
    }

    /// The client-certificate settings, with --tls-client-ca.
    pub fn client_auth(&self) -> Option<crate::server::tls::ClientAuth> {
        self.tls_client_ca
            .as_ref()
            .map(|ca| crate::server::tls::ClientAuth {
                ca: ca.clone(),
                required: self.tls_client_auth == ClientAuthMode::Required,
            })
    }

    /// What every HTTP and gRPC edge applies before the engine; fails on a bad keys file.
    pub fn edge(&self) -> anyhow::Result<EdgeConfig> {
        let keys = KeyRing::load(self.api_key.as_deref(), self.api_keys_file.as_deref())?;
        let client_limits = Limits {
            rate: self.client_rate,
            burst: self.client_burst,
            max_in_flight: self.client_max_in_flight,
        };
        client_limits.validate().map_err(|why| {
            anyhow::anyhow!("--client-rate / --client-burst / --client-max-in-flight: {why}")
        })?;
        Ok(EdgeConfig {
            client_limits,
            max_body_bytes: self.max_body_bytes,
            body_read_timeout: Duration::from_secs(self.body_read_timeout_s),
            keys: Arc::new(keys),
            protect_metrics: self.protect_metrics,
            cors_origins: self.cors_origins.clone(),
            ui: self.ui,
            access_log: AccessLog {
                on: self.access_log,
                probes: self.access_log_probes,
            },
            admin_separate: self.admin_addr.is_some(),
        })
    }
}
