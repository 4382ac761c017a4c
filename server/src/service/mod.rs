//! The gRPC layer: `locus.v1.Context`, `locus.v1.Perception`, health and
//! reflection on one tonic server. Only this module knows tonic and the proto
//! types; it validates, converts and calls the [`Engine`].

pub mod admission;
pub mod context;
pub mod convert;
mod error;
pub mod perception;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use locus_proto::v1::context_server::ContextServer;
use locus_proto::v1::perception_server::PerceptionServer;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::transport::server::TcpIncoming;

use crate::access::{Access, AuthLayer, error_chain};
use crate::config::Config;
use crate::engine::{Engine, EngineConfig, EngineError};
use crate::learner::LearnerConfig;
use crate::metrics::{Metrics, RpcMetricsLayer};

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

/// Opens the store and serves until `shutdown` resolves; then stops taking
/// requests, drains those in flight, flushes the store and returns. Serves
/// metrics too when `config.metrics_listen` is set.
pub async fn serve(
    config: Config,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServeError> {
    let metrics_listener = bind_metrics(&config).await?;
    serve_with_listeners(config, listener, metrics_listener, shutdown).await
}

/// [`serve`] on listeners bound by the caller: `metrics_listener` serves
/// `GET /metrics` (and `config.metrics_listen` is then ignored).
pub async fn serve_with_listeners(
    config: Config,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServeError> {
    config.validate().map_err(ServeError::Config)?;
    let access = Access::load(&config.access).map_err(ServeError::Config)?;
    let mut server = tonic::transport::Server::builder();
    if let Some(tls) = access.tls.clone() {
        server = server.tls_config(tls).map_err(|e| {
            ServeError::Config(format!(
                "TLS setup from --tls-cert/--tls-key{} failed: {}",
                if access.client_ca {
                    "/--tls-client-ca"
                } else {
                    ""
                },
                error_chain(&e)
            ))
        })?;
    }
    let engine_config = EngineConfig {
        data_dir: config.data_dir.clone(),
        snapshot_every: config.snapshot_every,
        learner: LearnerConfig::default(),
        limits: config.store_limits(),
    };
    let engine = tokio::task::spawn_blocking(move || Engine::open(&engine_config))
        .await
        .map_err(|e| ServeError::Config(format!("store open task failed: {e}")))??;
    let engine = Arc::new(engine);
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
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        %addr,
        metrics_addr = metrics_addr.map(|a| a.to_string()),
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

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<ContextServer<ContextService>>()
        .await;
    health_reporter
        .set_serving::<PerceptionServer<PerceptionService>>()
        .await;

    let (reflection_v1, reflection_v1alpha) = if config.access.no_reflection {
        (None, None)
    } else {
        let v1 = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(locus_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| ServeError::Reflection(e.to_string()))?;
        let v1alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(locus_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1alpha()
            .map_err(|e| ServeError::Reflection(e.to_string()))?;
        (Some(v1), Some(v1alpha))
    };

    let metrics = metrics_listener.as_ref().map(|_| {
        Arc::new(Metrics::new(&[
            locus_proto::FILE_DESCRIPTOR_SET,
            tonic_health::pb::FILE_DESCRIPTOR_SET,
            tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET,
            tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
        ]))
    });
    let metrics_stop = tokio_util::sync::CancellationToken::new();
    let metrics_task = match (metrics_listener, &metrics) {
        (Some(l), Some(m)) => Some(tokio::spawn(crate::metrics::http::serve(
            l,
            m.clone(),
            engine.clone(),
            metrics_stop.clone(),
        ))),
        _ => None,
    };

    let limit = config.max_message_bytes;
    let context = ContextServer::new(ContextService::new(engine.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let perception = PerceptionServer::new(
        PerceptionService::new(engine.clone(), config.max_points)
            .with_metrics(metrics.clone())
            .with_admission(config.locate_slots(), config.locate_queue),
    )
    .max_decoding_message_size(limit)
    .max_encoding_message_size(limit);

    let token = engine.shutdown_token();
    let shutdown = async move {
        shutdown.await;
        token.cancel();
    };
    // Metrics outermost, so calls the auth layer refuses are counted (as
    // UNAUTHENTICATED) like any other.
    let result = server
        .trace_fn(|request| {
            tracing::info_span!(
                "rpc",
                path = %request.uri().path(),
                object_type = tracing::field::Empty,
                points_in = tracing::field::Empty,
                points_out = tracing::field::Empty,
            )
        })
        .layer(RpcMetricsLayer::new(metrics))
        .layer(AuthLayer::new(access.policy.clone()))
        .add_service(health_service)
        .add_optional_service(reflection_v1)
        .add_optional_service(reflection_v1alpha)
        .add_service(context)
        .add_service(perception)
        // TCP_NODELAY on every accepted connection (the builder's
        // `tcp_nodelay` is ignored for a listener we bound ourselves):
        // without it a response's last frames wait for the client's delayed
        // ACK, ~40 ms on every call.
        .serve_with_incoming_shutdown(
            TcpIncoming::from(listener).with_nodelay(Some(true)),
            shutdown,
        )
        .await;
    tracing::info!("stopped taking requests; flushing the store");
    metrics_stop.cancel();
    if let Some(task) = metrics_task {
        let _ = task.await;
    }
    let closing = engine.clone();
    tokio::task::spawn_blocking(move || closing.close())
        .await
        .map_err(|e| ServeError::Config(format!("close task failed: {e}")))??;
    tracing::info!("store flushed; bye");
    result.map_err(ServeError::from)
}

/// A server running in this process on a loopback port, for tests, the
/// harness's embedded mode and benchmarks.
pub struct RunningServer {
    pub addr: SocketAddr,
    /// Where `/metrics` is served, when `config.metrics_listen` was set.
    pub metrics_addr: Option<SocketAddr>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl RunningServer {
    /// Binds `config.listen` (use port 0) and serves in a task.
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
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(serve_with_listeners(
            config,
            listener,
            metrics_listener,
            async {
                let _ = stopped.await;
            },
        ));
        Ok(Self {
            addr,
            metrics_addr,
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
