//! Prometheus metrics end to end: RPC counts by method and status code,
//! latency, locate timings and the store gauges, scraped over HTTP.

use std::collections::HashMap;
use std::net::SocketAddr;

use locus_client::{ClientError, Event, pb};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use locus_tests::{ServerProcess, connect, http_get, sample_event};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

const SERVER: &str = env!("CARGO_BIN_EXE_locus-server-under-test");

/// Scrapes `/metrics` and parses every sample line into `series → value`,
/// the series spelled as in the text (`name{label="v",…}`).
async fn scrape(addr: SocketAddr) -> HashMap<String, f64> {
    let (status, body) = http_get(addr, "/metrics").await.expect("scrape answers");
    assert_eq!(status, 200, "{body}");
    assert!(
        body.ends_with("# EOF\n"),
        "OpenMetrics text ends with # EOF"
    );
    body.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (series, value) = l.rsplit_once(' ').expect("sample line has a value");
            (series.to_owned(), value.parse().expect("value is a number"))
        })
        .collect()
}

fn get(samples: &HashMap<String, f64>, series: &str) -> f64 {
    *samples
        .get(series)
        .unwrap_or_else(|| panic!("{series} missing; have {:#?}", sorted(samples)))
}

fn sorted(samples: &HashMap<String, f64>) -> Vec<(&String, &f64)> {
    let mut v: Vec<_> = samples.iter().collect();
    v.sort_by(|a, b| a.0.cmp(b.0));
    v
}

fn requests(method: &str, code: &str) -> String {
    format!(r#"locus_rpc_requests_total{{method="/locus.v1.{method}",code="{code}"}}"#)
}

/// A 24 × 24 grid of points on a plane 1 m in front of the sensor: a cheap
/// cloud for a full-scene Locate.
fn flat_cloud() -> pb::PointCloud {
    let points: Vec<[f32; 3]> = (0..24 * 24)
        .map(|i| {
            let (u, v) = ((i % 24) as f32, (i / 24) as f32);
            [(u - 12.0) * 0.01, (v - 12.0) * 0.01, 1.0]
        })
        .collect();
    locus_client::point_cloud(&points, 24 * 24, 1, "camera")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rpcs_codes_locates_and_the_store_are_counted() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        metrics_listen: Some(SocketAddr::from(([127, 0, 0, 1], 0))),
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let metrics = server.metrics_addr.expect("metrics are served");
    let mut client = connect(&server.url()).await;

    for _ in 0..2 {
        client.ping().await.unwrap();
    }
    for i in 0..3 {
        client.record_event(&sample_event(0, i)).await.unwrap();
    }
    // A stream of two events counts once.
    client
        .record_events(vec![sample_event(1, 0), sample_event(1, 1)])
        .await
        .unwrap();
    // |q| = 2: INVALID_ARGUMENT, from the handler before any answer (the
    // status travels in the headers).
    let mut bad = Event::new(
        "part-0",
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::new_unchecked(Quaternion::new(2.0, 0.0, 0.0, 0.0)),
        ),
        pb::Action::Pick,
    );
    bad.source = "test".into();
    let err = client.record_event(&bad).await.unwrap_err();
    assert!(
        matches!(&err, ClientError::Status(s) if s.code() == tonic::Code::InvalidArgument),
        "{err}"
    );
    // A declared point, for the constraint gauge.
    client
        .declare_constraint(pb::Constraint {
            object_type: "part-0".into(),
            kind: pb::ConstraintKind::Point.into(),
            geometry: Some(pb::constraint::Geometry::Point(pb::PointGeometry {
                center: Some(pb::Vec3 {
                    x: 0.4,
                    y: 0.0,
                    z: 0.8,
                }),
            })),
            ..Default::default()
        })
        .await
        .unwrap();
    // One full-scene Locate on a small cloud.
    locus_tests::register_rotorcap(&mut client, "rotorcap")
        .await
        .unwrap();
    let cloud = flat_cloud();
    let points_in = (cloud.data.len() / 12) as f64;
    let located = client
        .locate(pb::LocateRequest {
            object_type: "rotorcap".into(),
            cloud: Some(cloud),
            sensor_pose: Some(locus_client::pose_from_isometry(&Isometry3::identity())),
            mode: pb::LocateMode::FullScene.into(),
            max_instances: 1,
            purpose: pb::LocatePurpose::Unspecified.into(),
            depth: None,
            resting: false,
        })
        .await
        .unwrap();
    assert_eq!(located.path, pb::LocatePath::FullScene as i32);

    let samples = scrape(metrics).await;
    assert_eq!(get(&samples, &requests("Context/Ping", "OK")), 2.0);
    assert_eq!(get(&samples, &requests("Context/RecordEvent", "OK")), 3.0);
    assert_eq!(get(&samples, &requests("Context/RecordEvents", "OK")), 1.0);
    assert_eq!(
        get(
            &samples,
            &requests("Context/RecordEvent", "INVALID_ARGUMENT")
        ),
        1.0
    );
    assert_eq!(
        get(&samples, &requests("Context/DeclareConstraint", "OK")),
        1.0
    );
    assert_eq!(get(&samples, &requests("Perception/Locate", "OK")), 1.0);
    // Latency: one observation per RPC, errors included.
    assert_eq!(
        get(
            &samples,
            r#"locus_rpc_duration_seconds_count{method="/locus.v1.Context/RecordEvent"}"#
        ),
        4.0
    );
    assert!(
        get(
            &samples,
            r#"locus_rpc_duration_seconds_sum{method="/locus.v1.Context/RecordEvent"}"#
        ) > 0.0
    );
    // The store gauges, read at scrape time.
    assert_eq!(get(&samples, "locus_events_stored"), 5.0);
    assert!(get(&samples, "locus_store_size_bytes") > 0.0);
    assert_eq!(
        get(
            &samples,
            r#"locus_constraints{kind="point",origin="declared"}"#
        ),
        1.0
    );
    assert_eq!(
        get(
            &samples,
            r#"locus_constraints{kind="fixture",origin="learned"}"#
        ),
        0.0
    );
    // The Locate's timings and crop ratio (the full scene: ratio 1).
    assert_eq!(
        get(
            &samples,
            r#"locus_locate_total_seconds_count{path="full_scene"}"#
        ),
        1.0
    );
    let total = get(
        &samples,
        r#"locus_locate_total_seconds_sum{path="full_scene"}"#,
    );
    assert!(total > 0.0 && total < 60.0, "{total}");
    assert_eq!(
        get(
            &samples,
            r#"locus_locate_crop_ratio_sum{path="full_scene"}"#
        ),
        get(
            &samples,
            r#"locus_locate_crop_ratio_count{path="full_scene"}"#
        ),
        "the full scene searches every point of {points_in}"
    );
    assert!(!samples.contains_key(r#"locus_locate_total_seconds_count{path="constraint"}"#));

    // Scraping is not an RPC, and the counters only grow.
    client.ping().await.unwrap();
    let again = scrape(metrics).await;
    assert_eq!(get(&again, &requests("Context/Ping", "OK")), 3.0);
    assert_eq!(get(&again, &requests("Context/RecordEvent", "OK")), 3.0);

    // Anything but /metrics is 404.
    let (status, _) = http_get(metrics, "/").await.unwrap();
    assert_eq!(status, 404);

    server.stop().await.unwrap();
    // Stopped with the server.
    assert!(tokio::net::TcpStream::connect(metrics).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_flag_turns_metrics_on_and_they_are_off_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let off = ServerProcess::start(SERVER, dir.path());
    assert_eq!(
        off.metrics_addr, None,
        "no metrics address without the flag"
    );
    let mut client = connect(&off.url()).await;
    client.ping().await.unwrap();
    // The gRPC port does not answer /metrics either (it speaks HTTP/2 only).
    let plain = http_get(off.addr, "/metrics").await;
    assert!(
        !matches!(plain, Ok((200, _))),
        "the gRPC port must not serve metrics: {plain:?}"
    );
    assert!(off.terminate().success());

    let on =
        ServerProcess::start_with_args(SERVER, dir.path(), &["--metrics-listen", "127.0.0.1:0"]);
    let metrics = on
        .metrics_addr
        .expect("the serving line names the metrics address");
    let mut client = connect(&on.url()).await;
    client.ping().await.unwrap();
    let samples = scrape(metrics).await;
    assert_eq!(get(&samples, &requests("Context/Ping", "OK")), 1.0);
    assert_eq!(get(&samples, "locus_events_stored"), 0.0);
    assert!(on.terminate().success());
}
