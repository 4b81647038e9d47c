//! The connections `eds-cloud serve` accepts: TCP streams whose parse-error responses are the
//! JSON error envelope too.
//!
//! hyper answers some requests itself, before the router sees them, with an empty body: a
//! request target longer than 65 534 bytes (`414 URI Too Long`, the most the `http` crate can
//! represent: no middleware can see such a request), a header section above hyper's buffer
//! (`431`) and an unparseable request (`400`). It then closes the connection. [`Envelope`]
//! recognises exactly such a response as hyper writes it (one write of a bare head: no
//! content type, `content-length: 0`) and writes the envelope
//! `{"error": {"code": "uri_too_long" | "headers_too_large" | "bad_request", "message"}}`
//! instead. Every other write passes through unchanged.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};

/// A TCP listener whose connections are [`Envelope`]s.
#[derive(Debug)]
pub struct EnvelopeListener(pub TcpListener);

impl axum::serve::Listener for EnvelopeListener {
    type Io = Envelope<TcpStream>;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let (io, addr) = axum::serve::Listener::accept(&mut self.0).await;
        (Envelope::new(io), addr)
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        self.0.local_addr()
    }
}

/// Who is at the other end of a connection: its address (the per-source rate limit) and its
/// TLS client identity (the device binding, [`crate::tls`]). Set on every request by
/// [`crate::listen::serve`], or by `into_make_service_with_connect_info::<Peer>()` over an
/// [`EnvelopeListener`] (plain TCP, no client identity).
#[derive(Debug, Clone)]
pub struct Peer {
    /// The client's address.
    pub addr: std::net::SocketAddr,
    /// Its TLS client certificate, judged.
    pub client: crate::tls::ClientIdentity,
}

impl axum::extract::connect_info::Connected<axum::serve::IncomingStream<'_, EnvelopeListener>>
    for Peer
{
    fn connect_info(stream: axum::serve::IncomingStream<'_, EnvelopeListener>) -> Self {
        Peer {
            addr: *stream.remote_addr(),
            client: crate::tls::ClientIdentity::None,
        }
    }
}

/// A connection that rewrites hyper's bodiless parse-error responses into the JSON envelope.
#[derive(Debug)]
pub struct Envelope<T> {
    inner: T,
    /// A replacement being written, and how much of it is out.
    pending: Option<(Vec<u8>, usize)>,
}

impl<T> Envelope<T> {
    /// Wraps a connection.
    pub fn new(inner: T) -> Self {
        Envelope {
            inner,
            pending: None,
        }
    }
}

/// The envelope response for one of hyper's automatic error heads, `None` for anything else.
pub fn replacement(buf: &[u8]) -> Option<Vec<u8>> {
    if buf.len() > 512 || !buf.ends_with(b"\r\n\r\n") {
        return None;
    }
    let head = std::str::from_utf8(buf).ok()?;
    let (status, code, message) = if head.starts_with("HTTP/1.1 414 ") {
        (
            "414 URI Too Long",
            "uri_too_long",
            "the request target is longer than 65534 bytes (device ids have at most 64)",
        )
    } else if head.starts_with("HTTP/1.1 431 ") {
        (
            "431 Request Header Fields Too Large",
            "headers_too_large",
            "the request's header section is too large",
        )
    } else if head.starts_with("HTTP/1.1 400 ") {
        (
            "400 Bad Request",
            "bad_request",
            "the request could not be parsed as HTTP/1.1",
        )
    } else {
        return None;
    };
    let lower = head.to_ascii_lowercase();
    if lower.contains("\r\ncontent-type:") || !lower.contains("\r\ncontent-length: 0\r\n") {
        return None;
    }
    let body = serde_json::json!({"error": {"code": code, "message": message}}).to_string();
    Some(
        format!(
            "HTTP/1.1 {status}\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            body.len()
        )
        .into_bytes(),
    )
}

impl<T: AsyncRead + Unpin> AsyncRead for Envelope<T> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Envelope<T> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        if this.pending.is_none() {
            match replacement(buf) {
                Some(r) => this.pending = Some((r, 0)),
                None => return Pin::new(&mut this.inner).poll_write(cx, buf),
            }
        }
        // Writing the replacement: the caller's `buf` (the same head on every call until it
        // is reported written) counts as written once the whole replacement is out.
        while let Some((r, done)) = this.pending.as_mut() {
            if *done == r.len() {
                this.pending = None;
                return Poll::Ready(Ok(buf.len()));
            }
            match Pin::new(&mut this.inner).poll_write(cx, &r[*done..]) {
                Poll::Ready(Ok(0)) => return Poll::Ready(Err(io::ErrorKind::WriteZero.into())),
                Poll::Ready(Ok(n)) => *done += n,
                Poll::Ready(Err(e)) => {
                    this.pending = None;
                    return Poll::Ready(Err(e));
                }
                Poll::Pending => return Poll::Pending,
            }
        }
        Poll::Ready(Ok(buf.len()))
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    // Not vectored: hyper then writes a response head as one buffer, which is what
    // `replacement` recognises.
    fn is_write_vectored(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_bare_error_heads_are_replaced() {
        let head = b"HTTP/1.1 414 URI Too Long\r\ncontent-length: 0\r\ndate: Thu, 01 Jan 2026 00:00:00 GMT\r\n\r\n";
        let r = String::from_utf8(replacement(head).unwrap()).unwrap();
        assert!(r.starts_with("HTTP/1.1 414 URI Too Long\r\n"), "{r}");
        assert!(r.contains("\"code\":\"uri_too_long\""), "{r}");
        // A JSON 400 of the router, a 200, a body chunk: untouched.
        for other in [
            &b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/json\r\ncontent-length: 0\r\n\r\n"[..],
            b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n",
            b"HTTP/1.1 414 URI Too Long\r\ncontent-length: 0\r\n\r\nbody",
            b"{\"x\":1}",
        ] {
            assert_eq!(replacement(other), None);
        }
    }
}
