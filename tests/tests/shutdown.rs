//! Shutdown is never held, and health tells the truth: a real server
//! process, long-lived streams held open across SIGTERM, the drain deadline
//! and a second signal.

use std::time::Duration;

use futures::StreamExt;
use locus_client::pb;
use locus_tests::{ServerProcess, connect, json_u64, sample_event, start_server};
use nix::sys::signal::Signal;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;

const SERVER: &str = env!("CARGO_BIN_EXE_locus-server-under-test");

/// The bound: SIGTERM to exit, with a stream held open.
const EXIT_WITHIN: Duration = Duration::from_secs(2);
/// A bound on waits for things that take milliseconds.
const WAIT: Duration = Duration::from_secs(10);

const SERVICES: [&str; 3] = ["", "locus.v1.Context", "locus.v1.Perception"];

async fn channel(url: &str) -> Channel {
    tonic::transport::Endpoint::from_shared(url.to_owned())
        .expect("a valid url")
        .connect()
        .await
        .expect("the server accepts a connection")
}

/// The next message of a stream, within [`WAIT`].
async fn next<T>(stream: &mut tonic::Streaming<T>) -> Option<Result<T, tonic::Status>> {
    tokio::time::timeout(WAIT, stream.next())
        .await
        .expect("the stream moves within the bound")
}

/// SIGTERM, then the exit status within [`EXIT_WITHIN`] (on a blocking
/// thread, so the runtime keeps driving the clients).
async fn sigterm_and_wait(mut server: ServerProcess) -> (ServerProcess, std::process::ExitStatus) {
    tokio::task::spawn_blocking(move || {
        server.signal(Signal::SIGTERM);
        let status = server.wait_exit(EXIT_WITHIN);
        (server, status)
    })
    .await
    .expect("the waiting thread did not panic")
}

fn status_of(response: &HealthCheckResponse) -> ServingStatus {
    ServingStatus::try_from(response.status).expect("a known serving status")
}

/// A call the server cannot finish: a RecordEvent whose request body never
/// ends (a client that stalls mid-request). Returns once the server has the
/// call: a Ping sent after it on the same connection has been answered.
async fn hold_a_call(url: &str) -> tokio::task::JoinHandle<Result<(), tonic::Status>> {
    let channel = channel(url).await;
    let (polled_tx, polled_rx) = tokio::sync::oneshot::channel::<()>();
    let mut polled_tx = Some(polled_tx);
    // Polled once the call's headers are on their way: then pends forever.
    let body = futures::stream::poll_fn(move |_| {
        if let Some(tx) = polled_tx.take() {
            let _ = tx.send(());
        }
        std::task::Poll::<Option<pb::RecordEventRequest>>::Pending
    });
    let mut grpc = tonic::client::Grpc::new(channel.clone());
    let held = tokio::spawn(async move {
        grpc.ready()
            .await
            .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
        let codec =
            tonic_prost::ProstCodec::<pb::RecordEventRequest, pb::RecordEventResponse>::default();
        grpc.client_streaming(
            tonic::Request::new(body),
            http::uri::PathAndQuery::from_static("/locus.v1.Context/RecordEvent"),
            codec,
        )
        .await
        .map(drop)
    });
    tokio::time::timeout(WAIT, polled_rx)
        .await
        .expect("the held call starts")
        .expect("the held call's body is polled");
    let mut client = locus_client::LocusClient::from_channel(channel);
    client.ping().await.expect("a ping after the held call");
    held
}

/// (a) Health/Watch: every watcher ("" and each service) sees NOT_SERVING
/// before its stream ends, and the server exits 0 within 2 s (it used to run
/// as long as the watcher did).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_watchers_see_not_serving_and_sigterm_exits_0_within_2s() {
    let dir = tempfile::tempdir().unwrap();
    let server = ServerProcess::start(SERVER, dir.path());
    let mut health = HealthClient::new(channel(&server.url()).await);
    let mut watches = Vec::new();
    for name in SERVICES {
        let mut stream = health
            .watch(HealthCheckRequest {
                service: name.to_owned(),
            })
            .await
            .unwrap()
            .into_inner();
        let first = next(&mut stream).await.unwrap().unwrap();
        assert_eq!(status_of(&first), ServingStatus::Serving, "{name:?}");
        watches.push((name, stream));
    }

    let (_server, status) = sigterm_and_wait(server).await;
    assert!(status.success(), "{status:?}");
    for (name, mut stream) in watches {
        let last = next(&mut stream).await.unwrap().unwrap();
        assert_eq!(status_of(&last), ServingStatus::NotServing, "{name:?}");
        match next(&mut stream).await {
            Some(Err(s)) => assert_eq!(s.code(), tonic::Code::Unavailable, "{name:?}: {s:?}"),
            other => panic!("{name:?}: expected the stream to end with UNAVAILABLE, got {other:?}"),
        }
    }
}

/// (b) A reflection stream whose client keeps it open (request stream not
/// closed) does not hold the server: it ends with UNAVAILABLE and the server
/// exits 0 within 2 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_reflection_stream_does_not_hold_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let server = ServerProcess::start(SERVER, dir.path());
    let mut reflection = ServerReflectionClient::new(channel(&server.url()).await);
    let (requests, rx) = tokio::sync::mpsc::channel(4);
    requests
        .send(ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        })
        .await
        .unwrap();
    let mut responses = reflection
        .server_reflection_info(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    next(&mut responses).await.unwrap().unwrap();

    let (_server, status) = sigterm_and_wait(server).await;
    assert!(status.success(), "{status:?}");
    match next(&mut responses).await {
        Some(Err(s)) => assert_eq!(s.code(), tonic::Code::Unavailable, "{s:?}"),
        other => panic!("expected the stream to end with UNAVAILABLE, got {other:?}"),
    }
    drop(requests);
}

/// (c) WatchConstraints ends at shutdown too, and the server exits 0 within
/// 2 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_watch_constraints_stream_does_not_hold_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let server = ServerProcess::start(SERVER, dir.path());
    let mut client = connect(&server.url()).await;
    let mut changes = client.watch_constraints(None, true).await.unwrap();

    let (_server, status) = sigterm_and_wait(server).await;
    assert!(status.success(), "{status:?}");
    match next(&mut changes).await {
        Some(Err(s)) => assert_eq!(s.code(), tonic::Code::Unavailable, "{s:?}"),
        other => panic!("expected the stream to end with UNAVAILABLE, got {other:?}"),
    }
}

/// All three kinds at once on one connection, with a fourth client on
/// another: still exit 0 within 2 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_kind_of_stream_at_once_does_not_hold_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let server = ServerProcess::start(SERVER, dir.path());
    let shared = channel(&server.url()).await;
    let mut health = HealthClient::new(shared.clone())
        .watch(HealthCheckRequest::default())
        .await
        .unwrap()
        .into_inner();
    next(&mut health).await.unwrap().unwrap();
    let (requests, rx) = tokio::sync::mpsc::channel::<ServerReflectionRequest>(1);
    let _reflection = ServerReflectionClient::new(shared.clone())
        .server_reflection_info(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let _changes = locus_client::LocusClient::from_channel(shared)
        .watch_constraints(None, true)
        .await
        .unwrap();
    let mut other = connect(&server.url()).await;
    let _other_changes = other.watch_constraints(None, false).await.unwrap();

    let (_server, status) = sigterm_and_wait(server).await;
    assert!(status.success(), "{status:?}");
    drop(requests);
}

/// A call that would hold the drain forever is cut at `--drain-timeout`:
/// exit 0 within 2 s, the log says the deadline did it, the held call fails.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drain_deadline_closes_a_held_call_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let server = ServerProcess::start_with_args(SERVER, dir.path(), &["--drain-timeout", "300ms"]);
    let held = hold_a_call(&server.url()).await;

    let (server, status) = sigterm_and_wait(server).await;
    assert!(status.success(), "{status:?}");
    server.wait_for_log("drain deadline passed", WAIT);
    server.wait_for_log("store flushed", WAIT);
    let result = tokio::time::timeout(WAIT, held).await.unwrap().unwrap();
    assert!(result.is_err(), "the held call cannot succeed: {result:?}");
}

/// During a drain held by a call (deadline 60 s), a second signal exits at
/// once, and still flushes the store: every acknowledged event is there
/// after a restart, and the learner was snapshotted at close (the restart
/// replays nothing).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_signal_during_a_held_drain_exits_at_once_with_the_store_flushed() {
    let dir = tempfile::tempdir().unwrap();
    let server = ServerProcess::start_with_args(SERVER, dir.path(), &["--drain-timeout", "60"]);
    let mut client = connect(&server.url()).await;
    let mut acknowledged = Vec::new();
    for i in 0..5 {
        acknowledged.push(client.record_event(&sample_event(0, i)).await.unwrap());
    }
    let _held = hold_a_call(&server.url()).await;

    let (server, status) = tokio::task::spawn_blocking(move || {
        let mut server = server;
        server.signal(Signal::SIGTERM);
        server.wait_for_log("shutting down", WAIT);
        assert!(
            server.child.try_wait().unwrap().is_none(),
            "the held call keeps the drain going"
        );
        server.signal(Signal::SIGINT);
        let status = server.wait_exit(EXIT_WITHIN);
        (server, status)
    })
    .await
    .unwrap();
    assert!(status.success(), "{status:?}");
    server.wait_for_log("second signal", WAIT);
    server.wait_for_log("store flushed", WAIT);
    drop(server);

    let server = ServerProcess::start(SERVER, dir.path());
    assert_eq!(
        json_u64(&server.serving_line, "replayed"),
        Some(0),
        "the learner snapshot was written at close: {}",
        server.serving_line
    );
    let mut client = connect(&server.url()).await;
    let stored: Vec<u64> = client
        .list_all_events(None)
        .await
        .unwrap()
        .iter()
        .map(|e| e.event_id)
        .collect();
    assert_eq!(stored, acknowledged);
    server.terminate();
}

/// Health per service, with the services' real names: SERVING on a fresh
/// server, a Perception with no model included (no model is not ill
/// health); an unknown name is NOT_FOUND.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_served_per_service_and_perception_without_a_model_is_serving() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut health = HealthClient::new(channel(&server.url()).await);
    let mut client = connect(&server.url()).await;
    assert!(client.list_models().await.unwrap().is_empty());
    for name in SERVICES {
        let response = health
            .check(HealthCheckRequest {
                service: name.to_owned(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(status_of(&response), ServingStatus::Serving, "{name:?}");
    }
    let unknown = health
        .check(HealthCheckRequest {
            service: "locus.v1.Nope".to_owned(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), tonic::Code::NotFound);
    server.stop().await.unwrap();
}

/// In process: `RunningServer::stop` with a watcher open returns (it is the
/// same drain), and the watcher saw NOT_SERVING first.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_in_process_stop_ends_a_health_watch_with_not_serving() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut watch = HealthClient::new(channel(&server.url()).await)
        .watch(HealthCheckRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        status_of(&next(&mut watch).await.unwrap().unwrap()),
        ServingStatus::Serving
    );
    tokio::time::timeout(WAIT, server.stop())
        .await
        .expect("stop is not held by the watcher")
        .unwrap();
    assert_eq!(
        status_of(&next(&mut watch).await.unwrap().unwrap()),
        ServingStatus::NotServing
    );
}

/// Events in the store the start-up test replays: enough that the replay
/// takes a visible while (0.6 s here, against 12 ms to the first answer).
const REPLAYED_EVENTS: usize = 40_000;

/// At start the port answers during the replay: health is NOT_SERVING for
/// every name and a Context or Perception call gets UNAVAILABLE saying why;
/// once the store is replayed health turns SERVING and the events are all
/// there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_not_serving_until_the_store_is_replayed_then_serving() {
    let dir = tempfile::tempdir().unwrap();
    // No snapshot until the end, and a SIGKILL: the restart replays every
    // event.
    let no_snapshot = ["--snapshot-every", "100000000"];
    let server = ServerProcess::start_with_args(SERVER, dir.path(), &no_snapshot);
    let mut client = connect(&server.url()).await;
    let events: Vec<_> = (0..REPLAYED_EVENTS)
        .map(|i| sample_event(i % 4, i))
        .collect();
    for chunk in events.chunks(20_000) {
        client.record_events(chunk.to_vec()).await.unwrap();
    }
    drop(client);
    server.kill9();

    let started = std::time::Instant::now();
    let server = ServerProcess::start_listening(SERVER, dir.path(), &no_snapshot);
    let channel = channel(&server.url()).await;
    let mut health = HealthClient::new(channel.clone());
    let mut watches = Vec::new();
    for name in SERVICES {
        let mut stream = health
            .watch(HealthCheckRequest {
                service: name.to_owned(),
            })
            .await
            .unwrap()
            .into_inner();
        let first = next(&mut stream).await.unwrap().unwrap();
        assert_eq!(status_of(&first), ServingStatus::NotServing, "{name:?}");
        watches.push((name, stream));
    }
    let mut client = locus_client::LocusClient::from_channel(channel);
    let ping = client.ping().await.unwrap_err();
    let locus_client::ClientError::Status(ping) = ping else {
        panic!("a status, got {ping:?}")
    };
    assert_eq!(ping.code(), tonic::Code::Unavailable, "{ping:?}");
    assert!(ping.message().contains("replayed"), "{ping:?}");
    let models = client.list_models().await.unwrap_err();
    assert!(
        matches!(&models, locus_client::ClientError::Status(s) if s.code() == tonic::Code::Unavailable),
        "{models:?}"
    );
    let answered_during_replay = started.elapsed();

    // The replay takes seconds at most; a bound well beyond that.
    for (name, stream) in &mut watches {
        let status = tokio::time::timeout(Duration::from_secs(60), stream.next())
            .await
            .expect("health turns SERVING within 60 s")
            .unwrap()
            .unwrap();
        assert_eq!(status_of(&status), ServingStatus::Serving, "{name:?}");
    }
    let line = server.wait_for_log("locus-server serving", WAIT);
    eprintln!(
        "answered during the replay {answered_during_replay:?} after start; SERVING after {:?}; {line}",
        started.elapsed()
    );
    assert_eq!(
        json_u64(&line, "replayed"),
        Some(REPLAYED_EVENTS as u64),
        "{line}"
    );
    client.ping().await.unwrap();
    let stored = client.list_events(None, 1, "").await.unwrap();
    assert!(!stored.events.is_empty());
    assert_eq!(server.terminate().code(), Some(0));
}
