//! AGD20K's test layout (real or synthetic):
//! `<root>/<Seen|Unseen>/testset/egocentric/<action>/<object>/<stem>.{jpg,jpeg,png}` with
//! ground truth at `.../testset/GT/<action>/<object>/<stem>.png`, plus SEA's optional
//! `<root>/<split>/captions.json` (`{"images": [{"image", "action", "object", "captions"}]}`),
//! the optional oracle maps of the synthetic generator at
//! `.../testset/masks/{object,part}/<action>/<object>/<stem>.png` and the optional
//! `<root>/<split>/parts.json` (`{"format": "sea-parts/1", "pairs": {"action/object": part}}`).

use std::collections::{BTreeMap, HashMap};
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
    /// Oracle maps by kind (`"object"`, `"part"`), where the dataset has them (synthetic
    /// data does, real AGD20K does not).
    pub masks: BTreeMap<&'static str, PathBuf>,
}

/// The part each (action, object) pair touches, from `parts.json`.
pub type Parts = BTreeMap<(String, String), String>;

/// Kinds of oracle map, as the folders under `testset/masks/` name them.
pub const MASK_KINDS: [&str; 2] = ["object", "part"];

/// The test split of one dataset.
#[derive(Debug)]
pub struct TestSplit {
    /// `<root>/<Seen|Unseen>`, as found on disk.
    pub dir: PathBuf,
    pub samples: Vec<Sample>,
    /// `parts.json`'s pairs; empty when the split has no such file.
    pub parts: Parts,
}

#[derive(Deserialize)]
struct PartsFile {
    format: String,
    pairs: BTreeMap<String, String>,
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
    let masks_root = dir.join("testset").join("masks");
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
                let masks = MASK_KINDS
                    .iter()
                    .map(|&kind| {
                        let p = masks_root
                            .join(kind)
                            .join(&action)
                            .join(&object)
                            .join(format!("{stem}.png"));
                        (kind, p)
                    })
                    .filter(|(_, p)| p.is_file())
                    .collect();
                samples.push(Sample {
                    image: img.clone(),
                    action: action.clone(),
                    object: object.clone(),
                    gt: gt.is_file().then_some(gt),
                    captions: caps,
                    masks,
                });
            }
        }
    }
    let parts = load_parts(&dir.join("parts.json"))?;
    Ok(TestSplit {
        dir,
        samples,
        parts,
    })
}

/// Reads `parts.json` (empty when there is none).
pub fn load_parts(path: &Path) -> anyhow::Result<Parts> {
    if !path.is_file() {
        return Ok(Parts::new());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file: PartsFile = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a SEA parts file", path.display()))?;
    if file.format != "sea-parts/1" {
        bail!(
            "{}: format {:?}, expected \"sea-parts/1\"",
            path.display(),
            file.format
        );
    }
    file.pairs
        .into_iter()
        .map(|(k, part)| match k.split_once('/') {
            Some((a, o)) => Ok(((a.to_string(), o.to_string()), part)),
            None => bail!("{}: pair {k:?} is not \"action/object\"", path.display()),
        })
        .collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh folder, removed when dropped.
    fn scratch(name: &str) -> tempfile::TempDir {
        tempfile::Builder::new()
            .prefix(&format!("sea-eval-ds-{name}-"))
            .tempdir()
            .unwrap()
    }

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"").unwrap();
    }

    #[test]
    fn parts_json_is_parsed_by_pair() {
        let dir = scratch("parts");
        let d = dir.path();
        let f = d.join("parts.json");
        std::fs::write(
            &f,
            r#"{"format": "sea-parts/1", "pairs": {"cut_with/knife": "blade", "hold/knife": "handle"}}"#,
        )
        .unwrap();
        let parts = load_parts(&f).unwrap();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[&("cut_with".into(), "knife".into())], "blade");
        assert_eq!(parts[&("hold".into(), "knife".into())], "handle");
        // no file: no parts
        assert!(load_parts(&d.join("none.json")).unwrap().is_empty());
        std::fs::write(&f, r#"{"format": "sea-parts/2", "pairs": {}}"#).unwrap();
        assert!(format!("{:#}", load_parts(&f).unwrap_err()).contains("sea-parts/1"));
        std::fs::write(
            &f,
            r#"{"format": "sea-parts/1", "pairs": {"knife": "blade"}}"#,
        )
        .unwrap();
        assert!(format!("{:#}", load_parts(&f).unwrap_err()).contains("action/object"));
    }

    #[test]
    fn masks_and_parts_are_attached_where_they_exist() {
        let dir = scratch("masks");
        let d = dir.path();
        let t = d.join("Seen/testset");
        for stem in ["a", "b"] {
            touch(&t.join(format!("egocentric/hold/cup/{stem}.jpg")));
            touch(&t.join(format!("GT/hold/cup/{stem}.png")));
        }
        // no masks folder, no parts.json: nothing attached
        let split = load(d, "seen").unwrap();
        assert!(split.samples.iter().all(|s| s.masks.is_empty()));
        assert!(split.parts.is_empty());
        touch(&t.join("masks/object/hold/cup/a.png"));
        touch(&t.join("masks/part/hold/cup/a.png"));
        touch(&t.join("masks/part/hold/cup/b.png"));
        std::fs::write(
            d.join("Seen/parts.json"),
            r#"{"format": "sea-parts/1", "pairs": {"hold/cup": "handle"}}"#,
        )
        .unwrap();
        let split = load(d, "seen").unwrap();
        let kinds = |i: usize| split.samples[i].masks.keys().copied().collect::<Vec<_>>();
        assert_eq!(kinds(0), ["object", "part"]);
        assert_eq!(kinds(1), ["part"]);
        assert_eq!(
            split.samples[1].masks["part"],
            t.join("masks/part/hold/cup/b.png")
        );
        assert_eq!(split.parts.len(), 1);
    }
}
