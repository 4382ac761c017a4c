//! Cloud decoding: an arbitrary PointCloud2 header (point_step, width,
//! height, the point limit) and data, posed by an arbitrary sensor pose that
//! passes the service's pose validation. Never panics; a cloud that is
//! accepted reads back exactly what its bytes say, `to_world` gives finite
//! points (agreeing with an f64 reference), and segmenting against fixed
//! constraints gives members within ε (and every point well inside ε).
#![no_main]

use arbitrary::Arbitrary;
use libfuzzer_sys::fuzz_target;
use locus_server::cloud::{self, CloudView};
use locus_server::constraints::{
    BeltConstraint, Constraint, ConstraintId, FixtureConstraint, Geometry, PointConstraint,
    Provenance, Role, TableConstraint,
};
use locus_server::events::{self, ObjectType, Timestamp};
use locus_server::segment::Segmenter;
use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

#[derive(Arbitrary, Debug)]
enum Shape {
    Unorganised,
    Row,
    Column,
    Given(u32, u32),
}

#[derive(Arbitrary, Debug)]
enum Pose {
    Identity,
    /// Roll, pitch, yaw in 1/100 rad; translation in mm.
    Small([i16; 3], [i16; 3]),
    /// Validated like `SegmentRequest.sensor_pose`.
    Raw([f64; 3], [f64; 4]),
}

#[derive(Arbitrary, Debug)]
enum Data {
    Bytes(Vec<u8>),
    /// Points in mm, encoded with `pad` extra bytes per record (garbage
    /// padding from `fill`).
    Points {
        pad: u8,
        fill: u8,
        points: Vec<[i16; 3]>,
    },
}

#[derive(Arbitrary, Debug)]
struct Input {
    point_step: u32,
    shape: Shape,
    max_points: Option<u16>,
    pose: Pose,
    constraints: u8,
    data: Data,
}

fn constraint(id: &str, geometry: Geometry, epsilon: f64, retired: bool) -> Constraint {
    Constraint {
        id: ConstraintId(id.to_owned()),
        object_type: ObjectType::try_new("part").expect("valid"),
        geometry: geometry.validate().expect("a valid fixed geometry"),
        stable_pose: None,
        epsilon,
        support: 10,
        first_seen: Timestamp(0),
        last_seen: Timestamp(0),
        origin: Provenance::Learned,
        rms_residual: 0.0,
        retired,
        role: Role::Source,
    }
}

fn fixed_constraints(mask: u8) -> Vec<Constraint> {
    let all = vec![
        constraint(
            "part/point-0",
            Geometry::Point(PointConstraint {
                center: Point3::new(0.0, 0.0, 1.0),
            }),
            0.12,
            false,
        ),
        constraint(
            "part/belt-0",
            Geometry::Belt(BeltConstraint {
                point: Point3::new(0.0, 0.5, 0.8),
                direction: Unit::new_normalize(Vector3::new(1.0, 0.2, 0.0)),
                t_min: -1.0,
                t_max: 1.5,
            }),
            0.1,
            false,
        ),
        constraint(
            "part/table-0",
            Geometry::Table(TableConstraint {
                point: Point3::new(0.0, 0.0, 0.0),
                normal: Vector3::z_axis(),
                axis_u: Vector3::x_axis(),
                axis_w: Vector3::y_axis(),
                u_min: -2.0,
                u_max: 2.0,
                w_min: -1.0,
                w_max: 3.0,
            }),
            0.05,
            false,
        ),
        constraint(
            "part/fixture-0",
            Geometry::Fixture(FixtureConstraint {
                origin: Point3::new(0.5, -0.5, 0.75),
                span1: Vector3::new(0.1, 0.0, 0.0),
                span2: Vector3::new(0.0, 0.08, 0.01),
                n_min: -1,
                n_max: 3,
                m_min: 0,
                m_max: 2,
                slots: Vec::new(),
            }),
            0.03,
            false,
        ),
        constraint(
            "part/point-1",
            Geometry::Point(PointConstraint {
                center: Point3::new(0.2, 0.0, 1.0),
            }),
            0.2,
            true,
        ),
    ];
    all.into_iter()
        .enumerate()
        .filter(|(i, _)| mask & (1 << i) != 0 || mask == 0)
        .map(|(_, c)| c)
        .collect()
}

fn pose(p: &Pose) -> Option<Isometry3<f64>> {
    match p {
        Pose::Identity => Some(Isometry3::identity()),
        Pose::Small(rpy, t) => Some(Isometry3::from_parts(
            Translation3::new(
                f64::from(t[0]) * 1e-3,
                f64::from(t[1]) * 1e-3,
                f64::from(t[2]) * 1e-3,
            ),
            UnitQuaternion::from_euler_angles(
                f64::from(rpy[0]) * 1e-2,
                f64::from(rpy[1]) * 1e-2,
                f64::from(rpy[2]) * 1e-2,
            ),
        )),
        Pose::Raw(t, q) => events::try_pose(*t, *q).ok(),
    }
}

fn decode(record: &[u8]) -> [f32; 3] {
    std::array::from_fn(|k| {
        f32::from_le_bytes(record[4 * k..4 * k + 4].try_into().expect("4 bytes"))
    })
}

fn same(a: [f32; 3], b: [f32; 3]) -> bool {
    (0..3).all(|k| a[k].to_bits() == b[k].to_bits())
}

fuzz_target!(|input: Input| {
    // Small steps are the interesting ones; keep large ones possible.
    let point_step = if input.point_step & 0x8000_0000 != 0 {
        input.point_step & 0x7fff_ffff
    } else {
        input.point_step % 48
    };
    let bytes: Vec<u8> = match &input.data {
        Data::Bytes(b) => b.clone(),
        Data::Points { pad, fill, points } => {
            let step = 12 + usize::from(pad % 20);
            let pts: Vec<[f32; 3]> = points
                .iter()
                .map(|p| p.map(|c| f32::from(c) * 1e-3))
                .collect();
            let mut data = cloud::encode(&pts, step);
            for record in data.chunks_exact_mut(step) {
                record[12..].fill(*fill);
            }
            data
        }
    };
    let step_usize = point_step.max(1) as usize;
    let points = bytes.len() / step_usize;
    let (width, height) = match input.shape {
        Shape::Unorganised => (0, 0),
        Shape::Row => (points as u32, 1),
        Shape::Column => (1, points as u32),
        Shape::Given(w, h) => (w, h),
    };
    let max_points = input.max_points.map_or(1_000_000, usize::from);
    let Ok(view) = CloudView::try_new(&bytes, point_step, width, height, max_points) else {
        return;
    };

    // What the bytes say.
    let step = view.point_step();
    assert_eq!(step, point_step as usize);
    assert!(step >= cloud::MIN_POINT_STEP);
    assert_eq!(bytes.len() % step, 0);
    assert_eq!(view.len(), bytes.len() / step);
    assert!(view.len() <= max_points);
    // The point: `is_empty` agrees with the length.
    #[allow(clippy::len_zero)]
    let empty_by_len = view.len() == 0;
    assert_eq!(view.is_empty(), empty_by_len);
    if width != 0 || height != 0 {
        assert_eq!(u64::from(width) * u64::from(height), view.len() as u64);
    }
    let mut n = 0;
    for (i, p) in view.iter().enumerate() {
        let want = decode(&bytes[i * step..i * step + 12]);
        assert!(same(p, want), "record {i}: {p:?} vs {want:?}");
        assert!(same(view.get(i).expect("in range"), want));
        n += 1;
    }
    assert_eq!(n, view.len());
    assert_eq!(view.get(view.len()), None);
    assert_eq!(view.get(usize::MAX), None);

    let Some(world_from_sensor) = pose(&input.pose) else {
        return;
    };
    let world = cloud::to_world(&view, &world_from_sensor);
    let finite_in = view
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .count();
    assert!(world.points.len() <= finite_in);
    assert_eq!(world.points.len() + world.non_finite, view.len());
    for p in &world.points {
        assert!(p.iter().all(|c| c.is_finite()), "world point {p:?}");
    }
    // Against an f64 reference, in lockstep when no finite record was
    // dropped, for the points of moderate size (all of them in a real cell).
    let lockstep = world.points.len() == finite_in;
    let finite_records = view.iter().filter(|p| p.iter().all(|c| c.is_finite()));
    for (p, got) in finite_records.zip(&world.points).filter(|_| lockstep) {
        let want =
            world_from_sensor * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if !want.iter().all(|c| c.abs() < 1e30) {
            continue;
        }
        let scale = 1.0
            + p.iter().map(|c| f64::from(c.abs())).sum::<f64>()
            + world_from_sensor.translation.vector.abs().sum();
        for k in 0..3 {
            assert!(
                (f64::from(got[k]) - want[k]).abs() <= 1e-5 * scale,
                "{p:?} → {got:?}, want {want}"
            );
        }
    }

    // Segment: regions in order, members within ε (f32 slack), and every
    // point well inside ε kept.
    let constraints = fixed_constraints(input.constraints);
    let active: Vec<&Constraint> = constraints.iter().filter(|c| !c.retired).collect();
    let segmenter = Segmenter::new(&constraints);
    let s = segmenter.segment(&view, &world_from_sensor);
    assert_eq!(s.regions.len(), active.len());
    assert_eq!(s.points_in, view.len());
    assert_eq!(s.non_finite, view.len() - finite_in);
    assert!(s.points_kept <= finite_in);
    for (region, c) in s.regions.iter().zip(&active) {
        assert_eq!(region.constraint_id, c.id);
        assert!(region.count() <= s.points_kept);
        for p in &region.points {
            assert!(p.iter().all(|c| c.is_finite()));
            let d = c.geometry.distance(&Point3::new(
                f64::from(p[0]),
                f64::from(p[1]),
                f64::from(p[2]),
            ));
            assert!(d < c.epsilon + 1e-3, "{p:?} is {d} m from {}", c.id);
        }
        let inside = world
            .points
            .iter()
            .filter(|p| p.iter().all(|c| c.abs() < 50.0))
            .filter(|p| {
                c.geometry.distance(&Point3::new(
                    f64::from(p[0]),
                    f64::from(p[1]),
                    f64::from(p[2]),
                )) < c.epsilon - 1e-3
            })
            .count();
        assert!(
            inside <= region.count(),
            "{}: {inside} points well inside, {} in the region",
            c.id,
            region.count()
        );
    }
});
