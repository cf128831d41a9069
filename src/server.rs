//! Process wiring for `sea-serve serve`: logging, state, listeners, model loading in the
//! background, and graceful shutdown (readiness off → finish in-flight → exit 0).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::api::auth::ApiKey;
use crate::api::grpc::{AffordanceService, pb};
use crate::api::http::{self, Surface};
use crate::api::listener::{self, ListenerConfig, Protocol};
use crate::api::oip::grpc::{InferenceService, pb as oip_pb};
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
    /// Where `/admin/*` is served when it has its own address.
    pub admin_addr: Option<SocketAddr>,
    pub state: Arc<AppState>,
    stop: CancellationToken,
    http: Vec<JoinHandle<std::io::Result<()>>>,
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
    incoming: impl futures::Stream<Item = std::io::Result<listener::Conn>> + Send + 'static,
    stop: CancellationToken,
) -> anyhow::Result<JoinHandle<Result<(), tonic::transport::Error>>> {
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let key = state.edge.api_key.clone();
    // Health and reflection stay open for probes and tooling; the model services need the key.
    let check_key = move |req: tonic::Request<()>| {
        let auth = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        key.check(auth)
            .map(|()| req)
            .map_err(crate::api::grpc::status_of)
    };
    let max = args.grpc_max_message_bytes;
    let service = pb::affordance_server::AffordanceServer::new(AffordanceService::new(
        state.clone(),
        args.stream_max_inflight,
    ))
    .max_decoding_message_size(max)
    .max_encoding_message_size(max);
    let service = tonic::service::interceptor::InterceptedService::new(service, check_key.clone());
    let oip = oip_pb::grpc_inference_service_server::GrpcInferenceServiceServer::new(
        InferenceService::new(state),
    )
    .max_decoding_message_size(max)
    .max_encoding_message_size(max);
    let oip = tonic::service::interceptor::InterceptedService::new(oip, check_key);
    let keepalive = (args.grpc_keepalive_interval_s > 0)
        .then(|| Duration::from_secs(args.grpc_keepalive_interval_s));
    let router = tonic::transport::Server::builder()
        // A unary call (reading its message included) must finish within the body-read
        // timeout; streams are bounded by keepalive and their in-flight window instead.
        .timeout(Duration::from_secs(args.body_read_timeout_s))
        .http2_keepalive_interval(keepalive)
        .http2_keepalive_timeout(Some(Duration::from_secs(args.grpc_keepalive_timeout_s)))
        .add_service(health)
        .add_service(reflection)
        .add_service(service)
        .add_service(oip);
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
            body_read_timeout: Duration::from_secs(args.body_read_timeout_s),
            api_key: ApiKey::new(args.api_key.as_deref()),
            protect_metrics: args.protect_metrics,
            cors_origins: args.cors_origins.clone(),
        };
        let state = Arc::new(AppState::new(
            metrics.clone(),
            edge,
            Some(args.model.clone()),
        ));
        let tls = match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => Some(crate::api::tls::load(cert, key)?),
            _ => None,
        };
        let stop = CancellationToken::new();
        let edge = |name, protocol, tls: Option<&tokio_rustls::TlsAcceptor>| ListenerConfig {
            name,
            protocol,
            max_connections: args.max_connections,
            first_bytes_timeout: Duration::from_secs(args.header_read_timeout_s),
            tls: tls.cloned(),
        };
        let header_timeout = Duration::from_secs(args.header_read_timeout_s);
        let grace = Duration::from_millis(args.drain_grace_ms);
        let mut http = Vec::new();
        let serve = |addr: SocketAddr, name, surface| {
            let state = state.clone();
            let (stop, metrics) = (stop.clone(), metrics.clone());
            let cfg = edge(name, Protocol::Http, tls.as_ref().map(|t| &t.http));
            async move {
                let tcp = tokio::net::TcpListener::bind(addr)
                    .await
                    .with_context(|| format!("cannot bind {name} on {addr}"))?;
                let local = tcp.local_addr()?;
                let incoming = listener::incoming(tcp, cfg, metrics, stop.clone());
                let app = http::router(state, surface);
                let task = tokio::spawn(listener::serve_http(
                    incoming,
                    app,
                    header_timeout,
                    grace,
                    stop,
                ));
                anyhow::Ok((local, task))
            }
        };
        let (admin_addr, public) = match args.admin_addr {
            Some(a) => {
                let (addr, task) = serve(a, "admin", Surface::Admin).await?;
                http.push(task);
                (Some(addr), Surface::Public)
            }
            None => (None, Surface::All),
        };
        let (http_addr, task) = serve(args.http_addr, "http", public).await?;
        http.push(task);
        let grpc_listener = tokio::net::TcpListener::bind(args.grpc_addr)
            .await
            .with_context(|| format!("cannot bind gRPC on {}", args.grpc_addr))?;
        let grpc_addr = grpc_listener.local_addr()?;
        let grpc_incoming = listener::incoming(
            grpc_listener,
            edge("grpc", Protocol::Grpc, tls.as_ref().map(|t| &t.grpc)),
            metrics.clone(),
            stop.clone(),
        );
        let (health, health_service) = tonic_health::server::health_reporter();
        set_health(&health, false).await;
        let grpc = grpc_server(
            args,
            state.clone(),
            health_service,
            grpc_incoming,
            stop.clone(),
        )?;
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
        tracing::info!(%http_addr, %grpc_addr, admin = ?admin_addr, tls = tls.is_some(), "listening (HTTP, gRPC)");
        Ok(Server {
            http_addr,
            grpc_addr,
            admin_addr,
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
        let servers = async {
            let mut http = Ok(Ok(()));
            for task in self.http {
                let r = task.await;
                if http.as_ref().is_ok_and(|r| r.is_ok()) {
                    http = r;
                }
            }
            (http, self.grpc.await)
        };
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
