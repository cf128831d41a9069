//! `sea-serve eval`: the field's metrics for a bundle on an AGD20K-layout test split,
//! computed through the same engine (decode → queue → batches → model) that serves.

pub mod dataset;
pub mod metrics;
pub mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use futures::StreamExt;
use indicatif::{ProgressBar, ProgressStyle};

use crate::config::{EvalArgs, EvalIntent};
use crate::engine::{Engine, RawOutput, intent};
use crate::model::ModelSpec;
use crate::postprocess as pp;
use crate::telemetry::Metrics;
use dataset::Sample;
use report::{Report, ReportHead, Row};

/// Runs the command: prints the table (or the JSON report with `--json`).
pub async fn run(args: EvalArgs) -> anyhow::Result<()> {
    crate::telemetry::logging::init(false, None);
    let split = dataset::load(&args.data, args.split.folder())?;
    let mut samples: Vec<Sample> = split
        .samples
        .iter()
        .filter(|s| s.gt.is_some())
        .cloned()
        .collect();
    let unscored = split.samples.len() - samples.len();
    if let Some(n) = args.limit {
        samples.truncate(n);
    }
    if samples.is_empty() {
        anyhow::bail!("{}: no test images with a GT heatmap", split.dir.display());
    }
    let settings = args.model.settings();
    let engine = Arc::new(
        Engine::start(&settings, &args.model.model, None, Arc::new(Metrics::new())).await?,
    );
    let started = Instant::now();
    let asks = Asks {
        gt_pair: args.gt_intent,
        action: args.intent == Some(EvalIntent::Action),
    };
    let rows = score_all(&engine, &samples, asks).await?;
    let seconds = started.elapsed().as_secs_f64();
    let m = &engine.spec.manifest;
    let mut protocol =
        String::from("map of the model's top-1 (action, object) prediction (SEA's protocol)");
    if asks.gt_pair {
        protocol += ", of the ground-truth pair (LOCATE, `gt_*`)";
    }
    if asks.action {
        protocol += ", of the best pair given the ground-truth action (`action_*`)";
    }
    protocol += ", before β";
    let head = ReportHead {
        split: name_of(&split.dir),
        data: args.data.display().to_string(),
        bundle: args.model.model.display().to_string(),
        model: m.name.clone(),
        version: m.version.clone(),
        vision_file: args.model.vision_file.clone(),
        protocol,
        unscored,
        seconds,
    };
    let report = Report::new(head, rows);
    if let Some(worst) = &args.worst {
        let (n, dir) = parse_worst(worst)?;
        write_worst(&engine, &report, &samples, n, &dir).await?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    if let Some(engine) = Arc::into_inner(engine) {
        engine.shutdown();
    }
    Ok(())
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned()
}

fn progress(len: usize) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} images  {per_sec}  elapsed {elapsed}  ETA {eta}",
        )
        .expect("valid template"),
    );
    bar
}

/// Which maps besides the top-1 prediction's are scored.
#[derive(Debug, Clone, Copy)]
struct Asks {
    /// The ground-truth pair's (`gt_*`).
    gt_pair: bool,
    /// The best pair given the ground-truth action (`action_*`).
    action: bool,
}

/// Scores every sample, keeping enough images in flight to fill the batches.
async fn score_all(
    engine: &Arc<Engine>,
    samples: &[Sample],
    asks: Asks,
) -> anyhow::Result<Vec<Row>> {
    let inflight = engine.inflight_capacity();
    let centre = Arc::new(metrics::centre_gaussian());
    let bar = progress(samples.len());
    let rows: Vec<anyhow::Result<Row>> = futures::stream::iter(samples.iter().cloned())
        .map(|s| {
            let (engine, centre, bar) = (engine.clone(), centre.clone(), bar.clone());
            async move {
                let raw = infer_file(&engine, &s.image).await?;
                let spec = engine.spec.clone();
                let row =
                    tokio::task::spawn_blocking(move || score(&spec, &raw, &s, &centre, asks))
                        .await??;
                bar.inc(1);
                Ok(row)
            }
        })
        .buffered(inflight)
        .collect()
        .await;
    bar.finish_and_clear();
    rows.into_iter().collect()
}

async fn infer_file(engine: &Engine, path: &Path) -> anyhow::Result<RawOutput> {
    let bytes = tokio::fs::read(path)
        .await
        .with_context(|| format!("cannot read {}", path.display()))?;
    engine
        .infer(bytes.into(), None, Default::default())
        .await
        .with_context(|| format!("{}", path.display()))
}

fn read_gt(path: &Path) -> anyhow::Result<image::GrayImage> {
    Ok(image::open(path)
        .with_context(|| format!("cannot read GT map {}", path.display()))?
        .to_luma8())
}

/// Indices sorted by descending value, ties to the lower index (numpy's stable argsort).
fn ranking(logits: &[f32]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..logits.len()).collect();
    idx.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]));
    idx
}

/// The pair list index of (action, object) labels, when the bundle has that pair.
fn pair_of(spec: &ModelSpec, action: &str, object: &str) -> Option<usize> {
    let m = &spec.manifest;
    let (a, o) = (m.action_index(action)?, m.object_index(object)?);
    spec.pairs
        .iter()
        .position(|p| p.action == a && p.object == o)
}

fn grid_map(spec: &ModelSpec, raw: &RawOutput, pair: usize) -> Vec<f64> {
    let g = spec.manifest.grid;
    let out = &raw.inference.output;
    let grid: Vec<f64> = pp::cosine_map(
        &out.patch_embeds,
        spec.embed_dim,
        &spec.pairs[pair].text_embed,
    );
    metrics::eval_map(&grid, g.width, g.height)
}

fn score(
    spec: &ModelSpec,
    raw: &RawOutput,
    s: &Sample,
    centre: &[f64],
    asks: Asks,
) -> anyhow::Result<Row> {
    let gt_path = s.gt.as_deref().expect("only samples with GT are scored");
    let gray = read_gt(gt_path)?;
    let gt = metrics::gt_map(gray.as_raw(), gray.width(), gray.height());
    let out = &raw.inference.output;
    let probs = spec.scores(&out.action_logits, &out.object_logits);
    let best = pp::top_k(&probs.pairs, 1)[0];
    let m = &spec.manifest;
    let mut scores = BTreeMap::new();
    let mut put = |prefix: &'static [&'static str; 3], v: metrics::MapScores| {
        scores.insert(prefix[0], v.kld);
        scores.insert(prefix[1], v.sim);
        scores.insert(prefix[2], v.nss);
    };
    put(
        &["top1_KLD", "top1_SIM", "top1_NSS"],
        metrics::score(&grid_map(spec, raw, best), &gt),
    );
    put(
        &["centre_KLD", "centre_SIM", "centre_NSS"],
        metrics::score(centre, &gt),
    );
    // The GT pair's map exists only where the bundle knows that pair.
    if asks.gt_pair
        && let Some(p) = pair_of(spec, &s.action, &s.object)
    {
        put(
            &["gt_KLD", "gt_SIM", "gt_NSS"],
            metrics::score(&grid_map(spec, raw, p), &gt),
        );
    }
    // The engine's own `action=` ranking picks the pair.
    if asks.action
        && let Some(a) = m.action_index(&s.action)
    {
        let given = intent::Resolved {
            action: Some(a),
            ..Default::default()
        };
        if let Some(pair) = intent::rank(spec, &probs, &given, 1)
            .first()
            .and_then(|c| c.pair)
        {
            put(
                &["action_KLD", "action_SIM", "action_NSS"],
                metrics::score(&grid_map(spec, raw, pair), &gt),
            );
        }
    }
    let hit =
        |ranked: &[usize], labels: &[crate::model::manifest::Label], truth: &str, k: usize| {
            f64::from(ranked.iter().take(k).any(|&i| labels[i].label == truth))
        };
    let (ra, ro) = (ranking(&out.action_logits), ranking(&out.object_logits));
    for (key, k) in [("T_a@1", 1), ("T_a@5", 5)] {
        scores.insert(key, hit(&ra, &m.actions, &s.action, k));
    }
    for (key, k) in [("T_o@1", 1), ("T_o@5", 5)] {
        scores.insert(key, hit(&ro, &m.objects, &s.object, k));
    }
    let pair = &spec.pairs[best];
    Ok(Row {
        image: s.image.display().to_string(),
        action: s.action.clone(),
        object: s.object.clone(),
        pred_action: m.actions[pair.action].label.clone(),
        pred_object: m.objects[pair.object].label.clone(),
        caption: pair.caption.clone(),
        reference_captions: s.captions.clone(),
        scores,
    })
}

fn parse_worst(v: &[String]) -> anyhow::Result<(usize, PathBuf)> {
    let n = v[0]
        .parse()
        .with_context(|| format!("--worst N DIR: N must be a count, got {:?}", v[0]))?;
    Ok((n, PathBuf::from(&v[1])))
}

/// Writes `<rank>-<action>-<object>-<stem>.png` for the `n` images with the highest top-1
/// KLD: the image, the served top-1 heatmap (red, thresholded at β as robots get it) and
/// the GT map (green), side by side.
async fn write_worst(
    engine: &Engine,
    report: &Report,
    samples: &[Sample],
    n: usize,
    dir: &Path,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut order: Vec<usize> = (0..report.rows.len()).collect();
    order.sort_by(|&a, &b| {
        report.rows[b].scores["top1_KLD"].total_cmp(&report.rows[a].scores["top1_KLD"])
    });
    for (rank, &i) in order.iter().take(n).enumerate() {
        let s = &samples[i];
        let raw = infer_file(engine, &s.image).await?;
        let spec = &engine.spec;
        let best = pair_of(
            spec,
            &report.rows[i].pred_action,
            &report.rows[i].pred_object,
        )
        .expect("a bundle pair");
        let bytes = std::fs::read(&s.image)?;
        let img = crate::imaging::decode(&bytes, engine.limits())?.to_rgb8();
        let heat = spec.heatmap(
            &raw.inference.output.patch_embeds,
            &spec.pairs[best].text_embed,
            raw.width,
            raw.height,
            spec.manifest.heatmap.beta,
        );
        let gt = read_gt(s.gt.as_deref().expect("scored"))?;
        let gt = image::imageops::resize(
            &gt,
            img.width(),
            img.height(),
            image::imageops::FilterType::Triangle,
        );
        let gt_heat: Vec<f32> = gt.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
        let picture = crate::overlay::side_by_side(&[
            img.clone(),
            crate::overlay::blend(&img, &heat, [255, 0, 0]),
            crate::overlay::blend(&img, &gt_heat, [0, 255, 0]),
        ]);
        let stem = s.image.file_stem().unwrap_or_default().to_string_lossy();
        let out = dir.join(format!(
            "{:02}-{}-{}-{stem}.png",
            rank + 1,
            s.action,
            s.object
        ));
        picture
            .save(&out)
            .with_context(|| format!("cannot write {}", out.display()))?;
        eprintln!(
            "worst {:>2}: KLD {:.3}  {}  (predicted: {})",
            rank + 1,
            report.rows[i].scores["top1_KLD"],
            out.display(),
            report.rows[i].caption
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranking_is_descending_and_stable() {
        assert_eq!(ranking(&[0.1, 0.9, 0.5, 0.9]), vec![1, 3, 2, 0]);
    }
}
