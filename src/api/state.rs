//! What every edge shares: the current engine (absent until the model is warm), the
//! draining flag and the metrics.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use crate::engine::Engine;
use crate::error::{Result, SeaError};
use crate::telemetry::Metrics;

/// Shared server state.
pub struct AppState {
    engine: RwLock<Option<Arc<Engine>>>,
    draining: AtomicBool,
    pub metrics: Arc<Metrics>,
    /// Deadline for requests that bring none.
    pub default_deadline: Option<Duration>,
    /// Largest HTTP body.
    pub max_body_bytes: usize,
}

impl AppState {
    /// State with no model yet.
    pub fn new(
        metrics: Arc<Metrics>,
        default_deadline: Option<Duration>,
        max_body_bytes: usize,
    ) -> Self {
        AppState {
            engine: RwLock::new(None),
            draining: AtomicBool::new(false),
            metrics,
            default_deadline,
            max_body_bytes,
        }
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

    /// Marks the server as draining: readiness goes false, new predictions are refused.
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.metrics.ready.set(0);
    }

    /// Model warm and not draining.
    pub fn is_ready(&self) -> bool {
        !self.draining.load(Ordering::SeqCst)
            && self.engine.read().map(|e| e.is_some()).unwrap_or(false)
    }
}
