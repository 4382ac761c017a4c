//! Serving while the store is replayed: the port answers at once, health
//! says NOT_SERVING, and every call to a service whose engine is not open
//! yet gets UNAVAILABLE with a message that says why, instead of hanging
//! until the replay ends.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};

use tonic::Status;
use tonic::body::Body;
use tonic::server::NamedService;

/// The message of a call made during the replay.
pub const STARTING: &str =
    "the server is starting: the store is being replayed; call again once health is SERVING";

/// A service that is set once the store is open; until then it answers
/// every call with UNAVAILABLE ([`STARTING`]). Clones share the slot.
#[derive(Debug)]
pub struct UntilOpen<S> {
    slot: Arc<OnceLock<S>>,
}

impl<S> Clone for UntilOpen<S> {
    fn clone(&self) -> Self {
        Self {
            slot: self.slot.clone(),
        }
    }
}

impl<S> Default for UntilOpen<S> {
    fn default() -> Self {
        Self {
            slot: Arc::new(OnceLock::new()),
        }
    }
}

impl<S> UntilOpen<S> {
    /// Calls from now on go to `service`. Only the first call has effect.
    pub fn open(&self, service: S) {
        let _ = self.slot.set(service);
    }
}

impl<S: NamedService> NamedService for UntilOpen<S> {
    const NAME: &'static str = S::NAME;
}

impl<S> tower::Service<http::Request<Body>> for UntilOpen<S>
where
    S: tower::Service<http::Request<Body>, Response = http::Response<Body>, Error = Infallible>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Infallible>> + Send>>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        // tonic's generated servers are always ready; the clone below is
        // readied in the call.
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        match self.slot.get() {
            Some(service) => {
                let mut service = service.clone();
                Box::pin(async move {
                    std::future::poll_fn(|cx| service.poll_ready(cx)).await?;
                    service.call(request).await
                })
            }
            None => Box::pin(std::future::ready(Ok(
                Status::unavailable(STARTING).into_http()
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use tower::Service;

    use super::*;

    /// Answers every call with OK and an empty body.
    #[derive(Clone)]
    struct Ok200;

    impl tower::Service<http::Request<Body>> for Ok200 {
        type Response = http::Response<Body>;
        type Error = Infallible;
        type Future = std::future::Ready<Result<http::Response<Body>, Infallible>>;

        fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, _request: http::Request<Body>) -> Self::Future {
            let mut response = http::Response::new(Body::default());
            response
                .headers_mut()
                .insert("grpc-status", http::HeaderValue::from_static("0"));
            std::future::ready(Ok(response))
        }
    }

    fn grpc_status(response: &http::Response<Body>) -> Option<&str> {
        response
            .headers()
            .get("grpc-status")
            .and_then(|v| v.to_str().ok())
    }

    #[tokio::test]
    async fn calls_before_open_are_unavailable_and_calls_after_reach_the_service() {
        let mut gate = UntilOpen::<Ok200>::default();
        let before = gate.call(http::Request::new(Body::default())).await;
        let Ok(before) = before;
        assert_eq!(grpc_status(&before), Some("14"), "UNAVAILABLE");
        let status = Status::from_header_map(before.headers()).expect("a status");
        assert_eq!(status.message(), STARTING);

        // A clone shares the slot: the router holds one, serve opens another.
        gate.clone().open(Ok200);
        let Ok(after) = gate.call(http::Request::new(Body::default())).await;
        assert_eq!(grpc_status(&after), Some("0"));
    }
}
