//! Stable poses from the CAD through the API: RegisterModel predicts them,
//! GetStablePoses serves them before any event, and each learned stable
//! pose then names the predicted one it matches.

use locus_client::{Event, pb};
use locus_server::mesh::{Mesh, write_binary_stl};
use locus_tests::{connect, register_rotorcap, start_server};
use nalgebra::{Isometry3, Point3, Vector3};

fn unit_z(v: &Option<pb::Vec3>) -> f64 {
    v.as_ref().map_or(f64::NAN, |v| v.z)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predicted_stable_poses_are_served_before_events_and_matched_after() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;

    let info = register_rotorcap(&mut client, "rotorcap").await.unwrap();
    eprintln!(
        "rotorcap: preparation {:.1} ms, stable poses {:.1} ms, {} predicted, symmetry {:?}",
        info.preparation_ms, info.stable_pose_ms, info.predicted_stable_poses, info.symmetry
    );
    assert!(info.predicted_stable_poses >= 1);
    assert!(info.stable_pose_ms > 0.0 && info.stable_pose_ms < info.preparation_ms);
    let symmetry = info.symmetry.unwrap();
    assert_ne!(symmetry.kind(), pb::SymmetryKind::Unspecified);

    // Before any event: nothing learned, the predicted ones served.
    let before = client
        .stable_poses_with_predicted("rotorcap")
        .await
        .unwrap();
    assert!(before.stable_poses.is_empty());
    assert_eq!(
        before.predicted_stable_poses.len() as u32,
        info.predicted_stable_poses
    );
    assert_eq!(before.symmetry, Some(symmetry));
    let total: f64 = before
        .predicted_stable_poses
        .iter()
        .map(|p| p.probability)
        .sum();
    assert!(total > 0.0 && total <= 1.0 + 1e-9, "{total}");
    for (i, p) in before.predicted_stable_poses.iter().enumerate() {
        assert_eq!(p.source(), pb::StablePoseSource::Predicted);
        assert_eq!(p.id, i as u32);
        assert!(p.com_height > 0.0);
        assert!(!p.equivalent_axes.is_empty());
    }
    // Upright on its flange (u = +z) is the most likely: the flange's
    // bottom is the largest face, closest to the centre of mass.
    let upright = &before.predicted_stable_poses[0];
    assert!(unit_z(&upright.axis_in_object) > 0.999, "{upright:?}");

    // Upright picks with several yaws, then one tilted by 45° (no resting
    // orientation of the part).
    for k in 0..4 {
        let pose = Isometry3::new(
            Vector3::new(0.1 * f64::from(k), 0.2, 0.8),
            Vector3::z() * (1.1 * f64::from(k)),
        );
        client
            .record_event(&Event::new("rotorcap", pose, pb::Action::Pick))
            .await
            .unwrap();
    }
    let tilted = Isometry3::new(Vector3::new(0.0, -0.2, 0.8), Vector3::x() * 0.785);
    client
        .record_event(&Event::new("rotorcap", tilted, pb::Action::Pick))
        .await
        .unwrap();

    let after = client
        .stable_poses_with_predicted("rotorcap")
        .await
        .unwrap();
    assert_eq!(after.predicted_stable_poses, before.predicted_stable_poses);
    assert_eq!(after.stable_poses.len(), 2, "{:?}", after.stable_poses);
    let learned_upright = &after.stable_poses[0];
    assert_eq!(learned_upright.source(), pb::StablePoseSource::Learned);
    assert_eq!(learned_upright.count, 4);
    assert!(learned_upright.matches_predicted);
    assert_eq!(learned_upright.predicted_id, upright.id);
    let learned_tilted = &after.stable_poses[1];
    assert!(!learned_tilted.matches_predicted, "{learned_tilted:?}");

    // A restart serves the same predicted poses (stored with the model).
    server.stop().await.unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let restarted = client
        .stable_poses_with_predicted("rotorcap")
        .await
        .unwrap();
    assert_eq!(
        restarted.predicted_stable_poses,
        before.predicted_stable_poses
    );
    assert_eq!(restarted.stable_poses, after.stable_poses);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flat_mesh_registers_with_no_predicted_stable_pose_and_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let triangle = Mesh {
        vertices: vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.05, 0.0, 0.0),
            Point3::new(0.0, 0.05, 0.0),
        ],
        triangles: vec![[0, 1, 2]],
    };
    let info = client
        .register_model(
            "sheet",
            write_binary_stl(&triangle),
            pb::MeshFormat::Stl,
            pb::LengthUnit::Metres,
        )
        .await
        .unwrap();
    assert_eq!(info.predicted_stable_poses, 0);
    assert!(info.stable_pose_note.contains("no stable pose"), "{info:?}");
    let poses = client.stable_poses_with_predicted("sheet").await.unwrap();
    assert!(poses.predicted_stable_poses.is_empty());
    assert_eq!(poses.prediction_note, info.stable_pose_note);

    // Without a model: none, and why.
    let none = client.stable_poses_with_predicted("unknown").await.unwrap();
    assert!(none.predicted_stable_poses.is_empty());
    assert!(none.prediction_note.contains("no model"));
    server.stop().await.unwrap();
}
