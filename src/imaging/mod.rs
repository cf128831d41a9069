//! Image bytes → the model's input tensor: decode (size-checked before any pixel is
//! decoded; JPEGs through libjpeg-turbo, scaled in the DCT when the model needs fewer
//! pixels), EXIF orientation, RGB, SIMD bilinear resize (`fast_image_resize`, the same
//! antialiased filter as PIL's BILINEAR used in training), normalisation to NCHW floats.

mod jpeg;
mod raw;

use std::io::Cursor;

use fast_image_resize::images::Image as FirImage;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::{DynamicImage, ImageDecoder, ImageReader};

use image::metadata::Orientation;

use crate::error::{Result, SeaError};
use serde::{Deserialize, Serialize};

pub use raw::{PIXEL_FORMATS, PixelFormat, RawImage, raw_to_rgb};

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

/// Decodes `bytes` into an upright 8-bit RGB image (EXIF orientation applied), in full.
pub fn decode(bytes: &[u8], limits: ImageLimits) -> Result<DynamicImage> {
    decode_for(bytes, limits, None).map(|d| d.image)
}

/// A decoded image and the size it is shown at: its full upright size, even where the
/// pixels are fewer because only `need` of them were asked for.
pub struct Decoded {
    pub image: DynamicImage,
    pub width: u32,
    pub height: u32,
}

/// Decodes `bytes` upright; with `need` (upright width, height), a JPEG is decoded at the
/// smallest DCT scale that keeps twice that many pixels (other formats decode in full).
pub fn decode_for(bytes: &[u8], limits: ImageLimits, need: Option<(u32, u32)>) -> Result<Decoded> {
    if bytes.is_empty() {
        return Err(SeaError::BadImage(
            "empty image: the request carried no image bytes".into(),
        ));
    }
    match decode_jpeg(bytes, limits, need) {
        Some(decoded) => Ok(decoded),
        None => decode_any(bytes, limits, need),
    }
}

/// A well-formed JPEG within the limits, its header read once ([`jpeg::scan`]) and its
/// pixels decoded by libjpeg-turbo. `None` for anything else, including every input that
/// is refused: the general path ([`decode_any`]) then decodes it or says why, exactly as it
/// always has.
fn decode_jpeg(bytes: &[u8], limits: ImageLimits, need: Option<(u32, u32)>) -> Option<Decoded> {
    let header = jpeg::scan(bytes)?;
    let (w, h) = (header.width, header.height);
    if !has_jpeg_eoi(bytes) || check_size(w, h, limits).is_err() {
        return None;
    }
    let need = need.map(|n| turned(n, header.orientation));
    let denom = need.map_or(1, |n| jpeg::scale_for((w, h), n));
    let rgb = jpeg::decode_rgb(bytes, (w, h), denom)
        .inspect_err(|why| tracing::debug!(%why, "libjpeg-turbo declined; general path"))
        .ok()?;
    Some(upright(
        DynamicImage::ImageRgb8(rgb),
        header.orientation,
        (w, h),
    ))
}

/// Any supported format, through the `image` crate's headers (and, for a JPEG,
/// libjpeg-turbo's pixels where it takes them, else the pure-Rust decoder's).
fn decode_any(bytes: &[u8], limits: ImageLimits, need: Option<(u32, u32)>) -> Result<Decoded> {
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| SeaError::BadImage(format!("cannot read image: {e}")))?;
    let is_jpeg = match reader.format() {
        None => {
            return Err(SeaError::BadImage(
                "not an image: expected JPEG, PNG, WebP, BMP, TIFF or GIF bytes".into(),
            ));
        }
        // The JPEG decoders pad a cut-off stream with grey instead of failing; an end-of-image
        // marker (which cannot occur inside byte-stuffed entropy data) near the end tells.
        Some(image::ImageFormat::Jpeg) if !has_jpeg_eoi(bytes) => {
            return Err(SeaError::BadImage(
                "truncated JPEG: no end-of-image marker".into(),
            ));
        }
        Some(format) => format == image::ImageFormat::Jpeg,
    };
    let mut decoder = contained(|| {
        reader
            .into_decoder()
            .map_err(|e| SeaError::BadImage(format!("cannot decode image: {e}")))
    })?;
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
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    let turbo = if is_jpeg {
        let need = need.map(|n| turned(n, orientation));
        let denom = need.map_or(1, |n| jpeg::scale_for((w, h), n));
        jpeg::decode_rgb(bytes, (w, h), denom)
            .inspect_err(|why| tracing::debug!(%why, "libjpeg-turbo declined; pure-Rust decoder"))
            .ok()
    } else {
        None
    };
    let image = match turbo {
        Some(rgb) => DynamicImage::ImageRgb8(rgb),
        None => contained(|| {
            DynamicImage::from_decoder(decoder)
                .map_err(|e| SeaError::BadImage(format!("cannot decode image: {e}")))
        })?,
    };
    Ok(upright(image, orientation, (w, h)))
}

/// Whether `orientation` swaps width and height.
fn turns(orientation: Orientation) -> bool {
    matches!(
        orientation,
        Orientation::Rotate90
            | Orientation::Rotate270
            | Orientation::Rotate90FlipH
            | Orientation::Rotate270FlipH
    )
}

/// A size with width and height swapped where `orientation` turns the image: the stored
/// size of an upright one, and the upright size of a stored one.
fn turned((w, h): (u32, u32), orientation: Orientation) -> (u32, u32) {
    if turns(orientation) { (h, w) } else { (w, h) }
}

/// The decoded pixels of a `size` (stored) image, turned upright, as 8-bit RGB.
fn upright(mut image: DynamicImage, orientation: Orientation, size: (u32, u32)) -> Decoded {
    image.apply_orientation(orientation);
    let (width, height) = turned(size, orientation);
    Decoded {
        image: DynamicImage::ImageRgb8(image.into_rgb8()),
        width,
        height,
    }
}

/// Runs a third-party decoder so that a panic on malformed data is a bad image, not a failed
/// request: fuzzing found png 0.18.1 indexing past a PLTE chunk whose length is not a
/// multiple of 3 (fuzz/regressions/image/png_plte_length).
fn contained<T>(decode: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(decode)).unwrap_or_else(|_| {
        Err(SeaError::BadImage(
            "cannot decode image: the decoder failed on malformed data".into(),
        ))
    })
}

/// The image's size within the limits, checked before any pixel is decoded.
pub(crate) fn check_size(w: u32, h: u32, limits: ImageLimits) -> Result<()> {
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

/// What a request carries: encoded bytes (JPEG, PNG, ...) or a raw frame.
#[derive(Debug, Clone)]
pub enum ImageInput {
    Encoded(bytes::Bytes),
    Raw(RawImage),
}

impl ImageInput {
    /// The bytes the request carries (the encoded file, or the frame's pixels).
    pub fn carried_bytes(&self) -> usize {
        match self {
            ImageInput::Encoded(bytes) => bytes.len(),
            ImageInput::Raw(raw) => raw.data.len(),
        }
    }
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

/// The size an input declares (its header, or a raw frame's), read without decoding;
/// `None` when the header cannot be read (decoding then says why).
pub fn declared_size(input: &ImageInput) -> Option<(u32, u32)> {
    match input {
        ImageInput::Raw(raw) => Some((raw.width, raw.height)),
        ImageInput::Encoded(bytes) => match jpeg::scan(bytes) {
            Some(header) => Some((header.width, header.height)),
            None => ImageReader::new(Cursor::new(bytes))
                .with_guessed_format()
                .ok()?
                .into_dimensions()
                .ok(),
        },
    }
}

/// Decoded (or converted) + to_tensor, for either kind of input: what every transport runs.
pub fn preprocess_input(
    input: &ImageInput,
    limits: ImageLimits,
    spec: &Preprocess,
) -> Result<Preprocessed> {
    match input {
        ImageInput::Encoded(bytes) => preprocess(bytes, limits, spec),
        ImageInput::Raw(raw) => {
            let image = raw_to_rgb(raw, limits)?;
            let (width, height) = (image.width(), image.height());
            tensor_of(
                Decoded {
                    image,
                    width,
                    height,
                },
                spec,
            )
        }
    }
}

/// Encoded bytes → the model's input, decoding no more pixels than it needs.
pub fn preprocess(bytes: &[u8], limits: ImageLimits, spec: &Preprocess) -> Result<Preprocessed> {
    let decoded = decode_for(bytes, limits, Some((spec.width, spec.height)))?;
    tensor_of(decoded, spec)
}

fn tensor_of(decoded: Decoded, spec: &Preprocess) -> Result<Preprocessed> {
    let mut tensor = Vec::new();
    to_tensor(&decoded.image, spec, &mut Resizer::new(), &mut tensor)?;
    Ok(Preprocessed {
        tensor,
        width: decoded.width,
        height: decoded.height,
    })
}
