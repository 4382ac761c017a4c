//! `locus backup` / `locus restore` end to end: server A with a model,
//! events of two types, declared constraints and a configured ε is backed up
//! and restored into a fresh server B, which then answers the same; damaged
//! files and non-empty targets import nothing.

use std::path::Path;
use std::time::{Duration, SystemTime};

use locus_client::backup::{self, BackupError};
use locus_client::{ClientError, Event, LocusClient, pb};
use locus_tests::{connect, start_server};
use nalgebra::{Isometry3, Vector3};
use sim_harness::rotorcap::rotorcap_mesh;

/// Events with times in the past, 10 s apart, so a restore that stamped
/// them afresh would show.
fn event(object_type: &str, i: u64, position: Vector3<f64>, action: pb::Action) -> Event {
    let mut e = Event::new(
        object_type,
        Isometry3::new(position, Vector3::new(0.0, 0.0, 0.01 * i as f64)),
        action,
    );
    e.time = Some(SystemTime::UNIX_EPOCH + Duration::from_secs(1_750_000_000 + 10 * i));
    e.source = format!("cell-1/{i}");
    e
}

fn point(object_type: &str, x: f64, y: f64, z: f64, epsilon: f64) -> pb::Constraint {
    pb::Constraint {
        object_type: object_type.into(),
        kind: pb::ConstraintKind::Point.into(),
        epsilon,
        geometry: Some(pb::constraint::Geometry::Point(pb::PointGeometry {
            center: Some(pb::Vec3 { x, y, z }),
        })),
        ..Default::default()
    }
}

/// Fills server A: ε for rotorcap, its model, picks at a feeder and places
/// along a belt, two declared points (one following the type's ε, one with
/// its own).
async fn fill(client: &mut LocusClient) {
    client
        .configure_object("rotorcap", 0.05)
        .await
        .expect("the server answers");
    locus_tests::register_rotorcap(client, "rotorcap")
        .await
        .expect("the server answers");
    let mut events = Vec::new();
    for i in 0..12 {
        let jitter = 0.002 * ((i % 3) as f64 - 1.0);
        events.push(event(
            "rotorcap",
            i,
            Vector3::new(0.4 + jitter, -0.2, 0.8),
            pb::Action::Pick,
        ));
        events.push(event(
            "bracket",
            i,
            Vector3::new(0.1 * i as f64, 0.5, 0.8 + 0.001 * (i % 2) as f64),
            pb::Action::Place,
        ));
    }
    // Some one by one, the rest as a stream.
    for e in &events[..4] {
        client.record_event(e).await.expect("the server answers");
    }
    client
        .record_events(events[4..].to_vec())
        .await
        .expect("the server answers");
    client
        .declare_constraint(point("rotorcap", 0.0, 0.3, 0.8, 0.0))
        .await
        .expect("the server answers");
    client
        .declare_constraint(point("bracket", 0.9, 0.9, 0.8, 0.03))
        .await
        .expect("the server answers");
}

async fn all_events(client: &mut LocusClient) -> Vec<pb::PoseEvent> {
    client
        .list_all_events(None)
        .await
        .expect("the server answers")
        .into_iter()
        .map(|e| e.event.expect("a stored event has its event"))
        .collect()
}

async fn all_constraints(client: &mut LocusClient) -> Vec<pb::Constraint> {
    client
        .list_constraints(None, pb::ConstraintKind::Unspecified, true)
        .await
        .expect("the server answers")
}

/// A declared constraint's times are those of its DeclareConstraint, which
/// a restore cannot carry: compare the rest.
fn without_declaration_times(mut c: pb::Constraint) -> pb::Constraint {
    if c.origin == pb::ConstraintOrigin::Declared as i32 {
        c.first_seen = None;
        c.last_seen = None;
    }
    c
}

async fn assert_empty(client: &mut LocusClient) {
    assert!(all_events(client).await.is_empty(), "events were imported");
    assert!(
        client
            .list_models()
            .await
            .expect("the server answers")
            .is_empty(),
        "models were imported"
    );
    assert!(
        all_constraints(client).await.is_empty(),
        "constraints were imported"
    );
    assert!(
        client
            .list_object_configs()
            .await
            .expect("the server answers")
            .is_empty(),
        "configs were imported"
    );
}

fn damaged(e: BackupError) -> String {
    match e {
        BackupError::Damaged { ref reason, .. } => {
            let message = e.to_string();
            assert!(message.contains("nothing was imported"), "{message}");
            reason.clone()
        }
        other => panic!("expected a damaged-file error, got: {other}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_backup_restores_into_a_fresh_server_which_then_answers_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let a = start_server(&dir.path().join("a")).await;
    let mut ca = connect(&a.url()).await;
    fill(&mut ca).await;
    let file = dir.path().join("backup.bin");
    let written = backup::backup(&mut ca, &a.url(), &file).await.unwrap();
    assert_eq!(
        (
            written.events,
            written.models,
            written.declared_constraints,
            written.configs
        ),
        (24, 1, 2, 1)
    );
    assert!(written.skipped_models.is_empty());
    assert!(!Path::new(&format!("{}.partial", file.display())).exists());
    let checked = backup::verify(&file).unwrap();
    assert_eq!(checked.events, 24);
    assert_eq!(checked.bytes, std::fs::metadata(&file).unwrap().len());

    let b = start_server(&dir.path().join("b")).await;
    let mut cb = connect(&b.url()).await;
    let restored = backup::restore(&mut cb, &file, false).await.unwrap();
    assert_eq!(
        (
            restored.events,
            restored.models,
            restored.declared_constraints,
            restored.configs
        ),
        (24, 1, 2, 1)
    );

    // Events: same types, poses, actions, times, sources, in the same order.
    let (ea, eb) = (all_events(&mut ca).await, all_events(&mut cb).await);
    assert_eq!(ea.len(), 24);
    assert_eq!(ea, eb);
    assert_eq!(
        ea[0].time.unwrap().seconds,
        1_750_000_000,
        "times are the original ones"
    );

    // Constraints: the learned ones learned again alike, the declared ones
    // declared again alike (ids, ε and whether it follows the type's).
    let (ka, kb) = (
        all_constraints(&mut ca).await,
        all_constraints(&mut cb).await,
    );
    let learned = ka
        .iter()
        .filter(|c| c.origin == pb::ConstraintOrigin::Learned as i32)
        .count();
    assert!(learned >= 2, "both types learned a constraint: {ka:#?}");
    assert_eq!(
        ka.into_iter()
            .map(without_declaration_times)
            .collect::<Vec<_>>(),
        kb.into_iter()
            .map(without_declaration_times)
            .collect::<Vec<_>>()
    );
    for client in [&mut ca, &mut cb] {
        client.configure_object("rotorcap", 0.07).await.unwrap();
        let declared = all_constraints(client)
            .await
            .into_iter()
            .filter(|c| c.origin == pb::ConstraintOrigin::Declared as i32)
            .map(|c| (c.id, c.epsilon))
            .collect::<Vec<_>>();
        assert_eq!(
            declared,
            vec![
                ("bracket/declared-point-0".to_owned(), 0.03),
                ("rotorcap/declared-point-0".to_owned(), 0.07),
            ]
        );
    }

    // Stable poses follow from the events.
    assert_eq!(
        ca.stable_poses("rotorcap").await.unwrap(),
        cb.stable_poses("rotorcap").await.unwrap()
    );

    // The model, registered again from the same mesh.
    let (ma, mb) = (
        ca.list_models().await.unwrap(),
        cb.list_models().await.unwrap(),
    );
    assert_eq!(mb.len(), 1);
    assert_eq!(mb[0].object_type, "rotorcap");
    assert_eq!(mb[0].diameter, ma[0].diameter);
    assert_eq!(mb[0].triangles, ma[0].triangles);
    assert_eq!(
        cb.export_model("rotorcap").await.unwrap().mesh,
        rotorcap_mesh().to_stl_bytes()
    );

    // The ε configured on A (0.05, then 0.07 on both above).
    assert_eq!(
        ca.list_object_configs().await.unwrap(),
        cb.list_object_configs().await.unwrap()
    );

    // A second restore into B, now full, is refused and changes nothing.
    let e = backup::restore(&mut cb, &file, false).await.unwrap_err();
    assert!(matches!(e, BackupError::NotEmpty { .. }), "{e}");
    assert!(e.to_string().contains("--force"), "{e}");
    assert_eq!(all_events(&mut cb).await.len(), 24);
    // With --force it adds to what is there.
    let forced = backup::restore(&mut cb, &file, true).await.unwrap();
    assert_eq!(forced.events, 24);
    assert_eq!(all_events(&mut cb).await.len(), 48);

    a.stop().await.unwrap();
    b.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated_or_corrupt_backups_import_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let a = start_server(&dir.path().join("a")).await;
    let mut ca = connect(&a.url()).await;
    fill(&mut ca).await;
    let file = dir.path().join("backup.bin");
    backup::backup(&mut ca, &a.url(), &file).await.unwrap();
    let bytes = std::fs::read(&file).unwrap();

    let c = start_server(&dir.path().join("c")).await;
    let mut cc = connect(&c.url()).await;

    // Cut off in the last records (the declared constraints and trailer).
    let cut = dir.path().join("cut.bin");
    std::fs::write(&cut, &bytes[..bytes.len() - 40]).unwrap();
    let reason = damaged(backup::restore(&mut cc, &cut, false).await.unwrap_err());
    assert!(
        reason.contains("truncated") || reason.contains("cut off"),
        "{reason}"
    );
    assert_empty(&mut cc).await;

    // One byte changed among the events: only the checksum can tell.
    let mut flipped = bytes.clone();
    let at = bytes.len() - 600;
    flipped[at] ^= 0x01;
    let bad = dir.path().join("bad.bin");
    std::fs::write(&bad, &flipped).unwrap();
    let e = backup::restore(&mut cc, &bad, false).await.unwrap_err();
    assert!(matches!(e, BackupError::Damaged { .. }), "{e}");
    assert_empty(&mut cc).await;

    // Not a backup at all.
    let other = dir.path().join("other.bin");
    std::fs::write(&other, b"solid cube\n").unwrap();
    let e = backup::restore(&mut cc, &other, false).await.unwrap_err();
    assert!(matches!(e, BackupError::NotABackup { .. }), "{e}");

    // A model exported, then forgotten with its type: no mesh is left.
    ca.forget_object("rotorcap").await.unwrap();
    let e = ca.export_model("rotorcap").await.unwrap_err();
    assert!(
        matches!(&e, ClientError::Status(s) if s.code() == tonic::Code::NotFound),
        "{e}"
    );
    a.stop().await.unwrap();
    c.stop().await.unwrap();
}
