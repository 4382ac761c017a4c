//! Access: bearer tokens on writes (and reads with `--auth-reads`), TLS, and
//! mutual TLS, end to end against a real server. Certificates are made at
//! test time with rcgen.

use std::path::{Path, PathBuf};
use std::time::Duration;

use futures::StreamExt;
use locus_client::{ClientError, ClientOptions, LocusClient, pb};
use locus_server::config::{AccessConfig, Config};
use locus_server::service::{RunningServer, ServeError};
use locus_tests::{connect, sample_event};
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;

const TOKEN: &str = "cell-3-robot-7f1c2a";
const MISSING: &str = "missing bearer token (authorization: Bearer …)";
const INVALID: &str = "invalid token";

async fn start(data_dir: &Path, access: AccessConfig) -> RunningServer {
    let mut config = Config::for_data_dir(data_dir);
    config.access = access;
    RunningServer::start(config).await.expect("server starts")
}

async fn connect_with(url: &str, options: &ClientOptions) -> LocusClient {
    LocusClient::connect_with(url.to_owned(), options)
        .await
        .expect("client connects")
}

fn with_token(token: &str) -> ClientOptions {
    ClientOptions {
        token: Some(token.to_owned()),
        ..ClientOptions::default()
    }
}

/// The status of a failed call, as (code, message).
fn status<T: std::fmt::Debug>(r: Result<T, ClientError>) -> (Code, String) {
    match r {
        Err(ClientError::Status(s)) => (s.code(), s.message().to_owned()),
        other => panic!("expected an error status, got {other:?}"),
    }
}

fn code<T: std::fmt::Debug>(r: Result<tonic::Response<T>, tonic::Status>) -> Code {
    match r {
        Ok(_) => Code::Ok,
        Err(s) => s.code(),
    }
}

/// Every write RPC, sent with an empty request through the raw stubs: the
/// server must refuse each one before it looks at the request.
async fn write_codes(client: &mut LocusClient) -> Vec<(&'static str, Code)> {
    vec![
        (
            "RecordEvent",
            code(
                client
                    .context()
                    .record_event(pb::RecordEventRequest::default())
                    .await,
            ),
        ),
        (
            "RecordEvents",
            code(
                client
                    .context()
                    .record_events(tokio_stream::iter([pb::RecordEventRequest::default()]))
                    .await,
            ),
        ),
        (
            "DeclareConstraint",
            code(
                client
                    .context()
                    .declare_constraint(pb::DeclareConstraintRequest::default())
                    .await,
            ),
        ),
        (
            "ForgetObject",
            code(
                client
                    .context()
                    .forget_object(pb::ForgetObjectRequest::default())
                    .await,
            ),
        ),
        (
            "ConfigureObject",
            code(
                client
                    .context()
                    .configure_object(pb::ConfigureObjectRequest::default())
                    .await,
            ),
        ),
        (
            "RegisterModel",
            code(
                client
                    .perception()
                    .register_model(pb::RegisterModelRequest::default())
                    .await,
            ),
        ),
        (
            "ReportOutcome",
            code(
                client
                    .perception()
                    .report_outcome(pb::ReportOutcomeRequest::default())
                    .await,
            ),
        ),
    ]
}

/// Lists services over reflection with `token`, returning the status code.
async fn reflection_code(url: &str, token: Option<&str>) -> Code {
    let channel = tonic::transport::Endpoint::from_shared(url.to_owned())
        .expect("reflection connects")
        .connect()
        .await
        .expect("reflection connects");
    let token = token.map(|t| format!("Bearer {t}"));
    let mut reflection =
        ServerReflectionClient::with_interceptor(channel, move |mut r: tonic::Request<()>| {
            if let Some(t) = &token {
                r.metadata_mut()
                    .insert("authorization", t.parse().expect("ascii"));
            }
            Ok(r)
        });
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    match reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
    {
        Err(s) => s.code(),
        Ok(r) => match r.into_inner().next().await {
            Some(Ok(_)) => Code::Ok,
            Some(Err(s)) => s.code(),
            None => Code::Unknown,
        },
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn writes_need_a_token_reads_and_health_do_not() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, format!("# cell 3\n\n{TOKEN}\n# old-token\n")).unwrap();
    let server = start(
        &dir.path().join("data"),
        AccessConfig {
            auth_tokens_file: Some(tokens),
            ..AccessConfig::default()
        },
    )
    .await;

    let mut anonymous = connect(&server.url()).await;
    let (c, m) = status(anonymous.record_event(&sample_event(0, 0)).await);
    assert_eq!((c, m.as_str()), (Code::Unauthenticated, MISSING));
    for (rpc, c) in write_codes(&mut anonymous).await {
        assert_eq!(c, Code::Unauthenticated, "{rpc} without a token");
    }

    let mut wrong = connect_with(&server.url(), &with_token("cell-3-robot-7f1c2b")).await;
    let (c, m) = status(wrong.record_event(&sample_event(0, 1)).await);
    assert_eq!((c, m.as_str()), (Code::Unauthenticated, INVALID));
    for (rpc, c) in write_codes(&mut wrong).await {
        assert_eq!(c, Code::Unauthenticated, "{rpc} with a wrong token");
    }
    let mut prefix = connect_with(&server.url(), &with_token("cell-3")).await;
    let (c, m) = status(prefix.record_event(&sample_event(0, 1)).await);
    assert_eq!((c, m.as_str()), (Code::Unauthenticated, INVALID));

    // Reads, health and reflection stay open without --auth-reads.
    assert!(!anonymous.ping().await.unwrap().is_empty());
    assert!(anonymous.list_models().await.unwrap().is_empty());
    assert_eq!(anonymous.health().await.unwrap(), ServingStatus::Serving);
    assert_eq!(reflection_code(&server.url(), None).await, Code::Ok);
    // Nothing the refused writes carried was stored.
    assert!(anonymous.list_all_events(None).await.unwrap().is_empty());
    assert!(anonymous.list_object_configs().await.unwrap().is_empty());

    // The right token passes the door; the empty requests then meet the
    // usual validation instead.
    let mut robot = connect_with(&server.url(), &with_token(TOKEN)).await;
    robot.record_event(&sample_event(0, 2)).await.unwrap();
    for (rpc, c) in write_codes(&mut robot).await {
        assert_ne!(c, Code::Unauthenticated, "{rpc} with the token");
    }
    let events = anonymous.list_all_events(None).await.unwrap();
    assert_eq!(events.len(), 1, "{events:?}");
    assert_eq!(
        events[0].event.as_ref().map(|e| e.source.as_str()),
        Some("client-0/2")
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auth_reads_guards_reads_and_reflection_but_not_health() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(
        dir.path(),
        AccessConfig {
            auth_tokens: vec!["other".into(), TOKEN.into()],
            auth_reads: true,
            ..AccessConfig::default()
        },
    )
    .await;

    let mut anonymous = connect(&server.url()).await;
    let (c, m) = status(anonymous.ping().await);
    assert_eq!((c, m.as_str()), (Code::Unauthenticated, MISSING));
    let (c, _) = status(anonymous.list_all_events(None).await);
    assert_eq!(c, Code::Unauthenticated);
    let (c, _) = status(anonymous.list_models().await);
    assert_eq!(c, Code::Unauthenticated);
    let watch = anonymous
        .context()
        .watch_constraints(pb::WatchConstraintsRequest::default())
        .await;
    assert_eq!(code(watch), Code::Unauthenticated);
    assert_eq!(anonymous.health().await.unwrap(), ServingStatus::Serving);
    assert_eq!(
        reflection_code(&server.url(), None).await,
        Code::Unauthenticated
    );

    let mut wrong = connect_with(&server.url(), &with_token("nope")).await;
    let (c, m) = status(wrong.list_models().await);
    assert_eq!((c, m.as_str()), (Code::Unauthenticated, INVALID));

    let mut robot = connect_with(&server.url(), &with_token(TOKEN)).await;
    assert!(!robot.ping().await.unwrap().is_empty());
    robot.record_event(&sample_event(1, 0)).await.unwrap();
    assert_eq!(robot.list_all_events(None).await.unwrap().len(), 1);
    assert_eq!(reflection_code(&server.url(), Some(TOKEN)).await, Code::Ok);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_reflection_turns_reflection_off() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(
        dir.path(),
        AccessConfig {
            no_reflection: true,
            ..AccessConfig::default()
        },
    )
    .await;
    assert_eq!(
        reflection_code(&server.url(), None).await,
        Code::Unimplemented
    );
    let mut client = connect(&server.url()).await;
    assert_eq!(client.health().await.unwrap(), ServingStatus::Serving);
    server.stop().await.unwrap();
}

/// A CA able to sign the test certificates.
fn ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA params");
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    CertifiedIssuer::self_signed(params, KeyPair::generate().expect("CA key"))
        .expect("CA certificate")
}

/// A certificate signed by `issuer`: (cert PEM, key PEM).
fn leaf(
    issuer: &CertifiedIssuer<'static, KeyPair>,
    names: &[&str],
    purpose: ExtendedKeyUsagePurpose,
) -> (String, String) {
    let mut params =
        CertificateParams::new(names.iter().map(|n| (*n).to_owned()).collect::<Vec<_>>())
            .expect("leaf params");
    params.distinguished_name.push(
        DnType::CommonName,
        names.first().copied().unwrap_or("client"),
    );
    params.extended_key_usages = vec![purpose];
    let key = KeyPair::generate().expect("key pair");
    let cert = params.signed_by(&key, issuer).expect("leaf certificate");
    (cert.pem(), key.serialize_pem())
}

/// Certificates for one test, written to `dir`.
struct Pki {
    ca_pem: String,
    cert: PathBuf,
    key: PathBuf,
    ca_file: PathBuf,
    /// A client certificate from the CA, and one from another CA.
    client: (String, String),
    stranger: (String, String),
}

fn pki(dir: &Path) -> Pki {
    let ca = ca("Locus test CA");
    let (cert, key) = leaf(
        &ca,
        &["localhost", "127.0.0.1"],
        ExtendedKeyUsagePurpose::ServerAuth,
    );
    let client = leaf(&ca, &["robot-7"], ExtendedKeyUsagePurpose::ClientAuth);
    let other = self::ca("Someone else's CA");
    let stranger = leaf(&other, &["robot-7"], ExtendedKeyUsagePurpose::ClientAuth);
    let p = Pki {
        ca_pem: ca.pem(),
        cert: dir.join("server.pem"),
        key: dir.join("server.key"),
        ca_file: dir.join("ca.pem"),
        client,
        stranger,
    };
    std::fs::write(&p.cert, cert).expect("write cert");
    std::fs::write(&p.key, key).expect("write key");
    std::fs::write(&p.ca_file, &p.ca_pem).expect("write CA");
    p
}

fn trusting(ca_pem: &str) -> ClientOptions {
    ClientOptions {
        ca_certificate: Some(ca_pem.as_bytes().to_vec()),
        ..ClientOptions::default()
    }
}

/// Connects and makes a call; `Err` when either fails.
async fn attempt(url: &str, options: &ClientOptions) -> Result<(), String> {
    let mut client = LocusClient::connect_with(url.to_owned(), options)
        .await
        .map_err(|e| format!("connect: {e:?}"))?;
    client.ping().await.map_err(|e| format!("ping: {e:?}"))?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_clients_that_trust_the_ca() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki(dir.path());
    let server = start(
        &dir.path().join("data"),
        AccessConfig {
            tls_cert: Some(pki.cert.clone()),
            tls_key: Some(pki.key.clone()),
            auth_tokens: vec![TOKEN.into()],
            ..AccessConfig::default()
        },
    )
    .await;
    let url = format!("https://localhost:{}", server.addr.port());

    let mut options = trusting(&pki.ca_pem);
    options.token = Some(TOKEN.into());
    let mut client = connect_with(&url, &options).await;
    assert_eq!(client.health().await.unwrap(), ServingStatus::Serving);
    client.record_event(&sample_event(2, 0)).await.unwrap();
    assert_eq!(client.list_all_events(None).await.unwrap().len(), 1);

    // No CA: the server's certificate is not trusted.
    let untrusted = attempt(&url, &with_token(TOKEN)).await;
    assert!(untrusted.is_err(), "{untrusted:?}");
    // Another CA: neither.
    let other = self::ca("Someone else's CA");
    let wrong_ca = attempt(&url, &trusting(&other.pem())).await;
    assert!(wrong_ca.is_err(), "{wrong_ca:?}");
    // Plain HTTP/2 to a TLS port.
    let plain = attempt(&server.url(), &ClientOptions::default()).await;
    assert!(plain.is_err(), "{plain:?}");
    // TLS options on an http:// URL are a mistake, said so.
    let mixed = LocusClient::connect_with(server.url(), &trusting(&pki.ca_pem)).await;
    assert!(matches!(mixed, Err(ClientError::Address { .. })));

    // The server still serves after the refused handshakes.
    assert_eq!(client.list_all_events(None).await.unwrap().len(), 1);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_needs_a_client_certificate_from_the_ca() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki(dir.path());
    let server = start(
        &dir.path().join("data"),
        AccessConfig {
            tls_cert: Some(pki.cert.clone()),
            tls_key: Some(pki.key.clone()),
            tls_client_ca: Some(pki.ca_file.clone()),
            ..AccessConfig::default()
        },
    )
    .await;
    let url = format!("https://localhost:{}", server.addr.port());

    let mut options = trusting(&pki.ca_pem);
    options.identity = Some((
        pki.client.0.clone().into_bytes(),
        pki.client.1.clone().into_bytes(),
    ));
    let mut client = connect_with(&url, &options).await;
    client.record_event(&sample_event(3, 0)).await.unwrap();

    let no_cert = attempt(&url, &trusting(&pki.ca_pem)).await;
    assert!(no_cert.is_err(), "{no_cert:?}");
    let mut stranger = trusting(&pki.ca_pem);
    stranger.identity = Some((
        pki.stranger.0.clone().into_bytes(),
        pki.stranger.1.clone().into_bytes(),
    ));
    let strange = attempt(&url, &stranger).await;
    assert!(strange.is_err(), "{strange:?}");

    // Only the certified client's event is there.
    let events = client.list_all_events(None).await.unwrap();
    assert_eq!(events.len(), 1, "{events:?}");
    server.stop().await.unwrap();
}

/// Serves `access` and returns the startup error.
async fn startup_error(dir: &Path, access: AccessConfig) -> String {
    let mut config = Config::for_data_dir(dir.join("data"));
    config.access = access;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    match locus_server::service::serve_with_listeners(
        config,
        listener,
        None,
        futures::stream::iter([()]),
    )
    .await
    {
        Err(ServeError::Config(message)) => message,
        other => panic!("expected a configuration error, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_access_files_are_configuration_errors() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki(dir.path());
    let tls = |cert: &Path, key: &Path| AccessConfig {
        tls_cert: Some(cert.to_owned()),
        tls_key: Some(key.to_owned()),
        ..AccessConfig::default()
    };
    let missing = dir.path().join("missing.pem");
    let message = startup_error(dir.path(), tls(&missing, &pki.key)).await;
    assert!(message.contains("cannot read --tls-cert"), "{message}");
    // Key and certificate swapped: PEM, but not what was asked for.
    let message = startup_error(dir.path(), tls(&pki.key, &pki.cert)).await;
    assert!(message.contains("TLS setup"), "{message}");
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(
        &garbage,
        "-----BEGIN CERTIFICATE-----\nbm90IGEgY2VydA==\n-----END CERTIFICATE-----\n",
    )
    .unwrap();
    let message = startup_error(dir.path(), tls(&garbage, &pki.key)).await;
    assert!(message.contains("TLS setup"), "{message}");
    let message = startup_error(
        dir.path(),
        AccessConfig {
            tls_cert: Some(pki.cert.clone()),
            ..AccessConfig::default()
        },
    )
    .await;
    assert!(message.contains("--tls-key"), "{message}");
    let message = startup_error(
        dir.path(),
        AccessConfig {
            auth_tokens_file: Some(missing),
            ..AccessConfig::default()
        },
    )
    .await;
    assert!(
        message.contains("cannot read --auth-tokens-file"),
        "{message}"
    );
}

const SERVER: &str = env!("CARGO_BIN_EXE_locus-server-under-test");

/// The flags as the binary parses them, and refused calls in the metrics.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_takes_the_flags_and_counts_refused_calls() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki(dir.path());
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, format!("{TOKEN}\n")).unwrap();
    let path = |p: &Path| p.to_str().unwrap().to_owned();
    let process = locus_tests::ServerProcess::start_with_args(
        SERVER,
        &dir.path().join("data"),
        &[
            "--tls-cert",
            &path(&pki.cert),
            "--tls-key",
            &path(&pki.key),
            "--auth-tokens-file",
            &path(&tokens),
            "--metrics-listen",
            "127.0.0.1:0",
        ],
    );
    let url = format!("https://localhost:{}", process.addr.port());
    let mut anonymous = connect_with(&url, &trusting(&pki.ca_pem)).await;
    let (c, m) = status(anonymous.record_event(&sample_event(4, 0)).await);
    assert_eq!((c, m.as_str()), (Code::Unauthenticated, MISSING));
    let mut options = trusting(&pki.ca_pem);
    options.token = Some(TOKEN.into());
    let mut robot = connect_with(&url, &options).await;
    robot.record_event(&sample_event(4, 1)).await.unwrap();

    let metrics = process.metrics_addr.expect("metrics address logged");
    let (code, body) = locus_tests::http_get(metrics, "/metrics").await.unwrap();
    assert_eq!(code, 200, "metrics stay plain HTTP");
    let refused = r#"locus_rpc_requests_total{method="/locus.v1.Context/RecordEvent",code="UNAUTHENTICATED"} 1"#;
    let stored = r#"locus_rpc_requests_total{method="/locus.v1.Context/RecordEvent",code="OK"} 1"#;
    assert!(body.contains(refused) && body.contains(stored), "{body}");
    assert!(process.terminate().success());
}

/// Runs the binary with `env` and `args` until it exits (bounded): its
/// status and stderr.
fn run_to_exit(
    dir: &Path,
    env: &[(&str, &str)],
    args: &[&str],
) -> (std::process::ExitStatus, String) {
    use std::io::Read;
    let mut child = std::process::Command::new(SERVER)
        .args(["--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir.join("data"))
        .args(args)
        .envs(env.iter().copied())
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the server starts");
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait works") {
            break status;
        }
        if std::time::Instant::now() > deadline {
            child.kill().expect("SIGKILL sent");
            let _ = child.wait();
            panic!("the server kept running with {env:?} {args:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .expect("stderr is piped")
        .read_to_string(&mut stderr)
        .expect("stderr is UTF-8");
    (status, stderr)
}

/// Fail closed: a token setting that yields no token is a startup error,
/// not a server with open writes.
#[test]
fn a_token_setting_with_no_token_stops_the_binary_at_start() {
    let dir = tempfile::tempdir().unwrap();
    for blank in [",, ,", " ", ",", ""] {
        let (status, stderr) = run_to_exit(dir.path(), &[("LOCUS_AUTH_TOKENS", blank)], &[]);
        assert!(!status.success(), "LOCUS_AUTH_TOKENS={blank:?}: {status}");
        assert!(
            stderr.contains("LOCUS_AUTH_TOKENS") && stderr.contains("holds no token"),
            "LOCUS_AUTH_TOKENS={blank:?}: {stderr}"
        );
        assert!(!stderr.contains("serving"), "{stderr}");
    }
    let (status, stderr) = run_to_exit(dir.path(), &[], &["--auth-tokens", ", ,"]);
    assert!(
        !status.success() && stderr.contains("holds no token"),
        "{stderr}"
    );
    let comments = dir.path().join("tokens");
    std::fs::write(&comments, "# nobody yet\n\n").unwrap();
    let (status, stderr) = run_to_exit(
        dir.path(),
        &[],
        &["--auth-tokens-file", comments.to_str().unwrap()],
    );
    assert!(
        !status.success() && stderr.contains("holds no tokens"),
        "{stderr}"
    );
}
