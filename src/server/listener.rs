//! What every listener does before a protocol sees a connection: the connection limit,
//! TCP_NODELAY, optional TLS (rustls), and a deadline for the handshake and the first bytes,
//! so an idle or slow-loris client cannot hold a slot forever. HTTP connections are then
//! served by hyper (with its header-read timeout); gRPC connections go to tonic.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use futures::{Stream, StreamExt};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio::time::Sleep;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;

use crate::api::auth::ClientCertificate;
use crate::telemetry::Metrics;

/// The protocol a listener speaks (how it turns away a connection over the limit).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Http,
    Grpc,
}

/// Per-listener connection settings.
#[derive(Clone)]
pub struct ListenerConfig {
    /// Name in metrics and logs (`http`, `grpc`, `admin`).
    pub name: &'static str,
    pub protocol: Protocol,
    /// Open connections at once; further ones are turned away at once.
    pub max_connections: usize,
    /// Time a new connection has for its TLS handshake and first request bytes
    /// (HTTP/1: the whole request head).
    pub first_bytes_timeout: Duration,
    pub tls: Option<TlsAcceptor>,
}

enum Io {
    Plain(TcpStream),
    Tls(Box<TlsStream<TcpStream>>),
}

/// An accepted connection holding its slot of the connection limit until dropped.
pub struct Conn {
    io: Io,
    first_read: Option<Pin<Box<Sleep>>>,
    peer: Option<SocketAddr>,
    /// The client certificate the TLS handshake verified (mutual TLS).
    certificate: Option<ClientCertificate>,
    _slot: OwnedSemaphorePermit,
    _open: OpenGauge,
}

/// Keeps `sea_connections{listener}` equal to the open connections.
struct OpenGauge(prometheus::IntGauge);

impl Drop for OpenGauge {
    fn drop(&mut self) {
        self.0.dec();
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if let Some(deadline) = self.first_read.as_mut()
            && deadline.as_mut().poll(cx).is_ready()
        {
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "no request bytes within the first-bytes timeout",
            )));
        }
        let before = buf.filled().len();
        let r = match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        };
        if matches!(r, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            self.first_read = None;
        }
        r
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_write(cx, buf),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_flush(cx),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }
}

/// What tonic puts on every gRPC request of a connection.
#[derive(Debug, Clone)]
pub struct ConnInfo {
    pub remote_addr: Option<SocketAddr>,
    pub certificate: Option<ClientCertificate>,
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        ConnInfo {
            remote_addr: self.peer,
            certificate: self.certificate.clone(),
        }
    }
}

/// The answer to a plain-HTTP connection over the limit.
fn over_limit_response() -> Vec<u8> {
    let body =
        r#"{"error":{"code":"overloaded","message":"too many open connections; retry after 1s"}}"#;
    format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 1\r\n\
         connection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Accepts connections until `stop`, and yields them limited, timed and TLS-terminated.
pub fn incoming(
    listener: TcpListener,
    cfg: ListenerConfig,
    metrics: Arc<Metrics>,
    stop: CancellationToken,
) -> impl Stream<Item = io::Result<Conn>> {
    let (tx, rx) = mpsc::channel(64);
    let slots = Arc::new(Semaphore::new(cfg.max_connections.max(1)));
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = tokio::select! {
                _ = stop.cancelled() => break,
                r = listener.accept() => match r {
                    Ok(c) => c,
                    Err(e) => {
                        // Out of file descriptors and the like: back off, keep serving.
                        tracing::warn!(listener = cfg.name, error = %e, "accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                },
            };
            let _ = tcp.set_nodelay(true);
            let Ok(slot) = slots.clone().try_acquire_owned() else {
                metrics
                    .connections_rejected
                    .with_label_values(&[cfg.name])
                    .inc();
                turn_away(tcp, &cfg);
                continue;
            };
            let (cfg, tx, metrics) = (cfg.clone(), tx.clone(), metrics.clone());
            tokio::spawn(async move {
                let gauge = metrics.connections.with_label_values(&[cfg.name]);
                gauge.inc();
                let open = OpenGauge(gauge);
                match establish(tcp, peer, &cfg).await {
                    Ok(io) => {
                        let certificate = match &io {
                            Io::Tls(s) => s
                                .get_ref()
                                .1
                                .peer_certificates()
                                .and_then(|chain| chain.first())
                                .and_then(|leaf| super::tls::subject_name(leaf))
                                .map(ClientCertificate),
                            Io::Plain(_) => None,
                        };
                        let conn = Conn {
                            io,
                            first_read: Some(Box::pin(tokio::time::sleep(cfg.first_bytes_timeout))),
                            peer: Some(peer),
                            certificate,
                            _slot: slot,
                            _open: open,
                        };
                        let _ = tx.send(Ok(conn)).await;
                    }
                    Err(e) => {
                        tracing::debug!(listener = cfg.name, %peer, error = %e, "connection dropped before its first request")
                    }
                }
            });
        }
    });
    ReceiverStream::new(rx)
}

async fn establish(tcp: TcpStream, peer: SocketAddr, cfg: &ListenerConfig) -> io::Result<Io> {
    let Some(tls) = &cfg.tls else {
        return Ok(Io::Plain(tcp));
    };
    match tokio::time::timeout(cfg.first_bytes_timeout, tls.accept(tcp)).await {
        Ok(Ok(s)) => Ok(Io::Tls(Box::new(s))),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(io::Error::new(
            io::ErrorKind::TimedOut,
            format!("TLS handshake from {peer} not finished within the first-bytes timeout"),
        )),
    }
}

/// Over the connection limit: plain HTTP gets a 503 JSON answer, everything else is closed.
fn turn_away(mut tcp: TcpStream, cfg: &ListenerConfig) {
    if cfg.protocol == Protocol::Http && cfg.tls.is_none() {
        tokio::spawn(async move {
            let _ = tokio::time::timeout(
                Duration::from_secs(1),
                tcp.write_all(&over_limit_response()),
            )
            .await;
        });
    }
}

/// Serves HTTP/1.1 and HTTP/2 on `incoming` with `app` until `stop`; then keeps the open
/// connections for `grace` (requests already sent get their answer, and the app closes
/// each connection after it) before the graceful shutdown lets in-flight requests finish.
pub async fn serve_http(
    incoming: impl Stream<Item = io::Result<Conn>>,
    app: axum::Router,
    header_read_timeout: Duration,
    grace: Duration,
    stop: CancellationToken,
) -> io::Result<()> {
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(header_read_timeout);
    builder.http2().timer(TokioTimer::new());
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    tokio::pin!(incoming);
    loop {
        let conn = tokio::select! {
            _ = stop.cancelled() => break,
            c = incoming.next() => match c {
                Some(Ok(c)) => c,
                Some(Err(_)) => continue,
                None => break,
            },
        };
        // The client's address, for the access log, and its verified certificate.
        let (peer, certificate) = (conn.peer, conn.certificate.clone());
        let app =
            tower::ServiceExt::map_request(app.clone(), move |mut r: axum::extract::Request<_>| {
                if let Some(peer) = peer {
                    r.extensions_mut().insert(axum::extract::ConnectInfo(peer));
                }
                if let Some(c) = &certificate {
                    r.extensions_mut().insert(c.clone());
                }
                r
            });
        let service = TowerToHyperService::new(app);
        let served = builder
            .serve_connection_with_upgrades(TokioIo::new(conn), service)
            .into_owned();
        let served = graceful.watch(served);
        tokio::spawn(async move {
            let _ = served.await;
        });
    }
    tokio::time::sleep(grace).await;
    graceful.shutdown().await;
    Ok(())
}
