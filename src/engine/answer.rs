//! Postprocessing of one image's raw outputs into a [`Prediction`] (runs on the blocking
//! pool): ranking, captions, heatmaps in the requested form.

use super::{
    Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, PairPrediction, PredictOptions, Prediction,
    RawOutput, Timing, ms,
};
use crate::model::ModelSpec;
use crate::postprocess::{self as pp, MapPixels};

/// The top `k` intentions of one image, with heatmaps at β as `options` ask.
pub fn answer(
    spec: &ModelSpec,
    raw: &RawOutput,
    k: usize,
    beta: f32,
    options: &PredictOptions,
) -> Prediction {
    let m = &spec.manifest;
    let out = &raw.inference.output;
    let scores = spec.scores(&out.action_logits, &out.object_logits);
    let (w, h) = options.heatmap_size.resolve((raw.width, raw.height), spec);
    let scale = (raw.width as f32 / w as f32, raw.height as f32 / h as f32);
    let predictions = pp::top_k(&scores.pairs, k)
        .into_iter()
        .enumerate()
        .map(|(rank, i)| {
            let pair = &spec.pairs[i];
            let wants_map = options.heatmap != HeatmapFormat::None
                && (rank == 0 || options.heatmaps == HeatmapScope::All);
            let heatmap = wants_map.then(|| {
                let png = options.heatmap == HeatmapFormat::Png;
                let text = &pair.text_embed;
                let (pixels, s) = spec.render_heatmap(&out.patch_embeds, text, (w, h), beta, png);
                Heatmap {
                    width: w,
                    height: h,
                    threshold: beta,
                    scale,
                    data: match pixels {
                        MapPixels::Gray8(px) => HeatmapData::Png(pp::png_gray8(&px, w, h)),
                        MapPixels::Values(v) => HeatmapData::Values(v),
                    },
                    peak: s.peak,
                    bbox: s.bbox,
                    coverage: s.coverage,
                }
            });
            PairPrediction {
                rank: rank + 1,
                action: m.actions[pair.action].label.clone(),
                object: m.objects[pair.object].label.clone(),
                caption: pair.caption.clone(),
                score: scores.pairs[i],
                action_score: scores.action[pair.action],
                object_score: scores.object[pair.object],
                heatmap,
            }
        })
        .collect();
    Prediction {
        model_name: m.name.clone(),
        model_version: m.version.clone(),
        width: raw.width,
        height: raw.height,
        predictions,
        batch_size: raw.inference.batch_size,
        timing: Timing {
            queue: ms(raw.inference.queue),
            inference: ms(raw.inference.compute),
            ..Timing::default()
        },
    }
}
