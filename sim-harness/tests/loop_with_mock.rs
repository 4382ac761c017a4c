//! The cell's action loop against a stand-in server: its "estimator" finds
//! upright rotorcaps by their top faces and yaw by the boss, in the cloud as
//! sent, and its ListConstraints serves the fixture's true grid with the
//! occupancy of the places reported. It checks the harness — refills,
//! verification, places by vision and by the learned grid, the records —
//! independently of the real service.

#![allow(
    clippy::unwrap_used,
    reason = "a test-only stand-in server: a bad request is a failed test"
)]

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use locus_client::{isometry_from_pose, pb, pose_from_isometry};
use locus_proto::v1::context_server::{Context, ContextServer};
use locus_proto::v1::perception_server::{Perception, PerceptionServer};
use nalgebra::{Point3, Vector3};
use sim_harness::camera::Sensor;
use sim_harness::cell::{CellLayout, upright};
use sim_harness::experiment::{ExperimentConfig, run_experiment};
use sim_harness::scenario::Scenario;
use sim_harness::sim::{Mode, PlaceMethod};
use tonic::{Request, Response, Status};

/// A blacklisted position and its radius (m).
type Blacklisted = (Point3<f64>, f64);

/// Per object type (each fill of the experiment has its own): places and
/// blacklisted positions reported.
#[derive(Default, Clone)]
struct Mock {
    places: Arc<Mutex<HashMap<String, Vec<Point3<f64>>>>>,
    blacklist: Arc<Mutex<HashMap<String, Vec<Blacklisted>>>>,
}

fn no<T>() -> Result<T, Status> {
    Err(Status::unimplemented("mock"))
}

#[tonic::async_trait]
impl Context for Mock {
    async fn record_event(
        &self,
        _: Request<pb::RecordEventRequest>,
    ) -> Result<Response<pb::RecordEventResponse>, Status> {
        no()
    }
    async fn record_events(
        &self,
        _: Request<tonic::Streaming<pb::RecordEventRequest>>,
    ) -> Result<Response<pb::RecordEventsResponse>, Status> {
        no()
    }
    async fn list_events(
        &self,
        _: Request<pb::ListEventsRequest>,
    ) -> Result<Response<pb::ListEventsResponse>, Status> {
        no()
    }
    async fn list_constraints(
        &self,
        request: Request<pb::ListConstraintsRequest>,
    ) -> Result<Response<pb::ListConstraintsResponse>, Status> {
        let object_type = request.into_inner().object_type;
        // After three places, "learn" the fixture: its true grid, occupied
        // where a place was reported.
        let places = self
            .places
            .lock()
            .unwrap()
            .get(&object_type)
            .cloned()
            .unwrap_or_default();
        if places.len() < 3 {
            return Ok(Response::new(pb::ListConstraintsResponse::default()));
        }
        let f = CellLayout::paper().fixture;
        let slots = f
            .slot_centres()
            .iter()
            .enumerate()
            .map(|(i, c)| pb::FixtureSlot {
                n: (i % f.cols) as i32,
                m: (i / f.cols) as i32,
                position: Some(pb::Vec3 {
                    x: c.x,
                    y: c.y,
                    z: c.z,
                }),
                occupied: places.iter().any(|p| (p - c).norm() < 0.01),
                order: i as u32,
            })
            .collect();
        Ok(Response::new(pb::ListConstraintsResponse {
            constraints: vec![pb::Constraint {
                id: "rotorcap/fixture-0".into(),
                kind: pb::ConstraintKind::Fixture.into(),
                geometry: Some(pb::constraint::Geometry::Fixture(pb::FixtureGeometry {
                    slots,
                    ..Default::default()
                })),
                ..Default::default()
            }],
        }))
    }
    async fn get_stable_poses(
        &self,
        _: Request<pb::GetStablePosesRequest>,
    ) -> Result<Response<pb::GetStablePosesResponse>, Status> {
        Ok(Response::new(pb::GetStablePosesResponse::default()))
    }
    type WatchConstraintsStream = tokio_stream::Empty<Result<pb::ConstraintChange, Status>>;
    async fn watch_constraints(
        &self,
        _: Request<pb::WatchConstraintsRequest>,
    ) -> Result<Response<Self::WatchConstraintsStream>, Status> {
        no()
    }
    async fn declare_constraint(
        &self,
        _: Request<pb::DeclareConstraintRequest>,
    ) -> Result<Response<pb::DeclareConstraintResponse>, Status> {
        no()
    }
    async fn forget_object(
        &self,
        _: Request<pb::ForgetObjectRequest>,
    ) -> Result<Response<pb::ForgetObjectResponse>, Status> {
        no()
    }
    async fn configure_object(
        &self,
        _: Request<pb::ConfigureObjectRequest>,
    ) -> Result<Response<pb::ConfigureObjectResponse>, Status> {
        no()
    }
    async fn list_object_configs(
        &self,
        _: Request<pb::ListObjectConfigsRequest>,
    ) -> Result<Response<pb::ListObjectConfigsResponse>, Status> {
        no()
    }
    async fn ping(
        &self,
        _: Request<pb::PingRequest>,
    ) -> Result<Response<pb::PingResponse>, Status> {
        no()
    }
}

/// Finds upright rotorcaps on the belt and in the fixture: clusters of
/// points 31.5–45 mm above the support; the centre from their mean,
/// the yaw from the boss (points > 36 mm up).
fn detect(cloud: &pb::PointCloud, sensor: &pb::Pose) -> Vec<pb::Detection> {
    let world_from_sensor = isometry_from_pose(sensor).unwrap();
    // Every scenario's supports: the wide belt covers the narrow one, and
    // the source fixture of fixture-to-fixture.
    let layout = CellLayout::wide_belt();
    let source = layout.source_fixture();
    let supports = [layout.belt.top_centre.z, layout.fixture.top_centre.z];
    let step = cloud.point_step as usize;
    let mut clusters: Vec<(f64, Vec<Point3<f64>>)> = Vec::new();
    for p in cloud.data.chunks_exact(step) {
        let c = |k: usize| f32::from_le_bytes([p[k], p[k + 1], p[k + 2], p[k + 3]]);
        let (x, y, z) = (c(0), c(4), c(8));
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let w = world_from_sensor * Point3::new(f64::from(x), f64::from(y), f64::from(z));
        let d = w - layout.belt.top_centre;
        let support = if d.y.abs() < 0.5 * layout.belt.width - 0.004
            && d.x.abs() < 0.5 * layout.belt.length
        {
            supports[0]
        } else if layout.fixture.covers(&w) || source.covers(&w) {
            supports[1]
        } else {
            continue;
        };
        let h = w.z - support;
        if !(0.0315..0.045).contains(&h) {
            continue;
        }
        match clusters
            .iter_mut()
            .find(|(s, pts)| *s == support && (pts[0].xy() - w.xy()).norm() < 0.06)
        {
            Some((_, pts)) => pts.push(w),
            None => clusters.push((support, vec![w])),
        }
    }
    clusters
        .into_iter()
        .filter(|(_, pts)| pts.len() >= 300)
        .map(|(support, pts)| {
            // Body top and boss top together cover the full disc seen from
            // above: their mean is on the axis.
            let top: Vec<_> = pts.iter().filter(|p| p.z - support > 0.0315).collect();
            let centre =
                top.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / top.len().max(1) as f64;
            let boss: Vec<_> = pts.iter().filter(|p| p.z - support > 0.036).collect();
            let b =
                boss.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / boss.len().max(1) as f64;
            let yaw = (b.y - centre.y).atan2(b.x - centre.x);
            let pose = upright(Point3::new(centre.x, centre.y, support), yaw);
            pb::Detection {
                pose: Some(pose_from_isometry(&pose)),
                score: 0.9,
                yaw_observable: true,
                ..Default::default()
            }
        })
        .collect()
}

#[tonic::async_trait]
impl Perception for Mock {
    async fn register_model(
        &self,
        _: Request<pb::RegisterModelRequest>,
    ) -> Result<Response<pb::RegisterModelResponse>, Status> {
        Ok(Response::new(pb::RegisterModelResponse {
            model: Some(pb::ModelInfo {
                diameter: 0.0968,
                ..Default::default()
            }),
        }))
    }
    async fn list_models(
        &self,
        _: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        no()
    }
    async fn export_model(
        &self,
        _: Request<pb::ExportModelRequest>,
    ) -> Result<Response<pb::ExportModelResponse>, Status> {
        no()
    }
    async fn segment(
        &self,
        _: Request<pb::SegmentRequest>,
    ) -> Result<Response<pb::SegmentResponse>, Status> {
        no()
    }
    async fn locate(
        &self,
        request: Request<pb::LocateRequest>,
    ) -> Result<Response<pb::LocateResponse>, Status> {
        let start = Instant::now();
        let r = request.into_inner();
        let cloud = r.cloud.unwrap();
        let n = (cloud.data.len() / cloud.point_step as usize) as u64;
        let blacklist = self
            .blacklist
            .lock()
            .unwrap()
            .get(&r.object_type)
            .cloned()
            .unwrap_or_default();
        // PICK: parts where places were reported are not pick candidates.
        let placed = if r.purpose == pb::LocatePurpose::Pick as i32 {
            self.places
                .lock()
                .unwrap()
                .get(&r.object_type)
                .cloned()
                .unwrap_or_default()
        } else {
            Vec::new()
        };
        let detections: Vec<pb::Detection> = detect(&cloud, r.sensor_pose.as_ref().unwrap())
            .into_iter()
            .filter(|d| {
                let p = isometry_from_pose(d.pose.as_ref().unwrap()).unwrap();
                let p = Point3::from(p.translation.vector);
                blacklist.iter().all(|(b, r)| (b - p).norm() > *r)
                    && placed.iter().all(|q| (q - p).norm() > 0.03)
            })
            .collect();
        let ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(Response::new(pb::LocateResponse {
            detections,
            path: pb::LocatePath::FullScene.into(),
            timings: Some(pb::Timings {
                total_ms: ms,
                estimate_ms: ms,
                ..Default::default()
            }),
            points_in: n,
            points_searched: n,
            ..Default::default()
        }))
    }
    async fn suggest_place(
        &self,
        request: Request<pb::SuggestPlaceRequest>,
    ) -> Result<Response<pb::SuggestPlaceResponse>, Status> {
        // After three places the fixture is "learned": its true grid, the
        // first slot (row-major) where no place was reported.
        let object_type = request.into_inner().object_type;
        let places = self
            .places
            .lock()
            .unwrap()
            .get(&object_type)
            .cloned()
            .unwrap_or_default();
        if places.len() < 3 {
            return Err(Status::not_found("no target fixture yet"));
        }
        let f = CellLayout::paper().fixture;
        let centres = f.slot_centres();
        let Some((i, c)) = centres
            .iter()
            .enumerate()
            .find(|(_, c)| places.iter().all(|p| (p - *c).norm() >= 0.01))
        else {
            return Err(Status::failed_precondition("the fixture is full"));
        };
        Ok(Response::new(pb::SuggestPlaceResponse {
            pose: Some(pose_from_isometry(&upright(*c, 0.0))),
            constraint_id: "rotorcap/fixture-0".into(),
            slot_index: i as u32,
            ..Default::default()
        }))
    }
    async fn report_outcome(
        &self,
        request: Request<pb::ReportOutcomeRequest>,
    ) -> Result<Response<pb::ReportOutcomeResponse>, Status> {
        let r = request.into_inner();
        let pose = isometry_from_pose(r.pose.as_ref().unwrap()).unwrap();
        let radius = if r.blacklist_radius > 0.0 {
            r.blacklist_radius
        } else {
            0.02
        };
        match (r.outcome(), r.action()) {
            (pb::Outcome::Success, pb::Action::Place) => self
                .places
                .lock()
                .unwrap()
                .entry(r.object_type.clone())
                .or_default()
                .push(Point3::from(pose.translation.vector)),
            (pb::Outcome::Failure, _) => self
                .blacklist
                .lock()
                .unwrap()
                .entry(r.object_type.clone())
                .or_default()
                .push((Point3::from(pose.translation.vector), radius)),
            _ => {}
        }
        Ok(Response::new(pb::ReportOutcomeResponse::default()))
    }
}

/// Serves the stand-in on a loopback port; returns its URL.
async fn serve_mock() -> (String, tokio::task::JoinHandle<()>) {
    let mock = Mock::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let server = tonic::transport::Server::builder()
        .add_service(ContextServer::new(mock.clone()))
        .add_service(PerceptionServer::new(mock.clone()).max_decoding_message_size(64 << 20))
        .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener));
    let server = tokio::spawn(async move {
        let _ = server.await;
    });
    (url, server)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_loop_fills_the_fixture_refilling_the_belt_and_placing_by_vision_then_by_the_grid() {
    let (url, server) = serve_mock().await;
    let config = ExperimentConfig {
        scenario: Scenario::Paper,
        repetitions: 1,
        width: 640,
        height: 480,
        seed: 4,
        max_iterations: 30,
        // The stand-in detector is a crude height filter, not the
        // estimator: the loop is under test, not the sensor.
        sensor: Sensor::Ideal,
        wire: sim_harness::sim::Wire::Cloud,
        max_instances: 0,
    };
    let experiment = run_experiment(&url, &config, |_| {}).await.unwrap();
    for run in &experiment.runs {
        let picks = run.iterations.iter().filter(|i| i.success).count();
        assert!(run.fixture_full, "{}: {picks} placed", run.mode);
        assert_eq!(picks, 12);
        // 12 parts from refills of 8: at least one refill.
        assert!(run.iterations.iter().map(|i| i.refills).sum::<usize>() >= 1);
        for i in run.iterations.iter().filter(|i| i.success) {
            assert!(i.add_mm.unwrap() < 9.68, "{:?}", i.add_mm);
            let expected = i.locate_ms / 1e3 + 4.0;
            assert!(i.pick_place_s >= expected && i.pick_place_s < expected + 0.5);
        }
    }
    let with = experiment
        .runs
        .iter()
        .find(|r| r.mode == Mode::WithConstraints)
        .unwrap();
    let learned = with
        .iterations
        .iter()
        .filter(|i| i.place == Some(PlaceMethod::Learned))
        .count();
    assert_eq!(learned, 9, "places after the grid is known");
    let without = experiment
        .runs
        .iter()
        .find(|r| r.mode == Mode::WithoutConstraints)
        .unwrap();
    assert!(
        without
            .iterations
            .iter()
            .all(|i| i.place != Some(PlaceMethod::Learned))
    );
    print!("{}", experiment.report());
    server.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_feeder_wide_belt_and_fixture_to_fixture_cells_run_and_place_parts() {
    let (url, server) = serve_mock().await;
    for scenario in [
        Scenario::Feeder,
        Scenario::WideBelt,
        Scenario::FixtureToFixture,
    ] {
        let config = ExperimentConfig {
            scenario,
            repetitions: 1,
            width: 640,
            height: 480,
            seed: 2,
            max_iterations: 40,
            // The stand-in detector is a crude height filter, not the
            // estimator: the loop is under test, not the sensor.
            sensor: Sensor::Ideal,
            wire: sim_harness::sim::Wire::Cloud,
            max_instances: 0,
        };
        let experiment = run_experiment(&url, &config, |_| {}).await.unwrap();
        for run in &experiment.runs {
            let placed = run.iterations.iter().filter(|i| i.success).count();
            // The stand-in's crude detector is biased off the camera's axis
            // (the feed point, the source fixture): many picks there fail
            // verification, and the loop must recover from each (eject and
            // present the next; a 1 mm blacklist at fixed places).
            let enough = if scenario == Scenario::WideBelt {
                12
            } else {
                4
            };
            assert!(
                placed >= enough,
                "{scenario} {}: {placed} placed in {} attempts",
                run.mode,
                run.iterations.len()
            );
        }
        print!("{}", experiment.report());
    }
    server.abort();
}
