//! The web view over plain HTTP/1.1 (hyper), on `--http-listen`:
//!
//! - `GET /`: the page ([`super::PAGE`]);
//! - `GET /api/state`: [`super::State`] as JSON, which the page polls;
//! - `GET /api/picture`: the newest Locate's [`super::recent::Picture`]
//!   (`null` before the first).
//!
//! With `--auth-reads`, all three need a token, as `Authorization: Bearer T`
//! or `?token=T` (a browser's address bar cannot send a header; the page
//! passes the token on to its requests as the header). Anything else is 404.

use std::convert::Infallible;
use std::sync::Arc;

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::header::{CACHE_CONTROL, CONTENT_TYPE, HeaderValue};
use hyper::{Method, StatusCode};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::engine::Engine;
use crate::service::access::AuthPolicy;

type Response = hyper::Response<Full<Bytes>>;

/// Serves the web view on `listener` until `shutdown` is cancelled; then
/// stops accepting and closes open connections.
pub async fn serve(
    listener: TcpListener,
    engine: Arc<Engine>,
    policy: Option<Arc<AuthPolicy>>,
    shutdown: CancellationToken,
) {
    crate::http1::serve(listener, shutdown, "web view", move |request| {
        respond(request, engine.clone(), policy.clone())
    })
    .await;
}

fn reply(status: StatusCode, content_type: &'static str, body: impl Into<Bytes>) -> Response {
    let mut response = hyper::Response::new(Full::new(body.into()));
    *response.status_mut() = status;
    let h = response.headers_mut();
    h.insert(CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(CACHE_CONTROL, HeaderValue::from_static("no-store"));
    response
}

const TEXT: &str = "text/plain; charset=utf-8";
const JSON: &str = "application/json";

/// The token a request carries: the bearer header, else `?token=`.
fn presented_token<B>(request: &hyper::Request<B>) -> Option<String> {
    let header = request
        .headers()
        .get(hyper::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            let (scheme, token) = v.split_once(' ')?;
            scheme
                .eq_ignore_ascii_case("bearer")
                .then(|| token.trim().to_owned())
        });
    header.or_else(|| {
        request.uri().query()?.split('&').find_map(|kv| {
            let token = kv.strip_prefix("token=")?;
            Some(percent_decode(token))
        })
    })
}

/// `%XX` and `+` decoding of a query value (tokens are usually plain).
fn percent_decode(text: &str) -> String {
    let hex = |b: u8| {
        char::from(b)
            .to_digit(16)
            .and_then(|d| u8::try_from(d).ok())
    };
    let bytes = text.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let decoded = match bytes[i] {
            b'%' if i + 2 < bytes.len() => hex(bytes[i + 1]).zip(hex(bytes[i + 2])),
            _ => None,
        };
        match (decoded, bytes[i]) {
            (Some((hi, lo)), _) => {
                out.push(hi * 16 + lo);
                i += 3;
                continue;
            }
            (None, b'+') => out.push(b' '),
            (None, b) => out.push(b),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// `Err(response)` when the request needs a token it does not carry.
fn check_token<B>(
    request: &hyper::Request<B>,
    policy: Option<&AuthPolicy>,
) -> Result<(), Response> {
    let Some(policy) = policy.filter(|p| p.auth_reads) else {
        return Ok(());
    };
    match presented_token(request) {
        Some(t) if policy.tokens.accepts(&t) => Ok(()),
        Some(_) => Err(reply(StatusCode::UNAUTHORIZED, TEXT, "invalid token\n")),
        None => Err(reply(
            StatusCode::UNAUTHORIZED,
            TEXT,
            "this server needs a token for reads: open /?token=YOUR_TOKEN\n",
        )),
    }
}

async fn respond(
    request: hyper::Request<Incoming>,
    engine: Arc<Engine>,
    policy: Option<Arc<AuthPolicy>>,
) -> Result<Response, Infallible> {
    let path = request.uri().path().to_owned();
    if !matches!(
        path.as_str(),
        "/" | "/index.html" | "/api/state" | "/api/picture"
    ) {
        return Ok(reply(
            StatusCode::NOT_FOUND,
            TEXT,
            "not found: the web view is at /, its data at /api/state and /api/picture\n",
        ));
    }
    if request.method() != Method::GET && request.method() != Method::HEAD {
        return Ok(reply(StatusCode::METHOD_NOT_ALLOWED, TEXT, "only GET\n"));
    }
    if let Err(refused) = check_token(&request, policy.as_deref()) {
        return Ok(refused);
    }
    if path == "/" || path == "/index.html" {
        return Ok(reply(
            StatusCode::OK,
            "text/html; charset=utf-8",
            Bytes::from_static(super::PAGE.as_bytes()),
        ));
    }
    // The state reads the store: keep it off the async workers.
    let body = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, String> {
        if path == "/api/picture" {
            serde_json::to_vec(&engine.recent_locates().picture().as_deref())
                .map_err(|e| e.to_string())
        } else {
            let state = super::state(&engine).map_err(|e| e.to_string())?;
            serde_json::to_vec(&state).map_err(|e| e.to_string())
        }
    })
    .await;
    Ok(match body {
        Ok(Ok(json)) => reply(StatusCode::OK, JSON, json),
        Ok(Err(e)) => reply(StatusCode::SERVICE_UNAVAILABLE, TEXT, format!("{e}\n")),
        Err(e) => reply(
            StatusCode::INTERNAL_SERVER_ERROR,
            TEXT,
            format!("web view task failed: {e}\n"),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::access::Tokens;

    fn get(uri: &str, auth: Option<&str>) -> hyper::Request<()> {
        let mut b = hyper::Request::get(uri);
        if let Some(a) = auth {
            b = b.header(hyper::header::AUTHORIZATION, a);
        }
        b.body(()).unwrap()
    }

    #[test]
    fn tokens_come_from_the_header_or_the_query() {
        assert_eq!(
            presented_token(&get("/?token=abc", None)).as_deref(),
            Some("abc")
        );
        assert_eq!(
            presented_token(&get("/api/state?x=1&token=a%2Bb%3D", None)).as_deref(),
            Some("a+b=")
        );
        assert_eq!(
            presented_token(&get("/?token=q", Some("Bearer hdr"))).as_deref(),
            Some("hdr"),
            "the header wins"
        );
        assert_eq!(presented_token(&get("/", None)), None);
        assert_eq!(percent_decode("%zz%4"), "%zz%4");
    }

    #[test]
    fn reads_need_a_token_only_with_auth_reads() {
        let mut policy = AuthPolicy {
            tokens: Tokens::new(&["s3cret"]),
            auth_reads: false,
        };
        assert!(check_token(&get("/", None), Some(&policy)).is_ok());
        assert!(check_token(&get("/", None), None).is_ok());
        policy.auth_reads = true;
        let refused = |uri, auth| {
            check_token(&get(uri, auth), Some(&policy))
                .unwrap_err()
                .status()
        };
        assert_eq!(refused("/", None), StatusCode::UNAUTHORIZED);
        assert_eq!(refused("/?token=nope", None), StatusCode::UNAUTHORIZED);
        assert!(check_token(&get("/?token=s3cret", None), Some(&policy)).is_ok());
        assert!(check_token(&get("/api/state", Some("Bearer s3cret")), Some(&policy)).is_ok());
    }
}
