//! A plain HTTP/1.1 listener: the loop the metrics endpoint and the web view
//! share. Each connection is served by `handle` until `shutdown` is
//! cancelled; then the listener stops accepting and open connections close.

use std::convert::Infallible;
use std::future::Future;

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper_util::rt::TokioIo;
use tokio::net::TcpListener;
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;

/// Serves `handle` on `listener` until `shutdown`; `what` names the
/// listener in the logs.
pub async fn serve<H, F>(
    listener: TcpListener,
    shutdown: CancellationToken,
    what: &'static str,
    handle: H,
) where
    H: Fn(hyper::Request<Incoming>) -> F + Clone + Send + 'static,
    F: Future<Output = Result<hyper::Response<Full<Bytes>>, Infallible>> + Send + 'static,
{
    let mut connections = JoinSet::new();
    loop {
        let accepted = tokio::select! {
            () = shutdown.cancelled() => break,
            accepted = listener.accept() => accepted,
            // Reap finished connections so the set stays small.
            Some(_) = connections.join_next(), if !connections.is_empty() => continue,
        };
        let stream = match accepted {
            Ok((stream, _)) => stream,
            Err(e) => {
                tracing::warn!(error = %e, "{what}: accept failed");
                continue;
            }
        };
        let handle = handle.clone();
        connections.spawn(async move {
            if let Err(e) = hyper::server::conn::http1::Builder::new()
                .serve_connection(TokioIo::new(stream), hyper::service::service_fn(handle))
                .await
            {
                tracing::debug!(error = %e, "{what}: connection ended with an error");
            }
        });
    }
    connections.shutdown().await;
}
