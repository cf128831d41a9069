//! What a model repository folder holds: Triton's layout, `DIR/<name>/<version>/` bundle
//! folders (numeric versions), an optional `DIR/<name>/config.json` of per-model overrides,
//! and a bare bundle folder `DIR/<name>/manifest.json` as the model's version 1. A bundle
//! served on its own (`--model PATH`) is a repository of one model named by its manifest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::engine::ModelSettings;
use crate::engine::priority::QueuePolicy;
use crate::error::{Result, SeaError};

/// Where the models come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// One bundle folder, served under its manifest's name and version.
    Bundle(PathBuf),
    /// A repository folder of `<name>/<version>/` bundles.
    Folder(PathBuf),
}

/// A version label and its order: numeric versions by value, above any other label.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Version {
    number: Option<u64>,
    label: String,
}

impl Version {
    pub fn new(label: &str) -> Version {
        Version {
            number: label.parse().ok(),
            label: label.to_string(),
        }
    }

    pub fn as_str(&self) -> &str {
        &self.label
    }
}

/// Which versions of a model are served (Triton's `version_policy`, same JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum VersionPolicy {
    /// The `num_versions` highest versions.
    Latest { num_versions: usize },
    /// Every version.
    All {},
    /// Exactly these versions.
    Specific { versions: Vec<u64> },
}

impl Default for VersionPolicy {
    fn default() -> Self {
        VersionPolicy::Latest { num_versions: 1 }
    }
}

impl VersionPolicy {
    /// The versions this policy serves out of those present.
    pub fn select<'a>(
        &self,
        present: impl DoubleEndedIterator<Item = &'a Version>,
    ) -> Vec<Version> {
        match self {
            VersionPolicy::Latest { num_versions } => {
                present.rev().take(*num_versions).cloned().collect()
            }
            VersionPolicy::All {} => present.cloned().collect(),
            VersionPolicy::Specific { versions } => present
                .filter(|v| v.number.is_some_and(|n| versions.contains(&n)))
                .cloned()
                .collect(),
        }
    }
}

/// `DIR/<name>/config.json`: per-model overrides of the server's flags (every key optional).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub max_batch_size: Option<usize>,
    pub max_queue_delay_us: Option<u64>,
    pub max_queue_size: Option<usize>,
    pub instances: Option<usize>,
    pub intra_threads: Option<usize>,
    /// Vision file key in the manifest's `files` (e.g. `vision_int8`).
    pub vision_file: Option<String>,
    #[serde(default)]
    pub version_policy: VersionPolicy,
    /// Per priority level (`"2": {...}`), Triton's `priority_queue_policy`: over the
    /// server's `--queue-policy` field by field.
    #[serde(default)]
    pub priority_queue_policy: BTreeMap<u8, QueuePolicy>,
}

impl ModelConfig {
    /// The server's settings with this model's overrides; a queue policy of a level the
    /// server lacks is refused.
    pub fn apply(&self, defaults: &ModelSettings) -> Result<ModelSettings> {
        let mut s = defaults.clone();
        let b = &mut s.engine.batcher;
        let policies: Vec<_> = self
            .priority_queue_policy
            .iter()
            .map(|(l, p)| (*l, *p))
            .collect();
        b.levels
            .override_policies(&policies)
            .map_err(|e| SeaError::Bundle(format!("config.json priority_queue_policy: {e}")))?;
        b.max_batch_size = self.max_batch_size.unwrap_or(b.max_batch_size).max(1);
        b.max_queue_size = self.max_queue_size.unwrap_or(b.max_queue_size).max(1);
        if let Some(us) = self.max_queue_delay_us {
            b.max_queue_delay = std::time::Duration::from_micros(us);
        }
        if let Some(n) = self.instances {
            s.load.instances = n.max(1);
            if self.intra_threads.is_none() {
                s.load.intra_threads = (num_cpus::get() / s.load.instances).max(1);
            }
        }
        if let Some(n) = self.intra_threads {
            s.load.intra_threads = n.max(1);
        }
        if let Some(f) = &self.vision_file {
            s.load.vision_file.clone_from(f);
        }
        Ok(s)
    }
}

/// One model as found on disk.
#[derive(Debug, Clone)]
pub struct ModelDir {
    pub config: ModelConfig,
    /// Every version present, with its bundle folder and when its files last changed.
    pub versions: BTreeMap<Version, (PathBuf, Option<SystemTime>)>,
}

/// Every model of the source, by name; a model whose folder cannot be read (a bad
/// `config.json`) maps to its reason.
pub fn scan(source: &Source) -> Result<BTreeMap<String, Result<ModelDir>>> {
    match source {
        Source::Bundle(dir) => Ok(BTreeMap::from([match bundle_id(dir) {
            Ok((name, version)) => (
                name,
                Ok(ModelDir {
                    config: ModelConfig::default(),
                    versions: BTreeMap::from([(
                        Version::new(&version),
                        (dir.clone(), modified(dir)),
                    )]),
                }),
            ),
            Err(e) => (folder_name(dir), Err(e)),
        }])),
        Source::Folder(root) => {
            let entries = std::fs::read_dir(root).map_err(|e| {
                SeaError::Bundle(format!(
                    "model repository {}: cannot read it: {e}",
                    root.display()
                ))
            })?;
            let mut models = BTreeMap::new();
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if entry.path().is_dir() && valid_name(&name) {
                    models.insert(name, scan_model(&entry.path()));
                }
            }
            Ok(models)
        }
    }
}

/// One model folder of a repository.
fn scan_model(dir: &Path) -> Result<ModelDir> {
    let config_path = dir.join("config.json");
    let config = match std::fs::read_to_string(&config_path) {
        Ok(text) => serde_json::from_str(&text)
            .map_err(|e| SeaError::Bundle(format!("{}: {e}", config_path.display())))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => ModelConfig::default(),
        Err(e) => {
            return Err(SeaError::Bundle(format!("{}: {e}", config_path.display())));
        }
    };
    let mut versions = BTreeMap::new();
    if dir.join("manifest.json").is_file() {
        versions.insert(Version::new("1"), (dir.to_path_buf(), modified(dir)));
    } else if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let label = entry.file_name().to_string_lossy().into_owned();
            if entry.path().is_dir() && label.parse::<u64>().is_ok() {
                versions.insert(
                    Version::new(&label),
                    (entry.path(), modified(&entry.path())),
                );
            }
        }
    }
    Ok(ModelDir { config, versions })
}

/// Folder names that are model names (no hidden folders, nothing a URL path would mangle).
fn valid_name(name: &str) -> bool {
    !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

/// A bundle's own name and version, from one read of its manifest (the folder name when
/// the manifest has none). An unreadable manifest is the bundle's error, not a reason to
/// name it after its folder: a manifest read mid-write during a reload would otherwise
/// swap the served model for one of another name (found by the SIGHUP-storm test).
fn bundle_id(dir: &Path) -> Result<(String, String)> {
    let path = dir.join("manifest.json");
    let manifest: serde_json::Value = std::fs::read_to_string(&path)
        .map_err(|e| e.to_string())
        .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
        .map_err(|e| SeaError::Bundle(format!("{}: {e}", path.display())))?;
    let field = |k: &str| manifest[k].as_str().map(str::to_string);
    Ok((
        field("name").unwrap_or_else(|| folder_name(dir)),
        field("version").unwrap_or_else(|| "1".into()),
    ))
}

fn folder_name(dir: &Path) -> String {
    dir.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into())
}

/// When the bundle's files last changed (the latest of them).
fn modified(dir: &Path) -> Option<SystemTime> {
    std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .filter_map(|e| e.metadata().ok()?.modified().ok())
        .max()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_pick_versions_like_triton() {
        let present: Vec<Version> = ["1", "2", "10"].iter().map(|v| Version::new(v)).collect();
        let pick = |p: VersionPolicy| -> Vec<String> {
            p.select(present.iter())
                .iter()
                .map(|v| v.as_str().to_string())
                .collect()
        };
        assert_eq!(pick(VersionPolicy::default()), ["10"]);
        assert_eq!(pick(VersionPolicy::Latest { num_versions: 2 }), ["10", "2"]);
        assert_eq!(pick(VersionPolicy::All {}), ["1", "2", "10"]);
        assert_eq!(
            pick(VersionPolicy::Specific {
                versions: vec![1, 7]
            }),
            ["1"]
        );
    }

    #[test]
    fn config_json_is_triton_shaped_and_strict() {
        let c: ModelConfig = serde_json::from_str(
            r#"{"max_batch_size": 4, "version_policy": {"specific": {"versions": [2]}}}"#,
        )
        .unwrap();
        assert_eq!(c.max_batch_size, Some(4));
        assert_eq!(
            c.version_policy,
            VersionPolicy::Specific { versions: vec![2] }
        );
        let all: ModelConfig = serde_json::from_str(r#"{"version_policy": {"all": {}}}"#).unwrap();
        assert_eq!(all.version_policy, VersionPolicy::All {});
        assert!(serde_json::from_str::<ModelConfig>(r#"{"max_batch": 4}"#).is_err());
        let queued: ModelConfig = serde_json::from_str(
            r#"{"priority_queue_policy": {"2": {"max_queue_size": 8, "when_full": "wait"}}}"#,
        )
        .unwrap();
        assert_eq!(queued.priority_queue_policy[&2].max_queue_size, Some(8));
        assert!(
            serde_json::from_str::<ModelConfig>(
                r#"{"priority_queue_policy": {"2": {"when_full": "later"}}}"#
            )
            .is_err()
        );
    }
}
