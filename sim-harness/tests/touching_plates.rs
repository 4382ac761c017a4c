//! Locate on the generality bench's corpus, pinned on a seed: flat parts in
//! a touching row on a belt (`generality_bench --category touching --part
//! plate`), the case the flat-face rule and the plane removal decide.

use locus_server::cloud::to_world;
use locus_server::locate::{LocateParams, ModelParams, PreparedModel, Prior, locate};
use locus_server::model_registry::predict;
use locus_server::segment_and_locate::resting_axes;
use nalgebra::{Isometry3, Point3};
use sim_harness::camera::RenderOptions;
use sim_harness::parts::{Part, corpus};
use sim_harness::scenes::{Category, generate};

/// ADD between two poses over the part's mesh vertices, metres.
fn add(part: &Part, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let v = &part.mesh.vertices;
    v.iter()
        .map(|p| {
            let p = p.cast::<f64>();
            (a * p - b * p).norm()
        })
        .sum::<f64>()
        / v.len().max(1) as f64
}

/// Three plates with an off-centre hole, 50 × 36 × 3 mm, touching in a row
/// on a belt 30 mm above the floor (structured-light sensor, 720 × 540,
/// seed 1). The floor is the largest plane, so the row's tops, one flat
/// patch 3 mm above the belt, were removed as a plane when they were
/// judged against the floor alone; and a plate held flush on one side by
/// its neighbour, a quarter of its outline, failed the flat-face rule's
/// one-in-eight flush sectors though it stands its thickness off the belt
/// and its hole is open. All three are found now (one was before), and
/// nothing else is.
#[test]
fn a_row_of_touching_plates_on_a_belt_is_found() {
    let parts = corpus();
    let plate = parts
        .iter()
        .find(|p| p.name == "plate")
        .expect("the corpus has the plate");
    let mesh = plate.parse_file().expect("the plate's file parses");
    let model = PreparedModel::prepare(&mesh.vertices, &mesh.triangles, &ModelParams::default())
        .expect("prepares");
    let (predicted, _) = predict(&mesh, &model);
    let case = generate(
        Category::Touching,
        plate,
        &parts,
        1,
        &RenderOptions::default(),
    );
    let sensor_cloud = case.frame.to_sensor_cloud();
    let cloud = sensor_cloud.view().expect("a valid cloud");
    let world = to_world(&cloud, &case.frame.world_from_sensor);
    let eye = case
        .frame
        .world_from_sensor
        .translation
        .vector
        .cast::<f32>();
    let found = locate(
        &model,
        &world.points,
        Point3::from(eye),
        &Prior {
            resting: resting_axes(&predicted),
            ..Prior::NONE
        },
        &LocateParams::default(),
    );
    let d = plate.diameter();
    assert_eq!(case.instances.len(), 3, "the seed's row");
    let mut matched = vec![false; case.instances.len()];
    let mut false_positives = Vec::new();
    for det in &found.detections {
        let nearest = case
            .instances
            .iter()
            .enumerate()
            .filter(|(i, _)| !matched[*i])
            .map(|(i, inst)| {
                (
                    i,
                    add(plate, &det.world_from_object, &inst.world_from_object),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((i, e)) if e < 0.1 * d => matched[i] = true,
            _ => false_positives.push(det.world_from_object.translation.vector),
        }
    }
    assert!(
        matched.iter().all(|&m| m),
        "found {matched:?} of the row ({} detections)",
        found.detections.len()
    );
    assert!(
        false_positives.is_empty(),
        "false positives at {false_positives:?}"
    );
}
