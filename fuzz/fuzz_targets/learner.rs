//! The learner fed arbitrary event sequences. Every event goes through the
//! service's validation (`convert::pose_event`, and `convert::declaration`
//! for declared constraints) first: only what the door accepts reaches the
//! learner. After every step: no panic, every constraint (active, declared,
//! retired, and every reported change) has finite parameters, unit vectors,
//! non-empty ranges and a bounded fixture, ε in range, finite RMS; every
//! stable pose has unit axes. The learner's serde snapshot taken at a chosen
//! step round-trips equal, and continuing the restored copy with the rest
//! of the sequence ends equal to the original.
#![no_main]

use arbitrary::Arbitrary;
use libfuzzer_sys::fuzz_target;
use locus_proto::v1 as pb;
use locus_server::constraints::{Constraint, Geometry, MAX_FIXTURE_SLOTS};
use locus_server::events::{EventId, ObjectType, StoredEvent, Timestamp};
use locus_server::learner::{ConstraintChange, Learner, LearnerConfig, MAX_EPSILON};
use locus_server::service::convert;
use nalgebra::{Unit, UnitQuaternion, Vector3};

const NOW_S: i64 = 1_765_000_000;
const NOW: Timestamp = Timestamp(NOW_S * 1_000_000_000);
const MAX_OPS: usize = 300;
/// The last two are invalid and must never reach the learner.
const TYPES: [&str; 5] = ["cap", "gear", "rotorcap", "", "bad\ntype"];

#[derive(Arbitrary, Debug)]
enum Position {
    /// A fixture-like lattice: 0.1 m × 0.08 m pitch, jitter in 0.1 mm.
    Lattice {
        n: i8,
        m: i8,
        jitter: [i8; 3],
    },
    /// Along a belt, t in mm, jitter in 0.1 mm.
    Belt {
        t: i16,
        jitter: [i8; 3],
    },
    /// On a table, in mm.
    Table {
        u: i16,
        w: i16,
        dz: i8,
    },
    /// Anywhere in a 4 m box.
    Box([u16; 3]),
    Raw([f64; 3]),
}

#[derive(Arbitrary, Debug)]
enum Orientation {
    /// Upright, yaw in 1/256 turns.
    Yaw(u8),
    /// Tilted about one of a few axes, then yawed.
    Tilt {
        axis: u8,
        angle: u8,
        yaw: u8,
    },
    Raw([f64; 4]),
}

#[derive(Arbitrary, Debug)]
enum Time {
    Unset,
    /// Seconds before now, and nanos.
    Before(u32, u32),
    Raw(i64, i32),
}

#[derive(Arbitrary, Debug)]
struct Event {
    object_type: u8,
    action: u8,
    position: Position,
    orientation: Orientation,
    time: Time,
    source_len: u16,
}

#[derive(Arbitrary, Debug)]
enum Decl {
    Point([i16; 3]),
    Belt {
        point: [i16; 3],
        direction: [i8; 3],
        t: (i16, i16),
    },
    Table {
        point: [i16; 3],
        normal: [i8; 3],
        u: (i16, i16),
        w: (i16, i16),
    },
    Fixture {
        origin: [i16; 3],
        span1: [i8; 3],
        span2: [i8; 3],
        n: (i8, i8),
        m: (i8, i8),
    },
}

#[derive(Arbitrary, Debug)]
enum Op {
    Event(Event),
    /// An event id again (a replay): ignored.
    Replay(Event),
    /// A gap in the ids (events of other stores).
    Gap(u8),
    SetEpsilon {
        object_type: u8,
        epsilon: f64,
    },
    Declare {
        object_type: u8,
        geometry: Decl,
        epsilon: f64,
        stable_pose: Option<u8>,
    },
}

#[derive(Arbitrary, Debug)]
struct Input {
    snapshot_at: u16,
    ops: Vec<Op>,
}

fn mm(v: i16) -> f64 {
    f64::from(v) * 1e-3
}

fn vec3(v: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

fn unit3(v: [i8; 3]) -> pb::Vec3 {
    let v = Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]));
    vec3(v.try_normalize(1e-9).unwrap_or_else(Vector3::z).into())
}

fn position(p: &Position) -> [f64; 3] {
    match *p {
        Position::Lattice { n, m, jitter } => [
            0.3 + 0.1 * f64::from(n) + 1e-4 * f64::from(jitter[0]),
            -0.2 + 0.08 * f64::from(m) + 1e-4 * f64::from(jitter[1]),
            0.75 + 1e-4 * f64::from(jitter[2]),
        ],
        Position::Belt { t, jitter } => [
            -0.5 + 0.8 * mm(t) + 1e-4 * f64::from(jitter[0]),
            0.6 + 0.6 * mm(t) + 1e-4 * f64::from(jitter[1]),
            0.9 + 1e-4 * f64::from(jitter[2]),
        ],
        Position::Table { u, w, dz } => {
            [mm(u) * 0.1, 1.5 + mm(w) * 0.1, 0.7 + 1e-4 * f64::from(dz)]
        }
        Position::Box(b) => b.map(|c| -2.0 + 4.0 * f64::from(c) / f64::from(u16::MAX)),
        Position::Raw(r) => r,
    }
}

fn orientation(o: &Orientation) -> [f64; 4] {
    let turn = |v: u8| f64::from(v) * std::f64::consts::TAU / 256.0;
    let q = match *o {
        Orientation::Yaw(yaw) => UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn(yaw)),
        Orientation::Tilt { axis, angle, yaw } => {
            let axis = match axis % 3 {
                0 => Vector3::x_axis(),
                1 => Vector3::y_axis(),
                _ => Unit::new_normalize(Vector3::new(1.0, 1.0, 0.0)),
            };
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn(yaw))
                * UnitQuaternion::from_axis_angle(&axis, turn(angle) / 2.0)
        }
        Orientation::Raw(q) => return q,
    };
    let c = q.quaternion().coords;
    [c.x, c.y, c.z, c.w]
}

fn event_proto(e: &Event) -> pb::PoseEvent {
    let p = position(&e.position);
    let q = orientation(&e.orientation);
    pb::PoseEvent {
        object_type: TYPES[usize::from(e.object_type) % TYPES.len()].to_owned(),
        pose: Some(pb::Pose {
            position: Some(vec3(p)),
            orientation: Some(pb::Quaternion {
                x: q[0],
                y: q[1],
                z: q[2],
                w: q[3],
            }),
        }),
        action: i32::from(e.action % 6),
        time: match e.time {
            Time::Unset => None,
            Time::Before(s, nanos) => Some(prost_types::Timestamp {
                seconds: NOW_S - i64::from(s % 1_000_000),
                nanos: (nanos % 1_000_000_000) as i32,
            }),
            Time::Raw(seconds, nanos) => Some(prost_types::Timestamp { seconds, nanos }),
        },
        source: "s".repeat(usize::from(e.source_len % 300)),
    }
}

fn declaration_proto(
    object_type: u8,
    g: &Decl,
    epsilon: f64,
    stable_pose: Option<u8>,
) -> pb::Constraint {
    use pb::constraint::Geometry as G;
    // The door refuses an UNSPECIFIED kind: say the geometry's.
    let kind = match g {
        Decl::Point(_) => pb::ConstraintKind::Point,
        Decl::Belt { .. } => pb::ConstraintKind::Belt,
        Decl::Table { .. } => pb::ConstraintKind::Table,
        Decl::Fixture { .. } => pb::ConstraintKind::Fixture,
    };
    let p = |v: [i16; 3]| vec3(v.map(|c| mm(c) * 10.0));
    let geometry = match g {
        Decl::Point(c) => G::Point(pb::PointGeometry {
            center: Some(p(*c)),
        }),
        Decl::Belt {
            point,
            direction,
            t,
        } => G::Belt(pb::BeltGeometry {
            point: Some(p(*point)),
            direction: Some(unit3(*direction)),
            t_min: mm(t.0) * 10.0,
            t_max: mm(t.1) * 10.0,
        }),
        Decl::Table {
            point,
            normal,
            u,
            w,
        } => {
            let n = unit3(*normal);
            let nv = Vector3::new(n.x, n.y, n.z);
            let seed = if nv.x.abs() > 0.9 {
                Vector3::y()
            } else {
                Vector3::x()
            };
            let au = (seed - nv * nv.dot(&seed)).normalize();
            let aw = nv.cross(&au);
            G::Table(pb::TableGeometry {
                point: Some(p(*point)),
                normal: Some(n),
                axis_u: Some(vec3(au.into())),
                axis_w: Some(vec3(aw.into())),
                u_min: mm(u.0) * 10.0,
                u_max: mm(u.1) * 10.0,
                w_min: mm(w.0) * 10.0,
                w_max: mm(w.1) * 10.0,
            })
        }
        Decl::Fixture {
            origin,
            span1,
            span2,
            n,
            m,
        } => G::Fixture(pb::FixtureGeometry {
            origin: Some(p(*origin)),
            span1: Some(vec3(span1.map(|c| f64::from(c) * 2e-3))),
            span2: Some(vec3(span2.map(|c| f64::from(c) * 2e-3))),
            n_min: i32::from(n.0),
            n_max: i32::from(n.1),
            m_min: i32::from(m.0),
            m_max: i32::from(m.1),
            slots: Vec::new(),
        }),
    };
    pb::Constraint {
        object_type: TYPES[usize::from(object_type) % TYPES.len()].to_owned(),
        kind: kind.into(),
        geometry: Some(geometry),
        epsilon,
        structured: stable_pose.is_some(),
        stable_pose_id: u32::from(stable_pose.unwrap_or(0)),
        ..Default::default()
    }
}

fn finite(what: &str, c: &Constraint, v: f64) {
    assert!(v.is_finite(), "{}: {what} is {v}: {c:?}", c.id);
}

fn unit(what: &str, c: &Constraint, v: &Unit<Vector3<f64>>) {
    for x in v.iter() {
        finite(what, c, *x);
    }
    assert!(
        (v.norm() - 1.0).abs() <= 1e-6,
        "{}: |{what}| = {}: {c:?}",
        c.id,
        v.norm()
    );
}

fn check_constraint(c: &Constraint) {
    assert!(
        c.epsilon.is_finite() && c.epsilon > 0.0 && c.epsilon <= MAX_EPSILON,
        "{}: epsilon {}",
        c.id,
        c.epsilon
    );
    finite("rms_residual", c, c.rms_residual);
    assert!(c.rms_residual >= 0.0, "{}: rms {}", c.id, c.rms_residual);
    match &c.geometry {
        Geometry::Point(p) => p.center.iter().for_each(|x| finite("center", c, *x)),
        Geometry::Belt(b) => {
            b.point.iter().for_each(|x| finite("point", c, *x));
            unit("direction", c, &b.direction);
            finite("t_min", c, b.t_min);
            finite("t_max", c, b.t_max);
            assert!(b.t_min <= b.t_max, "{}: t {}..{}", c.id, b.t_min, b.t_max);
        }
        Geometry::Table(t) => {
            t.point.iter().for_each(|x| finite("point", c, *x));
            unit("normal", c, &t.normal);
            unit("axis_u", c, &t.axis_u);
            unit("axis_w", c, &t.axis_w);
            for (name, v) in [
                ("u_min", t.u_min),
                ("u_max", t.u_max),
                ("w_min", t.w_min),
                ("w_max", t.w_max),
            ] {
                finite(name, c, v);
            }
            assert!(
                t.u_min <= t.u_max && t.w_min <= t.w_max,
                "{}: empty extent {t:?}",
                c.id
            );
        }
        Geometry::Fixture(f) => {
            f.origin.iter().for_each(|x| finite("origin", c, *x));
            f.span1.iter().for_each(|x| finite("span1", c, *x));
            f.span2.iter().for_each(|x| finite("span2", c, *x));
            assert!(
                f.span1.norm() > 0.0 && f.span2.norm() > 0.0,
                "{}: zero span",
                c.id
            );
            assert!(
                f.n_min <= f.n_max && f.m_min <= f.m_max,
                "{}: empty range {f:?}",
                c.id
            );
            assert!(
                f.node_count() <= MAX_FIXTURE_SLOTS,
                "{}: {} nodes",
                c.id,
                f.node_count()
            );
            for s in &f.slots {
                assert!(
                    (f.n_min..=f.n_max).contains(&s.n) && (f.m_min..=f.m_max).contains(&s.m),
                    "{}: slot ({}, {}) outside {f:?}",
                    c.id,
                    s.n,
                    s.m
                );
            }
        }
    }
}

fn check(learner: &Learner, changes: &[ConstraintChange]) {
    for c in learner.constraints() {
        check_constraint(c);
    }
    for change in changes {
        match change {
            ConstraintChange::Created(c) | ConstraintChange::Updated(c) => {
                check_constraint(c);
                assert!(!c.retired, "{}: reported live but retired", c.id);
            }
            ConstraintChange::Retired(c) => {
                check_constraint(c);
                assert!(c.retired, "{}: reported retired but not flagged", c.id);
            }
        }
    }
    for label in &TYPES[..3] {
        let t = ObjectType::try_new(*label).expect("valid");
        for c in learner.constraints_of(&t) {
            assert!(!c.retired, "{}: retired among the active", c.id);
            assert_eq!(&c.object_type, &t);
        }
        let e = learner.epsilon(&t);
        assert!(e.is_finite() && e > 0.0 && e <= MAX_EPSILON);
        for (i, sp) in learner.stable_poses(&t).iter().enumerate() {
            assert_eq!(sp.id.0 as usize, i);
            for (name, v) in [
                ("axis_in_object", &sp.axis_in_object),
                ("support_normal", &sp.support_normal),
            ] {
                assert!(
                    v.iter().all(|x| x.is_finite()) && (v.norm() - 1.0).abs() <= 1e-6,
                    "stable pose {i} of {label}: |{name}| = {}: {sp:?}",
                    v.norm()
                );
            }
            assert!(
                sp.spread.is_finite() && sp.spread >= 0.0,
                "spread {}",
                sp.spread
            );
            assert!(sp.count >= 1);
            let q = sp.example.rotation.quaternion();
            assert!((q.norm() - 1.0).abs() <= 1e-6);
        }
    }
}

/// Applies one op; `next_id` is the next event id.
fn apply(learner: &mut Learner, op: &Op, next_id: &mut u64) {
    let changes = match op {
        Op::Event(e) | Op::Replay(e) => {
            let id = match op {
                Op::Replay(_) => next_id.saturating_sub(1).max(1),
                _ => {
                    *next_id += 1;
                    *next_id - 1
                }
            };
            let Ok(event) = convert::pose_event(&event_proto(e), "e", NOW) else {
                return;
            };
            learner.observe(&StoredEvent {
                id: EventId(id),
                event,
            })
        }
        Op::Gap(n) => {
            *next_id += u64::from(*n);
            return;
        }
        Op::SetEpsilon {
            object_type,
            epsilon,
        } => {
            let Ok(t) = ObjectType::try_new(TYPES[usize::from(*object_type) % TYPES.len()]) else {
                return;
            };
            match learner.set_epsilon(&t, *epsilon) {
                Ok(changes) => changes,
                Err(_) => return,
            }
        }
        Op::Declare {
            object_type,
            geometry,
            epsilon,
            stable_pose,
        } => {
            let c = declaration_proto(*object_type, geometry, *epsilon, *stable_pose);
            let Ok(d) = convert::declaration(&c, "c") else {
                return;
            };
            match learner.declare(d.object_type, d.geometry, d.epsilon, d.stable_pose, NOW) {
                Ok(c) => vec![ConstraintChange::Created(c)],
                Err(_) => return,
            }
        }
    };
    check(learner, &changes);
}

fn snapshot_round_trip(learner: &Learner) -> Learner {
    let bytes = serde_json::to_vec(learner).expect("the learner serialises");
    let back: Learner = serde_json::from_slice(&bytes)
        .unwrap_or_else(|e| panic!("the learner snapshot does not deserialise: {e}"));
    assert!(
        back == *learner,
        "the snapshot round trip changed the learner"
    );
    back
}

fuzz_target!(|input: Input| {
    let ops = &input.ops[..input.ops.len().min(MAX_OPS)];
    let at = usize::from(input.snapshot_at) % (ops.len() + 1);
    let mut learner = Learner::new(LearnerConfig::default());
    let mut next_id = 1u64;
    for op in &ops[..at] {
        apply(&mut learner, op, &mut next_id);
    }
    let mut restored = snapshot_round_trip(&learner);
    let mut restored_id = next_id;
    for op in &ops[at..] {
        apply(&mut learner, op, &mut next_id);
        apply(&mut restored, op, &mut restored_id);
    }
    assert!(
        restored == learner,
        "snapshot + tail differs from never snapshotting"
    );
    snapshot_round_trip(&learner);
});
