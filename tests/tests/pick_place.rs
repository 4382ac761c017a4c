//! Pick and place from context, end to end: roles learned from the actions,
//! Locate for picking crops to the source only, SuggestPlace gives the next
//! free slot of the target fixture, from the events or from vision.

use futures::StreamExt;
use locus_client::{ClientError, Event, LocusClient, isometry_from_pose, pb, pose_from_isometry};
use locus_tests::{connect, start_server};
use nalgebra::{Isometry3, Point3};
use sim_harness::camera::{DepthFrame, RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};

const TYPE: &str = "rotorcap";

fn cloud(frame: &DepthFrame) -> pb::PointCloud {
    pb::PointCloud {
        data: frame.to_pointcloud2_bytes(),
        point_step: 16,
        width: frame.width,
        height: frame.height,
        frame_id: "camera".into(),
    }
}

fn locate(frame: &DepthFrame, purpose: pb::LocatePurpose, max_instances: u32) -> pb::LocateRequest {
    pb::LocateRequest {
        object_type: TYPE.into(),
        cloud: Some(cloud(frame)),
        sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
        mode: pb::LocateMode::Auto.into(),
        max_instances,
        purpose: purpose.into(),
        depth: None,
        resting: false,
    }
}

fn suggest(frame: Option<&DepthFrame>) -> pb::SuggestPlaceRequest {
    pb::SuggestPlaceRequest {
        object_type: TYPE.into(),
        cloud: frame.map(cloud),
        sensor_pose: frame.map(|f| pose_from_isometry(&f.world_from_sensor)),
        depth: None,
    }
}

fn status(err: ClientError) -> tonic::Status {
    match err {
        ClientError::Status(s) => s,
        other => panic!("expected a status, got {other}"),
    }
}

fn position(pose: Option<&pb::Pose>) -> Point3<f64> {
    let p = isometry_from_pose(pose.expect("a pose")).expect("a valid pose");
    Point3::from(p.translation.vector)
}

async fn record(client: &mut LocusClient, pose: Isometry3<f64>, action: pb::Action) {
    client
        .record_event(&Event::new(TYPE, pose, action))
        .await
        .expect("the event is recorded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pick_locates_only_the_belt_and_suggest_place_gives_the_first_free_slot() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    locus_tests::register_rotorcap(&mut client, TYPE)
        .await
        .expect("the rotorcap registers");

    // No target fixture yet: NOT_FOUND.
    let e = status(client.suggest_place(suggest(None)).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");

    let layout = CellLayout::paper();
    let f = layout.fixture;
    let slot = |i: usize| layout.slot_pose(i / f.cols, i % f.cols, 0.4 * i as f64);
    let at = |i: usize| Point3::from(slot(i).translation.vector);
    let (mut scene, truth) = paper_cell_scene(5);
    // A belt from picks, a fixture from places (filled once, in slot order).
    for (_, pose) in &truth.parts {
        record(&mut client, *pose, pb::Action::Pick).await;
    }
    for i in 0..f.rows * f.cols {
        record(&mut client, slot(i), pb::Action::Place).await;
    }
    let constraints = client
        .list_constraints(Some(TYPE), pb::ConstraintKind::Unspecified, false)
        .await
        .unwrap();
    let roles: Vec<_> = constraints.iter().map(|c| (c.kind(), c.role())).collect();
    assert_eq!(
        roles,
        vec![
            (pb::ConstraintKind::Belt, pb::ConstraintRole::Source),
            (pb::ConstraintKind::Fixture, pb::ConstraintRole::Target),
        ]
    );
    let by_role = |role: pb::ConstraintRole| pb::ListConstraintsRequest {
        object_type: TYPE.into(),
        role: role.into(),
        ..Default::default()
    };
    let targets = client
        .list_constraints_with(by_role(pb::ConstraintRole::Target))
        .await
        .unwrap();
    assert_eq!(targets.len(), 1);
    assert_eq!(targets[0].kind(), pb::ConstraintKind::Fixture);
    let observed = client
        .list_constraints_with(by_role(pb::ConstraintRole::Observed))
        .await
        .unwrap();
    assert!(observed.is_empty());

    // Full by the events: FAILED_PRECONDITION.
    let e = status(client.suggest_place(suggest(None)).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");

    // The fixture is swapped for an empty one and refilled: the first place
    // goes into a slot the events call full (the swapped-fixture rule frees
    // the others), then four more.
    for i in 0..5 {
        record(&mut client, slot(i), pb::Action::Place).await;
        scene.add_part(slot(i));
    }
    let next = client.suggest_place(suggest(None)).await.unwrap();
    assert_eq!(next.constraint_id, targets[0].id);
    assert!((position(next.pose.as_ref()) - at(5)).norm() < 0.01);
    assert_eq!(next.slots.len(), f.rows * f.cols);
    assert!(
        next.slots
            .iter()
            .all(|s| s.evidence() == pb::SlotEvidence::Events)
    );
    assert_eq!(next.slots.iter().filter(|s| s.occupied).count(), 5);
    // The slots come in the learned fill order: the five refilled last.
    let first = next.slots[0].position.expect("a slot position");
    let first = Point3::new(first.x, first.y, first.z);
    assert!((first - at(5)).norm() < 0.01);

    // A part put into slot 5 without an event: vision sees it, slot 6 is next.
    scene.add_part(slot(5));
    let frame = render(
        &scene,
        &layout.camera(),
        &RenderOptions {
            seed: 5,
            ..RenderOptions::ideal()
        },
    );
    let seen = client.suggest_place(suggest(Some(&frame))).await.unwrap();
    assert!(
        (position(seen.pose.as_ref()) - at(6)).norm() < 0.01,
        "{:?}",
        seen.slots
    );
    let vision = seen
        .slots
        .iter()
        .filter(|s| s.evidence() == pb::SlotEvidence::Vision)
        .count();
    assert!(vision >= 10, "vision decided {vision} of 12 slots");
    assert_eq!(
        seen.slots.iter().filter(|s| s.occupied).count(),
        6,
        "{:?}",
        seen.slots
    );
    // The same frame as a 16UC1 depth image with the camera's intrinsics.
    let by_depth = client
        .suggest_place(pb::SuggestPlaceRequest {
            cloud: None,
            depth: Some(sim_harness::sim::depth_image(
                &frame,
                &layout.camera().intrinsics,
            )),
            ..suggest(Some(&frame))
        })
        .await
        .unwrap();
    assert_eq!(by_depth.slot_index, seen.slot_index, "{:?}", by_depth.slots);
    let occupied = |s: &pb::SuggestPlaceResponse| -> Vec<bool> {
        s.slots.iter().map(|x| x.occupied).collect()
    };
    assert_eq!(occupied(&by_depth), occupied(&seen));

    // Locate for picking: the belt parts only, none of the six in the fixture.
    let pick = client
        .locate(locate(&frame, pb::LocatePurpose::Pick, 16))
        .await
        .unwrap();
    assert_eq!(pick.path(), pb::LocatePath::Constraint);
    assert_eq!(pick.regions_searched, 1, "the belt's crop only");
    assert!(!pick.detections.is_empty());
    for d in &pick.detections {
        let p = position(d.pose.as_ref());
        assert!(!f.covers(&p), "a part in the fixture at {p:?}");
        assert_eq!(d.constraint_id, constraints[0].id);
    }
    // Inspect: the placed ones too.
    let inspect = client
        .locate(locate(&frame, pb::LocatePurpose::Inspect, 16))
        .await
        .unwrap();
    let in_fixture = inspect
        .detections
        .iter()
        .filter(|d| f.covers(&position(d.pose.as_ref())))
        .count();
    assert!(in_fixture >= 4, "{in_fixture} placed parts found");

    // The first part fast: one region, one detection.
    let first = client
        .locate(locate(&frame, pb::LocatePurpose::Pick, 1))
        .await
        .unwrap();
    assert_eq!(first.detections.len(), 1);
    assert_eq!(first.regions_searched, 1);

    // With the belt empty the fallback searches the whole scene, and drops
    // the parts in the fixture.
    for (id, _) in &truth.parts {
        scene.remove(*id);
    }
    let empty_belt = render(
        &scene,
        &layout.camera(),
        &RenderOptions {
            seed: 6,
            ..RenderOptions::ideal()
        },
    );
    let fallback = client
        .locate(locate(&empty_belt, pb::LocatePurpose::Pick, 16))
        .await
        .unwrap();
    assert_eq!(fallback.path(), pb::LocatePath::Fallback);
    assert!(fallback.detections.is_empty(), "{:?}", fallback.detections);
    assert!(fallback.dropped_target >= 4, "{}", fallback.dropped_target);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pick_and_place_requests_get_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let points = vec![[0.0f32, 0.0, 1.0]; 100];
    // A cloud without the sensor's pose.
    let e = status(
        client
            .suggest_place(pb::SuggestPlaceRequest {
                object_type: TYPE.into(),
                cloud: Some(locus_client::point_cloud(&points, 100, 1, "camera")),
                sensor_pose: None,
                depth: None,
            })
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message()
            .starts_with("locus.v1.SuggestPlaceRequest.sensor_pose"),
        "{}",
        e.message()
    );
    let e = status(
        client
            .suggest_place(pb::SuggestPlaceRequest::default())
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    // An unknown purpose and role.
    let e = status(
        client
            .locate(pb::LocateRequest {
                object_type: TYPE.into(),
                cloud: Some(locus_client::point_cloud(&points, 100, 1, "camera")),
                sensor_pose: Some(pose_from_isometry(&Isometry3::identity())),
                purpose: 9,
                ..Default::default()
            })
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("purpose"), "{}", e.message());
    let e = status(
        client
            .list_constraints_with(pb::ListConstraintsRequest {
                role: 7,
                ..Default::default()
            })
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("role"), "{}", e.message());
    // A declared target must be a fixture; a declared role is kept.
    let point = |role: pb::ConstraintRole| pb::Constraint {
        object_type: TYPE.into(),
        kind: pb::ConstraintKind::Point.into(),
        role: role.into(),
        geometry: Some(pb::constraint::Geometry::Point(pb::PointGeometry {
            center: Some(pb::Vec3 {
                x: 0.1,
                y: 0.2,
                z: 0.8,
            }),
        })),
        ..Default::default()
    };
    let e = status(
        client
            .declare_constraint(point(pb::ConstraintRole::Target))
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("role"), "{}", e.message());
    let source = client
        .declare_constraint(point(pb::ConstraintRole::Source))
        .await
        .unwrap();
    assert_eq!(source.role(), pb::ConstraintRole::Source);
    // A source is no place target.
    let e = status(client.suggest_place(suggest(None)).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::NotFound);
    server.stop().await.unwrap();
}

/// The next change of a watch, within 5 s.
async fn next_change(watch: &mut tonic::Streaming<pb::ConstraintChange>) -> pb::ConstraintChange {
    tokio::time::timeout(std::time::Duration::from_secs(5), watch.next())
        .await
        .expect("a change within 5 s")
        .expect("the watch is open")
        .expect("a change, not an error")
}

/// Issue 14.7 and the crop's ε: one pick serves a provisional region, which
/// the belt fitted from three replaces; ListConstraints shows the ε each
/// crop uses, learned or configured, and WatchConstraints the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_pick_serves_a_provisional_region_until_a_belt_is_fitted() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let model = locus_tests::register_rotorcap(&mut client, TYPE)
        .await
        .expect("the rotorcap registers");
    let mut watch = client.watch_constraints(Some(TYPE), false).await.unwrap();
    let list = |c: &mut LocusClient| {
        let mut c = c.clone();
        async move {
            c.list_constraints(Some(TYPE), pb::ConstraintKind::Unspecified, false)
                .await
                .unwrap()
        }
    };
    let at = |x: f64| Isometry3::translation(x, 0.22, 0.81);
    record(&mut client, at(-0.3), pb::Action::Pick).await;
    // A place serves none (a pick skips recent places already).
    record(
        &mut client,
        at(0.0) * Isometry3::translation(0.0, -0.5, 0.0),
        pb::Action::Place,
    )
    .await;
    let one = list(&mut client).await;
    assert_eq!(one.len(), 1, "{one:?}");
    let p = &one[0];
    assert!(p.provisional);
    assert_eq!(p.id, format!("{TYPE}/provisional-source-0"));
    assert_eq!(
        (p.kind(), p.role()),
        (pb::ConstraintKind::Point, pb::ConstraintRole::Source)
    );
    assert!((p.epsilon - 0.12).abs() < 1e-9, "{}", p.epsilon);
    // The crop: ε + twice the part's radius (the farthest surface point
    // from its origin, at least half its diameter).
    let grown = p.crop_epsilon - p.epsilon;
    assert!(
        grown > 0.0 && grown >= model.diameter - 1e-6 && grown < 0.25,
        "{grown} {model:?}"
    );
    let sources = client
        .list_constraints_with(pb::ListConstraintsRequest {
            object_type: TYPE.into(),
            role: pb::ConstraintRole::Source.into(),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(sources.len(), 1);

    // Two more picks along the belt: a belt, and the provisional region is gone.
    record(&mut client, at(0.05), pb::Action::Pick).await;
    let two = list(&mut client).await;
    assert_eq!(two.iter().filter(|c| c.provisional).count(), 2, "{two:?}");
    record(&mut client, at(0.4), pb::Action::Pick).await;
    let belt = list(&mut client).await;
    assert_eq!(belt.len(), 1, "{belt:?}");
    assert_eq!(belt[0].kind(), pb::ConstraintKind::Belt);
    assert!(!belt[0].provisional);
    // Learned from its members and the part: tighter than the stored 0.12 m.
    assert!(
        belt[0].crop_epsilon > 0.0 && belt[0].crop_epsilon < belt[0].epsilon,
        "{belt:?}"
    );
    // The watch saw the belt created with the crop's ε ListConstraints shows
    // (no change is sent for a provisional region).
    let created = next_change(&mut watch).await;
    let watched = created.constraint.clone().unwrap();
    assert_eq!(
        (created.r#type(), &watched.id),
        (pb::ChangeType::Created, &belt[0].id)
    );
    assert_eq!(watched.crop_epsilon, belt[0].crop_epsilon, "{created:?}");
    assert!(!watched.provisional);
    // ConfigureObject's ε is what every crop then uses.
    client.configure_object(TYPE, 0.08).await.unwrap();
    let configured = list(&mut client).await;
    assert!(
        (configured[0].crop_epsilon - 0.08).abs() < 1e-9,
        "{configured:?}"
    );
    let updated = next_change(&mut watch).await;
    assert_eq!(updated.r#type(), pb::ChangeType::Updated, "{updated:?}");
    assert_eq!(
        updated.constraint.unwrap().crop_epsilon,
        configured[0].crop_epsilon
    );
    // A new watcher's initial state is what ListConstraints lists.
    let mut initial = client.watch_constraints(Some(TYPE), true).await.unwrap();
    let first = next_change(&mut initial).await;
    assert_eq!(first.r#type(), pb::ChangeType::Created);
    assert_eq!(first.constraint.as_ref(), Some(&configured[0]));
    server.stop().await.unwrap();
}
