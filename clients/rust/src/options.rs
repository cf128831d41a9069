//! What to ask besides the image: how many intentions, which heatmaps, an intent query, the
//! model, the deadline. Every field left unset takes the server's default.

use std::time::Duration;

use crate::pb;

/// How heatmaps come back.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum HeatmapEncoding {
    /// 8-bit grayscale PNG (the server's default).
    #[default]
    Png,
    /// 8-bit levels, not deflated: cheapest on a fast link.
    U8,
    /// float32 values: exact, four times the bytes.
    RawF32,
    /// No heatmaps.
    None,
}

/// Which intentions carry a heatmap.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum HeatmapScope {
    /// The best one only (the server's default).
    #[default]
    Top1,
    All,
}

/// How candidate (action, object) pairs are ranked.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Ranking {
    /// p(action)·p(object) over the model's valid pairs (the server's default).
    #[default]
    Joint,
    /// Each head's argmax, composed even when the model does not list the pair.
    Heads,
}

/// Options of one prediction (or of every frame of a stream). Built with chained setters:
/// `Options::new().top_k(3).action("pour")`.
#[derive(Debug, Clone, Default)]
pub struct Options {
    pub top_k: Option<u32>,
    /// β in [0, 1]: heatmap values below it are 0.
    pub threshold: Option<f32>,
    pub heatmap: HeatmapEncoding,
    pub heatmaps: HeatmapScope,
    /// "image" (default), "model", "grid", "WxH" or "max_side=N".
    pub heatmap_size: Option<String>,
    /// Only pairs with this action (label `cut_with` or phrase `cut with`).
    pub action: Option<String>,
    /// Only pairs with this object.
    pub object: Option<String>,
    /// Free text to locate ("I will hold the cup"): [`crate::Answer::query`].
    pub text: Option<String>,
    pub ranking: Ranking,
    /// The model to ask; unset: the server's default.
    pub model: Option<String>,
    /// Its version; unset: the highest ready one.
    pub version: Option<String>,
    /// Deadline of the call, retries included; unset: the client's.
    pub timeout: Option<Duration>,
    /// Priority level, 1 (highest) to the server's `--priority-levels`; unset: the server's
    /// default (a key's ceiling may lower it).
    pub priority: Option<u32>,
}

impl Options {
    pub fn new() -> Options {
        Options::default()
    }

    pub fn top_k(mut self, k: u32) -> Options {
        self.top_k = Some(k);
        self
    }

    pub fn threshold(mut self, beta: f32) -> Options {
        self.threshold = Some(beta);
        self
    }

    pub fn heatmap(mut self, encoding: HeatmapEncoding) -> Options {
        self.heatmap = encoding;
        self
    }

    pub fn heatmaps(mut self, scope: HeatmapScope) -> Options {
        self.heatmaps = scope;
        self
    }

    pub fn heatmap_size(mut self, size: impl Into<String>) -> Options {
        self.heatmap_size = Some(size.into());
        self
    }

    pub fn action(mut self, action: impl Into<String>) -> Options {
        self.action = Some(action.into());
        self
    }

    pub fn object(mut self, object: impl Into<String>) -> Options {
        self.object = Some(object.into());
        self
    }

    pub fn text(mut self, text: impl Into<String>) -> Options {
        self.text = Some(text.into());
        self
    }

    pub fn ranking(mut self, ranking: Ranking) -> Options {
        self.ranking = ranking;
        self
    }

    pub fn model(mut self, name: impl Into<String>) -> Options {
        self.model = Some(name.into());
        self
    }

    pub fn version(mut self, version: impl Into<String>) -> Options {
        self.version = Some(version.into());
        self
    }

    pub fn timeout(mut self, timeout: Duration) -> Options {
        self.timeout = Some(timeout);
        self
    }

    pub fn priority(mut self, level: u32) -> Options {
        self.priority = Some(level);
        self
    }

    /// The request these options describe, without an image.
    pub(crate) fn request(&self) -> pb::PredictRequest {
        let intent = (self.action.is_some()
            || self.object.is_some()
            || self.text.is_some()
            || self.ranking != Ranking::Joint)
            .then(|| pb::Intent {
                action: self.action.clone().unwrap_or_default(),
                object: self.object.clone().unwrap_or_default(),
                text: self.text.clone().unwrap_or_default(),
                ranking: match self.ranking {
                    Ranking::Joint => pb::Ranking::Joint,
                    Ranking::Heads => pb::Ranking::Heads,
                } as i32,
            });
        pb::PredictRequest {
            top_k: self.top_k.unwrap_or(0),
            threshold: self.threshold,
            heatmap: match self.heatmap {
                HeatmapEncoding::Png => pb::HeatmapEncoding::Png,
                HeatmapEncoding::U8 => pb::HeatmapEncoding::U8,
                HeatmapEncoding::RawF32 => pb::HeatmapEncoding::RawF32,
                HeatmapEncoding::None => pb::HeatmapEncoding::None,
            } as i32,
            heatmaps: match self.heatmaps {
                HeatmapScope::Top1 => pb::HeatmapScope::Top1,
                HeatmapScope::All => pb::HeatmapScope::All,
            } as i32,
            heatmap_size: self.heatmap_size.clone().unwrap_or_default(),
            intent,
            model_name: self.model.clone().unwrap_or_default(),
            model_version: self.version.clone().unwrap_or_default(),
            priority: self.priority.unwrap_or(0),
            ..Default::default()
        }
    }
}

/// How a stream treats frames the server cannot keep up with.
#[derive(Debug, Clone, Default)]
pub struct StreamOptions {
    /// Each frame supersedes the stream's frames still queued (answered
    /// [`crate::Code::Superseded`]): a control loop never gets answers about the past.
    pub latest_only: bool,
    /// A frame older than this (from its capture time, else its arrival) when a model thread
    /// takes it is answered [`crate::Code::Stale`] instead of computed.
    pub max_age: Option<Duration>,
    /// Every frame's prediction options (their `timeout` does not apply to a stream).
    pub options: Options,
}
