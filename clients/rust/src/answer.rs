//! What the server answers: ranked intentions, each with an optional heatmap of where on the
//! object the action happens, and the answer to a free-text query.

use std::time::Duration;

use ndarray::Array2;

use crate::Error;
use crate::options::HeatmapEncoding;
use crate::pb;

/// The answer about one image.
#[derive(Debug, Clone)]
pub struct Answer {
    /// The request's frame id (streams).
    pub frame_id: u64,
    pub model_name: String,
    pub model_version: String,
    /// The displayed image's size (after EXIF orientation).
    pub width: u32,
    pub height: u32,
    /// Best first.
    pub intentions: Vec<Intention>,
    /// The answer to [`crate::Options::text`].
    pub query: Option<Query>,
    pub timing: Timing,
    /// Images in the batch this one was computed in.
    pub batch_size: u32,
    /// The frame's capture time as sent, microseconds since the Unix epoch (0: none).
    pub capture_time_us: u64,
    /// Server clock, microseconds since the Unix epoch: frame read, answer made.
    pub received_time_us: u64,
    pub reply_time_us: u64,
}

/// One thing the robot may be about to do.
#[derive(Debug, Clone)]
pub struct Intention {
    pub rank: u32,
    /// AGD20K labels, e.g. `cut_with`, `knife`.
    pub action: String,
    pub object: String,
    /// "I will cut with the knife".
    pub caption: String,
    pub score: f64,
    pub action_score: f64,
    pub object_score: f64,
    /// Whether the model lists the pair ([`crate::Ranking::Heads`] may compose others).
    pub known_pair: bool,
    /// Where on the object, when requested for this rank.
    pub heatmap: Option<Heatmap>,
}

/// Where a free-text query happens, and the known captions nearest to it.
#[derive(Debug, Clone)]
pub struct Query {
    pub text: String,
    pub heatmap: Option<Heatmap>,
    pub nearest: Vec<NearestCaption>,
}

#[derive(Debug, Clone)]
pub struct NearestCaption {
    pub action: String,
    pub object: String,
    pub caption: String,
    /// Cosine of the text embeddings of the query and the caption.
    pub similarity: f32,
}

/// Server-side time per stage.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timing {
    pub queue: Duration,
    pub preprocess: Duration,
    pub inference: Duration,
    pub postprocess: Duration,
}

/// An affordance heatmap: values in [0, 1], 0 below the threshold β.
#[derive(Debug, Clone)]
pub struct Heatmap {
    pub width: u32,
    pub height: u32,
    /// β applied.
    pub threshold: f32,
    pub encoding: HeatmapEncoding,
    /// PNG bytes, uint8 levels or float32 little-endian values, per `encoding`.
    pub data: Vec<u8>,
    /// The pixel with the highest value (heatmap pixels).
    pub peak: Option<(u32, u32)>,
    /// Inclusive `[x0, y0, x1, y1]` of the non-zero region; `None` when all zero.
    pub bbox: Option<[u32; 4]>,
    /// Fraction of pixels that are non-zero.
    pub coverage: f32,
    /// Image pixels per heatmap pixel, horizontally and vertically.
    pub scale: (f32, f32),
}

impl Heatmap {
    /// The values, `height` rows of `width`, in [0, 1] (8-bit encodings in steps of 1/255).
    pub fn values(&self) -> Result<Array2<f32>, Error> {
        let shape = (self.height as usize, self.width as usize);
        let values: Vec<f32> = match self.encoding {
            HeatmapEncoding::RawF32 => {
                if self.data.len() != shape.0 * shape.1 * 4 {
                    return Err(self.size_error(4));
                }
                self.data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect()
            }
            _ => self
                .levels()?
                .into_raw()
                .into_iter()
                .map(|v| f32::from(v) / 255.0)
                .collect(),
        };
        Array2::from_shape_vec(shape, values).map_err(|e| Error::Heatmap(e.to_string()))
    }

    /// The map as an 8-bit grayscale image (value × 255), e.g. to overlay on the frame.
    pub fn image(&self) -> Result<image::GrayImage, Error> {
        match self.encoding {
            HeatmapEncoding::RawF32 => {
                let values = self.values()?;
                let levels = values
                    .iter()
                    .map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
                    .collect();
                image::GrayImage::from_raw(self.width, self.height, levels)
                    .ok_or_else(|| self.size_error(4))
            }
            _ => self.levels(),
        }
    }

    /// The centre of heatmap pixel (x, y) in the image the request sent, in image pixels
    /// (half-pixel centres, as the server resizes maps; the identity at image size).
    pub fn to_image(&self, x: u32, y: u32) -> (f32, f32) {
        let centre = |v: u32, scale: f32| (v as f32 + 0.5) * scale - 0.5;
        (centre(x, self.scale.0), centre(y, self.scale.1))
    }

    /// The 8-bit levels of a PNG or U8 map.
    fn levels(&self) -> Result<image::GrayImage, Error> {
        match self.encoding {
            HeatmapEncoding::Png => {
                let img = image::load_from_memory_with_format(&self.data, image::ImageFormat::Png)
                    .map_err(|e| Error::Heatmap(e.to_string()))?;
                if (img.width(), img.height()) != (self.width, self.height) {
                    return Err(Error::Heatmap(format!(
                        "a {}x{} PNG for a {}x{} heatmap",
                        img.width(),
                        img.height(),
                        self.width,
                        self.height
                    )));
                }
                Ok(img.into_luma8())
            }
            HeatmapEncoding::U8 => {
                image::GrayImage::from_raw(self.width, self.height, self.data.clone())
                    .filter(|_| self.data.len() == self.width as usize * self.height as usize)
                    .ok_or_else(|| self.size_error(1))
            }
            HeatmapEncoding::RawF32 | HeatmapEncoding::None => Err(Error::Heatmap(format!(
                "no 8-bit levels in {:?}",
                self.encoding
            ))),
        }
    }

    fn size_error(&self, bytes_per_value: usize) -> Error {
        Error::Heatmap(format!(
            "{} bytes for {}x{} values of {bytes_per_value} byte(s)",
            self.data.len(),
            self.width,
            self.height
        ))
    }
}

/// A model version known to the server, and whether it serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelVersion {
    pub name: String,
    pub version: String,
    /// READY, LOADING, UNLOADING or UNAVAILABLE.
    pub state: String,
    /// Why it is not ready (empty when it is).
    pub reason: String,
}

/// The server's name, release and the APIs it speaks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    pub name: String,
    pub version: String,
    pub api_versions: Vec<String>,
}

impl From<pb::PredictResponse> for Answer {
    fn from(r: pb::PredictResponse) -> Answer {
        let t = r.timing.unwrap_or_default();
        let ms = |v: f64| Duration::from_secs_f64(v.max(0.0) / 1000.0);
        Answer {
            frame_id: r.frame_id,
            model_name: r.model_name,
            model_version: r.model_version,
            width: r.width,
            height: r.height,
            intentions: r.predictions.into_iter().map(Intention::from).collect(),
            query: r.query.map(|q| Query {
                text: q.text,
                heatmap: q.heatmap.map(Heatmap::from),
                nearest: q
                    .nearest
                    .into_iter()
                    .map(|n| NearestCaption {
                        action: n.action,
                        object: n.object,
                        caption: n.caption,
                        similarity: n.similarity,
                    })
                    .collect(),
            }),
            timing: Timing {
                queue: ms(t.queue_ms),
                preprocess: ms(t.preprocess_ms),
                inference: ms(t.inference_ms),
                postprocess: ms(t.postprocess_ms),
            },
            batch_size: r.batch_size,
            capture_time_us: r.capture_time_us,
            received_time_us: r.received_time_us,
            reply_time_us: r.reply_time_us,
        }
    }
}

impl From<pb::Intention> for Intention {
    fn from(p: pb::Intention) -> Intention {
        Intention {
            rank: p.rank,
            action: p.action,
            object: p.object,
            caption: p.caption,
            score: p.score,
            action_score: p.action_score,
            object_score: p.object_score,
            known_pair: p.known_pair,
            heatmap: p.heatmap.map(Heatmap::from),
        }
    }
}

impl From<pb::Heatmap> for Heatmap {
    fn from(h: pb::Heatmap) -> Heatmap {
        let encoding = match pb::HeatmapEncoding::try_from(h.encoding) {
            Ok(pb::HeatmapEncoding::RawF32) => HeatmapEncoding::RawF32,
            Ok(pb::HeatmapEncoding::U8) => HeatmapEncoding::U8,
            Ok(pb::HeatmapEncoding::None) => HeatmapEncoding::None,
            _ => HeatmapEncoding::Png,
        };
        Heatmap {
            width: h.width,
            height: h.height,
            threshold: h.threshold,
            encoding,
            data: h.data,
            peak: h.peak.map(|p| (p.x, p.y)),
            bbox: <[u32; 4]>::try_from(h.bbox.as_slice()).ok(),
            coverage: h.coverage,
            scale: (h.scale_x, h.scale_y),
        }
    }
}
