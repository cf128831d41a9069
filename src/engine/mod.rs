//! The engine: the one place that knows the order of work for a request —
//! option and intent checks → memory reservation (`budget`) → admission → preprocess
//! (blocking pool) → enqueue (batcher), beside it a text query's embedding (`texts`) →
//! await → ranking under the intent → postprocess (blocking pool) — and the rules every
//! transport shares: option limits, intents (`intent`), deadlines and the model's metadata
//! ([`ModelInfo`]). Every edge and `sea-serve predict` call [`Engine::predict`];
//! `sea-serve eval` calls [`Engine::infer`]. Answers are values: wire encodings (base64,
//! little-endian floats, schemas) belong to the edges.

mod answer;
pub mod batcher;
pub mod budget;
mod info;
pub mod intent;
mod texts;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::error::{Result, SeaError};
use crate::imaging::{self, ImageInput, ImageLimits};
use crate::model::outputs::ImageOutput;
use crate::model::runtime::{Runtime, RuntimeOptions};
use crate::model::session::VisionSession;
use crate::model::{self, LoadOptions, ModelSpec};
use crate::telemetry::{self, Metrics, ModelMetrics};
pub use batcher::Freshness;
use batcher::{Batcher, BatcherConfig, Inference, Job};
use budget::{MemoryBudget, Reservation};
pub use info::{ModelInfo, PairInfo, Serving};
pub use intent::{Intent, Ranking};
use texts::TextQueries;
use tracing::Instrument as _;

/// Which form heatmaps come back in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeatmapFormat {
    /// An 8-bit grayscale PNG (encoded on the blocking pool).
    #[default]
    Png,
    /// The raw float values, row-major (the wire's `raw` / `RAW_F32`).
    Raw,
    /// No heatmap.
    None,
}

/// Which predictions get a heatmap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeatmapScope {
    /// Only the top prediction.
    #[default]
    Top1,
    /// Every returned prediction.
    All,
}

/// The size heatmaps are rendered at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeatmapSize {
    /// The displayed image size (after EXIF orientation).
    #[default]
    Image,
    /// The network's input size (`preprocess.width × height`).
    Model,
    /// The patch grid: no upsampling at all (clients that upsample themselves).
    Grid,
    /// Exactly this width × height.
    Exact(u32, u32),
    /// The image's aspect ratio with the longer side at most this (never upscaled).
    MaxSide(u32),
}

impl std::str::FromStr for HeatmapSize {
    type Err = SeaError;

    /// `image`, `model`, `grid`, `WxH` or `max_side=N` (the same text on every transport).
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            SeaError::BadOptions(format!(
                "heatmap_size {s:?}: expected image, model, grid, WxH or max_side=N"
            ))
        };
        let positive = |v: &str| v.trim().parse::<u32>().ok().filter(|&n| n > 0);
        Ok(match s.trim() {
            "" | "image" => HeatmapSize::Image,
            "model" => HeatmapSize::Model,
            "grid" => HeatmapSize::Grid,
            t => match (t.strip_prefix("max_side="), t.split_once(['x', 'X'])) {
                (Some(n), _) => HeatmapSize::MaxSide(positive(n).ok_or_else(bad)?),
                (None, Some((w, h))) => {
                    HeatmapSize::Exact(positive(w).ok_or_else(bad)?, positive(h).ok_or_else(bad)?)
                }
                _ => return Err(bad()),
            },
        })
    }
}

impl HeatmapSize {
    /// (width, height) for an image of `image` size on `spec`'s model; sizes that follow
    /// the image keep its aspect within `max_pixels` (`--max-heatmap-pixels`).
    pub fn resolve(self, image: (u32, u32), spec: &ModelSpec, max_pixels: u64) -> (u32, u32) {
        let (w, h) = image;
        let pixels = u64::from(w) * u64::from(h);
        let image = if pixels > max_pixels {
            let s = (max_pixels as f64 / pixels as f64).sqrt();
            let scale = |v: u32| ((f64::from(v) * s) as u32).max(1);
            (scale(w), scale(h))
        } else {
            image
        };
        match self {
            HeatmapSize::Image => image,
            HeatmapSize::Model => spec.input_size(),
            HeatmapSize::Grid => {
                let g = spec.manifest.grid;
                (g.width as u32, g.height as u32)
            }
            HeatmapSize::Exact(w, h) => (w, h),
            HeatmapSize::MaxSide(n) => {
                let (w, h) = image;
                let longer = w.max(h).max(1);
                if longer <= n {
                    image
                } else {
                    let scale =
                        |v: u32| ((u64::from(v) * u64::from(n) / u64::from(longer)) as u32).max(1);
                    (scale(w), scale(h))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::HeatmapSize;

    #[test]
    fn heatmap_sizes_parse_from_the_same_text_everywhere() {
        assert_eq!("".parse::<HeatmapSize>().unwrap(), HeatmapSize::Image);
        assert_eq!("grid".parse::<HeatmapSize>().unwrap(), HeatmapSize::Grid);
        assert_eq!(
            "64x48".parse::<HeatmapSize>().unwrap(),
            HeatmapSize::Exact(64, 48)
        );
        assert_eq!(
            "max_side=320".parse::<HeatmapSize>().unwrap(),
            HeatmapSize::MaxSide(320)
        );
        for bad in ["0x4", "x", "4x", "max_side=", "max_side=-1", "huge"] {
            assert!(bad.parse::<HeatmapSize>().is_err(), "{bad}");
        }
    }
}

/// Per-request options (same for every transport).
#[derive(Debug, Clone, Default)]
pub struct PredictOptions {
    pub top_k: Option<usize>,
    pub threshold: Option<f32>,
    pub heatmap: HeatmapFormat,
    pub heatmaps: HeatmapScope,
    /// The size heatmaps are rendered at.
    pub heatmap_size: HeatmapSize,
    /// What the client asks about (action, object, text, ranking).
    pub intent: Intent,
}

impl PredictOptions {
    /// Whether the prediction at `rank` (0-based) gets a heatmap.
    pub fn wants_heatmap(&self, rank: usize) -> bool {
        self.heatmap != HeatmapFormat::None && (rank == 0 || self.heatmaps == HeatmapScope::All)
    }
}

/// One image to answer.
#[derive(Debug, Clone)]
pub struct PredictRequest {
    pub image: ImageInput,
    pub options: PredictOptions,
    /// From [`Engine::deadline`].
    pub deadline: Option<Instant>,
    /// When the frame stops being worth computing (streams).
    pub freshness: Freshness,
}

/// A heatmap's pixels.
#[derive(Debug, Clone)]
pub enum HeatmapData {
    /// Raw values in [0, 1] after min-max and β, row-major.
    Raw(Vec<f32>),
    /// The values quantised to an 8-bit grayscale PNG.
    Png(Vec<u8>),
}

/// Where on the object one intention happens.
#[derive(Debug, Clone)]
pub struct Heatmap {
    pub width: u32,
    pub height: u32,
    /// β applied.
    pub threshold: f32,
    /// Image pixels per heatmap pixel (x, y): peak and bbox are in heatmap pixels.
    pub scale: (f32, f32),
    pub data: HeatmapData,
    pub peak: (u32, u32),
    pub bbox: Option<[u32; 4]>,
    pub coverage: f32,
}

/// One ranked intention.
#[derive(Debug, Clone)]
pub struct PairPrediction {
    pub rank: usize,
    pub action: String,
    pub object: String,
    pub caption: String,
    pub score: f64,
    pub action_score: f64,
    pub object_score: f64,
    /// Whether the bundle lists this pair (`ranking=heads` may compose others).
    pub known_pair: bool,
    pub heatmap: Option<Heatmap>,
}

/// A known caption near a text query.
#[derive(Debug, Clone)]
pub struct Nearest {
    pub action: String,
    pub object: String,
    pub caption: String,
    /// Cosine of the two text embeddings.
    pub similarity: f32,
}

/// The answer to a free-text query.
#[derive(Debug, Clone)]
pub struct QueryAnswer {
    pub text: String,
    /// Where the text happens in the image (as for captions; absent with `heatmap=none`).
    pub heatmap: Option<Heatmap>,
    /// The known captions closest to the text, best first.
    pub nearest: Vec<Nearest>,
}

/// Time spent per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timing {
    pub queue: f64,
    pub preprocess: f64,
    pub inference: f64,
    pub postprocess: f64,
}

/// The answer to one image.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub model_name: String,
    pub model_version: String,
    pub width: u32,
    pub height: u32,
    pub predictions: Vec<PairPrediction>,
    /// The answer to the request's `text`, if it had one.
    pub query: Option<QueryAnswer>,
    pub batch_size: usize,
    pub timing: Timing,
    /// The memory budget held for this answer, released with its last clone: the edges
    /// hold it until the answer is sent (`api::edge::held`), a `PredictStream` frame only
    /// until its message is built.
    pub reservation: Reservation,
}

/// The network's outputs for one image, with the image's displayed (upright) size.
#[derive(Debug)]
pub struct RawOutput {
    pub inference: Inference<ImageOutput>,
    pub width: u32,
    pub height: u32,
    pub preprocess: Duration,
}

/// Engine settings beyond the model's.
#[derive(Debug, Clone, Copy)]
pub struct EngineConfig {
    pub limits: ImageLimits,
    pub batcher: BatcherConfig,
    pub default_top_k: usize,
    pub max_top_k: usize,
    /// Deadline of requests that bring none.
    pub default_deadline: Option<Duration>,
    /// Text embeddings kept (intent queries; 0: no cache).
    pub text_cache_size: usize,
    /// Longest `text` accepted, in bytes.
    pub max_text_bytes: usize,
    /// Largest heatmap rendered, in pixels: image-sized ones are scaled down to it.
    pub max_heatmap_pixels: u64,
}

/// Everything needed to load a bundle into an engine (built once from the flags).
#[derive(Debug, Clone)]
pub struct ModelSettings {
    pub runtime: RuntimeOptions,
    pub load: LoadOptions,
    pub engine: EngineConfig,
    /// What every model of the server shares.
    pub shared: Shared,
}

/// What the engines of one server share: the memory budget, and a signal that an
/// instance went down or came back (readiness is recomputed on it).
#[derive(Debug, Clone, Default)]
pub struct Shared {
    pub budget: Arc<MemoryBudget>,
    pub instances_changed: Arc<tokio::sync::Notify>,
}

/// The name and version a model is served under (a repository's folder names; for a
/// bundle served on its own, the manifest's).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelId {
    pub name: String,
    pub version: String,
}

impl std::fmt::Display for ModelId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} version {}", self.name, self.version)
    }
}

/// A loaded model with its batcher.
pub struct Engine {
    pub spec: Arc<ModelSpec>,
    info: Arc<ModelInfo>,
    batcher: Batcher<VisionSession>,
    texts: TextQueries,
    instances: usize,
    metrics: ModelMetrics,
    cfg: EngineConfig,
    budget: Arc<MemoryBudget>,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The margin by which the engine gives up before a client's deadline, so the client gets
/// the engine's `DeadlineExceeded` rather than a transport cancellation (10 %, at most
/// 25 ms: the answer must still cross a loaded machine before the client's own timer fires;
/// 5 ms was measured too little with the test suite's parallel load on 2 cores).
fn margin(budget: Duration) -> Duration {
    (budget / 10).min(Duration::from_millis(25))
}

/// The deadline of a time budget starting at `from`, less the margin (see
/// [`Engine::deadline`]).
pub fn deadline_for(budget: Duration, from: Instant) -> Instant {
    from + budget - margin(budget)
}

impl Engine {
    /// Loads, validates and warms the bundle, then starts the batcher (blocking: call it
    /// from a blocking context); `id` names it (default: the manifest's name and version).
    pub fn load(
        runtime: &Runtime,
        dir: &Path,
        opts: &LoadOptions,
        cfg: EngineConfig,
        shared: Shared,
        id: Option<&ModelId>,
        metrics: &Metrics,
    ) -> Result<Engine> {
        let model::Loaded {
            spec,
            sessions,
            text,
        } = model::load(runtime, dir, opts)?;
        let mut info = ModelInfo::of(&spec);
        info.serving = Serving {
            max_batch_size: cfg.batcher.max_batch_size,
            max_queue_delay_us: cfg.batcher.max_queue_delay.as_micros() as u64,
            max_queue_size: cfg.batcher.max_queue_size,
            instances: sessions.len(),
        };
        if let Some(id) = id {
            info.name.clone_from(&id.name);
            info.version.clone_from(&id.version);
        }
        let metrics = metrics.model(&info.name, &info.version, &info.device);
        let texts = TextQueries::start(
            text,
            cfg.text_cache_size,
            cfg.batcher.max_queue_size,
            metrics.clone(),
        )?;
        let info = Arc::new(info);
        let instances = sessions.len();
        let batcher = Batcher::start(sessions, cfg.batcher, metrics.clone())?
            .on_instances_changed(shared.instances_changed);
        Ok(Engine {
            spec: Arc::new(spec),
            info,
            batcher,
            texts,
            instances,
            metrics,
            cfg,
            budget: shared.budget,
        })
    }

    /// Initialises the runtime (its errors come first), then loads the bundle at `dir` on
    /// the blocking pool.
    pub async fn start(
        settings: &ModelSettings,
        dir: &Path,
        id: Option<ModelId>,
        metrics: Arc<Metrics>,
    ) -> Result<Engine> {
        let runtime = Runtime::init(&settings.runtime)?;
        let (dir, load, cfg) = (dir.to_path_buf(), settings.load.clone(), settings.engine);
        let shared = settings.shared.clone();
        tokio::task::spawn_blocking(move || {
            Engine::load(&runtime, &dir, &load, cfg, shared, id.as_ref(), &metrics)
        })
        .await
        .map_err(SeaError::internal)?
    }

    /// The series this engine records into (removed by the repository on unload).
    pub fn metrics(&self) -> &ModelMetrics {
        &self.metrics
    }

    /// The served model's metadata, the same for every transport.
    pub fn info(&self) -> &Arc<ModelInfo> {
        &self.info
    }

    /// The image limits requests are decoded under.
    pub fn limits(&self) -> ImageLimits {
        self.cfg.limits
    }

    /// The one deadline rule: the client's time budget (or the server's default when it
    /// brings none) from `from` — when the request (or a stream's frame) arrived — less a
    /// small margin so the engine answers `DeadlineExceeded` before the client gives up.
    pub fn deadline(&self, client: Option<Duration>, from: Instant) -> Option<Instant> {
        client
            .or(self.cfg.default_deadline)
            .map(|budget| deadline_for(budget, from))
    }

    /// Images a bulk client (`sea-serve eval`) should keep in flight: two full batches per
    /// instance, within the queue.
    pub fn inflight_capacity(&self) -> usize {
        (2 * self.cfg.batcher.max_batch_size * self.instances).min(self.cfg.batcher.max_queue_size)
    }

    /// Whether at least one instance takes batches (one whose rebuild after a failed batch
    /// failed does not).
    pub fn is_serving(&self) -> bool {
        self.batcher.instances_up() > 0
    }

    /// Checks options against the limits and the model; returns (top_k, β, intent).
    fn resolve(&self, o: &PredictOptions) -> Result<(usize, f32, intent::Resolved)> {
        let k = o.top_k.unwrap_or(self.cfg.default_top_k);
        if k == 0 || k > self.cfg.max_top_k {
            return Err(SeaError::BadOptions(format!(
                "top_k must be in 1..={}, got {k}",
                self.cfg.max_top_k
            )));
        }
        let threshold = o.threshold.unwrap_or(self.spec.manifest.heatmap.beta);
        if !(0.0..=1.0).contains(&threshold) {
            return Err(SeaError::BadOptions(format!(
                "threshold must be in [0, 1], got {threshold}"
            )));
        }
        // (max_side never upscales, so only an exact size can ask for too many pixels.)
        if let HeatmapSize::Exact(w, h) = o.heatmap_size {
            let max = self.cfg.limits.max_dimension;
            if w == 0 || h == 0 || w > max || h > max {
                return Err(SeaError::BadOptions(format!(
                    "heatmap_size must be within 1..={max} per side, got {w}x{h}"
                )));
            }
            let most = self.cfg.max_heatmap_pixels;
            if u64::from(w) * u64::from(h) > most {
                return Err(SeaError::BadOptions(format!(
                    "heatmap_size {w}x{h} is over the server's {most} pixels (--max-heatmap-pixels)"
                )));
            }
        }
        let intent = intent::resolve(&self.spec, &o.intent, self.cfg.max_text_bytes)?;
        Ok((k, threshold, intent))
    }

    /// Answers one image.
    pub async fn predict(&self, req: PredictRequest) -> Result<Prediction> {
        let (k, threshold, intent) = self.resolve(&req.options)?;
        let span = tracing::Span::current();
        span.record("top_k", k);
        span.record("model", self.info.name.as_str());
        let deadline = req.deadline;
        let reservation = self.reserve_memory(&req, k, intent.text.is_some()).await?;
        // The image and the text query's embedding are computed side by side.
        let query = async {
            match &intent.text {
                Some(q) => Ok(Some((
                    q.text.clone(),
                    self.texts
                        .embed(q.ids.clone(), deadline)
                        .instrument(tracing::info_span!("text_encode"))
                        .await?,
                ))),
                None => Ok(None),
            }
        };
        let (raw, query) = tokio::try_join!(self.infer(req.image, deadline, req.freshness), query)?;
        span.record("image.width", raw.width);
        span.record("image.height", raw.height);
        let out = &raw.inference.output;
        let scores = self.spec.scores(&out.action_logits, &out.object_logits);
        let candidates = intent::rank(&self.spec, &scores, &intent, k);
        let unlisted = self
            .unlisted_embeddings(&candidates, &req.options, deadline)
            .await?;
        let ranked = answer::Ranked {
            raw,
            scores,
            candidates,
            unlisted,
            query,
        };
        let (spec, info) = (self.spec.clone(), self.info.clone());
        let (options, max_heatmap) = (req.options, self.cfg.max_heatmap_pixels);
        let t1 = Instant::now();
        let preprocess = ranked.raw.preprocess;
        let mut prediction = tokio::task::spawn_blocking(move || {
            answer::answer(&spec, &info, &ranked, threshold, &options, max_heatmap)
        })
        .instrument(tracing::info_span!("postprocess"))
        .await
        .map_err(SeaError::internal)?;
        let post = t1.elapsed();
        self.metrics.postprocess_seconds.observe(post.as_secs_f64());
        prediction.timing.preprocess = ms(preprocess);
        prediction.timing.postprocess = ms(post);
        prediction.reservation = reservation;
        telemetry::request::record_served(
            &prediction.model_name,
            prediction.timing.queue,
            prediction.timing.inference,
            prediction.batch_size,
        );
        Ok(prediction)
    }

    /// Reserves what the request will hold (the bytes it carries, its decoded image and its
    /// heatmaps as answered) from the server's memory budget, from the image's header,
    /// before any decoding.
    async fn reserve_memory(
        &self,
        req: &PredictRequest,
        k: usize,
        text: bool,
    ) -> Result<Reservation> {
        let Some(size) = imaging::declared_size(&req.image) else {
            return Ok(Reservation::default()); // decoding will say what is wrong
        };
        let o = &req.options;
        let (hw, hh) = o
            .heatmap_size
            .resolve(size, &self.spec, self.cfg.max_heatmap_pixels);
        let bytes = budget::request_bytes(
            u64::from(size.0) * u64::from(size.1),
            u64::from(hw) * u64::from(hh),
            o.heatmap,
            o.heatmaps,
            k,
            text,
        ) + req.image.carried_bytes() as u64;
        self.budget
            .reserve(bytes, req.deadline)
            .await
            .inspect_err(|e| {
                if matches!(e, SeaError::OverBudget { .. }) {
                    self.metrics.rejected("over_budget").inc();
                }
            })
    }

    /// The caption embeddings of candidates the bundle does not list (`ranking=heads`) whose
    /// heatmap is wanted, encoded (or cached) like text queries.
    async fn unlisted_embeddings(
        &self,
        candidates: &[intent::Candidate],
        options: &PredictOptions,
        deadline: Option<Instant>,
    ) -> Result<Vec<Option<texts::Embedding>>> {
        let mut unlisted = vec![None; candidates.len()];
        for (rank, c) in candidates.iter().enumerate() {
            if c.pair.is_some() || !options.wants_heatmap(rank) {
                continue;
            }
            let caption = self.spec.manifest.caption(c.action, c.object);
            if !self.spec.has_text_encoder {
                return Err(SeaError::NoTextEncoder(format!(
                    "the heatmap of {caption:?}, a pair the model does not list, needs a text encoder, and this model ships none (ask heatmap=none, or ranking=joint)"
                )));
            }
            let ids = self.spec.tokenizer.ids(&caption)?;
            let embed = self.texts.embed(ids, deadline);
            unlisted[rank] = Some(embed.instrument(tracing::info_span!("text_encode")).await?);
        }
        Ok(unlisted)
    }

    /// Runs one image through admission, preprocessing, the queue and the model: the
    /// network's raw outputs, before any postprocessing (`predict` and `sea-serve eval`
    /// build on it).
    pub async fn infer(
        &self,
        image: ImageInput,
        deadline: Option<Instant>,
        freshness: Freshness,
    ) -> Result<RawOutput> {
        if let Some(e) = freshness.check(Instant::now()) {
            // Stale or superseded on arrival: not worth a queue slot.
            let reason = Freshness::reason(&e);
            self.metrics.rejected(reason).inc();
            return Err(e);
        }
        // Admission first: under overload a request is shed before it costs a decode.
        let slot = tracing::info_span!("admission").in_scope(|| self.batcher.reserve())?;
        let spec = self.spec.clone();
        let limits = self.cfg.limits;
        let t0 = Instant::now();
        let pre = tokio::task::spawn_blocking(move || {
            imaging::preprocess_input(&image, limits, &spec.manifest.preprocess)
        })
        .instrument(tracing::info_span!("preprocess"))
        .await
        .map_err(SeaError::internal)??;
        let preprocess = t0.elapsed();
        self.metrics
            .preprocess_seconds
            .observe(preprocess.as_secs_f64());

        let (tx, rx) = oneshot::channel();
        let (width, height) = (pre.width, pre.height);
        let job = Job {
            slot: Some(slot),
            input: pre.tensor,
            enqueued: Instant::now(),
            deadline,
            freshness,
            reply: tx,
            span: tracing::Span::current(),
            // Closed by the model thread when the job's batch starts.
            waiting: tracing::info_span!("queue"),
        };
        let enqueued = job.enqueued;
        self.batcher.submit(job)?;
        let inference = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx).await.map_err(|_| {
                self.metrics.rejected("deadline").inc();
                SeaError::DeadlineExceeded {
                    waited_ms: enqueued.elapsed().as_millis() as u64,
                }
            })?,
            None => rx.await,
        }
        .map_err(|_| SeaError::Internal("the model worker stopped".into()))??;
        Ok(RawOutput {
            inference,
            width,
            height,
            preprocess,
        })
    }

    /// Stops taking work and answers everything queued.
    pub fn shutdown(self) {
        self.batcher.shutdown();
    }
}
