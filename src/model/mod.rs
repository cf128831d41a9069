//! A loaded SEA bundle: manifest, vision sessions, and the cached text embedding of every
//! valid (action, object) caption, so no text encoder runs on the per-image path.

pub mod manifest;
pub mod session;

use std::path::{Path, PathBuf};

use manifest::Manifest;
use session::{VisionOutput, VisionSession};

use crate::error::{Result, SeaError};

/// One valid (action, object) pair with its caption and unit-length text embedding.
#[derive(Debug, Clone)]
pub struct Pair {
    pub action: usize,
    pub object: usize,
    pub caption: String,
    pub text_embed: Vec<f32>,
}

/// The immutable part of a model, shared by every request.
#[derive(Debug)]
pub struct ModelSpec {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub pairs: Vec<Pair>,
    /// Patch embedding width D.
    pub embed_dim: usize,
    /// Patches per image N (grid height × width).
    pub patches: usize,
}

/// How many sessions to open and with which threads.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub instances: usize,
    pub intra_threads: usize,
    /// Key of the vision file in the manifest (`vision`, `vision_int8`, ...).
    pub vision_file: String,
    /// Warm-up inferences per instance (at least one, which also checks output sizes).
    pub warmup_runs: usize,
}

/// Loads and validates a bundle: returns the shared spec and `instances` vision sessions,
/// warmed up with `warmup_runs` single-image batches each.
pub fn load(dir: &Path, opts: &LoadOptions) -> Result<(ModelSpec, Vec<VisionSession>)> {
    let manifest = Manifest::load(dir)?;
    let vision_spec = manifest.files.get(&opts.vision_file).ok_or_else(|| {
        SeaError::Bundle(format!(
            "manifest.json: files has no {:?} entry",
            opts.vision_file
        ))
    })?;
    let text_spec = &manifest.files["text"];
    let logits_dim = |name: &str| vision_spec.tensor(name).and_then(|t| t.fixed(1));
    for (name, want) in [
        ("action_logits", manifest.actions.len()),
        ("object_logits", manifest.objects.len()),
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
    let declared = vision_spec.tensor("patch_embeds");
    if declared.and_then(|t| t.fixed(1)) != Some(patches as i64) {
        return Err(SeaError::Bundle(format!(
            "{}: patch_embeds does not have grid {}x{} = {patches} patches",
            vision_spec.path, manifest.grid.height, manifest.grid.width
        )));
    }
    let image_dims = vision_spec
        .tensor("image")
        .map(|t| (t.fixed(1), t.fixed(2), t.fixed(3)));
    let p = &manifest.preprocess;
    if image_dims != Some((Some(3), Some(p.height as i64), Some(p.width as i64))) {
        return Err(SeaError::Bundle(format!(
            "{}: image must be [batch, 3, {}, {}] as preprocess says",
            vision_spec.path, p.height, p.width
        )));
    }

    let pairs = embed_pairs(dir, &manifest, text_spec)?;
    let embed_dim = pairs[0].text_embed.len();
    if declared.and_then(|t| t.fixed(2)) != Some(embed_dim as i64) {
        return Err(SeaError::Bundle(format!(
            "{}: patch_embeds width differs from text_embeds width {embed_dim}",
            vision_spec.path
        )));
    }
    let shape = [3, p.height as usize, p.width as usize];
    let mut sessions = Vec::with_capacity(opts.instances);
    for _ in 0..opts.instances.max(1) {
        let mut s = VisionSession::new(session::open(dir, vision_spec, opts.intra_threads)?, shape);
        let zeros = vec![0.0; s.input_len];
        let out = s.run(&zeros, 1)?;
        check_output(&out, &manifest, patches, embed_dim, &vision_spec.path)?;
        for _ in 1..opts.warmup_runs {
            s.run(&zeros, 1)?;
        }
        sessions.push(s);
    }
    let spec = ModelSpec {
        dir: dir.to_path_buf(),
        manifest,
        pairs,
        embed_dim,
        patches,
    };
    Ok((spec, sessions))
}

fn check_output(
    out: &VisionOutput,
    m: &Manifest,
    patches: usize,
    dim: usize,
    file: &str,
) -> Result<()> {
    let ok = out.action_logits.len() == m.actions.len()
        && out.object_logits.len() == m.objects.len()
        && out.patch_embeds.len() == patches * dim;
    if ok {
        Ok(())
    } else {
        Err(SeaError::Bundle(format!(
            "{file}: warm-up outputs do not have the declared sizes"
        )))
    }
}

/// Tokenizes every pair's caption and runs the text encoder once.
fn embed_pairs(dir: &Path, m: &Manifest, text_spec: &manifest::FileSpec) -> Result<Vec<Pair>> {
    let tok_path = dir.join(&m.text.tokenizer);
    let tokenizer = tokenizers::Tokenizer::from_file(&tok_path).map_err(|e| {
        SeaError::Bundle(format!("{}: cannot load tokenizer: {e}", m.text.tokenizer))
    })?;
    let len = m.text.context_length;
    let mut pairs = Vec::with_capacity(m.pairs.len());
    let mut ids = Vec::with_capacity(m.pairs.len() * len);
    for (a, o) in &m.pairs {
        let (action, object) = (
            m.action_index(a).unwrap_or(0),
            m.object_index(o).unwrap_or(0),
        );
        let caption = m.caption(action, object);
        ids.extend(token_ids(&tokenizer, &caption, len, &m.text.tokenizer)?);
        pairs.push(Pair {
            action,
            object,
            caption,
            text_embed: Vec::new(),
        });
    }
    let mut session = session::open(dir, text_spec, 1)?;
    let (embeds, dim) = session::embed_text(&mut session, &ids, pairs.len(), len)?;
    if dim == 0 || embeds.len() != dim * pairs.len() {
        return Err(SeaError::Bundle(format!(
            "{}: text_embeds has an unexpected size",
            text_spec.path
        )));
    }
    for (pair, e) in pairs.iter_mut().zip(embeds.chunks_exact(dim)) {
        pair.text_embed = crate::postprocess::unit(e);
    }
    Ok(pairs)
}

/// Token ids of `text`, exactly `len` long: the tokenizer's own truncation and padding, then
/// zero padding / truncation keeping the final token, should the file not set them.
pub fn token_ids(
    tok: &tokenizers::Tokenizer,
    text: &str,
    len: usize,
    file: &str,
) -> Result<Vec<i64>> {
    let enc = tok
        .encode(text, true)
        .map_err(|e| SeaError::Bundle(format!("{file}: cannot tokenize {text:?}: {e}")))?;
    let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i64::from(i)).collect();
    if ids.len() > len {
        let last = ids[ids.len() - 1];
        ids.truncate(len);
        ids[len - 1] = last;
    }
    ids.resize(len, 0);
    Ok(ids)
}

impl ModelSpec {
    /// Preprocessing target size (width, height).
    pub fn input_size(&self) -> (u32, u32) {
        (
            self.manifest.preprocess.width,
            self.manifest.preprocess.height,
        )
    }
}
