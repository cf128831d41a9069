//! Image bytes → the model's input tensor: decode (size-checked before any pixel is
//! decoded), EXIF orientation, RGB, SIMD bilinear resize (`fast_image_resize`, the same
//! antialiased filter as PIL's BILINEAR used in training), normalisation to NCHW floats.

use std::io::Cursor;

use fast_image_resize::images::Image as FirImage;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::{DynamicImage, ImageDecoder, ImageReader};

use crate::error::{Result, SeaError};
use serde::{Deserialize, Serialize};

/// How an image becomes the model's input tensor (the manifest's `preprocess`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Preprocess {
    pub width: u32,
    pub height: u32,
    pub resize: String,
    #[serde(default)]
    pub keep_aspect: bool,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub channel_order: String,
    pub layout: String,
    pub scale: f32,
}

/// Limits checked on the declared image header, before decoding.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub max_pixels: u64,
    pub max_dimension: u32,
}

/// Decodes `bytes` into an upright 8-bit RGB image (EXIF orientation applied).
pub fn decode(bytes: &[u8], limits: ImageLimits) -> Result<DynamicImage> {
    if bytes.is_empty() {
        return Err(SeaError::BadImage(
            "empty image: the request carried no image bytes".into(),
        ));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| SeaError::BadImage(format!("cannot read image: {e}")))?;
    match reader.format() {
        None => {
            return Err(SeaError::BadImage(
                "not an image: expected JPEG, PNG, WebP, BMP, TIFF or GIF bytes".into(),
            ));
        }
        // The JPEG decoder pads a cut-off stream with grey instead of failing; an end-of-image
        // marker (which cannot occur inside byte-stuffed entropy data) near the end tells.
        Some(image::ImageFormat::Jpeg) if !has_jpeg_eoi(bytes) => {
            return Err(SeaError::BadImage(
                "truncated JPEG: no end-of-image marker".into(),
            ));
        }
        _ => {}
    }
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| SeaError::BadImage(format!("cannot decode image: {e}")))?;
    let (w, h) = decoder.dimensions();
    check_size(w, h, limits)?;
    let mut lim = image::Limits::default();
    lim.max_image_width = Some(limits.max_dimension);
    lim.max_image_height = Some(limits.max_dimension);
    // Decoded bytes: up to 16-bit RGBA per pixel, plus decoder working memory.
    lim.max_alloc = Some(limits.max_pixels.saturating_mul(8).saturating_add(64 << 20));
    decoder
        .set_limits(lim)
        .map_err(|e| SeaError::TooLarge(format!("image exceeds limits: {e}")))?;
    let orientation = decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img = DynamicImage::from_decoder(decoder)
        .map_err(|e| SeaError::BadImage(format!("cannot decode image: {e}")))?;
    img.apply_orientation(orientation);
    Ok(DynamicImage::ImageRgb8(img.into_rgb8()))
}

/// The image's size within the limits, checked before any pixel is decoded.
fn check_size(w: u32, h: u32, limits: ImageLimits) -> Result<()> {
    if w == 0 || h == 0 {
        return Err(SeaError::BadImage(format!("image has zero size ({w}x{h})")));
    }
    if w > limits.max_dimension
        || h > limits.max_dimension
        || u64::from(w) * u64::from(h) > limits.max_pixels
    {
        return Err(SeaError::TooLarge(format!(
            "image is {w}x{h}; the limits are {} pixels and {} per side",
            limits.max_pixels, limits.max_dimension
        )));
    }
    Ok(())
}

fn has_jpeg_eoi(bytes: &[u8]) -> bool {
    let tail = &bytes[bytes.len().saturating_sub(4096)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

/// Resizes with the manifest's filter and writes normalised NCHW floats into `out`
/// (3·H·W long, reused by the caller to avoid per-request allocation where it can).
pub fn to_tensor(
    img: &DynamicImage,
    spec: &Preprocess,
    resizer: &mut Resizer,
    out: &mut Vec<f32>,
) -> Result<()> {
    let (tw, th) = (spec.width, spec.height);
    let converted;
    let src = match img {
        DynamicImage::ImageRgb8(_) => img,
        other => {
            converted = DynamicImage::ImageRgb8(other.to_rgb8());
            &converted
        }
    };
    let mut dst = FirImage::new(tw, th, PixelType::U8x3);
    let opts = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    resizer
        .resize(src, &mut dst, &opts)
        .map_err(SeaError::internal)?;
    let plane = (tw * th) as usize;
    out.clear();
    out.resize(3 * plane, 0.0);
    let mut lut = [[0f32; 256]; 3];
    for (c, table) in lut.iter_mut().enumerate() {
        for (v, slot) in table.iter_mut().enumerate() {
            *slot = (v as f32 * spec.scale - spec.mean[c]) / spec.std[c];
        }
    }
    for (i, px) in dst.buffer().chunks_exact(3).enumerate() {
        out[i] = lut[0][px[0] as usize];
        out[plane + i] = lut[1][px[1] as usize];
        out[2 * plane + i] = lut[2][px[2] as usize];
    }
    Ok(())
}

/// A decoded, preprocessed image: the model input and the displayed size.
#[derive(Debug)]
pub struct Preprocessed {
    pub tensor: Vec<f32>,
    pub width: u32,
    pub height: u32,
}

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

/// What a request carries: encoded bytes (JPEG, PNG, ...) or a raw frame.
#[derive(Debug, Clone)]
pub enum ImageInput {
    Encoded(bytes::Bytes),
    Raw(RawImage),
}

impl From<bytes::Bytes> for ImageInput {
    fn from(b: bytes::Bytes) -> Self {
        ImageInput::Encoded(b)
    }
}

impl From<Vec<u8>> for ImageInput {
    fn from(b: Vec<u8>) -> Self {
        ImageInput::Encoded(b.into())
    }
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

/// The size an input declares (its header, or a raw frame's), read without decoding;
/// `None` when the header cannot be read (decoding then says why).
pub fn declared_size(input: &ImageInput) -> Option<(u32, u32)> {
    match input {
        ImageInput::Raw(raw) => Some((raw.width, raw.height)),
        ImageInput::Encoded(bytes) => ImageReader::new(Cursor::new(bytes))
            .with_guessed_format()
            .ok()?
            .into_dimensions()
            .ok(),
    }
}

/// Decoded (or converted) + to_tensor, for either kind of input.
pub fn preprocess_input(
    input: &ImageInput,
    limits: ImageLimits,
    spec: &Preprocess,
) -> Result<Preprocessed> {
    let img = match input {
        ImageInput::Encoded(bytes) => decode(bytes, limits)?,
        ImageInput::Raw(raw) => raw_to_rgb(raw, limits)?,
    };
    let mut tensor = Vec::new();
    to_tensor(&img, spec, &mut Resizer::new(), &mut tensor)?;
    Ok(Preprocessed {
        tensor,
        width: img.width(),
        height: img.height(),
    })
}

/// decode + to_tensor.
pub fn preprocess(
    bytes: &[u8],
    limits: ImageLimits,
    spec: &Preprocess,
) -> Result<(Preprocessed, DynamicImage)> {
    let img = decode(bytes, limits)?;
    let mut tensor = Vec::new();
    to_tensor(&img, spec, &mut Resizer::new(), &mut tensor)?;
    Ok((
        Preprocessed {
            tensor,
            width: img.width(),
            height: img.height(),
        },
        img,
    ))
}
