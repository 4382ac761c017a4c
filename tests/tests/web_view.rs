//! The live web view in a real browser: headless Chromium (Debian's
//! `chromium`) loads the page from a server that has learned a belt and a
//! fixture and run one Locate, and the test reads the DOM the page's
//! scripts built: one shape per constraint, the fixture's slots, the last
//! Locate's row and its picture. It also saves a screenshot
//! (`$CARGO_TARGET_TMPDIR/web-view.png`).
//!
//! Without Chromium the test is skipped, unless `LOCUS_REQUIRE_BROWSER=1`
//! (`.ci/run` installs Chromium and sets it).

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::time::Duration;

use locus_client::{ClientOptions, Event, LocusClient, pb, pose_from_isometry};
use locus_server::config::{AccessConfig, Config};
use locus_server::service::RunningServer;
use locus_tests::browser;
use sim_harness::camera::{RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};

const TYPE: &str = "rotorcap";
const TOKEN: &str = "web-view-token";

/// The status code of a plain `GET path` on `addr`.
fn http_status(addr: SocketAddr, path: &str) -> u16 {
    let mut s = std::net::TcpStream::connect(addr).expect("connects");
    s.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("a timeout");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("sent");
    let mut response = String::new();
    s.read_to_string(&mut response).expect("a response");
    response
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {response:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_shows_the_belt_the_fixture_and_the_last_locate_in_a_browser() {
    let Some(chromium) = browser::chromium() else {
        assert!(
            !browser::required(),
            "LOCUS_REQUIRE_BROWSER=1 but no chromium on the PATH"
        );
        eprintln!("skipped: no chromium (apt-get install chromium)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        http_listen: Some(SocketAddr::from(([127, 0, 0, 1], 0))),
        access: AccessConfig {
            auth_tokens: vec![TOKEN.into()],
            auth_reads: true,
            ..AccessConfig::default()
        },
        ..Config::for_data_dir(dir.path())
    })
    .await
    .expect("server starts");
    let web = server.web_addr.expect("the web view is served");

    // With --auth-reads the page and its data need the token too.
    let status = tokio::task::spawn_blocking(move || {
        [
            http_status(web, "/"),
            http_status(web, "/api/state"),
            http_status(web, "/api/state?token=wrong"),
            http_status(web, &format!("/api/state?token={TOKEN}")),
            http_status(web, "/nope"),
        ]
    })
    .await
    .unwrap();
    assert_eq!(status, [401, 401, 401, 200, 404]);

    let options = ClientOptions {
        token: Some(TOKEN.into()),
        ..ClientOptions::default()
    };
    let mut client = LocusClient::connect_with(server.url(), &options)
        .await
        .expect("connects");
    locus_tests::register_rotorcap(&mut client, TYPE)
        .await
        .expect("the rotorcap registers");
    let layout = CellLayout::paper();
    let f = layout.fixture;
    let (mut scene, truth) = paper_cell_scene(5);
    let mut events: Vec<Event> = truth
        .parts
        .iter()
        .map(|(_, pose)| Event::new(TYPE, *pose, pb::Action::Pick))
        .collect();
    for i in 0..f.rows * f.cols {
        let slot = layout.slot_pose(i / f.cols, i % f.cols, 0.4 * i as f64);
        events.push(Event::new(TYPE, slot, pb::Action::Place));
        if i < 4 {
            scene.add_part(slot);
        }
    }
    let recorded = events.len();
    client.record_events(events).await.expect("recorded");
    let constraints = client
        .list_constraints(Some(TYPE), pb::ConstraintKind::Unspecified, false)
        .await
        .unwrap();
    let kinds: Vec<_> = constraints.iter().map(pb::Constraint::kind).collect();
    assert_eq!(
        kinds,
        [pb::ConstraintKind::Belt, pb::ConstraintKind::Fixture]
    );
    let frame = render(
        &scene,
        &layout.camera(),
        &RenderOptions {
            seed: 5,
            ..RenderOptions::ideal()
        },
    );
    let located = client
        .locate(pb::LocateRequest {
            object_type: TYPE.into(),
            cloud: Some(pb::PointCloud {
                data: frame.to_pointcloud2_bytes(),
                point_step: 16,
                width: frame.width,
                height: frame.height,
                frame_id: "camera".into(),
            }),
            sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
            mode: pb::LocateMode::Auto.into(),
            max_instances: 0,
            purpose: pb::LocatePurpose::Inspect.into(),
            resting: false,
            depth: None,
        })
        .await
        .expect("located");
    assert!(!located.detections.is_empty());

    // A long poll period: the DOM is the first render's.
    let url = format!("http://{web}/?token={TOKEN}&poll_ms=600000");
    let png = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("web-view.png");
    let (dom, png) = tokio::task::spawn_blocking(move || {
        let dom = browser::dump_dom(&chromium, &url, 10_000);
        browser::screenshot(&chromium, &url, 10_000, &png, 1400, 1500);
        (dom, png)
    })
    .await
    .unwrap();
    std::fs::write(png.with_extension("html"), &dom).unwrap();
    // What the scripts rendered, not the scripts' own text.
    let dom =
        &dom[dom.find("<body").expect("a body")..dom.find("<script>").expect("the page's script")];
    assert!(
        dom.contains(r#"data-ready="1""#),
        "the page did not finish: {dom}"
    );
    assert!(!dom.contains("data-error="), "{dom}");
    assert_eq!(
        browser::count(dom, r#"<g class="constraint "#),
        2,
        "one shape per constraint"
    );
    for c in &constraints {
        assert!(
            dom.contains(&format!(
                r#"<g class="constraint learned" data-id="{}""#,
                c.id
            )),
            "{} is drawn",
            c.id
        );
    }
    assert_eq!(
        browser::count(dom, r#"class="slot""#),
        f.rows * f.cols,
        "every slot"
    );
    assert_eq!(
        browser::count(dom, r#"data-occupied="true""#),
        f.rows * f.cols,
        "all filled once by the events"
    );
    assert_eq!(browser::count(dom, r#"class="locate-row""#), 1);
    let row = r#"class="locate-row""#;
    assert_eq!(browser::attribute(dom, row, "data-seq"), Some("1"));
    assert_eq!(
        browser::attribute(dom, row, "data-path"),
        Some("constraint")
    );
    assert_eq!(
        browser::attribute(dom, row, "data-detections"),
        Some(located.detections.len().to_string().as_str())
    );
    let picture_points: usize = browser::attribute(dom, r#"class="picture""#, "data-points")
        .and_then(|n| n.parse().ok())
        .expect("the last locate's picture");
    assert!(
        (1000..=locus_server::web::recent::PICTURE_POINTS).contains(&picture_points),
        "{picture_points} points in the picture"
    );
    assert_eq!(
        browser::count(dom, r#"<polygon class="crop""#),
        2,
        "both crops outlined"
    );
    assert_eq!(
        browser::count(dom, r#"<g class="detection""#),
        located.detections.len()
    );
    assert!(browser::count(dom, r#"class="event""#) >= recorded);
    eprintln!("screenshot: {}", png.display());
    server.stop().await.unwrap();
}

/// The dots are per type: a type recorded first keeps its last events on
/// the page after more events of another type than any window of the newest
/// overall would hold (the view once read the newest 5 000 of all types).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_type_shows_its_own_last_events_whatever_came_after() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        http_listen: Some(SocketAddr::from(([127, 0, 0, 1], 0))),
        ..Config::for_data_dir(dir.path())
    })
    .await
    .expect("server starts");
    let web = server.web_addr.expect("the web view is served");
    let mut client = LocusClient::connect_with(server.url(), &ClientOptions::default())
        .await
        .expect("connects");
    let at = |i: usize| nalgebra::Isometry3::translation(i as f64 * 1e-3, 0.2, 0.8);
    let (early, late) = (400, 5200);
    let early_events: Vec<Event> = (0..early)
        .map(|i| Event::new("early", at(i), pb::Action::Pick))
        .collect();
    let first = client.record_events(early_events).await.expect("recorded");
    for chunk in (0..late).collect::<Vec<_>>().chunks(1000) {
        let events = chunk
            .iter()
            .map(|&i| Event::new("late", at(i), pb::Action::Place))
            .collect();
        client.record_events(events).await.expect("recorded");
    }
    let (status, body) = locus_tests::http_get(web, "/api/state").await.unwrap();
    assert_eq!(status, 200);
    let state: serde_json::Value = serde_json::from_str(&body).expect("JSON");
    let dots = |ty: &str| -> Vec<u64> {
        state["types"]
            .as_array()
            .unwrap()
            .iter()
            .find(|v| v["object_type"] == ty)
            .unwrap_or_else(|| panic!("no {ty} in {body:.300}"))["events"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["id"].as_u64().unwrap())
            .collect()
    };
    let per_type = locus_server::web::EVENTS_PER_TYPE as u64;
    // The early type's newest, oldest first, though 5 200 events came after.
    let last_early = first.last_event_id;
    assert_eq!(
        dots("early"),
        (last_early + 1 - per_type..=last_early).collect::<Vec<_>>()
    );
    let last = last_early + late as u64;
    assert_eq!(
        dots("late"),
        (last + 1 - per_type..=last).collect::<Vec<_>>()
    );
    server.stop().await.unwrap();
}
