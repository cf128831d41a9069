//! Process signals: SIGTERM / SIGINT drain and stop the server, SIGHUP reloads the models.
//!
//! A signal must never take its default action (termination) at any moment of a serving
//! process's life: [`hold_hangup`] ignores SIGHUP from the first line of `main` until
//! [`Signals::install`], which runs before anything is bound, takes all three over.

use crate::api::state::AppState;

/// Ignores SIGHUP until [`Signals::install`] takes it over (call first thing in `main`).
pub fn hold_hangup() {
    #[cfg(unix)]
    // SAFETY: setting a standard signal's disposition to SIG_IGN has no preconditions.
    unsafe {
        libc::signal(libc::SIGHUP, libc::SIG_IGN);
    }
}

/// The server's signal streams, installed before the first listener is bound.
pub struct Signals {
    #[cfg(unix)]
    hangup: tokio::signal::unix::Signal,
    #[cfg(unix)]
    terminate: tokio::signal::unix::Signal,
    #[cfg(unix)]
    interrupt: tokio::signal::unix::Signal,
}

impl Signals {
    /// Takes over SIGHUP, SIGTERM and SIGINT (must run inside the Tokio runtime).
    pub fn install() -> std::io::Result<Signals> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(Signals {
                hangup: signal(SignalKind::hangup())?,
                terminate: signal(SignalKind::terminate())?,
                interrupt: signal(SignalKind::interrupt())?,
            })
        }
        #[cfg(not(unix))]
        Ok(Signals {})
    }

    /// The next signal (cancel-safe: a signal that arrives meanwhile is kept for the next
    /// call).
    pub async fn next(&mut self) -> Received {
        #[cfg(unix)]
        tokio::select! {
            _ = self.terminate.recv() => Received::Shutdown,
            _ = self.interrupt.recv() => Received::Shutdown,
            _ = self.hangup.recv() => Received::Hangup,
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
            Received::Shutdown
        }
    }

    /// Serves SIGHUP as "reload the models from disk" until SIGTERM / SIGINT arrives.
    pub async fn reload_on_hangup_until_shutdown(&mut self, state: &AppState) {
        while self.next().await == Received::Hangup {
            reload(state).await;
        }
    }
}

/// SIGHUP: re-reads the keys file, then reloads every model from disk, or refuses while the
/// start-up models are still loading (that load reads them from disk anyway); either way it
/// is logged.
pub async fn reload(state: &AppState) {
    state.reload_keys();
    if !state.is_started() {
        tracing::warn!(
            "SIGHUP before the start-up models are loaded: refused (the load in progress reads them from disk)"
        );
        return;
    }
    match state.reload(None, None).await {
        Ok(models) => {
            let names: Vec<String> = models
                .iter()
                .map(|m| format!("{} {}", m.name, m.version))
                .collect();
            tracing::info!(models = ?names, "SIGHUP: reloaded");
        }
        Err(e) => tracing::error!(
            error = %e,
            "SIGHUP: reload failed; the previous versions keep serving"
        ),
    }
}

/// What [`Signals::next`] received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    /// SIGTERM or SIGINT: drain and stop.
    Shutdown,
    /// SIGHUP: reload.
    Hangup,
}
