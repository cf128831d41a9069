//! A loaded SEA bundle: manifest, vision sessions, and the cached text embedding of every
//! valid (action, object) caption, so no text encoder runs on the per-image path.
//!
//! `model` owns the bundle contract: what the files must declare (`manifest`), the
//! network's tensors and how a batch splits into per-image outputs (`outputs`), sessions
//! (`session`, the [`Runner`] the batcher drives), captions' embeddings (`text`) and the
//! ONNX Runtime library and execution provider (`runtime`).

pub mod manifest;
pub mod outputs;
pub mod runtime;
pub mod samples;
pub mod session;
pub mod text;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use manifest::Manifest;
use outputs::OutputSizes;
use runtime::{Device, Runtime};
use session::VisionSession;
use text::{TextEncoder, Tokenizer};

use crate::error::{Result, SeaError};
use crate::postprocess as pp;

/// Runs batches of preprocessed images; the batcher's only view of a model.
pub trait Runner: Send + 'static {
    /// What one image gets back.
    type Output: Send + 'static;
    /// Floats per image in the packed input.
    fn input_len(&self) -> usize;
    /// Runs `batch` images packed in `input`; one output per image, in order.
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Self::Output>>;
    /// After a failed batch: replaces the instance with a fresh one from the same files
    /// (the batcher retries, and takes the instance out of service if it cannot).
    fn rebuild(&mut self) -> Result<()> {
        Ok(())
    }
    /// A handle that stops this runner's run in progress from another thread (the
    /// batcher's preemption); `None`: its runs cannot be stopped. It stays valid across
    /// [`Runner::rebuild`].
    fn interrupt(&self) -> Option<Arc<dyn Interrupt>> {
        None
    }
}

/// Stops a [`Runner`]'s run in progress: the run returns an error soon after (ONNX
/// Runtime checks between operators).
pub trait Interrupt: Send + Sync {
    /// Asks the run in progress, or the next one, to stop.
    fn stop(&self);
    /// Lets the next run go to its end.
    fn reset(&self);
}

/// One valid (action, object) pair with its caption and unit-length text embedding.
#[derive(Debug, Clone)]
pub struct Pair {
    pub action: usize,
    pub object: usize,
    pub caption: String,
    pub text_embed: Vec<f32>,
}

/// The immutable part of a model, shared by every request.
pub struct ModelSpec {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub pairs: Vec<Pair>,
    /// Patch embedding width D.
    pub embed_dim: usize,
    /// Patches per image N (grid height × width).
    pub patches: usize,
    /// The manifest's vision file key in use (`vision`, `vision_int8`, ...).
    pub vision_file: String,
    /// Where the sessions run.
    pub device: Device,
    /// Why `--device auto` chose the CPU, when it did.
    pub device_fallback: Option<String>,
    /// The bundle's tokenizer (intent queries are tokenized on arrival).
    pub tokenizer: Tokenizer,
    /// Whether the bundle ships `text.onnx` (free-text queries need it).
    pub has_text_encoder: bool,
    /// The bundle's example images (`manifest.samples`), read at load.
    pub samples: Arc<[samples::Sample]>,
}

/// The name of the thread that opens (and reopens, after a failed batch) a vision session,
/// and so of ONNX Runtime's threads for it (Linux threads inherit their starter's name as
/// they do its nice value): what `top -H` shows computing.
pub const ORT_THREADS: &str = "sea-ort";

/// [`ORT_THREADS`] for the lower-levels session.
pub const LOWER_ORT_THREADS: &str = "sea-lower-ort";

/// How many sessions to open and with which threads.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub instances: usize,
    pub intra_threads: usize,
    /// Key of the vision file in the manifest (`vision`, `vision_int8`, ...).
    pub vision_file: String,
    /// Warm-up inferences per instance (at least one, which also checks output sizes).
    pub warmup_runs: usize,
    /// Open one more session, for the levels below 1 (the batcher's lower-levels
    /// instance), on a thread whose nice value is raised by this much: ONNX Runtime's
    /// threads inherit it, so that session computes at that OS priority.
    pub lower_instance: Option<u8>,
}

/// A validated bundle, ready to serve.
pub struct Loaded {
    pub spec: ModelSpec,
    /// `instances` warmed-up vision sessions.
    pub sessions: Vec<VisionSession>,
    /// The lower-levels session ([`LoadOptions::lower_instance`]), warmed up too.
    pub lower: Option<VisionSession>,
    /// The text encoder for intent queries (`None`: the bundle ships caption embeddings
    /// instead of `text.onnx`).
    pub text: Option<TextEncoder>,
}

/// Runs `f` on a new thread named `name` (it inherits the caller's nice value), and waits.
fn on_thread<T: Send>(name: &str, f: impl FnOnce() -> Result<T> + Send) -> Result<T> {
    std::thread::scope(|scope| {
        std::thread::Builder::new()
            .name(name.into())
            .spawn_scoped(scope, f)
            .map_err(|e| SeaError::Internal(format!("cannot start a thread: {e}")))?
            .join()
            .map_err(|_| SeaError::Internal(format!("the {name} thread panicked")))?
    })
}

/// Loads and validates a bundle: the shared spec, `instances` vision sessions warmed up
/// with `warmup_runs` single-image batches each, and the text encoder.
pub fn load(runtime: &Runtime, dir: &Path, opts: &LoadOptions) -> Result<Loaded> {
    let manifest = Manifest::load(dir)?;
    let vision_spec = manifest.files.get(&opts.vision_file).ok_or_else(|| {
        SeaError::Bundle(format!(
            "manifest.json: files has no {:?} entry",
            opts.vision_file
        ))
    })?;
    let logits_dim = |name: &str| vision_spec.tensor(name).and_then(|t| t.fixed(1));
    for (name, want) in [
        (outputs::ACTION_LOGITS, manifest.actions.len()),
        (outputs::OBJECT_LOGITS, manifest.objects.len()),
    ] {
        if logits_dim(name) != Some(want as i64) {
            return Err(SeaError::Bundle(format!(
                "{}: {name} width {:?} does not match the vocabulary size {want}",
                vision_spec.path,
                logits_dim(name)
            )));
        }
    }
    let patches = manifest.grid.height * manifest.grid.width;
    let declared = vision_spec.tensor(outputs::PATCH_EMBEDS);
    if declared.and_then(|t| t.fixed(1)) != Some(patches as i64) {
        return Err(SeaError::Bundle(format!(
            "{}: patch_embeds does not have grid {}x{} = {patches} patches",
            vision_spec.path, manifest.grid.height, manifest.grid.width
        )));
    }
    let image_dims = vision_spec
        .tensor(outputs::IMAGE)
        .map(|t| (t.fixed(1), t.fixed(2), t.fixed(3)));
    let p = &manifest.preprocess;
    if image_dims != Some((Some(3), Some(p.height as i64), Some(p.width as i64))) {
        return Err(SeaError::Bundle(format!(
            "{}: image must be [batch, 3, {}, {}] as preprocess says",
            vision_spec.path, p.height, p.width
        )));
    }

    let samples = samples::load(dir, &manifest)?;
    let tokenizer = Tokenizer::open(dir, &manifest)?;
    let mut text = TextEncoder::open(runtime, dir, &manifest)?;
    let pairs = match &mut text {
        Some(encoder) => embed_pairs(encoder, &tokenizer, &manifest)?,
        None => read_pairs(dir, &manifest, declared.and_then(|t| t.fixed(2)))?,
    };
    let embed_dim = pairs[0].text_embed.len();
    if declared.and_then(|t| t.fixed(2)) != Some(embed_dim as i64) {
        return Err(SeaError::Bundle(format!(
            "{}: patch_embeds width differs from text_embeds width {embed_dim}",
            vision_spec.path
        )));
    }
    let shape = [3, p.height as usize, p.width as usize];
    let sizes = OutputSizes {
        actions: manifest.actions.len(),
        objects: manifest.objects.len(),
        patches,
        dim: embed_dim,
    };
    // Each session is opened (and reopened by a rebuild) on a thread named for it, so
    // ONNX Runtime's threads carry the name (and the opener's nice value); `lower`: the
    // lower-levels session.
    let open_one = |lower: bool| {
        let reopen = {
            let (runtime, dir, spec) = (runtime.clone(), dir.to_path_buf(), vision_spec.clone());
            let threads = opts.intra_threads;
            let name = if lower {
                LOWER_ORT_THREADS
            } else {
                ORT_THREADS
            };
            move || on_thread(name, || session::open(&runtime, &dir, &spec, threads))
        };
        let mut s = VisionSession::new(reopen, shape)?;
        let zeros = vec![0.0; s.input_len()];
        s.run_batch(&zeros, 1)?
            .check(sizes)
            .map_err(|e| SeaError::Bundle(format!("{}: warm-up outputs: {e}", vision_spec.path)))?;
        for _ in 1..opts.warmup_runs {
            s.run_batch(&zeros, 1)?;
        }
        Ok::<_, SeaError>(s)
    };
    let sessions = (0..opts.instances.max(1))
        .map(|_| open_one(false))
        .collect::<Result<Vec<_>>>()?;
    let lower = match opts.lower_instance {
        None => None,
        // From a thread lowered first: the session's threads start from it.
        Some(nice) => Some(on_thread(LOWER_ORT_THREADS, || {
            crate::thread_priority::lower_this_thread(nice.into());
            open_one(true)
        })?),
    };
    let spec = ModelSpec {
        dir: dir.to_path_buf(),
        manifest,
        pairs,
        embed_dim,
        patches,
        vision_file: opts.vision_file.clone(),
        device: runtime.device(),
        device_fallback: runtime.fallback().map(str::to_string),
        tokenizer,
        has_text_encoder: text.is_some(),
        samples: samples.into(),
    };
    Ok(Loaded {
        spec,
        sessions,
        lower,
        text,
    })
}

/// (action, object) indices and caption of every valid pair, in manifest order.
fn pair_captions(m: &Manifest) -> Vec<((usize, usize), String)> {
    m.pairs
        .iter()
        .map(|(a, o)| {
            let ids = (
                m.action_index(a).unwrap_or(0),
                m.object_index(o).unwrap_or(0),
            );
            (ids, m.caption(ids.0, ids.1))
        })
        .collect()
}

/// Every valid pair with its caption, embedded by the bundle's text encoder in one run.
fn embed_pairs(
    encoder: &mut TextEncoder,
    tokenizer: &Tokenizer,
    m: &Manifest,
) -> Result<Vec<Pair>> {
    let (ids, captions): (Vec<_>, Vec<_>) = pair_captions(m).into_iter().unzip();
    let embeds = encoder.embed(tokenizer, &captions)?;
    Ok(zip_pairs(ids, captions, embeds))
}

/// A bundle without `text.onnx`: the caption embeddings it ships (`text.caption_embeds`,
/// float32 little-endian, one row of `dim` per pair in manifest order).
fn read_pairs(dir: &Path, m: &Manifest, dim: Option<i64>) -> Result<Vec<Pair>> {
    let Some(file) = &m.text.caption_embeds else {
        return Err(SeaError::Bundle(
            "manifest.json: neither files.text nor text.caption_embeds is given".into(),
        ));
    };
    let bytes = std::fs::read(dir.join(file))
        .map_err(|e| SeaError::Bundle(format!("{file}: cannot read: {e}")))?;
    let dim = dim.unwrap_or(0).max(0) as usize;
    let want = m.pairs.len() * dim * 4;
    if dim == 0 || bytes.len() != want {
        return Err(SeaError::Bundle(format!(
            "{file}: {} bytes; {} pairs of {dim} float32 need {want}",
            bytes.len(),
            m.pairs.len()
        )));
    }
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let embeds = values.chunks_exact(dim).map(pp::unit).collect();
    let (ids, captions): (Vec<_>, Vec<_>) = pair_captions(m).into_iter().unzip();
    Ok(zip_pairs(ids, captions, embeds))
}

fn zip_pairs(ids: Vec<(usize, usize)>, captions: Vec<String>, embeds: Vec<Vec<f32>>) -> Vec<Pair> {
    ids.into_iter()
        .zip(captions)
        .zip(embeds)
        .map(|(((action, object), caption), text_embed)| Pair {
            action,
            object,
            caption,
            text_embed,
        })
        .collect()
}

/// Class and pair probabilities of one image.
#[derive(Debug, Clone)]
pub struct Scores {
    pub action: Vec<f64>,
    pub object: Vec<f64>,
    /// One per entry of [`ModelSpec::pairs`].
    pub pairs: Vec<f64>,
}

impl ModelSpec {
    /// The served heatmap of a unit text embedding at `width × height`: cosine with every
    /// patch, bilinear upsampling, min-max and β, with its stats; the pixels as values or
    /// as a PNG.
    pub fn render_heatmap(
        &self,
        patch_embeds: &[f32],
        text: &[f32],
        (width, height): (u32, u32),
        threshold: f32,
        pixels: pp::PixelsAs,
    ) -> (pp::MapPixels, pp::MapStats) {
        let g = self.manifest.grid;
        let grid = pp::cosine_map(patch_embeds, self.embed_dim, text);
        let (w, h) = (width as usize, height as usize);
        pp::render(&grid, g.width, g.height, w, h, threshold, pixels)
    }

    /// The heatmap's values alone, without stats (`sea-serve eval`'s pictures, the benchmark
    /// and tests; the served path calls [`ModelSpec::render_heatmap`]).
    pub fn heatmap(
        &self,
        patch_embeds: &[f32],
        text: &[f32],
        width: u32,
        height: u32,
        threshold: f32,
    ) -> Vec<f32> {
        let raw = pp::PixelsAs::Raw;
        match self.render_heatmap(patch_embeds, text, (width, height), threshold, raw) {
            (pp::MapPixels::Raw(v), _) => v,
            (pp::MapPixels::Png(_) | pp::MapPixels::U8(_), _) => {
                unreachable!("values were asked for")
            }
        }
    }

    /// Softmax of both heads and the score of every valid pair.
    pub fn scores(&self, action_logits: &[f32], object_logits: &[f32]) -> Scores {
        let action = pp::softmax(action_logits);
        let object = pp::softmax(object_logits);
        let pairs = pp::pair_scores(
            &action,
            &object,
            self.pairs.iter().map(|p| (p.action, p.object)),
        );
        Scores {
            action,
            object,
            pairs,
        }
    }

    /// The index in [`ModelSpec::pairs`] of (action, object), if the bundle lists it.
    pub fn pair_index(&self, action: usize, object: usize) -> Option<usize> {
        self.pairs
            .iter()
            .position(|p| p.action == action && p.object == object)
    }

    /// Preprocessing target size (width, height).
    pub fn input_size(&self) -> (u32, u32) {
        (
            self.manifest.preprocess.width,
            self.manifest.preprocess.height,
        )
    }
}
