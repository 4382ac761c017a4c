//! A short experiment against an embedded server: the paper's cell at
//! 320 × 240, one fill each way. Nothing here is timed.

use locus_client::pb;
use locus_server::config::Config;
use locus_server::service::RunningServer;
use sim_harness::camera::Sensor;
use sim_harness::experiment::{ExperimentConfig, ITERATIONS_HEADER, run_experiment};
use sim_harness::scenario::Scenario;
use sim_harness::sim::{Category, Mode};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_experiment_learns_belt_and_fixture_crops_the_cloud_and_fills_the_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config::for_data_dir(dir.path().join("store")))
        .await
        .unwrap();
    let config = ExperimentConfig {
        scenario: Scenario::Paper,
        repetitions: 1,
        width: 320,
        height: 240,
        seed: 1,
        max_iterations: 40,
        sensor: Sensor::default(),
        wire: sim_harness::sim::Wire::Cloud,
        max_instances: 0,
    };
    let experiment = run_experiment(&server.url(), &config, |_| {})
        .await
        .unwrap();
    assert_eq!(experiment.runs.len(), 2);

    for run in &experiment.runs {
        assert!(
            run.fixture_full,
            "{}: fixture not full after {} attempts",
            run.mode,
            run.iterations.len()
        );
        assert_eq!(run.iterations.iter().filter(|i| i.success).count(), 12);
    }

    let with = experiment
        .runs
        .iter()
        .find(|r| r.mode == Mode::WithConstraints)
        .unwrap();
    let kinds: Vec<pb::ConstraintKind> = with.constraints.iter().map(|c| c.kind()).collect();
    assert!(
        kinds.contains(&pb::ConstraintKind::Belt),
        "the belt is learned as a belt: {kinds:?}"
    );
    assert!(
        kinds.contains(&pb::ConstraintKind::Fixture),
        "the fixture is learned as a fixture: {kinds:?}"
    );

    // Once learned, the constraint path crops the cloud to a fraction of its
    // points and still finds the parts.
    let crop: Vec<_> = with
        .locates
        .iter()
        .filter(|l| l.path == pb::LocatePath::Constraint)
        .collect();
    assert!(!crop.is_empty(), "no locate took the constraint path");
    for l in &crop {
        assert!(
            l.points_searched < l.points_in / 2,
            "searched {} of {} points",
            l.points_searched,
            l.points_in
        );
    }
    let crop_successes = crop
        .iter()
        .filter(|l| l.category == Category::ConstraintSuccess)
        .count();
    assert!(
        crop_successes >= 6,
        "{crop_successes} of 12 picks came from the crops"
    );

    // Without constraints, every locate searches the whole scene.
    let without = experiment
        .runs
        .iter()
        .find(|r| r.mode == Mode::WithoutConstraints)
        .unwrap();
    assert!(
        without
            .locates
            .iter()
            .all(|l| l.path == pb::LocatePath::FullScene)
    );

    // The CSV has a row per attempt, and the plots are written.
    let out = tempfile::tempdir().unwrap();
    let files = experiment.write(out.path()).unwrap();
    let csv = std::fs::read_to_string(out.path().join("iterations.csv")).unwrap();
    let attempts: usize = experiment.runs.iter().map(|r| r.iterations.len()).sum();
    assert_eq!(csv.lines().count(), attempts + 1);
    assert_eq!(csv.lines().next(), Some(ITERATIONS_HEADER));
    for f in &files {
        assert!(std::fs::metadata(f).unwrap().len() > 100, "{}", f.display());
    }

    server.stop().await.unwrap();
}

/// `--wire depth`: Locate and SuggestPlace get 16UC1 depth images with the
/// camera's intrinsics, not clouds. The loop picks and places from them; a
/// Locate or SuggestPlace the server refused (anything but NOT_FOUND or
/// FAILED_PRECONDITION) would end the run with an error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_depth_wire_locates_and_suggests_places_from_depth_images() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config::for_data_dir(dir.path().join("store")))
        .await
        .unwrap();
    let (width, height) = (320, 240);
    let config = ExperimentConfig {
        scenario: Scenario::Paper,
        repetitions: 1,
        width,
        height,
        seed: 1,
        max_iterations: 8,
        sensor: Sensor::default(),
        wire: sim_harness::sim::Wire::Depth,
        max_instances: 0,
    };
    let experiment = run_experiment(&server.url(), &config, |_| {})
        .await
        .unwrap();
    let with = experiment
        .runs
        .iter()
        .find(|r| r.mode == Mode::WithConstraints)
        .unwrap();
    let summary: Vec<_> = with
        .iterations
        .iter()
        .map(|i| (i.path, i.found, i.success, i.place))
        .collect();
    // Every pixel of the image reached the server as a point.
    for l in &with.locates {
        assert_eq!(l.points_in, u64::from(width * height));
    }
    // Each placed part was preceded by a SuggestPlace with the frame as a
    // depth image (a refused one would have ended the run); how many picks
    // succeed is the estimator's business at this resolution, not the wire's.
    let placed = with.iterations.iter().filter(|i| i.success).count();
    assert!(placed >= 1, "nothing placed: {summary:?}");
    server.stop().await.unwrap();
}
