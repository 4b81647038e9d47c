//! The accept loop of `eds-cloud serve`: plain TCP or TLS ([`crate::tls`]), HTTP/1.1 by hyper,
//! with the connection limits of `[limits]`.
//!
//! - at most `max_connections` open at once: one more is closed at accept
//!   (`eds_connections_refused_total{reason="max_connections"}`);
//! - a TLS handshake runs in the connection's own task, so a client that never finishes one
//!   holds only its own slot, for at most `[tls] handshake_timeout_secs`;
//! - a request's header section must arrive within `header_timeout_secs` (slow-loris; the
//!   body is under `[rate] request_timeout_secs`), and a connection buffers at most
//!   `max_header_bytes`: memory per connection is bounded by that plus the body limits;
//! - each request carries the connection's [`Peer`] (address and TLS client identity) as
//!   `ConnectInfo`, for the per-source rate limit and the device binding;
//! - a graceful shutdown lets requests in progress finish.

use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};

use crate::conn::{Envelope, Peer};
use crate::metrics::Metrics;
use crate::tls::{ClientIdentity, Tls};

/// Connection limits.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// TLS, or plain HTTP.
    pub tls: Option<Arc<Tls>>,
    /// Most connections open at once.
    pub max_connections: usize,
    /// Longest wait for a request's header section.
    pub header_timeout: Duration,
    /// Most bytes a connection buffers (the header section must fit).
    pub max_header_bytes: usize,
}

/// A plain or a TLS connection.
#[derive(Debug)]
pub enum Conn {
    /// Plain TCP.
    Plain(TcpStream),
    /// TLS over TCP.
    Tls(Box<tokio_rustls::server::TlsStream<TcpStream>>),
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_write(cx, buf),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_flush(cx),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Conn::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }
}

/// Serves `router` on `listener` until `shutdown` completes, then waits (at most 30 s) for the
/// requests in progress.
pub async fn serve(
    listener: TcpListener,
    router: axum::Router,
    options: ServeOptions,
    metrics: Arc<Metrics>,
    shutdown: impl Future<Output = ()>,
) -> io::Result<()> {
    let max = options.max_connections.max(1);
    let slots = Arc::new(tokio::sync::Semaphore::new(max));
    {
        let slots = slots.clone();
        metrics.gauge(
            "eds_connections_open",
            "connections open now (at most limits.max_connections)",
            move || (max - slots.available_permits()) as f64,
        );
    }
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let (tcp, addr) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // EMFILE and the like: wait instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            metrics.inc("eds_connections_refused_total{reason=\"max_connections\"}");
            drop(tcp);
            continue;
        };
        let _ = tcp.set_nodelay(true);
        let options = options.clone();
        let router = router.clone();
        let metrics = metrics.clone();
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            let _slot = slot;
            let (io, client) = match &options.tls {
                None => (Conn::Plain(tcp), ClientIdentity::None),
                Some(tls) => {
                    let (acceptor, verifier) = tls.acceptor();
                    match tokio::time::timeout(tls.handshake_timeout(), acceptor.accept(tcp)).await
                    {
                        Ok(Ok(s)) => {
                            let client = crate::tls::identify(
                                verifier.as_ref(),
                                s.get_ref().1.peer_certificates(),
                            );
                            (Conn::Tls(Box::new(s)), client)
                        }
                        Ok(Err(e)) => {
                            metrics.inc("eds_connections_refused_total{reason=\"tls_handshake\"}");
                            tracing::debug!(%addr, error = %e, "TLS handshake failed");
                            return;
                        }
                        Err(_) => {
                            metrics.inc(
                                "eds_connections_refused_total{reason=\"tls_handshake_timeout\"}",
                            );
                            return;
                        }
                    }
                }
            };
            let peer = Peer { addr, client };
            let service =
                hyper_util::service::TowerToHyperService::new(tower::ServiceExt::map_request(
                    router,
                    move |req: hyper::Request<hyper::body::Incoming>| {
                        let mut req = req.map(axum::body::Body::new);
                        req.extensions_mut().insert(ConnectInfo(peer.clone()));
                        req
                    },
                ));
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(options.header_timeout)
                .max_buf_size(options.max_header_bytes.max(8192));
            let conn = builder.serve_connection(
                TokioIo::new(Envelope::new(io)),
                service_fn_infallible(service),
            );
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                r = conn.as_mut() => {
                    if let Err(e) = r { tracing::trace!(%addr, error = %e, "connection ended"); }
                    return;
                }
                _ = stop.changed() => {}
            }
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        });
    }
    let _ = stop_tx.send(true);
    let _ = tokio::time::timeout(
        Duration::from_secs(30),
        slots.acquire_many(u32::try_from(max).unwrap_or(u32::MAX)),
    )
    .await;
    Ok(())
}

/// The hyper service as it is (a name for the bound: its error type is `Infallible`).
fn service_fn_infallible<S>(s: S) -> S
where
    S: hyper::service::Service<
        hyper::Request<hyper::body::Incoming>,
        Response = axum::response::Response,
        Error = Infallible,
    >,
{
    s
}
