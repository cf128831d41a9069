//! JPEG pixels through libjpeg-turbo (the `turbojpeg` crate, which builds it with SIMD from
//! the source it vendors): the same decoder, IDCT and chroma upsampling as PIL, which the
//! toolchain trains and evaluates with, and DCT-domain scaling, so a 1080p photograph for a
//! 128-pixel model is decoded at 480×270 instead of in full (docs/benchmarks.md).
//!
//! Only the pixels come from here: headers, size limits and EXIF orientation are read by the
//! caller first, and anything libjpeg-turbo refuses or warns about (CMYK, corrupt data,
//! a header that disagrees) is decoded by the pure-Rust decoder instead, so every input that
//! decoded before still does and every error reads as before.

use image::RgbImage;
use turbojpeg::{Colorspace, Decompressor, Image, PixelFormat, ScalingFactor};

/// The DCT scale denominator (1, 2, 4 or 8) for a `size` image when `need` pixels per side
/// will be used: the smallest decode that keeps at least twice `need` on both sides. With
/// less than twice, the model's input moved by up to 20 of 255 levels at sharp edges; with
/// twice, by a few (tests/integration/golden.rs, docs/benchmarks.md).
pub fn scale_for(size: (u32, u32), need: (u32, u32)) -> u32 {
    [8, 4, 2]
        .into_iter()
        .find(|&d| size.0.div_ceil(d) >= 2 * need.0 && size.1.div_ceil(d) >= 2 * need.1)
        .unwrap_or(1)
}

/// Decodes `bytes` to 8-bit RGB at 1/`denom` of `size` (the size the caller checked against
/// the limits); an error says why libjpeg-turbo did not, for the log.
pub fn decode_rgb(bytes: &[u8], size: (u32, u32), denom: u32) -> Result<RgbImage, String> {
    let tj = |e: turbojpeg::Error| e.to_string();
    let mut decompressor = Decompressor::new().map_err(tj)?;
    let header = decompressor.read_header(bytes).map_err(tj)?;
    if (header.width, header.height) != (size.0 as usize, size.1 as usize) {
        return Err(format!(
            "header says {}x{}, the checked size is {}x{}",
            header.width, header.height, size.0, size.1
        ));
    }
    if matches!(header.colorspace, Colorspace::CMYK | Colorspace::YCCK) {
        return Err("CMYK / YCCK colour (converted by the pure-Rust decoder)".into());
    }
    let factor = ScalingFactor::new(1, denom as usize);
    decompressor.set_scaling_factor(factor).map_err(tj)?;
    let scaled = header.scaled(factor);
    let mut pixels = vec![0u8; scaled.width * scaled.height * 3];
    let image = Image {
        pixels: pixels.as_mut_slice(),
        width: scaled.width,
        pitch: scaled.width * 3,
        height: scaled.height,
        format: PixelFormat::RGB,
    };
    // Warnings (recoverable corrupt data) are errors here too: the fallback decides.
    decompressor.decompress(bytes, image).map_err(tj)?;
    RgbImage::from_raw(scaled.width as u32, scaled.height as u32, pixels)
        .ok_or_else(|| "decoded buffer has the wrong size".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_keeps_twice_the_model_side() {
        assert_eq!(scale_for((1920, 1080), (128, 128)), 4);
        assert_eq!(scale_for((1280, 720), (128, 128)), 2);
        assert_eq!(scale_for((640, 480), (128, 128)), 1);
        assert_eq!(scale_for((4032, 3024), (224, 224)), 4);
        assert_eq!(scale_for((8000, 6000), (128, 128)), 8);
        assert_eq!(scale_for((1920, 1080), (224, 224)), 2);
        assert_eq!(scale_for((300, 300), (224, 224)), 1);
    }
}
