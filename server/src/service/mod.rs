//! The gRPC layer: `locus.v1.Context`, `locus.v1.Perception`, health and
//! reflection on one tonic server. Only this module knows tonic and the proto
//! types; it validates, converts and calls the [`Engine`].

pub mod access;
pub mod admission;
pub mod context;
pub mod convert;
pub mod deadline;
pub mod drain;
mod error;
pub mod health;
pub mod metrics;
pub mod perception;
pub mod sensor;
pub mod startup;

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::{Stream, StreamExt};

use locus_proto::v1::context_server::ContextServer;
use locus_proto::v1::perception_server::PerceptionServer;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::transport::server::TcpIncoming;
use tonic_reflection::server::Builder;

use crate::config::Config;
use crate::engine::{Engine, EngineConfig, EngineError};
use crate::learner::LearnerConfig;
use access::{Access, AuthLayer, error_chain};
use drain::{EndStreamsOnShutdown, ForceClosable};
use health::HealthState;
use metrics::{Metrics, RpcMetricsLayer};
use startup::UntilOpen;

pub use context::ContextService;
pub use perception::PerceptionService;

/// Why the server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("reflection setup failed: {0}")]
    Reflection(String),
    #[error("gRPC transport failed: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Binds `--metrics-listen`, when set.
async fn bind_metrics(config: &Config) -> Result<Option<TcpListener>, ServeError> {
    let Some(addr) = config.metrics_listen else {
        return Ok(None);
    };
    TcpListener::bind(addr)
        .await
        .map(Some)
        .map_err(|source| ServeError::Bind { addr, source })
}

/// Binds `--http-listen` (the web view), when set.
async fn bind_web(config: &Config) -> Result<Option<TcpListener>, ServeError> {
    let Some(addr) = config.http_listen else {
        return Ok(None);
    };
    TcpListener::bind(addr)
        .await
        .map(Some)
        .map_err(|source| ServeError::Bind { addr, source })
}

/// Opens the store and serves until the first item of `shutdown` (or its
/// end); then drains (see [`drive`]), flushes the store and returns. A second
/// item of `shutdown` during the drain cuts it short. Serves metrics too when
/// `config.metrics_listen` is set, and the web view when `config.http_listen`
/// is.
pub async fn serve(
    config: Config,
    listener: TcpListener,
    shutdown: impl Stream<Item = ()> + Send,
) -> Result<(), ServeError> {
    let metrics_listener = bind_metrics(&config).await?;
    serve_with_listeners(config, listener, metrics_listener, shutdown).await
}

/// [`serve`] on listeners bound by the caller: `metrics_listener` serves
/// `GET /metrics` (and `config.metrics_listen` is then ignored).
///
/// The gRPC port answers from the start: while the store is replayed,
/// health says NOT_SERVING and every Context or Perception call gets
/// UNAVAILABLE ([`startup::STARTING`]); then health says SERVING. A signal
/// during the replay drains the port at once and exits once the replay has
/// ended and the store is closed (the replay cannot be cut short).
pub async fn serve_with_listeners(
    config: Config,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    shutdown: impl Stream<Item = ()> + Send,
) -> Result<(), ServeError> {
    let web_listener = bind_web(&config).await?;
    serve_and_tell(
        config,
        listener,
        metrics_listener,
        web_listener,
        shutdown,
        None,
    )
    .await
}

/// [`serve_with_listeners`], sending on `serving` once health is SERVING.
///
/// Longer than 80 lines on purpose: the steps (transport, reflection,
/// [`open_engine`], [`open_services`], [`log_serving`], [`drive`]) are
/// named functions; what stays is the layered router, whose tonic type
/// (`Router<Stack<…>>`) cannot be named to return it, and the pinned serving
/// future and signal stream the steps share.
async fn serve_and_tell(
    config: Config,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    web_listener: Option<TcpListener>,
    shutdown: impl Stream<Item = ()> + Send,
    serving_sent: Option<oneshot::Sender<()>>,
) -> Result<(), ServeError> {
    config.validate().map_err(ServeError::Config)?;
    // NOT_SERVING until the store is open and replayed.
    let health = HealthState::new().await;
    let access = Access::load(&config.access).map_err(ServeError::Config)?;
    let server = transport(&access)?;
    // Cancelled when the drain begins: every long-lived stream ends on it.
    // The engine takes it as its own shutdown token once open.
    let drain = tokio_util::sync::CancellationToken::new();
    let addr = listener.local_addr().map_err(|source| ServeError::Bind {
        addr: config.listen,
        source,
    })?;
    let metrics_addr = metrics_listener
        .as_ref()
        .map(|l| {
            l.local_addr().map_err(|source| ServeError::Bind {
                addr: config.metrics_listen.unwrap_or(addr),
                source,
            })
        })
        .transpose()?;
    let web_addr = web_listener.as_ref().and_then(|l| l.local_addr().ok());

    let (reflection_v1, reflection_v1alpha) = if config.access.no_reflection {
        (None, None)
    } else {
        (
            Some(reflection(Builder::build_v1, &drain)?),
            Some(reflection(Builder::build_v1alpha, &drain)?),
        )
    };

    let metrics = metrics_listener.as_ref().map(|_| {
        Arc::new(Metrics::new(&[
            locus_proto::FILE_DESCRIPTOR_SET,
            tonic_health::pb::FILE_DESCRIPTOR_SET,
            tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET,
            tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
        ]))
    });

    // Context and Perception need the engine: until it is open they answer
    // UNAVAILABLE.
    let context = UntilOpen::<ContextServer<ContextService>>::default();
    let perception = UntilOpen::<PerceptionServer<PerceptionService>>::default();

    // Metrics outermost, so calls the auth layer refuses are counted (as
    // UNAUTHENTICATED) like any other, and calls past their deadline as
    // DEADLINE_EXCEEDED (the deadline layer answers them inside metrics).
    let router = server
        .trace_fn(|request| {
            tracing::info_span!(
                "rpc",
                path = %request.uri().path(),
                object_type = tracing::field::Empty,
                points_in = tracing::field::Empty,
                points_out = tracing::field::Empty,
            )
        })
        .layer(RpcMetricsLayer::new(metrics.clone()))
        .layer(deadline::DeadlineLayer)
        .layer(AuthLayer::new(access.policy.clone()))
        .add_service(health::health_service(&health, drain.clone()))
        .add_optional_service(reflection_v1)
        .add_optional_service(reflection_v1alpha)
        .add_service(context.clone())
        .add_service(perception.clone());
    // TCP_NODELAY on every accepted connection (the builder's `tcp_nodelay`
    // is ignored for a listener we bound ourselves): without it a response's
    // last frames wait for the client's delayed ACK, ~40 ms on every call.
    let force = tokio_util::sync::CancellationToken::new();
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true)).map({
        let force = force.clone();
        move |conn| conn.map(|c| ForceClosable::new(c, &force))
    });
    let serving = router.serve_with_incoming_shutdown(incoming, drain.clone().cancelled_owned());
    let mut serving = std::pin::pin!(serving);
    let mut signals = std::pin::pin!(shutdown);
    tracing::info!(
        %addr,
        data_dir = %config.data_dir.display(),
        metrics_addr = metrics_addr.map(|a| a.to_string()),
        web_addr = web_addr.map(|a| a.to_string()),
        "locus-server listening; replaying the store (health NOT_SERVING until done)"
    );

    let engine = match open_engine(
        &config,
        serving.as_mut(),
        signals.as_mut(),
        &health,
        &drain,
        &force,
    )
    .await?
    {
        Opening::Open(engine) => engine,
        Opening::Ended(result) => return result,
    };
    let metrics_stop = tokio_util::sync::CancellationToken::new();
    let metrics_task = match (metrics_listener, &metrics) {
        (Some(l), Some(m)) => Some(tokio::spawn(metrics::http::serve(
            l,
            m.clone(),
            engine.clone(),
            metrics_stop.clone(),
        ))),
        _ => None,
    };
    let web_task = web_listener.map(|l| {
        tokio::spawn(crate::web::http::serve(
            l,
            engine.clone(),
            access.policy.clone(),
            metrics_stop.clone(),
        ))
    });

    open_services(&config, &engine, metrics.as_ref(), &context, &perception);
    health.serving().await;
    log_serving(&config, &access, &engine, addr, metrics_addr, web_addr);

    if let Some(tx) = serving_sent {
        let _ = tx.send(());
    }
    let result = drive(
        serving,
        signals,
        &health,
        &drain,
        &force,
        config.drain_timeout,
    )
    .await;
    metrics_stop.cancel();
    for task in [metrics_task, web_task].into_iter().flatten() {
        let _ = task.await;
    }
    close_engine(engine).await?;
    result.map_err(ServeError::from)
}

/// How the replay ended: the engine open, or the server already stopped
/// (a signal, or the transport's end, came during the replay).
enum Opening {
    Open(Arc<Engine>),
    Ended(Result<(), ServeError>),
}

/// Opens the engine off the runtime's threads while the port answers
/// UNAVAILABLE. A signal meanwhile drains the port at once and stops once
/// the replay has ended and the store is closed.
async fn open_engine(
    config: &Config,
    mut serving: Pin<&mut impl Future<Output = Result<(), tonic::transport::Error>>>,
    mut signals: Pin<&mut impl Stream<Item = ()>>,
    health: &HealthState,
    drain: &tokio_util::sync::CancellationToken,
    force: &tokio_util::sync::CancellationToken,
) -> Result<Opening, ServeError> {
    let engine_config = engine_config(config);
    let engine_drain = drain.clone();
    let mut opening = tokio::task::spawn_blocking(move || {
        Engine::open_with_shutdown(&engine_config, engine_drain)
    });
    let opened = tokio::select! {
        opened = &mut opening => opened,
        result = serving.as_mut() => {
            // The transport ended during the replay: nothing to drain.
            result?;
            let engine = opening
                .await
                .map_err(|e| ServeError::Config(format!("store open task failed: {e}")))??;
            return Ok(Opening::Ended(close_engine(Arc::new(engine)).await));
        }
        _ = signals.next() => {
            tracing::info!(
                "signal during the replay: draining now, exiting once the replay has ended"
            );
            let drained = drain_then_stop(
                serving.as_mut(),
                signals.as_mut(),
                health,
                drain,
                force,
                config.drain_timeout,
            )
            .await;
            let engine = opening
                .await
                .map_err(|e| ServeError::Config(format!("store open task failed: {e}")))??;
            close_engine(Arc::new(engine)).await?;
            return Ok(Opening::Ended(drained.map_err(ServeError::from)));
        }
    };
    let engine =
        Arc::new(opened.map_err(|e| ServeError::Config(format!("store open task failed: {e}")))??);
    Ok(Opening::Open(engine))
}

/// The transport, with TLS when `--tls-cert`/`--tls-key` are given.
fn transport(access: &Access) -> Result<tonic::transport::Server, ServeError> {
    let server = tonic::transport::Server::builder();
    let Some(tls) = access.tls.clone() else {
        return Ok(server);
    };
    server.tls_config(tls).map_err(|e| {
        ServeError::Config(format!(
            "TLS setup from --tls-cert/--tls-key{} failed: {}",
            if access.client_ca {
                "/--tls-client-ca"
            } else {
                ""
            },
            error_chain(&e)
        ))
    })
}

/// The reflection builder over our descriptors and health's; the v1 and
/// v1alpha services are each built from one.
/// A reflection service of our protos and health's, built by `build` (one
/// per reflection version), its streams ended when the drain begins.
fn reflection<S>(
    build: impl FnOnce(Builder<'static>) -> Result<S, tonic_reflection::server::Error>,
    drain: &tokio_util::sync::CancellationToken,
) -> Result<EndStreamsOnShutdown<S>, ServeError> {
    let builder = Builder::configure()
        .register_encoded_file_descriptor_set(locus_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET);
    let service = build(builder).map_err(|e| ServeError::Reflection(e.to_string()))?;
    Ok(EndStreamsOnShutdown::new(service, drain.clone()))
}

fn engine_config(config: &Config) -> EngineConfig {
    EngineConfig {
        data_dir: config.data_dir.clone(),
        snapshot_every: config.snapshot_every,
        sled_cache_mb: config.sled_cache_mb,
        learner: LearnerConfig::default(),
        limits: config.store_limits(),
    }
}

/// Context and Perception stop answering UNAVAILABLE: the engine is open.
fn open_services(
    config: &Config,
    engine: &Arc<Engine>,
    metrics: Option<&Arc<Metrics>>,
    context: &UntilOpen<ContextServer<ContextService>>,
    perception: &UntilOpen<PerceptionServer<PerceptionService>>,
) {
    let limit = config.max_message_bytes;
    context.open(
        ContextServer::new(ContextService::new(engine.clone()))
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit),
    );
    perception.open(
        PerceptionServer::new(
            PerceptionService::new(engine.clone(), config.max_points)
                .with_metrics(metrics.cloned())
                .with_admission(
                    config.locate_slots(),
                    config.locate_queue,
                    config.locate_queue_bytes,
                ),
        )
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit),
    );
}

/// The start-up line once serving, and the access warnings.
fn log_serving(
    config: &Config,
    access: &Access,
    engine: &Engine,
    addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    web_addr: Option<SocketAddr>,
) {
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        %addr,
        metrics_addr = metrics_addr.map(|a| a.to_string()),
        web_addr = web_addr.map(|a| a.to_string()),
        data_dir = %config.data_dir.display(),
        events = engine.event_count(),
        snapshot_event = engine.startup().snapshot_event_id.map_or(0, |id| id.0),
        replayed = engine.startup().replayed,
        startup_s = engine.startup().seconds,
        store_bytes = engine.store_size(),
        max_message_bytes = config.max_message_bytes,
        max_points = config.max_points,
        tls = access.tls.is_some(),
        mtls = access.client_ca,
        auth_tokens = access.policy.as_ref().map_or(0, |p| p.tokens.len()),
        auth_reads = access.policy.as_ref().is_some_and(|p| p.auth_reads),
        reflection = !config.access.no_reflection,
        "locus-server serving"
    );
    for warning in access.warnings(addr) {
        tracing::warn!(%addr, "{warning}");
    }
}

/// Flushes and closes the store, off the runtime's threads.
async fn close_engine(engine: Arc<Engine>) -> Result<(), ServeError> {
    tracing::info!("stopped taking requests; flushing the store");
    tokio::task::spawn_blocking(move || engine.close())
        .await
        .map_err(|e| ServeError::Config(format!("close task failed: {e}")))??;
    tracing::info!("store flushed; bye");
    Ok(())
}

/// How long connections cut at the drain deadline get to go: they fail at
/// their next poll, so this is only a bound.
const FORCE_CLOSE_GRACE: Duration = Duration::from_secs(1);

/// Serves until the first signal; then drains (see [`drain_then_stop`]).
async fn drive(
    mut serving: Pin<&mut impl Future<Output = Result<(), tonic::transport::Error>>>,
    mut signals: Pin<&mut impl Stream<Item = ()>>,
    health: &HealthState,
    drain: &tokio_util::sync::CancellationToken,
    force: &tokio_util::sync::CancellationToken,
    timeout: Duration,
) -> Result<(), tonic::transport::Error> {
    tokio::select! {
        result = serving.as_mut() => return result,
        _ = signals.next() => {}
    }
    drain_then_stop(serving, signals, health, drain, force, timeout).await
}

/// A signal has come; drains:
/// 1. health goes NOT_SERVING (watchers are told);
/// 2. the `drain` token is cancelled: the listener closes, every connection
///    gets a GOAWAY, and the long-lived streams end (each Watch sends
///    NOT_SERVING, then UNAVAILABLE);
/// 3. calls in flight finish, for at most `timeout`, or until a second
///    signal; then `force` closes every connection left.
async fn drain_then_stop(
    mut serving: Pin<&mut impl Future<Output = Result<(), tonic::transport::Error>>>,
    mut signals: Pin<&mut impl Stream<Item = ()>>,
    health: &HealthState,
    drain: &tokio_util::sync::CancellationToken,
    force: &tokio_util::sync::CancellationToken,
    timeout: Duration,
) -> Result<(), tonic::transport::Error> {
    tracing::info!(
        drain_timeout_s = timeout.as_secs_f64(),
        "shutting down: health NOT_SERVING, streams ended, draining calls in flight"
    );
    health.not_serving().await;
    drain.cancel();
    let started = Instant::now();
    let second_signal = async {
        if signals.next().await.is_none() {
            std::future::pending::<()>().await;
        }
    };
    let cut = tokio::select! {
        result = serving.as_mut() => {
            tracing::info!(drain_s = started.elapsed().as_secs_f64(), "drained");
            return result;
        }
        () = tokio::time::sleep(timeout) => "drain deadline passed",
        () = second_signal => "second signal",
    };
    tracing::warn!(
        drain_s = started.elapsed().as_secs_f64(),
        "{cut}: closing every connection left"
    );
    force.cancel();
    match tokio::time::timeout(FORCE_CLOSE_GRACE, serving).await {
        Ok(result) => result,
        Err(_) => {
            tracing::warn!("connections still open after being closed; leaving them");
            Ok(())
        }
    }
}

/// A server running in this process on a loopback port, for tests, the
/// harness's embedded mode and benchmarks.
pub struct RunningServer {
    pub addr: SocketAddr,
    /// Where `/metrics` is served, when `config.metrics_listen` was set.
    pub metrics_addr: Option<SocketAddr>,
    /// Where the web view is served, when `config.http_listen` was set.
    pub web_addr: Option<SocketAddr>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl RunningServer {
    /// Binds `config.listen` (use port 0), serves in a task, and returns
    /// once the store is open and health says SERVING.
    pub async fn start(config: Config) -> Result<Self, ServeError> {
        let listener =
            TcpListener::bind(config.listen)
                .await
                .map_err(|source| ServeError::Bind {
                    addr: config.listen,
                    source,
                })?;
        let addr = listener.local_addr().map_err(|source| ServeError::Bind {
            addr: config.listen,
            source,
        })?;
        let metrics_listener = bind_metrics(&config).await?;
        let metrics_addr = metrics_listener.as_ref().and_then(|l| l.local_addr().ok());
        let web_listener = bind_web(&config).await?;
        let web_addr = web_listener.as_ref().and_then(|l| l.local_addr().ok());
        let (stop, stopped) = oneshot::channel::<()>();
        let (serving_sent, serving) = oneshot::channel::<()>();
        let mut task = tokio::spawn(serve_and_tell(
            config,
            listener,
            metrics_listener,
            web_listener,
            futures::stream::once(async {
                let _ = stopped.await;
            }),
            Some(serving_sent),
        ));
        // Calls made before the store is open would get UNAVAILABLE: wait
        // until health says SERVING (or the server fails to start).
        if serving.await.is_err() {
            return Err(match (&mut task).await {
                Ok(Err(e)) => e,
                Ok(Ok(())) => ServeError::Config("the server stopped before serving".into()),
                Err(e) => ServeError::Config(format!("server task failed: {e}")),
            });
        }
        Ok(Self {
            addr,
            metrics_addr,
            web_addr,
            stop: Some(stop),
            task,
        })
    }

    /// `http://addr`, for clients.
    #[must_use]
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Graceful stop: drains requests and flushes the store.
    pub async fn stop(mut self) -> Result<(), ServeError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match (&mut self.task).await {
            Ok(r) => r,
            Err(e) => Err(ServeError::Config(format!("server task failed: {e}"))),
        }
    }
}
