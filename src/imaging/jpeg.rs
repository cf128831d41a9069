//! JPEG pixels through libjpeg-turbo (the `turbojpeg` crate, which builds it with SIMD from
//! the source it vendors): the same decoder, IDCT and chroma upsampling as PIL, which the
//! toolchain trains and evaluates with, and DCT-domain scaling, so a 1080p photograph for a
//! 128-pixel model is decoded at 480×270 instead of in full (docs/benchmarks.md).
//!
//! The size and EXIF orientation come from one walk over the header segments ([`scan`]),
//! so a JPEG is parsed once before libjpeg-turbo decodes it. Anything the walk or
//! libjpeg-turbo cannot take (CMYK, corrupt data, a header that disagrees) goes the general
//! way instead: the `image` crate's headers and its pure-Rust decoder, so every input that
//! decoded before still does and every error reads as before.

use image::RgbImage;
use image::metadata::Orientation;
use turbojpeg::{Colorspace, Decompressor, Image, PixelFormat, ScalingFactor};

/// What a JPEG's header segments say, read without decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub width: u32,
    pub height: u32,
    /// From the EXIF segment (the last one, as the `image` crate reads it); none: upright.
    pub orientation: Orientation,
}

/// Walks the segments from the start-of-image marker to the start of the scan: the frame's
/// size (SOF) and the EXIF orientation (APP1 `Exif`). `None` for anything but a well-formed
/// header with a non-empty frame, which the general path then explains. Hand-written because
/// the libraries at hand each parse more: libjpeg-turbo's header read reports no EXIF, and
/// the `image` crate's copies the file and builds the Huffman tables (three times: size,
/// decoder, orientation).
pub fn scan(bytes: &[u8]) -> Option<Header> {
    let mut at = 2;
    if bytes.get(..2)? != [0xFF, 0xD8] {
        return None;
    }
    let (mut size, mut exif) = (None, None);
    loop {
        if *bytes.get(at)? != 0xFF {
            return None;
        }
        while *bytes.get(at + 1)? == 0xFF {
            at += 1; // fill bytes
        }
        let marker = bytes[at + 1];
        let len = usize::from(u16::from_be_bytes([
            *bytes.get(at + 2)?,
            *bytes.get(at + 3)?,
        ]));
        if len < 2 {
            return None;
        }
        let body = bytes.get(at + 4..at + 2 + len)?;
        match marker {
            // Start of scan: the header is over.
            0xDA => break,
            // Frames: SOF0–SOF15 but DHT (C4), JPG (C8) and DAC (CC).
            0xC0..=0xCF if !matches!(marker, 0xC4 | 0xC8 | 0xCC) => {
                let h = u16::from_be_bytes([*body.get(1)?, *body.get(2)?]);
                let w = u16::from_be_bytes([*body.get(3)?, *body.get(4)?]);
                size = Some((u32::from(w), u32::from(h)));
            }
            0xE1 if body.starts_with(b"Exif\0\0") => exif = Some(&body[6..]),
            // Standalone markers have no length; none belongs before the scan.
            0x01 | 0xD0..=0xD9 => return None,
            _ => {}
        }
        at += 2 + len;
    }
    let (width, height) = size.filter(|&(w, h)| w > 0 && h > 0)?;
    Some(Header {
        width,
        height,
        orientation: exif
            .and_then(Orientation::from_exif_chunk)
            .unwrap_or(Orientation::NoTransforms),
    })
}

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

    /// SOI, an APP1 Exif segment with `orientation` (big-endian TIFF, one IFD entry), a
    /// 300×200 baseline frame header, and a start of scan.
    fn header_bytes(orientation: u16) -> Vec<u8> {
        let mut tiff = b"MM\0\x2a\0\0\0\x08\0\x01".to_vec();
        tiff.extend([0x01, 0x12, 0, 3, 0, 0, 0, 1]);
        tiff.extend(orientation.to_be_bytes());
        tiff.extend([0, 0, 0, 0, 0, 0]);
        let mut app1 = b"Exif\0\0".to_vec();
        app1.extend(tiff);
        let mut b = vec![0xFF, 0xD8, 0xFF, 0xE1];
        b.extend(((app1.len() + 2) as u16).to_be_bytes());
        b.extend(app1);
        b.extend([0xFF, 0xC0, 0, 11, 8, 0, 200, 1, 44, 1, 1, 0x11, 0]);
        b.extend([0xFF, 0xFF, 0xDA, 0, 8, 1, 1, 0, 0, 63, 0]);
        b
    }

    #[test]
    fn scan_reads_size_and_orientation() {
        let h = scan(&header_bytes(6)).unwrap();
        assert_eq!((h.width, h.height), (300, 200));
        assert_eq!(h.orientation, Orientation::Rotate90);
        assert_eq!(
            scan(&header_bytes(1)).unwrap().orientation,
            Orientation::NoTransforms
        );
    }

    #[test]
    fn scan_refuses_what_is_not_a_whole_header() {
        let good = header_bytes(1);
        for cut in 0..good.len() {
            assert_eq!(scan(&good[..cut]), None, "cut at {cut}");
        }
        let mut zero_width = good.clone();
        let sof = good.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        zero_width[sof + 7..sof + 9].fill(0);
        assert_eq!(scan(&zero_width), None);
        let mut short_len = good.clone();
        short_len[sof + 2..sof + 4].copy_from_slice(&[0, 1]);
        assert_eq!(scan(&short_len), None);
        assert_eq!(scan(b"\x89PNG\r\n\x1a\n"), None);
    }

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
