//! Durable `RecordEvent` throughput and latency against a no-op RPC (`Ping`)
//! on the same server, for 1, 8 and 64 concurrent clients.
//!
//! `cargo bench -p locus-tests --bench record_throughput [-- SECONDS [URL]
//! [--rpc=record|ping] [--clients=N]]`
//!
//! Without a URL it starts a server in this process on a temporary store.
//! Each client is its own HTTP/2 connection doing one request at a time.
//! `--rpc` and `--clients` run one row only (for a profiler). The `cpu µs`
//! column is the whole process's CPU time (user + system, client and
//! in-process server alike) per request: unlike req/s it does not depend on
//! what else the machine runs.

use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use locus_client::LocusClient;
use locus_tests::sample_event;

#[derive(Clone, Copy)]
enum Rpc {
    Record,
    Ping,
}

async fn run(url: &str, rpc: Rpc, clients: usize, seconds: f64) -> (u64, Histogram<u64>) {
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for c in 0..clients {
        let url = url.to_owned();
        tasks.push(tokio::spawn(async move {
            let mut client = LocusClient::connect(url).await.expect("connects");
            let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).expect("histogram");
            let mut i = 0;
            while Instant::now() < deadline {
                let start = Instant::now();
                match rpc {
                    Rpc::Record => {
                        client
                            .record_event(&sample_event(c, i))
                            .await
                            .expect("record");
                    }
                    Rpc::Ping => {
                        client.ping().await.expect("ping");
                    }
                }
                let _ = hist.record(start.elapsed().as_micros().max(1) as u64);
                i += 1;
            }
            hist
        }));
    }
    let mut total = Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).expect("histogram");
    for t in tasks {
        total
            .add(t.await.expect("client task"))
            .expect("same bounds");
    }
    (total.len(), total)
}

/// CPU time of this process so far (user + system), in seconds, from
/// `/proc/self/stat` (clock ticks: 10 ms).
fn process_cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name (which may hold spaces), from the third.
    let Some(rest) = stat.rsplit_once(')').map(|(_, rest)| rest) else {
        return f64::NAN;
    };
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|f| f.parse::<f64>().ok());
    // utime and stime are fields 14 and 15, i.e. 11 and 12 after the name.
    match (ticks(11), ticks(12)) {
        (Some(user), Some(system)) => (user + system) / 100.0,
        _ => f64::NAN,
    }
}

fn main() {
    let all = locus_tests::bench_args();
    let flag = |name: &str| {
        all.iter()
            .find_map(|a| a.strip_prefix(name)?.strip_prefix('=').map(str::to_owned))
    };
    let only_rpc = flag("--rpc");
    let only_clients: Option<usize> = flag("--clients").and_then(|c| c.parse().ok());
    let args: Vec<&String> = all.iter().filter(|a| !a.starts_with("--")).collect();
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let url = args.get(1).map(|s| (*s).clone());
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let dir = tempfile::tempdir().expect("temp dir");
        let (url, server) = locus_tests::bench_server(url, dir.path()).await;
        println!(
            "server {url}, {seconds} s per row, {} cores",
            std::thread::available_parallelism().map_or(0, |n| n.get())
        );
        println!(
            "{:<12} {:>8} {:>12} {:>10} {:>10} {:>10} {:>8}",
            "rpc", "clients", "req/s", "p50 µs", "p99 µs", "max µs", "cpu µs"
        );
        let counts = only_clients.map_or_else(|| vec![1, 8, 64], |only| vec![only]);
        for clients in counts {
            for (name, key, rpc) in [
                ("RecordEvent", "record", Rpc::Record),
                ("Ping", "ping", Rpc::Ping),
            ] {
                if only_rpc.as_deref().is_some_and(|only| only != key) {
                    continue;
                }
                let cpu = process_cpu_seconds();
                let (n, h) = run(&url, rpc, clients, seconds).await;
                let cpu = process_cpu_seconds() - cpu;
                println!(
                    "{name:<12} {clients:>8} {:>12.0} {:>10} {:>10} {:>10} {:>8.1}",
                    n as f64 / seconds,
                    h.value_at_quantile(0.5),
                    h.value_at_quantile(0.99),
                    h.max(),
                    cpu * 1e6 / n.max(1) as f64
                );
            }
        }
        if let Some(server) = server {
            server.stop().await.expect("stops");
        }
    });
}
