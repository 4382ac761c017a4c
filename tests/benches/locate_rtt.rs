//! The transport cost of a `Locate`: round trips of a full 640×480 cloud
//! (307 200 points × 16 bytes, 4.9 MB) that the server decodes and validates
//! and then answers NOT_FOUND (no model for the type), so no search runs.
//! What remains is what every real Locate pays on top of its search.
//!
//! `cargo bench -p locus-tests --bench locate_rtt [-- CALLS [URL]]`
//!
//! Without a URL it starts a server in this process on a temporary store.

use std::time::Instant;

use hdrhistogram::Histogram;
use locus_client::LocusClient;
use locus_proto::{pose_from_isometry, v1 as pb};
use nalgebra::Isometry3;

const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
const POINT_STEP: u32 = 16;

fn request(data: &[u8]) -> pb::LocateRequest {
    pb::LocateRequest {
        object_type: "no-such-part".into(),
        cloud: Some(pb::PointCloud {
            data: data.to_vec(),
            point_step: POINT_STEP,
            width: WIDTH,
            height: HEIGHT,
            frame_id: "camera".into(),
        }),
        sensor_pose: Some(pose_from_isometry(&Isometry3::translation(0.0, 0.0, 1.0))),
        mode: pb::LocateMode::Auto.into(),
        max_instances: 0,
        purpose: pb::LocatePurpose::Unspecified.into(),
        depth: None,
        resting: false,
    }
}

fn main() {
    let args = locus_tests::bench_args();
    let calls: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(200);
    let url = args.get(1).cloned();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let dir = tempfile::tempdir().expect("temp dir");
        let (url, server) = locus_tests::bench_server(url, dir.path()).await;
        let mut client = LocusClient::connect(url.clone()).await.expect("connects");
        // Points 1 m in front of the camera (the content does not matter).
        let point: Vec<u8> = [0.0f32, 0.0, 1.0, 0.0]
            .iter()
            .flat_map(|c| c.to_le_bytes())
            .collect();
        let data = point.repeat((WIDTH * HEIGHT) as usize);
        let first = client.locate(request(&data)).await;
        let code = first.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(code.contains("NOT_FOUND"), "expected NOT_FOUND, got {code}");
        let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).expect("histogram");
        for _ in 0..calls {
            let req = request(&data);
            let start = Instant::now();
            let _ = client.locate(req).await;
            let _ = hist.record(start.elapsed().as_micros().max(1) as u64);
        }
        println!(
            "server {url}, {calls} calls of {} bytes, {} cores",
            data.len(),
            std::thread::available_parallelism().map_or(0, |n| n.get())
        );
        println!(
            "Locate round trip, no search: p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, min {:.2} ms, max {:.2} ms",
            hist.value_at_quantile(0.5) as f64 / 1e3,
            hist.value_at_quantile(0.9) as f64 / 1e3,
            hist.value_at_quantile(0.99) as f64 / 1e3,
            hist.min() as f64 / 1e3,
            hist.max() as f64 / 1e3,
        );
        if let Some(server) = server {
            server.stop().await.expect("stops");
        }
    });
}
