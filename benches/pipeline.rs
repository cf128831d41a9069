//! Micro-benchmarks of the per-request CPU work outside ONNX Runtime:
//! decode + resize + normalise of a 640×480 JPEG, and heatmap postprocessing.
//!
//!     cargo bench --bench pipeline

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use fast_image_resize::Resizer;
use image::{Rgb, RgbImage};
use sea_serve::imaging::{self, ImageLimits};
use sea_serve::model::manifest::Manifest;
use sea_serve::postprocess as pp;

/// The bench's request image: a synthetic scene of the bundle, upscaled to 640x480.
fn scene_from_golden() -> Vec<u8> {
    let img = image::open("models/sea-tiny/golden/case0.jpg")
        .expect("golden image")
        .to_rgb8();
    let img = image::imageops::resize(&img, 640, 480, image::imageops::FilterType::Triangle);
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(img.as_raw(), 640, 480, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    out
}

/// A worst case: high-frequency texture everywhere (many non-zero DCT coefficients).
fn scene_jpeg() -> Vec<u8> {
    let img = RgbImage::from_fn(640, 480, |x, y| {
        let v = ((x * 7 + y * 13) ^ (x * y)) as u8;
        Rgb([v, v.wrapping_mul(3), (x / 3) as u8])
    });
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(img.as_raw(), 640, 480, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    out
}

fn bench(c: &mut Criterion) {
    let manifest =
        Manifest::load(std::path::Path::new("models/sea-tiny")).expect("models/sea-tiny");
    let spec = manifest.preprocess.clone();
    let jpeg = scene_jpeg();
    let limits = ImageLimits {
        max_pixels: 40_000_000,
        max_dimension: 16_384,
    };
    let scene = scene_from_golden();
    c.bench_function(
        "preprocess/scene_jpeg640x480_decode_resize_normalise",
        |b| {
            let mut resizer = Resizer::new();
            let mut out = Vec::new();
            b.iter(|| {
                let img = imaging::decode(black_box(&scene), limits).unwrap();
                imaging::to_tensor(&img, &spec, &mut resizer, &mut out).unwrap();
                black_box(&out);
            })
        },
    );
    c.bench_function(
        "preprocess/textured_jpeg640x480_decode_resize_normalise",
        |b| {
            let mut resizer = Resizer::new();
            let mut out = Vec::new();
            b.iter(|| {
                let img = imaging::decode(black_box(&jpeg), limits).unwrap();
                imaging::to_tensor(&img, &spec, &mut resizer, &mut out).unwrap();
                black_box(&out);
            })
        },
    );
    let img = imaging::decode(&jpeg, limits).unwrap();
    c.bench_function("preprocess/resize_normalise_only", |b| {
        let mut resizer = Resizer::new();
        let mut out = Vec::new();
        b.iter(|| imaging::to_tensor(black_box(&img), &spec, &mut resizer, &mut out).unwrap())
    });

    let (gh, gw, d) = (manifest.grid.height, manifest.grid.width, 64usize);
    let patches: Vec<f32> = (0..gh * gw * d)
        .map(|i| ((i * 31 % 97) as f32 / 97.0) - 0.5)
        .collect();
    let text = pp::unit(&(0..d).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>());
    c.bench_function(
        "postprocess/heatmap640x480_cosine_upsample_minmax_stats",
        |b| {
            b.iter(|| {
                let grid = pp::cosine_map(black_box(&patches), d, &text);
                let mut map = pp::upsample(&grid, gw, gh, 640, 480);
                pp::normalise_threshold(&mut map, 0.5);
                black_box(pp::stats(&map, 640));
            })
        },
    );
    let grid = pp::cosine_map(&patches, d, &text);
    let blob: Vec<f32> = (0..gw * gh)
        .map(|k| {
            let (x, y) = (
                (k % gw) as f32 - gw as f32 * 0.4,
                (k / gw) as f32 - gh as f32 * 0.6,
            );
            0.6 * (-(x * x + y * y) / 4.0).exp() - 0.1
        })
        .collect();
    // Lit over most of the frame (79 % above β = 0.3), as real photographs often give.
    let wide: Vec<f32> = (0..gw * gh)
        .map(|k| {
            let (x, y) = (
                (k % gw) as f32 - (gw as f32 - 1.0) / 2.0,
                (k / gw) as f32 - (gh as f32 - 1.0) / 2.0,
            );
            (-(x * x + y * y) / 30.0).exp()
        })
        .collect();
    for (w, h) in [(640usize, 480usize), (1920, 1080)] {
        c.bench_function(
            &format!("postprocess/heatmap{w}x{h}_separate_passes"),
            |b| {
                b.iter(|| {
                    let mut map = pp::upsample(black_box(&grid), gw, gh, w, h);
                    pp::normalise_threshold(&mut map, 0.5);
                    black_box(pp::stats(&map, w));
                })
            },
        );
        // `grid` is noise (β leaves scattered cells); `blob` is shaped like a heatmap;
        // `wide` is lit almost everywhere.
        for (kind, g, beta) in [
            ("", &grid, 0.5),
            ("_blob", &blob, 0.5),
            ("_wide", &wide, 0.3),
        ] {
            for (how, pixels) in [
                ("raw", pp::PixelsAs::Raw),
                ("u8", pp::PixelsAs::U8),
                ("png", pp::PixelsAs::Png),
            ] {
                c.bench_function(
                    &format!("postprocess/heatmap{w}x{h}_{how}_rendered{kind}"),
                    |b| b.iter(|| black_box(pp::render(black_box(g), gw, gh, w, h, beta, pixels))),
                );
            }
        }
    }
    photos(c, &spec, limits);
}

/// Real photographs at camera resolutions (`bench/photos.sh`, when fetched): decode +
/// resize + normalise, as served.
fn photos(c: &mut Criterion, spec: &sea_serve::imaging::Preprocess, limits: ImageLimits) {
    let Ok(dir) = std::fs::read_dir("target/bench-photos") else {
        eprintln!("no target/bench-photos: run bench/photos.sh for the photo benchmarks");
        return;
    };
    let mut files: Vec<_> = dir.filter_map(|e| Some(e.ok()?.path())).collect();
    files.sort();
    for path in files {
        let name = path
            .file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let bytes = std::fs::read(&path).expect("photo");
        c.bench_function(&format!("photo/{name}/preprocess"), |b| {
            b.iter(|| black_box(imaging::preprocess(black_box(&bytes), limits, spec).unwrap()))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
