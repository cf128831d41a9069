//! Process signals: SIGTERM / SIGINT drain and stop the server, SIGHUP reloads the models.

use crate::api::state::AppState;

/// Serves SIGHUP as "reload the models from disk" until SIGTERM / SIGINT arrives.
pub async fn reload_on_sighup_until_shutdown(state: &AppState) {
    #[cfg(unix)]
    if let Ok(mut hup) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
        let stop = shutdown();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => return,
                _ = hup.recv() => match state.reload(None, None).await {
                    Ok(models) => {
                        let names: Vec<String> = models.iter().map(|m| format!("{} {}", m.name, m.version)).collect();
                        tracing::info!(models = ?names, "SIGHUP: reloaded");
                    }
                    Err(e) => tracing::error!(error = %e, "SIGHUP: reload failed; the previous versions keep serving"),
                },
            }
        }
    }
    shutdown().await;
}

/// Resolves at SIGTERM or SIGINT.
pub async fn shutdown() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}
