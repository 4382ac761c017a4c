//! Learning through the API: the rotorcap cell's events become a belt and a
//! fixture, survive a restart identically, stream to watchers, and stand beside
//! declared constraints.

use std::time::Duration;

use futures::StreamExt;
use locus_client::{Event, pb};
use locus_tests::{connect, start_server};
use nalgebra::{Isometry3, Vector3};
use rand::{Rng, SeedableRng};

/// Picks along a belt (y = 0.22 m, top at 0.81 m) and places into a 3×4
/// fixture of 0.12 m pitch, upright with random yaw, σ = 2 mm.
fn rotorcap_cell_events(picks: usize) -> Vec<Event> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let noise = |rng: &mut rand_pcg::Pcg64| rng.random_range(-0.002..0.002);
    let mut events = Vec::new();
    for i in 0..picks {
        let x = rng.random_range(-0.45..0.45);
        let yaw = rng.random_range(-3.1..3.1);
        let p = Vector3::new(x, 0.22 + noise(&mut rng), 0.81 + noise(&mut rng));
        events.push(Event::new(
            "rotorcap",
            Isometry3::new(p, Vector3::z() * yaw),
            pb::Action::Pick,
        ));
        let slot = i % 12;
        let (n, m) = ((slot % 4) as f64, (slot / 4) as f64);
        let q = Vector3::new(
            -0.08 + 0.12 * n + noise(&mut rng),
            -0.32 + 0.12 * m + noise(&mut rng),
            0.76,
        );
        events.push(Event::new(
            "rotorcap",
            Isometry3::new(q, Vector3::z() * 0.3),
            pb::Action::Place,
        ));
    }
    events
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rotorcap_cell_is_learned_as_a_belt_and_a_fixture_and_survives_restart() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let mut watch = client
        .watch_constraints(Some("rotorcap"), false)
        .await
        .unwrap();

    for e in rotorcap_cell_events(12) {
        client.record_event(&e).await.unwrap();
    }
    let constraints = client
        .list_constraints(Some("rotorcap"), pb::ConstraintKind::Unspecified, false)
        .await
        .unwrap();
    let kinds: Vec<pb::ConstraintKind> = constraints.iter().map(|c| c.kind()).collect();
    assert_eq!(
        kinds
            .iter()
            .filter(|k| **k == pb::ConstraintKind::Belt)
            .count(),
        1,
        "{kinds:?}"
    );
    assert_eq!(
        kinds
            .iter()
            .filter(|k| **k == pb::ConstraintKind::Fixture)
            .count(),
        1,
        "{kinds:?}"
    );
    assert_eq!(constraints.len(), 2, "{kinds:?}");
    let belt = constraints
        .iter()
        .find(|c| c.kind() == pb::ConstraintKind::Belt)
        .unwrap();
    let Some(pb::constraint::Geometry::Belt(line)) = &belt.geometry else {
        panic!("belt geometry")
    };
    let s = line.direction.unwrap();
    assert!(s.x.abs() > 0.999, "the belt runs along x: {s:?}");
    assert!((belt.epsilon - 0.12).abs() < 1e-12);
    assert!(belt.structured, "all picks are upright: one stable pose");
    let fixture = constraints
        .iter()
        .find(|c| c.kind() == pb::ConstraintKind::Fixture)
        .unwrap();
    let Some(pb::constraint::Geometry::Fixture(grid)) = &fixture.geometry else {
        panic!("fixture geometry")
    };
    assert_eq!(grid.slots.len(), 12);
    assert!(
        grid.slots.iter().all(|s| s.occupied),
        "every slot saw a place"
    );

    let poses = client.stable_poses("rotorcap").await.unwrap();
    assert_eq!(poses.len(), 1);
    assert_eq!(poses[0].count, 24);

    // Watchers saw the constraints appear.
    let first = tokio::time::timeout(Duration::from_secs(5), watch.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(first.r#type(), pb::ChangeType::Created);

    server.stop().await.unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let after = client
        .list_constraints(Some("rotorcap"), pb::ConstraintKind::Unspecified, true)
        .await
        .unwrap();
    let before = {
        let mut all = constraints.clone();
        all.sort_by(|a, b| a.id.cmp(&b.id));
        all
    };
    let mut after_sorted = after.clone();
    after_sorted.sort_by(|a, b| a.id.cmp(&b.id));
    assert_eq!(
        after_sorted, before,
        "a restart gives identical constraints"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn declared_constraints_stand_beside_learned_ones_and_forget_removes_all() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let declared = client
        .declare_constraint(pb::Constraint {
            object_type: "gear".into(),
            kind: pb::ConstraintKind::Point.into(),
            epsilon: 0.05,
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
    assert_eq!(declared.origin(), pb::ConstraintOrigin::Declared);
    assert_eq!(declared.epsilon, 0.05);

    // A bad declaration names its field.
    let err = client
        .declare_constraint(pb::Constraint {
            object_type: "gear".into(),
            geometry: Some(pb::constraint::Geometry::Belt(pb::BeltGeometry {
                point: Some(pb::Vec3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                }),
                direction: Some(pb::Vec3 {
                    x: 2.0,
                    y: 0.0,
                    z: 0.0,
                }),
                t_min: 0.0,
                t_max: 1.0,
            })),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("locus.v1.DeclareConstraintRequest.constraint.belt.direction"),
        "{err}"
    );

    assert_eq!(client.configure_object("gear", 0.08).await.unwrap(), 0.08);
    for i in 0..3 {
        let p = Vector3::new(-0.3 + 0.2 * f64::from(i), 0.5, 0.8);
        client
            .record_event(&Event::new(
                "gear",
                Isometry3::new(p, Vector3::zeros()),
                pb::Action::Pick,
            ))
            .await
            .unwrap();
    }
    let all = client
        .list_constraints(Some("gear"), pb::ConstraintKind::Unspecified, false)
        .await
        .unwrap();
    assert_eq!(all.len(), 2, "{all:?}");
    assert!(all.iter().any(
        |c| c.origin() == pb::ConstraintOrigin::Learned && c.kind() == pb::ConstraintKind::Belt
    ));
    let only_points = client
        .list_constraints(Some("gear"), pb::ConstraintKind::Point, false)
        .await
        .unwrap();
    assert_eq!(only_points.len(), 1);

    // Survives a restart without any event behind it.
    server.stop().await.unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let all = client
        .list_constraints(Some("gear"), pb::ConstraintKind::Unspecified, false)
        .await
        .unwrap();
    assert_eq!(all.len(), 2);

    let forgotten = client.forget_object("gear").await.unwrap();
    assert_eq!(forgotten.events_removed, 3);
    assert!(
        client
            .list_constraints(Some("gear"), pb::ConstraintKind::Unspecified, true)
            .await
            .unwrap()
            .is_empty()
    );
    assert!(
        client
            .list_all_events(Some("gear"))
            .await
            .unwrap()
            .is_empty()
    );
    let unknown = client.forget_object("never-seen").await.unwrap_err();
    assert!(
        matches!(unknown, locus_client::ClientError::Status(s) if s.code() == tonic::Code::NotFound)
    );
    server.stop().await.unwrap();
}
