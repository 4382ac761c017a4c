//! The learner's tests: the rotorcap cell, kinds and their hysteresis,
//! aging, snapshots, declared constraints and ε, and fitting properties.

use super::learned::plane_axes;
use super::*;
use crate::constraints::{FixtureConstraint, Geometry, PointConstraint, Provenance, Role};
use crate::events::{PoseEvent, Timestamp};
use nalgebra::{Isometry3, Translation3, Unit, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

/// Seeded pose events with σ = 2 mm position and 1° orientation noise.
struct Cell {
    rng: Pcg64,
    next_id: u64,
    position_noise: Normal<f64>,
    angle_noise: Normal<f64>,
}

impl Cell {
    fn new(seed: u64) -> Self {
        Self {
            rng: Pcg64::seed_from_u64(seed),
            next_id: 1,
            position_noise: Normal::new(0.0, 0.002).unwrap(),
            angle_noise: Normal::new(0.0, 1f64.to_radians()).unwrap(),
        }
    }

    /// A part resting in `base` orientation, turned by a random yaw.
    fn event(
        &mut self,
        object_type: &str,
        action: Action,
        at: Point3<f64>,
        base: UnitQuaternion<f64>,
        random_yaw: bool,
    ) -> StoredEvent {
        let noise = Vector3::new(
            self.position_noise.sample(&mut self.rng),
            self.position_noise.sample(&mut self.rng),
            self.position_noise.sample(&mut self.rng),
        );
        let yaw = if random_yaw {
            self.rng.random_range(0.0..std::f64::consts::TAU)
        } else {
            0.0
        };
        let wobble = UnitQuaternion::from_euler_angles(
            self.angle_noise.sample(&mut self.rng),
            self.angle_noise.sample(&mut self.rng),
            self.angle_noise.sample(&mut self.rng),
        );
        let rotation = wobble * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * base;
        let id = self.next_id;
        self.next_id += 1;
        StoredEvent {
            id: EventId(id),
            event: PoseEvent {
                object_type: ObjectType::try_new(object_type).unwrap(),
                world_from_object: Isometry3::from_parts(
                    Translation3::from((at + noise).coords),
                    rotation,
                ),
                action,
                time: Timestamp(1_000_000_000 * i64::try_from(id).unwrap()),
                source: String::new(),
            },
        }
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.rng.random_range(lo..hi)
    }
}

fn rotorcap() -> ObjectType {
    ObjectType::try_new("rotorcap").unwrap()
}

fn lying() -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0)
}

fn active(learner: &Learner) -> Vec<&Constraint> {
    learner.constraints_of(&rotorcap()).collect()
}

fn belt_point(t: f64) -> Point3<f64> {
    Point3::new(0.2 + t, -0.5, 0.8)
}

fn slot_point(n: i32, m: i32) -> Point3<f64> {
    Point3::new(0.9 + 0.1 * f64::from(n), 0.3 + 0.1 * f64::from(m), 0.75)
}

/// The rotorcap cell: picks along a belt in one stable pose, each placed
/// into the next slot of a 3×4 fixture, row by row.
fn rotorcap_cell(seed: u64, learner: &mut Learner) {
    let mut cell = Cell::new(seed);
    for k in 0..12 {
        let t = cell.uniform(0.0, 0.6);
        learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
        let (n, m) = (k % 3, k / 3);
        learner.observe(&cell.event("rotorcap", Action::Place, slot_point(n, m), lying(), false));
    }
}

#[test]
fn the_rotorcap_cell_is_one_belt_and_one_fixture() {
    for seed in 0..20 {
        let mut learner = Learner::new(LearnerConfig::default());
        rotorcap_cell(seed, &mut learner);

        let active = active(&learner);
        let kinds: Vec<_> = active.iter().map(|c| c.kind()).collect();
        assert_eq!(
            kinds,
            vec![ConstraintKind::Belt, ConstraintKind::Fixture],
            "seed {seed}"
        );
        // Ids count per kind and type; the fixture was briefly a belt
        // while its first row filled, so the picks' belt may be belt-1.
        assert!(active[0].id.0.starts_with("rotorcap/belt-"));
        assert!(active[1].id.0.starts_with("rotorcap/fixture-"));
        // Picks make the source, places the target.
        assert_eq!(
            (active[0].role, active[1].role),
            (Role::Source, Role::Target)
        );
        assert_eq!(active[0].stable_pose, Some(StablePoseId(0)));
        assert_eq!(active[0].support, 12);
        let Geometry::Fixture(f) = &active[1].geometry else {
            panic!("not a fixture")
        };
        assert_eq!(
            (f.n_min, f.n_max, f.m_min, f.m_max),
            (0, 2, 0, 3),
            "seed {seed}"
        );
        // 12 places with σ = 2 mm: a few mm is the statistical error.
        assert!((f.span1 - Vector3::new(0.1, 0.0, 0.0)).norm() < 0.005);
        assert!((f.span2 - Vector3::new(0.0, 0.1, 0.0)).norm() < 0.005);
        assert!((f.origin - slot_point(0, 0)).norm() < 0.005);
        assert_eq!(f.slots.len(), 12);
        assert!(f.slots.iter().all(|s| s.occupied), "seed {seed}: {f:?}");
        assert_eq!((f.slots[4].n, f.slots[4].m), (1, 1));
        assert_eq!(learner.stable_poses(&rotorcap()).len(), 1);
        assert!(learner.stable_poses(&rotorcap())[0].normal_estimated);
    }
}

#[test]
fn a_pick_at_a_slot_frees_it() {
    let mut learner = Learner::new(LearnerConfig::default());
    rotorcap_cell(1, &mut learner);
    let mut cell = Cell::new(99);
    cell.next_id = 1000;
    let changes =
        learner.observe(&cell.event("rotorcap", Action::Pick, slot_point(2, 1), lying(), false));
    let Some(ConstraintChange::Updated(c)) = changes.first() else {
        panic!("no update: {changes:?}")
    };
    let Geometry::Fixture(f) = &c.geometry else {
        panic!("not a fixture")
    };
    let free: Vec<_> = f
        .slots
        .iter()
        .filter(|s| !s.occupied)
        .map(|s| (s.n, s.m))
        .collect();
    assert_eq!(free, vec![(2, 1)]);
}

/// Events until the learner's constraint for the stream has the kind,
/// without outliers.
fn events_until(kind: ConstraintKind, seed: u64) -> Option<usize> {
    let mut cell = Cell::new(seed);
    let mut learner = Learner::new(LearnerConfig::default());
    let order = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1), (0, 2)];
    for (k, (n, m)) in order.into_iter().enumerate() {
        let at = match kind {
            ConstraintKind::Point => Point3::new(0.3, 0.1, 0.5),
            // Distinct positions spread over 0.45 m (golden-ratio steps).
            ConstraintKind::Belt => belt_point((0.3 + 0.618 * k as f64).fract() * 0.45),
            ConstraintKind::Table => {
                Point3::new(cell.uniform(0.0, 0.8), cell.uniform(0.0, 0.6), 0.7)
            }
            ConstraintKind::Fixture => slot_point(n, m),
        };
        learner.observe(&cell.event("rotorcap", Action::Pick, at, lying(), true));
        if active(&learner).iter().any(|c| c.kind() == kind) {
            return Some(k + 1);
        }
    }
    None
}

#[test]
fn kinds_come_right_after_2_3_4_and_5_events() {
    for seed in 0..20 {
        assert_eq!(events_until(ConstraintKind::Point, seed), Some(2));
        assert_eq!(events_until(ConstraintKind::Fixture, seed), Some(5));
        assert_eq!(
            events_until(ConstraintKind::Belt, seed),
            Some(3),
            "seed {seed}"
        );
    }
    // Four random positions on a table are a table unless three happen to
    // be within τ of a line; most seeds are.
    let at_four = (0..20)
        .filter(|s| events_until(ConstraintKind::Table, *s) == Some(4))
        .count();
    assert!(at_four >= 14, "{at_four} of 20");
}

#[test]
fn fitting_recovers_a_belt_a_table_and_a_fixture() {
    let mut cell = Cell::new(7);
    let mut learner = Learner::new(LearnerConfig::default());
    let direction = Vector3::new(1.0, 0.4, 0.05).normalize();
    let start = Point3::new(-0.2, 0.3, 0.6);
    for _ in 0..40 {
        let t = cell.uniform(0.0, 0.9);
        learner.observe(&cell.event(
            "rotorcap",
            Action::Pick,
            start + direction * t,
            lying(),
            true,
        ));
    }
    let normal = Vector3::new(0.05, -0.03, 1.0).normalize();
    let (u, w) = plane_axes(&Unit::new_normalize(normal));
    let table_origin = Point3::new(2.0, 2.0, 0.4);
    for _ in 0..40 {
        let at = table_origin
            + u.into_inner() * cell.uniform(-0.4, 0.4)
            + w.into_inner() * cell.uniform(-0.3, 0.3);
        learner.observe(&cell.event("rotorcap", Action::Observe, at, lying(), true));
    }
    for k in 0..12 {
        learner.observe(&cell.event(
            "rotorcap",
            Action::Place,
            slot_point(k % 4, k / 4),
            lying(),
            false,
        ));
    }
    let active = active(&learner);
    assert_eq!(active.len(), 3, "{active:#?}");
    for c in active {
        match &c.geometry {
            Geometry::Belt(b) => {
                assert!(b.direction.dot(&direction).acos() < 0.5f64.to_radians());
                let d = start - b.point;
                assert!((d - b.direction.into_inner() * d.dot(&b.direction)).norm() < 0.002);
                assert!(b.t_max - b.t_min > 0.8);
            }
            Geometry::Table(t) => {
                assert!(t.normal.dot(&normal).acos() < 0.5f64.to_radians());
                assert!((table_origin - t.point).dot(&t.normal).abs() < 0.002);
                assert_eq!(c.stable_pose, Some(StablePoseId(0)));
            }
            Geometry::Fixture(f) => {
                assert!((f.span1 - Vector3::new(0.1, 0.0, 0.0)).norm() < 0.002);
                assert!((f.span2 - Vector3::new(0.0, 0.1, 0.0)).norm() < 0.002);
                assert_eq!((f.n_max, f.m_max), (3, 2));
            }
            Geometry::Point(_) => panic!("no point here"),
        }
        assert!(c.rms_residual < 0.005);
    }
}

#[test]
fn outliers_do_not_flip_the_kind() {
    let mut cell = Cell::new(3);
    let mut learner = Learner::new(LearnerConfig::default());
    for k in 0..60 {
        let t = cell.uniform(0.0, 0.6);
        let (dx, dy, dz) = (
            cell.uniform(-0.3, 0.3),
            cell.uniform(-1.0, 1.0),
            cell.uniform(0.1, 0.3),
        );
        let far = Point3::new(3.0 + dx * 3.0, 3.0 + dy, dz * 3.0);
        let event = match k % 10 {
            // A dropped part 25 cm off the belt, within the join radius.
            3 => cell.event(
                "rotorcap",
                Action::Pick,
                belt_point(t) + Vector3::new(dx, dz, -0.1),
                lying(),
                true,
            ),
            // A part far away.
            7 => cell.event("rotorcap", Action::Pick, far, lying(), true),
            // A mislabelled orientation on the belt.
            9 => cell.event(
                "rotorcap",
                Action::Pick,
                belt_point(t),
                UnitQuaternion::identity(),
                true,
            ),
            _ => cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true),
        };
        learner.observe(&event);
        if k >= 6 {
            let active = active(&learner);
            assert_eq!(active.len(), 1, "event {k}: {active:#?}");
            assert_eq!(active[0].id.0, "rotorcap/belt-0", "event {k}");
            assert_eq!(active[0].stable_pose, Some(StablePoseId(0)));
            let Geometry::Belt(b) = &active[0].geometry else {
                panic!("not a belt")
            };
            assert!(b.direction.x.abs() > 1.0f64.to_radians().cos());
        }
    }
}

#[test]
fn a_snapshot_from_before_roles_reads_and_gets_them_back() {
    let mut learner = Learner::new(LearnerConfig::default());
    rotorcap_cell(3, &mut learner);
    let declared = learner
        .declare_with_role(
            rotorcap(),
            Geometry::Point(PointConstraint {
                center: Point3::new(1.0, 1.0, 0.8),
            }),
            None,
            None,
            Role::Observed,
            Timestamp(0),
        )
        .unwrap();
    assert_eq!(declared.role, Role::Observed);
    let mut json: serde_json::Value = serde_json::to_value(&learner).unwrap();
    // The form written before roles: no `role` in any constraint.
    fn strip(v: &mut serde_json::Value) -> usize {
        match v {
            serde_json::Value::Object(m) => {
                let here = usize::from(m.remove("role").is_some());
                here + m.values_mut().map(strip).sum::<usize>()
            }
            serde_json::Value::Array(a) => a.iter_mut().map(strip).sum(),
            _ => 0,
        }
    }
    assert!(strip(&mut json) >= 5, "constraint, reported and declared");
    let mut old: Learner = serde_json::from_value(json).unwrap();
    assert!(old.constraints().all(|c| c.role == Role::Unspecified));
    old.restore_roles();
    let roles: Vec<_> = old
        .constraints()
        .filter(|c| !c.retired)
        .map(|c| (c.kind(), c.role))
        .collect();
    assert_eq!(
        roles,
        vec![
            (ConstraintKind::Belt, Role::Source),
            (ConstraintKind::Fixture, Role::Target),
            // A declared one had no role before roles existed.
            (ConstraintKind::Point, Role::Unspecified),
        ]
    );
}

#[test]
fn a_snapshot_continued_gives_the_same_constraints() {
    let mut cell = Cell::new(11);
    let events: Vec<_> = (0..80)
        .map(|k| {
            let t = cell.uniform(0.0, 0.6);
            if k % 2 == 0 {
                cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true)
            } else {
                cell.event(
                    "rotorcap",
                    Action::Place,
                    slot_point(k % 3, (k / 3) % 4),
                    lying(),
                    false,
                )
            }
        })
        .collect();
    let mut straight = Learner::new(LearnerConfig::default());
    let mut before = Learner::new(LearnerConfig::default());
    for (k, e) in events.iter().enumerate() {
        straight.observe(e);
        if k < 37 {
            before.observe(e);
        }
    }
    let json = serde_json::to_string(&before).unwrap();
    let mut restored: Learner = serde_json::from_str(&json).unwrap();
    assert_eq!(restored, before);
    assert_eq!(restored.last_event_id(), Some(EventId(37)));
    // The replayed tail may overlap the snapshot: applied ids are skipped.
    for e in &events[30..] {
        restored.observe(e);
    }
    assert_eq!(restored, straight);
    let a: Vec<_> = restored.constraints().collect();
    let b: Vec<_> = straight.constraints().collect();
    assert_eq!(a, b);
}

#[test]
fn a_belt_moved_far_is_relearned_and_the_old_one_retired() {
    let mut cell = Cell::new(5);
    let mut learner = Learner::new(LearnerConfig::default());
    for _ in 0..30 {
        let t = cell.uniform(0.0, 0.6);
        learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
    }
    let declared = learner
        .declare(
            rotorcap(),
            Geometry::Point(PointConstraint {
                center: Point3::new(0.0, 0.0, 1.0),
            }),
            None,
            None,
            Timestamp(0),
        )
        .unwrap();
    let moved = Vector3::new(0.0, 1.5, 0.0);
    let mut retired_at = None;
    for k in 0..40 {
        let t = cell.uniform(0.0, 0.6);
        let changes = learner.observe(&cell.event(
            "rotorcap",
            Action::Pick,
            belt_point(t) + moved,
            lying(),
            true,
        ));
        if changes
            .iter()
            .any(|c| matches!(c, ConstraintChange::Retired(r) if r.id.0 == "rotorcap/belt-0"))
        {
            retired_at = Some(k + 1);
        }
        if k == 2 {
            assert!(active(&learner).iter().any(|c| c.id.0 == "rotorcap/belt-1"));
        }
    }
    assert_eq!(retired_at, Some(20));
    let ids: Vec<_> = active(&learner).iter().map(|c| c.id.0.clone()).collect();
    assert_eq!(
        ids,
        vec!["rotorcap/belt-1".to_owned(), declared.id.0.clone()]
    );
    let old = learner
        .constraint(&ConstraintId("rotorcap/belt-0".into()))
        .unwrap();
    assert!(old.retired);
    assert!(!old.contains(&(belt_point(0.3) + moved)));
    assert!(!learner.constraint(&declared.id).unwrap().retired);
}

#[test]
fn emptying_a_large_fixture_by_picks_does_not_retire_the_belt() {
    let mut cell = Cell::new(12);
    let mut learner = Learner::new(LearnerConfig::default());
    for _ in 0..10 {
        let t = cell.uniform(0.0, 0.6);
        learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
    }
    // 25 picks in a row from a 5 × 5 fixture: a newer pick constraint,
    // but of another kind.
    for k in 0..25 {
        let at = slot_point(k % 5, k / 5);
        learner.observe(&cell.event("rotorcap", Action::Pick, at, lying(), false));
    }
    let kinds: Vec<_> = active(&learner).iter().map(|c| c.kind()).collect();
    assert_eq!(kinds, vec![ConstraintKind::Belt, ConstraintKind::Fixture]);
    assert!(
        learner
            .constraints()
            .all(|c| !c.retired || c.kind() != ConstraintKind::Belt)
    );
}

#[test]
fn a_belt_moved_near_stops_cropping_the_old_place() {
    let mut cell = Cell::new(6);
    let mut learner = Learner::new(LearnerConfig::default());
    for _ in 0..30 {
        let t = cell.uniform(0.0, 0.6);
        learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
    }
    let moved = Vector3::new(0.0, 0.3, 0.0);
    for _ in 0..30 {
        let t = cell.uniform(0.0, 0.6);
        learner.observe(&cell.event(
            "rotorcap",
            Action::Pick,
            belt_point(t) + moved,
            lying(),
            true,
        ));
    }
    let active = active(&learner);
    assert!(
        active.iter().all(|c| !c.contains(&belt_point(0.3))),
        "{active:#?}"
    );
    assert!(
        active
            .iter()
            .any(|c| c.kind() == ConstraintKind::Belt && c.contains(&(belt_point(0.3) + moved)))
    );
}

#[test]
fn several_stable_poses_make_an_unstructured_table() {
    let mut cell = Cell::new(8);
    let mut learner = Learner::new(LearnerConfig::default());
    for k in 0..30 {
        let at = Point3::new(cell.uniform(0.0, 0.5), cell.uniform(0.0, 0.4), 0.7);
        let base = if k % 2 == 0 {
            lying()
        } else {
            UnitQuaternion::identity()
        };
        learner.observe(&cell.event("rotorcap", Action::Pick, at, base, true));
    }
    let active = active(&learner);
    assert_eq!(active.len(), 1);
    assert_eq!(active[0].kind(), ConstraintKind::Table);
    assert_eq!(active[0].stable_pose, None);
    assert_eq!(learner.stable_poses(&rotorcap()).len(), 2);
    assert_eq!(
        learner.classify_stable_pose(&rotorcap(), &lying()),
        Some(StablePoseId(0))
    );
}

#[test]
fn declare_and_epsilon_are_validated() {
    let mut learner = Learner::new(LearnerConfig::default());
    let err = learner
        .declare(
            rotorcap(),
            Geometry::Point(PointConstraint {
                center: Point3::new(f64::INFINITY, 0.0, 0.0),
            }),
            None,
            None,
            Timestamp(0),
        )
        .unwrap_err();
    assert!(err.to_string().contains("center.x"), "{err}");
    let err = learner
        .declare(
            rotorcap(),
            Geometry::Point(PointConstraint {
                center: Point3::origin(),
            }),
            Some(-1.0),
            None,
            Timestamp(0),
        )
        .unwrap_err();
    assert_eq!(err, LearnerError::InvalidEpsilon(-1.0));
    let err = learner
        .declare(
            rotorcap(),
            Geometry::Point(PointConstraint {
                center: Point3::origin(),
            }),
            None,
            Some(StablePoseId(3)),
            Timestamp(0),
        )
        .unwrap_err();
    assert_eq!(err, LearnerError::UnknownStablePose(3, "rotorcap".into()));
    assert!(learner.set_epsilon(&rotorcap(), f64::NAN).is_err());
    let bad = LearnerConfig {
        join_factor: -1.0,
        ..LearnerConfig::default()
    };
    let err = Learner::try_new(bad).unwrap_err();
    assert!(err.to_string().contains("join_factor is -1"), "{err}");
    assert!(Learner::try_new(LearnerConfig::default()).is_ok());
    let c = learner
        .declare(
            rotorcap(),
            Geometry::Point(PointConstraint {
                center: Point3::origin(),
            }),
            None,
            None,
            Timestamp(0),
        )
        .unwrap();
    assert_eq!(c.id.0, "rotorcap/declared-point-0");
    assert_eq!(c.origin, Provenance::Declared);
    let changes = learner.set_epsilon(&rotorcap(), 0.05).unwrap();
    assert_eq!(changes.len(), 1);
    assert_eq!(learner.epsilon(&rotorcap()), 0.05);
    assert_eq!(active(&learner)[0].epsilon, 0.05);
    let forgotten = learner.forget(&rotorcap());
    assert!(matches!(&forgotten[..], [ConstraintChange::Retired(c)] if c.retired));
    assert_eq!(learner.constraints().count(), 0);
}

#[test]
fn the_fill_order_is_learned_and_a_place_into_a_full_slot_empties_the_fixture() {
    let mut learner = Learner::new(LearnerConfig::default());
    let declared = learner
        .declare_with_role(
            rotorcap(),
            Geometry::Fixture(FixtureConstraint {
                origin: slot_point(0, 0),
                span1: Vector3::new(0.1, 0.0, 0.0),
                span2: Vector3::new(0.0, 0.1, 0.0),
                n_min: 0,
                n_max: 1,
                m_min: 0,
                m_max: 1,
                slots: Vec::new(),
            }),
            Some(0.05),
            None,
            Role::Target,
            Timestamp(0),
        )
        .unwrap();
    let fixture = |learner: &Learner| -> FixtureConstraint {
        match learner.constraint(&declared.id).map(|c| &c.geometry) {
            Some(Geometry::Fixture(f)) => f.clone(),
            _ => panic!("no declared fixture"),
        }
    };
    let mut cell = Cell::new(8);
    // Filled backwards: slot order is (0,0) (1,0) (0,1) (1,1).
    for (n, m) in [(1, 1), (0, 1), (1, 0), (0, 0)] {
        learner.observe(&cell.event("rotorcap", Action::Place, slot_point(n, m), lying(), false));
    }
    let f = fixture(&learner);
    assert!(f.slots.iter().all(|s| s.occupied));
    assert_eq!(f.fill_order(), vec![3, 2, 1, 0]);
    // An observation of a full slot is no swap.
    learner.observe(&cell.event(
        "rotorcap",
        Action::Observe,
        slot_point(0, 1),
        lying(),
        false,
    ));
    assert!(fixture(&learner).slots.iter().all(|s| s.occupied));
    // A place into a full slot: the fixture was swapped for an empty one.
    learner.observe(&cell.event("rotorcap", Action::Place, slot_point(1, 1), lying(), false));
    let f = fixture(&learner);
    let occupied: Vec<_> = f.slots.iter().map(|s| s.occupied).collect();
    assert_eq!(occupied, vec![false, false, false, true]);
    // The refilled slot goes last; the next free one is the next of the
    // last fill.
    let order = f.fill_order();
    assert_eq!(order, vec![2, 1, 0, 3]);
    let next = order.iter().find(|&&i| !f.slots[i].occupied);
    assert_eq!(next, Some(&2));
}

#[test]
fn declared_fixture_slots_fill_and_free_and_count_support() {
    let mut learner = Learner::new(LearnerConfig::default());
    let declared = learner
        .declare(
            rotorcap(),
            Geometry::Fixture(FixtureConstraint {
                origin: slot_point(0, 0),
                span1: Vector3::new(0.1, 0.0, 0.0),
                span2: Vector3::new(0.0, 0.1, 0.0),
                n_min: 0,
                n_max: 1,
                m_min: 0,
                m_max: 1,
                slots: Vec::new(),
            }),
            Some(0.05),
            None,
            Timestamp(0),
        )
        .unwrap();
    let mut cell = Cell::new(4);
    let occupied = |learner: &Learner| -> Vec<(i32, i32)> {
        let Some(Geometry::Fixture(f)) = learner.constraint(&declared.id).map(|c| &c.geometry)
        else {
            panic!("no declared fixture")
        };
        f.slots
            .iter()
            .filter(|s| s.occupied)
            .map(|s| (s.n, s.m))
            .collect()
    };
    let changes =
        learner.observe(&cell.event("rotorcap", Action::Place, slot_point(1, 0), lying(), false));
    assert!(matches!(&changes[..], [ConstraintChange::Updated(c)] if c.id == declared.id));
    assert_eq!(occupied(&learner), vec![(1, 0)]);
    learner.observe(&cell.event("rotorcap", Action::Place, slot_point(0, 1), lying(), false));
    learner.observe(&cell.event("rotorcap", Action::Pick, slot_point(1, 0), lying(), false));
    assert_eq!(occupied(&learner), vec![(0, 1)]);
    let c = learner.constraint(&declared.id).unwrap();
    assert_eq!(c.support, 3);
    assert_eq!(c.epsilon, 0.05);
    learner.set_epsilon(&rotorcap(), 0.2).unwrap();
    assert_eq!(learner.constraint(&declared.id).unwrap().epsilon, 0.05);
}

fn learned_belt(seed: u64, direction: Vector3<f64>) -> (Learner, Constraint) {
    let mut cell = Cell::new(seed);
    let mut learner = Learner::new(LearnerConfig::default());
    let start = Point3::new(0.1, -0.2, 0.9);
    for _ in 0..12 {
        let t = cell.uniform(0.0, 0.8);
        learner.observe(&cell.event(
            "rotorcap",
            Action::Pick,
            start + direction * t,
            lying(),
            true,
        ));
    }
    let c = active(&learner)[0].clone();
    (learner, c)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn a_learned_belt_has_the_direction_and_its_members(
        seed in 0u64..1000,
        azimuth in 0.0..std::f64::consts::TAU,
        elevation in -0.3f64..0.3,
        t in 0.0f64..1.0,
        angle in 0.0..std::f64::consts::TAU,
        inside in 0.0f64..0.9,
        outside in 1.1f64..3.0,
    ) {
        let direction = Vector3::new(
            azimuth.cos() * elevation.cos(),
            azimuth.sin() * elevation.cos(),
            elevation.sin(),
        );
        let (_, c) = learned_belt(seed, direction);
        let Geometry::Belt(b) = &c.geometry else {
            return Err(TestCaseError::fail(format!("not a belt: {c:?}")));
        };
        prop_assert!(b.direction.dot(&direction).abs() > 2f64.to_radians().cos());
        // A point on the fitted segment, offset perpendicular by r.
        let along = b.point + b.direction.into_inner() * (b.t_min + t * (b.t_max - b.t_min));
        let (u, w) = plane_axes(&b.direction);
        let radial = u.into_inner() * angle.cos() + w.into_inner() * angle.sin();
        prop_assert!(c.contains(&(along + radial * inside * c.epsilon)));
        prop_assert!(!c.contains(&(along + radial * outside * c.epsilon)));
        // Beyond the grown extent along the line is outside too.
        let beyond = b.point + b.direction.into_inner() * (b.t_max + outside * c.epsilon);
        prop_assert!(!c.contains(&beyond));
    }

    #[test]
    fn a_learned_table_and_point_hold_positions_within_epsilon(
        seed in 0u64..1000,
        tilt in -0.1f64..0.1,
        x in 0.0f64..1.0,
        y in 0.0f64..1.0,
        inside in 0.0f64..0.9,
        outside in 1.1f64..3.0,
        azimuth in 0.0..std::f64::consts::TAU,
    ) {
        let mut cell = Cell::new(seed);
        let mut learner = Learner::new(LearnerConfig::default());
        let normal = Unit::new_normalize(Vector3::new(tilt, -0.5 * tilt, 1.0));
        let (u, w) = plane_axes(&normal);
        let corner = Point3::new(0.0, 0.0, 0.7);
        for _ in 0..30 {
            let at = corner + u.into_inner() * cell.uniform(0.0, 0.5) + w.into_inner() * cell.uniform(0.0, 0.4);
            learner.observe(&cell.event("rotorcap", Action::Pick, at, lying(), true));
        }
        let center = Point3::new(2.0, 2.0, 0.5);
        for _ in 0..5 {
            learner.observe(&cell.event("rotorcap", Action::Place, center, lying(), true));
        }
        let active = active(&learner);
        prop_assert_eq!(active.len(), 2);
        let Geometry::Table(t) = &active[0].geometry else {
            return Err(TestCaseError::fail(format!("not a table: {:?}", active[0])));
        };
        let c = active[0];
        // 30 positions with σ = 2 mm: the normal's standard error is
        // about 0.2°, so 2° is far out in the tail.
        prop_assert!(t.normal.dot(&normal) > 2f64.to_radians().cos(), "{:?}", c);
        let on = t.point
            + t.axis_u.into_inner() * (t.u_min + x * (t.u_max - t.u_min))
            + t.axis_w.into_inner() * (t.w_min + y * (t.w_max - t.w_min));
        prop_assert!(c.contains(&(on + t.normal.into_inner() * inside * c.epsilon)));
        prop_assert!(!c.contains(&(on + t.normal.into_inner() * outside * c.epsilon)));
        let p = active[1];
        let Geometry::Point(pc) = &p.geometry else {
            return Err(TestCaseError::fail(format!("not a point: {p:?}")));
        };
        // Five positions: about 0.9 mm standard error per axis.
        prop_assert!((pc.center - center).norm() < 0.006);
        let d = Vector3::new(azimuth.cos(), azimuth.sin(), 0.3).normalize();
        prop_assert!(p.contains(&(pc.center + d * inside * p.epsilon)));
        prop_assert!(!p.contains(&(pc.center + d * outside * p.epsilon)));
    }

    #[test]
    fn a_learned_fixture_holds_its_nodes_and_not_between_ranges(
        seed in 0u64..1000,
        yaw in -0.7f64..0.7,
        pitch in 0.06f64..0.15,
        r in 0.0f64..0.9,
    ) {
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let s1 = rotation * Vector3::new(pitch, 0.0, 0.0);
        let s2 = rotation * Vector3::new(0.0, pitch, 0.0);
        let origin = Point3::new(1.0, 0.5, 0.7);
        let mut cell = Cell::new(seed);
        let mut learner = Learner::new(LearnerConfig::default());
        for k in 0..12 {
            let at = origin + s1 * f64::from(k % 3) + s2 * f64::from(k / 3);
            learner.observe(&cell.event("rotorcap", Action::Place, at, lying(), false));
        }
        let active = active(&learner);
        prop_assert_eq!(active.len(), 1);
        let c = active[0];
        let Geometry::Fixture(f) = &c.geometry else {
            return Err(TestCaseError::fail(format!("not a fixture: {c:?}")));
        };
        prop_assert_eq!(f.slots.len(), 12);
        let spans_ok = |a: &Vector3<f64>, b: &Vector3<f64>| (a - b).norm() < 0.005 || (a + b).norm() < 0.005;
        prop_assert!((spans_ok(&f.span1, &s1) && spans_ok(&f.span2, &s2)) || (spans_ok(&f.span1, &s2) && spans_ok(&f.span2, &s1)));
        for slot in &f.slots {
            let node = f.node(slot.n, slot.m);
            prop_assert!(c.contains(&(node + Vector3::z() * r * c.epsilon)));
            prop_assert!(!c.contains(&(node + Vector3::z() * (1.0 + r) * c.epsilon * 1.05)));
        }
    }
}

/// The soak's load on one type: picks anywhere along the belt at random
/// yaws, places into random slots of the 3×4 fixture. The learner keeps
/// O(1) state per group whatever the event count (moments, not member
/// lists): after 20 000 events each group still holds at most
/// [`MAX_MEMBERS`] members, and the whole learner serializes (as its
/// snapshot does) to the bytes it took after 2 000, within 10 %.
#[test]
fn the_learners_state_stays_the_same_size_as_events_grow() {
    use crate::constraints::fit::MAX_MEMBERS;
    let mut learner = Learner::new(LearnerConfig::default());
    let mut cell = Cell::new(7);
    let mut feed = |learner: &mut Learner, events: usize| {
        for _ in 0..events / 2 {
            let t = cell.uniform(0.0, 0.6);
            learner.observe(&cell.event("rotorcap", Action::Pick, belt_point(t), lying(), true));
            let n = cell.rng.random_range(0..3);
            let m = cell.rng.random_range(0..4);
            learner.observe(&cell.event(
                "rotorcap",
                Action::Place,
                slot_point(n, m),
                lying(),
                false,
            ));
        }
    };
    let state = |learner: &Learner| {
        let groups = &learner.types[&rotorcap()].groups;
        let most_members = groups.iter().map(|g| g.members.len()).max().unwrap_or(0);
        // What a snapshot writes.
        let bytes = serde_json::to_vec(learner).expect("serializes").len();
        (groups.len(), most_members, bytes)
    };
    feed(&mut learner, 2_000);
    let (groups_2k, members_2k, bytes_2k) = state(&learner);
    feed(&mut learner, 18_000);
    let (groups_20k, members_20k, bytes_20k) = state(&learner);
    let kinds: Vec<_> = active(&learner).iter().map(|c| c.kind()).collect();
    assert_eq!(kinds, vec![ConstraintKind::Belt, ConstraintKind::Fixture]);
    assert!(active(&learner).iter().all(|c| c.support > 5_000));
    assert!(members_2k <= MAX_MEMBERS && members_20k <= MAX_MEMBERS);
    assert_eq!(groups_20k, groups_2k, "no group piles up");
    // JSON: longer counters, and floats of 15 to 17 digits either way.
    assert!(
        bytes_20k * 10 <= bytes_2k * 11,
        "the learner grew from {bytes_2k} to {bytes_20k} bytes"
    );
}
