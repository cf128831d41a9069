//! Fuzz target: see `harness::image`. Its mutator is structure-aware for JPEG and PNG: three
//! mutations in four change the payload of one JPEG segment (or the entropy-coded data after
//! a scan header) or one PNG chunk and repair the length (and PNG's CRC) around it, so they
//! reach the decoders instead of failing the container checks; the rest, and every other
//! format, get libFuzzer's own byte mutations.
#![no_main]

#[path = "../harness.rs"]
mod harness;

use libfuzzer_sys::{fuzz_mutator, fuzz_target, fuzzer_mutate};

fuzz_target!(
    init: {
        // png 0.18.1 panics on a PLTE chunk whose length is not a multiple of 3; the server
        // contains decoder panics (`imaging::contained`, a 400), so let that one unwind to the
        // containment and keep fuzzing; every other panic aborts (a crash) as libFuzzer's does.
        let abort = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let known = info.location().is_some_and(|l| l.file().contains("/png-0.18.1/src/decoder/transform/palette.rs"));
            if !known {
                abort(info);
            }
        }));
    },
    |data: &[u8]| harness::image(data)
);

fuzz_mutator!(|data: &mut [u8], size: usize, max_size: usize, seed: u32| {
    if seed % 4 != 0
        && let Some(n) = mutate_piece(data, size, max_size, seed)
    {
        return n;
    }
    fuzzer_mutate(data, size, max_size)
});

/// A mutable piece of a container: its payload's range and what frames it.
struct Piece {
    start: usize,
    end: usize,
    frame: Frame,
}

enum Frame {
    /// A JPEG marker segment: a big-endian u16 length (payload + 2) just before `start`.
    JpegSegment,
    /// JPEG entropy-coded data: no length.
    JpegScan,
    /// A PNG chunk: u32 length 8 bytes before `start`, type 4 before, CRC after `end`.
    PngChunk,
}

fn pieces(d: &[u8]) -> Vec<Piece> {
    let mut out = Vec::new();
    if d.starts_with(&[0xFF, 0xD8]) {
        let mut at = 2;
        while at + 4 <= d.len() && d[at] == 0xFF {
            let marker = d[at + 1];
            if marker == 0xD9 {
                break;
            }
            let len = usize::from(u16::from_be_bytes([d[at + 2], d[at + 3]]));
            let end = at + 2 + len;
            if len < 2 || end > d.len() {
                break;
            }
            out.push(Piece {
                start: at + 4,
                end,
                frame: Frame::JpegSegment,
            });
            at = end;
            if marker == 0xDA {
                // Entropy-coded data up to the next marker that is neither stuffing nor RSTn.
                let mut e = at;
                while e + 1 < d.len()
                    && !(d[e] == 0xFF && d[e + 1] != 0 && !(0xD0..=0xD7).contains(&d[e + 1]))
                {
                    e += 1;
                }
                out.push(Piece {
                    start: at,
                    end: e,
                    frame: Frame::JpegScan,
                });
                at = e;
            }
        }
    } else if d.starts_with(b"\x89PNG\r\n\x1a\n") {
        let mut at = 8;
        while at + 12 <= d.len() {
            let len = u32::from_be_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]]) as usize;
            let end = at + 8 + len;
            if end + 4 > d.len() {
                break;
            }
            out.push(Piece {
                start: at + 8,
                end,
                frame: Frame::PngChunk,
            });
            at = end + 4;
        }
    }
    out
}

/// Mutates one piece's payload with libFuzzer's mutator and repairs its frame; `None` when
/// the input has no pieces or the result would not fit.
fn mutate_piece(data: &mut [u8], size: usize, max_size: usize, seed: u32) -> Option<usize> {
    let all = pieces(&data[..size]);
    let p = all.get((seed as usize / 4) % all.len().max(1))?;
    let old = p.end - p.start;
    let room = max_size.checked_sub(size - old)?;
    let mut payload = data[p.start..p.end].to_vec();
    let cap = room.min(2 * old + 64);
    payload.resize(cap, 0);
    let new = fuzzer_mutate(&mut payload, old, cap);
    payload.truncate(new);
    let mut out = Vec::with_capacity(size - old + new);
    match p.frame {
        Frame::JpegSegment => {
            let len = u16::try_from(new + 2).ok()?;
            out.extend_from_slice(&data[..p.start - 2]);
            out.extend_from_slice(&len.to_be_bytes());
            out.extend_from_slice(&payload);
        }
        Frame::JpegScan => {
            out.extend_from_slice(&data[..p.start]);
            out.extend_from_slice(&payload);
        }
        Frame::PngChunk => {
            let len = u32::try_from(new).ok()?;
            out.extend_from_slice(&data[..p.start - 8]);
            out.extend_from_slice(&len.to_be_bytes());
            let kind = &data[p.start - 4..p.start];
            out.extend_from_slice(kind);
            out.extend_from_slice(&payload);
            let mut crc = crc32fast::Hasher::new();
            crc.update(kind);
            crc.update(&payload);
            out.extend_from_slice(&crc.finalize().to_be_bytes());
        }
    }
    let rest = match p.frame {
        Frame::PngChunk => p.end + 4,
        _ => p.end,
    };
    out.extend_from_slice(&data[rest..size]);
    if out.len() > max_size {
        return None;
    }
    data[..out.len()].copy_from_slice(&out);
    Some(out.len())
}
