//! The model repository: which models and versions this server serves, each with its own
//! engine (batcher, instances, limits). Models are found on disk (`layout`), loaded at
//! start-up, and loaded, reloaded and unloaded later without a restart under Triton's model
//! control modes (`none`, `explicit`, `poll`). Every transport resolves a request's model
//! here ([`Repository::engine`]); changes are serialised, and a version that fails to load
//! is refused with its reason while the version before it keeps serving.

pub mod layout;

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant, SystemTime};

use serde::Serialize;

use crate::engine::{Engine, ModelId, ModelInfo, ModelSettings};
use crate::error::{Result, SeaError};
use crate::telemetry::Metrics;
pub use layout::{ModelConfig, Source, Version, VersionPolicy};

/// Triton's model control modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ModelControl {
    /// Load every model at start-up; no changes afterwards (hot reload excepted).
    #[default]
    None,
    /// Load the `--load-model` models at start-up; the load/unload API changes the rest.
    Explicit,
    /// Load every model at start-up and follow the folder: new versions load, removed ones
    /// unload, broken ones are refused.
    Poll,
}

/// How the repository is run (built once from the flags).
#[derive(Debug, Clone)]
pub struct RepositorySettings {
    pub source: Source,
    pub control: ModelControl,
    /// `explicit`: the models loaded at start-up (`*`: all).
    pub startup_models: Vec<String>,
    /// The model of the routes without a name (`/v1/affordance`); unset: the only model.
    pub default_model: Option<String>,
    /// Models readiness waits for; unset: those loaded at start-up.
    pub required: Option<Vec<String>>,
    /// `poll`: how often the folder is read.
    pub poll_interval: Duration,
    /// How long an unload waits for the requests in flight before freeing the sessions.
    pub unload_timeout: Duration,
    /// The server's model flags, which `config.json` overrides per model.
    pub model: ModelSettings,
}

/// One model version's state.
#[derive(Clone)]
enum Slot {
    Loading,
    Ready(Arc<Engine>),
    /// No new requests; those in flight finish, then the sessions are freed.
    Unloading(Arc<Engine>),
    /// Refused, and the files' time it was refused at (`poll` retries only changed files).
    Failed {
        reason: String,
        stamp: Option<SystemTime>,
    },
}

/// One row of the repository index (Triton's `RepositoryIndex`).
#[derive(Debug, Clone, Serialize, PartialEq, Eq, utoipa::ToSchema)]
pub struct IndexEntry {
    pub name: String,
    pub version: String,
    /// `READY`, `LOADING`, `UNLOADING` or `UNAVAILABLE`.
    pub state: String,
    /// Why it is not ready (empty when it is).
    pub reason: String,
}

/// What a refresh of one model does with versions that are already there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Refresh {
    /// `poll`: load new versions; skip refused ones whose files have not changed.
    Poll,
    /// Load: load what is not loaded (retrying refused versions); loaded ones stay.
    Load,
    /// Hot reload: read every served version from disk again and swap it in.
    Reload,
}

type Table = BTreeMap<String, BTreeMap<Version, Slot>>;

/// The served models.
pub struct Repository {
    settings: RepositorySettings,
    metrics: Arc<Metrics>,
    table: RwLock<Table>,
    required: RwLock<BTreeSet<String>>,
    /// Where the models are (a hot reload of a lone bundle may move it).
    source: RwLock<Source>,
    /// Serialises changes.
    changes: tokio::sync::Mutex<()>,
}

impl Repository {
    pub fn new(settings: RepositorySettings, metrics: Arc<Metrics>) -> Repository {
        Repository {
            source: RwLock::new(settings.source.clone()),
            changes: tokio::sync::Mutex::new(()),
            settings,
            metrics,
            table: RwLock::new(BTreeMap::new()),
            required: RwLock::new(BTreeSet::new()),
        }
    }

    pub fn control(&self) -> ModelControl {
        self.settings.control
    }

    pub fn poll_interval(&self) -> Duration {
        self.settings.poll_interval
    }

    /// The memory budget every served model's requests share.
    pub fn memory_budget(&self) -> &crate::engine::budget::MemoryBudget {
        &self.settings.model.shared.budget
    }

    /// The recorder the engines offer their predictions to (`--record`).
    pub fn recorder(&self) -> Option<&Arc<dyn crate::engine::record::Recorder>> {
        self.settings.model.shared.recorder.as_ref()
    }

    /// Signalled when an instance of any served model goes down or comes back.
    pub fn instances_changed(&self) -> Arc<tokio::sync::Notify> {
        self.settings.model.shared.instances_changed.clone()
    }

    /// Start-up: loads what the control mode says and fixes the required models. Fails on
    /// the first model that cannot be loaded (Triton's `--exit-on-error`).
    pub async fn load_initial(&self) -> Result<Vec<Arc<ModelInfo>>> {
        let _changing = self.changes.lock().await;
        let disk = layout::scan(&self.source())?;
        let names: Vec<String> = match self.settings.control {
            ModelControl::Explicit if !self.settings.startup_models.iter().any(|m| m == "*") => {
                self.settings.startup_models.clone()
            }
            _ => disk.keys().cloned().collect(),
        };
        for name in &names {
            self.refresh(name, disk.get(name), Refresh::Load).await?;
        }
        let required = self.settings.required.clone().unwrap_or(names);
        *self.required.write().unwrap_or_else(|p| p.into_inner()) = required.into_iter().collect();
        Ok(self
            .ready_engines()
            .iter()
            .map(|e| e.info().clone())
            .collect())
    }

    /// Triton's load: loads (or retries) the versions the model's policy selects; already
    /// loaded versions stay as they are. Refused in the `none` and `poll` modes.
    pub async fn load(&self, name: &str) -> Result<()> {
        self.check_control()?;
        let _changing = self.changes.lock().await;
        let disk = layout::scan(&self.source())?;
        self.refresh(name, disk.get(name), Refresh::Load).await
    }

    /// Triton's unload: new requests for the model get `NotReady` (503 / UNAVAILABLE), those
    /// in flight finish, then its sessions are freed and it is gone (404 / NOT_FOUND).
    pub async fn unload(&self, name: &str) -> Result<()> {
        self.check_control()?;
        let _changing = self.changes.lock().await;
        let known =
            self.read().contains_key(name) || layout::scan(&self.source())?.contains_key(name);
        if !known {
            return Err(self.not_found(name));
        }
        self.unload_model(name).await;
        Ok(())
    }

    /// Hot reload (`POST /admin/reload`, SIGHUP): reads the served versions of `name` (default:
    /// every model) from disk again and swaps them in; `bundle` replaces a lone bundle's folder.
    /// On error the serving versions stay.
    pub async fn reload(
        &self,
        name: Option<&str>,
        bundle: Option<PathBuf>,
    ) -> Result<Vec<Arc<ModelInfo>>> {
        let _changing = self.changes.lock().await;
        let mut source = self.source();
        if let Some(dir) = bundle {
            match source {
                Source::Bundle(_) => source = Source::Bundle(dir),
                Source::Folder(_) => {
                    return Err(SeaError::BadRequest(
                        "a model repository reloads its own folders: put the bundle in \
                         DIR/<name>/<version>/ and load or reload that model"
                            .into(),
                    ));
                }
            }
        }
        let disk = layout::scan(&source)?;
        let served: Vec<String> = self.read().keys().cloned().collect();
        let names: Vec<String> = match (name, &source) {
            // A repository reloads what it serves (a reload is not a load).
            (Some(n), Source::Folder(_)) if served.iter().any(|s| s == n) => vec![n.to_string()],
            (Some(n), Source::Folder(_)) => return Err(self.not_found(n)),
            (None, Source::Folder(_)) => served,
            // A lone bundle may have been renamed: its model is whatever the folder holds now.
            (_, Source::Bundle(_)) => disk.keys().cloned().collect(),
        };
        for n in &names {
            self.refresh(n, disk.get(n), Refresh::Reload).await?;
        }
        *self.source.write().unwrap_or_else(|p| p.into_inner()) = source.clone();
        if matches!(source, Source::Bundle(_)) {
            self.unload_missing(&disk).await;
        }
        let table = self.read();
        Ok(names
            .iter()
            .filter_map(|n| latest_ready(table.get(n)?))
            .map(|e| e.info().clone())
            .collect())
    }

    /// `poll`: applies the folder's changes. Errors are logged and shown in the index; the
    /// versions serving before keep serving.
    pub async fn poll(&self) {
        let _changing = self.changes.lock().await;
        let disk = match layout::scan(&self.source()) {
            Ok(d) => d,
            Err(e) => return tracing::warn!(error = %e, "model repository unreadable"),
        };
        for (name, dir) in &disk {
            if let Err(e) = self.refresh(name, Some(dir), Refresh::Poll).await {
                tracing::warn!(model = %name, error = %e, "model version refused");
            }
        }
        self.unload_missing(&disk).await;
    }

    /// Unloads the served models that are no longer on disk.
    async fn unload_missing<T>(&self, disk: &BTreeMap<String, T>) {
        let gone: Vec<String> = self
            .read()
            .keys()
            .filter(|n| !disk.contains_key(*n))
            .cloned()
            .collect();
        for name in gone {
            tracing::info!(model = %name, "model no longer in the repository: unloading");
            self.unload_model(&name).await;
        }
    }

    /// The engine that answers a request for `name` (empty: the default model) at
    /// `version` (empty: the highest ready one).
    pub fn engine(&self, name: &str, version: &str) -> Result<Arc<Engine>> {
        self.find(name, version, false)
    }

    /// A served model's metadata (an unloading one's too: it is still true).
    pub fn info(&self, name: &str, version: &str) -> Result<Arc<ModelInfo>> {
        self.find(name, version, true).map(|e| e.info().clone())
    }

    /// The ready versions of `name`, highest last.
    pub fn ready_versions(&self, name: &str) -> Vec<String> {
        let table = self.read();
        let Some(versions) = table.get(name) else {
            return Vec::new();
        };
        versions
            .iter()
            .filter(|(_, s)| matches!(s, Slot::Ready(_)))
            .map(|(v, _)| v.as_str().to_string())
            .collect()
    }

    /// The version policy of `name` (its `config.json`, as on disk now).
    pub fn version_policy(&self, name: &str) -> VersionPolicy {
        layout::scan(&self.source())
            .ok()
            .and_then(|d| {
                d.get(name)?
                    .as_ref()
                    .ok()
                    .map(|d| d.config.version_policy.clone())
            })
            .unwrap_or_default()
    }

    /// Every required model has a ready version.
    pub fn is_ready(&self) -> bool {
        let table = self.read();
        let required = self.required.read().unwrap_or_else(|p| p.into_inner());
        required.iter().all(|n| {
            table
                .get(n)
                .and_then(latest_ready)
                .is_some_and(|e| e.is_serving())
        })
    }

    /// The models readiness waits for.
    pub fn required(&self) -> Vec<String> {
        let required = self.required.read().unwrap_or_else(|p| p.into_inner());
        required.iter().cloned().collect()
    }

    /// Every model version on disk or served, with its state (`ready_only`: only the
    /// ready ones).
    pub fn index(&self, ready_only: bool) -> Vec<IndexEntry> {
        let disk = layout::scan(&self.source()).unwrap_or_default();
        let table = self.read();
        let mut rows: BTreeMap<(String, Version), IndexEntry> = BTreeMap::new();
        for (name, dir) in &disk {
            let versions = dir.as_ref().map(|d| d.versions.keys().cloned().collect());
            let reason = match &dir {
                Ok(_) => "unloaded".to_string(),
                Err(e) => e.to_string(),
            };
            for v in versions.unwrap_or_else(|_: &SeaError| vec![Version::new("")]) {
                rows.insert(
                    (name.clone(), v.clone()),
                    entry(name, &v, "UNAVAILABLE", &reason),
                );
            }
        }
        for (name, versions) in table.iter() {
            for (v, slot) in versions {
                let (state, reason) = match slot {
                    Slot::Loading => ("LOADING", String::new()),
                    Slot::Ready(_) => ("READY", String::new()),
                    Slot::Unloading(_) => ("UNLOADING", String::new()),
                    Slot::Failed { reason, .. } => ("UNAVAILABLE", reason.clone()),
                };
                rows.insert((name.clone(), v.clone()), entry(name, v, state, &reason));
            }
        }
        rows.into_values()
            .filter(|r| !ready_only || r.state == "READY")
            .collect()
    }

    /// The name of the routes without one, if the server has a default model.
    pub fn default_name(&self) -> Result<String> {
        self.default_in(&self.read()).map(str::to_string)
    }

    /// The default model in `table`: `--default-model`, or the only served model.
    fn default_in<'t>(&'t self, table: &'t Table) -> Result<&'t str> {
        if let Some(d) = &self.settings.default_model {
            return Ok(d);
        }
        let mut served = table.iter().filter(|(_, vs)| {
            vs.values()
                .any(|s| matches!(s, Slot::Ready(_) | Slot::Unloading(_)))
        });
        match (served.next(), served.next()) {
            (Some((only, _)), None) => Ok(only),
            (None, _) => Err(SeaError::NotReady("no model is loaded".into())),
            _ => Err(SeaError::NotFound(format!(
                "this server has several models and no default: name one (models: {}), or \
                 start it with --default-model",
                ready_names(table).join(", ")
            ))),
        }
    }

    /// Removes every engine (shutdown), for draining.
    pub fn take_all(&self) -> Vec<Arc<Engine>> {
        let mut table = self.table.write().unwrap_or_else(|p| p.into_inner());
        let engines = table
            .values()
            .flat_map(|vs| vs.values())
            .filter_map(|s| match s {
                Slot::Ready(e) | Slot::Unloading(e) => Some(e.clone()),
                _ => None,
            })
            .collect();
        table.clear();
        engines
    }

    fn check_control(&self) -> Result<()> {
        match self.settings.control {
            ModelControl::Explicit => Ok(()),
            mode => Err(SeaError::ModelControl(format!(
                "explicit model load and unload are not allowed with --model-control {}",
                format!("{mode:?}").to_lowercase()
            ))),
        }
    }

    fn source(&self) -> Source {
        self.source
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, Table> {
        self.table.read().unwrap_or_else(|p| p.into_inner())
    }

    fn set(&self, name: &str, version: &Version, slot: Option<Slot>) {
        let mut table = self.table.write().unwrap_or_else(|p| p.into_inner());
        let versions = table.entry(name.to_string()).or_default();
        match slot {
            Some(s) => {
                versions.insert(version.clone(), s);
            }
            None => {
                versions.remove(version);
            }
        }
        if versions.is_empty() {
            table.remove(name);
        }
    }

    fn slot(&self, name: &str, version: &Version) -> Option<Slot> {
        self.read().get(name)?.get(version).cloned()
    }

    fn ready_engines(&self) -> Vec<Arc<Engine>> {
        self.read()
            .values()
            .flat_map(|vs| vs.values())
            .filter_map(|s| match s {
                Slot::Ready(e) => Some(e.clone()),
                _ => None,
            })
            .collect()
    }

    fn not_found(&self, name: &str) -> SeaError {
        not_found_in(&self.read(), name)
    }

    /// One read of the table, no allocation on success (the request path).
    fn find(&self, name: &str, version: &str, unloading_too: bool) -> Result<Arc<Engine>> {
        let table = self.read();
        let name = if name.is_empty() {
            self.default_in(&table)?
        } else {
            name
        };
        let Some(versions) = table.get(name) else {
            return Err(not_found_in(&table, name));
        };
        let unloading = || SeaError::NotReady(format!("model {name:?} is being unloaded"));
        let loading = || SeaError::NotReady(format!("model {name:?} is still loading"));
        if version.is_empty() {
            if let Some(e) = latest_ready(versions) {
                return Ok(e);
            }
            let slots: Vec<&Slot> = versions.values().collect();
            if let Some(Slot::Unloading(e)) = slots.iter().find(|s| matches!(s, Slot::Unloading(_)))
            {
                return if unloading_too {
                    Ok(e.clone())
                } else {
                    Err(unloading())
                };
            }
            if slots.iter().any(|s| matches!(s, Slot::Loading)) {
                return Err(loading());
            }
            let reasons: Vec<String> = slots
                .iter()
                .filter_map(|s| match s {
                    Slot::Failed { reason, .. } => Some(reason.clone()),
                    _ => None,
                })
                .collect();
            return Err(SeaError::NotFound(format!(
                "model {name:?} is unavailable: {}",
                reasons.join("; ")
            )));
        }
        match versions.get(&Version::new(version)) {
            Some(Slot::Ready(e)) => Ok(e.clone()),
            Some(Slot::Unloading(e)) if unloading_too => Ok(e.clone()),
            Some(Slot::Unloading(_)) => Err(unloading()),
            Some(Slot::Loading) => Err(loading()),
            Some(Slot::Failed { reason, .. }) => Err(SeaError::NotFound(format!(
                "model {name:?} version {version:?} is unavailable: {reason}"
            ))),
            None => Err(SeaError::NotFound(format!(
                "model {name:?} has no version {version:?} here (versions: {})",
                versions
                    .iter()
                    .filter(|(_, s)| matches!(s, Slot::Ready(_)))
                    .map(|(v, _)| v.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    }

    /// Brings one model in line with its folder under its version policy. New versions load
    /// (and warm) beside the serving ones; versions no longer selected unload once a
    /// selected one is ready (or when nothing is selected any more).
    async fn refresh(
        &self,
        name: &str,
        dir: Option<&Result<layout::ModelDir>>,
        how: Refresh,
    ) -> Result<()> {
        let dir = match dir {
            None => {
                let on_disk: Vec<String> = layout::scan(&self.source())
                    .map(|d| d.into_keys().collect())
                    .unwrap_or_default();
                return Err(SeaError::NotFound(format!(
                    "model {name:?} is not in the repository (it has: {})",
                    if on_disk.is_empty() {
                        "nothing".into()
                    } else {
                        on_disk.join(", ")
                    }
                )));
            }
            Some(Err(e)) => return Err(e.clone()),
            Some(Ok(d)) => d,
        };
        let wanted = dir.config.version_policy.select(dir.versions.keys());
        if wanted.is_empty() && how != Refresh::Poll && self.read().get(name).is_none() {
            return Err(SeaError::Bundle(format!(
                "model {name:?} has no version its policy selects ({} present)",
                dir.versions.len()
            )));
        }
        let settings = dir.config.apply(&self.settings.model)?;
        let mut refused = Vec::new();
        for v in &wanted {
            let (path, stamp) = &dir.versions[v];
            match (self.slot(name, v), how) {
                (Some(Slot::Ready(_)), Refresh::Poll | Refresh::Load) => continue,
                (Some(Slot::Failed { reason, stamp: s }), Refresh::Poll) if s == *stamp => {
                    refused.push(format!("version {}: {reason}", v.as_str()));
                    continue;
                }
                _ => {}
            }
            let previous = self.slot(name, v);
            if !matches!(previous, Some(Slot::Ready(_))) {
                self.set(name, v, Some(Slot::Loading));
            }
            let id = ModelId {
                name: name.to_string(),
                version: v.as_str().to_string(),
            };
            let started = Instant::now();
            match Engine::start(&settings, path, Some(id.clone()), self.metrics.clone()).await {
                Ok(engine) => {
                    let m = engine.info();
                    tracing::info!(model = %id, device = %m.device, pairs = m.pairs.len(),
                        load_ms = started.elapsed().as_millis() as u64, "model version warm, serving");
                    // A reload swaps: requests holding the old engine finish on it.
                    self.set(name, v, Some(Slot::Ready(Arc::new(engine))));
                }
                Err(e) => {
                    tracing::error!(model = %id, dir = %path.display(), error = %e, "model version refused");
                    refused.push(format!("version {}: {e}", v.as_str()));
                    let failed = Slot::Failed {
                        reason: e.to_string(),
                        stamp: *stamp,
                    };
                    // A reload that fails changes nothing: the serving engine stays, and a
                    // version it brought is not recorded.
                    match (&previous, how) {
                        (Some(Slot::Ready(_)), _) => {}
                        (_, Refresh::Reload) => self.set(name, v, previous.clone()),
                        _ => self.set(name, v, Some(failed)),
                    }
                }
            }
        }
        let selected_ready = wanted
            .iter()
            .any(|v| matches!(self.slot(name, v), Some(Slot::Ready(_))));
        if selected_ready || wanted.is_empty() {
            // (Versions and whether each is served; no engine handle is kept here, so an
            // unload sees only the requests in flight.)
            let stale: Vec<(Version, bool)> = self
                .read()
                .get(name)
                .map(|vs| {
                    vs.iter()
                        .filter(|(v, _)| !wanted.contains(v))
                        .map(|(v, s)| (v.clone(), matches!(s, Slot::Ready(_))))
                        .collect()
                })
                .unwrap_or_default();
            for (v, served) in stale {
                if served {
                    self.unload_version(name, &v).await;
                } else if matches!(self.slot(name, &v), Some(Slot::Failed { .. })) {
                    self.set(name, &v, None);
                }
            }
        }
        if refused.is_empty() {
            Ok(())
        } else {
            Err(SeaError::Bundle(format!(
                "model {name:?}: {}",
                refused.join("; ")
            )))
        }
    }

    async fn unload_model(&self, name: &str) {
        let versions: Vec<Version> = self
            .read()
            .get(name)
            .map(|vs| vs.keys().cloned().collect())
            .unwrap_or_default();
        for v in versions {
            self.unload_version(name, &v).await;
        }
    }

    /// Stops admission to one version, lets its requests in flight finish (within the
    /// unload timeout), frees its sessions and hands the memory back to the system.
    async fn unload_version(&self, name: &str, version: &Version) {
        let Some(Slot::Ready(engine)) = self.slot(name, version) else {
            self.set(name, version, None);
            return;
        };
        let id = format!("{name} version {}", version.as_str());
        self.set(name, version, Some(Slot::Unloading(engine.clone())));
        let until = Instant::now() + self.settings.unload_timeout;
        // Held here and in the slot; any more are requests in flight.
        while Arc::strong_count(&engine) > 2 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        self.set(name, version, None);
        self.metrics.forget_model(engine.metrics());
        match Arc::try_unwrap(engine) {
            Ok(engine) => {
                let _ = tokio::task::spawn_blocking(move || {
                    engine.shutdown();
                    crate::alloc::return_freed_memory();
                })
                .await;
                tracing::info!(model = %id, "model version unloaded, sessions freed");
            }
            Err(_) => tracing::warn!(model = %id,
                "model version unloaded with requests still in flight past the unload timeout; \
                 its sessions are freed when the last one finishes"),
        }
    }
}

fn entry(name: &str, version: &Version, state: &str, reason: &str) -> IndexEntry {
    IndexEntry {
        name: name.to_string(),
        version: version.as_str().to_string(),
        state: state.to_string(),
        reason: reason.to_string(),
    }
}

/// The names of the models with a ready version (for error messages).
fn ready_names(table: &Table) -> Vec<&str> {
    table
        .iter()
        .filter(|(_, vs)| latest_ready(vs).is_some())
        .map(|(n, _)| n.as_str())
        .collect()
}

fn not_found_in(table: &Table, name: &str) -> SeaError {
    let names = ready_names(table);
    SeaError::NotFound(format!(
        "model {name:?} is not served here (models: {})",
        if names.is_empty() {
            "none".into()
        } else {
            names.join(", ")
        }
    ))
}

/// The highest ready version.
fn latest_ready(versions: &BTreeMap<Version, Slot>) -> Option<Arc<Engine>> {
    versions.values().rev().find_map(|s| match s {
        Slot::Ready(e) => Some(e.clone()),
        _ => None,
    })
}
