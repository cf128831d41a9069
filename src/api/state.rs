//! What every edge shares: the current engine (absent until the model is warm), the
//! draining flag and the metrics.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use super::auth::ApiKey;
use crate::engine::{Engine, ModelInfo, ModelSettings};
use crate::error::{Result, SeaError};
use crate::telemetry::Metrics;

/// Settings every edge applies to a request before the engine sees it.
#[derive(Clone, Default)]
pub struct EdgeConfig {
    /// Largest HTTP body.
    pub max_body_bytes: usize,
    /// Time an HTTP body has to arrive.
    pub body_read_timeout: Duration,
    /// Bearer token for predict, model and admin routes.
    pub api_key: ApiKey,
    /// Whether /metrics needs the key too.
    pub protect_metrics: bool,
    /// CORS origins (empty: CORS off).
    pub cors_origins: Vec<String>,
    /// Whether the web page and the API docs are served.
    pub ui: bool,
    /// Whether each request gets an access-log line, and probes too.
    pub access_log: bool,
    pub access_log_probes: bool,
}

/// Shared server state.
pub struct AppState {
    engine: RwLock<Option<Arc<Engine>>>,
    draining: AtomicBool,
    pub metrics: Arc<Metrics>,
    /// Settings the edges apply.
    pub edge: EdgeConfig,
    /// How to load a model again (hot reload); the lock also serialises reloads.
    source: tokio::sync::Mutex<Option<ModelSource>>,
}

/// Where the served bundle came from and how it was loaded.
#[derive(Debug, Clone)]
pub struct ModelSource {
    pub dir: PathBuf,
    pub settings: ModelSettings,
}

impl AppState {
    /// State with no model yet.
    pub fn new(metrics: Arc<Metrics>, edge: EdgeConfig, source: Option<ModelSource>) -> Self {
        AppState {
            engine: RwLock::new(None),
            draining: AtomicBool::new(false),
            metrics,
            edge,
            source: tokio::sync::Mutex::new(source),
        }
    }

    /// Loads the configured bundle and installs it (start-up).
    pub async fn load(&self) -> Result<Arc<Engine>> {
        self.reload(None).await
    }

    /// Hot reload: loads, validates and warms the bundle at `dir` (default: the current
    /// one) beside the serving model, then swaps it in. Requests already holding the old
    /// engine finish on it; its queue drains and its threads exit when the last one is
    /// done. On error nothing changes.
    pub async fn reload(&self, dir: Option<PathBuf>) -> Result<Arc<Engine>> {
        let mut source = self.source.lock().await;
        let Some(source) = source.as_mut() else {
            return Err(SeaError::NotReady(
                "this server was started without reload support".into(),
            ));
        };
        let dir = dir.unwrap_or_else(|| source.dir.clone());
        let engine = Engine::start(&source.settings, &dir, self.metrics.clone()).await?;
        let engine = Arc::new(engine);
        source.dir = dir;
        self.set_engine(engine.clone());
        Ok(engine)
    }

    /// Installs a warm engine; the server becomes ready.
    pub fn set_engine(&self, engine: Arc<Engine>) {
        *self.engine.write().unwrap_or_else(|p| p.into_inner()) = Some(engine);
        self.metrics.ready.set(i64::from(self.is_ready()));
    }

    /// Removes the engine (for shutdown), returning it.
    pub fn take_engine(&self) -> Option<Arc<Engine>> {
        let e = self
            .engine
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        self.metrics.ready.set(0);
        e
    }

    /// The engine, or `NotReady`.
    pub fn engine(&self) -> Result<Arc<Engine>> {
        if self.draining.load(Ordering::SeqCst) {
            return Err(SeaError::NotReady("server is shutting down".into()));
        }
        self.engine
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
            .ok_or_else(|| SeaError::NotReady("model is still loading".into()))
    }

    /// The engine regardless of draining (for model metadata).
    pub fn current_engine(&self) -> Option<Arc<Engine>> {
        self.engine
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The served model's metadata, for every transport: available whenever a model is
    /// loaded (while draining too: it is still true); `NotReady` while loading.
    pub fn model_info(&self) -> Result<Arc<ModelInfo>> {
        self.current_engine()
            .map(|e| e.info().clone())
            .ok_or_else(|| SeaError::NotReady("model is still loading".into()))
    }

    /// Marks the server as draining: readiness goes false, new predictions are refused.
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.metrics.ready.set(0);
    }

    /// Shutting down: no new predictions.
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Model warm and not draining.
    pub fn is_ready(&self) -> bool {
        !self.draining.load(Ordering::SeqCst)
            && self.engine.read().map(|e| e.is_some()).unwrap_or(false)
    }
}
