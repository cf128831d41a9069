//! The Open Inference Protocol v2 (KServe / Triton) beside the native API: the model's
//! tensor interface, and the translation between OIP tensors and engine requests shared by
//! the REST (`rest`) and gRPC (`grpc`) edges. Every image row goes through
//! [`Engine::predict`] like a native request, so rows join the same dynamic batches.
//!
//! Model interface (see docs/oip.md):
//! - input `image` BYTES `[B]`: one encoded image (JPEG, PNG, ...) per row, or UINT8
//!   `[B, H, W, C]`: raw frames (C = 3 RGB, 4 RGBA, 1 mono);
//! - request parameters `top_k` (int), `threshold` (β, number), `heatmap_size` (`model`,
//!   the default, `grid` or `WxH`), the intent `action`, `object`, `text`, `ranking`
//!   (strings, as on the native API) and Triton's `timeout` (microseconds; the request's
//!   deadline, as `grpc-timeout` or `x-sea-deadline-ms`);
//! - outputs `actions`, `objects`, `captions` BYTES `[B, k]`, `scores` FP32 `[B, k]`,
//!   `heatmap` FP32 `[B, H, W]`: the top-1 heatmap at the model's input size (β applied),
//!   and `query_heatmap` FP32: the text's heatmap, `[B, H, W]` when `text` is given; without
//!   one it is left out of a request for all outputs, and an explicit request for it gets
//!   an empty `[B, 0, 0]` tensor (so generic clients may ask for every listed output).

pub mod grpc;
pub mod rest;

use std::time::{Duration, Instant};

use bytes::Bytes;

use crate::engine::budget::Reservation;
use crate::engine::{
    Ask, Engine, HeatmapData, HeatmapFormat, HeatmapScope, HeatmapSize, ModelInfo, PredictOptions,
    PredictRequest,
};
use crate::error::{Result, SeaError};
use crate::imaging::{ImageInput, PixelFormat, RawImage};
use crate::repository::VersionPolicy;

/// The only input.
pub const INPUT: &str = "image";
/// Every output, in the order they are returned.
pub const OUTPUTS: [&str; 6] = [
    "actions",
    "objects",
    "captions",
    "scores",
    "heatmap",
    QUERY_HEATMAP,
];
/// The output only a request with a `text` parameter fills.
pub const QUERY_HEATMAP: &str = "query_heatmap";
/// Protocol extensions sea-serve implements.
pub const EXTENSIONS: [&str; 4] = [
    "binary_tensor_data",
    "parameters",
    "model_repository",
    "model_configuration",
];

/// Triton's repository load may carry a model config or model files to use instead of the
/// repository's (`config`, `file:<path>` parameters); sea-serve loads only what is on disk
/// and refuses them rather than ignore them. Both transports check a load's parameter names
/// here.
pub fn check_load_parameters<'a>(names: impl IntoIterator<Item = &'a str>) -> Result<()> {
    if names
        .into_iter()
        .any(|k| k == "config" || k.starts_with("file:"))
    {
        return Err(SeaError::BadRequest(
            "load parameters `config` and `file:` are not supported: put the bundle and its \
             config.json in the repository folder"
                .into(),
        ));
    }
    Ok(())
}

/// Name, datatype and shape of one tensor (-1: variable).
#[derive(Debug, Clone)]
pub struct TensorMeta {
    pub name: &'static str,
    pub datatype: &'static str,
    pub shape: Vec<i64>,
}

/// The model's inputs.
pub fn inputs() -> Vec<TensorMeta> {
    vec![TensorMeta {
        name: INPUT,
        datatype: "BYTES",
        shape: vec![-1],
    }]
}

/// The model's outputs (the heatmap at the model's input size).
pub fn outputs(info: &ModelInfo) -> Vec<TensorMeta> {
    let (w, h) = info.input_size();
    let ranked = |name, datatype| TensorMeta {
        name,
        datatype,
        shape: vec![-1, -1],
    };
    vec![
        ranked("actions", "BYTES"),
        ranked("objects", "BYTES"),
        ranked("captions", "BYTES"),
        ranked("scores", "FP32"),
        TensorMeta {
            name: "heatmap",
            datatype: "FP32",
            shape: vec![-1, i64::from(h), i64::from(w)],
        },
        // `[B, H, W]` with a `text` parameter, `[B, 0, 0]` without.
        TensorMeta {
            name: QUERY_HEATMAP,
            datatype: "FP32",
            shape: vec![-1, -1, -1],
        },
    ]
}

/// A model's configuration as Triton's `ModelConfig` reports it (what tritonclient's
/// `get_model_config` and `perf_analyzer` read), for both transports.
pub struct ModelConfigView {
    pub name: String,
    pub max_batch_size: usize,
    /// Per row: the metadata's shapes without the batch dimension (`image`: one element).
    pub inputs: Vec<ConfigTensor>,
    pub outputs: Vec<ConfigTensor>,
    pub max_queue_delay_us: u64,
    pub priority_levels: u8,
    pub default_priority: u8,
    pub instances: usize,
    /// `KIND_CPU` or `KIND_GPU`.
    pub kind: &'static str,
    pub version_policy: VersionPolicy,
}

/// One tensor of a [`ModelConfigView`].
pub struct ConfigTensor {
    pub name: &'static str,
    /// Triton's `TYPE_*` name.
    pub data_type: &'static str,
    pub dims: Vec<i64>,
}

/// The configuration of a served model version.
pub fn model_config(info: &ModelInfo, version_policy: VersionPolicy) -> ModelConfigView {
    let per_row = |ts: Vec<TensorMeta>| -> Vec<ConfigTensor> {
        ts.into_iter()
            .map(|t| ConfigTensor {
                name: t.name,
                data_type: match t.datatype {
                    "BYTES" => "TYPE_STRING",
                    "UINT8" => "TYPE_UINT8",
                    _ => "TYPE_FP32",
                },
                dims: match &t.shape[1..] {
                    [] => vec![1],
                    rest => rest.to_vec(),
                },
            })
            .collect()
    };
    ModelConfigView {
        name: info.name.clone(),
        max_batch_size: info.serving.max_batch_size,
        inputs: per_row(inputs()),
        outputs: per_row(outputs(info)),
        max_queue_delay_us: info.serving.max_queue_delay_us,
        priority_levels: info.serving.priority_levels,
        default_priority: info.serving.default_priority,
        instances: info.serving.instances,
        kind: if info.device.starts_with("cpu") {
            "KIND_CPU"
        } else {
            "KIND_GPU"
        },
        version_policy,
    }
}

/// A parameter value as either transport carries it.
#[derive(Debug, Clone)]
pub enum Param {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
}

/// The engine options of a request.
#[derive(Debug, Clone, Default)]
pub struct RequestParams {
    pub options: PredictOptions,
    /// Triton's `timeout` parameter: the client's time budget.
    pub timeout: Option<Duration>,
}

/// Engine options from request parameters: `top_k`, `threshold`, `heatmap_size`, the
/// intent (`action`, `object`, `text`, `ranking`), `priority` (Triton's: 1 is the highest,
/// 0 the default) and `timeout` (µs); other names (Triton's `binary_data_output`, ...) are
/// left to the protocol layer.
pub fn options<'a>(params: impl IntoIterator<Item = (&'a str, Param)>) -> Result<RequestParams> {
    let mut o = PredictOptions {
        heatmap: HeatmapFormat::Raw,
        heatmaps: HeatmapScope::Top1,
        ..PredictOptions::default()
    };
    let mut timeout = None;
    for (key, value) in params {
        let bad = |want: &str| {
            SeaError::BadOptions(format!("parameter {key}={value:?}: expected {want}"))
        };
        match key {
            "top_k" => {
                let k = match &value {
                    Param::Int(i) => *i,
                    Param::Str(s) => s.parse().map_err(|_| bad("an integer"))?,
                    _ => return Err(bad("an integer")),
                };
                o.top_k = Some(usize::try_from(k).map_err(|_| bad("a positive integer"))?);
            }
            "threshold" => {
                let t = match &value {
                    Param::Float(f) => *f,
                    Param::Int(i) => *i as f64,
                    Param::Str(s) => s.parse().map_err(|_| bad("a number"))?,
                    Param::Bool(_) => return Err(bad("a number")),
                };
                o.threshold = Some(t as f32);
            }
            "heatmap_size" => {
                let Param::Str(text) = &value else {
                    return Err(bad("model, grid or WxH"));
                };
                o.heatmap_size = text.parse()?;
            }
            "action" | "object" | "text" | "ranking" => {
                let Param::Str(text) = value else {
                    return Err(bad("a string"));
                };
                let i = &mut o.intent;
                match key {
                    "action" => i.action = Some(text),
                    "object" => i.object = Some(text),
                    "text" => i.text = Some(text),
                    _ => i.ranking = text.parse()?,
                }
            }
            "priority" => {
                let level = match &value {
                    Param::Int(i) => u64::try_from(*i).map_err(|_| bad("a level"))?,
                    Param::Str(s) => s.parse().map_err(|_| bad("a level"))?,
                    _ => return Err(bad("a level")),
                };
                o.priority = Ask::level(Some(level))?;
            }
            "timeout" => {
                let us = match &value {
                    Param::Int(i) => u64::try_from(*i).map_err(|_| bad("microseconds"))?,
                    Param::Str(s) => s.parse().map_err(|_| bad("microseconds"))?,
                    _ => return Err(bad("microseconds")),
                };
                timeout = (us > 0).then(|| Duration::from_micros(us));
            }
            _ => {}
        }
    }
    Ok(RequestParams {
        options: o,
        timeout,
    })
}

/// Splits a BYTES tensor in raw form: each element is a 4-byte little-endian length and
/// that many bytes.
pub fn split_elements(raw: &Bytes) -> Result<Vec<Bytes>> {
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < raw.len() {
        let Some(len) = raw.get(at..at + 4) else {
            return Err(SeaError::BadRequest(format!(
                "BYTES tensor: {} trailing bytes do not hold a 4-byte length",
                raw.len() - at
            )));
        };
        let len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
        let end = at + 4 + len;
        if end > raw.len() {
            return Err(SeaError::BadRequest(format!(
                "BYTES tensor: element {} declares {len} bytes, {} remain",
                out.len(),
                raw.len() - at - 4
            )));
        }
        out.push(raw.slice(at + 4..end));
        at = end;
    }
    Ok(out)
}

/// Raw frames of the `image` input given as UINT8 `[B, H, W, C]` (C = 3: rgb8, 4: rgba8,
/// 1: mono8; rows packed), one [`ImageInput::Raw`] per row of the batch.
pub fn raw_frames(name: &str, shape: &[i64], data: Bytes) -> Result<Vec<ImageInput>> {
    if name != INPUT {
        return Err(SeaError::BadRequest(format!(
            "unknown input {name:?}: the model takes one input, {INPUT:?}"
        )));
    }
    let dims: Option<Vec<u32>> = shape.iter().map(|&d| u32::try_from(d).ok()).collect();
    let (b, h, w, c) = match dims.as_deref() {
        Some(&[b, h, w, c]) if b > 0 => (b, h, w, c),
        _ => {
            return Err(SeaError::BadRequest(format!(
                "UINT8 input {INPUT:?} has shape {shape:?}; expected [B, H, W, C] with B ≥ 1"
            )));
        }
    };
    let format = match c {
        3 => PixelFormat::Rgb8,
        4 => PixelFormat::Rgba8,
        1 => PixelFormat::Mono8,
        _ => {
            return Err(SeaError::BadRequest(format!(
                "UINT8 input {INPUT:?}: C = {c} channels; expected 3 (RGB), 4 (RGBA) or 1 (mono)"
            )));
        }
    };
    let per_image = u64::from(h) * u64::from(w) * u64::from(c);
    if data.len() as u64 != per_image * u64::from(b) {
        return Err(SeaError::BadRequest(format!(
            "UINT8 input {INPUT:?} of shape {shape:?} needs {} bytes, got {}",
            per_image * u64::from(b),
            data.len()
        )));
    }
    let per_image = per_image as usize;
    Ok((0..b as usize)
        .map(|i| {
            ImageInput::Raw(RawImage {
                width: w,
                height: h,
                format,
                row_stride: 0,
                data: data.slice(i * per_image..(i + 1) * per_image),
            })
        })
        .collect())
}

/// Checks the `image` input's declaration against the elements it carries.
pub fn check_input(name: &str, datatype: &str, shape: &[i64], elements: usize) -> Result<()> {
    if name != INPUT {
        return Err(SeaError::BadRequest(format!(
            "unknown input {name:?}: the model takes one input, {INPUT:?} (BYTES, one encoded image per row)"
        )));
    }
    if datatype != "BYTES" {
        return Err(SeaError::BadRequest(format!(
            "input {INPUT:?} must be BYTES (encoded images) or UINT8 [B, H, W, C] (raw frames), got {datatype}"
        )));
    }
    let declared = shape
        .iter()
        .try_fold(1i64, |n, &d| if d < 0 { None } else { n.checked_mul(d) });
    let rows_ok = matches!(shape, [_] | [_, 1]);
    if !rows_ok || declared != Some(elements as i64) || elements == 0 {
        return Err(SeaError::BadRequest(format!(
            "input {INPUT:?} has shape {shape:?} but carries {elements} images; expected [B] (or [B, 1]) with B ≥ 1"
        )));
    }
    Ok(())
}

/// An output tensor's contents.
#[derive(Debug, Clone)]
pub enum Data {
    Bytes(Vec<Vec<u8>>),
    Fp32(Vec<f32>),
}

impl Data {
    /// The raw (binary) form: BYTES length-prefixed, FP32 little-endian.
    pub fn raw(&self) -> Vec<u8> {
        match self {
            Data::Bytes(items) => items
                .iter()
                .flat_map(|b| {
                    (b.len() as u32)
                        .to_le_bytes()
                        .into_iter()
                        .chain(b.iter().copied())
                })
                .collect(),
            Data::Fp32(v) => v.iter().flat_map(|f| f.to_le_bytes()).collect(),
        }
    }
}

/// One output tensor.
#[derive(Debug, Clone)]
pub struct Output {
    pub name: &'static str,
    pub datatype: &'static str,
    pub shape: Vec<i64>,
    pub data: Data,
}

/// Resolves requested output names (empty: all, `query_heatmap` only with `text`).
pub fn wanted_outputs(names: &[String], options: &PredictOptions) -> Result<Vec<&'static str>> {
    let has_text = options.intent.text.is_some();
    if names.is_empty() {
        return Ok(OUTPUTS
            .into_iter()
            .filter(|&o| has_text || o != QUERY_HEATMAP)
            .collect());
    }
    names
        .iter()
        .map(|n| {
            OUTPUTS.iter().find(|o| *o == n).copied().ok_or_else(|| {
                SeaError::BadRequest(format!(
                    "unknown output {n:?} (outputs: {})",
                    OUTPUTS.join(", ")
                ))
            })
        })
        .collect()
}

/// Runs every row through the engine (concurrently, so they batch) and builds the
/// requested outputs, with the memory the rows' answers hold.
pub async fn infer(
    engine: &Engine,
    images: Vec<ImageInput>,
    mut options: PredictOptions,
    deadline: Option<Instant>,
    wanted: &[&'static str],
) -> Result<(Vec<Output>, Reservation)> {
    // One tensor for the batch needs one size: the model's (default), the grid's or WxH.
    let (w, h) = match options.heatmap_size {
        HeatmapSize::Image => {
            options.heatmap_size = HeatmapSize::Model;
            engine.info().input_size()
        }
        HeatmapSize::MaxSide(_) => {
            return Err(SeaError::BadOptions(
                "heatmap_size: OIP returns one [B, H, W] tensor; use model, grid or WxH".into(),
            ));
        }
        size => size.resolve((0, 0), &engine.spec, u64::MAX),
    };
    if !wanted.contains(&"heatmap") && !wanted.contains(&QUERY_HEATMAP) {
        options.heatmap = HeatmapFormat::None;
    }
    let rows = images.into_iter().map(|image: ImageInput| {
        engine.predict(PredictRequest {
            image,
            options: options.clone(),
            deadline,
            freshness: Default::default(),
        })
    });
    let mut reservation = Reservation::default();
    let predictions: Vec<_> = futures::future::try_join_all(rows)
        .await?
        .into_iter()
        .map(|(p, held)| {
            reservation.join(held);
            p
        })
        .collect();
    let b = predictions.len() as i64;
    let k = predictions.first().map_or(0, |p| p.predictions.len()) as i64;
    let text = |f: fn(&crate::engine::PairPrediction) -> &str| {
        Data::Bytes(
            predictions
                .iter()
                .flat_map(|p| p.predictions.iter().map(|x| f(x).as_bytes().to_vec()))
                .collect(),
        )
    };
    let mut out = Vec::new();
    for &name in wanted {
        let (datatype, shape, data) = match name {
            "actions" => ("BYTES", vec![b, k], text(|x| &x.action)),
            "objects" => ("BYTES", vec![b, k], text(|x| &x.object)),
            "captions" => ("BYTES", vec![b, k], text(|x| &x.caption)),
            "scores" => {
                let v = predictions
                    .iter()
                    .flat_map(|p| p.predictions.iter().map(|x| x.score as f32))
                    .collect();
                ("FP32", vec![b, k], Data::Fp32(v))
            }
            QUERY_HEATMAP if options.intent.text.is_none() => {
                ("FP32", vec![b, 0, 0], Data::Fp32(Vec::new()))
            }
            _ => {
                let query = name == QUERY_HEATMAP;
                let v = predictions
                    .iter()
                    .flat_map(|p| {
                        let map = match query {
                            true => p.query.as_ref().and_then(|q| q.heatmap.as_ref()),
                            false => p.predictions.first().and_then(|x| x.heatmap.as_ref()),
                        };
                        match map.map(|m| &m.data) {
                            Some(HeatmapData::Raw(v)) => v.as_slice(),
                            _ => &[],
                        }
                        .iter()
                        .copied()
                    })
                    .collect();
                ("FP32", vec![b, i64::from(h), i64::from(w)], Data::Fp32(v))
            }
        };
        out.push(Output {
            name,
            datatype,
            shape,
            data,
        });
    }
    Ok((out, reservation))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_elements_round_trip_and_reject_truncation() {
        let data = Data::Bytes(vec![b"ab".to_vec(), vec![], b"xyz".to_vec()]);
        let raw = Bytes::from(data.raw());
        let back: Vec<Vec<u8>> = split_elements(&raw)
            .unwrap()
            .iter()
            .map(|b| b.to_vec())
            .collect();
        assert_eq!(back, vec![b"ab".to_vec(), vec![], b"xyz".to_vec()]);
        assert!(split_elements(&raw.slice(..raw.len() - 1)).is_err());
        assert!(split_elements(&Bytes::from_static(&[1, 0])).is_err());
    }

    #[test]
    fn input_shape_must_match_the_elements() {
        assert!(check_input("image", "BYTES", &[2], 2).is_ok());
        assert!(check_input("image", "BYTES", &[2, 1], 2).is_ok());
        assert!(check_input("image", "BYTES", &[3], 2).is_err());
        assert!(check_input("image", "FP32", &[1], 1).is_err());
        assert!(check_input("pixels", "BYTES", &[1], 1).is_err());
        assert!(check_input("image", "BYTES", &[0], 0).is_err());
        assert!(check_input("image", "BYTES", &[-1], 1).is_err());
    }

    #[test]
    fn parameters_become_options() {
        let p = options([
            ("top_k", Param::Int(3)),
            ("threshold", Param::Str("0.25".into())),
            ("priority", Param::Int(1)),
            ("timeout", Param::Int(250_000)),
        ])
        .unwrap();
        assert_eq!(p.options.top_k, Some(3));
        assert_eq!(p.options.threshold, Some(0.25));
        assert_eq!(p.options.priority.level, Some(1));
        assert_eq!(p.timeout, Some(Duration::from_millis(250)));
        assert!(options([("timeout", Param::Int(-5))]).is_err());
        assert!(options([("top_k", Param::Int(-1))]).is_err());
        assert!(options([("priority", Param::Int(-1))]).is_err());
        assert!(options([("priority", Param::Bool(true))]).is_err());
        assert!(options([("threshold", Param::Bool(true))]).is_err());
    }
}
