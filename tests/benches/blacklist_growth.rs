//! Disk and latency of failure reports: `ReportOutcome(FAILURE)` calls on
//! one object type, each a new pose, against a server in this process on a
//! temporary store (loopback). Every 1 000 reports it prints the store's size
//! on disk and the latency of those 1 000 calls; then it restarts the server
//! and prints the size again.
//!
//! `cargo bench -p locus-tests --bench blacklist_growth [-- REPORTS]`
//! (default 10 000, at most 100 000)

use std::path::Path;
use std::time::Instant;

use hdrhistogram::Histogram;
use locus_client::{LocusClient, pb, pose_from_isometry};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use nalgebra::{Isometry3, Vector3};

const BATCH: usize = 1000;

/// Bytes of every file under `dir`.
fn disk_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => disk_bytes(&e.path()),
            Ok(_) => e.metadata().map_or(0, |m| m.len()),
            Err(_) => 0,
        })
        .sum()
}

fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

fn failure(i: usize) -> pb::ReportOutcomeRequest {
    // A new pose each time, on a 1 m square, at a yaw of its own.
    let pose = Isometry3::new(
        Vector3::new(
            0.01 * (i % 100) as f64,
            0.01 * ((i / 100) % 100) as f64,
            0.8,
        ),
        Vector3::new(0.0, 0.0, 0.001 * i as f64),
    );
    pb::ReportOutcomeRequest {
        object_type: "rotorcap".into(),
        pose: Some(pose_from_isometry(&pose)),
        outcome: pb::Outcome::Failure.into(),
        source: "bench".into(),
        ..Default::default()
    }
}

fn main() {
    let args = locus_tests::bench_args();
    let reports: usize = args
        .first()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000)
        .min(100_000);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let dir = tempfile::tempdir().expect("temp dir");
        let data = dir.path().join("data");
        let config = Config::for_data_dir(&data);
        let cap = config.max_blacklist_entries;
        let server = RunningServer::start(config.clone())
            .await
            .expect("server starts");
        let mut client = LocusClient::connect(server.url()).await.expect("connects");
        println!(
            "{reports} failure reports on one type, blacklist cap {cap} per type, fresh store of {:.2} MB, {} cores",
            mb(disk_bytes(&data)),
            std::thread::available_parallelism().map_or(0, |n| n.get())
        );
        println!("reports   disk MB   p50 ms   p99 ms   max ms");
        let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).expect("histogram");
        for i in 0..reports {
            let request = failure(i);
            let start = Instant::now();
            client.report_outcome(request).await.expect("accepted");
            let _ = hist.record(start.elapsed().as_micros().max(1) as u64);
            if (i + 1) % BATCH == 0 || i + 1 == reports {
                println!(
                    "{:>7}   {:>7.2}   {:>6.2}   {:>6.2}   {:>6.2}",
                    i + 1,
                    mb(disk_bytes(&data)),
                    hist.value_at_quantile(0.5) as f64 / 1e3,
                    hist.value_at_quantile(0.99) as f64 / 1e3,
                    hist.max() as f64 / 1e3,
                );
                hist.reset();
            }
        }
        server.stop().await.expect("stops");
        println!("after stop: {:.2} MB", mb(disk_bytes(&data)));
        let server = RunningServer::start(config).await.expect("restarts");
        println!("after restart: {:.2} MB", mb(disk_bytes(&data)));
        server.stop().await.expect("stops");
    });
}
