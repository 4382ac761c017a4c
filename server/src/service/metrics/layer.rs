//! A tower layer on the tonic server that counts every RPC by method and gRPC
//! status code and times it.
//!
//! - **Status.** tonic sends `grpc-status` in the response *headers* when a
//!   handler fails before answering (a "trailers-only" response: every
//!   unary error, a stream refused at once) and in the *trailers* otherwise.
//!   The layer reads the headers first; when they carry no status it wraps
//!   the body and reads the trailers as they pass. A body that ends without
//!   a status counts as `UNKNOWN`; one dropped before its trailers (the
//!   client went away mid-stream) as `CANCELLED`, or as `DEADLINE_EXCEEDED`
//!   when its `grpc-timeout` has passed or is within [`DEADLINE_SLACK`] or
//!   half the timeout, the larger, of passing: a client's deadline timer
//!   starts before the server sees the call, so its cancel (tonic's client
//!   resets the stream) arrives before the server's own timer would fire,
//!   by the transport time and by however long the server's I/O threads
//!   waited for a core (a search holds both cores between its stage checks;
//!   CI saw a call counted `CANCELLED` with the fixed 10 ms alone).
//! - **Latency** is measured from the request to the response headers: the
//!   server's work for a unary RPC, the time to open a stream for a
//!   streaming one (a WatchConstraints stream lives as long as its client,
//!   which says nothing about the server).
//! - A streaming RPC counts once, when it ends.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, ready};
use std::time::Instant;

use http_body::Frame;
use tower::{Layer, Service};

use super::{Metrics, code_name};
use crate::service::deadline::parse_grpc_timeout;

/// How close to its deadline a dropped call counts as `DEADLINE_EXCEEDED`:
/// this, or half the timeout when that is more (see the module doc).
pub const DEADLINE_SLACK: std::time::Duration = std::time::Duration::from_millis(10);

/// Wraps the tonic router; pass-through when metrics are off.
#[derive(Clone, Debug, Default)]
pub struct RpcMetricsLayer {
    metrics: Option<Arc<Metrics>>,
}

impl RpcMetricsLayer {
    #[must_use]
    pub fn new(metrics: Option<Arc<Metrics>>) -> Self {
        Self { metrics }
    }
}

impl<S> Layer<S> for RpcMetricsLayer {
    type Service = RpcMetricsService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RpcMetricsService {
            inner,
            metrics: self.metrics.clone(),
        }
    }
}

#[derive(Clone, Debug)]
pub struct RpcMetricsService<S> {
    inner: S,
    metrics: Option<Arc<Metrics>>,
}

impl<S, ReqBody, ResBody> Service<http::Request<ReqBody>> for RpcMetricsService<S>
where
    S: Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
{
    type Response = http::Response<MeteredBody<ResBody>>;
    type Error = S::Error;
    type Future = MeteredFuture<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let pending = self.metrics.as_ref().map(|metrics| {
            let started = Instant::now();
            Pending {
                method: metrics.method_label(request.uri().path()),
                metrics: metrics.clone(),
                started,
                deadline_counts_from: request
                    .headers()
                    .get("grpc-timeout")
                    .and_then(|v| v.to_str().ok())
                    .and_then(parse_grpc_timeout)
                    .map(|t| started + t - DEADLINE_SLACK.max(t / 2).min(t)),
                counted: false,
            }
        });
        MeteredFuture {
            inner: self.inner.call(request),
            pending,
        }
    }
}

/// An RPC not yet counted. Dropped uncounted, it counts as `CANCELLED`.
struct Pending {
    metrics: Arc<Metrics>,
    method: String,
    started: Instant,
    /// From when a drop counts as `DEADLINE_EXCEEDED` (the call had a
    /// `grpc-timeout`).
    deadline_counts_from: Option<Instant>,
    counted: bool,
}

impl Pending {
    fn finish(mut self, code: &'static str) {
        self.metrics.rpc_finished(&self.method, code);
        self.counted = true;
    }
}

impl Drop for Pending {
    fn drop(&mut self) {
        if !self.counted {
            let deadline = self
                .deadline_counts_from
                .is_some_and(|from| Instant::now() >= from);
            let code = if deadline {
                "DEADLINE_EXCEEDED"
            } else {
                "CANCELLED"
            };
            self.metrics.rpc_finished(&self.method, code);
        }
    }
}

/// The `grpc-status` of a header map (headers or trailers), as a code name.
fn grpc_status(headers: &http::HeaderMap) -> Option<&'static str> {
    let value = headers.get("grpc-status")?;
    let code = value
        .to_str()
        .ok()
        .and_then(|s| s.trim().parse::<i32>().ok())
        .unwrap_or(2);
    Some(code_name(code))
}

pin_project_lite::pin_project! {
    pub struct MeteredFuture<F> {
        #[pin]
        inner: F,
        pending: Option<Pending>,
    }
}

impl<F, ResBody, E> Future for MeteredFuture<F>
where
    F: Future<Output = Result<http::Response<ResBody>, E>>,
{
    type Output = Result<http::Response<MeteredBody<ResBody>>, E>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = self.project();
        let result = ready!(this.inner.poll(cx));
        let mut pending = this.pending.take();
        if let Some(p) = &pending {
            p.metrics
                .rpc_headers(&p.method, p.started.elapsed().as_secs_f64());
        }
        Poll::Ready(match result {
            Ok(response) => {
                if let Some(code) = grpc_status(response.headers())
                    && let Some(p) = pending.take()
                {
                    p.finish(code);
                }
                Ok(response.map(|inner| MeteredBody { inner, pending }))
            }
            Err(e) => {
                if let Some(p) = pending {
                    p.finish("UNKNOWN");
                }
                Err(e)
            }
        })
    }
}

pin_project_lite::pin_project! {
    /// The response body, watched for the trailers' `grpc-status`.
    pub struct MeteredBody<B> {
        #[pin]
        inner: B,
        pending: Option<Pending>,
    }
}

impl<B: http_body::Body> http_body::Body for MeteredBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let frame = ready!(this.inner.poll_frame(cx));
        match &frame {
            Some(Ok(f)) => {
                if let Some(trailers) = f.trailers_ref()
                    && let Some(p) = this.pending.take()
                {
                    p.finish(grpc_status(trailers).unwrap_or("UNKNOWN"));
                }
            }
            Some(Err(_)) | None => {
                if let Some(p) = this.pending.take() {
                    p.finish("UNKNOWN");
                }
            }
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use std::convert::Infallible;

    use http_body_util::{BodyExt, Empty, Full};

    use super::*;

    type TestBody = http_body_util::combinators::UnsyncBoxBody<&'static [u8], Infallible>;

    /// Sends one request through the layer to a service answering `response`,
    /// and reads the whole body.
    async fn through_layer(
        metrics: &Arc<Metrics>,
        path: &str,
        response: impl FnOnce() -> http::Response<TestBody> + Send + 'static,
        read_body: bool,
    ) {
        let mut response = Some(response);
        let inner = tower::service_fn(move |_req: http::Request<()>| {
            let r = response.take().expect("called once")();
            async move { Ok::<_, Infallible>(r) }
        });
        let mut service = RpcMetricsLayer::new(Some(metrics.clone())).layer(inner);
        let request = http::Request::builder().uri(path).body(()).unwrap();
        let response = service.call(request).await.unwrap();
        if read_body {
            response.into_body().collect().await.unwrap();
        }
    }

    fn count(metrics: &Metrics, method: &str, code: &str) -> u64 {
        metrics
            .rpc_requests
            .get(&vec![
                ("method", method.to_owned()),
                ("code", code.to_owned()),
            ])
            .map_or(0, |c| c.get())
    }

    #[tokio::test]
    async fn status_comes_from_headers_trailers_or_a_dropped_body() {
        let metrics = Arc::new(Metrics::new(&[locus_proto::FILE_DESCRIPTOR_SET]));
        let ping = "/locus.v1.Context/Ping";

        // A trailers-only error: grpc-status in the headers.
        through_layer(
            &metrics,
            ping,
            || {
                http::Response::builder()
                    .header("grpc-status", "3")
                    .body(Empty::new().boxed_unsync())
                    .unwrap()
            },
            false,
        )
        .await;
        assert_eq!(count(&metrics, ping, "INVALID_ARGUMENT"), 1);

        // A normal response: grpc-status in the trailers.
        through_layer(
            &metrics,
            ping,
            || {
                let mut trailers = http::HeaderMap::new();
                trailers.insert("grpc-status", http::HeaderValue::from_static("0"));
                let body = Full::new(&b"message"[..])
                    .with_trailers(async move { Some(Ok(trailers)) })
                    .boxed_unsync();
                http::Response::new(body)
            },
            true,
        )
        .await;
        assert_eq!(count(&metrics, ping, "OK"), 1);

        // The trailers are never read: the client went away.
        through_layer(
            &metrics,
            "/locus.v1.Context/WatchConstraints",
            || http::Response::new(Full::new(&b""[..]).boxed_unsync()),
            false,
        )
        .await;
        assert_eq!(
            count(&metrics, "/locus.v1.Context/WatchConstraints", "CANCELLED"),
            1
        );

        // A body that ends without any status, on an unknown path.
        through_layer(
            &metrics,
            "/no.Such/Method",
            || http::Response::new(Empty::new().boxed_unsync()),
            true,
        )
        .await;
        assert_eq!(count(&metrics, "other", "UNKNOWN"), 1);

        // Each RPC was timed once, to its headers.
        let text = metrics.encode().unwrap();
        assert!(
            text.contains(r#"locus_rpc_duration_seconds_count{method="/locus.v1.Context/Ping"} 2"#),
            "{text}"
        );
        assert_eq!(count(&metrics, ping, "OK"), 1, "no double count");
    }
}
