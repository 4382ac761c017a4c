//! `GET /metrics` over plain HTTP/1.1 (hyper), for Prometheus to scrape.
//! Every scrape first refreshes the store gauges from the engine.

use std::convert::Infallible;
use std::sync::Arc;

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use super::Metrics;
use crate::engine::Engine;

/// The content type of the OpenMetrics text that prometheus-client writes.
const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Serves `/metrics` on `listener` until `shutdown` is cancelled; then stops
/// accepting and closes open connections.
pub async fn serve(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    engine: Arc<Engine>,
    shutdown: CancellationToken,
) {
    crate::http1::serve(listener, shutdown, "metrics", move |request| {
        respond(request, metrics.clone(), engine.clone())
    })
    .await;
}

async fn respond(
    request: hyper::Request<Incoming>,
    metrics: Arc<Metrics>,
    engine: Arc<Engine>,
) -> Result<hyper::Response<Full<Bytes>>, Infallible> {
    let plain = |status: hyper::StatusCode, text: &'static str| {
        let mut response = hyper::Response::new(Full::new(Bytes::from_static(text.as_bytes())));
        *response.status_mut() = status;
        response.headers_mut().insert(
            hyper::header::CONTENT_TYPE,
            hyper::header::HeaderValue::from_static("text/plain; charset=utf-8"),
        );
        response
    };
    if request.uri().path() != "/metrics" {
        return Ok(plain(
            hyper::StatusCode::NOT_FOUND,
            "not found: metrics are at /metrics\n",
        ));
    }
    if request.method() != hyper::Method::GET && request.method() != hyper::Method::HEAD {
        return Ok(plain(
            hyper::StatusCode::METHOD_NOT_ALLOWED,
            "only GET /metrics\n",
        ));
    }
    // The store size walks sled's files: keep it off the async workers.
    let text = tokio::task::spawn_blocking(move || {
        metrics.refresh(&engine);
        metrics.encode()
    })
    .await;
    Ok(match text {
        Ok(Ok(text)) => {
            let mut response = hyper::Response::new(Full::new(Bytes::from(text)));
            response.headers_mut().insert(
                hyper::header::CONTENT_TYPE,
                hyper::header::HeaderValue::from_static(CONTENT_TYPE),
            );
            response
        }
        Ok(Err(_)) | Err(_) => plain(
            hyper::StatusCode::INTERNAL_SERVER_ERROR,
            "cannot encode the metrics\n",
        ),
    })
}
