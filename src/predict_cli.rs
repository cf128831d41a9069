//! `sea-serve predict IMAGE...`: captions (and optional overlays) through the same engine
//! the server uses.

use std::sync::Arc;

use anyhow::Context;

use crate::api::native::types::AffordanceResponse;
use crate::config::PredictArgs;
use crate::engine::{Engine, HeatmapData, HeatmapFormat, PredictOptions, PredictRequest};
use crate::telemetry::Metrics;

/// Runs the command.
pub async fn run(args: PredictArgs) -> anyhow::Result<()> {
    crate::telemetry::logging::init(false, None);
    let settings = args.model.settings()?;
    let engine =
        Engine::start(&settings, &args.model.model, None, Arc::new(Metrics::new())).await?;
    if let Some(dir) = &args.overlay {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    for path in &args.images {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let options = PredictOptions {
            top_k: args.top_k,
            heatmap: HeatmapFormat::Raw,
            ..Default::default()
        };
        let req = PredictRequest {
            image: bytes.clone().into(),
            options,
            deadline: None,
            freshness: Default::default(),
        };
        let (pred, _) = engine
            .predict(req)
            .await
            .with_context(|| format!("{}", path.display()))?;
        let top = pred.predictions.first().and_then(|p| p.heatmap.as_ref());
        if let (Some(dir), Some(HeatmapData::Raw(heat))) = (&args.overlay, top.map(|h| &h.data)) {
            let img = crate::imaging::decode(&bytes, engine.limits())?.to_rgb8();
            let out = dir.join(format!(
                "{}.overlay.png",
                path.file_stem().unwrap_or_default().to_string_lossy()
            ));
            crate::overlay::blend(&img, heat, [255, 0, 0])
                .save(&out)
                .with_context(|| format!("cannot write {}", out.display()))?;
        }
        if args.json {
            println!(
                "{}",
                serde_json::to_string(&AffordanceResponse::from(pred))?
            );
            continue;
        }
        println!("{}  ({}x{})", path.display(), pred.width, pred.height);
        for p in &pred.predictions {
            let peak = p
                .heatmap
                .as_ref()
                .map(|h| format!("  peak ({}, {})", h.peak.0, h.peak.1))
                .unwrap_or_default();
            println!("  {}. {:<40} {:.3}{peak}", p.rank, p.caption, p.score);
        }
    }
    engine.shutdown();
    Ok(())
}
