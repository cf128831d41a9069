//! 8-bit grayscale PNG of a heatmap, written row by row as [`super::render`] produces it (no
//! intermediate image).
//!
//! An image-size heatmap is a bilinear upsampling of a small grid, so along a row its 8-bit
//! values climb in long, even steps. The `Sub` row filter turns those steps into residuals
//! that are mostly 0 with sparse 1s (or 255s), and deflate at level 1 (zlib-rs, whose fast
//! path finds the previous rows' matches) packs those tightly: the size no longer grows with
//! how much of the image lies above β. Measured on a 1920×1080 map with 79 % above β (one
//! core of the build machine; docs/benchmarks.md, "Answer cost"): no filter with fdeflate (the
//! previous choice) 2.07 MB; `Sub` with fdeflate 330 KB in 4.0 ms; `Sub` with level-1 zlib
//! 110 KB in 2.7 ms; `Up` and `Paeth` were larger and slower at either, and level 2 took
//! 1.6× as long for 28 % less. Below [`SMALL`] pixels fdeflate takes over:
//! zlib's quarter-megabyte of state costs more than such a map's whole encoding (an 8×8 grid
//! map: 0.026 ms with zlib, 0.003 ms with fdeflate).

use std::io::Write;

use png::{BitDepth, ColorType, DeflateCompression, Encoder, Filter};

/// Maps of fewer pixels than this are deflated by fdeflate, larger ones by zlib at level 1
/// (measured: fdeflate is faster up to ~320×240, zlib from 640×480 on).
const SMALL: u32 = 1 << 18;

/// A `width`×`height` grayscale PNG whose rows `rows` writes, top to bottom, through the
/// function it is given (each call one row of `width` bytes; exactly `height` calls).
pub fn gray(width: u32, height: u32, rows: impl FnOnce(&mut dyn FnMut(&[u8]))) -> Vec<u8> {
    let mut file = Vec::new();
    let mut encoder = Encoder::new(&mut file, width, height);
    encoder.set_color(ColorType::Grayscale);
    encoder.set_depth(BitDepth::Eight);
    encoder.set_filter(Filter::Sub);
    encoder.set_deflate_compression(if width.saturating_mul(height) < SMALL {
        DeflateCompression::FdeflateUltraFast
    } else {
        DeflateCompression::Level(1)
    });
    // Writes to memory cannot fail; a header, rows and an end are valid for any non-empty
    // size (a heatmap's size is at least 1×1), so the only failure left is a caller that
    // writes a row of the wrong width or the wrong number of rows: a bug, not an input.
    let mut writer = encoder.write_header().expect("PNG header");
    let mut stream = writer.stream_writer().expect("PNG stream");
    rows(&mut |row: &[u8]| {
        debug_assert_eq!(row.len(), width as usize);
        stream
            .write_all(row)
            .expect("a PNG row of the declared width");
    });
    stream.finish().expect("every row of the PNG written");
    writer.finish().expect("PNG end");
    file
}
