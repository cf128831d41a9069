//! The engine: the one place that knows the order of work for a request —
//! preprocess (blocking pool) → enqueue (batcher) → await → postprocess (blocking pool).
//! Both API edges and `sea-serve predict` call [`Engine::predict`].

use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;

use crate::batcher::{Batcher, BatcherConfig, Inference, Job};
use crate::config::ModelArgs;
use crate::error::{Result, SeaError};
use crate::imaging::{self, ImageLimits};
use crate::model::{self, LoadOptions, ModelSpec};
use crate::postprocess as pp;
use crate::telemetry::Metrics;

/// How heatmaps are returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HeatmapEncoding {
    /// 8-bit grayscale PNG.
    #[default]
    Png,
    /// float32 little-endian, row-major.
    Raw,
    /// No heatmap.
    None,
}

/// Which predictions get a heatmap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HeatmapScope {
    /// Only the top prediction.
    #[default]
    Top1,
    /// Every returned prediction.
    All,
}

/// Per-request options (same for every transport).
#[derive(Debug, Clone, Default)]
pub struct PredictOptions {
    pub top_k: Option<usize>,
    pub threshold: Option<f32>,
    pub heatmap: HeatmapEncoding,
    pub heatmaps: HeatmapScope,
    /// Heatmaps at this (width, height) instead of the image's (the Open Inference Protocol
    /// returns one fixed-size tensor for a batch of images of any size).
    pub heatmap_size: Option<(u32, u32)>,
}

/// One image to answer.
#[derive(Debug, Clone)]
pub struct PredictRequest {
    pub image: Bytes,
    pub options: PredictOptions,
    pub deadline: Option<Instant>,
}

/// A heatmap in its requested encoding.
#[derive(Debug, Clone)]
pub struct Heatmap {
    pub width: u32,
    pub height: u32,
    pub threshold: f32,
    pub encoding: HeatmapEncoding,
    pub data: Vec<u8>,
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
    pub heatmap: Option<Heatmap>,
}

/// Time spent per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, Serialize, utoipa::ToSchema)]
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
    pub batch_size: usize,
    pub timing: Timing,
}

/// The network's outputs for one image, with the image's displayed (upright) size.
#[derive(Debug)]
pub struct RawOutput {
    pub inference: Inference,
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
}

/// Load and engine settings from the model flags.
pub fn settings(m: &ModelArgs) -> (LoadOptions, EngineConfig) {
    let load = LoadOptions {
        instances: m.instances.max(1),
        intra_threads: m.resolved_intra_threads(),
        vision_file: m.vision_file.clone(),
        warmup_runs: m.warmup_runs.max(1),
    };
    let cfg = EngineConfig {
        limits: ImageLimits {
            max_pixels: m.max_pixels,
            max_dimension: m.max_dimension,
        },
        batcher: BatcherConfig {
            max_batch_size: m.max_batch_size.max(1),
            max_queue_delay: Duration::from_micros(m.max_queue_delay_us),
            max_queue_size: m.max_queue_size.max(1),
        },
        default_top_k: m.default_top_k,
        max_top_k: m.max_top_k,
    };
    (load, cfg)
}

/// A loaded model with its batcher.
pub struct Engine {
    pub spec: Arc<ModelSpec>,
    batcher: Batcher,
    instances: usize,
    metrics: Arc<Metrics>,
    cfg: EngineConfig,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Engine {
    /// Loads, validates and warms the bundle, then starts the batcher (blocking: call it
    /// from a blocking context).
    pub fn load(
        dir: &std::path::Path,
        opts: &LoadOptions,
        cfg: EngineConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Engine> {
        let (spec, sessions) = model::load(dir, opts)?;
        let m = &spec.manifest;
        metrics.model_info.reset(); // one series: the model being served (hot reload swaps it)
        metrics
            .model_info
            .with_label_values(&[m.name.as_str(), m.version.as_str()])
            .set(1);
        let instances = sessions.len();
        let batcher = Batcher::start(sessions, cfg.batcher, metrics.clone());
        Ok(Engine {
            spec: Arc::new(spec),
            batcher,
            instances,
            metrics,
            cfg,
        })
    }

    /// Loads the bundle at `dir` with the model flags `m` on the blocking pool (the ONNX
    /// Runtime library first, so its errors come first).
    pub async fn from_args(
        m: &ModelArgs,
        dir: &std::path::Path,
        metrics: Arc<Metrics>,
    ) -> Result<Engine> {
        crate::ort_env::environment(m.ort_lib.as_deref())?;
        let (load, cfg) = settings(m);
        let dir = dir.to_path_buf();
        tokio::task::spawn_blocking(move || Engine::load(&dir, &load, cfg, metrics))
            .await
            .map_err(SeaError::internal)?
    }

    /// The image limits requests are decoded under.
    pub fn limits(&self) -> ImageLimits {
        self.cfg.limits
    }

    /// Images a bulk client (`sea-serve eval`) should keep in flight: two full batches per
    /// instance, within the queue.
    pub fn inflight_capacity(&self) -> usize {
        (2 * self.cfg.batcher.max_batch_size * self.instances).min(self.cfg.batcher.max_queue_size)
    }

    /// Images waiting in the queue.
    pub fn queue_depth(&self) -> usize {
        self.batcher.depth()
    }

    /// Checks options against the limits and the model; returns (top_k, β).
    fn resolve(&self, o: &PredictOptions) -> Result<(usize, f32)> {
        let k = o.top_k.unwrap_or(self.cfg.default_top_k);
        if k == 0 || k > self.cfg.max_top_k {
            return Err(SeaError::BadOptions(format!(
                "top_k must be in 1..={}, got {k}",
                self.cfg.max_top_k
            )));
        }
        let beta = o.threshold.unwrap_or(self.spec.manifest.heatmap.beta);
        if !(0.0..=1.0).contains(&beta) {
            return Err(SeaError::BadOptions(format!(
                "threshold must be in [0, 1], got {beta}"
            )));
        }
        Ok((k.min(self.spec.pairs.len()), beta))
    }

    /// Answers one image.
    pub async fn predict(&self, req: PredictRequest) -> Result<Prediction> {
        let (k, beta) = self.resolve(&req.options)?;
        let raw = self.infer(req.image, req.deadline).await?;
        let spec = self.spec.clone();
        let options = req.options;
        let t1 = Instant::now();
        let preprocess = raw.preprocess;
        let mut prediction = tokio::task::spawn_blocking(move || {
            answer(
                &spec,
                &raw.inference,
                raw.width,
                raw.height,
                k,
                beta,
                &options,
            )
        })
        .await
        .map_err(SeaError::internal)?;
        let post = t1.elapsed();
        self.metrics.postprocess_seconds.observe(post.as_secs_f64());
        prediction.timing.preprocess = ms(preprocess);
        prediction.timing.postprocess = ms(post);
        Ok(prediction)
    }

    /// Runs one image through preprocessing, the queue and the model: the network's raw
    /// outputs, before any postprocessing (`predict` and `sea-serve eval` build on it).
    pub async fn infer(&self, image: Bytes, deadline: Option<Instant>) -> Result<RawOutput> {
        // Admission first: under overload a request is shed before it costs a decode.
        let slot = self.batcher.reserve()?;
        let spec = self.spec.clone();
        let limits = self.cfg.limits;
        let t0 = Instant::now();
        let (pre, _) = tokio::task::spawn_blocking(move || {
            imaging::preprocess(&image, limits, &spec.manifest.preprocess)
        })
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
            reply: tx,
            span: tracing::Span::current(),
        };
        let enqueued = job.enqueued;
        self.batcher.submit(job)?;
        let inference = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx).await.map_err(|_| {
                self.metrics.rejected.with_label_values(&["deadline"]).inc();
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

/// Postprocessing of one image's outputs into the answer.
pub fn answer(
    spec: &ModelSpec,
    inf: &Inference,
    width: u32,
    height: u32,
    k: usize,
    beta: f32,
    options: &PredictOptions,
) -> Prediction {
    let m = &spec.manifest;
    let out = &inf.output;
    let pa = pp::softmax(&out.action_logits);
    let po = pp::softmax(&out.object_logits);
    let scores = pp::pair_scores(&pa, &po, &spec.pairs);
    let predictions = pp::top_k(&scores, k)
        .into_iter()
        .enumerate()
        .map(|(rank, i)| {
            let pair = &spec.pairs[i];
            let wants_map = options.heatmap != HeatmapEncoding::None
                && (rank == 0 || options.heatmaps == HeatmapScope::All);
            let (w, h) = options.heatmap_size.unwrap_or((width, height));
            let heatmap = wants_map.then(|| {
                heatmap(
                    spec,
                    &out.patch_embeds,
                    &pair.text_embed,
                    w,
                    h,
                    beta,
                    options.heatmap,
                )
            });
            PairPrediction {
                rank: rank + 1,
                action: m.actions[pair.action].label.clone(),
                object: m.objects[pair.object].label.clone(),
                caption: pair.caption.clone(),
                score: scores[i],
                action_score: pa[pair.action],
                object_score: po[pair.object],
                heatmap,
            }
        })
        .collect();
    Prediction {
        model_name: m.name.clone(),
        model_version: m.version.clone(),
        width,
        height,
        predictions,
        batch_size: inf.batch_size,
        timing: Timing {
            queue: ms(inf.queue),
            inference: ms(inf.compute),
            ..Timing::default()
        },
    }
}

/// The served heatmap of one pair at the displayed image size.
pub fn heatmap_values(
    spec: &ModelSpec,
    patches: &[f32],
    text: &[f32],
    width: u32,
    height: u32,
    beta: f32,
) -> Vec<f32> {
    let g = spec.manifest.grid;
    let grid = pp::cosine_map(patches, spec.embed_dim, text);
    let mut map = pp::upsample(&grid, g.width, g.height, width as usize, height as usize);
    pp::normalise_threshold(&mut map, beta);
    map
}

fn heatmap(
    spec: &ModelSpec,
    patches: &[f32],
    text: &[f32],
    width: u32,
    height: u32,
    beta: f32,
    enc: HeatmapEncoding,
) -> Heatmap {
    let map = heatmap_values(spec, patches, text, width, height, beta);
    let s = pp::stats(&map, width as usize);
    let data = match enc {
        HeatmapEncoding::Png => pp::png_gray(&map, width, height),
        HeatmapEncoding::Raw => pp::raw_f32(&map),
        HeatmapEncoding::None => Vec::new(),
    };
    Heatmap {
        width,
        height,
        threshold: beta,
        encoding: enc,
        data,
        peak: s.peak,
        bbox: s.bbox,
        coverage: s.coverage,
    }
}
