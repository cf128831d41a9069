//! Postprocessing of one image's raw outputs (runs off the async workers, `super::cpu`): captions and
//! heatmaps of the ranked candidates, and the text query's answer.

use super::intent::{self, Candidate};
use super::texts::Embedding;
use super::types::{
    Heatmap, HeatmapData, HeatmapFormat, Nearest, PairPrediction, PredictOptions, QueryAnswer,
    RawOutput,
};
use crate::model::{ModelSpec, Scores};
use crate::postprocess::{MapPixels, PixelsAs};
use rayon::prelude::*;

/// Captions nearest to a text query.
const NEAREST: usize = 5;

/// What postprocessing works from: the image's outputs and the ranked candidates.
pub struct Ranked {
    pub raw: RawOutput,
    pub scores: Scores,
    pub candidates: Vec<Candidate>,
    /// Per candidate, the caption embedding of a pair the bundle does not list (encoded
    /// when its heatmap is wanted; without a text encoder it has none).
    pub unlisted: Vec<Option<Embedding>>,
    /// The text query and its embedding.
    pub query: Option<(String, Embedding)>,
}

/// What postprocessing gives: the ranked intentions and the text query's answer.
pub struct Answered {
    pub predictions: Vec<PairPrediction>,
    pub query: Option<QueryAnswer>,
}

/// The intentions of one image, with heatmaps at β as `options` ask.
pub fn answer(
    spec: &ModelSpec,
    r: &Ranked,
    threshold: f32,
    options: &PredictOptions,
    max_heatmap_pixels: u64,
) -> Answered {
    let m = &spec.manifest;
    let raw = &r.raw;
    let out = &raw.inference.output;
    let (w, h) = options
        .heatmap_size
        .resolve((raw.width, raw.height), spec, max_heatmap_pixels);
    let scale = (raw.width as f32 / w as f32, raw.height as f32 / h as f32);
    let render = |text: &[f32]| {
        let pixels = match options.heatmap {
            HeatmapFormat::Png => PixelsAs::Png,
            HeatmapFormat::U8 => PixelsAs::U8,
            HeatmapFormat::Raw | HeatmapFormat::None => PixelsAs::Raw,
        };
        let (pixels, s) = spec.render_heatmap(&out.patch_embeds, text, (w, h), threshold, pixels);
        Heatmap {
            width: w,
            height: h,
            threshold,
            scale,
            data: match pixels {
                MapPixels::Png(file) => HeatmapData::Png(file),
                MapPixels::Raw(v) => HeatmapData::Raw(v),
                MapPixels::U8(v) => HeatmapData::U8(v),
            },
            peak: s.peak,
            bbox: s.bbox,
            coverage: s.coverage,
        }
    };
    // In parallel: with `heatmaps=all` each prediction renders a map (rayon's pool; a large
    // map also renders in strips there, see `postprocess::render`).
    let predictions = r
        .candidates
        .par_iter()
        .zip(&r.unlisted)
        .enumerate()
        .map(|(rank, (c, unlisted))| PairPrediction {
            rank: rank + 1,
            action: m.actions[c.action].label.clone(),
            object: m.objects[c.object].label.clone(),
            caption: c.pair.map_or_else(
                || m.caption(c.action, c.object),
                |i| spec.pairs[i].caption.clone(),
            ),
            score: c.score,
            action_score: r.scores.action[c.action],
            object_score: r.scores.object[c.object],
            known_pair: c.pair.is_some(),
            heatmap: match c.pair {
                _ if !options.wants_heatmap(rank) => None,
                Some(i) => Some(render(&spec.pairs[i].text_embed)),
                None => unlisted.as_deref().map(render),
            },
        })
        .collect();
    let query = r.query.as_ref().map(|(text, embed)| QueryAnswer {
        text: text.clone(),
        heatmap: (options.heatmap != HeatmapFormat::None).then(|| render(embed)),
        nearest: intent::nearest(spec, embed, NEAREST)
            .into_iter()
            .map(|(i, similarity)| {
                let p = &spec.pairs[i];
                Nearest {
                    action: m.actions[p.action].label.clone(),
                    object: m.objects[p.object].label.clone(),
                    caption: p.caption.clone(),
                    similarity,
                }
            })
            .collect(),
    });
    Answered { predictions, query }
}
