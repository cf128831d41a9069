//! Pure functions from model outputs to answers: pair scores, top-k, cosine maps, bilinear
//! upsampling, min-max normalisation, β threshold, peak / bbox / coverage, PNG encoding.
//! `models/sea/predict.py` is the reference these match (tested against golden outputs).

use std::io::Cursor;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};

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

/// Cosine similarity of each patch (rows of `patches`, width `dim`) with a unit text embedding.
pub fn cosine_map(patches: &[f32], dim: usize, text_unit: &[f32]) -> Vec<f32> {
    patches
        .chunks_exact(dim)
        .map(|p| {
            let (mut dot, mut nn) = (0f32, 0f32);
            for (a, b) in p.iter().zip(text_unit) {
                dot += a * b;
                nn += a * a;
            }
            dot / nn.sqrt().max(1e-12)
        })
        .collect()
}

/// Source index and weight of output coordinate `dst` (PyTorch bilinear, align_corners=False).
fn source(dst: usize, scale: f32, len: usize) -> (usize, usize, f32) {
    let s = (scale * (dst as f32 + 0.5) - 0.5).max(0.0);
    let i0 = (s as usize).min(len - 1);
    let i1 = if i0 < len - 1 { i0 + 1 } else { i0 };
    (i0, i1, s - i0 as f32)
}

/// Bilinear upsampling of a `gw`×`gh` grid to `w`×`h` with half-pixel centres and edge clamp.
/// Hand-written because it must equal PyTorch's `interpolate(align_corners=False)` (up to
/// float rounding), which the model was trained and tested with; image resizers differ at
/// the borders.
pub fn upsample(grid: &[f32], gw: usize, gh: usize, w: usize, h: usize) -> Vec<f32> {
    let (sx, sy) = (gw as f32 / w as f32, gh as f32 / h as f32);
    let xs: Vec<(usize, usize, f32)> = (0..w).map(|x| source(x, sx, gw)).collect();
    let mut out = vec![0f32; w * h];
    let mut row = vec![0f32; gw];
    // Vertical pass on the small grid row first, then one lerp per output pixel (the
    // profile showed the per-pixel three-lerp form as the server's hottest function).
    for (y, out_row) in out.chunks_exact_mut(w).enumerate() {
        let (y0, y1, ly) = source(y, sy, gh);
        let (r0, r1) = (&grid[y0 * gw..(y0 + 1) * gw], &grid[y1 * gw..(y1 + 1) * gw]);
        for ((t, a), b) in row.iter_mut().zip(r0).zip(r1) {
            *t = (1.0 - ly) * a + ly * b;
        }
        for (o, &(x0, x1, lx)) in out_row.iter_mut().zip(&xs) {
            *o = (1.0 - lx) * row[x0] + lx * row[x1];
        }
    }
    out
}

/// Min-max normalisation (epsilon 1e-10), then values below `beta` set to 0.
pub fn normalise_threshold(map: &mut [f32], beta: f32) {
    let (lo, hi) = map
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let span = hi - lo + 1e-10;
    for v in map.iter_mut() {
        let n = (*v - lo) / span;
        *v = if n < beta { 0.0 } else { n };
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

    #[test]
    fn pair_scores_renormalise_and_rank() {
        let s = pair_scores(&[0.2, 0.6, 0.2], &[0.5, 0.5], [(0, 0), (1, 0)]);
        assert!((s[0] - 0.25).abs() < 1e-12 && (s[1] - 0.75).abs() < 1e-12);
        assert_eq!(top_k(&s, 5), vec![1, 0]);
    }
}
