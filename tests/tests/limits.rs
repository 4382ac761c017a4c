//! Load limits: bounded Locate/Segment admission, client deadlines, and the
//! store's bounds on models, object types and mesh size.

use std::time::Duration;

use locus_client::{ClientError, Event, LocusClient, pb, pose_from_isometry};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use locus_tests::connect;
use nalgebra::{Isometry3, Vector3};
use sim_harness::camera::{DepthFrame, RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};
use tonic::Code;

fn frame() -> DepthFrame {
    let layout = CellLayout::paper();
    let (scene, _) = paper_cell_scene(3);
    render(&scene, &layout.camera(), &RenderOptions::default())
}

fn locate_request(frame: &DepthFrame) -> pb::LocateRequest {
    pb::LocateRequest {
        object_type: "rotorcap".into(),
        cloud: Some(pb::PointCloud {
            data: frame.to_pointcloud2_bytes(),
            point_step: 16,
            width: frame.width,
            height: frame.height,
            frame_id: "camera".into(),
        }),
        sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
        mode: pb::LocateMode::FullScene.into(),
        max_instances: 16,
        purpose: pb::LocatePurpose::Unspecified.into(),
        depth: None,
        resting: false,
    }
}

async fn register(client: &mut LocusClient, object_type: &str) -> Result<(), ClientError> {
    locus_tests::register_rotorcap(client, object_type)
        .await
        .map(drop)
}

fn code(e: ClientError) -> (Code, String) {
    match e {
        ClientError::Status(s) => (s.code(), s.message().to_owned()),
        other => panic!("expected a status, got {other}"),
    }
}

/// `n` full-scene locates of `frame` sent at once, each on its own
/// connection: how many were served, and the messages of those refused
/// (each RESOURCE_EXHAUSTED).
async fn locates_at_once(
    server: &RunningServer,
    frame: &DepthFrame,
    n: usize,
) -> (usize, Vec<String>) {
    let calls = (0..n).map(|_| {
        let url = server.url();
        let request = locate_request(frame);
        async move {
            let mut c = LocusClient::connect(url)
                .await
                .expect("the server accepts a connection");
            c.locate(request).await
        }
    });
    let results = futures::future::join_all(calls).await;
    let served = results.iter().filter(|r| r.is_ok()).count();
    let refused = results
        .into_iter()
        .filter_map(Result::err)
        .map(code)
        .map(|(c, m)| {
            assert_eq!(c, Code::ResourceExhausted, "{m}");
            m
        })
        .collect();
    (served, refused)
}

/// One slot and no queue: of several full-scene locates sent at once, the
/// ones that find the slot busy are refused at once, the others served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn locates_beyond_the_slots_and_queue_are_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_concurrent_locates: 1,
        locate_queue: 0,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    register(&mut client, "rotorcap").await.unwrap();
    let frame = frame();
    let (served, refused) = locates_at_once(&server, &frame, 6).await;
    assert!(served >= 1, "at least the first is served");
    assert!(!refused.is_empty(), "six at once cannot all get one slot");
    assert!(
        refused[0].starts_with("Locate: all 1 slots are busy and 0 calls are queued"),
        "{}",
        refused[0]
    );
    // The slot is free again once the served ones are done.
    assert!(client.locate(locate_request(&frame)).await.is_ok());
    server.stop().await.unwrap();
}

/// One slot, a queue of 16 calls but bytes for one and a half clouds: of
/// several locates sent at once, one runs, one can wait, and the others are
/// refused at once for the bytes, not the count, naming the flag.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn locates_beyond_the_queued_bytes_are_refused_at_once() {
    let frame = frame();
    let cloud_bytes = locate_request(&frame).cloud.unwrap().data.len();
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_concurrent_locates: 1,
        locate_queue: 16,
        locate_queue_bytes: cloud_bytes * 3 / 2,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    register(&mut client, "rotorcap").await.unwrap();
    let (served, refused) = locates_at_once(&server, &frame, 6).await;
    assert!(served >= 1, "at least the first is served");
    assert!(!refused.is_empty(), "six clouds at once cannot all fit");
    for m in &refused {
        assert!(
            m.starts_with("Locate: all 1 slots are busy and the queued calls hold"),
            "{m}"
        );
        assert!(m.contains("raise --locate-queue-bytes"), "{m}");
    }
    // The bytes come back once the queue drains.
    assert!(client.locate(locate_request(&frame)).await.is_ok());
    server.stop().await.unwrap();
}

/// The value of one sample line of `/metrics`, 0 when the series is absent.
async fn metric(addr: std::net::SocketAddr, series: &str) -> f64 {
    let (status, body) = locus_tests::http_get(addr, "/metrics")
        .await
        .expect("the metrics answer");
    assert_eq!(status, 200, "{body}");
    body.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or(0.0)
}

/// A server with one Locate slot, a queue of 4 and `/metrics`, the
/// rotorcap registered: its data directory (kept for the server's life),
/// the server, the metrics address and a client.
async fn one_slot_with_metrics() -> (
    tempfile::TempDir,
    RunningServer,
    std::net::SocketAddr,
    LocusClient,
) {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let server = RunningServer::start(Config {
        max_concurrent_locates: 1,
        locate_queue: 4,
        metrics_listen: Some(std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
        ..Config::for_data_dir(dir.path())
    })
    .await
    .expect("the server starts");
    let metrics = server.metrics_addr.expect("metrics are served");
    let mut client = connect(&server.url()).await;
    register(&mut client, "rotorcap")
        .await
        .expect("the rotorcap registers");
    (dir, server, metrics, client)
}

/// The request counter of Locate calls answered `code`.
fn locate_series(code: &str) -> String {
    format!(r#"locus_rpc_requests_total{{method="/locus.v1.Perception/Locate",code="{code}"}}"#)
}

/// A full-scene locate of a 720 × 540 cloud with a 50 ms deadline (it takes
/// hundreds; with 1 ms, on a loaded machine, the client's timer can fire
/// before the call reaches the server, which then has nothing to count): the
/// client gets DEADLINE_EXCEEDED, never CANCELLED "Timeout expired" (tonic's
/// timeouts, in the channel and in the server, both said so), the metrics
/// count it as DEADLINE_EXCEEDED, and the slot comes back, so the next call
/// is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_locate_past_its_deadline_is_deadline_exceeded_for_the_client_and_the_metrics() {
    let (_dir, server, metrics, mut client) = one_slot_with_metrics().await;
    let frame = frame();
    for _ in 0..3 {
        let mut request = tonic::Request::new(locate_request(&frame));
        request.set_timeout(Duration::from_millis(50));
        let e = client.perception().locate(request).await.unwrap_err();
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
        assert!(e.message().contains("deadline"), "{e:?}");
    }
    // The server counts a call when it lets go of it, which can be just
    // after the client's own timer has answered; a call the client reset
    // before the server dispatched it (a loaded machine) is never seen, so
    // at least one of the three, not all, must be counted, and none as
    // CANCELLED.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while metric(metrics, &locate_series("DEADLINE_EXCEEDED")).await < 1.0 {
        if std::time::Instant::now() >= deadline {
            let (_, body) = locus_tests::http_get(metrics, "/metrics")
                .await
                .expect("the metrics answer");
            let locate: Vec<&str> = body.lines().filter(|l| l.contains("Locate")).collect();
            panic!("no DEADLINE_EXCEEDED counted within 10 s: {locate:#?}");
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(metric(metrics, &locate_series("DEADLINE_EXCEEDED")).await <= 3.0);
    assert_eq!(metric(metrics, &locate_series("CANCELLED")).await, 0.0);
    // Queued behind the stopped search, this one is served.
    let response = client.locate(locate_request(&frame)).await.unwrap();
    assert!(!response.detections.is_empty());
    server.stop().await.unwrap();
}

/// A unary gRPC call over a bare HTTP/2 connection, with `grpc-timeout` but
/// no timer of the client's own (tonic's channel, and every gRPC library,
/// cancels the call itself at the deadline, so its caller never sees what
/// the server answered): the server's `grpc-status` and `grpc-message`.
async fn raw_unary(
    addr: std::net::SocketAddr,
    path: &str,
    message: &impl prost::Message,
    grpc_timeout: &str,
) -> (String, String) {
    use http_body_util::BodyExt as _;
    let tcp = tokio::net::TcpStream::connect(addr)
        .await
        .expect("the server accepts a connection");
    tcp.set_nodelay(true).expect("TCP_NODELAY");
    let (mut sender, connection) = hyper::client::conn::http2::handshake(
        hyper_util::rt::TokioExecutor::new(),
        hyper_util::rt::TokioIo::new(tcp),
    )
    .await
    .expect("an HTTP/2 handshake");
    tokio::spawn(connection);
    let encoded = message.encode_to_vec();
    // The gRPC frame: uncompressed, big-endian length, the message.
    let mut frame = vec![0u8];
    frame.extend_from_slice(
        &u32::try_from(encoded.len())
            .expect("a message under 4 GiB")
            .to_be_bytes(),
    );
    frame.extend_from_slice(&encoded);
    let request = http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", grpc_timeout)
        .body(http_body_util::Full::new(bytes::Bytes::from(frame)))
        .expect("a valid request");
    let response = sender
        .send_request(request)
        .await
        .expect("the server answers");
    let (parts, body) = response.into_parts();
    // A trailers-only answer has its status in the headers; else trailers.
    let trailers = body
        .collect()
        .await
        .expect("the body ends")
        .trailers()
        .cloned();
    let headers = if parts.headers.contains_key("grpc-status") {
        parts.headers
    } else {
        trailers.expect("a gRPC answer ends with trailers")
    };
    let field = |name: &str| {
        headers
            .get(name)
            .map(|v| v.to_str().expect("ASCII").to_owned())
            .unwrap_or_default()
    };
    (field("grpc-status"), field("grpc-message"))
}

/// The server's own answer at a Locate's deadline, with no client timer to
/// get there first: 30 full-scene locates (hundreds of ms each) with
/// deadlines of 1 to 20 ms, one slot, so the later ones pass their deadline
/// queued behind a stopping search. Every one is answered DEADLINE_EXCEEDED
/// (grpc-status 4) by the server, none CANCELLED "Timeout expired" (tonic's
/// own server timeout, racing ours, answered that), and the metrics count
/// exactly 30 DEADLINE_EXCEEDED and no CANCELLED: each answer is counted
/// before it is sent, so no wait is needed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_itself_answers_deadline_exceeded_at_every_locate_deadline() {
    let (_dir, server, metrics, mut client) = one_slot_with_metrics().await;
    let request = locate_request(&frame());
    const CALLS: usize = 30;
    for i in 0..CALLS {
        let timeout = ["1m", "2m", "5m", "10m", "20m"][i % 5];
        let (status, message) = raw_unary(
            server.addr,
            "/locus.v1.Perception/Locate",
            &request,
            timeout,
        )
        .await;
        assert_eq!(status, "4", "call {i} ({timeout}): {status} {message:?}");
        assert!(message.contains("deadline"), "call {i}: {message:?}");
    }
    assert_eq!(
        metric(metrics, &locate_series("DEADLINE_EXCEEDED")).await,
        CALLS as f64
    );
    assert_eq!(metric(metrics, &locate_series("CANCELLED")).await, 0.0);
    // The slot comes back: a call with no deadline is served.
    let response = client.locate(request).await.unwrap();
    assert!(!response.detections.is_empty());
    server.stop().await.unwrap();
}

/// The admission gauges on `/metrics`: (running, waiting, queued bytes).
async fn admission_gauges(addr: std::net::SocketAddr) -> (f64, f64, f64) {
    (
        metric(addr, "locus_admission_running_calls").await,
        metric(addr, "locus_admission_waiting_calls").await,
        metric(addr, "locus_admission_queued_bytes").await,
    )
}

/// One slot, three full-scene locates at once: while the first runs, a
/// scrape shows one call running and the others waiting with their clouds'
/// bytes; once all are served, every gauge is back to 0, and the limits
/// read as configured.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_admission_gauges_show_the_running_and_waiting_locates() {
    let frame = frame();
    let cloud_bytes = locate_request(&frame).cloud.unwrap().data.len() as f64;
    let (_dir, server, metrics, _client) = one_slot_with_metrics().await;
    assert_eq!(admission_gauges(metrics).await, (0.0, 0.0, 0.0));
    assert_eq!(metric(metrics, "locus_admission_slots").await, 1.0);
    assert_eq!(
        metric(metrics, "locus_admission_queue_limit_calls").await,
        4.0
    );

    let calls = tokio::spawn({
        let server_url = server.url();
        let frame = frame.clone();
        async move {
            let calls = (0..3).map(|_| {
                let url = server_url.clone();
                let request = locate_request(&frame);
                async move {
                    let mut c = LocusClient::connect(url).await.expect("connects");
                    c.locate(request).await
                }
            });
            futures::future::join_all(calls).await
        }
    });
    // Three calls on one slot: two wait while the first runs (each takes
    // hundreds of ms), so a scrape sees them waiting; the counters are read
    // one by one, so a call may pass from waiting to running between two.
    let seen = loop {
        let (running, waiting, queued) = admission_gauges(metrics).await;
        assert!(running <= 1.0 && waiting <= 2.0, "{running} {waiting}");
        assert!(queued <= 2.0 * cloud_bytes, "{queued} > 2 clouds");
        if running == 1.0 && waiting >= 1.0 && queued >= cloud_bytes {
            break (running, waiting, queued);
        }
        assert!(!calls.is_finished(), "no scrape saw a call waiting");
        tokio::time::sleep(Duration::from_millis(2)).await;
    };
    let results = calls.await.unwrap();
    assert!(
        results.iter().all(Result::is_ok),
        "{results:?} (seen {seen:?})"
    );
    assert_eq!(admission_gauges(metrics).await, (0.0, 0.0, 0.0));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn models_object_types_and_mesh_size_are_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_models: 1,
        max_object_types: 2,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    register(&mut client, "rotorcap").await.unwrap();
    // The same type again replaces its model; a second type is refused.
    register(&mut client, "rotorcap").await.unwrap();
    let (c, m) = code(register(&mut client, "gear").await.unwrap_err());
    assert_eq!(c, Code::ResourceExhausted, "{m}");
    assert!(m.contains("--max-models"), "{m}");

    // "rotorcap" is known (its model); one more type fits, a third does not.
    let event = |t: &str| {
        Event::new(
            t,
            Isometry3::new(Vector3::new(0.1, 0.2, 0.8), Vector3::zeros()),
            pb::Action::Pick,
        )
    };
    client.record_event(&event("rotorcap")).await.unwrap();
    client.record_event(&event("bracket")).await.unwrap();
    let (c, m) = code(client.record_event(&event("flange")).await.unwrap_err());
    assert_eq!(c, Code::ResourceExhausted, "{m}");
    assert!(m.contains("--max-object-types"), "{m}");
    let (c, _) = code(
        client
            .record_events(vec![event("washer")])
            .await
            .unwrap_err(),
    );
    assert_eq!(c, Code::ResourceExhausted);
    let stored = client.list_all_events(None).await.unwrap();
    assert_eq!(stored.len(), 2, "nothing of a refused type is stored");
    server.stop().await.unwrap();

    // A mesh over --max-mesh-triangles.
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_mesh_triangles: 100,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    let (c, m) = code(register(&mut client, "rotorcap").await.unwrap_err());
    assert_eq!(c, Code::ResourceExhausted, "{m}");
    assert!(
        m.starts_with("locus.v1.RegisterModelRequest.mesh") && m.contains("100"),
        "{m}"
    );
    assert!(client.list_models().await.unwrap().is_empty());
    server.stop().await.unwrap();
}

/// A failure report at the origin for `object_type`.
fn failure(object_type: &str) -> pb::ReportOutcomeRequest {
    pb::ReportOutcomeRequest {
        object_type: object_type.into(),
        pose: Some(pose_from_isometry(&Isometry3::translation(0.1, 0.2, 0.8))),
        outcome: pb::Outcome::Failure.into(),
        ..Default::default()
    }
}

/// ConfigureObject, DeclareConstraint and failure reports make a type known
/// just as events do, so they count against --max-object-types; ForgetObject
/// on a type that has only blacklist entries deletes them and frees its
/// place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn settings_declarations_and_failure_reports_count_as_object_types() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_object_types: 2,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    client.configure_object("bracket", 0.05).await.unwrap();
    client.report_outcome(failure("ghost")).await.unwrap();
    // Known types pass: a setting on the blacklisted type, another failure.
    client.configure_object("ghost", 0.05).await.unwrap();
    client.report_outcome(failure("bracket")).await.unwrap();

    let refused = |(c, m): (Code, String)| {
        assert_eq!(c, Code::ResourceExhausted, "{m}");
        assert!(m.contains("--max-object-types"), "{m}");
    };
    refused(code(
        client.configure_object("flange", 0.05).await.unwrap_err(),
    ));
    refused(code(
        client.report_outcome(failure("flange")).await.unwrap_err(),
    ));
    let point = pb::Constraint {
        object_type: "flange".into(),
        kind: pb::ConstraintKind::Point.into(),
        geometry: Some(pb::constraint::Geometry::Point(pb::PointGeometry {
            center: Some(pb::Vec3 {
                x: 0.1,
                y: 0.2,
                z: 0.8,
            }),
        })),
        ..pb::Constraint::default()
    };
    refused(code(
        client.declare_constraint(point.clone()).await.unwrap_err(),
    ));
    let configs = client.list_object_configs().await.unwrap();
    assert_eq!(configs.len(), 2, "{configs:?}");

    // Forgetting "ghost" (a setting and a blacklist entry) frees a place.
    let forgotten = client.forget_object("ghost").await.unwrap();
    assert_eq!(forgotten.blacklist_entries_removed, 1);
    let again = client.forget_object("ghost").await.unwrap_err();
    assert_eq!(code(again).0, Code::NotFound);
    client.declare_constraint(point).await.unwrap();
    server.stop().await.unwrap();

    // A type with nothing but a blacklist entry is forgotten, not NOT_FOUND.
    let dir = tempfile::tempdir().unwrap();
    let server = locus_tests::start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    client.report_outcome(failure("ghost")).await.unwrap();
    client.report_outcome(failure("ghost")).await.unwrap();
    let forgotten = client.forget_object("ghost").await.unwrap();
    assert_eq!(
        (
            forgotten.events_removed,
            forgotten.blacklist_entries_removed
        ),
        (0, 2)
    );
    assert_eq!(
        code(client.forget_object("ghost").await.unwrap_err()).0,
        Code::NotFound
    );
    server.stop().await.unwrap();
}
