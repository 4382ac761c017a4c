//! Health, reflection, and the process under signals.

use futures::StreamExt;
use locus_tests::{ServerProcess, connect, sample_event, start_server};
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

const SERVER: &str = env!("CARGO_BIN_EXE_locus-server-under-test");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_serving_and_reflection_lists_both_services() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    assert_eq!(
        client.health().await.unwrap(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );

    let channel = tonic::transport::Endpoint::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let response = responses.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("expected a service list, got {response:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for expected in [
        "locus.v1.Context",
        "locus.v1.Perception",
        "grpc.health.v1.Health",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} missing from {names:?}"
        );
    }
    server.stop().await.unwrap();
}

/// Writers keep recording while the server gets SIGTERM: every event the
/// server acknowledged must be there after a restart, and it exits 0.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_writes_loses_no_acknowledged_event() {
    let dir = tempfile::tempdir().unwrap();
    let process = ServerProcess::start(SERVER, dir.path());
    let url = process.url();
    let (acked_tx, mut acked_rx) = tokio::sync::mpsc::unbounded_channel::<u64>();
    let mut writers = Vec::new();
    for c in 0..4 {
        let url = url.clone();
        let acked = acked_tx.clone();
        writers.push(tokio::spawn(async move {
            let mut client = connect(&url).await;
            for i in 0.. {
                match client.record_event(&sample_event(c, i)).await {
                    Ok(id) => acked.send(id).unwrap(),
                    Err(_) => return,
                }
            }
        }));
    }
    drop(acked_tx);
    // Wait until writes are flowing, then signal.
    let mut acknowledged = Vec::new();
    while acknowledged.len() < 200 {
        acknowledged.push(acked_rx.recv().await.unwrap());
    }
    let status = tokio::task::spawn_blocking(move || process.terminate())
        .await
        .unwrap();
    assert!(status.success(), "clean exit after SIGTERM, got {status:?}");
    for w in writers {
        w.await.unwrap();
    }
    while let Some(id) = acked_rx.recv().await {
        acknowledged.push(id);
    }

    let process = ServerProcess::start(SERVER, dir.path());
    let mut client = connect(&process.url()).await;
    let stored: std::collections::HashSet<u64> = client
        .list_all_events(None)
        .await
        .unwrap()
        .iter()
        .map(|e| e.event_id)
        .collect();
    let lost: Vec<&u64> = acknowledged
        .iter()
        .filter(|id| !stored.contains(id))
        .collect();
    assert!(
        lost.is_empty(),
        "{} acknowledged events lost, e.g. {:?}",
        lost.len(),
        &lost[..lost.len().min(5)]
    );
    process.terminate();
}

/// kill -9 while writing: the store opens again and holds every acknowledged
/// event.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_during_writes_recovers_every_acknowledged_event() {
    let dir = tempfile::tempdir().unwrap();
    let process = ServerProcess::start(SERVER, dir.path());
    let mut client = connect(&process.url()).await;
    let mut acknowledged = Vec::new();
    for i in 0..300 {
        acknowledged.push(client.record_event(&sample_event(0, i)).await.unwrap());
    }
    // Keep a write in flight while the process dies.
    let url = process.url();
    let inflight = tokio::spawn(async move {
        let mut c = connect(&url).await;
        for i in 300..100_000 {
            if c.record_event(&sample_event(1, i)).await.is_err() {
                break;
            }
        }
    });
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    process.kill9();
    inflight.await.unwrap();

    let process = ServerProcess::start(SERVER, dir.path());
    let mut client = connect(&process.url()).await;
    let stored: std::collections::HashSet<u64> = client
        .list_all_events(Some("part-0"))
        .await
        .unwrap()
        .iter()
        .map(|e| e.event_id)
        .collect();
    for id in &acknowledged {
        assert!(
            stored.contains(id),
            "acknowledged event {id} lost after kill -9"
        );
    }
    // And it keeps accepting writes with fresh ids.
    let next = client.record_event(&sample_event(2, 0)).await.unwrap();
    assert!(next > *acknowledged.last().unwrap());
    process.terminate();
}

/// SIGTERM the moment the server says it is serving, before any request:
/// the handlers are installed before that line, so it drains and exits 0
/// (they used to be installed only when the gRPC loop first polled its
/// shutdown future, and 29 of 30 such servers died of the signal).
#[test]
fn sigterm_right_after_start_is_a_clean_shutdown() {
    for _ in 0..5 {
        let dir = tempfile::tempdir().unwrap();
        let server = ServerProcess::start(SERVER, dir.path());
        let status = server.terminate();
        assert!(status.success(), "{status:?}");
    }
}
