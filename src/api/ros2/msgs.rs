//! The ROS 2 messages sea-serve reads (`sensor_msgs/msg/Image`, `CompressedImage`) and writes
//! (`sea_msgs/msg/Affordances` with its `Intention`s, defined in `ros/sea_msgs`; with
//! `--ros-classification`, `vision_msgs/msg/Classification` and `LabelInfo`), as serde
//! types whose field order is the CDR order, and their encoding: CDR little endian after the
//! 4-byte encapsulation header, as rmw_zenoh publishes it (`cdr-encoding` writes and reads
//! the body; the header is ours). Decoding never allocates more than the payload holds.

use byteorder::LittleEndian;
use serde::{Deserialize, Serialize};

use crate::error::SeaError;

/// The encapsulation header of little-endian plain CDR (`CDR_LE`).
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`: `step` is the row stride in bytes.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/CompressedImage` (image_transport's `<base>/compressed`): `format`
/// names the codec (`jpeg`, `png`, or image_transport's longer `rgb8; jpeg compressed bgr8`).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sea_msgs/msg/Intention`: one ranked intention and its heatmap's statistics.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Intention {
    pub rank: u32,
    pub action: String,
    pub object: String,
    pub caption: String,
    pub score: f64,
    pub action_score: f64,
    pub object_score: f64,
    pub known_pair: bool,
    pub has_heatmap: bool,
    pub peak_x: u32,
    pub peak_y: u32,
    pub bbox: RegionOfInterest,
    pub coverage: f32,
    pub scale_x: f32,
    pub scale_y: f32,
}

/// `sea_msgs/msg/Affordances`' `outcome` values.
pub mod outcome {
    pub const OK: u8 = 0;
    pub const STALE: u8 = 1;
    pub const SUPERSEDED: u8 = 2;
    pub const ERROR: u8 = 3;
}

/// `sea_msgs/msg/Affordances`: the answer to one frame.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Affordances {
    pub header: Header,
    pub model_name: String,
    pub model_version: String,
    pub outcome: u8,
    pub error_code: String,
    pub error_message: String,
    pub intentions: Vec<Intention>,
    pub image_width: u32,
    pub image_height: u32,
    pub queue_ms: f64,
    pub preprocess_ms: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
}

/// `vision_msgs/msg/ObjectHypothesis`: a class (by the id `LabelInfo` maps) and its score.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ObjectHypothesis {
    pub class_id: String,
    pub score: f64,
}

/// `vision_msgs/msg/Classification`: an image's classes, best first.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Classification {
    pub header: Header,
    pub results: Vec<ObjectHypothesis>,
}

/// `vision_msgs/msg/VisionClass`: one entry of a `LabelInfo`'s map.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct VisionClass {
    pub class_id: u16,
    pub class_name: String,
}

/// `vision_msgs/msg/LabelInfo`: the class names behind a pipeline's ids (latched).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LabelInfo {
    pub header: Header,
    pub class_map: Vec<VisionClass>,
    pub threshold: f32,
}

/// `sea_msgs/srv/Query`'s request: `image` or `compressed_image` (the other left empty),
/// an intent, and options.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct QueryRequest {
    pub image: Image,
    pub compressed_image: CompressedImage,
    pub action: String,
    pub object: String,
    pub text: String,
    pub top_k: u32,
    pub threshold: f32,
}

/// `sea_msgs/srv/Query`'s response.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct QueryResponse {
    pub affordances: Affordances,
}

/// `message` as a ROS 2 payload: the encapsulation header, then little-endian CDR (writing
/// into a `Vec` fails only for types CDR cannot express, none of the above).
pub fn encode<T: Serialize>(message: &T) -> Result<Vec<u8>, SeaError> {
    let mut out = CDR_LE.to_vec();
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, message).map_err(SeaError::internal)?;
    Ok(out)
}

/// A ROS 2 payload as `T`: little-endian CDR only (what rmw_zenoh sends on little-endian
/// machines); trailing bytes are ignored, as CDR allows padding there.
pub fn decode<'de, T: Deserialize<'de>>(payload: &'de [u8], what: &str) -> Result<T, SeaError> {
    let body = match payload {
        [0x00, 0x01, _, _, body @ ..] => body,
        [0x00, 0x00, _, _, ..] => {
            return Err(SeaError::BadRequest(format!(
                "{what}: big-endian CDR is not accepted (encapsulation 0x0000)"
            )));
        }
        [a, b, _, _, ..] => {
            return Err(SeaError::BadRequest(format!(
                "{what}: encapsulation 0x{a:02x}{b:02x} is not plain CDR"
            )));
        }
        _ => {
            return Err(SeaError::BadRequest(format!(
                "{what}: {} bytes, shorter than the CDR encapsulation header",
                payload.len()
            )));
        }
    };
    cdr_encoding::from_bytes::<T, LittleEndian>(body)
        .map(|(message, _)| message)
        .map_err(|e| SeaError::BadRequest(format!("{what}: not a valid message: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CDR bytes rosbags writes for the samples of `tests/python/ros2_wire.py`.
    fn fixture(name: &str) -> Vec<u8> {
        let wire: serde_json::Value =
            serde_json::from_str(include_str!("../../../tests/fixtures/ros2/wire.json")).unwrap();
        let hex = wire["messages"][name].as_str().expect(name);
        (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
            .collect()
    }

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 1_765_000_000,
                nanosec: 123_456_789,
            },
            frame_id: "camera_optical".into(),
        }
    }

    #[test]
    fn images_encode_and_decode_as_rosbags_does() {
        let image = Image {
            header: header(),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0..18).collect(),
        };
        let bytes = fixture("sensor_msgs/msg/Image");
        assert_eq!(encode(&image).unwrap(), bytes);
        assert_eq!(decode::<Image>(&bytes, "image").unwrap(), image);
        let compressed = CompressedImage {
            header: header(),
            format: "jpeg".into(),
            data: vec![0xFF, 0xD8, 0xFF, 0xD9],
        };
        let bytes = fixture("sensor_msgs/msg/CompressedImage");
        assert_eq!(encode(&compressed).unwrap(), bytes);
        assert_eq!(decode::<CompressedImage>(&bytes, "c").unwrap(), compressed);
    }

    #[test]
    fn affordances_encode_and_decode_as_rosbags_does_from_the_msg_files() {
        let a = Affordances {
            header: header(),
            model_name: "sea-tiny".into(),
            model_version: "0.3.0".into(),
            outcome: outcome::OK,
            error_code: String::new(),
            error_message: String::new(),
            intentions: vec![Intention {
                rank: 1,
                action: "cut_with".into(),
                object: "knife".into(),
                caption: "I will cut with the knife".into(),
                score: 0.75,
                action_score: 0.5,
                object_score: 0.875,
                known_pair: true,
                has_heatmap: true,
                peak_x: 10,
                peak_y: 20,
                bbox: RegionOfInterest {
                    x_offset: 4,
                    y_offset: 8,
                    height: 16,
                    width: 12,
                    do_rectify: false,
                },
                coverage: 0.25,
                scale_x: 2.0,
                scale_y: 1.5,
            }],
            image_width: 640,
            image_height: 480,
            queue_ms: 0.5,
            preprocess_ms: 1.25,
            inference_ms: 6.0,
            postprocess_ms: 0.75,
        };
        let bytes = fixture("sea_msgs/msg/Affordances");
        assert_eq!(encode(&a).unwrap(), bytes);
        assert_eq!(decode::<Affordances>(&bytes, "affordances").unwrap(), a);
        let response = QueryResponse { affordances: a };
        let bytes = fixture("sea_msgs/srv/Query_Response");
        assert_eq!(encode(&response).unwrap(), bytes);
        assert_eq!(decode::<QueryResponse>(&bytes, "query").unwrap(), response);
    }

    #[test]
    fn vision_msgs_encode_and_decode_as_rosbags_does() {
        let classification = Classification {
            header: header(),
            results: vec![
                ObjectHypothesis {
                    class_id: "7".into(),
                    score: 0.75,
                },
                ObjectHypothesis {
                    class_id: "12".into(),
                    score: 0.125,
                },
            ],
        };
        let bytes = fixture("vision_msgs/msg/Classification");
        assert_eq!(encode(&classification).unwrap(), bytes);
        assert_eq!(
            decode::<Classification>(&bytes, "classification").unwrap(),
            classification
        );
        let labels = LabelInfo {
            header: Header {
                stamp: Time {
                    sec: 1_765_000_000,
                    nanosec: 5,
                },
                frame_id: String::new(),
            },
            class_map: vec![
                VisionClass {
                    class_id: 0,
                    class_name: "beat drum".into(),
                },
                VisionClass {
                    class_id: 1,
                    class_name: "cut_with knife".into(),
                },
            ],
            threshold: 0.0,
        };
        let bytes = fixture("vision_msgs/msg/LabelInfo");
        assert_eq!(encode(&labels).unwrap(), bytes);
        assert_eq!(decode::<LabelInfo>(&bytes, "labels").unwrap(), labels);
    }

    #[test]
    fn query_requests_encode_and_decode_as_rosbags_does_from_the_srv_file() {
        let request = QueryRequest {
            image: Image {
                header: Header::default(),
                ..Image::default()
            },
            compressed_image: CompressedImage {
                header: header(),
                format: "jpeg".into(),
                data: vec![0xFF, 0xD8, 0xFF, 0xD9],
            },
            action: "pour".into(),
            object: String::new(),
            text: "hold the cup by its handle".into(),
            top_k: 3,
            threshold: -1.0,
        };
        let bytes = fixture("sea_msgs/srv/Query_Request");
        assert_eq!(encode(&request).unwrap(), bytes);
        assert_eq!(decode::<QueryRequest>(&bytes, "query").unwrap(), request);
    }

    #[test]
    fn bad_payloads_are_refused_by_name_without_allocating_what_they_claim() {
        let good = fixture("sensor_msgs/msg/Image");
        for (payload, says) in [
            (&good[..2], "shorter than the CDR encapsulation header"),
            (&[0, 0, 0, 0, 1, 2, 3, 4][..], "big-endian"),
            (&[0, 0x10, 0, 0][..], "not plain CDR"),
            (&good[..good.len() - 5], "not a valid message"),
        ] {
            let e = decode::<Image>(payload, "/camera/image_raw").unwrap_err();
            assert!(e.to_string().contains(says), "{e}");
            assert!(e.to_string().contains("/camera/image_raw"), "{e}");
        }
        // A data length of 4 GiB in a short payload: refused, not allocated.
        let mut huge = good.clone();
        let at = good.len() - 18 - 4;
        huge[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode::<Image>(&huge, "image").is_err());
    }
}
