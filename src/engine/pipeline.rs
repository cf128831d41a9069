//! [`Engine`]: a loaded model with its batcher and text encoder, the settings it is loaded
//! with, and the order of work for one image (see the module above).

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use tokio::sync::oneshot;
use tracing::Instrument as _;

use super::answer;
use super::batcher::BatcherConfig;
use super::batcher::{Batcher, Freshness, Job};
use super::budget::{self, MemoryBudget, Reservation};
use super::cpu::CpuWork;
use super::info::{ModelInfo, Serving};
use super::intent;
use super::priority::{Ask, Priority};
use super::record::{self, Record, Recorder};
use super::texts::{self, TextQueries};
use super::types::{
    HeatmapSize, ModelId, PredictOptions, PredictRequest, Prediction, RawOutput, Timing,
};
use crate::error::{Result, SeaError};
use crate::imaging::{self, ImageInput, ImageLimits};
use crate::model::runtime::{Runtime, RuntimeOptions};
use crate::model::session::VisionSession;
use crate::model::{self, LoadOptions, ModelSpec};
use crate::telemetry::{self, Metrics, ModelMetrics};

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

/// What the engines of one server share: the memory budget, where CPU work runs by level,
/// a signal that an instance went down or came back (readiness is recomputed on it), and
/// the recorder (`--record`).
#[derive(Debug, Clone, Default)]
pub struct Shared {
    pub budget: Arc<MemoryBudget>,
    pub cpu: Arc<CpuWork>,
    pub instances_changed: Arc<tokio::sync::Notify>,
    pub recorder: Option<Arc<dyn Recorder>>,
}

/// A loaded model with its batcher.
pub struct Engine {
    pub spec: Arc<ModelSpec>,
    info: Arc<ModelInfo>,
    batcher: Batcher<VisionSession>,
    texts: TextQueries,
    /// Instances that take the lowest level.
    instances: usize,
    metrics: ModelMetrics,
    cfg: EngineConfig,
    budget: Arc<MemoryBudget>,
    cpu: Arc<CpuWork>,
    recorder: Option<Arc<dyn Recorder>>,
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

/// The longest time budget honoured: a client's larger one (`deadline_ms` is a u64) means
/// "no hurry", not an `Instant` overflow.
const LONGEST_BUDGET: Duration = Duration::from_secs(7 * 24 * 3600);

/// The deadline of a time budget starting at `from`, less the margin (see
/// [`Engine::deadline`]).
pub fn deadline_for(budget: Duration, from: Instant) -> Instant {
    let budget = budget.min(LONGEST_BUDGET);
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
        // A lower-levels instance only where there are lower levels.
        let opts = LoadOptions {
            lower_instance: opts
                .lower_instance
                .filter(|_| cfg.batcher.levels.count() > 1),
            ..opts.clone()
        };
        let model::Loaded {
            spec,
            sessions,
            lower,
            text,
        } = model::load(runtime, dir, &opts)?;
        let mut info = ModelInfo::of(&spec);
        info.serving = Serving {
            max_batch_size: cfg.batcher.max_batch_size,
            max_queue_delay_us: cfg.batcher.max_queue_delay.as_micros() as u64,
            max_queue_size: cfg.batcher.max_queue_size,
            instances: sessions.len() + usize::from(lower.is_some()),
            priority_levels: cfg.batcher.levels.count(),
            default_priority: cfg.batcher.levels.default_level(),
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
        // The instances that take the lowest level (`inflight_capacity`).
        let instances = if lower.is_some() { 1 } else { sessions.len() };
        let lower = lower.zip(opts.lower_instance);
        let batcher = Batcher::start_with_lower(sessions, lower, cfg.batcher, metrics.clone())?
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
            cpu: shared.cpu,
            recorder: shared.recorder,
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

    /// The one deadline rule: the client's time budget (or, when it brings none, its
    /// priority level's default, else the server's) from `from` — when the request (or a
    /// stream's frame) arrived — less a small margin so the engine answers
    /// `DeadlineExceeded` before the client gives up.
    pub fn deadline(&self, client: Option<Duration>, from: Instant, ask: Ask) -> Option<Instant> {
        let levels = &self.cfg.batcher.levels;
        let default = levels
            .resolve(ask)
            .ok()
            .and_then(|p| levels.default_deadline(p))
            .unwrap_or(self.cfg.default_deadline);
        client.or(default).map(|budget| deadline_for(budget, from))
    }

    /// The lowest priority level (bulk work: `sea-serve eval`).
    pub fn lowest_priority(&self) -> Priority {
        self.cfg.batcher.levels.lowest()
    }

    /// Images a bulk client (`sea-serve eval`) should keep in flight: two full batches per
    /// instance, within the queue places below level 1.
    pub fn inflight_capacity(&self) -> usize {
        let b = &self.cfg.batcher;
        // `eval` runs at the lowest level, which has the places level 1 does not hold.
        let places = b.max_queue_size - b.levels.reserved_of(b.max_queue_size as u64) as usize;
        (2 * b.max_batch_size * self.instances).min(places).max(1)
    }

    /// Whether at least one instance takes batches (one whose rebuild after a failed batch
    /// failed does not).
    pub fn is_serving(&self) -> bool {
        self.batcher.instances_up() > 0
    }

    /// Checks options against the limits and the model; returns (top_k, β, intent, level).
    fn resolve(&self, o: &PredictOptions) -> Result<(usize, f32, intent::Resolved, Priority)> {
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
        let priority = self.cfg.batcher.levels.resolve(o.priority)?;
        Ok((k, threshold, intent, priority))
    }

    /// Answers one image, with the memory its answer holds: the edges keep the reservation
    /// until the answer is sent (`api::edge::held`), a stream until its answer message is
    /// built. A request the recorder samples is offered to it, answered or not.
    pub async fn predict(&self, req: PredictRequest) -> Result<(Prediction, Reservation)> {
        let Some(recorder) = self.recorder.as_ref().filter(|r| r.sample()) else {
            return self.answer(req).await;
        };
        let (image, options) = (req.image.clone(), req.options.clone());
        let (received, started) = (SystemTime::now(), Instant::now());
        let result = self.answer(req).await;
        let origin = telemetry::request::current_origin();
        let (request_id, transport, client) = match origin {
            Some((id, transport, client)) => (Some(id), Some(transport), client),
            None => (None, None, None),
        };
        let levels = &self.cfg.batcher.levels;
        recorder.offer(Record {
            request_id,
            transport,
            client,
            priority: levels.resolve(options.priority).map_or(0, Priority::level),
            model_name: self.info.name.clone(),
            model_version: self.info.version.clone(),
            received,
            duration: started.elapsed(),
            image,
            options,
            result: match &result {
                Ok((p, _)) => Ok(record::trimmed(p)),
                Err(e) => Err(e.clone()),
            },
        });
        result
    }

    async fn answer(&self, req: PredictRequest) -> Result<(Prediction, Reservation)> {
        let (k, threshold, intent, priority) = self.resolve(&req.options)?;
        let span = tracing::Span::current();
        span.record("top_k", k);
        span.record("model", self.info.name.as_str());
        span.record("priority", priority.level());
        let deadline = req.deadline;
        let reservation = self
            .reserve_memory(&req, k, intent.text.is_some(), priority)
            .await
            .inspect_err(|e| self.count_rejected(priority, e))?;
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
        let (raw, query) = tokio::try_join!(
            self.infer(req.image, deadline, req.freshness, priority),
            query
        )?;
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
        let (width, height) = (ranked.raw.width, ranked.raw.height);
        let inference = &ranked.raw.inference;
        let (batch_size, queue, compute) =
            (inference.batch_size, inference.queue, inference.compute);
        let preprocess = ranked.raw.preprocess;
        let spec = self.spec.clone();
        let (options, max_heatmap) = (req.options, self.cfg.max_heatmap_pixels);
        let t1 = Instant::now();
        let answered = self
            .cpu
            .run(priority, move || {
                answer::answer(&spec, &ranked, threshold, &options, max_heatmap)
            })
            .instrument(tracing::info_span!("postprocess"))
            .await?;
        let post = t1.elapsed();
        self.metrics.postprocess_seconds.observe(post.as_secs_f64());
        let prediction = Prediction {
            model_name: self.info.name.clone(),
            model_version: self.info.version.clone(),
            width,
            height,
            predictions: answered.predictions,
            query: answered.query,
            batch_size,
            timing: Timing {
                queue: ms(queue),
                preprocess: ms(preprocess),
                inference: ms(compute),
                postprocess: ms(post),
            },
        };
        telemetry::request::record_served(
            &prediction.model_name,
            prediction.timing.queue,
            prediction.timing.inference,
            prediction.batch_size,
        );
        Ok((prediction, reservation))
    }

    /// Reserves what the request will hold (the bytes it carries, its decoded image and its
    /// heatmaps as answered) from the server's memory budget, from the image's header,
    /// before any decoding.
    async fn reserve_memory(
        &self,
        req: &PredictRequest,
        k: usize,
        text: bool,
        priority: Priority,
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
            .reserve(bytes, req.deadline, priority)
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

    /// Counts a request of level `priority` refused for a reason `sea_rejected_total`
    /// counts (`sea_priority_rejected_total`).
    fn count_rejected(&self, priority: Priority, e: &SeaError) {
        let reason = match e {
            SeaError::Overloaded { .. } => "overloaded",
            SeaError::OverBudget { .. } => "over_budget",
            SeaError::DeadlineExceeded { .. } => "deadline",
            SeaError::Stale { .. } => "stale",
            SeaError::Superseded => "superseded",
            _ => return,
        };
        self.metrics.level_rejected(priority.label(), reason).inc();
    }

    /// Runs one image of level `priority` through admission, preprocessing, the queue and
    /// the model: the network's raw outputs, before any postprocessing (`predict` and
    /// `sea-serve eval` build on it).
    pub async fn infer(
        &self,
        image: ImageInput,
        deadline: Option<Instant>,
        freshness: Freshness,
        priority: Priority,
    ) -> Result<RawOutput> {
        self.infer_at(image, deadline, freshness, priority)
            .await
            .inspect_err(|e| self.count_rejected(priority, e))
    }

    async fn infer_at(
        &self,
        image: ImageInput,
        deadline: Option<Instant>,
        freshness: Freshness,
        priority: Priority,
    ) -> Result<RawOutput> {
        if let Some(e) = freshness.check(Instant::now()) {
            // Stale or superseded on arrival: not worth a queue slot.
            let reason = Freshness::reason(&e);
            self.metrics.rejected(reason).inc();
            return Err(e);
        }
        // Admission first: under overload a request is shed before it costs a decode.
        let slot = self
            .batcher
            .reserve(priority, deadline)
            .instrument(tracing::info_span!("admission"))
            .await?;
        let spec = self.spec.clone();
        let limits = self.cfg.limits;
        let t0 = Instant::now();
        let pre = self
            .cpu
            .run(priority, move || {
                imaging::preprocess_input(&image, limits, &spec.manifest.preprocess)
            })
            .instrument(tracing::info_span!("preprocess"))
            .await??;
        let preprocess = t0.elapsed();
        self.metrics
            .preprocess_seconds
            .observe(preprocess.as_secs_f64());

        let (tx, rx) = oneshot::channel();
        let (width, height) = (pre.width, pre.height);
        let job = Job {
            slot: Some(slot),
            input: pre.tensor,
            priority,
            enqueued: Instant::now(),
            deadline,
            freshness,
            reply: tx,
            span: tracing::Span::current(),
            // Closed by the model thread when the job's batch starts.
            waiting: tracing::info_span!("queue"),
            preempted: false,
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
