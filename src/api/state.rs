//! What every edge shares: the served models (the repository), the draining flag and the
//! metrics.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::auth::{Caller, KeyRing};
use super::fair::{Client, FairShare, InFlight, Limits};
use crate::engine::{Engine, ModelInfo};
use crate::error::{Result, SeaError};
use crate::repository::{Repository, RepositorySettings};
use crate::telemetry::Metrics;
use crate::telemetry::request::AccessLog;

/// Settings every edge applies to a request before the engine sees it.
#[derive(Clone, Default)]
pub struct EdgeConfig {
    /// Largest HTTP body.
    pub max_body_bytes: usize,
    /// Time an HTTP body has to arrive.
    pub body_read_timeout: Duration,
    /// The API keys and their scopes (none: everything open).
    pub keys: Arc<KeyRing>,
    /// Fair share's default limits per client (`--client-rate`, `--client-burst`,
    /// `--client-max-in-flight`; none: unlimited).
    pub client_limits: Limits,
    /// Whether /metrics needs a key too.
    pub protect_metrics: bool,
    /// CORS origins (empty: CORS off).
    pub cors_origins: Vec<String>,
    /// Whether the web page and the API docs are served.
    pub ui: bool,
    /// Whether each request gets an access-log line, and probes too.
    pub access_log: AccessLog,
    /// Whether the admin routes have their own address (`--admin-addr`).
    pub admin_separate: bool,
}

/// A transport's link to the network it serves (the ROS 2 transport's Zenoh routers and
/// peers), as `/readyz` reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Link {
    pub up: bool,
    /// What is connected, or what is not.
    pub detail: String,
    /// Whether readiness waits for it (`--ros-require-link`).
    pub required: bool,
}

/// Shared server state.
pub struct AppState {
    /// The served models.
    pub models: Repository,
    /// Set once the start-up models are warm.
    started: AtomicBool,
    draining: AtomicBool,
    pub metrics: Arc<Metrics>,
    /// Settings the edges apply.
    pub edge: EdgeConfig,
    /// Each client's rate and requests in flight.
    pub fair: FairShare,
    /// Readiness, for those who follow it (gRPC health).
    ready: tokio::sync::watch::Sender<bool>,
    /// Each transport's link, for those that have one.
    links: Mutex<BTreeMap<&'static str, Link>>,
}

impl AppState {
    /// State with no model loaded yet.
    pub fn new(metrics: Arc<Metrics>, edge: EdgeConfig, models: RepositorySettings) -> Self {
        AppState {
            models: Repository::new(models, metrics.clone()),
            started: AtomicBool::new(false),
            draining: AtomicBool::new(false),
            fair: FairShare::new(edge.client_limits, metrics.clone()),
            metrics,
            edge,
            ready: tokio::sync::watch::Sender::new(false),
            links: Mutex::new(BTreeMap::new()),
        }
    }

    /// Records `transport`'s link as it is now (readiness follows a required one).
    pub fn set_link(&self, transport: &'static str, link: Link) {
        let changed = {
            let mut links = self.links.lock().unwrap_or_else(|p| p.into_inner());
            links.insert(transport, link.clone()).as_ref() != Some(&link)
        };
        if changed {
            tracing::info!(transport, up = link.up, required = link.required, detail = %link.detail, "link changed");
            self.changed();
        }
    }

    /// Every transport's link, by transport.
    pub fn links(&self) -> BTreeMap<&'static str, Link> {
        self.links.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Who a prediction counts against: its caller's name, else its address — an IPv6
    /// client by its /64, the block one host usually holds (none: not limited).
    pub fn client(
        caller: Option<&Caller>,
        peer: Option<std::net::IpAddr>,
    ) -> Option<(Client, Limits)> {
        match (caller, peer) {
            (Some(c), _) => Some((Client::Named(c.name.clone()), c.limits)),
            (None, Some(ip)) => Some((Client::address(ip), Limits::default())),
            (None, None) => None,
        }
    }

    /// Admits one prediction request of `client` (fair share); held until the guard drops.
    pub fn admit(&self, client: Option<&(Client, Limits)>) -> Result<Option<InFlight>> {
        client
            .map(|(c, limits)| self.fair.admit(c, *limits))
            .transpose()
    }

    /// Follows readiness (changes after loads, unloads, polls and draining).
    pub fn watch_ready(&self) -> tokio::sync::watch::Receiver<bool> {
        self.ready.subscribe()
    }

    /// Loads the start-up models; the server becomes ready when the required ones are warm.
    pub async fn load(&self) -> Result<Vec<Arc<ModelInfo>>> {
        let loaded = self.models.load_initial().await?;
        self.started.store(true, Ordering::SeqCst);
        self.changed();
        Ok(loaded)
    }

    /// Hot reload of `name` (default: every model), or of a lone bundle from `dir`; see
    /// [`Repository::reload`].
    pub async fn reload(
        &self,
        name: Option<&str>,
        dir: Option<PathBuf>,
    ) -> Result<Vec<Arc<ModelInfo>>> {
        if self.is_draining() {
            return Err(SeaError::NotReady(
                "server is shutting down: reload refused".into(),
            ));
        }
        let r = self.models.reload(name, dir).await;
        self.changed();
        r
    }

    /// Re-reads the keys file (SIGHUP, `/admin/reload`), logged either way: on an error the
    /// keys in force stay. `None` when no keys file is configured.
    pub fn reload_keys(&self) -> Option<Result<usize, String>> {
        let keys = &self.edge.keys;
        if !keys.has_file() {
            return None;
        }
        let r = keys.reload().map_err(|e| format!("{e:#}"));
        match &r {
            Ok(n) => tracing::info!(keys = n, "keys file re-read"),
            Err(e) => tracing::error!(error = %e, "keys file refused; the keys in force stay"),
        }
        Some(r)
    }

    /// Recomputes readiness (`sea_ready`, gRPC health) after the models changed.
    pub fn changed(&self) {
        let ready = self.is_ready();
        self.metrics.ready.set(i64::from(ready));
        self.ready.send_replace(ready);
    }

    /// The engine answering `name` (empty: the default model) at `version` (empty: the
    /// latest ready), or `NotReady` while loading or draining.
    pub fn engine(&self, name: &str, version: &str) -> Result<Arc<Engine>> {
        if self.draining.load(Ordering::SeqCst) {
            return Err(SeaError::NotReady("server is shutting down".into()));
        }
        if !self.started.load(Ordering::SeqCst) {
            return Err(SeaError::NotReady("model is still loading".into()));
        }
        self.models.engine(name, version)
    }

    /// Whether `name` (empty: the default) at `version` (empty: the latest) answers
    /// requests now: loaded, an instance in service, not draining.
    pub fn is_model_ready(&self, name: &str, version: &str) -> bool {
        self.engine(name, version).is_ok_and(|e| e.is_serving())
    }

    /// A served model's metadata, for every transport: available whenever it is loaded
    /// (while draining too: it is still true); `NotReady` while loading.
    pub fn model_info(&self, name: &str, version: &str) -> Result<Arc<ModelInfo>> {
        if !self.started.load(Ordering::SeqCst) {
            return Err(SeaError::NotReady("model is still loading".into()));
        }
        self.models.info(name, version)
    }

    /// Marks the server as draining: readiness goes false, new predictions are refused.
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.changed();
    }

    /// The start-up models are warm (readiness may still wait for required ones).
    pub fn is_started(&self) -> bool {
        self.started.load(Ordering::SeqCst)
    }

    /// Shutting down: no new predictions.
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// The start-up models are warm, every required model has a ready version, every
    /// required transport link is up, and the server is not draining.
    pub fn is_ready(&self) -> bool {
        !self.draining.load(Ordering::SeqCst)
            && self.started.load(Ordering::SeqCst)
            && self.models.is_ready()
            && self.links_waiting().is_empty()
    }

    /// The transports whose required link is down (readiness waits for them).
    pub fn links_waiting(&self) -> Vec<&'static str> {
        let links = self.links.lock().unwrap_or_else(|p| p.into_inner());
        links
            .iter()
            .filter(|(_, l)| l.required && !l.up)
            .map(|(transport, _)| *transport)
            .collect()
    }
}
