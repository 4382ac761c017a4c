//! Segment-and-locate end to end: the rotorcap registered as STL, clouds
//! ray-cast from the simulated cell, located through the real server.

use std::collections::HashMap;

use locus_client::{ClientError, Event, LocusClient, isometry_from_pose, pb, pose_from_isometry};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use locus_tests::{connect, start_server};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use sim_harness::camera::{DepthFrame, RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};
use sim_harness::rotorcap::rotorcap_mesh;

/// A part is visible with at least this many labelled points.
const VISIBLE_POINTS: usize = 400;

fn cloud(frame: &DepthFrame) -> pb::PointCloud {
    pb::PointCloud {
        data: frame.to_pointcloud2_bytes(),
        point_step: 16,
        width: frame.width,
        height: frame.height,
        frame_id: "camera".into(),
    }
}

fn locate_request(frame: &DepthFrame, mode: pb::LocateMode) -> pb::LocateRequest {
    pb::LocateRequest {
        object_type: "rotorcap".into(),
        cloud: Some(cloud(frame)),
        sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
        mode: mode.into(),
        max_instances: 16,
        purpose: pb::LocatePurpose::Unspecified.into(),
        depth: None,
        resting: false,
    }
}

/// ADD: the mean distance between the model's vertices under two poses.
fn add(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let mesh = rotorcap_mesh();
    let n = mesh.vertices.len() as f64;
    mesh.vertices
        .iter()
        .map(|v| {
            let p = Point3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z));
            (a * p - b * p).norm()
        })
        .sum::<f64>()
        / n
}

async fn register(client: &mut LocusClient) -> pb::ModelInfo {
    locus_tests::register_rotorcap(client, "rotorcap")
        .await
        .expect("the rotorcap registers")
}

/// Every visible part is found within ADD < 10 % D and every detection is a
/// real part.
fn assert_matches_truth(
    response: &pb::LocateResponse,
    frame: &DepthFrame,
    truth: &[(sim_harness::scene::ObjectId, Isometry3<f64>)],
    diameter: f64,
) {
    let counts: HashMap<_, usize> = frame.points_per_object().into_iter().collect();
    let detections: Vec<Isometry3<f64>> = response
        .detections
        .iter()
        .map(|d| isometry_from_pose(d.pose.as_ref().expect("a pose")).expect("a valid pose"))
        .collect();
    for d in &detections {
        let best = truth
            .iter()
            .map(|(_, t)| add(d, t))
            .fold(f64::INFINITY, f64::min);
        assert!(
            best < 0.1 * diameter,
            "a detection matches no part (ADD {best:.4} m)"
        );
    }
    for (id, t) in truth {
        if counts.get(id).copied().unwrap_or(0) < VISIBLE_POINTS {
            continue;
        }
        let best = detections
            .iter()
            .map(|d| add(d, t))
            .fold(f64::INFINITY, f64::min);
        assert!(
            best < 0.1 * diameter,
            "visible part {id:?} not found (best ADD {best:.4} m)"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cell_is_located_on_the_full_scene_and_on_learned_crops() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let model = register(&mut client).await;
    assert!(
        (0.09..0.12).contains(&model.diameter),
        "diameter {}",
        model.diameter
    );
    assert!(
        model.symmetry_axis.is_some(),
        "the rotorcap is nearly symmetric about z"
    );
    assert_eq!(client.list_models().await.unwrap().len(), 1);

    let (scene, truth) = paper_cell_scene(3);
    // The ideal sensor: this test is about the service's paths (full scene,
    // learned crops); what the estimator finds through the realistic sensor
    // is measured per part and category by `generality_bench`.
    let frame = ideal_frame(&scene);

    let full = client
        .locate(locate_request(&frame, pb::LocateMode::Auto))
        .await
        .unwrap();
    assert_eq!(full.path(), pb::LocatePath::FullScene, "no constraints yet");
    assert_eq!(full.points_in, u64::from(frame.width * frame.height));
    assert!(!full.detections.is_empty());
    assert_matches_truth(&full, &frame, &truth.parts, model.diameter);

    // The cell reports its picks: the belt is learned, and locate crops to it.
    for (_, pose) in &truth.parts {
        client
            .record_event(&Event::new("rotorcap", *pose, pb::Action::Pick))
            .await
            .unwrap();
    }
    let belts = client
        .list_constraints(Some("rotorcap"), pb::ConstraintKind::Belt, false)
        .await
        .unwrap();
    assert_eq!(belts.len(), 1);
    let cropped = client
        .locate(locate_request(&frame, pb::LocateMode::Auto))
        .await
        .unwrap();
    assert_eq!(cropped.path(), pb::LocatePath::Constraint);
    assert!(
        cropped.points_searched * 2 < cropped.points_in,
        "{} of {}",
        cropped.points_searched,
        cropped.points_in
    );
    assert_eq!(
        cropped.detections.len(),
        full.detections.len(),
        "dropped by stable pose {}, blacklist {}, searched {}",
        cropped.dropped_stable_pose,
        cropped.dropped_blacklist,
        cropped.points_searched
    );
    assert_matches_truth(&cropped, &frame, &truth.parts, model.diameter);
    assert!(
        cropped
            .detections
            .iter()
            .all(|d| d.constraint_id == belts[0].id && d.has_stable_pose)
    );
    let t = cropped.timings.unwrap();
    assert!(t.total_ms >= t.estimate_ms && t.segment_ms > 0.0);

    let segmented = client
        .segment(pb::SegmentRequest {
            object_type: "rotorcap".into(),
            cloud: Some(cloud(&frame)),
            sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
            return_points: true,
            depth: None,
        })
        .await
        .unwrap();
    assert_eq!(segmented.regions.len(), 1);
    assert_eq!(segmented.regions[0].point_count, cropped.points_searched);
    assert_eq!(
        segmented.points_nonfinite,
        u64::from(frame.width * frame.height) - frame.finite_count() as u64
    );
    assert_eq!(
        segmented.regions[0].points.as_ref().unwrap().data.len() as u64,
        12 * segmented.regions[0].point_count
    );

    // A failed pick blacklists that pose: the next locate drops it.
    let failed = cropped.detections[0].pose.unwrap();
    let outcome = client
        .report_outcome(pb::ReportOutcomeRequest {
            object_type: "rotorcap".into(),
            pose: Some(failed),
            outcome: pb::Outcome::Failure.into(),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(outcome.blacklisted_until.is_some());
    let again = client
        .locate(locate_request(&frame, pb::LocateMode::ConstraintsOnly))
        .await
        .unwrap();
    assert_eq!(again.dropped_blacklist, 1);
    assert_eq!(again.detections.len(), cropped.detections.len() - 1);
    let failed_at = isometry_from_pose(&failed).unwrap().translation.vector;
    assert!(again.detections.iter().all(|d| {
        (isometry_from_pose(d.pose.as_ref().unwrap())
            .unwrap()
            .translation
            .vector
            - failed_at)
            .norm()
            > 0.02
    }));

    // A successful pick is recorded as an event.
    let success = client
        .report_outcome(pb::ReportOutcomeRequest {
            object_type: "rotorcap".into(),
            pose: again.detections[0].pose,
            outcome: pb::Outcome::Success.into(),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(success.event_id, truth.parts.len() as u64 + 1);

    // The model and the blacklist survive a restart.
    server.stop().await.unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    assert_eq!(client.list_models().await.unwrap().len(), 1);
    let after = client
        .locate(locate_request(&frame, pb::LocateMode::ConstraintsOnly))
        .await
        .unwrap();
    assert_eq!(after.dropped_blacklist, 1);
    server.stop().await.unwrap();
}

/// The blacklist matches a pose, not a place: a failure reported at the
/// right spot with the wrong yaw leaves the right detection served; the
/// failure at the detected pose itself drops it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_yaw_is_blacklisted_and_the_right_yaw_at_the_same_spot_is_still_served() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    register(&mut client).await;
    let layout = CellLayout::paper();
    let (scene, _) = paper_cell_scene(3);
    let frame = render(
        &scene,
        &layout.camera(),
        &RenderOptions {
            seed: 3,
            ..RenderOptions::default()
        },
    );
    let mode = pb::LocateMode::FullScene;
    let first = client.locate(locate_request(&frame, mode)).await.unwrap();
    assert!(!first.detections.is_empty());
    let right = isometry_from_pose(first.detections[0].pose.as_ref().unwrap()).unwrap();
    // Served: a detection within 5 mm and 5° of the right pose.
    let served = |response: &pb::LocateResponse| {
        response.detections.iter().any(|d| {
            let d = isometry_from_pose(d.pose.as_ref().unwrap()).unwrap();
            (d.translation.vector - right.translation.vector).norm() < 0.005
                && d.rotation.angle_to(&right.rotation) < 5f64.to_radians()
        })
    };
    assert!(served(&first));
    let fail = |pose: Isometry3<f64>, angle: f64| pb::ReportOutcomeRequest {
        object_type: "rotorcap".into(),
        pose: Some(pose_from_isometry(&pose)),
        outcome: pb::Outcome::Failure.into(),
        blacklist_angle: angle,
        ..Default::default()
    };

    // The same spot, yawed 60° about the world's up: another pose.
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 60f64.to_radians());
    let wrong = Isometry3::from_parts(right.translation, yaw * right.rotation);
    client.report_outcome(fail(wrong, 0.0)).await.unwrap();
    let after_wrong = client.locate(locate_request(&frame, mode)).await.unwrap();
    assert_eq!(after_wrong.dropped_blacklist, 0);
    assert!(served(&after_wrong), "the right yaw is still served");
    assert_eq!(after_wrong.detections.len(), first.detections.len());

    // The detected pose itself: dropped, the other parts still served.
    client.report_outcome(fail(right, 0.0)).await.unwrap();
    let after_right = client.locate(locate_request(&frame, mode)).await.unwrap();
    assert_eq!(after_right.dropped_blacklist, 1);
    assert!(!served(&after_right));
    assert_eq!(after_right.detections.len(), first.detections.len() - 1);

    // Forgetting the type deletes its blacklist entries (it has no events).
    let forgotten = client.forget_object("rotorcap").await.unwrap();
    assert_eq!(forgotten.blacklist_entries_removed, 2);
    assert_eq!(forgotten.events_removed, 0);
    server.stop().await.unwrap();
}

/// A position-only entry (angle π) blacklists the spot at any yaw.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_angle_of_pi_blacklists_the_spot_at_every_orientation() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    register(&mut client).await;
    let layout = CellLayout::paper();
    let (scene, _) = paper_cell_scene(3);
    let frame = render(
        &scene,
        &layout.camera(),
        &RenderOptions {
            seed: 3,
            ..RenderOptions::default()
        },
    );
    let mode = pb::LocateMode::FullScene;
    let first = client.locate(locate_request(&frame, mode)).await.unwrap();
    let right = isometry_from_pose(first.detections[0].pose.as_ref().unwrap()).unwrap();
    let upside_down = Isometry3::from_parts(
        right.translation,
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI) * right.rotation,
    );
    client
        .report_outcome(pb::ReportOutcomeRequest {
            object_type: "rotorcap".into(),
            pose: Some(pose_from_isometry(&upside_down)),
            outcome: pb::Outcome::Failure.into(),
            blacklist_angle: std::f64::consts::PI,
            ..Default::default()
        })
        .await
        .unwrap();
    let again = client.locate(locate_request(&frame, mode)).await.unwrap();
    assert_eq!(again.dropped_blacklist, 1);
    assert_eq!(again.detections.len(), first.detections.len() - 1);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_empty_cell_gives_no_detections() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    register(&mut client).await;
    let layout = CellLayout::paper();
    let (scene, _) = layout.static_scene();
    let frame = render(
        &scene,
        &layout.camera_sized(320, 240),
        &RenderOptions::default(),
    );
    let response = client
        .locate(locate_request(&frame, pb::LocateMode::FullScene))
        .await
        .unwrap();
    assert!(response.detections.is_empty(), "{:?}", response.detections);
    assert_eq!(response.path(), pb::LocatePath::FullScene);
    server.stop().await.unwrap();
}

fn status(err: ClientError) -> tonic::Status {
    match err {
        ClientError::Status(s) => s,
        other => panic!("expected a status, got {other}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_clouds_models_and_types_get_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_points: 10_000,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    let points = vec![[0.0f32, 0.0, 1.0]; 100];
    let good = || pb::LocateRequest {
        object_type: "rotorcap".into(),
        cloud: Some(locus_client::point_cloud(&points, 100, 1, "camera")),
        sensor_pose: Some(pose_from_isometry(&Isometry3::identity())),
        mode: pb::LocateMode::FullScene.into(),
        max_instances: 0,
        purpose: pb::LocatePurpose::Unspecified.into(),
        depth: None,
        resting: false,
    };
    // No model yet.
    let e = status(client.locate(good()).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
    assert!(e.message().contains("rotorcap"));

    register(&mut client).await;
    let mut r = good();
    r.cloud.as_mut().unwrap().data.pop();
    let e = status(client.locate(r).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().starts_with("locus.v1.LocateRequest.cloud.data"),
        "{}",
        e.message()
    );

    let mut r = good();
    r.cloud.as_mut().unwrap().point_step = 8;
    let e = status(client.locate(r).await.unwrap_err());
    assert!(
        e.message()
            .starts_with("locus.v1.LocateRequest.cloud.point_step"),
        "{}",
        e.message()
    );

    let mut r = good();
    r.cloud.as_mut().unwrap().data.clear();
    let e = status(client.locate(r).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::InvalidArgument);

    let mut r = good();
    let big = vec![[0.0f32, 0.0, 1.0]; 10_001];
    r.cloud = Some(locus_client::point_cloud(&big, 10_001, 1, "camera"));
    let e = status(client.locate(r).await.unwrap_err());
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");

    let mut r = good();
    r.sensor_pose
        .as_mut()
        .unwrap()
        .orientation
        .as_mut()
        .unwrap()
        .w = f64::NAN;
    let e = status(client.locate(r).await.unwrap_err());
    assert!(
        e.message()
            .starts_with("locus.v1.LocateRequest.sensor_pose.orientation.w"),
        "{}",
        e.message()
    );

    let mut r = good();
    r.object_type = "gear".into();
    assert_eq!(
        status(client.locate(r).await.unwrap_err()).code(),
        tonic::Code::NotFound
    );

    // Segmenting needs constraints.
    let e = status(
        client
            .segment(pb::SegmentRequest {
                object_type: "rotorcap".into(),
                cloud: good().cloud,
                sensor_pose: good().sensor_pose,
                return_points: false,
                depth: None,
            })
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);

    // A broken mesh is refused and the stored model is untouched.
    let e = status(
        client
            .register_model(
                "rotorcap",
                b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0".to_vec(),
                pb::MeshFormat::Unspecified,
                pb::LengthUnit::Metres,
            )
            .await
            .unwrap_err(),
    );
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message()
            .starts_with("locus.v1.RegisterModelRequest.mesh"),
        "{}",
        e.message()
    );
    assert_eq!(client.list_models().await.unwrap().len(), 1);
    assert!(client.locate(good()).await.unwrap().detections.is_empty());
    server.stop().await.unwrap();
}

/// The ideal-sensor frame of `scene` from the paper cell's camera.
fn ideal_frame(scene: &sim_harness::scene::Scene) -> DepthFrame {
    render(
        scene,
        &CellLayout::paper().camera(),
        &RenderOptions {
            seed: 3,
            ..RenderOptions::ideal()
        },
    )
}

/// Issue 13.6, the fallback path: the type has a constraint, but its crop
/// holds no part (a declared point on the empty fixture), so Auto searches
/// the whole scene and finds the parts there: path FALLBACK. The same call
/// constraints-only finds nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crop_that_holds_no_part_falls_back_to_the_full_scene() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let model = register(&mut client).await;
    let (scene, truth) = paper_cell_scene(3);
    let frame = ideal_frame(&scene);
    let empty_slot = CellLayout::paper().fixture.slot_centre(0, 0);
    let declared = client
        .declare_constraint(pb::Constraint {
            object_type: "rotorcap".into(),
            kind: pb::ConstraintKind::Point.into(),
            epsilon: 0.05,
            geometry: Some(pb::constraint::Geometry::Point(pb::PointGeometry {
                center: Some(pb::Vec3 {
                    x: empty_slot.x,
                    y: empty_slot.y,
                    z: empty_slot.z,
                }),
            })),
            ..Default::default()
        })
        .await
        .unwrap();

    let only = client
        .locate(locate_request(&frame, pb::LocateMode::ConstraintsOnly))
        .await
        .unwrap();
    assert_eq!(only.path(), pb::LocatePath::Constraint);
    assert!(only.detections.is_empty(), "{:?}", only.detections);

    let auto = client
        .locate(locate_request(&frame, pb::LocateMode::Auto))
        .await
        .unwrap();
    assert_eq!(auto.path(), pb::LocatePath::Fallback);
    assert!(!auto.detections.is_empty());
    assert_matches_truth(&auto, &frame, &truth.parts, model.diameter);
    // Found on the full scene, not in the declared point's crop.
    assert!(
        auto.detections
            .iter()
            .all(|d| d.constraint_id != declared.id),
        "{:?}",
        auto.detections
    );
    assert!(auto.points_searched >= auto.points_in - only.points_in + only.points_searched);
    server.stop().await.unwrap();
}

/// Issue 13.6, the stable-pose filter (engine.rs, `Engine::locate`): in the
/// crop of a structured constraint a detection must be in that constraint's
/// stable pose, in an unstructured crop in one of the type's known stable
/// poses. The belt is learned from upright picks (one stable pose); one part
/// is then turned upside down in place, and an unstructured point is
/// declared around it. The belt's crop searches only its stable pose, so it
/// does not find the part; the point's crop searches every orientation,
/// finds it upside down, and the filter drops it (`dropped_stable_pose`).
/// The upright parts are still served; the full scene, where unknown
/// orientations are kept, finds the upside-down one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_part_outside_the_belts_stable_pose_is_dropped_in_its_crop() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    register(&mut client).await;
    let (mut scene, truth) = paper_cell_scene(3);
    for (_, pose) in &truth.parts {
        client
            .record_event(&Event::new("rotorcap", *pose, pb::Action::Pick))
            .await
            .unwrap();
    }
    let belts = client
        .list_constraints(Some("rotorcap"), pb::ConstraintKind::Belt, false)
        .await
        .unwrap();
    assert_eq!(belts.len(), 1);
    assert!(belts[0].structured, "one stable pose: {:?}", belts[0]);

    let (id, upright) = truth.parts[0];
    let at = upright.translation.vector;
    let flipped = sim_harness::cell::upside_down(Point3::from(at), 0.4);
    assert!(scene.set_pose(id, flipped));
    let frame = ideal_frame(&scene);
    let centre = at + Vector3::new(0.0, 0.0, 0.5 * sim_harness::rotorcap::HEIGHT);
    client
        .declare_constraint(pb::Constraint {
            object_type: "rotorcap".into(),
            kind: pb::ConstraintKind::Point.into(),
            epsilon: 0.07,
            structured: false,
            geometry: Some(pb::constraint::Geometry::Point(pb::PointGeometry {
                center: Some(pb::Vec3 {
                    x: centre.x,
                    y: centre.y,
                    z: centre.z,
                }),
            })),
            ..Default::default()
        })
        .await
        .unwrap();
    let near_flipped = |response: &pb::LocateResponse| {
        response.detections.iter().any(|d| {
            let p = isometry_from_pose(d.pose.as_ref().unwrap()).unwrap();
            (p.translation.vector.xy() - at.xy()).norm() < 0.02
        })
    };

    let only = client
        .locate(locate_request(&frame, pb::LocateMode::ConstraintsOnly))
        .await
        .unwrap();
    assert!(
        only.dropped_stable_pose >= 1,
        "dropped by stable pose {}, detections {}",
        only.dropped_stable_pose,
        only.detections.len()
    );
    assert!(!near_flipped(&only), "the upside-down part is not served");
    assert!(!only.detections.is_empty(), "the upright parts still are");
    assert!(only.detections.iter().all(|d| d.has_stable_pose));

    let full = client
        .locate(locate_request(&frame, pb::LocateMode::FullScene))
        .await
        .unwrap();
    assert!(near_flipped(&full), "the full scene keeps it");
    server.stop().await.unwrap();
}
