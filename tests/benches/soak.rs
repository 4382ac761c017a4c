//! Soak: `locus-sim load`'s mixed load (RecordEvent, Locate, ReportOutcome,
//! WatchConstraints) from simulated cells against a `locus-server` process,
//! in three equal phases with a SIGTERM and a restart on the same data
//! directory between them. Prints RSS and disk over time, each phase's
//! latency table (p50/p95/p99 per RPC, errors), and after each restart
//! whether every event acknowledged so far is there.
//!
//! `cargo bench -p locus-tests --bench soak [-- SECONDS [CELLS [SAMPLE_S]]]`
//! (defaults 1800 s in all, 16 cells, a sample every 30 s). Not run in CI.

use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use locus_client::LocusClient;
use sim_harness::load::{LoadConfig, run_load};

const SERVER: &str = env!("CARGO_BIN_EXE_locus-server-under-test");
const OBJECT_TYPE: &str = "rotorcap-soak";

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

/// Samples RSS and disk every `every` until `stop`; returns the samples
/// (seconds since `t0`, RSS MB, disk MB), printing each.
fn sample(
    pid: u32,
    dir: std::path::PathBuf,
    phase: usize,
    t0: Instant,
    every: Duration,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Vec<(f64, f64, f64)>> {
    std::thread::spawn(move || {
        let mut out = Vec::new();
        let mut next = Instant::now();
        while !stop.load(Ordering::Acquire) {
            if Instant::now() >= next {
                let s = (t0.elapsed().as_secs_f64(), rss_mb(pid), disk_mb(&dir));
                println!(
                    "  t {:>7.0} s  phase {phase}  RSS {:>7.1} MB  disk {:>7.1} MB",
                    s.0, s.1, s.2
                );
                out.push(s);
                next += every;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        out
    })
}

/// The ids of the soak type's stored events.
async fn stored_ids(url: &str) -> HashSet<u64> {
    let mut client = LocusClient::connect(url).await.expect("connects");
    client
        .list_all_events(Some(OBJECT_TYPE))
        .await
        .expect("ListEvents")
        .into_iter()
        .map(|e| e.event_id)
        .collect()
}

fn main() {
    let args = locus_tests::bench_args();
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(1800.0);
    let cells: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(16);
    let every = Duration::from_secs_f64(
        args.get(2)
            .and_then(|s| s.parse().ok())
            .unwrap_or(30.0_f64)
            .max(1.0),
    );
    let phases = 3;
    let dir = tempfile::tempdir().expect("temp dir");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    println!(
        "soak: {seconds:.0} s in {phases} phases, {cells} cells, SIGTERM + restart between phases"
    );
    let t0 = Instant::now();
    let mut acknowledged: HashSet<u64> = HashSet::new();
    let mut all_samples = Vec::new();
    let mut missing_total = 0usize;
    for phase in 1..=phases {
        let started = Instant::now();
        let process = locus_tests::ServerProcess::start(SERVER, dir.path());
        let url = process.url();
        let pid = process.child.id();
        println!(
            "phase {phase}: server pid {pid} serving after {:.2} s",
            started.elapsed().as_secs_f64()
        );
        if phase > 1 {
            let stored = runtime.block_on(stored_ids(&url));
            let missing = acknowledged.difference(&stored).count();
            missing_total += missing;
            println!(
                "after restart {}: {} acknowledged so far, {} stored, {missing} missing",
                phase - 1,
                acknowledged.len(),
                stored.len()
            );
        }
        let stop = Arc::new(AtomicBool::new(false));
        let sampler = sample(
            pid,
            dir.path().to_path_buf(),
            phase,
            t0,
            every,
            Arc::clone(&stop),
        );
        let config = LoadConfig {
            cells,
            requests: u64::MAX,
            seconds: seconds / phases as f64,
            events_per_locate: 20,
            width: 640,
            height: 480,
            object_type: Some(OBJECT_TYPE.into()),
            keep: true,
        };
        let report = runtime
            .block_on(run_load(&url, &config))
            .expect("load runs");
        acknowledged.extend(&report.acknowledged);
        println!(
            "  end of phase {phase}: RSS {:.1} MB, disk {:.1} MB",
            rss_mb(pid),
            disk_mb(dir.path())
        );
        print!("{}", report.report());
        let signalled = Instant::now();
        let status = process.terminate();
        stop.store(true, Ordering::Release);
        let samples = sampler.join().expect("sampler");
        println!(
            "phase {phase}: SIGTERM -> exit {status} in {:.2} s",
            signalled.elapsed().as_secs_f64()
        );
        assert!(status.success(), "server exits 0: {status:?}");
        // RSS after the phase's first fifth (warm-up): spread.
        let warm: Vec<f64> = samples
            .iter()
            .skip((samples.len() / 5).max(1))
            .map(|s| s.1)
            .collect();
        if let (Some(lo), Some(hi)) = (
            warm.iter().copied().reduce(f64::min),
            warm.iter().copied().reduce(f64::max),
        ) {
            println!(
                "phase {phase}: RSS after warm-up {lo:.1}..{hi:.1} MB ({:+.1} %)",
                (hi - lo) / lo * 100.0
            );
        }
        all_samples.extend(samples);
    }
    // The last check: a final restart.
    let process = locus_tests::ServerProcess::start(SERVER, dir.path());
    let stored = runtime.block_on(stored_ids(&process.url()));
    let missing = acknowledged.difference(&stored).count();
    missing_total += missing;
    println!(
        "after the last restart: {} acknowledged in all, {} stored, {missing} missing",
        acknowledged.len(),
        stored.len()
    );
    let status = process.terminate();
    assert!(status.success(), "server exits 0: {status:?}");
    println!(
        "soak done in {:.0} s; disk at the end {:.1} MB",
        t0.elapsed().as_secs_f64(),
        disk_mb(dir.path())
    );
    assert_eq!(
        missing_total, 0,
        "acknowledged events missing after a restart"
    );
}
