//! Shutdown that is never held: streams end when the drain begins, and the
//! connections still open when it ends are closed.
//!
//! - [`EndStreamsOnShutdown`] wraps a service whose streams would otherwise
//!   stay open as long as their client (gRPC reflection): once the drain
//!   begins, a response still waiting for its next message ends with
//!   UNAVAILABLE trailers instead, and then its request stream ends too, so
//!   the handler reading it lets go of the HTTP/2 stream. Our own streams
//!   (WatchConstraints, health Watch) end themselves on the same token.
//! - [`ForceClosable`] wraps each accepted connection: once the drain
//!   deadline passes (or a second signal comes), its reads and writes fail,
//!   so hyper drops the connection and every call on it.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};

use bytes::Bytes;
use http_body::Frame;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio_util::sync::{CancellationToken, WaitForCancellationFutureOwned};
use tonic::Status;
use tonic::body::Body;
use tonic::server::NamedService;
use tonic::transport::server::Connected;

/// The status a stream ended by the drain gets.
fn shutting_down() -> Status {
    Status::unavailable("the server is shutting down; call again")
}

/// A service whose response bodies end once `shutdown` is cancelled.
#[derive(Clone, Debug)]
pub struct EndStreamsOnShutdown<S> {
    inner: S,
    shutdown: CancellationToken,
}

impl<S> EndStreamsOnShutdown<S> {
    pub fn new(inner: S, shutdown: CancellationToken) -> Self {
        Self { inner, shutdown }
    }
}

impl<S: NamedService> NamedService for EndStreamsOnShutdown<S> {
    const NAME: &'static str = S::NAME;
}

impl<S> tower::Service<http::Request<Body>> for EndStreamsOnShutdown<S>
where
    S: tower::Service<http::Request<Body>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
    S::Error: 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        // The request stream ends once the response has (or is dropped): a
        // handler reading it (reflection's task does) then lets go of the
        // HTTP/2 stream, which the connection's drain waits for.
        let responded = CancellationToken::new();
        let request = request.map(|inner| {
            Body::new(EndWhenRespondedBody {
                inner: Some(inner),
                responded: Box::pin(responded.clone().cancelled_owned()),
            })
        });
        let future = self.inner.call(request);
        let shutdown = self.shutdown.clone();
        Box::pin(async move {
            let response = future.await?;
            Ok(response.map(|inner| {
                Body::new(EndOnShutdownBody {
                    inner,
                    cancelled: Box::pin(shutdown.cancelled_owned()),
                    ended: false,
                    responded: Some(responded.drop_guard()),
                })
            }))
        })
    }
}

/// A gRPC response body that, once cancelled and waiting for its next
/// frame, ends with `grpc-status: UNAVAILABLE` trailers. Frames already
/// there pass first; tonic frames hold whole messages, so the trailers never
/// cut one.
struct EndOnShutdownBody {
    inner: Body,
    cancelled: Pin<Box<WaitForCancellationFutureOwned>>,
    ended: bool,
    /// Ends the request stream when the trailers are sent, or on drop.
    responded: Option<tokio_util::sync::DropGuard>,
}

impl http_body::Body for EndOnShutdownBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        if this.ended {
            return Poll::Ready(None);
        }
        if let Poll::Ready(frame) = Pin::new(&mut this.inner).poll_frame(cx) {
            return Poll::Ready(frame);
        }
        if this.cancelled.as_mut().poll(cx).is_pending() {
            return Poll::Pending;
        }
        this.ended = true;
        this.responded.take();
        let mut trailers = http::HeaderMap::new();
        Poll::Ready(Some(
            shutting_down()
                .add_header(&mut trailers)
                .map(|()| Frame::trailers(trailers)),
        ))
    }

    fn is_end_stream(&self) -> bool {
        self.ended || self.inner.is_end_stream()
    }
}

/// A request body that ends (and lets go of the connection's stream) once
/// its response has ended.
struct EndWhenRespondedBody {
    inner: Option<Body>,
    responded: Pin<Box<WaitForCancellationFutureOwned>>,
}

impl http_body::Body for EndWhenRespondedBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        let Some(inner) = &mut this.inner else {
            return Poll::Ready(None);
        };
        if let Poll::Ready(frame) = Pin::new(inner).poll_frame(cx) {
            return Poll::Ready(frame);
        }
        if this.responded.as_mut().poll(cx).is_pending() {
            return Poll::Pending;
        }
        this.inner = None;
        Poll::Ready(None)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.as_ref().is_none_or(Body::is_end_stream)
    }
}

/// An accepted connection whose I/O fails once `force` is cancelled.
pub struct ForceClosable<IO> {
    inner: IO,
    closed: Pin<Box<WaitForCancellationFutureOwned>>,
}

impl<IO> ForceClosable<IO> {
    pub fn new(inner: IO, force: &CancellationToken) -> Self {
        Self {
            inner,
            closed: Box::pin(force.clone().cancelled_owned()),
        }
    }

    /// Ready (with the error to return) once the connection is force-closed;
    /// otherwise registers the waker, so a connection idle in a read wakes.
    fn poll_closed(&mut self, cx: &mut Context<'_>) -> Poll<io::Error> {
        self.closed.as_mut().poll(cx).map(|()| {
            io::Error::new(
                io::ErrorKind::ConnectionAborted,
                "closed at the drain deadline",
            )
        })
    }
}

impl<IO: Connected> Connected for ForceClosable<IO> {
    type ConnectInfo = IO::ConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

impl<IO: AsyncRead + Unpin> AsyncRead for ForceClosable<IO> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if let Poll::Ready(e) = self.poll_closed(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for ForceClosable<IO> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        if let Poll::Ready(e) = self.poll_closed(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        if let Poll::Ready(e) = self.poll_closed(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        if let Poll::Ready(e) = self.poll_closed(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use http_body::Body as _;
    use http_body_util::BodyExt;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    use super::*;

    #[tokio::test]
    async fn a_pending_body_ends_with_unavailable_trailers_once_cancelled() {
        let token = CancellationToken::new();
        let (tx, rx) = tokio::sync::mpsc::channel::<Result<Frame<Bytes>, Status>>(4);
        let inner = Body::new(http_body_util::StreamBody::new(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        ));
        let responded = CancellationToken::new();
        let mut body = EndOnShutdownBody {
            inner,
            cancelled: Box::pin(token.clone().cancelled_owned()),
            ended: false,
            responded: Some(responded.clone().drop_guard()),
        };
        tx.send(Ok(Frame::data(Bytes::from_static(b"one"))))
            .await
            .unwrap();
        let first = body.frame().await.unwrap().unwrap();
        assert_eq!(first.into_data().unwrap(), "one");
        token.cancel();
        let last = body.frame().await.unwrap().unwrap();
        let trailers = last.into_trailers().unwrap();
        assert_eq!(trailers["grpc-status"], "14");
        assert!(body.frame().await.is_none());
        assert!(body.is_end_stream());
        assert!(responded.is_cancelled(), "the request stream is told");
        drop(tx);
    }

    #[tokio::test]
    async fn a_request_body_ends_once_its_response_has() {
        let responded = CancellationToken::new();
        let (tx, rx) = tokio::sync::mpsc::channel::<Result<Frame<Bytes>, Status>>(4);
        let mut body = EndWhenRespondedBody {
            inner: Some(Body::new(http_body_util::StreamBody::new(
                tokio_stream::wrappers::ReceiverStream::new(rx),
            ))),
            responded: Box::pin(responded.clone().cancelled_owned()),
        };
        tx.send(Ok(Frame::data(Bytes::from_static(b"req"))))
            .await
            .unwrap();
        let first = body.frame().await.unwrap().unwrap();
        assert_eq!(first.into_data().unwrap(), "req");
        drop(responded.drop_guard());
        assert!(body.frame().await.is_none());
        assert!(body.is_end_stream());
        assert!(tx.is_closed(), "the inner stream is let go");
    }

    #[tokio::test]
    async fn a_connection_idle_in_a_read_fails_once_force_closed() {
        let force = CancellationToken::new();
        let (near, mut far) = tokio::io::duplex(64);
        let mut conn = ForceClosable::new(near, &force);
        far.write_all(b"hi").await.unwrap();
        let mut buf = [0u8; 2];
        conn.read_exact(&mut buf).await.unwrap();
        let reading = tokio::spawn(async move {
            let mut buf = [0u8; 1];
            conn.read(&mut buf).await
        });
        force.cancel();
        let error = reading.await.unwrap().unwrap_err();
        assert_eq!(error.kind(), io::ErrorKind::ConnectionAborted);
    }
}
