//! The native HTTP API's wire types. The request types are the parsers (serde, unknown keys
//! and wrong types refused naming the key) and, through utoipa, the OpenAPI schema; the
//! response types are what `POST /v1/affordance` returns.

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use crate::api::edge::f32_le_bytes;
use crate::api::edge::http::at;
use crate::engine::{
    Ask, Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, Intent, PairPrediction, PredictOptions,
    Prediction, QueryAnswer, Timing,
};
use crate::error::SeaError;
use crate::imaging::RawImage;

/// How heatmaps are returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HeatmapEncoding {
    /// 8-bit grayscale PNG.
    #[default]
    Png,
    /// float32 little-endian, row-major (`raw_f32` is accepted as a synonym).
    #[serde(alias = "raw_f32")]
    Raw,
    /// uint8, row-major: the PNG's pixels, not deflated.
    U8,
    /// No heatmap.
    None,
}

/// Which predictions get a heatmap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum HeatmapsParam {
    /// Only the top prediction.
    #[default]
    Top1,
    /// Every returned prediction.
    All,
}

/// The options of `POST /v1/affordance`, in any body form and the query string. Numbers
/// may be given as strings (as query strings and multipart fields carry them). Unknown keys
/// are refused by [`parse_options`] (not by `deny_unknown_fields`, whose schema would
/// forbid the `image` member beside the options).
#[derive(Debug, Default, Deserialize, ToSchema)]
pub struct AffordanceOptions {
    /// Predictions returned (default 5, at most --max-top-k).
    #[serde(default, deserialize_with = "loose")]
    #[schema(value_type = Option<u32>)]
    pub top_k: Option<usize>,
    /// β override in [0, 1].
    #[serde(default, deserialize_with = "loose")]
    pub threshold: Option<f32>,
    /// png (default), raw (float32 LE, base64), u8 (the PNG's pixels, base64) or none.
    #[serde(default)]
    pub heatmap: Option<HeatmapEncoding>,
    /// top1 (default) or all.
    #[serde(default)]
    pub heatmaps: Option<HeatmapsParam>,
    /// Give up after this many milliseconds (504).
    #[serde(default, deserialize_with = "loose")]
    pub deadline_ms: Option<u64>,
    /// Priority level, 1 (highest) to --priority-levels (default --default-priority); a
    /// key's ceiling lowers it.
    #[serde(default, deserialize_with = "loose")]
    #[schema(value_type = Option<u32>)]
    pub priority: Option<u64>,
    /// Heatmap size: `image` (default), `model`, `grid`, `WxH` or `max_side=N`.
    #[serde(default)]
    pub heatmap_size: Option<String>,
    /// Raw frames (`application/octet-stream` body): `rgb8`, `bgr8`, `rgba8`, `bgra8` or
    /// `mono8`; with `width` and `height`.
    #[serde(default)]
    pub pixel_format: Option<String>,
    /// Raw frame width in pixels.
    #[serde(default, deserialize_with = "loose")]
    pub width: Option<u32>,
    /// Raw frame height in pixels.
    #[serde(default, deserialize_with = "loose")]
    pub height: Option<u32>,
    /// Raw frame bytes per row (default: packed, width × bytes per pixel).
    #[serde(default, deserialize_with = "loose")]
    pub row_stride: Option<u32>,
    /// Only pairs with this action (label `cut_with` or phrase `cut with`).
    #[serde(default)]
    pub action: Option<String>,
    /// Only pairs with this object.
    #[serde(default)]
    pub object: Option<String>,
    /// Free text to locate: `query.heatmap` and the nearest known captions.
    #[serde(default)]
    pub text: Option<String>,
    /// `joint` (default: valid pairs by p(action)·p(object)) or `heads` (each head's
    /// argmax, composed even into pairs the model does not list).
    #[serde(default)]
    pub ranking: Option<String>,
}

/// The JSON body form of `POST /v1/affordance` (read by [`parse_json_body`]).
#[derive(Debug, ToSchema)]
pub struct AffordanceJson {
    /// The encoded image, base64 (a `data:...;base64,` prefix is accepted).
    pub image: String,
    #[schema(inline)]
    pub options: AffordanceOptions,
}

/// The multipart form of `POST /v1/affordance`: an `image` file part, options as fields
/// (each field parsed by [`parse_pairs`]).
#[derive(Debug, ToSchema)]
pub struct AffordanceForm {
    #[schema(format = Binary, value_type = String)]
    pub image: bytes::Bytes,
    #[schema(inline)]
    pub options: AffordanceOptions,
}

/// A number given as a number or as a string holding one; `null` is absent.
fn loose<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de> + std::str::FromStr,
{
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Loose<T> {
        Value(T),
        Text(String),
    }
    match Option::<Loose<T>>::deserialize(d)? {
        None => Ok(None),
        Some(Loose::Value(v)) => Ok(Some(v)),
        Some(Loose::Text(s)) => s
            .trim()
            .parse()
            .map(Some)
            .map_err(|_| D::Error::custom(format!("{s:?} is not a valid number here"))),
    }
}

/// Options from JSON members: unknown keys and wrong types are `invalid_options` (422)
/// naming the key.
pub fn parse_options(
    members: serde_json::Map<String, serde_json::Value>,
) -> Result<AffordanceOptions, SeaError> {
    let mut unknown = Vec::new();
    let value = serde_json::Value::Object(members);
    let mut note = |path: serde_ignored::Path| unknown.push(path.to_string());
    let de = serde_ignored::Deserializer::new(value, &mut note);
    let options: AffordanceOptions = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        SeaError::BadOptions(at(&path, e.inner()))
    })?;
    match unknown.first() {
        Some(key) => Err(SeaError::BadOptions(format!(
            "unknown option {key:?} (known: top_k, threshold, heatmap, heatmaps, heatmap_size, deadline_ms, priority, action, object, text, ranking, and for raw frames pixel_format, width, height, row_stride)"
        ))),
        None => Ok(options),
    }
}

/// Options from key/value text pairs (query string, multipart fields).
pub fn parse_pairs<'a>(
    pairs: impl IntoIterator<Item = (&'a str, &'a str)>,
) -> Result<AffordanceOptions, SeaError> {
    parse_options(
        pairs
            .into_iter()
            .map(|(k, v)| {
                (
                    k.to_string(),
                    serde_json::Value::String(v.trim().to_string()),
                )
            })
            .collect(),
    )
}

/// The JSON body form: an object with an `image` string (malformed: `bad_request`) and
/// options beside it.
pub fn parse_json_body(bytes: &[u8]) -> Result<AffordanceJson, SeaError> {
    let value: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| SeaError::BadRequest(format!("invalid JSON body: {e}")))?;
    let serde_json::Value::Object(mut members) = value else {
        return Err(SeaError::BadRequest(
            "JSON body must be an object with an \"image\" member".into(),
        ));
    };
    let image = match members.remove("image") {
        Some(serde_json::Value::String(s)) => s,
        Some(_) => {
            return Err(SeaError::BadRequest(
                "\"image\" must be a base64 string".into(),
            ));
        }
        None => {
            return Err(SeaError::BadRequest(
                "JSON body has no \"image\" member".into(),
            ));
        }
    };
    Ok(AffordanceJson {
        image,
        options: parse_options(members)?,
    })
}

impl AffordanceOptions {
    /// `later` wins where it sets an option (body over query string).
    pub fn merge(self, later: AffordanceOptions) -> AffordanceOptions {
        AffordanceOptions {
            top_k: later.top_k.or(self.top_k),
            threshold: later.threshold.or(self.threshold),
            heatmap: later.heatmap.or(self.heatmap),
            heatmaps: later.heatmaps.or(self.heatmaps),
            deadline_ms: later.deadline_ms.or(self.deadline_ms),
            priority: later.priority.or(self.priority),
            heatmap_size: later.heatmap_size.or(self.heatmap_size),
            pixel_format: later.pixel_format.or(self.pixel_format),
            width: later.width.or(self.width),
            height: later.height.or(self.height),
            row_stride: later.row_stride.or(self.row_stride),
            action: later.action.or(self.action),
            object: later.object.or(self.object),
            text: later.text.or(self.text),
            ranking: later.ranking.or(self.ranking),
        }
    }

    /// Whether the options describe a raw frame (any of its keys is set).
    pub fn describes_raw_frame(&self) -> bool {
        self.pixel_format.is_some()
            || self.width.is_some()
            || self.height.is_some()
            || self.row_stride.is_some()
    }

    /// The raw frame these options describe over `data` (sizes are checked by imaging).
    pub fn raw_frame(&self, data: bytes::Bytes) -> Result<RawImage, SeaError> {
        let missing = |k: &str| {
            SeaError::BadOptions(format!(
                "{k}: a raw frame needs pixel_format, width and height"
            ))
        };
        Ok(RawImage {
            format: self
                .pixel_format
                .as_deref()
                .ok_or_else(|| missing("pixel_format"))?
                .parse()?,
            width: self.width.ok_or_else(|| missing("width"))?,
            height: self.height.ok_or_else(|| missing("height"))?,
            row_stride: self.row_stride.unwrap_or(0),
            data,
        })
    }

    /// The engine's view (ranges are checked there).
    pub fn to_engine(&self) -> Result<PredictOptions, SeaError> {
        if let Some(t) = self.threshold
            && !t.is_finite()
        {
            return Err(SeaError::BadOptions(format!(
                "threshold: {t} is not a number in [0, 1]"
            )));
        }
        Ok(PredictOptions {
            top_k: self.top_k,
            threshold: self.threshold,
            heatmap: match self.heatmap.unwrap_or_default() {
                HeatmapEncoding::Png => HeatmapFormat::Png,
                HeatmapEncoding::Raw => HeatmapFormat::Raw,
                HeatmapEncoding::U8 => HeatmapFormat::U8,
                HeatmapEncoding::None => HeatmapFormat::None,
            },
            heatmaps: match self.heatmaps.unwrap_or_default() {
                HeatmapsParam::Top1 => HeatmapScope::Top1,
                HeatmapsParam::All => HeatmapScope::All,
            },
            heatmap_size: self.heatmap_size.as_deref().unwrap_or("image").parse()?,
            intent: Intent {
                action: self.action.clone(),
                object: self.object.clone(),
                text: self.text.clone(),
                ranking: self.ranking.as_deref().unwrap_or("joint").parse()?,
            },
            priority: Ask::level(self.priority)?,
        })
    }
}

/// JSON body of a successful `POST /v1/affordance`.
#[derive(Debug, Serialize, ToSchema)]
pub struct AffordanceResponse {
    pub model: ModelRef,
    pub image: Size,
    pub predictions: Vec<PredictionJson>,
    /// The answer to `text` (absent without it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub query: Option<QueryJson>,
    pub batch_size: usize,
    pub timing_ms: TimingMs,
}

/// Model name and version.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelRef {
    pub name: String,
    pub version: String,
}

/// Image size after EXIF orientation.
#[derive(Debug, Serialize, ToSchema)]
pub struct Size {
    pub width: u32,
    pub height: u32,
}

/// Time spent per stage, milliseconds.
#[derive(Debug, Serialize, ToSchema)]
pub struct TimingMs {
    pub queue: f64,
    pub preprocess: f64,
    pub inference: f64,
    pub postprocess: f64,
}

/// One ranked intention.
#[derive(Debug, Serialize, ToSchema)]
pub struct PredictionJson {
    pub rank: usize,
    pub action: String,
    pub object: String,
    pub caption: String,
    pub score: f64,
    pub action_score: f64,
    pub object_score: f64,
    /// Whether the model lists this pair (`ranking=heads` may compose others).
    pub known_pair: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heatmap: Option<HeatmapJson>,
}

/// The answer to a free-text query.
#[derive(Debug, Serialize, ToSchema)]
pub struct QueryJson {
    pub text: String,
    /// Where the text happens in the image (absent with `heatmap=none`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heatmap: Option<HeatmapJson>,
    /// Known captions nearest to the text (text-embedding cosine), best first.
    pub nearest: Vec<NearestJson>,
}

/// A known caption near the query.
#[derive(Debug, Serialize, ToSchema)]
pub struct NearestJson {
    pub action: String,
    pub object: String,
    pub caption: String,
    pub similarity: f32,
}

/// A heatmap, its data base64-encoded. Peak and bbox are in heatmap pixels; `scale` maps
/// them to image pixels.
#[derive(Debug, Serialize, ToSchema)]
pub struct HeatmapJson {
    pub width: u32,
    pub height: u32,
    /// Image pixels per heatmap pixel, [x, y].
    pub scale: [f32; 2],
    pub threshold: f32,
    pub encoding: HeatmapEncoding,
    pub data: String,
    pub peak: Point,
    pub bbox: Option<[u32; 4]>,
    pub coverage: f32,
}

/// A pixel position.
#[derive(Debug, Serialize, ToSchema)]
pub struct Point {
    pub x: u32,
    pub y: u32,
}

impl From<Timing> for TimingMs {
    fn from(t: Timing) -> Self {
        TimingMs {
            queue: t.queue,
            preprocess: t.preprocess,
            inference: t.inference,
            postprocess: t.postprocess,
        }
    }
}

impl From<PairPrediction> for PredictionJson {
    fn from(q: PairPrediction) -> Self {
        PredictionJson {
            rank: q.rank,
            action: q.action,
            object: q.object,
            caption: q.caption,
            score: q.score,
            action_score: q.action_score,
            object_score: q.object_score,
            known_pair: q.known_pair,
            heatmap: q.heatmap.map(Into::into),
        }
    }
}

impl From<Heatmap> for HeatmapJson {
    fn from(h: Heatmap) -> Self {
        let (encoding, data) = match &h.data {
            HeatmapData::Png(png) => (HeatmapEncoding::Png, B64.encode(png)),
            HeatmapData::Raw(v) => (HeatmapEncoding::Raw, B64.encode(f32_le_bytes(v))),
            HeatmapData::U8(v) => (HeatmapEncoding::U8, B64.encode(v)),
        };
        HeatmapJson {
            width: h.width,
            height: h.height,
            scale: [h.scale.0, h.scale.1],
            threshold: h.threshold,
            encoding,
            data,
            peak: Point {
                x: h.peak.0,
                y: h.peak.1,
            },
            bbox: h.bbox,
            coverage: h.coverage,
        }
    }
}

impl From<QueryAnswer> for QueryJson {
    fn from(q: QueryAnswer) -> Self {
        QueryJson {
            text: q.text,
            heatmap: q.heatmap.map(Into::into),
            nearest: q
                .nearest
                .into_iter()
                .map(|n| NearestJson {
                    action: n.action,
                    object: n.object,
                    caption: n.caption,
                    similarity: n.similarity,
                })
                .collect(),
        }
    }
}

impl From<Prediction> for AffordanceResponse {
    fn from(p: Prediction) -> Self {
        AffordanceResponse {
            model: ModelRef {
                name: p.model_name,
                version: p.model_version,
            },
            image: Size {
                width: p.width,
                height: p.height,
            },
            batch_size: p.batch_size,
            timing_ms: p.timing.into(),
            predictions: p.predictions.into_iter().map(Into::into).collect(),
            query: p.query.map(Into::into),
        }
    }
}
