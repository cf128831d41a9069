//! Pure functions from model outputs to answers: pair scores, top-k, cosine maps, bilinear
//! upsampling, min-max normalisation, β threshold, peak / bbox / coverage, PNG encoding
//! ([`png`]). `models/sea/predict.py` is the reference these match (tested against golden
//! outputs).

mod png;

/// An 8-bit grayscale PNG of `height` rows (`--record`'s heatmaps of raw or u8 maps).
pub use png::gray as gray_png;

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

/// How [`render`] hands out a heatmap's pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelsAs {
    /// The values.
    Raw,
    /// The 8-bit levels, row-major (value · 255, rounded half up): the PNG's pixels.
    U8,
    /// An 8-bit grayscale PNG of the levels.
    Png,
}

/// A rendered heatmap's pixels, as [`PixelsAs`] asked.
#[derive(Debug, Clone, PartialEq)]
pub enum MapPixels {
    Raw(Vec<f32>),
    U8(Vec<u8>),
    Png(Vec<u8>),
}

/// The 8-bit level of a value in [0, 1]: value · 255, rounded half up; below 0 (or NaN)
/// it is 0 and above 1 it is 255, as `(v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8` gives.
/// Written so that it vectorises: that form's saturating conversion took half of a
/// 1080p heatmap's time (measured).
fn level(v: f32) -> u8 {
    #[allow(clippy::manual_clamp)] // `clamp` keeps a NaN; `max(0.0)` makes it 0
    let q = (v * 255.0 + 0.5).max(0.0).min(255.0);
    // SAFETY: `q` is in [0, 255] — `f32::max` gives 0 for a NaN — so it converts to i32
    // exactly, which `to_int_unchecked` requires.
    unsafe { q.to_int_unchecked::<i32>() as u8 }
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

/// Maps of at least twice this many pixels are rendered in horizontal strips on several
/// cores (one strip per core, each at least this big): a 1080p map's render and PNG take
/// ~5 ms on one core (measured), a 640×480 one ~1 ms, for which a second thread is not
/// worth its hand-off.
const STRIP_PIXELS: usize = 1 << 18;

/// The served heatmap of a `gw`×`gh` grid at `w`×`h` in one pass, without materialising
/// intermediate maps: bilinear upsampling with half-pixel centres (as [`upsample`]),
/// min-max normalisation over the *upsampled* values (their extremes are found exactly from
/// the grid: a bilinear sample is linear in each weight, so within a cell the extremes sit
/// at the cell's first and last samples on each axis), β, and the [`MapStats`]. As levels
/// or a PNG, each row is quantised (and filtered) as it is computed. Large maps are
/// rendered in strips on rayon's pool ([`STRIP_PIXELS`]); the pixels and stats do not
/// depend on the strips. Equal to `upsample` + [`normalise_threshold`] + [`stats`] up to
/// float rounding (tested).
pub fn render(
    grid: &[f32],
    gw: usize,
    gh: usize,
    w: usize,
    h: usize,
    threshold: f32,
    pixels: PixelsAs,
) -> (MapPixels, MapStats) {
    let strips = (w * h / STRIP_PIXELS).clamp(1, rayon::current_num_threads().max(1));
    render_in_strips(grid, (gw, gh), (w, h), threshold, pixels, strips)
}

/// [`render`] in `strips` horizontal strips (at least one; at most one per row).
fn render_in_strips(
    grid: &[f32],
    (gw, gh): (usize, usize),
    (w, h): (usize, usize),
    threshold: f32,
    pixels: PixelsAs,
    strips: usize,
) -> (MapPixels, MapStats) {
    use rayon::prelude::*;
    let map = Upsampled::new(grid, gw, gh, w, h, threshold);
    let rows_per = h.div_ceil(strips.clamp(1, h.max(1))).max(1);
    let bounds: Vec<std::ops::Range<usize>> = (0..h)
        .step_by(rows_per)
        .map(|y| y..(y + rows_per).min(h))
        .collect();
    let stats = |accs: Vec<StatsAcc>| {
        accs.into_iter()
            .reduce(StatsAcc::then)
            .unwrap_or_default()
            .finish(w, h)
    };
    match pixels {
        PixelsAs::Raw => {
            let mut values = vec![0f32; w * h];
            let accs = map.fill(&mut values, &bounds, |live, out| {
                if let Some((x0, live)) = live {
                    out[x0..x0 + live.len()].copy_from_slice(live);
                }
            });
            (MapPixels::Raw(values), stats(accs))
        }
        PixelsAs::U8 => {
            let mut levels = vec![0u8; w * h];
            let accs = map.fill(&mut levels, &bounds, quantise);
            (MapPixels::U8(levels), stats(accs))
        }
        PixelsAs::Png if bounds.len() <= 1 => {
            let mut acc = StatsAcc::default();
            let mut levels = vec![0u8; w];
            let file = png::gray(w as u32, h as u32, |write| {
                acc = map.strip(0..h, &mut |live| {
                    quantise(live, &mut levels);
                    write(&levels);
                });
            });
            (MapPixels::Png(file), stats(vec![acc]))
        }
        PixelsAs::Png => {
            let last = bounds.len() - 1;
            let (accs, parts): (Vec<StatsAcc>, Vec<png::Strip>) = bounds
                .into_par_iter()
                .enumerate()
                .map(|(i, rows)| {
                    let mut part = png::StripWriter::new();
                    let mut levels = vec![0u8; w];
                    let acc = map.strip(rows, &mut |live| {
                        quantise(live, &mut levels);
                        part.row(&levels);
                    });
                    (acc, part.finish(i == last))
                })
                .unzip();
            (
                MapPixels::Png(png::gray_strips(w as u32, h as u32, &parts)),
                stats(accs),
            )
        }
    }
}

/// A row of [`render`] as 8-bit levels into `out` (zero where the row is zero).
fn quantise(live: Live, out: &mut [u8]) {
    out.fill(0);
    if let Some((x0, live)) = live {
        for (l, &v) in out[x0..].iter_mut().zip(live) {
            *l = level(v);
        }
    }
}

/// A grid upsampled horizontally, with what [`render`] needs to compute any output row.
struct Upsampled {
    w: usize,
    ys: Vec<(usize, usize, f32)>,
    /// Each grid row upsampled horizontally once; an output row is then one lerp of two.
    rows: Vec<f32>,
    lo: f32,
    inv: f32,
    threshold: f32,
    /// Per grid row, the first and last column at which it reaches β's cut (`None`: never).
    reach: Vec<Option<(usize, usize)>>,
}

impl Upsampled {
    fn new(grid: &[f32], gw: usize, gh: usize, w: usize, h: usize, threshold: f32) -> Self {
        let (sx, sy) = (gw as f32 / w as f32, gh as f32 / h as f32);
        let xs: Vec<(usize, usize, f32)> = (0..w).map(|x| source(x, sx, gw)).collect();
        let ys: Vec<(usize, usize, f32)> = (0..h).map(|y| source(y, sy, gh)).collect();
        let rows: Vec<f32> = grid
            .chunks_exact(gw)
            .flat_map(|g| {
                xs.iter()
                    .map(|&(x0, x1, lx)| (1.0 - lx) * g[x0] + lx * g[x1])
            })
            .collect();
        let mut buf = vec![0f32; w];
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        let x_ends = run_ends(&xs);
        for y in run_ends(&ys) {
            let (y0, y1, ly) = ys[y];
            let (r0, r1) = (&rows[y0 * w..(y0 + 1) * w], &rows[y1 * w..(y1 + 1) * w]);
            for ((o, a), b) in buf.iter_mut().zip(r0).zip(r1) {
                *o = (1.0 - ly) * a + ly * b;
            }
            for &x in &x_ends {
                lo = lo.min(buf[x]);
                hi = hi.max(buf[x]);
            }
        }
        let span = hi - lo + 1e-10;
        // Below `cut` a sample normalises under β and is 0; a lerp of two samples below it
        // stays below it, so each output row is computed only between the first and last
        // column where either of its two grid rows reaches it (less a margin for float
        // rounding). Heatmaps are mostly below β: this skips most pixels, and rows with no
        // such column entirely.
        let cut = lo + threshold * span - (1e-4 * span + 1e-6);
        let reach = (0..gh)
            .map(|g| {
                let r = &rows[g * w..(g + 1) * w];
                Some((
                    r.iter().position(|&v| v >= cut)?,
                    r.iter().rposition(|&v| v >= cut)?,
                ))
            })
            .collect();
        Upsampled {
            w,
            ys,
            rows,
            lo,
            inv: 1.0 / span,
            threshold,
            reach,
        }
    }

    /// Every output row written into `out` (row-major, zeroed) by `put`, the strips `bounds`
    /// in parallel; their stats in order.
    fn fill<T: Send>(
        &self,
        out: &mut [T],
        bounds: &[std::ops::Range<usize>],
        put: impl Fn(Live, &mut [T]) + Sync,
    ) -> Vec<StatsAcc> {
        use rayon::prelude::*;
        let rows_per = bounds.first().map_or(1, |r| r.len().max(1));
        out.par_chunks_mut((rows_per * self.w).max(1))
            .zip(bounds.to_vec())
            .map(|(out, rows)| {
                let mut out = out.chunks_exact_mut(self.w);
                self.strip(rows, &mut |live| {
                    put(live, out.next().expect("one chunk per row"))
                })
            })
            .collect()
    }

    /// Output rows `rows` in turn, handed to `emit` as the columns `x0..` that are not
    /// zero (`None`: all zero), with their stats.
    fn strip(&self, rows: std::ops::Range<usize>, emit: &mut dyn FnMut(Live)) -> StatsAcc {
        let (w, lo, inv, threshold) = (self.w, self.lo, self.inv, self.threshold);
        let mut acc = StatsAcc::default();
        let mut buf = vec![0f32; w];
        for y in rows {
            let (y0, y1, ly) = self.ys[y];
            let cols = match (self.reach[y0], self.reach[y1]) {
                (None, None) => None,
                (Some(a), None) | (None, Some(a)) => Some(a),
                (Some(a), Some(b)) => Some((a.0.min(b.0), a.1.max(b.1))),
            };
            let Some((x0, x1)) = cols else {
                acc.add_zero_row(y);
                emit(None);
                continue;
            };
            let (r0, r1) = (
                &self.rows[y0 * w + x0..=y0 * w + x1],
                &self.rows[y1 * w + x0..=y1 * w + x1],
            );
            let live = &mut buf[x0..=x1];
            // Upsampled, normalised and cut at β in one pass that vectorises.
            for ((v, &a), &b) in live.iter_mut().zip(r0).zip(r1) {
                let n = ((1.0 - ly) * a + ly * b - lo) * inv;
                *v = if n < threshold { 0.0 } else { n };
            }
            acc.add_row(live, x0, y, w);
            emit(Some((x0, live)));
        }
        acc
    }
}

/// One output row of [`render`]: its first column that may be non-zero and the values from
/// there (the rest of the row is zero); `None`: the whole row is zero.
type Live<'a> = Option<(usize, &'a [f32])>;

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
        // (Counted in u32 lanes: four to a vector where usize gets two.)
        let n = live.iter().map(|&v| u32::from(v > 0.0)).sum::<u32>() as usize;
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

    /// These stats followed by those of the rows below them (`below`).
    fn then(self, below: StatsAcc) -> StatsAcc {
        // The first maximum in row-major order: one below wins only if it is greater.
        let peak = match (self.peak, below.peak) {
            (Some(a), Some(b)) if b.2 > a.2 => Some(b),
            (a, b) => a.or(b),
        };
        let bbox = match (self.bbox, below.bbox) {
            (Some(a), Some(b)) => Some([a[0].min(b[0]), a[1], a[2].max(b[2]), b[3]]),
            (a, b) => a.or(b),
        };
        StatsAcc {
            peak,
            bbox,
            nonzero: self.nonzero + below.nonzero,
        }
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
                let (MapPixels::Raw(got), got_stats) =
                    render(&g, gw, gh, w, h, threshold, PixelsAs::Raw)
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
                let (MapPixels::Png(file), s8) = render(&g, gw, gh, w, h, threshold, PixelsAs::Png)
                else {
                    panic!("a PNG asked for")
                };
                assert_eq!(s8, got_stats);
                // The same 8-bit pixels as before the row-streamed encoder: it quantised the
                // values the same way into an image, then encoded that.
                let quantised: Vec<u8> = got.iter().map(|&v| level(v)).collect();
                assert_eq!(
                    decode_gray(&file, w, h),
                    quantised,
                    "{gw}x{gh} -> {w}x{h}, β {threshold}"
                );
                let (MapPixels::U8(levels), s_u8) =
                    render(&g, gw, gh, w, h, threshold, PixelsAs::U8)
                else {
                    panic!("levels asked for")
                };
                assert_eq!((levels, s_u8), (quantised.clone(), got_stats.clone()));
                // In strips (as large maps are rendered): the same pixels and stats, and a
                // PNG of concatenated deflate streams that a strict decoder reads whole.
                for strips in [2, 3, 7] {
                    let at =
                        |pixels| render_in_strips(&g, (gw, gh), (w, h), threshold, pixels, strips);
                    assert_eq!(at(PixelsAs::Raw), (MapPixels::Raw(got.clone()), s8.clone()));
                    assert_eq!(
                        at(PixelsAs::U8),
                        (MapPixels::U8(quantised.clone()), s8.clone())
                    );
                    let (MapPixels::Png(file), s) = at(PixelsAs::Png) else {
                        panic!("a PNG asked for")
                    };
                    assert_eq!(s, s8);
                    assert_eq!(decode_gray(&file, w, h), quantised, "{strips} strips");
                }
            }
        }
    }

    /// The pixels of a gray PNG, decoded by the `png` crate with its checksums checked, after
    /// its image data was inflated whole by zlib: one complete zlib stream (final block,
    /// Adler-32 verified) with nothing after it, whose rows are `h` of `1 + w` bytes.
    fn decode_gray(file: &[u8], w: usize, h: usize) -> Vec<u8> {
        assert!(file.ends_with(&[0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82]));
        let (mut idat, mut at) = (Vec::new(), 8);
        while at < file.len() {
            let len = u32::from_be_bytes(file[at..at + 4].try_into().unwrap()) as usize;
            if &file[at + 4..at + 8] == b"IDAT" {
                idat.extend_from_slice(&file[at + 8..at + 8 + len]);
            }
            at += 12 + len;
        }
        let mut z = flate2::Decompress::new(true);
        let mut rows = Vec::with_capacity((w + 1) * h + 1);
        let status = z
            .decompress_vec(&idat, &mut rows, flate2::FlushDecompress::Finish)
            .unwrap();
        assert_eq!(status, flate2::Status::StreamEnd, "the zlib stream ends");
        assert_eq!(
            (z.total_in() as usize, rows.len()),
            (idat.len(), (w + 1) * h)
        );
        let mut decoder = ::png::Decoder::new(std::io::Cursor::new(file));
        decoder.ignore_checksums(false);
        let mut reader = decoder.read_info().unwrap();
        let mut px = vec![0u8; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut px).unwrap();
        assert_eq!((info.width as usize, info.height as usize), (w, h));
        assert_eq!(info.color_type, ::png::ColorType::Grayscale);
        px.truncate(info.buffer_size());
        px
    }

    #[test]
    fn level_rounds_half_up_and_saturates_as_a_clamped_cast() {
        let edges = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            -0.0,
            1.0,
            1.0 + f32::EPSILON,
        ];
        let steps = (0..=100_000).map(|i| i as f32 / 90_000.0 - 0.05);
        let halves = (0..=255).map(|k| (k as f32 + 0.5) / 255.0); // ties, and their neighbours
        let near = halves.flat_map(|v| [v.next_down(), v, v.next_up()]);
        for v in edges.into_iter().chain(steps).chain(near) {
            assert_eq!(level(v), (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8, "{v}");
        }
    }

    #[test]
    fn a_wide_map_compresses_like_a_narrow_one() {
        // A heatmap lit over most of a 1080p frame: its PNG stays small, because the bytes
        // follow the bilinear ramp (not because most of the map is zero).
        let wide: Vec<f32> = (0..64)
            .map(|k| {
                let (x, y) = ((k % 8) as f32 - 3.5, (k / 8) as f32 - 3.5);
                (-(x * x + y * y) / 30.0).exp()
            })
            .collect();
        let (MapPixels::Png(file), stats) = render(&wide, 8, 8, 1920, 1080, 0.3, PixelsAs::Png)
        else {
            panic!("a PNG asked for")
        };
        assert!(stats.coverage > 0.7, "coverage {}", stats.coverage);
        assert!(file.len() < 200_000, "{} bytes", file.len());
    }

    #[test]
    fn pair_scores_renormalise_and_rank() {
        let s = pair_scores(&[0.2, 0.6, 0.2], &[0.5, 0.5], [(0, 0), (1, 0)]);
        assert!((s[0] - 0.25).abs() < 1e-12 && (s[1] - 0.75).abs() < 1e-12);
        assert_eq!(top_k(&s, 5), vec![1, 0]);
    }
}
