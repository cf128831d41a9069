//! AGD20K's test layout (real or synthetic):
//! `<root>/<Seen|Unseen>/testset/egocentric/<action>/<object>/<stem>.{jpg,jpeg,png}` with
//! ground truth at `.../testset/GT/<action>/<object>/<stem>.png`, plus SEA's optional
//! `<root>/<split>/captions.json` (`{"images": [{"image", "action", "object", "captions"}]}`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::Deserialize;

const IMAGE_EXTS: [&str; 3] = ["jpg", "jpeg", "png"];

/// One test image with its labels, ground-truth map and reference captions.
#[derive(Debug, Clone)]
pub struct Sample {
    pub image: PathBuf,
    pub action: String,
    pub object: String,
    /// The GT heatmap; samples without one are not scored (the protocol).
    pub gt: Option<PathBuf>,
    pub captions: Vec<String>,
}

/// The test split of one dataset.
#[derive(Debug)]
pub struct TestSplit {
    /// `<root>/<Seen|Unseen>`, as found on disk.
    pub dir: PathBuf,
    pub samples: Vec<Sample>,
}

#[derive(Deserialize)]
struct CaptionsFile {
    images: Vec<CaptionEntry>,
}

#[derive(Deserialize)]
struct CaptionEntry {
    image: String,
    action: String,
    object: String,
    captions: Vec<String>,
}

fn sorted_entries(dir: &Path, want_dirs: bool) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let p = e?.path();
        if p.is_dir() == want_dirs {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

fn name(p: &Path) -> String {
    p.file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned()
}

/// Finds `<root>/<split>` with AGD20K's spelling (`Seen`, `Unseen`), any case accepted.
fn split_dir(root: &Path, split: &str) -> anyhow::Result<PathBuf> {
    for p in sorted_entries(root, true)? {
        if name(&p).eq_ignore_ascii_case(split) {
            return Ok(p);
        }
    }
    bail!(
        "{}: no {split} folder (expected AGD20K layout: <root>/{{Seen,Unseen}}/testset/...)",
        root.display()
    )
}

/// Scans the test split and attaches GT maps and captions.
pub fn load(root: &Path, split: &str) -> anyhow::Result<TestSplit> {
    let dir = split_dir(root, split)?;
    let ego = dir.join("testset").join("egocentric");
    let gt_root = dir.join("testset").join("GT");
    if !ego.is_dir() {
        bail!(
            "{}: missing (expected <action>/<object>/*.jpg)",
            ego.display()
        );
    }
    let captions = load_captions(&dir.join("captions.json"))?;
    let mut samples = Vec::new();
    for adir in sorted_entries(&ego, true)? {
        for odir in sorted_entries(&adir, true)? {
            let (action, object) = (name(&adir), name(&odir));
            for img in sorted_entries(&odir, false)? {
                let ext = img.extension().unwrap_or_default().to_string_lossy();
                if !IMAGE_EXTS.contains(&ext.to_ascii_lowercase().as_str()) {
                    continue;
                }
                let stem = img.file_stem().unwrap_or_default().to_string_lossy();
                let gt = gt_root
                    .join(&action)
                    .join(&object)
                    .join(format!("{stem}.png"));
                let key = img.strip_prefix(&dir).unwrap_or(&img).to_string_lossy();
                let caps = match captions.get(key.as_ref()) {
                    Some(c) if c.action != action || c.object != object => bail!(
                        "{}: captions.json labels {key} ({}, {}) but its folder says ({action}, {object})",
                        dir.display(),
                        c.action,
                        c.object
                    ),
                    Some(c) => c.captions.clone(),
                    None => Vec::new(),
                };
                samples.push(Sample {
                    image: img.clone(),
                    action: action.clone(),
                    object: object.clone(),
                    gt: gt.is_file().then_some(gt),
                    captions: caps,
                });
            }
        }
    }
    Ok(TestSplit { dir, samples })
}

fn load_captions(path: &Path) -> anyhow::Result<HashMap<String, CaptionEntry>> {
    if !path.is_file() {
        return Ok(HashMap::new());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file: CaptionsFile = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a SEA captions file", path.display()))?;
    Ok(file
        .images
        .into_iter()
        .map(|e| (e.image.clone(), e))
        .collect())
}
