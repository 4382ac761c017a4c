//! Server memory as events grow: RSS of a `locus-server` process sampled
//! every STEP events while the cell's picks and places are recorded, then
//! after a `ForgetObject` and one more STEP of events.
//!
//! `cargo bench -p locus-tests --bench memory [-- EVENTS STEP CACHE_MB]`
//! (defaults 1 000 000, 100 000 and the server's default `--sled-cache-mb`)
//!
//! Four object types, two cells' worth each: belt picks, fixture places. The
//! events go in through `RecordEvents` in chunks of 10 000.

use std::path::Path;
use std::time::Instant;

use locus_client::{Event, LocusClient, pb};
use nalgebra::{Isometry3, Vector3};

const TYPES: [&str; 4] = ["rotorcap", "bracket", "nut", "housing"];
const CHUNK: usize = 10_000;

fn cell_event(i: usize) -> Event {
    let ty = i % TYPES.len();
    let k = i / TYPES.len();
    let y = 0.22 - 0.4 * ty as f64;
    let pick = k.is_multiple_of(2);
    let p = if pick {
        Vector3::new(-0.45 + 0.9 * ((k * 7919) % 1000) as f64 / 1000.0, y, 0.81)
    } else {
        let slot = (k / 2) % 12;
        Vector3::new(
            -0.08 + 0.12 * (slot % 4) as f64,
            y - 0.3 + 0.12 * (slot / 4) as f64,
            0.76,
        )
    };
    let action = if pick {
        pb::Action::Pick
    } else {
        pb::Action::Place
    };
    Event::new(
        TYPES[ty],
        Isometry3::new(p, Vector3::z() * (k % 628) as f64 * 0.01),
        action,
    )
}

/// VmRSS of `pid`, in MB.
fn rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn disk_mb(path: &Path) -> f64 {
    fn walk(path: &Path) -> u64 {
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
    walk(path) as f64 / 1e6
}

async fn record(client: &mut LocusClient, from: usize, to: usize) {
    for start in (from..to).step_by(CHUNK) {
        let batch: Vec<Event> = (start..(start + CHUNK).min(to)).map(cell_event).collect();
        client.record_events(batch).await.expect("record");
    }
}

fn main() {
    let args = locus_tests::bench_args();
    let events: usize = args
        .first()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let step: usize = args
        .get(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(100_000)
        .max(CHUNK);
    let cache = args.get(2).cloned();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut extra = Vec::new();
    if let Some(mb) = &cache {
        extra.extend(["--sled-cache-mb", mb.as_str()]);
    }
    let process = locus_tests::ServerProcess::start_with_args(
        env!("CARGO_BIN_EXE_locus-server-under-test"),
        dir.path(),
        &extra,
    );
    let pid = process.child.id();
    println!(
        "sled cache: {}",
        cache.map_or("server default".into(), |mb| format!("{mb} MB"))
    );
    println!(
        "{:>10} {:>9} {:>9} {:>10}",
        "events", "RSS MB", "disk MB", "events/s"
    );
    println!(
        "{:>10} {:>9.1} {:>9.1} {:>10}",
        0,
        rss_mb(pid),
        disk_mb(dir.path()),
        "-"
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let mut client = LocusClient::connect(process.url()).await.expect("connects");
        let mut done = 0;
        while done < events {
            let to = (done + step).min(events);
            let started = Instant::now();
            record(&mut client, done, to).await;
            let rate = (to - done) as f64 / started.elapsed().as_secs_f64();
            done = to;
            println!(
                "{done:>10} {:>9.1} {:>9.1} {rate:>10.0}",
                rss_mb(pid),
                disk_mb(dir.path())
            );
        }
        let forgotten = client.forget_object(TYPES[0]).await.expect("forget");
        println!(
            "ForgetObject({}): {} events; RSS {:.1} MB, disk {:.1} MB",
            TYPES[0],
            forgotten.events_removed,
            rss_mb(pid),
            disk_mb(dir.path())
        );
        let started = Instant::now();
        record(&mut client, done, done + step).await;
        println!(
            "{:>10} {:>9.1} {:>9.1} {:>10.0}  (after the forget)",
            done + step,
            rss_mb(pid),
            disk_mb(dir.path()),
            step as f64 / started.elapsed().as_secs_f64()
        );
    });
    let status = process.terminate();
    assert!(status.success(), "server exits 0: {status:?}");
}
