//! Restart with many stored events: time from process start to serving.
//!
//! `cargo bench -p locus-tests --bench restart [-- EVENTS]` (default 1 000 000)
//!
//! Imports the events through `RecordEvents` (the rotorcap cell's picks and
//! places, so the learner has real work), stops the server, then starts a
//! server process on the same store and times it until health says SERVING.

use std::time::Instant;

use locus_client::{Event, LocusClient, pb};
use nalgebra::{Isometry3, Vector3};

fn cell_event(i: usize) -> Event {
    let pick = i.is_multiple_of(2);
    let k = i / 2;
    let p = if pick {
        Vector3::new(
            -0.45 + 0.9 * ((k * 7919) % 1000) as f64 / 1000.0,
            0.22,
            0.81,
        )
    } else {
        let slot = k % 12;
        Vector3::new(
            -0.08 + 0.12 * (slot % 4) as f64,
            -0.32 + 0.12 * (slot / 4) as f64,
            0.76,
        )
    };
    let action = if pick {
        pb::Action::Pick
    } else {
        pb::Action::Place
    };
    Event::new(
        "rotorcap",
        Isometry3::new(p, Vector3::z() * (k % 628) as f64 * 0.01),
        action,
    )
}

fn main() {
    let events: usize = std::env::args()
        .skip(1)
        .find(|a| a != "--bench")
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    runtime.block_on(async {
        let server = locus_tests::start_server(dir.path()).await;
        let mut client = LocusClient::connect(server.url()).await.expect("connects");
        let started = Instant::now();
        for chunk in (0..events).collect::<Vec<_>>().chunks(50_000) {
            let batch: Vec<Event> = chunk.iter().map(|&i| cell_event(i)).collect();
            client.record_events(batch).await.expect("import");
        }
        let import_s = started.elapsed().as_secs_f64();
        println!(
            "imported {events} events in {import_s:.1} s ({:.0} events/s)",
            events as f64 / import_s
        );
        server.stop().await.expect("stops");
    });
    let size: u64 = walk(dir.path());
    println!("store size {:.1} MB", size as f64 / 1e6);

    // Restart as a process: spawn, then poll health until SERVING.
    let started = Instant::now();
    let process = locus_tests::ServerProcess::start(
        env!("CARGO_BIN_EXE_locus-server-under-test"),
        dir.path(),
    );
    let serving_log_s = started.elapsed().as_secs_f64();
    runtime.block_on(async {
        let mut client = LocusClient::connect(process.url()).await.expect("connects");
        let status = client.health().await.expect("health");
        let health_s = started.elapsed().as_secs_f64();
        println!("restart: serving log line after {serving_log_s:.3} s, health {status:?} after {health_s:.3} s");
        let constraints = client
            .list_constraints(Some("rotorcap"), pb::ConstraintKind::Unspecified, false)
            .await
            .expect("constraints");
        println!("constraints after restart: {}", constraints.iter().map(|c| c.id.as_str()).collect::<Vec<_>>().join(", "));
    });
    process.terminate();
}

fn walk(path: &std::path::Path) -> u64 {
    std::fs::read_dir(path)
        .map(|entries| {
            entries
                .flatten()
                .map(|e| match e.metadata() {
                    Ok(m) if m.is_dir() => walk(&e.path()),
                    Ok(m) => m.len(),
                    Err(_) => 0,
                })
                .sum()
        })
        .unwrap_or(0)
}
