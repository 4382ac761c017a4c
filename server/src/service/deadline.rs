//! Deadlines that end as `DEADLINE_EXCEEDED`, for the client and in the
//! metrics.
//!
//! tonic's transport enforces `grpc-timeout` itself, outside every layer
//! of ours (`transport/service/grpc_timeout.rs`): when the deadline passes it
//! drops the call and answers `CANCELLED` "Timeout expired"
//! (`Status::from_error` maps its `TimeoutExpired` so), and the metrics layer,
//! whose future is dropped, counts `CANCELLED`. [`DeadlineLayer`] sits
//! inside the metrics layer and enforces the same header first: it starts
//! its timer in `call`, which tonic's timeout runs before starting its own,
//! so its deadline is never the later one; and tonic's timeout polls the
//! call before its timer, so once the deadline has passed the call answers
//! `DEADLINE_EXCEEDED` before tonic's timer is looked at: checked before
//! the call is polled and again after it, since the deadline can pass during
//! a poll (decoding and checking a cloud takes ms) and tonic, looking at its
//! timer right after, may find it fired (the end-to-end test over bare
//! HTTP/2 caught "Timeout expired" so, 1 call in 30). "Passed" is read
//! from the clock as well as from the timer: tokio fires the timers of one
//! tick in batches of 32 wakers, so tonic's timer can be seen fired while
//! ours, due in the same tick, is not yet; the clock is past both by then
//! (a timer fires once the clock is past its deadline). The call's future is
//! dropped as before, which stops a Locate's search.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tonic::Status;
use tower::{Layer, Service};

/// The gRPC header that carries the client's timeout.
const GRPC_TIMEOUT: &str = "grpc-timeout";

/// The timeout in a `grpc-timeout` value: at most 8 digits, then a unit
/// (`H`, `M`, `S`, `m`, `u`, `n`), as the gRPC over HTTP/2 spec says.
/// `None` when absent or malformed (tonic ignores a malformed one too).
#[must_use]
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    let (digits, unit) = value.split_at_checked(value.len().checked_sub(1)?)?;
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Answers `DEADLINE_EXCEEDED` once a call's `grpc-timeout` has passed.
#[derive(Clone, Copy, Debug, Default)]
pub struct DeadlineLayer;

impl<S> Layer<S> for DeadlineLayer {
    type Service = Deadline<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Deadline { inner }
    }
}

#[derive(Clone, Debug)]
pub struct Deadline<S> {
    inner: S,
}

impl<S, ReqBody, ResBody> Service<http::Request<ReqBody>> for Deadline<S>
where
    S: Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    ResBody: Default,
{
    type Response = http::Response<ResBody>;
    type Error = S::Error;
    type Future = DeadlineFuture<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let timeout = request
            .headers()
            .get(GRPC_TIMEOUT)
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout);
        // The timer starts here, before tonic's (see the module docs).
        let sleep = timeout.map(|t| (t, Box::pin(tokio::time::sleep(t))));
        DeadlineFuture {
            inner: self.inner.call(request),
            sleep,
        }
    }
}

pin_project_lite::pin_project! {
    pub struct DeadlineFuture<F> {
        #[pin]
        inner: F,
        sleep: Option<(Duration, Pin<Box<tokio::time::Sleep>>)>,
    }
}

impl<F, ResBody, E> Future for DeadlineFuture<F>
where
    F: Future<Output = Result<http::Response<ResBody>, E>>,
    ResBody: Default,
{
    type Output = Result<http::Response<ResBody>, E>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = self.project();
        let exceeded = |timeout: &Duration| {
            let status = Status::deadline_exceeded(format!(
                "the call's deadline (grpc-timeout {timeout:?}) passed before it finished"
            ));
            Poll::Ready(Ok(status.into_http()))
        };
        if let Some((timeout, sleep)) = this.sleep
            && (sleep.as_mut().poll(cx).is_ready()
                || tokio::time::Instant::now() >= sleep.deadline())
        {
            return exceeded(timeout);
        }
        match this.inner.poll(cx) {
            Poll::Ready(output) => Poll::Ready(output),
            // The deadline passed while the call was being polled (decoding
            // and checking a 4.9 MB cloud takes ms): tonic polls its timer
            // right after this, so answer now.
            Poll::Pending => match this.sleep {
                Some((timeout, sleep)) if tokio::time::Instant::now() >= sleep.deadline() => {
                    exceeded(timeout)
                }
                _ => Poll::Pending,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_values_parse_as_the_spec_says() {
        assert_eq!(parse_grpc_timeout("1m"), Some(Duration::from_millis(1)));
        assert_eq!(parse_grpc_timeout("5S"), Some(Duration::from_secs(5)));
        assert_eq!(parse_grpc_timeout("2H"), Some(Duration::from_secs(7200)));
        assert_eq!(parse_grpc_timeout("3M"), Some(Duration::from_secs(180)));
        assert_eq!(parse_grpc_timeout("250u"), Some(Duration::from_micros(250)));
        assert_eq!(
            parse_grpc_timeout("99999999n"),
            Some(Duration::from_nanos(99_999_999))
        );
        for bad in ["", "m", "123456789m", "1x", "-1m", "1.5S", "é"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad:?}");
        }
    }

    /// A call that never finishes.
    #[derive(Clone)]
    struct Never;

    impl Service<http::Request<()>> for Never {
        type Response = http::Response<String>;
        type Error = std::convert::Infallible;
        type Future = std::future::Pending<Result<http::Response<String>, Self::Error>>;

        fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, _request: http::Request<()>) -> Self::Future {
            std::future::pending()
        }
    }

    #[tokio::test]
    async fn a_call_past_its_grpc_timeout_answers_deadline_exceeded() {
        let mut service = DeadlineLayer.layer(Never);
        let request = http::Request::builder()
            .header(GRPC_TIMEOUT, "20m")
            .body(())
            .unwrap();
        let Ok(response) = service.call(request).await;
        let status = Status::from_header_map(response.headers()).expect("a status");
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded);
        assert!(status.message().contains("20ms"), "{status:?}");
    }
}
