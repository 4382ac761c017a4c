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

/// Binds `addr`.
async fn bind(addr: SocketAddr) -> Result<TcpListener, ServeError> {
    TcpListener::bind(addr)
        .await
        .map_err(|source| ServeError::Bind { addr, source })
}

/// Binds `addr`, when set (`--metrics-listen`, `--http-listen`).
async fn bind_optional(addr: Option<SocketAddr>) -> Result<Option<TcpListener>, ServeError> {
    match addr {
        Some(addr) => bind(addr).await.map(Some),
        None => Ok(None),
    }
}

/// The server's listeners: the gRPC port, and `/metrics` and the web view
/// when set.
struct Listeners {
    grpc: TcpListener,
    metrics: Option<TcpListener>,
    web: Option<TcpListener>,
}

/// Where the server listens.
#[derive(Clone, Copy, Debug)]
struct Addrs {
    grpc: SocketAddr,
    metrics: Option<SocketAddr>,
    web: Option<SocketAddr>,
}

impl Listeners {
    /// The bound addresses (port 0 resolved).
    fn addrs(&self, config: &Config) -> Result<Addrs, ServeError> {
        let grpc = self.grpc.local_addr().map_err(|source| ServeError::Bind {
            addr: config.listen,
            source,
        })?;
        let metrics = self
            .metrics
            .as_ref()
            .map(|l| {
                l.local_addr().map_err(|source| ServeError::Bind {
                    addr: config.metrics_listen.unwrap_or(grpc),
                    source,
                })
            })
            .transpose()?;
        let web = self.web.as_ref().and_then(|l| l.local_addr().ok());
        Ok(Addrs { grpc, metrics, web })
    }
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
    let metrics_listener = bind_optional(config.metrics_listen).await?;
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
    let listeners = Listeners {
        grpc: listener,
        metrics: metrics_listener,
        web: bind_optional(config.http_listen).await?,
    };
    serve_and_tell(config, listeners, shutdown, None).await
}

/// [`serve_with_listeners`], sending on `serving_sent` once health is SERVING.
async fn serve_and_tell(
    config: Config,
    listeners: Listeners,
    shutdown: impl Stream<Item = ()> + Send,
    serving_sent: Option<oneshot::Sender<()>>,
) -> Result<(), ServeError> {
    config.validate().map_err(ServeError::Config)?;
    let port = GrpcPort::new(&config, listeners.metrics.is_some()).await?;
    let addrs = listeners.addrs(&config)?;
    let Listeners {
        grpc: listener,
        metrics: metrics_listener,
        web: web_listener,
    } = listeners;
    let mut serving = std::pin::pin!(port.serve(&config, listener)?);
    let mut signals = std::pin::pin!(shutdown);
    tracing::info!(
        addr = %addrs.grpc,
        data_dir = %config.data_dir.display(),
        metrics_addr = addrs.metrics.map(|a| a.to_string()),
        web_addr = addrs.web.map(|a| a.to_string()),
        "locus-server listening; replaying the store (health NOT_SERVING until done)"
    );

    let engine = match open_engine(&config, serving.as_mut(), signals.as_mut(), &port).await? {
        Opening::Open(engine) => engine,
        Opening::Ended(result) => return result,
    };
    let http = HttpServers::spawn(
        metrics_listener.zip(port.metrics.clone()),
        web_listener,
        &engine,
        port.access.policy.clone(),
    );
    port.open(&config, &engine);
    port.health.serving().await;
    log_serving(&config, &port.access, &engine, addrs);

    if let Some(tx) = serving_sent {
        let _ = tx.send(());
    }
    let result = drive(serving, signals, &port, config.drain_timeout).await;
    http.stop().await;
    close_engine(engine).await?;
    result.map_err(ServeError::from)
}

/// The gRPC port before the engine is open: health, access, metrics, the
/// Context and Perception services (UNAVAILABLE until [`GrpcPort::open`]),
/// and the tokens that end it.
struct GrpcPort {
    /// NOT_SERVING until the store is open and replayed.
    health: HealthState,
    access: Access,
    metrics: Option<Arc<Metrics>>,
    context: UntilOpen<ContextServer<ContextService>>,
    perception: UntilOpen<PerceptionServer<PerceptionService>>,
    /// Cancelled when the drain begins: every long-lived stream ends on it.
    /// The engine takes it as its own shutdown token once open.
    drain: tokio_util::sync::CancellationToken,
    /// Cancelled when the drain is cut short: closes every connection left.
    force: tokio_util::sync::CancellationToken,
}

impl GrpcPort {
    /// Health NOT_SERVING, the access files read, and metrics when
    /// `with_metrics` (`/metrics` is served).
    async fn new(config: &Config, with_metrics: bool) -> Result<Self, ServeError> {
        let health = HealthState::new().await;
        let access = Access::load(&config.access).map_err(ServeError::Config)?;
        let metrics = with_metrics.then(|| {
            Arc::new(Metrics::new(&[
                locus_proto::FILE_DESCRIPTOR_SET,
                tonic_health::pb::FILE_DESCRIPTOR_SET,
                tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET,
                tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
            ]))
        });
        Ok(Self {
            health,
            access,
            metrics,
            context: UntilOpen::default(),
            perception: UntilOpen::default(),
            drain: tokio_util::sync::CancellationToken::new(),
            force: tokio_util::sync::CancellationToken::new(),
        })
    }

    /// Serves health, reflection (unless `--no-reflection`), Context and
    /// Perception on `listener` until the drain begins.
    fn serve(
        &self,
        config: &Config,
        listener: TcpListener,
    ) -> Result<impl Future<Output = Result<(), tonic::transport::Error>> + use<>, ServeError> {
        let server = transport(&self.access)?;
        let (reflection_v1, reflection_v1alpha) = if config.access.no_reflection {
            (None, None)
        } else {
            (
                Some(reflection(Builder::build_v1, &self.drain)?),
                Some(reflection(Builder::build_v1alpha, &self.drain)?),
            )
        };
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
            .layer(RpcMetricsLayer::new(self.metrics.clone()))
            .layer(deadline::DeadlineLayer)
            .layer(AuthLayer::new(self.access.policy.clone()))
            .add_service(health::health_service(&self.health, self.drain.clone()))
            .add_optional_service(reflection_v1)
            .add_optional_service(reflection_v1alpha)
            .add_service(self.context.clone())
            .add_service(self.perception.clone());
        // TCP_NODELAY on every accepted connection (the builder's `tcp_nodelay`
        // is ignored for a listener we bound ourselves): without it a response's
        // last frames wait for the client's delayed ACK, ~40 ms on every call.
        let force = self.force.clone();
        let incoming = TcpIncoming::from(listener)
            .with_nodelay(Some(true))
            .map(move |conn| conn.map(|c| ForceClosable::new(c, &force)));
        Ok(router.serve_with_incoming_shutdown(incoming, self.drain.clone().cancelled_owned()))
    }

    /// Context and Perception stop answering UNAVAILABLE: the engine is open.
    fn open(&self, config: &Config, engine: &Arc<Engine>) {
        let limit = config.max_message_bytes;
        self.context.open(
            ContextServer::new(ContextService::new(engine.clone()))
                .max_decoding_message_size(limit)
                .max_encoding_message_size(limit),
        );
        let service = PerceptionService::new(engine.clone(), config.max_points)
            .with_metrics(self.metrics.clone())
            .with_admission(
                config.locate_slots(),
                config.locate_queue,
                config.locate_queue_bytes,
            );
        if let Some(metrics) = &self.metrics {
            metrics.watch_admission(service.admission());
        }
        self.perception.open(
            PerceptionServer::new(service)
                .max_decoding_message_size(limit)
                .max_encoding_message_size(limit),
        );
    }
}

/// The plain-HTTP servers beside the gRPC port, `/metrics` and the web
/// view, once the engine is open; they stop together.
struct HttpServers {
    stop: tokio_util::sync::CancellationToken,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl HttpServers {
    fn spawn(
        metrics: Option<(TcpListener, Arc<Metrics>)>,
        web_listener: Option<TcpListener>,
        engine: &Arc<Engine>,
        policy: Option<Arc<access::AuthPolicy>>,
    ) -> Self {
        let stop = tokio_util::sync::CancellationToken::new();
        let metrics_task = metrics
            .map(|(l, m)| tokio::spawn(metrics::http::serve(l, m, engine.clone(), stop.clone())));
        let web_task = web_listener.map(|l| {
            tokio::spawn(crate::web::http::serve(
                l,
                engine.clone(),
                policy,
                stop.clone(),
            ))
        });
        let tasks = [metrics_task, web_task].into_iter().flatten().collect();
        Self { stop, tasks }
    }

    /// Stops both and waits for them.
    async fn stop(self) {
        self.stop.cancel();
        for task in self.tasks {
            let _ = task.await;
        }
    }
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
    port: &GrpcPort,
) -> Result<Opening, ServeError> {
    let engine_config = engine_config(config);
    let engine_drain = port.drain.clone();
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
            let drained =
                drain_then_stop(serving.as_mut(), signals.as_mut(), port, config.drain_timeout)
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

/// HTTP/2 flow-control windows and the largest frame the server accepts: a
/// Locate's 640 × 480 cloud is 4.9 MB, which hyper's defaults (1 MiB
/// windows, 16 KiB frames) cut into some 300 frames and several window
/// updates, each a wake-up of both ends. The windows bound what a client
/// may send ahead of the server reading it, which `--max-message-bytes`
/// bounds per call anyway.
const STREAM_WINDOW_BYTES: u32 = 8 << 20;
const CONNECTION_WINDOW_BYTES: u32 = 16 << 20;
const MAX_FRAME_BYTES: u32 = 1 << 20;

/// The transport, with TLS when `--tls-cert`/`--tls-key` are given.
fn transport(access: &Access) -> Result<tonic::transport::Server, ServeError> {
    let server = tonic::transport::Server::builder()
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES);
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

/// The start-up line once serving, and the access warnings.
fn log_serving(config: &Config, access: &Access, engine: &Engine, addrs: Addrs) {
    let addr = addrs.grpc;
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        %addr,
        metrics_addr = addrs.metrics.map(|a| a.to_string()),
        web_addr = addrs.web.map(|a| a.to_string()),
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
    port: &GrpcPort,
    timeout: Duration,
) -> Result<(), tonic::transport::Error> {
    tokio::select! {
        result = serving.as_mut() => return result,
        _ = signals.next() => {}
    }
    drain_then_stop(serving, signals, port, timeout).await
}

/// A signal has come; drains:
/// 1. health goes NOT_SERVING (watchers are told);
/// 2. `port.drain` is cancelled: the listener closes, every connection
///    gets a GOAWAY, and the long-lived streams end (each Watch sends
///    NOT_SERVING, then UNAVAILABLE);
/// 3. calls in flight finish, for at most `timeout`, or until a second
///    signal; then `port.force` closes every connection left.
async fn drain_then_stop(
    mut serving: Pin<&mut impl Future<Output = Result<(), tonic::transport::Error>>>,
    mut signals: Pin<&mut impl Stream<Item = ()>>,
    port: &GrpcPort,
    timeout: Duration,
) -> Result<(), tonic::transport::Error> {
    tracing::info!(
        drain_timeout_s = timeout.as_secs_f64(),
        "shutting down: health NOT_SERVING, streams ended, draining calls in flight"
    );
    port.health.not_serving().await;
    port.drain.cancel();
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
    port.force.cancel();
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
        let listeners = Listeners {
            grpc: bind(config.listen).await?,
            metrics: bind_optional(config.metrics_listen).await?,
            web: bind_optional(config.http_listen).await?,
        };
        let addrs = listeners.addrs(&config)?;
        let (stop, stopped) = oneshot::channel::<()>();
        let (serving_sent, serving) = oneshot::channel::<()>();
        let mut task = tokio::spawn(serve_and_tell(
            config,
            listeners,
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
            addr: addrs.grpc,
            metrics_addr: addrs.metrics,
            web_addr: addrs.web,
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
