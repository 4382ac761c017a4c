//! How fast the web view's page loads with 10 object types and 10 000 events
//! (issue 15 target: under 1 s).
//!
//! `cargo bench -p locus-tests --bench web_view_load [-- RUNS]`
//!
//! It starts a server in this process with `--http-listen`, records 1 000
//! events for each of 10 types (picks along a belt, places into a 3 × 4
//! fixture), registers the rotorcap for one of them and runs one Locate on
//! the paper's cell (so the page has a picture), then:
//! - times `GET /api/state` (what the page polls) over plain HTTP;
//! - loads the page in headless Chromium RUNS times and reads the
//!   `data-load-ms` the page writes on `<body>` once its first render is done
//!   (`performance.now()`: from navigation start, through fetching the state
//!   and the picture, to the DOM built), and Chromium's whole run time.

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use locus_client::{ClientOptions, Event, LocusClient, pb, pose_from_isometry};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use locus_tests::browser;
use nalgebra::{Isometry3, Vector3};
use sim_harness::camera::{RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};

const TYPES: usize = 10;
const EVENTS_PER_TYPE: usize = 1000;

fn get(addr: SocketAddr, path: &str) -> (Duration, usize) {
    let started = Instant::now();
    let mut s = std::net::TcpStream::connect(addr).expect("connects");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("sent");
    let mut body = Vec::new();
    s.read_to_end(&mut body).expect("a response");
    assert!(
        body.starts_with(b"HTTP/1.1 200"),
        "{path}: {:?}",
        String::from_utf8_lossy(&body[..body.len().min(200)])
    );
    (started.elapsed(), body.len())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn events_of(k: usize) -> Vec<Event> {
    let name = format!("part-{k}");
    let y0 = k as f64 * 0.6;
    (0..EVENTS_PER_TYPE)
        .map(|i| {
            if i % 5 < 3 {
                // A belt along x at y0.
                let x = (i * 7919 % 1000) as f64 / 1000.0;
                let yaw = (i % 13) as f64 * 0.45;
                let pose = Isometry3::new(Vector3::new(x, y0, 0.8), Vector3::new(0.0, 0.0, yaw));
                Event::new(&name, pose, pb::Action::Pick)
            } else {
                let slot = (i / 5 * 2 + i % 5 - 3) % 12;
                let pose = Isometry3::new(
                    Vector3::new(
                        1.5 + 0.1 * (slot % 4) as f64,
                        y0 + 0.1 * (slot / 4) as f64,
                        0.75,
                    ),
                    Vector3::zeros(),
                );
                Event::new(&name, pose, pb::Action::Place)
            }
        })
        .collect()
}

fn main() {
    let runs: usize = locus_tests::bench_args()
        .first()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let Some(chromium) = browser::chromium() else {
        eprintln!("no chromium on the PATH (apt-get install chromium)");
        std::process::exit(2);
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let (server, web) = runtime.block_on(async {
        let server = RunningServer::start(Config {
            http_listen: Some(SocketAddr::from(([127, 0, 0, 1], 0))),
            ..Config::for_data_dir(dir.path())
        })
        .await
        .expect("server starts");
        let web = server.web_addr.expect("web view");
        let mut client = LocusClient::connect_with(server.url(), &ClientOptions::default())
            .await
            .expect("connects");
        for k in 0..TYPES {
            for chunk in events_of(k).chunks(500) {
                client
                    .record_events(chunk.to_vec())
                    .await
                    .expect("recorded");
            }
        }
        // The paper's cell under part-0's name, for one Locate and its picture.
        locus_tests::register_rotorcap(&mut client, "part-0")
            .await
            .expect("model");
        let layout = CellLayout::paper();
        let (scene, _) = paper_cell_scene(5);
        let frame = render(&scene, &layout.camera(), &RenderOptions::ideal());
        let _ = client
            .locate(pb::LocateRequest {
                object_type: "part-0".into(),
                cloud: Some(pb::PointCloud {
                    data: frame.to_pointcloud2_bytes(),
                    point_step: 16,
                    width: frame.width,
                    height: frame.height,
                    frame_id: "camera".into(),
                }),
                sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
                mode: pb::LocateMode::FullScene.into(),
                max_instances: 0,
                purpose: pb::LocatePurpose::Inspect.into(),
                resting: false,
                depth: None,
            })
            .await
            .expect("located");
        let constraints = client
            .list_constraints(None, pb::ConstraintKind::Unspecified, false)
            .await
            .expect("constraints");
        println!(
            "{TYPES} object types, {} events, {} constraints, 1 locate",
            TYPES * EVENTS_PER_TYPE,
            constraints.len()
        );
        (server, web)
    });
    let mut state_ms = Vec::new();
    let mut state_bytes = 0;
    let mut picture_bytes = 0;
    for _ in 0..20 {
        let (t, n) = get(web, "/api/state");
        state_ms.push(t.as_secs_f64() * 1e3);
        state_bytes = n;
        picture_bytes = get(web, "/api/picture").1;
    }
    // Every type has its dots, the first recorded as the last.
    let state = runtime
        .block_on(locus_tests::http_get(web, "/api/state"))
        .expect("the state");
    let state: serde_json::Value = serde_json::from_str(&state.1).expect("JSON");
    let dots: Vec<usize> = state["types"]
        .as_array()
        .expect("types")
        .iter()
        .map(|t| t["events"].as_array().map_or(0, Vec::len))
        .collect();
    assert_eq!(
        dots,
        vec![locus_server::web::EVENTS_PER_TYPE.min(EVENTS_PER_TYPE); TYPES],
        "dots per type"
    );
    println!(
        "GET /api/state: median {:.1} ms over 20, {} kB; /api/picture {} kB",
        median(state_ms),
        state_bytes / 1000,
        picture_bytes / 1000
    );
    let url = format!("http://{web}/?poll_ms=600000");
    let mut load_ms = Vec::new();
    let mut wall_ms = Vec::new();
    for _ in 0..runs {
        let started = Instant::now();
        let dom = browser::dump_dom(&chromium, &url, 10_000);
        wall_ms.push(started.elapsed().as_secs_f64() * 1e3);
        let load: f64 = browser::attribute(&dom, "data-load-ms=", "data-load-ms")
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no data-load-ms: the page did not render"));
        load_ms.push(load);
        let body = &dom[dom.find("<body").unwrap_or(0)..dom.find("<script>").unwrap_or(dom.len())];
        assert_eq!(browser::count(body, r#"<section class="type""#), TYPES);
    }
    println!(
        "page load to first full render (performance.now()): median {:.0} ms, max {:.0} ms over {runs}; chromium run {:.0} ms median (start to exit)",
        median(load_ms.clone()),
        load_ms.iter().copied().fold(0.0, f64::max),
        median(wall_ms)
    );
    runtime.block_on(server.stop()).expect("stops");
}
