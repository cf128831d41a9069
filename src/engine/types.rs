//! The engine's values, shared by its parts and by every transport: request options and
//! requests, answers (predictions, heatmaps, query answers, timings) and model identity.
//! Below everything but `batcher`, `intent` and `priority` (whose `Freshness`, `Inference`,
//! `Intent` and `Ask` it holds): nothing it imports imports it.

use std::time::{Duration, Instant};

use super::batcher::{Freshness, Inference};
use super::intent::Intent;
use super::priority::Ask;
use crate::error::{Result, SeaError};
use crate::imaging::ImageInput;
use crate::model::ModelSpec;
use crate::model::outputs::ImageOutput;

/// Which form heatmaps come back in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeatmapFormat {
    /// An 8-bit grayscale PNG (encoded with the rest of postprocessing, off the async workers).
    #[default]
    Png,
    /// The raw float values, row-major (the wire's `raw` / `RAW_F32`).
    Raw,
    /// The 8-bit levels, row-major: the PNG's pixels, not deflated (the wire's `u8` / `U8`,
    /// ROS 2's `mono8`).
    U8,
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

impl std::fmt::Display for HeatmapSize {
    /// The text `FromStr` reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HeatmapSize::Image => f.write_str("image"),
            HeatmapSize::Model => f.write_str("model"),
            HeatmapSize::Grid => f.write_str("grid"),
            HeatmapSize::Exact(w, h) => write!(f, "{w}x{h}"),
            HeatmapSize::MaxSide(n) => write!(f, "max_side={n}"),
        }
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
    /// The priority level it asks, and its caller's ceiling.
    pub priority: Ask,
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
    /// The values quantised to 8 bits (value · 255, rounded half up), row-major.
    U8(Vec<u8>),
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
}

/// The network's outputs for one image, with the image's displayed (upright) size.
#[derive(Debug)]
pub struct RawOutput {
    pub inference: Inference<ImageOutput>,
    pub width: u32,
    pub height: u32,
    pub preprocess: Duration,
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
        for text in ["image", "model", "grid", "64x48", "max_side=320"] {
            assert_eq!(text.parse::<HeatmapSize>().unwrap().to_string(), text);
        }
    }
}
