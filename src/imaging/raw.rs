//! Raw camera frames (ROS `sensor_msgs/Image`-style buffers): their pixel formats, exact
//! size checks and conversion to RGB.

use image::DynamicImage;

use super::{ImageLimits, check_size};
use crate::error::{Result, SeaError};

/// Pixel layouts of raw camera frames (ROS `sensor_msgs/Image` encodings).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn channels(self) -> u32 {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
            PixelFormat::Mono8 => 1,
        }
    }
}

impl std::str::FromStr for PixelFormat {
    type Err = SeaError;

    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.trim() {
            "rgb8" => PixelFormat::Rgb8,
            "bgr8" => PixelFormat::Bgr8,
            "rgba8" => PixelFormat::Rgba8,
            "bgra8" => PixelFormat::Bgra8,
            "mono8" => PixelFormat::Mono8,
            other => {
                return Err(SeaError::BadOptions(format!(
                    "pixel_format {other:?}: expected rgb8, bgr8, rgba8, bgra8 or mono8"
                )));
            }
        })
    }
}

/// A raw frame: `height` rows of `row_stride` bytes, each starting with `width` pixels.
#[derive(Debug, Clone)]
pub struct RawImage {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Bytes per row (0: packed, `width × channels`).
    pub row_stride: u32,
    pub data: bytes::Bytes,
}

/// A raw frame as an RGB image, its sizes checked exactly (and against the limits) first.
pub fn raw_to_rgb(raw: &RawImage, limits: ImageLimits) -> Result<DynamicImage> {
    let (w, h) = (raw.width, raw.height);
    check_size(w, h, limits)?;
    let ch = raw.format.channels();
    let packed = u64::from(w) * u64::from(ch);
    let stride = if raw.row_stride == 0 {
        packed
    } else {
        u64::from(raw.row_stride)
    };
    if stride < packed {
        return Err(SeaError::BadImage(format!(
            "row_stride {stride} is below width × channels = {w} × {ch} = {packed}"
        )));
    }
    let want = stride * u64::from(h);
    if raw.data.len() as u64 != want {
        return Err(SeaError::BadImage(format!(
            "raw frame holds {} bytes; row_stride × height = {stride} × {h} = {want}",
            raw.data.len()
        )));
    }
    let mut rgb = Vec::with_capacity(3 * (w as usize) * (h as usize));
    for row in raw.data.chunks_exact(stride as usize) {
        let px = &row[..packed as usize];
        match raw.format {
            PixelFormat::Rgb8 => rgb.extend_from_slice(px),
            PixelFormat::Bgr8 => px
                .chunks_exact(3)
                .for_each(|p| rgb.extend([p[2], p[1], p[0]])),
            PixelFormat::Rgba8 => px
                .chunks_exact(4)
                .for_each(|p| rgb.extend_from_slice(&p[..3])),
            PixelFormat::Bgra8 => px
                .chunks_exact(4)
                .for_each(|p| rgb.extend([p[2], p[1], p[0]])),
            PixelFormat::Mono8 => px.iter().for_each(|&v| rgb.extend([v, v, v])),
        }
    }
    let img = image::RgbImage::from_raw(w, h, rgb)
        .ok_or_else(|| SeaError::Internal("raw frame conversion lost pixels".into()))?;
    Ok(DynamicImage::ImageRgb8(img))
}
