//! What a recording holds, one request at a time, on four MCAP channels that share the
//! message's `sequence` (the record's number) and `log_time` (when it arrived):
//!
//! | topic | schema | encoding |
//! |---|---|---|
//! | `/sea/request` | `sea_serve/Request` ([`RequestRecord`]) | JSON (jsonschema) |
//! | `/sea/image/compressed` | `sensor_msgs/msg/CompressedImage`: an encoded input, as sent | CDR (ros2msg) |
//! | `/sea/image` | `sensor_msgs/msg/Image`: a raw camera frame, as sent | CDR (ros2msg) |
//! | `/sea/heatmap/compressed` | `sensor_msgs/msg/CompressedImage`: the top-1 heatmap, PNG | CDR (ros2msg) |
//!
//! ROS 2's own message types (the CDR the ROS 2 transport speaks, `api::ros2::msgs`), so
//! Foxglove shows the images; the request is JSON with its JSON schema. `replay` reads them
//! back with [`RequestRecord`] and [`input_of`].

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::api::ros2::msgs::{self, CompressedImage, Header, Image, Time};
use crate::engine::record::Record;
use crate::engine::{
    HeatmapData, HeatmapFormat, HeatmapScope, HeatmapSize, Intent, PredictOptions, Ranking,
};
use crate::error::SeaError;
use crate::imaging::{ImageInput, RawImage};

pub const REQUEST_TOPIC: &str = "/sea/request";
pub const COMPRESSED_TOPIC: &str = "/sea/image/compressed";
pub const RAW_TOPIC: &str = "/sea/image";
pub const HEATMAP_TOPIC: &str = "/sea/heatmap/compressed";

/// The JSON record of one request (`/sea/request`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RequestRecord {
    pub request_id: Option<String>,
    /// `http`, `oip-http`, `grpc`, `oip-grpc`, `ros2` (none: in-process).
    pub transport: Option<String>,
    /// The caller's key or certificate name (none: unnamed).
    pub client: Option<String>,
    pub priority: u8,
    pub model: ModelRecord,
    pub received_unix_ns: u64,
    pub duration_ms: f64,
    pub input: InputRecord,
    pub options: OptionsRecord,
    /// `ok`, `stale`, `superseded` or `error`.
    pub outcome: String,
    pub error: Option<ErrorRecord>,
    pub answer: Option<AnswerRecord>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelRecord {
    pub name: String,
    pub version: String,
}

/// How the input was sent: encoded bytes (on `/sea/image/compressed`) or a raw frame (on
/// `/sea/image`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct InputRecord {
    /// `encoded` or `raw`.
    pub kind: String,
    pub bytes: usize,
    pub pixel_format: Option<String>,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub row_stride: Option<u32>,
}

/// The request's options, in the names of the HTTP API.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct OptionsRecord {
    pub top_k: Option<usize>,
    pub threshold: Option<f32>,
    pub heatmap: String,
    pub heatmaps: String,
    pub heatmap_size: String,
    pub action: Option<String>,
    pub object: Option<String>,
    pub text: Option<String>,
    pub ranking: String,
    pub priority: Option<u8>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ErrorRecord {
    pub code: String,
    pub message: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AnswerRecord {
    pub width: u32,
    pub height: u32,
    pub batch_size: usize,
    pub timing_ms: TimingRecord,
    pub predictions: Vec<IntentionRecord>,
    /// The top-1 heatmap's size (its PNG is on `/sea/heatmap/compressed`).
    pub heatmap: Option<HeatmapRecord>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TimingRecord {
    pub queue: f64,
    pub preprocess: f64,
    pub inference: f64,
    pub postprocess: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct IntentionRecord {
    pub caption: String,
    pub action: String,
    pub object: String,
    pub score: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HeatmapRecord {
    pub width: u32,
    pub height: u32,
    pub threshold: f32,
}

/// The messages of one record: the request's JSON, its input and its heatmap (PNG).
pub struct Messages {
    pub request: Vec<u8>,
    /// (topic, CDR message).
    pub input: (&'static str, Vec<u8>),
    pub heatmap: Option<Vec<u8>>,
}

fn unix_ns(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The ROS header of a record's images: its arrival and request id.
fn header(at: SystemTime, request_id: &Option<String>) -> Header {
    let d = at.duration_since(UNIX_EPOCH).unwrap_or(Duration::ZERO);
    Header {
        stamp: Time {
            sec: d.as_secs() as i32,
            nanosec: d.subsec_nanos(),
        },
        frame_id: request_id.clone().unwrap_or_default(),
    }
}

/// A record's messages (off the request path: the writer thread encodes).
pub fn messages(r: &Record) -> Result<Messages, SeaError> {
    let head = header(r.received, &r.request_id);
    let (input, input_message) = match &r.image {
        ImageInput::Encoded(bytes) => (
            InputRecord {
                kind: "encoded".into(),
                bytes: bytes.len(),
                pixel_format: None,
                width: None,
                height: None,
                row_stride: None,
            },
            (
                COMPRESSED_TOPIC,
                msgs::encode(&CompressedImage {
                    header: head.clone(),
                    format: codec(bytes).into(),
                    data: bytes.to_vec(),
                })?,
            ),
        ),
        ImageInput::Raw(raw) => {
            let step = match raw.row_stride {
                0 => raw.width.saturating_mul(raw.format.bytes_per_pixel()),
                s => s,
            };
            (
                InputRecord {
                    kind: "raw".into(),
                    bytes: raw.data.len(),
                    pixel_format: Some(raw.format.name().into()),
                    width: Some(raw.width),
                    height: Some(raw.height),
                    row_stride: Some(raw.row_stride),
                },
                (
                    RAW_TOPIC,
                    msgs::encode(&Image {
                        header: head.clone(),
                        height: raw.height,
                        width: raw.width,
                        encoding: raw.format.name().into(),
                        is_bigendian: 0,
                        step,
                        data: raw.data.to_vec(),
                    })?,
                ),
            )
        }
    };
    let (outcome, error, answer, heatmap) = match &r.result {
        Ok(p) => {
            let top = p.predictions.first().and_then(|i| i.heatmap.as_ref());
            let png = top.map(|h| {
                msgs::encode(&CompressedImage {
                    header: head.clone(),
                    format: "png".into(),
                    data: heatmap_png(h.width, h.height, &h.data),
                })
            });
            let answer = AnswerRecord {
                width: p.width,
                height: p.height,
                batch_size: p.batch_size,
                timing_ms: TimingRecord {
                    queue: p.timing.queue,
                    preprocess: p.timing.preprocess,
                    inference: p.timing.inference,
                    postprocess: p.timing.postprocess,
                },
                predictions: p
                    .predictions
                    .iter()
                    .map(|i| IntentionRecord {
                        caption: i.caption.clone(),
                        action: i.action.clone(),
                        object: i.object.clone(),
                        score: i.score,
                    })
                    .collect(),
                heatmap: top.map(|h| HeatmapRecord {
                    width: h.width,
                    height: h.height,
                    threshold: h.threshold,
                }),
            };
            ("ok", None, Some(answer), png.transpose()?)
        }
        Err(e) => {
            let outcome = match e {
                SeaError::Stale { .. } => "stale",
                SeaError::Superseded => "superseded",
                _ => "error",
            };
            let error = ErrorRecord {
                code: e.code().into(),
                message: e.to_string(),
            };
            (outcome, Some(error), None, None)
        }
    };
    let request = RequestRecord {
        request_id: r.request_id.clone(),
        transport: r.transport.map(str::to_string),
        client: r.client.as_deref().map(str::to_string),
        priority: r.priority,
        model: ModelRecord {
            name: r.model_name.clone(),
            version: r.model_version.clone(),
        },
        received_unix_ns: unix_ns(r.received),
        duration_ms: r.duration.as_secs_f64() * 1e3,
        input,
        options: options_record(&r.options),
        outcome: outcome.into(),
        error,
        answer,
    };
    Ok(Messages {
        request: serde_json::to_vec(&request).map_err(SeaError::internal)?,
        input: input_message,
        heatmap,
    })
}

/// The codec of an encoded image, as `CompressedImage.format` names it.
fn codec(bytes: &[u8]) -> &'static str {
    match image::guess_format(bytes) {
        Ok(image::ImageFormat::Jpeg) => "jpeg",
        Ok(image::ImageFormat::Png) => "png",
        Ok(image::ImageFormat::WebP) => "webp",
        Ok(image::ImageFormat::Bmp) => "bmp",
        Ok(image::ImageFormat::Tiff) => "tiff",
        Ok(image::ImageFormat::Gif) => "gif",
        _ => "unknown",
    }
}

/// A heatmap as an 8-bit grayscale PNG (the served quantisation: value · 255, half up).
fn heatmap_png(width: u32, height: u32, data: &HeatmapData) -> Vec<u8> {
    let rows = |levels: &[u8], emit: &mut dyn FnMut(&[u8])| {
        for row in levels.chunks(width.max(1) as usize) {
            emit(row);
        }
    };
    match data {
        HeatmapData::Png(png) => png.clone(),
        HeatmapData::U8(levels) => {
            crate::postprocess::gray_png(width, height, |emit| rows(levels, emit))
        }
        HeatmapData::Raw(values) => {
            let levels: Vec<u8> = values
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
                .collect();
            crate::postprocess::gray_png(width, height, |emit| rows(&levels, emit))
        }
    }
}

fn options_record(o: &PredictOptions) -> OptionsRecord {
    OptionsRecord {
        top_k: o.top_k,
        threshold: o.threshold,
        heatmap: match o.heatmap {
            HeatmapFormat::Png => "png",
            HeatmapFormat::Raw => "raw",
            HeatmapFormat::U8 => "u8",
            HeatmapFormat::None => "none",
        }
        .into(),
        heatmaps: match o.heatmaps {
            HeatmapScope::Top1 => "top1",
            HeatmapScope::All => "all",
        }
        .into(),
        heatmap_size: o.heatmap_size.to_string(),
        action: o.intent.action.clone(),
        object: o.intent.object.clone(),
        text: o.intent.text.clone(),
        ranking: match o.intent.ranking {
            Ranking::Joint => "joint",
            Ranking::Heads => "heads",
        }
        .into(),
        priority: o.priority.level,
    }
}

impl OptionsRecord {
    /// The engine's options again (replay; it sets the priority).
    pub fn to_engine(&self) -> Result<PredictOptions, SeaError> {
        Ok(PredictOptions {
            top_k: self.top_k,
            threshold: self.threshold,
            heatmap: match self.heatmap.as_str() {
                "raw" => HeatmapFormat::Raw,
                "u8" => HeatmapFormat::U8,
                "none" => HeatmapFormat::None,
                _ => HeatmapFormat::Png,
            },
            heatmaps: match self.heatmaps.as_str() {
                "all" => HeatmapScope::All,
                _ => HeatmapScope::Top1,
            },
            heatmap_size: self.heatmap_size.parse::<HeatmapSize>()?,
            intent: Intent {
                action: self.action.clone(),
                object: self.object.clone(),
                text: self.text.clone(),
                ranking: self.ranking.parse()?,
            },
            priority: Default::default(),
        })
    }
}

/// The input a record's image message holds.
pub fn input_of(topic: &str, data: &[u8], input: &InputRecord) -> Result<ImageInput, SeaError> {
    match topic {
        COMPRESSED_TOPIC => {
            let m: CompressedImage = msgs::decode(data, "CompressedImage")?;
            Ok(ImageInput::Encoded(m.data.into()))
        }
        RAW_TOPIC => {
            let m: Image = msgs::decode(data, "Image")?;
            Ok(ImageInput::Raw(RawImage {
                width: m.width,
                height: m.height,
                format: m.encoding.parse()?,
                row_stride: input.row_stride.unwrap_or(m.step),
                data: m.data.into(),
            }))
        }
        other => Err(SeaError::BadRequest(format!("{other}: not an input topic"))),
    }
}

/// The PNG of a `/sea/heatmap/compressed` message.
pub fn heatmap_of(data: &[u8]) -> Result<Vec<u8>, SeaError> {
    let m: CompressedImage = msgs::decode(data, "CompressedImage")?;
    Ok(m.data)
}

/// `ros2msg` definitions (the message, then each type it uses), as rosbag2 writes them.
pub const COMPRESSED_IMAGE_MSG: &str = "std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

pub const IMAGE_MSG: &str = "std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

/// The JSON schema of [`RequestRecord`] (`/sea/request`).
pub fn request_schema() -> serde_json::Value {
    let string = serde_json::json!({"type": "string"});
    let nullable = |t: &str| serde_json::json!({"type": [t, "null"]});
    serde_json::json!({
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "sea_serve/Request",
        "description": "One prediction request as sea-serve received and answered it; its input and top-1 heatmap are the messages of the same sequence on /sea/image[/compressed] and /sea/heatmap/compressed.",
        "type": "object",
        "properties": {
            "request_id": nullable("string"),
            "transport": nullable("string"),
            "client": nullable("string"),
            "priority": {"type": "integer"},
            "model": {"type": "object", "properties": {"name": string, "version": string}},
            "received_unix_ns": {"type": "integer"},
            "duration_ms": {"type": "number"},
            "input": {"type": "object", "properties": {
                "kind": {"enum": ["encoded", "raw"]}, "bytes": {"type": "integer"},
                "pixel_format": nullable("string"), "width": nullable("integer"),
                "height": nullable("integer"), "row_stride": nullable("integer")}},
            "options": {"type": "object"},
            "outcome": {"enum": ["ok", "stale", "superseded", "error"]},
            "error": {"type": ["object", "null"], "properties": {"code": string, "message": string}},
            "answer": {"type": ["object", "null"], "properties": {
                "width": {"type": "integer"}, "height": {"type": "integer"},
                "batch_size": {"type": "integer"}, "timing_ms": {"type": "object"},
                "predictions": {"type": "array", "items": {"type": "object", "properties": {
                    "caption": string, "action": string, "object": string,
                    "score": {"type": "number"}}}},
                "heatmap": {"type": ["object", "null"]}}}
        },
        "required": ["priority", "model", "received_unix_ns", "input", "options", "outcome"]
    })
}
