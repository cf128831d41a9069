//! Process wiring for `sea-serve serve`: logging, state, listeners, model loading in the
//! background, and graceful shutdown (readiness off → finish in-flight → exit 0).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use axum::serve::ListenerExt;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::api::auth::ApiKey;
use crate::api::grpc::{AffordanceService, pb};
use crate::api::http;
use crate::api::state::{AppState, EdgeConfig};
use crate::config::{LogFormat, ServeArgs};
use crate::engine::Engine;
use crate::telemetry::Metrics;

/// Starts `tracing` output in the chosen format (RUST_LOG filters; default `info`).
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,ort=warn".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Human => builder.try_init(),
    };
}

/// gRPC health service names reported: the server as a whole and the affordance service.
const HEALTH_SERVICES: [&str; 2] = ["", "sea.v1.Affordance"];

async fn set_health(reporter: &tonic_health::server::HealthReporter, serving: bool) {
    let status = if serving {
        tonic_health::ServingStatus::Serving
    } else {
        tonic_health::ServingStatus::NotServing
    };
    for name in HEALTH_SERVICES {
        reporter.set_service_status(name, status).await;
    }
}

/// A running server (used by `serve` and by the integration tests).
pub struct Server {
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub state: Arc<AppState>,
    stop: CancellationToken,
    http: JoinHandle<std::io::Result<()>>,
    grpc: JoinHandle<Result<(), tonic::transport::Error>>,
    health: tonic_health::server::HealthReporter,
    loader: JoinHandle<anyhow::Result<()>>,
}

fn grpc_server(
    args: &ServeArgs,
    state: Arc<AppState>,
    health: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
    listener: tokio::net::TcpListener,
    stop: CancellationToken,
) -> anyhow::Result<JoinHandle<Result<(), tonic::transport::Error>>> {
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let key = state.edge.api_key.clone();
    let service = pb::affordance_server::AffordanceServer::new(AffordanceService::new(
        state,
        args.stream_max_inflight,
    ))
    .max_decoding_message_size(args.grpc_max_message_bytes)
    .max_encoding_message_size(args.grpc_max_message_bytes);
    // Health and reflection stay open for probes and tooling; the affordance service needs the key.
    let service = tonic::service::interceptor::InterceptedService::new(
        service,
        move |req: tonic::Request<()>| {
            let auth = req
                .metadata()
                .get("authorization")
                .and_then(|v| v.to_str().ok());
            key.check(auth)
                .map(|()| req)
                .map_err(crate::api::grpc::status_of)
        },
    );
    let keepalive = (args.grpc_keepalive_interval_s > 0)
        .then(|| Duration::from_secs(args.grpc_keepalive_interval_s));
    let router = tonic::transport::Server::builder()
        .http2_keepalive_interval(keepalive)
        .http2_keepalive_timeout(Some(Duration::from_secs(args.grpc_keepalive_timeout_s)))
        .add_service(health)
        .add_service(reflection)
        .add_service(service);
    // TCP_NODELAY: without it small HTTP/2 frames wait for delayed ACKs (~40 ms per call).
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    Ok(tokio::spawn(router.serve_with_incoming_shutdown(
        incoming,
        stop.cancelled_owned(),
    )))
}

impl Server {
    /// Binds the listeners, starts serving at once (probes and metrics answer while the
    /// model loads) and loads the model in the background.
    pub async fn start(args: &ServeArgs) -> anyhow::Result<Server> {
        let metrics = Arc::new(Metrics::new());
        let edge = EdgeConfig {
            default_deadline: (args.default_deadline_ms > 0)
                .then(|| Duration::from_millis(args.default_deadline_ms)),
            max_body_bytes: args.max_body_bytes,
            api_key: ApiKey::new(args.api_key.as_deref()),
            protect_metrics: args.protect_metrics,
            cors_origins: args.cors_origins.clone(),
        };
        let state = Arc::new(AppState::new(
            metrics.clone(),
            edge,
            Some(args.model.clone()),
        ));
        let listener = tokio::net::TcpListener::bind(args.http_addr)
            .await
            .with_context(|| format!("cannot bind HTTP on {}", args.http_addr))?;
        let http_addr = listener.local_addr()?;
        let grpc_listener = tokio::net::TcpListener::bind(args.grpc_addr)
            .await
            .with_context(|| format!("cannot bind gRPC on {}", args.grpc_addr))?;
        let grpc_addr = grpc_listener.local_addr()?;
        let stop = CancellationToken::new();
        let (health, health_service) = tonic_health::server::health_reporter();
        set_health(&health, false).await;
        let grpc = grpc_server(
            args,
            state.clone(),
            health_service,
            grpc_listener,
            stop.clone(),
        )?;
        let app = http::router(state.clone());
        let token = stop.clone();
        let http = tokio::spawn(async move {
            let listener = listener.tap_io(|tcp| {
                let _ = tcp.set_nodelay(true);
            });
            axum::serve(listener, app.into_make_service())
                .with_graceful_shutdown(token.cancelled_owned())
                .await
        });
        let model = args.model.clone();
        let st = state.clone();
        let reporter = health.clone();
        let loader = tokio::spawn(async move {
            let engine = Engine::from_args(&model, &model.model, metrics)
                .await
                .with_context(|| format!("cannot load model bundle {}", model.model.display()))?;
            let m = &engine.spec.manifest;
            tracing::info!(model = %m.name, version = %m.version, pairs = engine.spec.pairs.len(), "model warm, ready");
            st.set_engine(Arc::new(engine));
            set_health(&reporter, st.is_ready()).await;
            Ok(())
        });
        tracing::info!(%http_addr, %grpc_addr, "listening (HTTP, gRPC)");
        Ok(Server {
            http_addr,
            grpc_addr,
            state,
            stop,
            http,
            grpc,
            health,
            loader,
        })
    }

    /// Waits for the model load to finish (Err when the bundle is unusable).
    pub async fn wait_loaded(&mut self) -> anyhow::Result<()> {
        (&mut self.loader).await?
    }

    /// Drains: readiness off, no new predictions, in-flight requests finish, listeners
    /// close, queued work completes; bounded by `drain`.
    pub async fn shutdown(self, drain: Duration) -> anyhow::Result<()> {
        self.state.start_draining();
        set_health(&self.health, false).await;
        self.stop.cancel();
        self.loader.abort();
        let servers = async { (self.http.await, self.grpc.await) };
        let finished = tokio::time::timeout(drain, servers).await;
        // After the HTTP drain no request holds the engine; queued work completes here.
        if let Some(Ok(engine)) = self.state.take_engine().map(Arc::try_unwrap) {
            tokio::task::spawn_blocking(move || engine.shutdown()).await?;
        }
        match finished {
            Ok((http, grpc)) => {
                http??;
                grpc??;
                Ok(())
            }
            Err(_) => {
                anyhow::bail!("drain timeout of {drain:?} passed with requests still in flight")
            }
        }
    }
}

/// `sea-serve serve`: runs until SIGTERM / SIGINT, then drains and returns.
pub async fn run(args: ServeArgs) -> anyhow::Result<()> {
    init_logging(args.log_format);
    let mut server = Server::start(&args).await?;
    tokio::select! {
        r = server.wait_loaded() => {
            if let Err(e) = r {
                server.shutdown(Duration::from_secs(1)).await.ok();
                return Err(e);
            }
        }
        _ = shutdown_signal() => {
            return server.shutdown(Duration::from_secs(args.drain_timeout_s)).await;
        }
    }
    reload_on_sighup(&server.state).await;
    tracing::info!("shutdown signal: draining");
    server
        .shutdown(Duration::from_secs(args.drain_timeout_s))
        .await?;
    tracing::info!("drained, exiting");
    Ok(())
}

/// Serves SIGHUP as "reload the model from disk" until SIGTERM / SIGINT arrives.
async fn reload_on_sighup(state: &AppState) {
    #[cfg(unix)]
    if let Ok(mut hup) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => return,
                _ = hup.recv() => match state.reload(None).await {
                    Ok(e) => tracing::info!(model = %e.spec.manifest.name, version = %e.spec.manifest.version, "SIGHUP: reloaded"),
                    Err(e) => tracing::error!(error = %e, "SIGHUP: reload failed; the previous model keeps serving"),
                },
            }
        }
    }
    shutdown_signal().await;
}

async fn shutdown_signal() {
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
