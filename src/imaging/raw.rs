//! Raw camera frames (ROS `sensor_msgs/Image`-style buffers): their pixel formats, exact
//! size checks and conversion to RGB.

use image::DynamicImage;
use yuvutils_rs::{YuvPackedImage, YuvRange, YuvStandardMatrix};

use super::{ImageLimits, check_size};
use crate::error::{Result, SeaError};

/// Pixel layouts of raw camera frames, named as ROS `sensor_msgs/Image` encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
    /// `yuv422`: packed 4:2:2 in U Y V Y order (UYVY), two pixels per four bytes.
    Uyvy,
    /// `yuv422_yuy2`: packed 4:2:2 in Y U Y V order (YUY2 / YUYV).
    Yuyv,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
            PixelFormat::Mono8 => 1,
            PixelFormat::Uyvy | PixelFormat::Yuyv => 2,
        }
    }

    /// The name `FromStr` reads (ROS 2's encoding names).
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Bgr8 => "bgr8",
            PixelFormat::Rgba8 => "rgba8",
            PixelFormat::Bgra8 => "bgra8",
            PixelFormat::Mono8 => "mono8",
            PixelFormat::Uyvy => "yuv422",
            PixelFormat::Yuyv => "yuv422_yuy2",
        }
    }

    fn is_yuv(self) -> bool {
        matches!(self, PixelFormat::Uyvy | PixelFormat::Yuyv)
    }
}

/// The accepted `pixel_format` names, for error messages.
pub const PIXEL_FORMATS: &str = "rgb8, bgr8, rgba8, bgra8, mono8, yuv422 (UYVY) or yuv422_yuy2";

impl std::str::FromStr for PixelFormat {
    type Err = SeaError;

    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.trim() {
            "rgb8" => PixelFormat::Rgb8,
            "bgr8" => PixelFormat::Bgr8,
            "rgba8" => PixelFormat::Rgba8,
            "bgra8" => PixelFormat::Bgra8,
            "mono8" => PixelFormat::Mono8,
            "yuv422" => PixelFormat::Uyvy,
            "yuv422_yuy2" => PixelFormat::Yuyv,
            other => {
                return Err(SeaError::BadOptions(format!(
                    "pixel_format {other:?}: expected {PIXEL_FORMATS}"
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
    /// Bytes per row (0: packed, `width × bytes per pixel`).
    pub row_stride: u32,
    pub data: bytes::Bytes,
}

/// A raw frame as an RGB image, its sizes checked exactly (and against the limits) first.
/// YUV 4:2:2 is read as BT.601 limited range, as cv_bridge (OpenCV) reads these encodings.
pub fn raw_to_rgb(raw: &RawImage, limits: ImageLimits) -> Result<DynamicImage> {
    let (w, h) = (raw.width, raw.height);
    check_size(w, h, limits)?;
    let bpp = raw.format.bytes_per_pixel();
    let packed = u64::from(w) * u64::from(bpp);
    let stride = if raw.row_stride == 0 {
        packed
    } else {
        u64::from(raw.row_stride)
    };
    if stride < packed {
        return Err(SeaError::BadImage(format!(
            "row_stride {stride} is below width × bytes per pixel = {w} × {bpp} = {packed}"
        )));
    }
    let want = stride * u64::from(h);
    if raw.data.len() as u64 != want {
        return Err(SeaError::BadImage(format!(
            "raw frame holds {} bytes; row_stride × height = {stride} × {h} = {want}",
            raw.data.len()
        )));
    }
    if raw.format.is_yuv() {
        return yuv422_to_rgb(raw, stride as u32);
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
            PixelFormat::Uyvy | PixelFormat::Yuyv => unreachable!("converted above"),
        }
    }
    rgb_image(w, h, rgb)
}

/// Packed 4:2:2 (sizes already checked) to RGB, through `yuvutils-rs`.
fn yuv422_to_rgb(raw: &RawImage, stride: u32) -> Result<DynamicImage> {
    let (w, h) = (raw.width, raw.height);
    if w % 2 != 0 {
        return Err(SeaError::BadImage(format!(
            "width {w}: 4:2:2 frames pair pixels, so the width must be even"
        )));
    }
    let mut rgb = vec![0; 3 * (w as usize) * (h as usize)];
    let convert = match raw.format {
        PixelFormat::Uyvy => yuvutils_rs::uyvy422_to_rgb,
        _ => yuvutils_rs::yuyv422_to_rgb,
    };
    // Row by row: yuvutils-rs 0.8 wants exactly 2 × width × height bytes, so a padded
    // `row_stride` cannot be passed whole.
    let rows = raw.data.chunks_exact(stride as usize);
    for (row, out) in rows.zip(rgb.chunks_exact_mut(3 * w as usize)) {
        let packed = YuvPackedImage {
            yuy: &row[..2 * w as usize],
            yuy_stride: 2 * w,
            width: w,
            height: 1,
        };
        convert(
            &packed,
            out,
            3 * w,
            YuvRange::Limited,
            YuvStandardMatrix::Bt601,
        )
        .map_err(|e| SeaError::BadImage(format!("4:2:2 frame: {e}")))?;
    }
    rgb_image(w, h, rgb)
}

fn rgb_image(w: u32, h: u32, rgb: Vec<u8>) -> Result<DynamicImage> {
    let img = image::RgbImage::from_raw(w, h, rgb)
        .ok_or_else(|| SeaError::Internal("raw frame conversion lost pixels".into()))?;
    Ok(DynamicImage::ImageRgb8(img))
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: ImageLimits = ImageLimits {
        max_pixels: 1 << 20,
        max_dimension: 4096,
    };

    /// BT.601 limited range, from the standard's formula (not the converter's code).
    fn yuv(rgb: [u8; 3]) -> [u8; 3] {
        let [r, g, b] = rgb.map(|v| f64::from(v) / 255.0);
        let y = 16.0 + 65.481 * r + 128.553 * g + 24.966 * b;
        let u = 128.0 - 37.797 * r - 74.203 * g + 112.0 * b;
        let v = 128.0 + 112.0 * r - 93.786 * g - 18.214 * b;
        [y, u, v].map(|c| c.round() as u8)
    }

    fn frame(format: PixelFormat, w: u32, h: u32, stride: u32, colour: [u8; 3]) -> RawImage {
        let [y, u, v] = yuv(colour);
        let pair = match format {
            PixelFormat::Uyvy => [u, y, v, y],
            _ => [y, u, y, v],
        };
        let mut data = Vec::new();
        for _ in 0..h {
            let row: Vec<u8> = pair.iter().copied().cycle().take(2 * w as usize).collect();
            data.extend(&row);
            data.resize(data.len() + (stride - 2 * w) as usize, 0xAA);
        }
        RawImage {
            width: w,
            height: h,
            format,
            row_stride: stride,
            data: data.into(),
        }
    }

    #[test]
    fn yuv422_in_both_byte_orders_is_read_as_bt601_limited_range() {
        for format in [PixelFormat::Uyvy, PixelFormat::Yuyv] {
            for colour in [
                [200, 30, 40],
                [20, 180, 90],
                [128, 128, 128],
                [255, 255, 255],
            ] {
                // Rows padded past 2 × width: the padding is skipped.
                let img = raw_to_rgb(&frame(format, 6, 3, 16, colour), LIMITS)
                    .unwrap()
                    .to_rgb8();
                for p in img.pixels() {
                    for (got, want) in p.0.iter().zip(colour) {
                        assert!(got.abs_diff(want) <= 2, "{format:?} {colour:?}: {:?}", p.0);
                    }
                }
            }
        }
    }

    #[test]
    fn yuv422_sizes_are_checked_before_converting() {
        let odd = frame(PixelFormat::Uyvy, 5, 2, 10, [1, 2, 3]);
        let e = raw_to_rgb(&odd, LIMITS).unwrap_err().to_string();
        assert!(e.contains("even"), "{e}");
        let mut short = frame(PixelFormat::Yuyv, 4, 2, 8, [1, 2, 3]);
        short.row_stride = 6;
        let e = raw_to_rgb(&short, LIMITS).unwrap_err().to_string();
        assert!(e.contains("below width × bytes per pixel = 4 × 2"), "{e}");
        assert_eq!("yuv422".parse::<PixelFormat>().unwrap(), PixelFormat::Uyvy);
        assert_eq!(
            "yuv422_yuy2".parse::<PixelFormat>().unwrap(),
            PixelFormat::Yuyv
        );
    }
}
