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
use dataset::{Parts, Sample};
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
    let settings = args.model.settings()?;
    let engine = Arc::new(
        Engine::start(&settings, &args.model.model, None, Arc::new(Metrics::new())).await?,
    );
    let started = Instant::now();
    let asks = Asks {
        gt_pair: args.gt_intent,
        action: args.intent == Some(EvalIntent::Action),
    };
    let fixed = Arc::new(Fixed {
        centre: metrics::centre_gaussian(),
        uniform: metrics::uniform(),
        parts: split.parts.clone(),
    });
    let rows = score_all(&engine, &samples, asks, fixed).await?;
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
    protocol += ", before β; baselines: uniform, centre Gaussian";
    if samples.iter().any(|s| !s.masks.is_empty()) {
        protocol += ", object / part mask oracles";
    }
    if !split.parts.is_empty() {
        protocol += "; part discrimination (parts.json)";
    }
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

/// What every image is scored with besides its own files.
struct Fixed {
    centre: Vec<f64>,
    uniform: Vec<f64>,
    /// The split's `parts.json` (empty without one).
    parts: Parts,
}

/// Scores every sample, keeping enough images in flight to fill the batches.
async fn score_all(
    engine: &Arc<Engine>,
    samples: &[Sample],
    asks: Asks,
    fixed: Arc<Fixed>,
) -> anyhow::Result<Vec<Row>> {
    let inflight = engine.inflight_capacity();
    let bar = progress(samples.len());
    let rows: Vec<anyhow::Result<Row>> = futures::stream::iter(samples.iter().cloned())
        .map(|s| {
            let (engine, fixed, bar) = (engine.clone(), fixed.clone(), bar.clone());
            async move {
                let raw = infer_file(&engine, &s.image).await?;
                let spec = engine.spec.clone();
                let row = tokio::task::spawn_blocking(move || score(&spec, &raw, &s, &fixed, asks))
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
        .infer(
            bytes.into(),
            None,
            Default::default(),
            engine.lowest_priority(),
        )
        .await
        .with_context(|| format!("{}", path.display()))
}

fn read_gt(path: &Path) -> anyhow::Result<image::GrayImage> {
    Ok(image::open(path)
        .with_context(|| format!("cannot read GT map {}", path.display()))?
        .to_luma8())
}

/// A GT-like map file (GT or oracle mask) as the protocol reads it, at 224×224.
fn load_map(path: &Path) -> anyhow::Result<Vec<f64>> {
    let gray = read_gt(path)?;
    Ok(metrics::gt_map(gray.as_raw(), gray.width(), gray.height()))
}

/// The row keys of a map's three scores.
fn keys_of(map: &str) -> Option<&'static [&'static str; 3]> {
    Some(match map {
        "top1" => &["top1_KLD", "top1_SIM", "top1_NSS"],
        "gt" => &["gt_KLD", "gt_SIM", "gt_NSS"],
        "action" => &["action_KLD", "action_SIM", "action_NSS"],
        "uniform" => &["uniform_KLD", "uniform_SIM", "uniform_NSS"],
        "centre" => &["centre_KLD", "centre_SIM", "centre_NSS"],
        "object" => &["object_mask_KLD", "object_mask_SIM", "object_mask_NSS"],
        "part" => &["part_mask_KLD", "part_mask_SIM", "part_mask_NSS"],
        _ => return None,
    })
}

fn put(scores: &mut BTreeMap<&'static str, f64>, map: &str, v: metrics::MapScores) {
    let k = keys_of(map).expect("a known map");
    scores.insert(k[0], v.kld);
    scores.insert(k[1], v.sim);
    scores.insert(k[2], v.nss);
}

/// Scores of the oracle maps the sample has (`object_mask_*`, `part_mask_*`), each read like
/// a GT map and scored as the prediction against `gt`; none without mask files.
fn mask_scores(s: &Sample, gt: &[f64]) -> anyhow::Result<BTreeMap<&'static str, f64>> {
    let mut scores = BTreeMap::new();
    for (kind, path) in &s.masks {
        put(&mut scores, kind, metrics::score(&load_map(path)?, gt));
    }
    Ok(scores)
}

/// The actions of `object` in `parts` that touch another part than `action` does (every
/// other action of the object when `action`'s pair is not listed), in pair order.
fn rivals<'a>(parts: &'a Parts, action: &str, object: &str) -> Vec<&'a str> {
    let own = parts.get(&(action.to_string(), object.to_string()));
    parts
        .iter()
        .filter(|((a, o), part)| o == object && a != action && Some(*part) != own)
        .map(|((a, _), _)| a.as_str())
        .collect()
}

/// The best-ranked pair with `action` (the engine's own `action=` ranking: highest pair
/// score, ties to the lower pair index); `None` when the bundle has no pair with it.
fn best_pair_of_action(
    spec: &ModelSpec,
    probs: &crate::model::Scores,
    action: &str,
) -> Option<usize> {
    let given = intent::Resolved {
        action: Some(spec.manifest.action_index(action)?),
        ..Default::default()
    };
    intent::rank(spec, probs, &given, 1)
        .first()
        .and_then(|c| c.pair)
}

/// The map a robot gets for `action` on `object`: the pair if the bundle knows it, else the
/// best-ranked pair with the action.
fn pair_for(
    spec: &ModelSpec,
    probs: &crate::model::Scores,
    action: &str,
    object: &str,
) -> Option<usize> {
    pair_of(spec, action, object).or_else(|| best_pair_of_action(spec, probs, action))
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
    fixed: &Fixed,
    asks: Asks,
) -> anyhow::Result<Row> {
    let gt_path = s.gt.as_deref().expect("only samples with GT are scored");
    let gt = load_map(gt_path)?;
    let out = &raw.inference.output;
    let probs = spec.scores(&out.action_logits, &out.object_logits);
    let best = pp::top_k(&probs.pairs, 1)[0];
    let m = &spec.manifest;
    let mut scores = BTreeMap::new();
    let map_scores = |pair: usize| metrics::score(&grid_map(spec, raw, pair), &gt);
    put(&mut scores, "top1", map_scores(best));
    put(&mut scores, "uniform", metrics::score(&fixed.uniform, &gt));
    put(&mut scores, "centre", metrics::score(&fixed.centre, &gt));
    scores.extend(mask_scores(s, &gt)?);
    // The GT pair's map exists only where the bundle knows that pair.
    if asks.gt_pair
        && let Some(p) = pair_of(spec, &s.action, &s.object)
    {
        put(&mut scores, "gt", map_scores(p));
    }
    // The engine's own `action=` ranking picks the pair.
    if asks.action
        && let Some(pair) = best_pair_of_action(spec, &probs, &s.action)
    {
        put(&mut scores, "action", map_scores(pair));
    }
    // Part discrimination: the GT action's map against those of the object's actions on
    // other parts, by KLD against the GT.
    let rivals = rivals(&fixed.parts, &s.action, &s.object);
    if !rivals.is_empty()
        && let Some(own) = pair_for(spec, &probs, &s.action, &s.object)
    {
        let kld = |pair: usize| metrics::kld(&grid_map(spec, raw, pair), &gt);
        let own = kld(own);
        let wins: Vec<f64> = rivals
            .iter()
            .filter_map(|a| pair_for(spec, &probs, a, &s.object))
            .map(|p| metrics::win(own, kld(p)))
            .collect();
        if !wins.is_empty() {
            scores.insert(
                "part_discrimination",
                wins.iter().sum::<f64>() / wins.len() as f64,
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

    fn sample(masks: BTreeMap<&'static str, PathBuf>) -> Sample {
        Sample {
            image: "x.jpg".into(),
            action: "hold".into(),
            object: "cup".into(),
            gt: None,
            captions: vec![],
            masks,
        }
    }

    #[test]
    fn oracle_keys_are_absent_without_mask_files() {
        let gt = metrics::uniform();
        assert!(
            mask_scores(&sample(BTreeMap::new()), &gt)
                .unwrap()
                .is_empty()
        );
        // a mask file: scored like a GT map, as the prediction
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.png");
        image::GrayImage::from_fn(64, 48, |x, _| image::Luma([if x < 32 { 255 } else { 0 }]))
            .save(&path)
            .unwrap();
        let s = mask_scores(
            &sample([("part", path.clone())].into()),
            &load_map(&path).unwrap(),
        )
        .unwrap();
        assert_eq!(
            s.keys().copied().collect::<Vec<_>>(),
            ["part_mask_KLD", "part_mask_NSS", "part_mask_SIM"]
        );
        assert!(s["part_mask_KLD"].abs() < 1e-6, "{s:?}");
        assert!((s["part_mask_SIM"] - 1.0).abs() < 1e-9, "{s:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rivals_are_the_object_s_actions_on_other_parts() {
        let parts: Parts = [
            ("cut_with", "knife", "blade"),
            ("stick", "knife", "blade"),
            ("hold", "knife", "handle"),
            ("wash", "knife", "handle"),
            ("hold", "cup", "handle"),
        ]
        .iter()
        .map(|(a, o, p)| ((a.to_string(), o.to_string()), p.to_string()))
        .collect();
        assert_eq!(rivals(&parts, "cut_with", "knife"), ["hold", "wash"]);
        assert_eq!(rivals(&parts, "hold", "knife"), ["cut_with", "stick"]);
        // an unlisted pair: every other listed action of the object
        assert_eq!(
            rivals(&parts, "pick_up", "knife"),
            ["cut_with", "hold", "stick", "wash"]
        );
        assert!(rivals(&parts, "hold", "cup").is_empty());
        assert!(rivals(&Parts::new(), "hold", "cup").is_empty());
    }
}
