//! Crash test: concurrent writers against the server process while it is
//! killed with SIGKILL at random moments, over and over; then a last restart.
//!
//! `cargo bench -p locus-tests --bench crash [-- CYCLES WRITERS SEED]`
//! (default 100 cycles, 64 writers, seed 1)
//!
//! CI (`.ci/run`) runs 10 cycles in the test profile:
//! `cargo test -p locus-tests --bench crash --locked -- 10` (about 6 s).
//!
//! Each cycle starts `locus-server` on the same data directory, times it until
//! it serves, lets every writer (one connection each, one request in flight)
//! record events until a random moment 50–600 ms later, and kills the process
//! with SIGKILL. A writer keeps the id of every event the server acknowledged.
//! At the end the server starts once more and must hold every acknowledged
//! event (same id, same source); it is stopped with SIGTERM, the store is
//! opened in this process and replayed into a fresh learner, whose
//! constraints must equal the ones the server served (snapshot + tail
//! replay, across 100 kills). Exits non-zero on any loss or difference.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use locus_client::{Event, LocusClient, pb};
use locus_server::learner::{Learner, LearnerConfig};
use locus_server::service::convert::constraint_to_proto;
use locus_server::store::{SledStore, Store};
use locus_tests::ServerProcess;
use nalgebra::{Isometry3, Vector3};
use rand::{Rng, SeedableRng};

const SERVER: &str = env!("CARGO_BIN_EXE_locus-server-under-test");

/// Writer `w`'s `i`-th event of cycle `cycle`: two cells' worth of picks on a
/// belt and places in a 3×4 fixture, so the learner has real constraints to
/// keep across the kills. The source names the event uniquely.
fn event(w: usize, cycle: usize, i: usize) -> Event {
    let k = cycle * 100_000 + i * 64 + w;
    let (object_type, y) = if w.is_multiple_of(2) {
        ("rotorcap", 0.22)
    } else {
        ("bracket", -0.6)
    };
    let pick = i.is_multiple_of(2);
    let p = if pick {
        Vector3::new(-0.45 + 0.9 * ((k * 7919) % 1000) as f64 / 1000.0, y, 0.81)
    } else {
        let slot = k % 12;
        Vector3::new(
            -0.08 + 0.12 * (slot % 4) as f64,
            y - 0.5 + 0.12 * (slot / 4) as f64,
            0.76,
        )
    };
    let action = if pick {
        pb::Action::Pick
    } else {
        pb::Action::Place
    };
    let mut e = Event::new(
        object_type,
        Isometry3::new(p, Vector3::z() * (k % 628) as f64 * 0.01),
        action,
    );
    e.source = format!("w{w}/c{cycle}/{i}");
    e
}

#[derive(Default)]
struct Acked {
    /// Acknowledged event id → its source.
    events: BTreeMap<u64, String>,
    /// RecordEvent calls that failed (the kill), for the report.
    failures: u64,
}

async fn writer(url: String, w: usize, cycle: usize, acked: Arc<Mutex<Acked>>) {
    let Ok(mut client) = LocusClient::connect(url).await else {
        return;
    };
    for i in 0.. {
        let e = event(w, cycle, i);
        match client.record_event(&e).await {
            Ok(id) => {
                if let Ok(mut a) = acked.lock() {
                    a.events.insert(id, e.source);
                }
            }
            Err(_) => {
                if let Ok(mut a) = acked.lock() {
                    a.failures += 1;
                }
                return;
            }
        }
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1).filter(|a| !a.starts_with("--"));
    let cycles: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(100);
    let writers: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(64);
    let seed: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(1);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let acked = Arc::new(Mutex::new(Acked::default()));
    let mut starts_ms = Vec::with_capacity(cycles + 1);
    let started = Instant::now();
    println!("crash test: {cycles} cycles × {writers} writers, SIGKILL 50–600 ms after serving");
    for cycle in 0..cycles {
        let t = Instant::now();
        let server = ServerProcess::start(SERVER, dir.path());
        starts_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let kill_after = Duration::from_millis(rng.random_range(50..=600));
        let url = server.url();
        runtime.block_on(async {
            let tasks: Vec<_> = (0..writers)
                .map(|w| tokio::spawn(writer(url.clone(), w, cycle, acked.clone())))
                .collect();
            tokio::time::sleep(kill_after).await;
            server.kill9();
            for t in tasks {
                let _ = t.await;
            }
        });
        if (cycle + 1) % 10 == 0 {
            let n = acked.lock().map(|a| a.events.len()).unwrap_or(0);
            println!(
                "  cycle {:>3}: {n} acknowledged so far, last start {:.0} ms",
                cycle + 1,
                starts_ms.last().copied().unwrap_or(0.0)
            );
        }
    }

    // The last restart: every acknowledged event must be there.
    let t = Instant::now();
    let server = ServerProcess::start(SERVER, dir.path());
    starts_ms.push(t.elapsed().as_secs_f64() * 1e3);
    let (stored, served) = runtime.block_on(async {
        let mut client = LocusClient::connect(server.url()).await.expect("connects");
        let stored = client.list_all_events(None).await.expect("lists events");
        let served = client
            .list_constraints(None, pb::ConstraintKind::Unspecified, true)
            .await
            .expect("lists constraints");
        (stored, served)
    });
    let status = server.terminate();
    let stored: BTreeMap<u64, String> = stored
        .into_iter()
        .map(|e| (e.event_id, source(&e)))
        .collect();
    let acked = Arc::try_unwrap(acked)
        .ok()
        .and_then(|m| m.into_inner().ok())
        .unwrap_or_default();
    let lost: Vec<(&u64, &String)> = acked
        .events
        .iter()
        .filter(|(id, src)| stored.get(id) != Some(*src))
        .collect();

    // Replay the store into a fresh learner and compare with what was served.
    let store = SledStore::open(dir.path()).expect("the store opens after the last stop");
    let mut learner = Learner::new(LearnerConfig::default());
    store
        .for_each_after(None, &mut |e| {
            learner.observe(&e);
        })
        .expect("replays");
    let mut replayed: Vec<pb::Constraint> =
        learner.constraints().map(constraint_to_proto).collect();
    // The crop's ε is what the server crops with, not learned state: the
    // learner alone does not know it.
    let mut served: Vec<pb::Constraint> = served
        .into_iter()
        .map(|c| pb::Constraint {
            crop_epsilon: 0.0,
            ..c
        })
        .collect();
    replayed.sort_by(|a, b| a.id.cmp(&b.id));
    served.sort_by(|a, b| a.id.cmp(&b.id));
    let constraints_equal = replayed == served;

    let mut sorted = starts_ms.clone();
    sorted.sort_by(f64::total_cmp);
    println!("cycles: {cycles} kills with SIGKILL, then one restart (exit {status})");
    println!(
        "acknowledged events: {}; stored: {}; RecordEvent calls cut by a kill: {}",
        acked.events.len(),
        stored.len(),
        acked.failures
    );
    println!("events lost (acknowledged, not stored): {}", lost.len());
    println!(
        "restart to serving, ms: median {:.0}, p95 {:.0}, max {:.0} over {} starts (the last with {} events)",
        percentile(&sorted, 0.5),
        percentile(&sorted, 0.95),
        sorted.last().copied().unwrap_or(f64::NAN),
        sorted.len(),
        stored.len()
    );
    println!(
        "constraints served after the last restart: {}; equal to a replay of the stored events: {}",
        served.len(),
        constraints_equal
    );
    println!("wall time {:.0} s", started.elapsed().as_secs_f64());
    if !constraints_equal {
        for (a, b) in served.iter().zip(&replayed) {
            if a != b {
                println!("  served   {a:?}\n  replayed {b:?}");
                break;
            }
        }
        if served.len() != replayed.len() {
            println!("  {} served vs {} replayed", served.len(), replayed.len());
        }
    }
    for (id, src) in lost.iter().take(5) {
        println!(
            "  lost: id {id} source {src} (stored: {:?})",
            stored.get(id)
        );
    }
    if lost.is_empty() && constraints_equal && status.success() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

fn source(e: &pb::StoredEvent) -> String {
    e.event
        .as_ref()
        .map(|e| e.source.clone())
        .unwrap_or_default()
}
