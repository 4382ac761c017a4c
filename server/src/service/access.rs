//! Who may talk to the server: TLS (optionally mutual) and bearer tokens.
//!
//! - **TLS** is tonic's rustls ([`ServerTlsConfig`]); the files are read once
//!   at start and a bad one is a configuration error.
//! - **Tokens** are checked by [`AuthLayer`], a tower layer on the whole
//!   router keyed on the request path, so one place covers every service.
//!   Writes need a token whenever tokens are configured; with
//!   `--auth-reads` everything but health does. A presented token is hashed
//!   (SHA-256) and compared with every configured token's digest in constant
//!   time, so neither the content nor the length of a token leaks through
//!   timing.

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::task::{Context, Poll};

use futures::future::{Either, Ready, ready};
use subtle::ConstantTimeEq;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};
use tower::{Layer, Service};

use crate::config::AccessConfig;

/// The RPCs that change the store: they need a token whenever tokens are
/// configured.
pub const WRITE_METHODS: &[&str] = &[
    "/locus.v1.Context/RecordEvent",
    "/locus.v1.Context/RecordEvents",
    "/locus.v1.Context/DeclareConstraint",
    "/locus.v1.Context/ForgetObject",
    "/locus.v1.Context/ConfigureObject",
    "/locus.v1.Perception/RegisterModel",
    "/locus.v1.Perception/ReportOutcome",
];

/// Always open, so orchestrators can probe without a token.
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// How long a client may take over its TLS handshake.
pub const TLS_HANDSHAKE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

pub const MISSING_TOKEN: &str = "missing bearer token (authorization: Bearer …)";
pub const INVALID_TOKEN: &str = "invalid token";

/// The tokens of a token file: one a line, trimmed; blank lines and lines
/// starting with `#` are skipped.
#[must_use]
pub fn parse_token_file(text: &str) -> Vec<String> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(str::to_owned)
        .collect()
}

fn digest(token: &[u8]) -> [u8; 32] {
    let d = ring::digest::digest(&ring::digest::SHA256, token);
    let mut out = [0u8; 32];
    out.copy_from_slice(d.as_ref());
    out
}

/// The configured tokens, kept as SHA-256 digests.
#[derive(Clone)]
pub struct Tokens {
    digests: Vec<[u8; 32]>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tokens({} configured)", self.digests.len())
    }
}

impl Tokens {
    #[must_use]
    pub fn new<S: AsRef<str>>(tokens: &[S]) -> Self {
        Self {
            digests: tokens
                .iter()
                .map(|t| digest(t.as_ref().as_bytes()))
                .collect(),
        }
    }

    #[must_use]
    pub fn len(&self) -> usize {
        self.digests.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.digests.is_empty()
    }

    /// Whether `presented` is one of the tokens. Looks at every configured
    /// digest whatever matches, and compares equal-length digests in
    /// constant time.
    #[must_use]
    pub fn accepts(&self, presented: &str) -> bool {
        let presented = digest(presented.as_bytes());
        let mut found = subtle::Choice::from(0u8);
        for d in &self.digests {
            found |= d.ct_eq(&presented);
        }
        found.into()
    }
}

/// The token policy the layer enforces.
#[derive(Clone, Debug)]
pub struct AuthPolicy {
    pub tokens: Tokens,
    /// Every RPC but health needs a token, not only writes.
    pub auth_reads: bool,
}

impl AuthPolicy {
    /// Whether a request to `path` must carry a token.
    #[must_use]
    pub fn needs_token(&self, path: &str) -> bool {
        if path.starts_with(HEALTH_PREFIX) {
            return false;
        }
        self.auth_reads || WRITE_METHODS.contains(&path)
    }

    /// `Ok` when the request may pass, else the status to answer with.
    fn check(&self, path: &str, headers: &http::HeaderMap) -> Result<(), tonic::Status> {
        if !self.needs_token(path) {
            return Ok(());
        }
        let token = headers
            .get(http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| {
                let (scheme, token) = v.split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
            });
        match token {
            None => Err(tonic::Status::unauthenticated(MISSING_TOKEN)),
            Some(t) if self.tokens.accepts(t) => Ok(()),
            Some(_) => Err(tonic::Status::unauthenticated(INVALID_TOKEN)),
        }
    }
}

/// What the server reads at start from the [`AccessConfig`] files.
#[derive(Debug, Default)]
pub struct Access {
    pub tls: Option<ServerTlsConfig>,
    /// Mutual TLS is on.
    pub client_ca: bool,
    pub policy: Option<Arc<AuthPolicy>>,
}

fn read(what: &str, path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("cannot read {what} {}: {e}", path.display()))
}

/// Reads and checks a PEM file: it must hold at least one PEM block.
fn read_pem(what: &str, path: &Path) -> Result<Vec<u8>, String> {
    let pem = read(what, path)?;
    if !pem.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(format!("{what} {} is not PEM", path.display()));
    }
    Ok(pem)
}

impl Access {
    /// Reads the certificate, key, CA and token files the flags name.
    pub fn load(config: &AccessConfig) -> Result<Self, String> {
        config.validate()?;
        let mut tokens: Vec<String> = Vec::new();
        if let Some(path) = &config.auth_tokens_file {
            let text = read("--auth-tokens-file", path)?;
            let text = String::from_utf8(text)
                .map_err(|_| format!("--auth-tokens-file {} is not UTF-8 text", path.display()))?;
            let from_file = parse_token_file(&text);
            if from_file.is_empty() {
                return Err(format!(
                    "--auth-tokens-file {} holds no tokens",
                    path.display()
                ));
            }
            tokens.extend(from_file);
        }
        let listed: Vec<String> = config
            .auth_tokens
            .iter()
            .map(|t| t.trim())
            .filter(|t| !t.is_empty())
            .map(str::to_owned)
            .collect();
        // Fail closed: a token setting that yields no token would otherwise
        // start a server with open writes.
        if !config.auth_tokens.is_empty() && listed.is_empty() {
            return Err(
                "--auth-tokens (LOCUS_AUTH_TOKENS) is set but holds no token (only commas and \
                 blanks); refusing to start with open writes. Give at least one token, or unset \
                 it to run without tokens"
                    .into(),
            );
        }
        tokens.extend(listed);
        if tokens.iter().any(|t| {
            t.chars()
                .any(|c| c.is_whitespace() || c.is_control() || !c.is_ascii())
        }) {
            return Err("a bearer token holds whitespace, control or non-ASCII characters".into());
        }
        if config.auth_reads && tokens.is_empty() {
            return Err(
                "--auth-reads needs tokens (--auth-tokens-file or LOCUS_AUTH_TOKENS)".into(),
            );
        }
        let policy = (!tokens.is_empty()).then(|| {
            Arc::new(AuthPolicy {
                tokens: Tokens::new(&tokens),
                auth_reads: config.auth_reads,
            })
        });

        let tls = match (&config.tls_cert, &config.tls_key) {
            (Some(cert), Some(key)) => {
                let identity =
                    Identity::from_pem(read_pem("--tls-cert", cert)?, read_pem("--tls-key", key)?);
                // A client that stalls its handshake holds a task, not the
                // listener; the timeout frees it.
                let mut tls = ServerTlsConfig::new()
                    .identity(identity)
                    .timeout(TLS_HANDSHAKE_TIMEOUT);
                if let Some(ca) = &config.tls_client_ca {
                    tls =
                        tls.client_ca_root(Certificate::from_pem(read_pem("--tls-client-ca", ca)?));
                }
                Some(tls)
            }
            _ => None,
        };
        Ok(Self {
            tls,
            client_ca: config.tls_client_ca.is_some(),
            policy,
        })
    }

    /// The startup warnings for serving on `addr` with this access.
    #[must_use]
    pub fn warnings(&self, addr: SocketAddr) -> Vec<String> {
        if addr.ip().is_loopback() {
            return Vec::new();
        }
        let mut out = Vec::new();
        if self.policy.is_none() {
            out.push(format!(
                "listening on {addr} with no auth: anyone on this network can write to the \
                 store; set --auth-tokens-file"
            ));
        } else if self.tls.is_none() {
            out.push(format!(
                "listening on {addr} with auth tokens but no TLS: tokens travel in clear; \
                 set --tls-cert and --tls-key"
            ));
        }
        out
    }
}

/// The error and its sources, `: `-joined (tonic's transport errors say
/// little at the top).
#[must_use]
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

/// Refuses calls without a valid bearer token; pass-through when no tokens
/// are configured.
#[derive(Clone, Debug, Default)]
pub struct AuthLayer {
    policy: Option<Arc<AuthPolicy>>,
}

impl AuthLayer {
    #[must_use]
    pub fn new(policy: Option<Arc<AuthPolicy>>) -> Self {
        Self { policy }
    }
}

impl<S> Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService {
            inner,
            policy: self.policy.clone(),
        }
    }
}

#[derive(Clone, Debug)]
pub struct AuthService<S> {
    inner: S,
    policy: Option<Arc<AuthPolicy>>,
}

impl<S, ReqBody, ResBody> Service<http::Request<ReqBody>> for AuthService<S>
where
    S: Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Future: Future<Output = Result<http::Response<ResBody>, S::Error>>,
    ResBody: Default,
{
    type Response = http::Response<ResBody>;
    type Error = S::Error;
    type Future = Either<Ready<Result<http::Response<ResBody>, S::Error>>, S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        if let Some(policy) = &self.policy
            && let Err(status) = policy.check(request.uri().path(), request.headers())
        {
            tracing::debug!(path = %request.uri().path(), reason = status.message(), "refused");
            return Either::Left(ready(Ok(status.into_http())));
        }
        Either::Right(self.inner.call(request))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_file_skips_comments_and_blank_lines() {
        let text =
            "# cell 3 tokens\n\n  alpha  \n#beta\nbeta-2\n\t\n   # indented comment\ngamma\n";
        assert_eq!(parse_token_file(text), ["alpha", "beta-2", "gamma"]);
        assert!(parse_token_file("# only a comment\n\n").is_empty());
        assert_eq!(parse_token_file("crlf\r\nline\r\n"), ["crlf", "line"]);
    }

    #[test]
    fn tokens_compare_by_digest() {
        let tokens = Tokens::new(&["s3cret-token", "other"]);
        assert!(tokens.accepts("s3cret-token"));
        assert!(tokens.accepts("other"));
        assert!(!tokens.accepts("s3cret-tokem"), "same length, one byte off");
        assert!(!tokens.accepts("s3cret"), "a prefix");
        assert!(!tokens.accepts("s3cret-token-and-more"), "longer");
        assert!(!tokens.accepts(""));
        assert!(!Tokens::new::<&str>(&[]).accepts(""));
    }

    fn headers(auth: Option<&str>) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        if let Some(a) = auth {
            h.insert(
                http::header::AUTHORIZATION,
                http::HeaderValue::from_str(a).expect("ascii"),
            );
        }
        h
    }

    #[test]
    fn policy_by_path() {
        let writes_only = AuthPolicy {
            tokens: Tokens::new(&["t"]),
            auth_reads: false,
        };
        let record = "/locus.v1.Context/RecordEvent";
        let list = "/locus.v1.Context/ListEvents";
        let health = "/grpc.health.v1.Health/Check";
        let reflection = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo";
        assert!(writes_only.needs_token(record));
        assert!(!writes_only.needs_token(list));
        assert!(!writes_only.needs_token(reflection));
        assert!(!writes_only.needs_token(health));
        let all = AuthPolicy {
            auth_reads: true,
            ..writes_only.clone()
        };
        assert!(all.needs_token(list) && all.needs_token(reflection));
        assert!(!all.needs_token(health));

        let code = |p: &AuthPolicy, auth| {
            p.check(record, &headers(auth))
                .map_err(|s| s.message().to_owned())
        };
        assert_eq!(code(&writes_only, None), Err(MISSING_TOKEN.into()));
        assert_eq!(
            code(&writes_only, Some("Basic dDp0")),
            Err(MISSING_TOKEN.into())
        );
        assert_eq!(
            code(&writes_only, Some("Bearer x")),
            Err(INVALID_TOKEN.into())
        );
        assert_eq!(code(&writes_only, Some("Bearer t")), Ok(()));
        assert_eq!(code(&writes_only, Some("bearer t")), Ok(()));
        assert_eq!(
            writes_only.check(list, &headers(None)).map_err(|_| ()),
            Ok(())
        );
    }

    #[test]
    fn load_checks_files_and_flags() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("tokens");
        std::fs::write(&file, "# none\n").expect("write");
        let mut config = AccessConfig {
            auth_tokens_file: Some(file.clone()),
            ..AccessConfig::default()
        };
        assert!(
            Access::load(&config)
                .expect_err("empty")
                .contains("no tokens")
        );
        std::fs::write(&file, "a\nb\n").expect("write");
        let access = Access::load(&config).expect("loads");
        assert_eq!(access.policy.as_ref().map(|p| p.tokens.len()), Some(2));
        config.auth_tokens_file = Some(dir.path().join("missing"));
        assert!(
            Access::load(&config)
                .expect_err("missing")
                .contains("cannot read")
        );

        let config = AccessConfig {
            auth_reads: true,
            ..AccessConfig::default()
        };
        assert!(
            Access::load(&config)
                .expect_err("no tokens")
                .contains("--auth-reads")
        );

        let not_pem = dir.path().join("cert.pem");
        std::fs::write(&not_pem, "hello").expect("write");
        let config = AccessConfig {
            tls_cert: Some(not_pem.clone()),
            tls_key: Some(not_pem),
            ..AccessConfig::default()
        };
        assert!(
            Access::load(&config)
                .expect_err("not pem")
                .contains("not PEM")
        );
        let config = AccessConfig {
            tls_key: Some(dir.path().join("k")),
            ..AccessConfig::default()
        };
        assert!(
            Access::load(&config)
                .expect_err("half")
                .contains("--tls-cert")
        );
    }

    #[test]
    fn debug_never_shows_tokens() {
        let config = AccessConfig {
            auth_tokens: vec!["hunter2".into()],
            ..AccessConfig::default()
        };
        let shown = format!("{config:?}");
        assert!(
            !shown.contains("hunter2") && shown.contains("1 redacted"),
            "{shown}"
        );
        assert!(!format!("{:?}", Tokens::new(&["hunter2"])).contains("hunter2"));
    }

    #[test]
    fn warns_off_loopback() {
        let open = Access::default();
        let any: SocketAddr = "0.0.0.0:50051".parse().expect("addr");
        let lo: SocketAddr = "127.0.0.1:50051".parse().expect("addr");
        assert!(open.warnings(lo).is_empty());
        assert!(open.warnings(any)[0].contains("no auth"));
        let tokens = Access {
            policy: Some(Arc::new(AuthPolicy {
                tokens: Tokens::new(&["t"]),
                auth_reads: false,
            })),
            ..Access::default()
        };
        assert!(tokens.warnings(any)[0].contains("in clear"));
    }
}
