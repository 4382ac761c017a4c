//! Durable `RecordEvent` throughput and latency against a no-op RPC (`Ping`)
//! on the same server, for 1, 8 and 64 concurrent clients.
//!
//! `cargo bench -p locus-tests --bench record_throughput [-- SECONDS [URL]]`
//!
//! Without a URL it starts a server in this process on a temporary store.
//! Each client is its own HTTP/2 connection doing one request at a time.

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

fn main() {
    let args = locus_tests::bench_args();
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let url = args.get(1).cloned();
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
            "{:<12} {:>8} {:>12} {:>10} {:>10} {:>10}",
            "rpc", "clients", "req/s", "p50 µs", "p99 µs", "max µs"
        );
        for clients in [1, 8, 64] {
            for (name, rpc) in [("RecordEvent", Rpc::Record), ("Ping", Rpc::Ping)] {
                let (n, h) = run(&url, rpc, clients, seconds).await;
                println!(
                    "{name:<12} {clients:>8} {:>12.0} {:>10} {:>10} {:>10}",
                    n as f64 / seconds,
                    h.value_at_quantile(0.5),
                    h.value_at_quantile(0.99),
                    h.max()
                );
            }
        }
        if let Some(server) = server {
            server.stop().await.expect("stops");
        }
    });
}
