//! ROS 2 messages ↔ the engine's values: camera images in (`sensor_msgs/msg/Image` onto the
//! raw-frame path, `step` as the row stride; `CompressedImage` onto the encoded path) and
//! answers out (`sea_msgs/msg/Affordances`, the input's header copied, every error an
//! outcome with sea-serve's error code; for generic tools, the same answer as a
//! `vision_msgs/msg/Classification` whose class ids a `LabelInfo` of the model names).

use std::collections::HashMap;

use super::msgs::outcome;
use super::msgs::{
    Affordances, Classification, CompressedImage, Header, Image, Intention, LabelInfo,
    ObjectHypothesis, RegionOfInterest, Time, VisionClass,
};
use crate::api::edge::f32_le_bytes;
use crate::engine::{HeatmapData, ModelInfo, PairInfo, Prediction};
use crate::error::SeaError;
use crate::imaging::{ImageInput, PIXEL_FORMATS, PixelFormat, RawImage};

/// An `Image` as a raw frame (its sizes are checked exactly where every raw frame's are).
/// 8-bit RGB, BGR, RGBA, BGRA, mono and packed YUV 4:2:2; other encodings are refused by
/// name.
pub fn image_input(m: Image) -> Result<ImageInput, SeaError> {
    let format = m.encoding.parse::<PixelFormat>().map_err(|_| {
        let e = m.encoding.as_str();
        let why = if e.starts_with("bayer_") {
            "Bayer mosaics are not accepted: debayer first (image_proc)"
        } else if e.contains("16") || e.contains("32") || e.contains("64") {
            "only 8-bit encodings are accepted"
        } else if e.starts_with("yuv") || e.starts_with("nv") || e.starts_with("uyvy") {
            "of the YUV encodings only packed 4:2:2 is accepted"
        } else {
            "not an encoding sea-serve knows"
        };
        SeaError::BadOptions(format!(
            "image encoding {e:?}: {why} (accepted: {PIXEL_FORMATS})"
        ))
    })?;
    Ok(ImageInput::Raw(RawImage {
        width: m.width,
        height: m.height,
        format,
        row_stride: m.step,
        data: m.data.into(),
    }))
}

/// A `CompressedImage` (image_transport's `format`: `jpeg`, `png`, or the longer
/// `rgb8; jpeg compressed bgr8`) as encoded bytes; other codecs are refused by name.
pub fn compressed_input(m: CompressedImage) -> Result<ImageInput, SeaError> {
    let format = m.format.to_ascii_lowercase();
    let codec = format.rsplit(';').next().unwrap_or_default();
    if format.contains("compresseddepth") || !(codec.contains("jpeg") || codec.contains("png")) {
        return Err(SeaError::UnsupportedMediaType(format!(
            "compressed image format {:?}: JPEG or PNG expected",
            m.format
        )));
    }
    Ok(ImageInput::Encoded(m.data.into()))
}

/// The answer message of one frame: `header` is the input's, `model` the name and version the
/// input is served by (an error carries no prediction to take them from).
pub fn affordances(
    header: Header,
    model: (&str, &str),
    result: Result<Prediction, SeaError>,
) -> Affordances {
    let p = match result {
        Ok(p) => p,
        Err(e) => {
            return Affordances {
                header,
                model_name: model.0.into(),
                model_version: model.1.into(),
                outcome: match e {
                    SeaError::Stale { .. } => outcome::STALE,
                    SeaError::Superseded => outcome::SUPERSEDED,
                    _ => outcome::ERROR,
                },
                error_code: e.code().into(),
                error_message: e.to_string(),
                ..Affordances::default()
            };
        }
    };
    let intentions = p
        .predictions
        .into_iter()
        .map(|q| {
            let h = q.heatmap.as_ref();
            let bbox = h.and_then(|h| h.bbox).map_or_else(
                RegionOfInterest::default,
                |[x0, y0, x1, y1]| RegionOfInterest {
                    x_offset: x0,
                    y_offset: y0,
                    width: x1 - x0 + 1,
                    height: y1 - y0 + 1,
                    do_rectify: false,
                },
            );
            Intention {
                rank: q.rank as u32,
                action: q.action,
                object: q.object,
                caption: q.caption,
                score: q.score,
                action_score: q.action_score,
                object_score: q.object_score,
                known_pair: q.known_pair,
                has_heatmap: h.is_some(),
                peak_x: h.map_or(0, |h| h.peak.0),
                peak_y: h.map_or(0, |h| h.peak.1),
                bbox,
                coverage: h.map_or(0.0, |h| h.coverage),
                scale_x: h.map_or(0.0, |h| h.scale.0),
                scale_y: h.map_or(0.0, |h| h.scale.1),
            }
        })
        .collect();
    Affordances {
        header,
        model_name: p.model_name,
        model_version: p.model_version,
        outcome: outcome::OK,
        error_code: String::new(),
        error_message: String::new(),
        intentions,
        image_width: p.width,
        image_height: p.height,
        queue_ms: p.timing.queue,
        preprocess_ms: p.timing.preprocess,
        inference_ms: p.timing.inference,
        postprocess_ms: p.timing.postprocess,
    }
}

/// A model's vocabulary as vision_msgs classes: a class id is the pair's index in the model's
/// pair list (the order `GET /v1/models/{name}` lists them in), its name `"<action> <object>"`.
#[derive(Debug, Clone, PartialEq)]
pub struct Labels {
    /// The model's name and version.
    pub model: (String, String),
    ids: HashMap<(String, String), u16>,
    /// The map, as published (latched) beside the classifications.
    pub info: LabelInfo,
}

/// vision_msgs's "unlabelled" id (uint16's largest): no pair gets it.
const UNLABELLED: usize = u16::MAX as usize;

impl Labels {
    /// The labels of `model`, stamped `stamp`.
    pub fn of(model: &ModelInfo, stamp: Time) -> Labels {
        Labels::new((&model.name, &model.version), &model.pairs, stamp)
    }

    /// The labels of the model `(name, version)` whose pairs are `pairs`.
    pub fn new(model: (&str, &str), pairs: &[PairInfo], stamp: Time) -> Labels {
        let class_map: Vec<VisionClass> = pairs
            .iter()
            .take(UNLABELLED)
            .enumerate()
            .map(|(id, p)| VisionClass {
                class_id: id as u16,
                class_name: format!("{} {}", p.action, p.object),
            })
            .collect();
        let ids = pairs
            .iter()
            .zip(&class_map)
            .map(|(p, c)| ((p.action.clone(), p.object.clone()), c.class_id))
            .collect();
        Labels {
            model: (model.0.to_string(), model.1.to_string()),
            ids,
            info: LabelInfo {
                header: Header {
                    stamp,
                    frame_id: String::new(),
                },
                class_map,
                // Intentions are ranked, not thresholded (top_k decides how many).
                threshold: 0.0,
            },
        }
    }

    /// Whether these are `model`'s labels.
    pub fn are_of(&self, model: &ModelInfo) -> bool {
        self.model.0 == model.name && self.model.1 == model.version
    }

    /// An answer as a classification under its header: one hypothesis per intention whose
    /// pair the model lists (a pair composed from the heads alone has no class id), in rank
    /// order, scored by the intention's score.
    pub fn classification(&self, answer: &Affordances) -> Classification {
        let results = answer
            .intentions
            .iter()
            .filter_map(|i| {
                let id = self.ids.get(&(i.action.clone(), i.object.clone()))?;
                Some(ObjectHypothesis {
                    class_id: id.to_string(),
                    score: i.score,
                })
            })
            .collect();
        Classification {
            header: answer.header.clone(),
            results,
        }
    }
}

/// The top heatmap as published under the frame's header.
#[derive(Debug, Clone, PartialEq)]
pub enum HeatmapMessage {
    /// A `sensor_msgs/Image`: 8-bit levels as `mono8`, values in [0, 1] as `32FC1` (little
    /// endian).
    Image(Image),
    /// image_transport's `compressed` form of the `mono8` image: a PNG, `format` as
    /// compressed_image_transport writes it.
    Compressed(CompressedImage),
}

/// `format` of a PNG-compressed `mono8` image, as compressed_image_transport writes it.
pub const PNG_MONO8_FORMAT: &str = "mono8; png compressed ";

/// A frame's top heatmap as its topic's message.
pub fn heatmap_message(
    header: Header,
    width: u32,
    height: u32,
    data: HeatmapData,
) -> HeatmapMessage {
    let (encoding, step, data) = match data {
        HeatmapData::U8(levels) => ("mono8", width, levels),
        HeatmapData::Raw(values) => ("32FC1", width * 4, f32_le_bytes(&values)),
        HeatmapData::Png(png) => {
            return HeatmapMessage::Compressed(CompressedImage {
                header,
                format: PNG_MONO8_FORMAT.into(),
                data: png,
            });
        }
    };
    HeatmapMessage::Image(Image {
        header,
        height,
        width,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Heatmap, HeatmapData, PairPrediction, Timing};
    use crate::imaging::{ImageLimits, raw_to_rgb};

    const LIMITS: ImageLimits = ImageLimits {
        max_pixels: 1 << 20,
        max_dimension: 4096,
    };

    fn image(encoding: &str, width: u32, height: u32, step: u32, len: usize) -> Image {
        Image {
            encoding: encoding.into(),
            width,
            height,
            step,
            data: (0..len).map(|i| i as u8).collect(),
            ..Image::default()
        }
    }

    #[test]
    fn images_take_the_raw_frame_path_with_step_as_the_row_stride() {
        // 2×2 bgr8 rows padded to 8 bytes: the padding is skipped, the channels swapped.
        let ImageInput::Raw(raw) = image_input(image("bgr8", 2, 2, 8, 16)).unwrap() else {
            panic!("not a raw frame");
        };
        let rgb = raw_to_rgb(&raw, LIMITS).unwrap().to_rgb8();
        assert_eq!(rgb.get_pixel(1, 1).0, [13, 12, 11]);
        // A step that disagrees with the data is refused where every raw frame's is.
        let ImageInput::Raw(short) = image_input(image("rgb8", 2, 2, 6, 11)).unwrap() else {
            panic!("not a raw frame");
        };
        assert!(raw_to_rgb(&short, LIMITS).is_err());
    }

    #[test]
    fn unaccepted_encodings_are_refused_by_name() {
        for (encoding, says) in [
            ("mono16", "only 8-bit"),
            ("32FC1", "only 8-bit"),
            ("bayer_rggb8", "Bayer"),
            ("nv12", "YUV"),
            ("hsv8", "not an encoding"),
        ] {
            let e = image_input(image(encoding, 2, 2, 6, 12)).unwrap_err();
            assert!(e.to_string().contains(says), "{encoding}: {e}");
            assert!(e.to_string().contains(encoding), "{e}");
        }
        let compressed = |format: &str| CompressedImage {
            format: format.into(),
            data: vec![1, 2, 3],
            ..CompressedImage::default()
        };
        for ok in ["jpeg", "png", "rgb8; jpeg compressed bgr8", "JPEG"] {
            assert!(compressed_input(compressed(ok)).is_ok(), "{ok}");
        }
        for bad in ["theora", "16UC1; compressedDepth png", ""] {
            assert!(compressed_input(compressed(bad)).is_err(), "{bad}");
        }
    }

    #[test]
    fn heatmaps_are_images_of_their_encoding_or_a_compressed_png_under_the_frame_header() {
        let header = Header {
            frame_id: "camera".into(),
            ..Header::default()
        };
        let HeatmapMessage::Image(mono) = heatmap_message(
            header.clone(),
            3,
            2,
            HeatmapData::U8(vec![0, 1, 2, 3, 4, 5]),
        ) else {
            panic!("not an image");
        };
        assert_eq!(
            (mono.encoding.as_str(), mono.step, mono.data.len()),
            ("mono8", 3, 6)
        );
        let HeatmapMessage::Image(float) =
            heatmap_message(header.clone(), 3, 2, HeatmapData::Raw(vec![0.5; 6]))
        else {
            panic!("not an image");
        };
        assert_eq!((float.encoding.as_str(), float.step), ("32FC1", 12));
        assert_eq!(float.data[..4], 0.5f32.to_le_bytes());
        let png = vec![0x89, b'P', b'N', b'G'];
        let HeatmapMessage::Compressed(c) =
            heatmap_message(header.clone(), 3, 2, HeatmapData::Png(png.clone()))
        else {
            panic!("not compressed");
        };
        assert_eq!(
            (c.format.as_str(), c.data, c.header),
            (PNG_MONO8_FORMAT, png, header)
        );
    }

    #[test]
    fn answers_copy_the_header_and_every_error_is_an_outcome() {
        let header = Header {
            frame_id: "camera".into(),
            ..Header::default()
        };
        let heatmap = Heatmap {
            width: 64,
            height: 48,
            threshold: 0.5,
            scale: (10.0, 10.0),
            data: HeatmapData::Raw(vec![]),
            peak: (5, 6),
            bbox: Some([2, 3, 9, 7]),
            coverage: 0.25,
        };
        let p = Prediction {
            model_name: "sea-tiny".into(),
            model_version: "0.3.0".into(),
            width: 640,
            height: 480,
            predictions: vec![PairPrediction {
                rank: 1,
                action: "cut_with".into(),
                object: "knife".into(),
                caption: "I will cut with the knife".into(),
                score: 0.9,
                action_score: 0.8,
                object_score: 0.95,
                known_pair: true,
                heatmap: Some(heatmap),
            }],
            query: None,
            batch_size: 1,
            timing: Timing::default(),
        };
        let a = affordances(header.clone(), ("sea-tiny", "0.3.0"), Ok(p));
        assert_eq!(
            (a.header.frame_id.as_str(), a.outcome),
            ("camera", outcome::OK)
        );
        let i = &a.intentions[0];
        assert!(i.has_heatmap);
        assert_eq!((i.peak_x, i.peak_y), (5, 6));
        assert_eq!(
            (
                i.bbox.x_offset,
                i.bbox.y_offset,
                i.bbox.width,
                i.bbox.height
            ),
            (2, 3, 8, 5)
        );
        for (e, want) in [
            (
                SeaError::Stale {
                    age_ms: 90,
                    max_age_ms: 50,
                },
                outcome::STALE,
            ),
            (SeaError::Superseded, outcome::SUPERSEDED),
            (SeaError::BadImage("truncated".into()), outcome::ERROR),
        ] {
            let code = e.code();
            let a = affordances(header.clone(), ("sea-tiny", "0.3.0"), Err(e));
            assert_eq!((a.outcome, a.error_code.as_str()), (want, code));
            assert_eq!(a.header, header);
            assert!(a.intentions.is_empty());
            assert_eq!(a.model_name, "sea-tiny");
        }
    }

    #[test]
    fn classifications_name_known_pairs_by_their_index_in_the_models_labels() {
        let pair = |action: &str, object: &str| PairInfo {
            action: action.into(),
            object: object.into(),
            caption: format!("I will {action} the {object}"),
        };
        let pairs = [
            pair("beat", "drum"),
            pair("cut_with", "knife"),
            pair("hold", "knife"),
        ];
        let stamp = Time { sec: 5, nanosec: 6 };
        let labels = Labels::new(("sea-tiny", "0.4.0"), &pairs, stamp);
        let names: Vec<_> = labels
            .info
            .class_map
            .iter()
            .map(|c| (c.class_id, c.class_name.as_str()))
            .collect();
        assert_eq!(
            names,
            [(0, "beat drum"), (1, "cut_with knife"), (2, "hold knife")]
        );
        assert_eq!(
            (labels.info.header.stamp, labels.info.threshold),
            (stamp, 0.0)
        );
        let intention = |action: &str, object: &str, score: f64| Intention {
            action: action.into(),
            object: object.into(),
            score,
            ..Intention::default()
        };
        let answer = Affordances {
            header: Header {
                stamp,
                frame_id: "camera".into(),
            },
            intentions: vec![
                intention("hold", "knife", 0.5),
                intention("beat", "knife", 0.25), // composed from the heads: no class
                intention("cut_with", "knife", 0.125),
            ],
            ..Affordances::default()
        };
        let c = labels.classification(&answer);
        assert_eq!(c.header, answer.header);
        let got: Vec<_> = c
            .results
            .iter()
            .map(|h| (h.class_id.as_str(), h.score))
            .collect();
        assert_eq!(got, [("2", 0.5), ("1", 0.125)]);
    }
}
