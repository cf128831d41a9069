//! JPEGs decoded at a DCT scale (src/imaging/jpeg.rs) against the full decode: the model's
//! input stays within a stated distance, the displayed size and EXIF orientation are those of
//! the full image, and what libjpeg-turbo declines (CMYK) still decodes.
//!
//! The bound is for a synthetic worst case (sharp blocks + per-pixel noise: max 7 levels of
//! 255, mean 0.9); real photographs at 720p and 1080p measured max 4–7, p99 1–3, mean
//! 0.2–0.34 levels, with the same top-5 pairs (docs/benchmarks.md).

use crate::common;

use fast_image_resize::Resizer;
use image::{Rgb, RgbImage};
use sea_serve::imaging::{self, ImageLimits, Preprocess};

const LIMITS: ImageLimits = ImageLimits {
    max_pixels: 40_000_000,
    max_dimension: 16_384,
};

fn spec(side: u32) -> Preprocess {
    Preprocess {
        width: side,
        height: side,
        resize: "bilinear".into(),
        keep_aspect: false,
        mean: [0.485, 0.456, 0.406],
        std: [0.229, 0.224, 0.225],
        channel_order: "rgb".into(),
        layout: "nchw".into(),
        scale: 1.0 / 255.0,
    }
}

/// A hard case for scaled decoding: a gradient, sharp-edged blocks every 40 pixels and
/// per-pixel noise (a photograph has less energy at the highest frequencies).
fn texture(w: u32, h: u32) -> RgbImage {
    let mut state = 0x2545_f491_u32;
    RgbImage::from_fn(w, h, |x, y| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let noise = (state % 48) as i32 - 24;
        let block = if (x / 40 + y / 40) % 2 == 0 { 70 } else { -70 };
        let c = |base: u32| (base as i32 + block + noise).clamp(0, 255) as u8;
        Rgb([c(x * 255 / w), c(y * 255 / h), c(128)])
    })
}

/// (max, mean) distance in 8-bit levels between two normalised tensors.
fn levels(a: &[f32], b: &[f32]) -> (f32, f32) {
    let d: Vec<f32> = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() * 255.0 * 0.229)
        .collect();
    let max = d.iter().copied().fold(0.0, f32::max);
    (max, d.iter().sum::<f32>() / d.len() as f32)
}

fn full_path(bytes: &[u8], spec: &Preprocess) -> Vec<f32> {
    let img = imaging::decode(bytes, LIMITS).unwrap();
    let mut t = Vec::new();
    imaging::to_tensor(&img, spec, &mut Resizer::new(), &mut t).unwrap();
    t
}

#[test]
fn scaled_decode_stays_near_the_full_decode() {
    for (progressive, side) in [(false, 128), (true, 128), (false, 224)] {
        let bytes = common::jpeg(&texture(1920, 1080), progressive, false, None);
        let spec = spec(side);
        let pre = imaging::preprocess(&bytes, LIMITS, &spec).unwrap();
        assert_eq!(
            (pre.width, pre.height),
            (1920, 1080),
            "the displayed size is the full one"
        );
        let (max, mean) = levels(&pre.tensor, &full_path(&bytes, &spec));
        eprintln!("progressive={progressive} side={side}: max {max:.2} levels, mean {mean:.3}");
        assert!(max <= 8.0 && mean <= 1.0, "max {max} mean {mean} levels");
    }
}

#[test]
fn orientation_applies_to_the_scaled_decode() {
    let bytes = common::jpeg(&texture(1920, 1080), false, false, Some(6));
    let spec = spec(128);
    let pre = imaging::preprocess(&bytes, LIMITS, &spec).unwrap();
    assert_eq!((pre.width, pre.height), (1080, 1920));
    let (max, mean) = levels(&pre.tensor, &full_path(&bytes, &spec));
    assert!(max <= 8.0 && mean <= 1.0, "max {max} mean {mean} levels");
}

#[test]
fn cmyk_decodes_through_the_pure_rust_decoder() {
    let img = texture(1920, 1080);
    let bytes = common::jpeg(&img, false, true, None);
    let spec = spec(128);
    let pre = imaging::preprocess(&bytes, LIMITS, &spec).unwrap();
    assert_eq!((pre.width, pre.height), (1920, 1080));
    let (max, _) = levels(&pre.tensor, &full_path(&bytes, &spec));
    assert_eq!(
        max, 0.0,
        "CMYK is decoded in full by one decoder on both paths"
    );
}
