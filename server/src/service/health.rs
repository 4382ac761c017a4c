//! `grpc.health.v1.Health` that tells the truth: NOT_SERVING until the store
//! is open, SERVING while it serves, NOT_SERVING again before the drain, and
//! every Watch stream ended at shutdown with NOT_SERVING as its last status.
//!
//! Statuses are kept for the whole server (`""`) and per service
//! (`locus.v1.Context`, `locus.v1.Perception`). They follow the process's
//! life only: a Perception with no model, or over its admission limit,
//! stays SERVING (that is load, not ill health).

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use futures::Stream;
use locus_proto::v1::context_server::ContextServer;
use locus_proto::v1::perception_server::PerceptionServer;
use tokio_util::sync::{CancellationToken, WaitForCancellationFutureOwned};
use tonic::server::NamedService;
use tonic::{Request, Response, Status};
use tonic_health::ServingStatus;
use tonic_health::pb::health_check_response::ServingStatus as WireStatus;
use tonic_health::pb::health_server::{Health, HealthServer};
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};
use tonic_health::server::{HealthReporter, HealthService};

use super::{ContextService, PerceptionService};

/// The names health reports on: the whole server, then each service.
pub const SERVICE_NAMES: [&str; 3] = [
    "",
    <ContextServer<ContextService> as NamedService>::NAME,
    <PerceptionServer<PerceptionService> as NamedService>::NAME,
];

/// Sets the statuses that [`health_service`] serves.
#[derive(Clone, Debug)]
pub struct HealthState {
    reporter: HealthReporter,
}

impl HealthState {
    /// Every name in [`SERVICE_NAMES`] NOT_SERVING.
    pub async fn new() -> Self {
        let state = Self {
            reporter: HealthReporter::new(),
        };
        state.set_all(ServingStatus::NotServing).await;
        state
    }

    /// The store is open: everything SERVING.
    pub async fn serving(&self) {
        self.set_all(ServingStatus::Serving).await;
    }

    /// Shutdown has begun: everything NOT_SERVING (watchers are told at once).
    pub async fn not_serving(&self) {
        self.set_all(ServingStatus::NotServing).await;
    }

    async fn set_all(&self, status: ServingStatus) {
        for name in SERVICE_NAMES {
            self.reporter.set_service_status(name, status).await;
        }
    }
}

/// The health service over `state`; its Watch streams end once `shutdown`
/// is cancelled.
#[must_use]
pub fn health_service(
    state: &HealthState,
    shutdown: CancellationToken,
) -> HealthServer<ShutdownHealth> {
    HealthServer::new(ShutdownHealth {
        inner: HealthService::from_health_reporter(state.reporter.clone()),
        shutdown,
    })
}

/// tonic-health's service, with Watch streams that end at shutdown.
#[derive(Debug)]
pub struct ShutdownHealth {
    inner: HealthService,
    shutdown: CancellationToken,
}

#[tonic::async_trait]
impl Health for ShutdownHealth {
    async fn check(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<HealthCheckResponse>, Status> {
        self.inner.check(request).await
    }

    type WatchStream = WatchUntilShutdown<<HealthService as Health>::WatchStream>;

    async fn watch(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let inner = self.inner.watch(request).await?.into_inner();
        Ok(Response::new(WatchUntilShutdown::new(
            inner,
            self.shutdown.clone().cancelled_owned(),
        )))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Open,
    /// Cancelled; the closing status is next.
    Closing,
    Done,
}

/// A Watch stream that, once shutdown begins, sends NOT_SERVING (unless that
/// was the last status it sent), then ends with UNAVAILABLE.
pub struct WatchUntilShutdown<S> {
    inner: S,
    cancelled: Pin<Box<WaitForCancellationFutureOwned>>,
    last: Option<i32>,
    phase: Phase,
}

impl<S> WatchUntilShutdown<S> {
    fn new(inner: S, cancelled: WaitForCancellationFutureOwned) -> Self {
        Self {
            inner,
            cancelled: Box::pin(cancelled),
            last: None,
            phase: Phase::Open,
        }
    }
}

impl<S> Stream for WatchUntilShutdown<S>
where
    S: Stream<Item = Result<HealthCheckResponse, Status>> + Unpin,
{
    type Item = Result<HealthCheckResponse, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        match this.phase {
            Phase::Done => return Poll::Ready(None),
            Phase::Closing => {
                this.phase = Phase::Done;
                return Poll::Ready(Some(Err(Status::unavailable(
                    "the server is shutting down; watch again",
                ))));
            }
            Phase::Open => {}
        }
        // A status already set (NOT_SERVING is set before the cancel) goes
        // out first.
        if let Poll::Ready(item) = Pin::new(&mut this.inner).poll_next(cx) {
            match &item {
                Some(Ok(response)) => this.last = Some(response.status),
                Some(Err(_)) | None => this.phase = Phase::Done,
            }
            return Poll::Ready(item);
        }
        if this.cancelled.as_mut().poll(cx).is_pending() {
            return Poll::Pending;
        }
        let not_serving = WireStatus::NotServing as i32;
        if this.last == Some(not_serving) {
            this.phase = Phase::Done;
            return Poll::Ready(Some(Err(Status::unavailable(
                "the server is shutting down; watch again",
            ))));
        }
        this.phase = Phase::Closing;
        this.last = Some(not_serving);
        Poll::Ready(Some(Ok(HealthCheckResponse {
            status: not_serving,
        })))
    }
}

#[cfg(test)]
mod tests {
    use futures::StreamExt;

    use super::*;

    fn status(s: WireStatus) -> Result<HealthCheckResponse, Status> {
        Ok(HealthCheckResponse { status: s as i32 })
    }

    /// What the stream yields until it ends (or stalls).
    async fn drain<S>(mut stream: WatchUntilShutdown<S>) -> Vec<Result<i32, tonic::Code>>
    where
        S: Stream<Item = Result<HealthCheckResponse, Status>> + Unpin,
    {
        let mut out = Vec::new();
        while let Some(item) =
            tokio::time::timeout(std::time::Duration::from_secs(5), stream.next())
                .await
                .expect("the stream ends once cancelled")
        {
            out.push(item.map(|r| r.status).map_err(|s| s.code()));
        }
        out
    }

    #[tokio::test]
    async fn a_watch_ends_with_not_serving_then_unavailable_when_cancelled() {
        let token = CancellationToken::new();
        let inner =
            futures::stream::iter([status(WireStatus::Serving)]).chain(futures::stream::pending());
        let stream = WatchUntilShutdown::new(Box::pin(inner), token.clone().cancelled_owned());
        token.cancel();
        assert_eq!(
            drain(stream).await,
            [
                Ok(WireStatus::Serving as i32),
                Ok(WireStatus::NotServing as i32),
                Err(tonic::Code::Unavailable)
            ]
        );
    }

    #[tokio::test]
    async fn a_not_serving_already_sent_is_not_sent_twice() {
        let token = CancellationToken::new();
        let inner =
            futures::stream::iter([status(WireStatus::Serving), status(WireStatus::NotServing)])
                .chain(futures::stream::pending());
        let stream = WatchUntilShutdown::new(Box::pin(inner), token.clone().cancelled_owned());
        token.cancel();
        assert_eq!(
            drain(stream).await,
            [
                Ok(WireStatus::Serving as i32),
                Ok(WireStatus::NotServing as i32),
                Err(tonic::Code::Unavailable)
            ]
        );
    }

    #[tokio::test]
    async fn health_starts_not_serving_for_every_name_and_serves_the_real_service_names() {
        assert_eq!(
            SERVICE_NAMES,
            ["", "locus.v1.Context", "locus.v1.Perception"]
        );
        let state = HealthState::new().await;
        let service = ShutdownHealth {
            inner: HealthService::from_health_reporter(state.reporter.clone()),
            shutdown: CancellationToken::new(),
        };
        let check = async |name: &str| {
            service
                .check(Request::new(HealthCheckRequest {
                    service: name.to_owned(),
                }))
                .await
                .map(|r| r.into_inner().status)
                .map_err(|s| s.code())
        };
        for name in SERVICE_NAMES {
            assert_eq!(
                check(name).await,
                Ok(WireStatus::NotServing as i32),
                "{name:?}"
            );
        }
        state.serving().await;
        for name in SERVICE_NAMES {
            assert_eq!(
                check(name).await,
                Ok(WireStatus::Serving as i32),
                "{name:?}"
            );
        }
        state.not_serving().await;
        for name in SERVICE_NAMES {
            assert_eq!(
                check(name).await,
                Ok(WireStatus::NotServing as i32),
                "{name:?}"
            );
        }
        assert_eq!(check("locus.v1.Nope").await, Err(tonic::Code::NotFound));
    }
}
