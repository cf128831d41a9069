//! Process wiring for `sea-serve serve`: state, listeners (`listener`, `tls`), the
//! transports — the HTTP router (`http`) and the gRPC server (`grpc`), each a [`Transport`]
//! the server runs and drains alike — model loading in the background, signals (`signals`)
//! and graceful shutdown (readiness off → transports finish what is in flight → queued work
//! completes → exit 0).

pub mod grpc;
pub mod http;
pub mod listener;
pub mod signals;
pub mod tls;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::api::state::AppState;
use crate::config::{LogFormat, ServeArgs};
use crate::engine::record::Recorder;
use crate::record::McapRecorder;
use crate::repository::ModelControl;
use crate::telemetry::Metrics;
use grpc::GrpcConfig;
use http::Surface;
use listener::{ListenerConfig, Protocol};
use tls::TlsAcceptors;

/// A running server (used by `serve` and by the integration tests).
pub struct Server {
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    /// Where `/admin/*` is served when it has its own address.
    pub admin_addr: Option<SocketAddr>,
    pub state: Arc<AppState>,
    stop: CancellationToken,
    transports: Vec<Transport>,
    health: Arc<HealthMirror>,
    loader: JoinHandle<anyhow::Result<()>>,
    recorder: Option<Arc<McapRecorder>>,
}

impl Server {
    /// Binds the listeners, starts serving at once (probes and metrics answer while the
    /// model loads) and loads the model in the background.
    pub async fn start(args: &ServeArgs) -> anyhow::Result<Server> {
        let listeners = 2 + u64::from(args.admin_addr.is_some());
        open_files_limit(listeners * args.max_connections as u64 + 256);
        let metrics = Arc::new(Metrics::new());
        let recorder = args
            .record()
            .map(|s| McapRecorder::start(s, metrics.clone()))
            .transpose()?;
        let mut models = args.repository()?;
        models.model.shared.recorder = recorder.clone().map(|r| r as Arc<dyn Recorder>);
        let state = Arc::new(AppState::new(metrics.clone(), args.edge()?, models));
        let tls = match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => Some(tls::load(cert, key, args.client_auth().as_ref())?),
            _ => None,
        };
        if args.tls_client_ca.is_none() && state.edge.keys.current().has_certificates() {
            tracing::warn!(
                "the keys file names client certificates, but without --tls-client-ca no client presents one"
            );
        }
        let stop = CancellationToken::new();
        let mut transports = Vec::new();
        let (admin_addr, public) = match args.admin_addr {
            Some(a) => {
                let (addr, task) = serve_http(
                    args,
                    &state,
                    tls.as_ref(),
                    &stop,
                    a,
                    "admin",
                    Surface::Admin,
                )
                .await?;
                transports.push(task);
                (Some(addr), Surface::Public)
            }
            None => (None, Surface::All),
        };
        let (http_addr, task) = serve_http(
            args,
            &state,
            tls.as_ref(),
            &stop,
            args.http_addr,
            "http",
            public,
        )
        .await?;
        transports.push(task);
        let tcp = tokio::net::TcpListener::bind(args.grpc_addr)
            .await
            .with_context(|| format!("cannot bind gRPC on {}", args.grpc_addr))?;
        let grpc_addr = tcp.local_addr()?;
        let cfg = listener_config(args, "grpc", Protocol::Grpc, tls.as_ref().map(|t| &t.grpc));
        let incoming = listener::incoming(tcp, cfg, metrics.clone(), stop.clone());
        let (health, grpc) =
            grpc::serve(grpc_config(args), state.clone(), incoming, stop.clone()).await?;
        transports.push(Transport::spawn("grpc", grpc));
        if let Some(ros2) = args
            .ros2
            .settings(args.stream_max_inflight, args.grpc_max_message_bytes)?
        {
            // Refused now, not frame by frame later.
            args.model
                .levels()?
                .resolve(ros2.priority)
                .context("--ros-priority")?;
            transports.push(ros2_transport(ros2, &state, &stop).await?);
        }
        let mirror = Arc::new(HealthMirror {
            reporter: health,
            lock: tokio::sync::Mutex::new(()),
        });
        let loaded_health = mirror.clone();
        tokio::spawn(follow_readiness(state.clone(), mirror.clone()));
        tokio::spawn(follow_instances(state.clone()));
        let st = state.clone();
        let dir = args.models_path().to_path_buf();
        let poll = stop.clone();
        let loader = tokio::spawn(async move {
            let loaded = st
                .load()
                .await
                .with_context(|| format!("cannot load the models of {}", dir.display()))?;
            // Here too, not only in `follow_readiness`: once the load is reported (the log
            // line, `wait_loaded`), gRPC health already says so.
            loaded_health.sync(&st).await;
            let names: Vec<String> = loaded
                .iter()
                .map(|m| format!("{} {}", m.name, m.version))
                .collect();
            let waiting = st.links_waiting();
            if waiting.is_empty() {
                tracing::info!(models = ?names, required = ?st.models.required(), "models warm, ready");
            } else {
                tracing::info!(models = ?names, links = ?waiting, "models warm; not ready until the required links are up");
                // The line start-up waits for, once the links are up (never, if they never are).
                let mut ready = st.watch_ready();
                tokio::spawn(async move {
                    if ready.wait_for(|ready| *ready).await.is_ok() {
                        tracing::info!(models = ?names, links = ?waiting, "models warm, ready");
                    }
                });
            }
            if st.models.control() == ModelControl::Poll {
                tokio::spawn(poll_repository(st, poll));
            }
            Ok(())
        });
        tracing::info!(%http_addr, %grpc_addr, admin = ?admin_addr, tls = tls.is_some(), "listening (HTTP, gRPC)");
        Ok(Server {
            http_addr,
            grpc_addr,
            admin_addr,
            state,
            stop,
            transports,
            health: mirror,
            loader,
            recorder,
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
        // Through the mirror: a write already under way cannot leave SERVING behind.
        self.health.sync(&self.state).await;
        self.stop.cancel();
        self.loader.abort();
        let transports = async {
            let mut first = Ok(());
            for t in self.transports {
                let r = t.finished().await;
                if first.is_ok() {
                    first = r;
                }
            }
            first
        };
        let finished = tokio::time::timeout(drain, transports).await;
        // After the HTTP drain no request holds an engine; queued work completes here.
        for engine in self.state.models.take_all() {
            if let Ok(engine) = Arc::try_unwrap(engine) {
                tokio::task::spawn_blocking(move || engine.shutdown()).await?;
            }
        }
        // Every answer is given: the recording's last file is finished (readable, indexed).
        if let Some(r) = self.recorder {
            tokio::task::spawn_blocking(move || r.finish()).await?;
        }
        match finished {
            Ok(transports) => transports,
            Err(_) => {
                anyhow::bail!("drain timeout of {drain:?} passed with requests still in flight")
            }
        }
    }
}

/// One transport the server runs until its stop token is cancelled and then drains (it
/// finishes what is in flight and returns): an HTTP listener, the gRPC server.
pub struct Transport {
    name: &'static str,
    task: JoinHandle<anyhow::Result<()>>,
}

impl Transport {
    /// Runs `serve` (which returns once stopped and drained) as the transport `name`.
    pub fn spawn<E>(
        name: &'static str,
        serve: impl std::future::Future<Output = Result<(), E>> + Send + 'static,
    ) -> Transport
    where
        E: Into<anyhow::Error>,
    {
        let task = tokio::spawn(async move { serve.await.map_err(Into::into) });
        Transport { name, task }
    }

    /// Waits for it to have drained.
    async fn finished(self) -> anyhow::Result<()> {
        let name = self.name;
        self.task
            .await
            .map_err(anyhow::Error::from)
            .and_then(|r| r)
            .with_context(|| format!("the {name} transport"))
    }
}

/// The ROS 2 transport, in the graph before the server answers anything else.
#[cfg(feature = "ros2")]
async fn ros2_transport(
    settings: crate::api::ros2::settings::Ros2Settings,
    state: &Arc<AppState>,
    stop: &CancellationToken,
) -> anyhow::Result<Transport> {
    if state.edge.keys.current().is_set() {
        tracing::warn!(
            "API keys do not cover the ROS 2 transport: secure Zenoh itself (docs/ros2.md)"
        );
    }
    let serve = crate::api::ros2::start(settings, state.clone(), stop.clone()).await?;
    Ok(Transport::spawn("ros2", serve))
}

#[cfg(not(feature = "ros2"))]
async fn ros2_transport(
    _: crate::api::ros2::settings::Ros2Settings,
    _: &Arc<AppState>,
    _: &CancellationToken,
) -> anyhow::Result<Transport> {
    anyhow::bail!("--ros2: this sea-serve was built without the `ros2` feature")
}

/// Raises the soft open-files limit to the hard one (every connection is a descriptor, as is
/// every model file), logs it, and warns when the connection limits could exhaust it.
fn open_files_limit(needed: u64) {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit/setrlimit only read and write the struct passed in.
        let limit = unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
                return;
            }
            if lim.rlim_cur < lim.rlim_max {
                let raised = libc::rlimit {
                    rlim_cur: lim.rlim_max,
                    rlim_max: lim.rlim_max,
                };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                    lim = raised;
                }
            }
            lim.rlim_cur
        };
        if limit < needed {
            tracing::warn!(
                limit,
                needed,
                "open-files limit below the connection limits: lower --max-connections or raise `ulimit -n`"
            );
        } else {
            tracing::info!(limit, "open-files limit");
        }
    }
}

/// `--model-control poll`: applies the folder's changes every poll interval until shutdown.
async fn poll_repository(state: Arc<AppState>, stop: CancellationToken) {
    let every = state.models.poll_interval();
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = tokio::time::sleep(every) => {}
        }
        state.models.poll().await;
        state.changed();
    }
}

/// Recomputes readiness whenever a model instance goes down or comes back.
async fn follow_instances(state: Arc<AppState>) {
    let changed = state.models.instances_changed();
    loop {
        changed.notified().await;
        state.changed();
    }
}

/// gRPC health, written from readiness as it is at the moment of writing, one writer at a
/// time (so a slower writer never leaves an older value behind).
struct HealthMirror {
    reporter: tonic_health::server::HealthReporter,
    lock: tokio::sync::Mutex<()>,
}

impl HealthMirror {
    async fn sync(&self, state: &AppState) {
        let _one = self.lock.lock().await;
        grpc::set_health(&self.reporter, state.is_ready()).await;
    }
}

/// Keeps gRPC health in step with readiness.
async fn follow_readiness(state: Arc<AppState>, mirror: Arc<HealthMirror>) {
    let mut ready = state.watch_ready();
    loop {
        ready.borrow_and_update();
        mirror.sync(&state).await;
        if ready.changed().await.is_err() {
            return;
        }
    }
}

fn listener_config(
    args: &ServeArgs,
    name: &'static str,
    protocol: Protocol,
    tls: Option<&tokio_rustls::TlsAcceptor>,
) -> ListenerConfig {
    ListenerConfig {
        name,
        protocol,
        max_connections: args.max_connections,
        first_bytes_timeout: Duration::from_secs(args.header_read_timeout_s),
        tls: tls.cloned(),
    }
}

fn grpc_config(args: &ServeArgs) -> GrpcConfig {
    GrpcConfig {
        max_message_bytes: args.grpc_max_message_bytes,
        stream_max_inflight: args.stream_max_inflight.max(1),
        call_timeout: Duration::from_secs(args.body_read_timeout_s),
        keepalive_interval: (args.grpc_keepalive_interval_s > 0)
            .then(|| Duration::from_secs(args.grpc_keepalive_interval_s)),
        keepalive_timeout: Duration::from_secs(args.grpc_keepalive_timeout_s),
    }
}

/// Binds one HTTP listener serving `surface` and starts its accept loop.
async fn serve_http(
    args: &ServeArgs,
    state: &Arc<AppState>,
    tls: Option<&TlsAcceptors>,
    stop: &CancellationToken,
    addr: SocketAddr,
    name: &'static str,
    surface: Surface,
) -> anyhow::Result<(SocketAddr, Transport)> {
    let tcp = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("cannot bind {name} on {addr}"))?;
    let local = tcp.local_addr()?;
    let cfg = listener_config(args, name, Protocol::Http, tls.map(|t| &t.http));
    let incoming = listener::incoming(tcp, cfg, state.metrics.clone(), stop.clone());
    let serve = listener::serve_http(
        incoming,
        http::router(state.clone(), surface),
        Duration::from_secs(args.header_read_timeout_s),
        Duration::from_millis(args.drain_grace_ms),
        stop.clone(),
    );
    Ok((local, Transport::spawn(name, serve)))
}

/// `sea-serve serve`: runs until SIGTERM / SIGINT, then drains and returns.
pub async fn run(args: ServeArgs) -> anyhow::Result<()> {
    // First, so that no signal during start-up takes its default action.
    let signals = signals::Signals::install().context("cannot install signal handlers")?;
    let traces = crate::telemetry::traces::provider(&args.traces())?;
    crate::telemetry::logging::init(args.log_format == LogFormat::Json, traces.as_ref());
    let result = serve(&args, signals).await;
    if let Some(p) = traces {
        // Flushes what is queued (bounded by the export timeout).
        let _ = tokio::task::spawn_blocking(move || p.shutdown()).await;
    }
    result
}

async fn serve(args: &ServeArgs, mut signals: signals::Signals) -> anyhow::Result<()> {
    let drain = Duration::from_secs(args.drain_timeout_s);
    let mut server = Server::start(args).await?;
    loop {
        tokio::select! {
            r = server.wait_loaded() => match r {
                Ok(()) => break,
                Err(e) => {
                    server.shutdown(Duration::from_secs(1)).await.ok();
                    return Err(e);
                }
            },
            // Reloadable as soon as the models are warm (and readiness says so), which may
            // be a moment before this loop sees the load task end.
            signal = signals.next() => match signal {
                signals::Received::Hangup => signals::reload(&server.state).await,
                signals::Received::Shutdown => return server.shutdown(drain).await,
            },
        }
    }
    signals.reload_on_hangup_until_shutdown(&server.state).await;
    tracing::info!("shutdown signal: draining");
    server.shutdown(drain).await?;
    tracing::info!("drained, exiting");
    Ok(())
}
