//! 8-bit grayscale PNG of a heatmap, written row by row as [`super::render`] produces it (no
//! intermediate image): in one stream ([`gray`]), or for large maps in strips deflated on
//! separate cores and joined ([`gray_strips`]; the pixels are the same, the deflate streams
//! lose only the matches that would reach back across a strip's first row).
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

/// Rows of one horizontal strip of a PNG, `Sub`-filtered and deflated as they come, through
/// a buffer of about [`PENDING`] bytes (no strip-sized buffer of filtered rows: large
/// allocations fault fresh pages on every request, measured; only the deflated bytes grow).
pub struct StripWriter {
    z: flate2::Compress,
    pending: Vec<u8>,
    deflated: Vec<u8>,
    adler: u32,
    len: usize,
}

/// Filtered bytes gathered before they go to deflate.
const PENDING: usize = 1 << 15;

/// A strip's filtered rows as raw deflate, ended by a sync flush (byte-aligned, so strips
/// concatenate into one stream, as pigz does) or, for the last strip, by the final block.
pub struct Strip {
    deflated: Vec<u8>,
    adler: u32,
    len: usize,
}

impl StripWriter {
    pub fn new() -> Self {
        StripWriter {
            z: flate2::Compress::new(flate2::Compression::new(1), false),
            pending: Vec::with_capacity(PENDING * 2),
            deflated: Vec::with_capacity(PENDING),
            adler: 1,
            len: 0,
        }
    }

    /// The next row (every row of a strip has the same width).
    pub fn row(&mut self, row: &[u8]) {
        let at = self.pending.len();
        self.pending.resize(at + 1 + row.len(), 0);
        let out = &mut self.pending[at..];
        out[0] = 1; // PNG filter type Sub: each byte less the one to its left
        if let Some(&first) = row.first() {
            out[1] = first;
            for ((o, &b), &a) in out[2..].iter_mut().zip(&row[1..]).zip(row) {
                *o = b.wrapping_sub(a);
            }
        }
        if self.pending.len() >= PENDING {
            self.compress(flate2::FlushCompress::None);
        }
    }

    /// What is pending, deflated with `flush`.
    fn compress(&mut self, flush: flate2::FlushCompress) {
        self.adler = zlib_rs::adler32::adler32(self.adler, &self.pending);
        self.len += self.pending.len();
        let start = self.z.total_in();
        loop {
            let done = (self.z.total_in() - start) as usize;
            self.deflated.reserve(PENDING);
            let status = self
                .z
                .compress_vec(&self.pending[done..], &mut self.deflated, flush)
                .expect("deflate of bytes in memory");
            let consumed = (self.z.total_in() - start) as usize == self.pending.len();
            let flushed = match flush {
                flate2::FlushCompress::Finish => status == flate2::Status::StreamEnd,
                // Output room left over: deflate had nothing more to write.
                _ => self.deflated.len() < self.deflated.capacity(),
            };
            if consumed && flushed {
                break;
            }
        }
        self.pending.clear();
    }

    /// The strip, ended for what follows it (`last`: nothing).
    pub fn finish(mut self, last: bool) -> Strip {
        self.compress(if last {
            flate2::FlushCompress::Finish
        } else {
            flate2::FlushCompress::Sync
        });
        Strip {
            deflated: self.deflated,
            adler: self.adler,
            len: self.len,
        }
    }
}

/// A `width`×`height` grayscale PNG from its strips, top to bottom (the last one written
/// with `last`): one zlib stream of their deflate streams, its checksum combined from
/// theirs.
pub fn gray_strips(width: u32, height: u32, strips: &[Strip]) -> Vec<u8> {
    // CMF 0x78: deflate with a 32 KiB window; FLG 0x01: "fastest", no dictionary, check bits.
    let mut zlib = vec![0x78, 0x01];
    let mut adler = 1;
    for s in strips {
        zlib.extend_from_slice(&s.deflated);
        adler = zlib_rs::adler32::adler32_combine(adler, s.adler, s.len as u64);
    }
    zlib.extend_from_slice(&adler.to_be_bytes());
    let mut file = Vec::with_capacity(zlib.len() + 64);
    let mut encoder = Encoder::new(&mut file, width, height);
    encoder.set_color(ColorType::Grayscale);
    encoder.set_depth(BitDepth::Eight);
    let mut writer = encoder.write_header().expect("PNG header");
    writer
        .write_chunk(png::chunk::IDAT, &zlib)
        .expect("PNG data in memory");
    writer.finish().expect("PNG end");
    file
}
