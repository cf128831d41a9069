//! Pure functions from model outputs to answers: pair scores, top-k, cosine maps, bilinear
//! upsampling, min-max normalisation, β threshold, peak / bbox / coverage, PNG encoding.
//! `models/sea/predict.py` is the reference these match (tested against golden outputs).

use std::io::Cursor;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use num_traits::Float;

/// `v / |v|` (zero vector stays zero).
pub fn unit(v: &[f32]) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter().map(|x| x / n).collect()
}

/// Softmax in f64.
pub fn softmax(logits: &[f32]) -> Vec<f64> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let e: Vec<f64> = logits.iter().map(|&x| (x as f64 - max).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| x / s).collect()
}

/// p(action)·p(object) for every valid (action, object) index pair, renormalised to sum
/// to 1.
pub fn pair_scores(
    action_probs: &[f64],
    object_probs: &[f64],
    pairs: impl IntoIterator<Item = (usize, usize)>,
) -> Vec<f64> {
    let raw: Vec<f64> = pairs
        .into_iter()
        .map(|(a, o)| action_probs[a] * object_probs[o])
        .collect();
    let total: f64 = raw.iter().sum();
    raw.into_iter()
        .map(|s| if total > 0.0 { s / total } else { 0.0 })
        .collect()
}

/// Indices of the `k` highest scores, ties broken by the lower index.
pub fn top_k(scores: &[f64], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    idx.truncate(k);
    idx
}

/// Cosine similarity of each patch (rows of `patches`, width `dim`) with a unit text embedding,
/// computed in `T`: f32 for the served maps, f64 for the scored ones (`eval`).
pub fn cosine_map<T: Float>(patches: &[f32], dim: usize, text_unit: &[f32]) -> Vec<T> {
    let of = |v: f32| T::from(v).unwrap_or_else(T::nan);
    patches
        .chunks_exact(dim)
        .map(|p| {
            let (mut dot, mut nn) = (T::zero(), T::zero());
            for (&a, &b) in p.iter().zip(text_unit) {
                let a = of(a);
                dot = dot + a * of(b);
                nn = nn + a * a;
            }
            dot / nn.sqrt().max(of(1e-12))
        })
        .collect()
}

/// Source index and weight of output coordinate `dst` (PyTorch bilinear, align_corners=False).
fn source<T: Float>(dst: usize, scale: T, len: usize) -> (usize, usize, T) {
    let of = |v: f64| T::from(v).unwrap_or_else(T::nan);
    let s = (scale * (of(dst as f64) + of(0.5)) - of(0.5)).max(T::zero());
    let i0 = s.to_usize().unwrap_or(0).min(len - 1);
    let i1 = if i0 < len - 1 { i0 + 1 } else { i0 };
    (i0, i1, s - of(i0 as f64))
}

/// Bilinear upsampling of a `gw`×`gh` grid to `w`×`h` with half-pixel centres and edge clamp,
/// in `T` (as PyTorch computes in the tensor's type). Hand-written because it must equal
/// PyTorch's `interpolate(align_corners=False)` (up to float rounding), which the model was
/// trained and tested with; image resizers differ at the borders.
pub fn upsample<T: Float>(grid: &[T], gw: usize, gh: usize, w: usize, h: usize) -> Vec<T> {
    let of = |v: usize| T::from(v).unwrap_or_else(T::nan);
    let ratio = |a: usize, b: usize| of(a) / of(b);
    let (sx, sy) = (ratio(gw, w), ratio(gh, h));
    let xs: Vec<(usize, usize, T)> = (0..w).map(|x| source(x, sx, gw)).collect();
    let one = T::one();
    let mut out = vec![T::zero(); w * h];
    let mut row = vec![T::zero(); gw];
    // Vertical pass on the small grid row first, then one lerp per output pixel (the
    // profile showed the per-pixel three-lerp form as the server's hottest function).
    for (y, out_row) in out.chunks_exact_mut(w).enumerate() {
        let (y0, y1, ly) = source(y, sy, gh);
        let (r0, r1) = (&grid[y0 * gw..(y0 + 1) * gw], &grid[y1 * gw..(y1 + 1) * gw]);
        for ((t, &a), &b) in row.iter_mut().zip(r0).zip(r1) {
            *t = (one - ly) * a + ly * b;
        }
        for (o, &(x0, x1, lx)) in out_row.iter_mut().zip(&xs) {
            *o = (one - lx) * row[x0] + lx * row[x1];
        }
    }
    out
}

/// Min-max normalisation (epsilon 1e-10), then values below `threshold` set to 0.
pub fn normalise_threshold(map: &mut [f32], threshold: f32) {
    let (lo, hi) = map
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let span = hi - lo + 1e-10;
    for v in map.iter_mut() {
        let n = (*v - lo) / span;
        *v = if n < threshold { 0.0 } else { n };
    }
}

/// Where the heatmap points: its maximum, the box around non-zero values, and their share.
#[derive(Debug, Clone, PartialEq)]
pub struct MapStats {
    pub peak: (u32, u32),
    /// [x0, y0, x1, y1], inclusive pixel coordinates; None when the map is all zero.
    pub bbox: Option<[u32; 4]>,
    pub coverage: f32,
}

/// Peak (first maximum in row-major order), bbox and coverage of a `w`-wide map.
pub fn stats(map: &[f32], w: usize) -> MapStats {
    let mut peak = (0usize, f32::NEG_INFINITY);
    let (mut x0, mut y0, mut x1, mut y1, mut n) = (usize::MAX, usize::MAX, 0, 0, 0usize);
    for (i, &v) in map.iter().enumerate() {
        if v > peak.1 {
            peak = (i, v);
        }
        if v > 0.0 {
            let (x, y) = (i % w, i / w);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
            n += 1;
        }
    }
    let bbox = (n > 0).then_some([x0 as u32, y0 as u32, x1 as u32, y1 as u32]);
    MapStats {
        peak: ((peak.0 % w) as u32, (peak.0 / w) as u32),
        bbox,
        coverage: if map.is_empty() {
            0.0
        } else {
            n as f32 / map.len() as f32
        },
    }
}

/// A rendered heatmap's pixels: the values, or their 8-bit quantisation (for PNG).
#[derive(Debug, Clone, PartialEq)]
pub enum MapPixels {
    Raw(Vec<f32>),
    Gray8(Vec<u8>),
}

/// The first and last index of each run of equal source cells: where a bilinear sample can
/// take its extreme values within the run (it is linear in the weight there).
fn run_ends(src: &[(usize, usize, f32)]) -> Vec<usize> {
    let mut ends = Vec::new();
    for i in 0..src.len() {
        let starts = i == 0 || src[i - 1].0 != src[i].0;
        let stops = i + 1 == src.len() || src[i + 1].0 != src[i].0;
        if starts || stops {
            ends.push(i);
        }
    }
    ends
}

/// The served heatmap of a `gw`×`gh` grid at `w`×`h` in one pass, without materialising
/// intermediate maps: bilinear upsampling with half-pixel centres (as [`upsample`]),
/// min-max normalisation over the *upsampled* values (their extremes are found exactly from
/// the grid: a bilinear sample is linear in each weight, so within a cell the extremes sit
/// at the cell's first and last samples on each axis), β, and the [`MapStats`]. With
/// `gray8` the pixels come out quantised for [`png_gray8`]. Equal to `upsample` +
/// [`normalise_threshold`] + [`stats`] up to float rounding (tested).
pub fn render(
    grid: &[f32],
    gw: usize,
    gh: usize,
    w: usize,
    h: usize,
    threshold: f32,
    gray8: bool,
) -> (MapPixels, MapStats) {
    let (sx, sy) = (gw as f32 / w as f32, gh as f32 / h as f32);
    let xs: Vec<(usize, usize, f32)> = (0..w).map(|x| source(x, sx, gw)).collect();
    let ys: Vec<(usize, usize, f32)> = (0..h).map(|y| source(y, sy, gh)).collect();
    // Each grid row upsampled horizontally once; an output row is then one lerp of two.
    let rows: Vec<f32> = grid
        .chunks_exact(gw)
        .flat_map(|g| {
            xs.iter()
                .map(|&(x0, x1, lx)| (1.0 - lx) * g[x0] + lx * g[x1])
        })
        .collect();
    let row = |y: usize, out: &mut [f32]| {
        let (y0, y1, ly) = ys[y];
        let (r0, r1) = (&rows[y0 * w..(y0 + 1) * w], &rows[y1 * w..(y1 + 1) * w]);
        for ((o, a), b) in out.iter_mut().zip(r0).zip(r1) {
            *o = (1.0 - ly) * a + ly * b;
        }
    };
    let mut buf = vec![0f32; w];
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    let x_ends = run_ends(&xs);
    for y in run_ends(&ys) {
        row(y, &mut buf);
        for &x in &x_ends {
            lo = lo.min(buf[x]);
            hi = hi.max(buf[x]);
        }
    }
    let span = hi - lo + 1e-10;
    let inv = 1.0 / span;
    // Below `cut` a sample normalises under β and is 0; a lerp of two samples below it stays
    // below it, so each output row is computed only between the first and last column where
    // either of its two grid rows reaches it (less a margin for float rounding). Heatmaps
    // are mostly below β: this skips most pixels, and rows with no such column entirely.
    let cut = lo + threshold * span - (1e-4 * span + 1e-6);
    let reach: Vec<Option<(usize, usize)>> = (0..gh)
        .map(|g| {
            let r = &rows[g * w..(g + 1) * w];
            Some((
                r.iter().position(|&v| v >= cut)?,
                r.iter().rposition(|&v| v >= cut)?,
            ))
        })
        .collect();
    let mut values = if gray8 { Vec::new() } else { vec![0f32; w * h] };
    let mut gray = if gray8 { vec![0u8; w * h] } else { Vec::new() };
    let mut acc = StatsAcc::default();
    for y in 0..h {
        let (y0, y1, _) = ys[y];
        let cols = match (reach[y0], reach[y1]) {
            (None, None) => None,
            (Some(a), None) | (None, Some(a)) => Some(a),
            (Some(a), Some(b)) => Some((a.0.min(b.0), a.1.max(b.1))),
        };
        let Some((x0, x1)) = cols else {
            acc.add_zero_row(y);
            continue;
        };
        row(y, &mut buf);
        let live = &mut buf[x0..=x1];
        for v in live.iter_mut() {
            let n = (*v - lo) * inv;
            *v = if n < threshold { 0.0 } else { n };
        }
        acc.add_row(live, x0, y, w);
        if gray8 {
            for (g, v) in gray[y * w + x0..=y * w + x1].iter_mut().zip(live.iter()) {
                *g = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        } else {
            values[y * w + x0..=y * w + x1].copy_from_slice(live);
        }
    }
    let pixels = if gray8 {
        MapPixels::Gray8(gray)
    } else {
        MapPixels::Raw(values)
    };
    (pixels, acc.finish(w, h))
}

/// [`MapStats`] gathered row by row.
#[derive(Default)]
struct StatsAcc {
    peak: Option<(usize, usize, f32)>,
    bbox: Option<[usize; 4]>,
    nonzero: usize,
}

impl StatsAcc {
    /// Columns `x0..x0 + live.len()` of row `y` (of `w`); the rest of the row is zero.
    fn add_row(&mut self, live: &[f32], x0: usize, y: usize, w: usize) {
        debug_assert!(x0 + live.len() <= w);
        // Separate passes: each one vectorises, a fused loop with branches did not.
        let max = live.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        // The first maximum in row-major order: if the row's maximum is 0, a zero left of
        // `live` comes first.
        if max <= 0.0 && x0 > 0 {
            self.add_zero_row(y);
        } else if self.peak.is_none_or(|(_, _, v)| max > v)
            && let Some(x) = live.iter().position(|&v| v == max)
        {
            self.peak = Some((x0 + x, y, max));
        }
        let n = live.iter().filter(|&&v| v > 0.0).count();
        if n == 0 {
            return;
        }
        self.nonzero += n;
        let first = x0 + live.iter().position(|&v| v > 0.0).unwrap_or(0);
        let last = x0 + live.iter().rposition(|&v| v > 0.0).unwrap_or(0);
        self.bbox = Some(match self.bbox {
            None => [first, y, last, y],
            Some([bx0, by0, bx1, _]) => [bx0.min(first), by0, bx1.max(last), y],
        });
    }

    /// A row of zeros.
    fn add_zero_row(&mut self, y: usize) {
        if self.peak.is_none_or(|(_, _, v)| 0.0 > v) {
            self.peak = Some((0, y, 0.0));
        }
    }

    fn finish(self, w: usize, h: usize) -> MapStats {
        let (px, py) = self.peak.map_or((0, 0), |(x, y, _)| (x, y));
        MapStats {
            peak: (px as u32, py as u32),
            bbox: self.bbox.map(|b| b.map(|v| v as u32)),
            coverage: if w * h == 0 {
                0.0
            } else {
                self.nonzero as f32 / (w * h) as f32
            },
        }
    }
}

/// 8-bit grayscale PNG of already quantised pixels ([`render`] with `gray8`). Fast
/// compression and no row filter: heatmaps are mostly zeros, so filters buy little size
/// and cost most of the encoding time.
pub fn png_gray8(px: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    // Encoding an in-memory buffer of the right length cannot fail.
    let _ = PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::NoFilter)
        .write_image(px, w, h, ExtendedColorType::L8);
    out.into_inner()
}

/// 8-bit grayscale PNG of a [0,1] map (value · 255, rounded). Fast compression: heatmaps
/// are mostly zeros, so it costs little size and saves most of the encoding time.
pub fn png_gray(map: &[f32], w: u32, h: u32) -> Vec<u8> {
    let px: Vec<u8> = map
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8) // round half up, without a libm call
        .collect();
    let mut out = Cursor::new(Vec::new());
    // Encoding an in-memory buffer of the right length cannot fail.
    let _ = PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(&px, w, h, ExtendedColorType::L8);
    out.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsample_matches_half_pixel_bilinear() {
        // 2x1 grid to 4x1: PyTorch gives [a, 0.75a+0.25b, 0.25a+0.75b, b].
        let out = upsample(&[0.0, 1.0], 2, 1, 4, 1);
        assert_eq!(out, vec![0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn threshold_zeroes_below_beta_and_stats_follow() {
        let mut m = vec![0.0, 1.0, 2.0, 4.0];
        normalise_threshold(&mut m, 0.5);
        assert_eq!(m[0], 0.0);
        assert_eq!(m[1], 0.0);
        assert!((m[2] - 0.5).abs() < 1e-6);
        let s = stats(&m, 2);
        assert_eq!(s.peak, (1, 1));
        assert_eq!(s.bbox, Some([0, 1, 1, 1]));
        assert!((s.coverage - 0.5).abs() < 1e-6);
    }

    /// A deterministic pseudo-random grid (no test dependency on a RNG crate).
    fn grid(gw: usize, gh: usize, seed: u32) -> Vec<f32> {
        let mut x = seed.wrapping_mul(2_654_435_761).max(1);
        (0..gw * gh)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x % 10_000) as f32 / 5_000.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn render_equals_upsample_normalise_and_stats() {
        for (i, &(gw, gh, w, h)) in [
            (8, 8, 640, 480),
            (8, 8, 128, 128),
            (14, 14, 1920, 1080),
            (8, 8, 7, 5),
            (3, 2, 1, 1),
            (8, 8, 481, 263),
        ]
        .iter()
        .enumerate()
        {
            // Noise, a single blob (a heatmap's usual shape: most rows skipped) and a flat map.
            let blob: Vec<f32> = (0..gw * gh)
                .map(|k| {
                    let (x, y) = ((k % gw) as f32 - gw as f32 / 3.0, (k / gw) as f32 - 1.0);
                    (-(x * x + y * y) / 3.0).exp()
                })
                .collect();
            for (g, threshold) in [0.0, 0.5, 0.9, 1.5]
                .into_iter()
                .flat_map(|b| [(grid(gw, gh, i as u32 + 1), b), (blob.clone(), b)])
                .chain([(vec![0.25; gw * gh], 0.5), (vec![0.25; gw * gh], 0.0)])
            {
                let mut want = upsample(&g, gw, gh, w, h);
                normalise_threshold(&mut want, threshold);
                let want_stats = stats(&want, w);
                let (MapPixels::Raw(got), got_stats) = render(&g, gw, gh, w, h, threshold, false)
                else {
                    panic!("values asked for")
                };
                let diff = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    // a value within rounding of β may fall on either side of the cut
                    .filter(|d| *d < threshold.max(1e-3) * 0.99 || threshold == 0.0)
                    .fold(0f32, f32::max);
                assert!(diff < 2e-6, "{gw}x{gh} -> {w}x{h}, β {threshold}: {diff}");
                let (gp, wp) = (got_stats.peak, want_stats.peak);
                let peak_value = |p: (u32, u32)| want[p.1 as usize * w + p.0 as usize];
                assert!(
                    (peak_value(gp) - peak_value(wp)).abs() < 2e-6,
                    "{gp:?} vs {wp:?}"
                );
                assert!((got_stats.coverage - want_stats.coverage).abs() < 1e-3);
                match (got_stats.bbox, want_stats.bbox) {
                    (Some(a), Some(b)) => assert!(
                        a.iter().zip(&b).all(|(p, q)| p.abs_diff(*q) <= 1),
                        "{a:?} vs {b:?}"
                    ),
                    (a, b) => assert_eq!(a, b),
                }
                let (MapPixels::Gray8(px), s8) = render(&g, gw, gh, w, h, threshold, true) else {
                    panic!("gray8 asked for")
                };
                assert_eq!(s8, got_stats);
                let quantised: Vec<u8> = got
                    .iter()
                    .map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
                    .collect();
                assert_eq!(px, quantised);
            }
        }
    }

    #[test]
    fn gray8_png_round_trips() {
        let (MapPixels::Gray8(px), _) = render(&grid(8, 8, 9), 8, 8, 64, 48, 0.5, true) else {
            panic!()
        };
        let img = image::load_from_memory(&png_gray8(&px, 64, 48))
            .unwrap()
            .to_luma8();
        assert_eq!(img.as_raw(), &px);
    }

    #[test]
    fn pair_scores_renormalise_and_rank() {
        let s = pair_scores(&[0.2, 0.6, 0.2], &[0.5, 0.5], [(0, 0), (1, 0)]);
        assert!((s[0] - 0.25).abs() < 1e-12 && (s[1] - 0.75).abs() < 1e-12);
        assert_eq!(top_k(&s, 5), vec![1, 0]);
    }
}
