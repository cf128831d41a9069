//! Postprocessing of one image's raw outputs into a [`Prediction`] (runs on the blocking
//! pool): ranking, captions, heatmaps in the requested form.

use super::{
    Heatmap, HeatmapData, HeatmapFormat, HeatmapScope, PairPrediction, PredictOptions, Prediction,
    RawOutput, Timing, ms,
};
use crate::model::ModelSpec;
use crate::postprocess as pp;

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
    let (w, h) = options.heatmap_size.unwrap_or((raw.width, raw.height));
    let predictions = pp::top_k(&scores.pairs, k)
        .into_iter()
        .enumerate()
        .map(|(rank, i)| {
            let pair = &spec.pairs[i];
            let wants_map = options.heatmap != HeatmapFormat::None
                && (rank == 0 || options.heatmaps == HeatmapScope::All);
            let heatmap = wants_map.then(|| {
                let map = spec.heatmap(&out.patch_embeds, &pair.text_embed, w, h, beta);
                heatmap(map, w, h, beta, options.heatmap)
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

fn heatmap(map: Vec<f32>, width: u32, height: u32, beta: f32, format: HeatmapFormat) -> Heatmap {
    let s = pp::stats(&map, width as usize);
    let data = match format {
        HeatmapFormat::Png => HeatmapData::Png(pp::png_gray(&map, width, height)),
        HeatmapFormat::Values | HeatmapFormat::None => HeatmapData::Values(map),
    };
    Heatmap {
        width,
        height,
        threshold: beta,
        data,
        peak: s.peak,
        bbox: s.bbox,
        coverage: s.coverage,
    }
}
