//! The bundle manifest (`manifest.json`, format `sea-bundle` v1, docs/model-bundle.md) and
//! the checks that need no ONNX session.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SeaError};

/// The manifest, as written by `python -m sea.export`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub name: String,
    pub version: String,
    #[serde(default)]
    pub description: String,
    pub provenance: serde_json::Value,
    pub preprocess: Preprocess,
    pub grid: Grid,
    pub actions: Vec<Label>,
    pub objects: Vec<Label>,
    pub pairs: Vec<(String, String)>,
    pub captions: Captions,
    pub heatmap: HeatmapSpec,
    pub text: TextSpec,
    pub files: BTreeMap<String, FileSpec>,
    /// Example images shipped with the bundle (`samples/`, for the web page); absent in
    /// most bundles.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub samples: Vec<SampleSpec>,
}

/// One example image of the bundle: a file inside it and the label the page shows.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SampleSpec {
    /// Relative to the bundle (`samples/cup-drink_with.jpg`); never leaves it.
    pub file: String,
    /// What it shows, for a person (`cup (drink with)`).
    pub label: String,
    /// The (action, object) pair the image was taken for, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
}

/// At most this many samples per bundle.
pub const MAX_SAMPLES: usize = 16;
/// At most this many bytes per sample file.
pub const MAX_SAMPLE_BYTES: u64 = 1 << 20;
/// At most this many characters per sample label.
pub const MAX_SAMPLE_LABEL: usize = 120;

pub use crate::imaging::Preprocess;

/// Patch grid of `patch_embeds`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Grid {
    pub height: usize,
    pub width: usize,
}

/// A vocabulary entry: AGD20K label and its display phrase.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Label {
    pub label: String,
    pub phrase: String,
}

/// Caption templates (`{action}`, `{object}` are display phrases).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Captions {
    pub template: String,
    #[serde(default)]
    pub alternates: Vec<String>,
}

/// Heatmap defaults.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeatmapSpec {
    pub beta: f32,
    pub upsample: String,
}

/// Text encoder settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TextSpec {
    pub tokenizer: String,
    pub context_length: usize,
    /// A bundle without `files.text` ships its captions' embeddings here instead: float32
    /// little-endian, one row per pair in `pairs` order (free-text queries then refused).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub caption_embeds: Option<String>,
}

/// One ONNX file and its declared signature.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FileSpec {
    pub path: String,
    #[serde(default)]
    pub sha256: Option<String>,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

/// A named tensor with dtype and shape (symbolic dimensions are strings).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<Dim>,
}

/// A dimension: fixed size or a symbolic name such as "batch".
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum Dim {
    Fixed(i64),
    Symbolic(String),
}

impl TensorSpec {
    /// The fixed size of dimension `i`, if it is fixed.
    pub fn fixed(&self, i: usize) -> Option<i64> {
        match self.shape.get(i) {
            Some(Dim::Fixed(n)) => Some(*n),
            _ => None,
        }
    }
}

impl FileSpec {
    /// The declared tensor `name` (input or output).
    pub fn tensor(&self, name: &str) -> Option<&TensorSpec> {
        self.inputs
            .iter()
            .chain(&self.outputs)
            .find(|t| t.name == name)
    }
}

/// A relative path made of plain names only (no root, no `.` or `..`, no backslash, no
/// empty segment): it names something inside the bundle's folder, lexically. Symbolic links
/// are checked where the file is opened.
pub fn is_inner_path(p: &str) -> bool {
    !p.is_empty()
        && !p.contains('\\')
        && !p.contains('\0')
        && p.split('/')
            .all(|seg| !seg.is_empty() && seg != "." && seg != "..")
}

fn bad(problem: impl Into<String>) -> SeaError {
    SeaError::Bundle(format!("manifest.json: {}", problem.into()))
}

impl Manifest {
    /// Reads and checks `dir/manifest.json` (ONNX signatures are checked by the runtime).
    pub fn load(dir: &Path) -> Result<Manifest> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| SeaError::Bundle(format!("{}: cannot read: {e}", path.display())))?;
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| SeaError::Bundle(format!("{}: invalid manifest: {e}", path.display())))?;
        m.check()?;
        Ok(m)
    }

    /// Consistency checks on the manifest alone.
    pub fn check(&self) -> Result<()> {
        if self.format != "sea-bundle" || self.format_version != 1 {
            return Err(bad(format!(
                "format {:?} version {} is not sea-bundle version 1",
                self.format, self.format_version
            )));
        }
        if !(0.0..=1.0).contains(&self.heatmap.beta) {
            return Err(bad(format!(
                "heatmap.beta {} is outside [0, 1]",
                self.heatmap.beta
            )));
        }
        let p = &self.preprocess;
        if p.resize != "bilinear" || p.keep_aspect || p.channel_order != "RGB" || p.layout != "NCHW"
        {
            return Err(bad(
                "preprocess: only bilinear, keep_aspect=false, RGB, NCHW are supported",
            ));
        }
        if p.width == 0 || p.height == 0 || p.std.iter().any(|s| *s <= 0.0) || p.scale <= 0.0 {
            return Err(bad("preprocess: sizes, std and scale must be positive"));
        }
        if self.heatmap.upsample != "bilinear_half_pixel" {
            return Err(bad(format!(
                "heatmap.upsample {:?} is not supported",
                self.heatmap.upsample
            )));
        }
        if self.actions.is_empty() || self.objects.is_empty() || self.pairs.is_empty() {
            return Err(bad("actions, objects and pairs must not be empty"));
        }
        for (i, (a, o)) in self.pairs.iter().enumerate() {
            if self.action_index(a).is_none() || self.object_index(o).is_none() {
                return Err(bad(format!(
                    "pairs[{i}]: ({a}, {o}) is not in the action/object vocabularies"
                )));
            }
        }
        if !self.captions.template.contains("{action}")
            || !self.captions.template.contains("{object}")
        {
            return Err(bad("captions.template must contain {action} and {object}"));
        }
        if !self.files.contains_key("vision") {
            return Err(bad("files.vision is missing"));
        }
        if !self.files.contains_key("text") && self.text.caption_embeds.is_none() {
            return Err(bad(
                "files.text is missing (a bundle without a text encoder needs text.caption_embeds)",
            ));
        }
        self.check_samples()
    }

    /// `samples`: bounded, labelled, each file a relative path inside the bundle, the pair
    /// (when given) in the vocabularies. The files themselves are read by
    /// [`crate::model::samples`].
    fn check_samples(&self) -> Result<()> {
        if self.samples.len() > MAX_SAMPLES {
            return Err(bad(format!(
                "samples: {} entries, at most {MAX_SAMPLES}",
                self.samples.len()
            )));
        }
        for (i, s) in self.samples.iter().enumerate() {
            let label = s.label.trim();
            if label.is_empty() || label.chars().count() > MAX_SAMPLE_LABEL {
                return Err(bad(format!(
                    "samples[{i}].label must have 1 to {MAX_SAMPLE_LABEL} characters"
                )));
            }
            if !is_inner_path(&s.file) {
                return Err(bad(format!(
                    "samples[{i}].file {:?} is not a relative path inside the bundle",
                    s.file
                )));
            }
            if let Some(a) = &s.action
                && self.action_index(a).is_none()
            {
                return Err(bad(format!("samples[{i}].action {a:?} is not an action")));
            }
            if let Some(o) = &s.object
                && self.object_index(o).is_none()
            {
                return Err(bad(format!("samples[{i}].object {o:?} is not an object")));
            }
        }
        Ok(())
    }

    /// Index of an action label.
    pub fn action_index(&self, label: &str) -> Option<usize> {
        self.actions.iter().position(|a| a.label == label)
    }

    /// Index of an object label.
    pub fn object_index(&self, label: &str) -> Option<usize> {
        self.objects.iter().position(|o| o.label == label)
    }

    /// The caption of a pair from the main template.
    pub fn caption(&self, action: usize, object: usize) -> String {
        self.captions
            .template
            .replace("{action}", &self.actions[action].phrase)
            .replace("{object}", &self.objects[object].phrase)
    }
}
