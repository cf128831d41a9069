//! `sea-serve replay FILE...`: runs a recording's inputs, with their options, through a
//! model (the `--model` bundle, `--vision-file` and the other model flags as for `serve`)
//! and reports what changed: the top-1 caption, any recorded intention's score beyond
//! `--tolerance`, the top-1 heatmap's IoU below `--min-iou`, or the error. Requests
//! that were refused for load or freshness (stale, superseded, overloaded, over budget,
//! past their deadline) are skipped: they say nothing about the model. Exits non-zero when
//! something changed — the check before swapping a model.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::Context as _;

use crate::config::ReplayArgs;
use crate::engine::{Engine, HeatmapData, HeatmapFormat, PredictRequest, Prediction};
use crate::error::SeaError;
use crate::record::format::{self, RequestRecord};
use crate::telemetry::Metrics;

/// Error codes that describe the server's load or a frame's age, not the model.
const TRANSIENT: [&str; 7] = [
    "stale",
    "superseded",
    "overloaded",
    "over_budget",
    "deadline_exceeded",
    "not_ready",
    "rate_limited",
];

/// One recorded request: its JSON, its input message and its heatmap's PNG.
#[derive(Default)]
struct Entry {
    request: Option<RequestRecord>,
    input: Option<(String, Vec<u8>)>,
    heatmap: Option<Vec<u8>>,
}

/// What replaying a whole recording found.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Summary {
    pub replayed: usize,
    pub skipped: usize,
    pub differ: usize,
}

/// Runs the command.
pub async fn run(args: ReplayArgs) -> anyhow::Result<()> {
    crate::telemetry::logging::init(false, None);
    let settings = args.model.settings()?;
    let engine =
        Engine::start(&settings, &args.model.model, None, Arc::new(Metrics::new())).await?;
    let info = engine.info();
    println!(
        "replaying {} file(s) against {} {} ({})",
        args.files.len(),
        info.name,
        info.version,
        info.vision_file
    );
    let mut total = Summary::default();
    for file in &args.files {
        let s = replay_file(&engine, file, &args).await?;
        total.replayed += s.replayed;
        total.skipped += s.skipped;
        total.differ += s.differ;
    }
    println!(
        "replayed {}, skipped {} (refused for load or freshness when recorded), differ {}",
        total.replayed, total.skipped, total.differ
    );
    anyhow::ensure!(
        total.differ == 0,
        "{} of {} replayed requests differ (--tolerance {}, --min-iou {})",
        total.differ,
        total.replayed,
        args.tolerance,
        args.min_iou
    );
    Ok(())
}

/// Reads one MCAP file's records, in order. A file cut short (a server killed while
/// recording) gives the records before the cut, with a warning.
fn entries(path: &Path) -> anyhow::Result<BTreeMap<u32, Entry>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut entries: BTreeMap<u32, Entry> = BTreeMap::new();
    let stream = mcap::MessageStream::new(&bytes)
        .with_context(|| format!("{}: not an MCAP file", path.display()))?;
    for message in stream {
        let m = match message {
            Ok(m) => m,
            Err(e) => {
                eprintln!(
                    "{}: read up to a damaged or cut-off part ({e}); the records before it are replayed",
                    path.display()
                );
                break;
            }
        };
        let e = entries.entry(m.sequence).or_default();
        match m.channel.topic.as_str() {
            format::REQUEST_TOPIC => {
                e.request = Some(serde_json::from_slice(&m.data).with_context(|| {
                    format!("{}: record {}: not a request", path.display(), m.sequence)
                })?)
            }
            format::HEATMAP_TOPIC => e.heatmap = Some(format::heatmap_of(&m.data)?),
            topic => e.input = Some((topic.to_string(), m.data.into_owned())),
        }
    }
    Ok(entries)
}

async fn replay_file(engine: &Engine, path: &Path, args: &ReplayArgs) -> anyhow::Result<Summary> {
    let mut summary = Summary::default();
    for (sequence, e) in entries(path)? {
        let (Some(request), Some((topic, data))) = (e.request, e.input) else {
            eprintln!(
                "{}#{sequence}: incomplete (a write failed), skipped",
                path.display()
            );
            summary.skipped += 1;
            continue;
        };
        let recorded_code = request.error.as_ref().map(|e| e.code.as_str());
        if recorded_code.is_some_and(|c| TRANSIENT.contains(&c)) {
            summary.skipped += 1;
            continue;
        }
        summary.replayed += 1;
        let image = format::input_of(&topic, &data, &request.input)?;
        let mut options = request.options.to_engine()?;
        // The same number of intentions as answered (the recorded server's default, when the
        // request asked none), at the level it ran at.
        if let Some(a) = &request.answer {
            options.top_k = options.top_k.or(Some(a.predictions.len()));
        }
        options.priority.level = request.options.priority;
        if e.heatmap.is_some() {
            options.heatmap = HeatmapFormat::U8; // the recorded PNG's levels, to compare
        }
        let answer = engine
            .predict(PredictRequest {
                image,
                options,
                deadline: None,
                freshness: Default::default(),
            })
            .await
            .map(|(p, _)| p);
        let changes = compare(&request, e.heatmap.as_deref(), &answer, args)?;
        if !changes.is_empty() {
            summary.differ += 1;
            let id = request.request_id.as_deref().unwrap_or("-");
            let via = request.transport.as_deref().unwrap_or("-");
            for c in changes {
                println!("{}#{sequence} (request {id}, {via}): {c}", path.display());
            }
        }
    }
    Ok(summary)
}

/// What changed between a recorded answer and the replayed one.
fn compare(
    recorded: &RequestRecord,
    heatmap: Option<&[u8]>,
    replayed: &Result<Prediction, SeaError>,
    args: &ReplayArgs,
) -> anyhow::Result<Vec<String>> {
    let (answer, p) = match (&recorded.answer, replayed) {
        (Some(a), Ok(p)) => (a, p),
        (None, Err(e)) if recorded.error.as_ref().is_some_and(|r| r.code == e.code()) => {
            return Ok(vec![]);
        }
        (_, Err(e)) => return Ok(vec![format!("now fails: {} ({e})", e.code())]),
        (None, Ok(_)) => {
            let code = recorded.error.as_ref().map_or("", |e| e.code.as_str());
            return Ok(vec![format!("was {code}, now answered")]);
        }
    };
    let mut changes = Vec::new();
    let top = |captions: Vec<&str>| captions.first().map(|c| c.to_string()).unwrap_or_default();
    let (was, now) = (
        top(answer
            .predictions
            .iter()
            .map(|i| i.caption.as_str())
            .collect()),
        top(p.predictions.iter().map(|i| i.caption.as_str()).collect()),
    );
    if was != now {
        changes.push(format!("top-1 {was:?} → {now:?}"));
    }
    for i in &answer.predictions {
        match p.predictions.iter().find(|n| n.caption == i.caption) {
            Some(n) if (n.score - i.score).abs() > args.tolerance => changes.push(format!(
                "score of {:?} {:.4} → {:.4}",
                i.caption, i.score, n.score
            )),
            Some(_) => {}
            None => changes.push(format!(
                "{:?} left the top {}",
                i.caption,
                p.predictions.len()
            )),
        }
    }
    if let Some(png) = heatmap {
        let map = p.predictions.first().and_then(|i| i.heatmap.as_ref());
        match map.map(|m| (m.width, m.height, &m.data)) {
            Some((w, h, HeatmapData::U8(levels))) => {
                let old = image::load_from_memory_with_format(png, image::ImageFormat::Png)
                    .context("a recorded heatmap is not a PNG")?
                    .to_luma8();
                if old.dimensions() != (w, h) {
                    changes.push(format!(
                        "top-1 heatmap {}x{} → {w}x{h}",
                        old.width(),
                        old.height()
                    ));
                } else {
                    let iou = iou(old.as_raw(), levels);
                    if iou < args.min_iou {
                        changes.push(format!("top-1 heatmap IoU {iou:.3} < {}", args.min_iou));
                    }
                }
            }
            _ => changes.push("top-1 heatmap missing".into()),
        }
    }
    Ok(changes)
}

/// Intersection over union of two maps' halves (levels ≥ 128); 1 when both are empty.
pub fn iou(a: &[u8], b: &[u8]) -> f64 {
    let (mut both, mut either) = (0u64, 0u64);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (*x >= 128, *y >= 128);
        both += u64::from(x && y);
        either += u64::from(x || y);
    }
    if either == 0 {
        1.0
    } else {
        both as f64 / either as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_counts_the_upper_halves() {
        assert_eq!(iou(&[0, 0], &[0, 0]), 1.0);
        assert_eq!(iou(&[255, 0, 200, 0], &[255, 0, 0, 130]), 1.0 / 3.0);
        assert_eq!(iou(&[127, 128], &[128, 128]), 0.5);
    }
}
