//! Full-scene Locate round trips with the frame sent as a cloud (16-byte
//! points: x, y, z, rgb) and as a depth image (16UC1, 2 bytes a pixel, with
//! the camera's intrinsics, which the server unprojects), at 0.22, 0.88, 1.99
//! and 5.0 M pixels (issue 15.6).
//!
//! `cargo bench -p locus-tests --bench depth_rtt [-- RUNS [URL]]`
//!
//! The paper's cell (8 rotorcaps on the belt, the structured-light sensor)
//! rendered at 544×408, 1088×816, 1632×1224 and 2448×2048 (the Zivid 2+),
//! the same 57° field of view; per size one warm-up of each, then RUNS
//! round trips of each, alternating; medians. Without a URL it starts a
//! server in this process on a temporary store.

use std::time::Instant;

use locus_client::{LocusClient, pb, pose_from_isometry};
use sim_harness::camera::{RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};
use sim_harness::sim::depth_image;

const SIZES: [(u32, u32); 4] = [(544, 408), (1088, 816), (1632, 1224), (2448, 2048)];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args = locus_tests::bench_args();
    let runs: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(5);
    let url = args.get(1).cloned();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let dir = tempfile::tempdir().expect("temp dir");
        let (url, server) = locus_tests::bench_server(url, dir.path()).await;
        let mut client = LocusClient::connect(url.clone()).await.expect("connects");
        let object_type = format!("rotorcap-depth-rtt-{}", std::process::id());
        locus_tests::register_rotorcap(&mut client, &object_type)
            .await
            .expect("the rotorcap registers");
        let layout = CellLayout::paper();
        let (scene, _) = paper_cell_scene(1);
        println!(
            "server {url}, {runs} runs per size and form, {} cores",
            std::thread::available_parallelism().map_or(0, |n| n.get())
        );
        println!("| pixels | cloud MB | depth MB | cloud RTT ms | depth RTT ms | server total ms (cloud / depth) | detections (cloud / depth) |");
        println!("|---|---|---|---|---|---|---|");
        for (w, h) in SIZES {
            let camera = layout.camera_sized(w, h);
            let frame = render(&scene, &camera, &RenderOptions::default());
            let request = |cloud: Option<pb::PointCloud>, depth: Option<pb::DepthImage>| {
                pb::LocateRequest {
                    object_type: object_type.clone(),
                    cloud,
                    sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
                    mode: pb::LocateMode::FullScene.into(),
                    max_instances: 0,
                    purpose: pb::LocatePurpose::Inspect.into(),
                    resting: false,
                    depth,
                }
            };
            let cloud = pb::PointCloud {
                data: frame.to_pointcloud2_bytes(),
                point_step: 16,
                width: frame.width,
                height: frame.height,
                frame_id: "camera".into(),
            };
            let depth = depth_image(&frame, &camera.intrinsics);
            let (cloud_mb, depth_mb) = (cloud.data.len() as f64 / 1e6, depth.data.len() as f64 / 1e6);
            let mut rtt = [Vec::new(), Vec::new()];
            let mut total = [Vec::new(), Vec::new()];
            let mut found = [0, 0];
            for i in 0..=runs {
                for (form, req) in [
                    request(Some(cloud.clone()), None),
                    request(None, Some(depth.clone())),
                ]
                .into_iter()
                .enumerate()
                {
                    let started = Instant::now();
                    let r = client.locate(req).await.expect("located");
                    let ms = started.elapsed().as_secs_f64() * 1e3;
                    if i > 0 {
                        rtt[form].push(ms);
                        total[form].push(r.timings.map_or(0.0, |t| t.total_ms));
                    }
                    found[form] = r.detections.len();
                }
            }
            let [rc, rd] = rtt;
            let [tc, td] = total;
            println!(
                "| {w}×{h} ({:.2} M) | {cloud_mb:.1} | {depth_mb:.1} | {:.0} | {:.0} | {:.0} / {:.0} | {} / {} |",
                f64::from(w * h) / 1e6,
                median(rc),
                median(rd),
                median(tc),
                median(td),
                found[0],
                found[1],
            );
        }
        if let Some(server) = server {
            server.stop().await.expect("stops");
        }
    });
}
