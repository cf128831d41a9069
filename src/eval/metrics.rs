//! Heatmap metrics exactly as `docs/evaluation.md` defines them (the field's protocol):
//! maps compared at 224×224, in f64, with eps = 1e-12 and natural logs.
//!
//! A constant prediction has no defined NSS (its standard deviation is 0): its z-scores are
//! taken as 0, so NSS = 0. KLD and SIM see a positive constant map as uniform (the
//! [`uniform`] baseline is one, scored directly). A model's map is min-max scaled first
//! ([`eval_map`]), which turns a constant one into zeros (SIM 0, the worst KLD): a model that
//! says nothing scores worse than the uniform baseline. The Python toolchain
//! (`models/sea/metrics.py`) does the same.

use fast_image_resize::images::Image as FirImage;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

use crate::postprocess as pp;

/// Side of the square the maps are compared at.
pub const SIZE: usize = 224;
const EPS: f64 = 1e-12;

/// KLD, SIM and NSS of one prediction against one ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapScores {
    pub kld: f64,
    pub sim: f64,
    pub nss: f64,
}

/// A patch-grid map as the protocol scores it: bilinear (half-pixel) to 224×224, then
/// min-max scaled with 1e-10 (no β threshold: the field scores continuous maps). In f64 from
/// the cosine on (the served maps are f32), so that on a tiny GT blob, where KLD's log
/// magnifies every difference, Rust and Python still agree far inside the tolerance.
pub fn eval_map(grid: &[f64], gw: usize, gh: usize) -> Vec<f64> {
    let up = pp::upsample(grid, gw, gh, SIZE, SIZE);
    let (lo, hi) = up
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    up.iter().map(|&v| (v - lo) / (hi - lo + 1e-10)).collect()
}

/// A ground-truth heatmap (8-bit gray, `w`×`h`) as the protocol reads it: /255, then
/// bilinear (antialiased, PIL's filter on float pixels) to 224×224.
pub fn gt_map(gray: &[u8], w: u32, h: u32) -> Vec<f64> {
    let floats: Vec<u8> = gray
        .iter()
        .flat_map(|&v| (v as f32 / 255.0).to_le_bytes())
        .collect();
    let src = FirImage::from_vec_u8(w, h, floats, PixelType::F32).expect("w·h·4 bytes");
    let mut dst = FirImage::new(SIZE as u32, SIZE as u32, PixelType::F32);
    let opts = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    Resizer::new()
        .resize(&src, &mut dst, &opts)
        .expect("F32 to F32 resize");
    dst.buffer()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64)
        .collect()
}

/// The centre-bias baseline: an isotropic Gaussian at the centre, σ = size / 4, min-max scaled.
pub fn centre_gaussian() -> Vec<f64> {
    let sigma = 0.25 * SIZE as f64;
    let c: Vec<f64> = (0..SIZE)
        .map(|i| (i as f64 + 0.5) - SIZE as f64 / 2.0)
        .collect();
    let g: Vec<f64> = (0..SIZE * SIZE)
        .map(|i| (-(c[i % SIZE].powi(2) + c[i / SIZE].powi(2)) / (2.0 * sigma * sigma)).exp())
        .collect();
    let (lo, hi) = min_max(&g);
    g.iter().map(|v| (v - lo) / (hi - lo + 1e-10)).collect()
}

/// The chance baseline: a constant map of ones (every pixel equally likely), scored as it is
/// (not through [`eval_map`], which would turn it into zeros).
pub fn uniform() -> Vec<f64> {
    vec![1.0; SIZE * SIZE]
}

/// One part-discrimination comparison of two KLDs: 1 if `own` is lower, 0.5 on a tie, else 0.
pub fn win(own: f64, other: f64) -> f64 {
    if own < other {
        1.0
    } else if own == other {
        0.5
    } else {
        0.0
    }
}

fn min_max(v: &[f64]) -> (f64, f64) {
    v.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        })
}

fn distribution(m: &[f64]) -> Vec<f64> {
    let sum: f64 = m.iter().sum();
    m.iter().map(|v| v / (sum + EPS)).collect()
}

/// KLD = Σ G·ln(G / (P + eps) + eps), P and G each divided by (sum + eps). Lower is better.
pub fn kld(pred: &[f64], gt: &[f64]) -> f64 {
    let (p, g) = (distribution(pred), distribution(gt));
    p.iter()
        .zip(&g)
        .map(|(p, g)| g * (g / (p + EPS) + EPS).ln())
        .sum()
}

/// SIM = Σ min(P, G). Higher is better.
pub fn sim(pred: &[f64], gt: &[f64]) -> f64 {
    let (p, g) = (distribution(pred), distribution(gt));
    p.iter().zip(&g).map(|(p, g)| p.min(*g)).sum()
}

/// NSS = Σ z(pred)·F / Σ (F + 1e-12), z with the population std, F = [minmax(gt) > 0.1].
/// Higher is better; 0 for a constant prediction.
pub fn nss(pred: &[f64], gt: &[f64]) -> f64 {
    let n = pred.len() as f64;
    let mean = pred.iter().sum::<f64>() / n;
    let std = (pred.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let (lo, hi) = min_max(gt);
    let (mut hits, mut fixations) = (0.0, 0.0);
    for (p, g) in pred.iter().zip(gt) {
        let fixated = (g - lo) / (hi - lo + EPS) > 0.1;
        let f = if fixated { 1.0 } else { 0.0 };
        let z = if std > 0.0 { (p - mean) / std } else { 0.0 };
        hits += z * f;
        fixations += f + EPS;
    }
    hits / fixations
}

/// All three metrics.
pub fn score(pred: &[f64], gt: &[f64]) -> MapScores {
    MapScores {
        kld: kld(pred, gt),
        sim: sim(pred, gt),
        nss: nss(pred, gt),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }

    // pred = [1, 0, 0, 1], gt = [1, 1, 0, 0], worked by hand:
    // P = [.5, 0, 0, .5], G = [.5, .5, 0, 0] (sums 2, eps negligible at 1e-9).
    const PRED: [f64; 4] = [1.0, 0.0, 0.0, 1.0];
    const GT: [f64; 4] = [1.0, 1.0, 0.0, 0.0];

    #[test]
    fn kld_by_hand() {
        // .5·ln(.5/.5 + eps) + .5·ln(.5/eps + eps) + 0 + 0 = .5·ln(.5e12)
        close(kld(&PRED, &GT), 0.5 * (0.5e12f64).ln());
        // identical maps: ln(1 + eps) ≈ 0
        close(kld(&GT, &GT), 0.0);
    }

    #[test]
    fn sim_by_hand() {
        // min(.5,.5) + min(0,.5) + 0 + min(.5,0) = .5
        close(sim(&PRED, &GT), 0.5);
        close(sim(&GT, &GT), 1.0);
    }

    #[test]
    fn nss_by_hand() {
        // mean .5, population std .5 → z = [1, -1, -1, 1]; F = [1, 1, 0, 0]
        // NSS = (1 - 1) / (2 + 4e-12) = 0
        close(nss(&PRED, &GT), 0.0);
        // pred = [3, 1, 0, 0]: mean 1, std √1.5 → z = [2, 0, -1, -1]/√1.5; Σ z·F = 2/√1.5
        let pred = [3.0, 1.0, 0.0, 0.0];
        close(nss(&pred, &GT), 2.0 / 1.5f64.sqrt() / 2.0);
        // F uses gt min-max > 0.1: gt [0.05, 1, 0, 0] fixates only index 1 (0.05 ≤ 0.1)
        close(nss(&pred, &[0.05, 1.0, 0.0, 0.0]), 0.0);
    }

    #[test]
    fn constant_prediction() {
        let flat = [0.3; 4];
        // std 0: z = 0 → NSS 0 (documented choice)
        assert_eq!(nss(&flat, &GT), 0.0);
        // uniform P = .25 each: SIM = .25 + .25 = .5; KLD = 2 · .5·ln(.5/.25) = ln 2
        close(sim(&flat, &GT), 0.5);
        close(kld(&flat, &GT), 2f64.ln());
        // all-zero prediction: P = 0 → KLD = Σ G ln(G/eps) = ln(.5e12)
        close(kld(&[0.0; 4], &GT), (0.5e12f64).ln());
    }

    #[test]
    fn uniform_baseline_has_the_closed_form() {
        // GT: ones on k of the N = 224² pixels, so G = 1/k there. P = 1/N everywhere:
        // KLD = ln(N / k), SIM = k · min(1/N, 1/k) = k / N, NSS = 0 (std 0).
        let n = SIZE * SIZE;
        let k = 1000;
        let gt: Vec<f64> = (0..n)
            .map(|i| if i % 7 == 0 && i / 7 < k { 1.0 } else { 0.0 })
            .collect();
        let s = score(&uniform(), &gt);
        assert!(
            (s.kld - (n as f64 / k as f64).ln()).abs() < 1e-6,
            "{}",
            s.kld
        );
        close(s.sim, k as f64 / n as f64);
        assert_eq!(s.nss, 0.0);
        // unlike a constant model map, which min-max turns into zeros (the worst KLD)
        let flat = eval_map(&[0.5; 4], 2, 2);
        assert!(kld(&flat, &gt) > s.kld + 10.0);
        assert_eq!(sim(&flat, &gt), 0.0);
    }

    #[test]
    fn win_counts_a_tie_as_half() {
        assert_eq!(win(1.0, 2.0), 1.0);
        assert_eq!(win(2.0, 1.0), 0.0);
        assert_eq!(win(1.5, 1.5), 0.5);
    }

    #[test]
    fn eval_map_is_min_max_scaled() {
        let m = eval_map(&[0.0, 1.0, 2.0, 3.0], 2, 2);
        assert_eq!(m.len(), SIZE * SIZE);
        let (lo, hi) = min_max(&m);
        close(lo, 0.0);
        assert!((hi - 1.0).abs() < 1e-9);
        // an all-zero grid stays 0 (span 1e-10)
        assert!(eval_map(&[0.0; 4], 2, 2).iter().all(|&v| v == 0.0));
    }

    #[test]
    fn gt_map_keeps_a_uniform_image_and_scales_by_255() {
        let g = gt_map(&[51; 320 * 240], 320, 240);
        assert_eq!(g.len(), SIZE * SIZE);
        assert!(g.iter().all(|&v| (v - 0.2).abs() < 1e-6));
    }

    #[test]
    fn centre_gaussian_peaks_in_the_middle() {
        let c = centre_gaussian();
        let (lo, hi) = min_max(&c);
        close(lo, 0.0);
        assert!(hi > 0.999);
        assert!(c[112 * SIZE + 112] > c[SIZE + 1]);
    }
}
