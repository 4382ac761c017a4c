use nalgebra::{Point3, Translation3, Unit, UnitQuaternion, Vector3};
use proptest::prelude::*;

use super::*;
use crate::cloud::{CloudView, encode, is_finite3};
use crate::constraints::{
    BeltConstraint, FixtureConstraint, Geometry, PointConstraint, Provenance, TableConstraint,
};
use crate::events::{ObjectType, Timestamp};

fn constraint(id: &str, geometry: Geometry, epsilon: f64) -> Constraint {
    Constraint {
        id: ConstraintId(id.to_owned()),
        object_type: ObjectType::try_new("rotorcap").expect("valid label"),
        geometry,
        stable_pose: None,
        epsilon,
        support: 3,
        first_seen: Timestamp(0),
        last_seen: Timestamp(0),
        origin: Provenance::Declared,
        rms_residual: 0.0,
        retired: false,
        role: crate::constraints::Role::Source,
    }
}

fn ball(c: [f64; 3]) -> Geometry {
    Geometry::Point(PointConstraint {
        center: Point3::from(c),
    })
}

fn belt_x(y: f64, t_min: f64, t_max: f64) -> Geometry {
    Geometry::Belt(BeltConstraint {
        point: Point3::new(0.0, y, 0.0),
        direction: Vector3::x_axis(),
        t_min,
        t_max,
    })
}

fn table_z(z: f64, half: f64) -> Geometry {
    Geometry::Table(TableConstraint {
        point: Point3::new(0.0, 0.0, z),
        normal: Vector3::z_axis(),
        axis_u: Vector3::x_axis(),
        axis_w: Vector3::y_axis(),
        u_min: -half,
        u_max: half,
        w_min: -half,
        w_max: half,
    })
}

fn fixture(origin: [f64; 3], pitch: f64, n: i32, m: i32) -> Geometry {
    Geometry::Fixture(FixtureConstraint {
        origin: Point3::from(origin),
        span1: Vector3::new(pitch, 0.0, 0.0),
        span2: Vector3::new(0.0, pitch, 0.0),
        n_min: 0,
        n_max: n - 1,
        m_min: 0,
        m_max: m - 1,
        slots: Vec::new(),
    })
}

fn view(data: &[u8], step: u32) -> CloudView<'_> {
    CloudView::try_new(data, step, 0, 0, usize::MAX).expect("valid cloud")
}

/// `points` as an unorganised cloud of `step`-byte records, segmented with
/// the sensor at the world origin (sensor frame = world frame).
fn segment_in_world(points: &[[f32; 3]], step: u32, constraints: &[Constraint]) -> Segmentation {
    let data = encode(points, step as usize);
    segment(view(&data, step), &Isometry3::identity(), constraints)
}

/// The sensor of the two large-cloud tests: 1.2 m above the world origin,
/// looking down (roll π), slightly tilted.
fn sensor_above() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.1, 0.0, 1.2),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.05, 0.2),
    )
}

/// A `w × h` organised cloud (sensor frame) of the world surface
/// z = `height(x, y)` over x ∈ [−1.2, 1.2), y ∈ [−1.0, 1.0) m, row by row;
/// pixel (i, j) is `hole(31 i + 17 j)` instead where that gives a point.
fn surface_cloud(
    (w, h): (usize, usize),
    world_from_sensor: &Isometry3<f64>,
    height: impl Fn(f64, f64) -> f64,
    hole: impl Fn(usize) -> Option<[f32; 3]>,
) -> Vec<[f32; 3]> {
    let sensor_from_world = world_from_sensor.inverse();
    let mut pts = Vec::with_capacity(w * h);
    for j in 0..h {
        for i in 0..w {
            let x = -1.2 + 2.4 * i as f64 / w as f64;
            let y = -1.0 + 2.0 * j as f64 / h as f64;
            let p = sensor_from_world * Point3::new(x, y, height(x, y));
            pts.push(hole(i * 31 + j * 17).unwrap_or([p.x as f32, p.y as f32, p.z as f32]));
        }
    }
    pts
}

/// The reference: transform in f64, test with `Constraint::contains`.
fn reference(
    points: &[[f32; 3]],
    world_from_sensor: &Isometry3<f64>,
    constraints: &[Constraint],
) -> Vec<Vec<[f32; 3]>> {
    let rigid = RigidF32::new(world_from_sensor);
    constraints
        .iter()
        .filter(|c| !c.retired)
        .map(|c| {
            points
                .iter()
                .filter(|p| is_finite3(**p))
                .filter(|p| {
                    let q = world_from_sensor
                        * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                    c.contains(&q)
                })
                .map(|p| rigid.apply(*p))
                .collect()
        })
        .collect()
}

#[test]
fn each_kind_keeps_its_members() {
    let cs = [
        constraint("p", ball([1.0, 1.0, 1.0]), 0.1),
        constraint("b", belt_x(2.0, -0.5, 0.5), 0.1),
        constraint("t", table_z(-1.0, 0.5), 0.1),
        constraint("f", fixture([3.0, 0.0, 0.0], 0.3, 3, 4), 0.1),
    ];
    let pts = [
        [1.05, 1.0, 1.0],  // p
        [1.2, 1.0, 1.0],   // none
        [0.4, 2.05, 0.0],  // b
        [0.65, 2.0, 0.0],  // none: past the belt's end by 0.15
        [0.58, 2.0, 0.0],  // b: past the end by 0.08
        [0.3, 0.3, -0.95], // t
        [0.3, 0.3, -1.2],  // none
        [3.6, 0.9, 0.05],  // f: node (2, 3)
        [3.15, 0.0, 0.0],  // none: between nodes
        [3.9, 0.0, 0.0],   // none: past n_max
    ];
    let seg = segment_in_world(&pts, 16, &cs);
    let counts: Vec<usize> = seg.regions.iter().map(Region::count).collect();
    assert_eq!(counts, [1, 2, 1, 1]);
    assert_eq!(seg.regions[1].points, vec![pts[2], pts[4]]);
    assert_eq!(seg.regions[3].kind, ConstraintKind::Fixture);
    assert_eq!(seg.regions[0].constraint_id.0, "p");
    assert_eq!(seg.points_in, 10);
    assert_eq!(seg.points_kept, 5);
    assert_eq!(seg.non_finite, 0);
    assert_eq!(seg.regions[1].as_flat().len(), 6);
}

#[test]
fn a_point_in_two_regions_goes_to_both_and_is_kept_once() {
    let cs = [
        constraint("t", table_z(0.0, 1.0), 0.12),
        constraint("b", belt_x(0.0, -1.0, 1.0), 0.12),
    ];
    let pts = [[0.2, 0.0, 0.05], [0.2, 0.5, 0.05]];
    let seg = segment_in_world(&pts, 12, &cs);
    assert_eq!(seg.regions[0].points, pts.to_vec());
    assert_eq!(seg.regions[1].points, vec![pts[0]]);
    assert_eq!(seg.points_kept, 2);
}

#[test]
fn retired_constraints_are_skipped() {
    let mut old = constraint("old", ball([0.0, 0.0, 0.0]), 0.5);
    old.retired = true;
    let cs = [old, constraint("new", ball([0.0, 0.0, 0.1]), 0.5)];
    let seg = segment_in_world(&[[0.0, 0.0, 0.0]], 16, &cs);
    assert_eq!(seg.regions.len(), 1);
    assert_eq!(seg.regions[0].constraint_id.0, "new");
    assert_eq!(seg.regions[0].count(), 1);
}

#[test]
fn impossible_constraints_give_empty_regions() {
    let cs = [
        constraint("zero-eps", ball([0.0; 3]), 0.0),
        constraint("nan-eps", ball([0.0; 3]), f64::NAN),
        constraint("reversed-belt", belt_x(0.0, 0.5, -0.5), 0.1),
        constraint("nan-centre", ball([f64::NAN, 0.0, 0.0]), 0.1),
        constraint("ok", ball([0.0; 3]), 0.1),
    ];
    let seg = segment_in_world(&[[0.0; 3]], 12, &cs);
    let counts: Vec<usize> = seg.regions.iter().map(Region::count).collect();
    assert_eq!(counts, [0, 0, 0, 0, 1]);
}

#[test]
fn no_constraints_keep_nothing_but_still_count() {
    let seg = segment_in_world(&[[0.0; 3], [f32::NAN, 0.0, 0.0]], 12, &[]);
    assert!(seg.regions.is_empty());
    assert_eq!((seg.points_in, seg.points_kept, seg.non_finite), (2, 0, 1));
}

/// A plausible small cell, large enough for the parallel path: the result
/// equals the f64 reference point for point, in cloud order.
#[test]
fn large_cloud_matches_the_reference_in_order() {
    let cs = [
        constraint("t", table_z(0.0, 0.8), 0.12),
        constraint("b", belt_x(0.5, -1.0, 1.0), 0.12),
        constraint("f", fixture([-0.6, -0.6, 0.0], 0.1, 3, 4), 0.05),
        constraint("p", ball([0.7, -0.4, 0.1]), 0.12),
    ];
    let world_from_sensor = sensor_above();
    let (w, h) = (300usize, 200usize);
    let pts = surface_cloud(
        (w, h),
        &world_from_sensor,
        |x, y| 0.3 * ((7.0 * x).sin() * (5.0 * y).cos()) - 0.1,
        |k| (k % 97 == 0).then_some([f32::NAN, 0.0, 0.0]),
    );
    let data = encode(&pts, 16);
    let cloud = CloudView::try_new(&data, 16, w as u32, h as u32, w * h).expect("valid");
    let seg = segment(cloud, &world_from_sensor, &cs);
    let want = reference(&pts, &world_from_sensor, &cs);
    assert_eq!(
        seg.non_finite,
        pts.iter().filter(|p| !is_finite3(**p)).count()
    );
    assert_eq!(seg.points_in, w * h);
    for (region, want) in seg.regions.iter().zip(&want) {
        assert!(
            !want.is_empty(),
            "{} should hold points",
            region.constraint_id
        );
        assert_eq!(&region.points, want, "{}", region.constraint_id);
    }
    // The same segmenter reused gives the same answer.
    let segmenter = Segmenter::new(&cs);
    assert_eq!(segmenter.segment(&cloud, &world_from_sensor), seg);
}

/// `segment_around` gives the segmentation `segment` gives, and the box
/// round each region's points exactly the points `to_world_within` reads
/// from the whole cloud, in the same order; a box reaching beyond the one
/// kept is refused.
#[test]
fn the_points_round_the_crops_are_those_of_a_second_pass() {
    let cs = [
        constraint("b", belt_x(0.3, -0.4, 0.4), 0.06),
        constraint("p", ball([-0.5, -0.4, 0.0]), 0.08),
    ];
    let world_from_sensor = sensor_above();
    let (w, h) = (320usize, 240usize);
    let pts = surface_cloud(
        (w, h),
        &world_from_sensor,
        |x, y| 0.2 * ((6.0 * x).sin() * (4.0 * y).cos()),
        |k| match k % 89 {
            0 => Some([f32::NAN, 0.0, 0.0]),
            1 => Some([f32::INFINITY, 0.0, 1.0]),
            _ => None,
        },
    );
    let data = encode(&pts, 16);
    let cloud = CloudView::try_new(&data, 16, w as u32, h as u32, w * h).expect("valid");
    let segmenter = Segmenter::new(&cs);
    let grow = 0.1f32;
    let (seg, around) = segmenter.segment_around(&cloud, &world_from_sensor, grow);
    assert_eq!(seg, segmenter.segment(&cloud, &world_from_sensor));
    for region in &seg.regions {
        assert!(!region.points.is_empty(), "{}", region.constraint_id);
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &region.points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let (lo, hi) = (lo.map(|v| v - grow), hi.map(|v| v + grow));
        let want = crate::cloud::to_world_within(&cloud, &world_from_sensor, lo, hi);
        assert!(want.len() > region.points.len(), "{}", region.constraint_id);
        assert_eq!(
            around.within(lo, hi),
            Some(want),
            "{}",
            region.constraint_id
        );
        assert_eq!(around.within(lo, hi.map(|v| v + 2.0 * grow)), None);
    }
}

#[test]
fn the_grid_drops_far_cells_and_marks_inner_cells_all_in() {
    let cs = [
        constraint("t", table_z(0.0, 1.0), 0.12),
        constraint(
            "b",
            Geometry::Belt(BeltConstraint {
                point: Point3::new(0.0, 0.0, 0.3),
                direction: Unit::new_normalize(Vector3::new(1.0, 1.0, 0.0)),
                t_min: -1.0,
                t_max: 1.0,
            }),
            0.12,
        ),
    ];
    let (cells, entries, all_in) = Segmenter::new(&cs).grid.stats();
    assert!(cells > 1000, "{cells} cells");
    assert!(entries < cells, "{entries} entries in {cells} cells");
    assert!(all_in > entries / 10, "{all_in} of {entries} all-in");
}

// ---- property: the fast test equals the f64 reference off the boundary ----

fn unit() -> impl Strategy<Value = Unit<Vector3<f64>>> {
    (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64)
        .prop_filter("not too short", |(x, y, z)| x * x + y * y + z * z > 0.01)
        .prop_map(|(x, y, z)| Unit::new_normalize(Vector3::new(x, y, z)))
}

fn position() -> impl Strategy<Value = Point3<f64>> {
    (-2.0..2.0f64, -2.0..2.0f64, -2.0..2.0f64).prop_map(|(x, y, z)| Point3::new(x, y, z))
}

/// A table from its point, normal, u and w axes, and its u and w ranges as
/// (start, length) (m): the tuple the strategies below draw.
type TableDraw = (
    Point3<f64>,
    Unit<Vector3<f64>>,
    Unit<Vector3<f64>>,
    Unit<Vector3<f64>>,
    f64,
    f64,
    f64,
    f64,
);

fn table((point, normal, axis_u, axis_w, u0, du, w0, dw): TableDraw) -> Geometry {
    Geometry::Table(TableConstraint {
        point,
        normal,
        axis_u,
        axis_w,
        u_min: u0,
        u_max: u0 + du,
        w_min: w0,
        w_max: w0 + dw,
    })
}

fn geometry() -> impl Strategy<Value = Geometry> {
    prop_oneof![
        position().prop_map(|center| Geometry::Point(PointConstraint { center })),
        (position(), unit(), -1.5..0.0f64, 0.0..2.0f64).prop_map(|(point, direction, t0, len)| {
            Geometry::Belt(BeltConstraint {
                point,
                direction,
                t_min: t0,
                t_max: t0 + len,
            })
        }),
        (
            position(),
            unit(),
            unit(),
            -1.0..0.0f64,
            0.0..1.5f64,
            -1.0..0.0f64,
            0.0..1.5f64
        )
            .prop_filter("axes not parallel", |(_, n, a, ..)| n.cross(a).norm() > 0.1)
            .prop_map(|(point, normal, any, u0, du, w0, dw)| {
                let axis_u = Unit::new_normalize(normal.cross(&any));
                let axis_w = Unit::new_normalize(normal.cross(&axis_u));
                table((point, normal, axis_u, axis_w, u0, du, w0, dw))
            }),
        // A table whose axes are unit but not orthogonal: the reference
        // formula still defines it, and the fast test must follow.
        (
            position(),
            unit(),
            unit(),
            unit(),
            -1.0..0.0f64,
            0.0..1.5f64,
            -1.0..0.0f64,
            0.0..1.5f64
        )
            .prop_filter("axes independent", |(_, n, u, w, ..)| {
                n.dot(&u.cross(w)).abs() > 0.3
            })
            .prop_map(table),
        (
            position(),
            unit(),
            unit(),
            0.05..0.4f64,
            0.05..0.4f64,
            -2..2i32,
            0..4i32,
            -2..2i32,
            0..4i32
        )
            .prop_map(|(origin, d1, d2, l1, l2, n0, dn, m0, dm)| {
                Geometry::Fixture(FixtureConstraint {
                    origin,
                    span1: d1.into_inner() * l1,
                    span2: d2.into_inner() * l2,
                    n_min: n0,
                    n_max: n0 + dn,
                    m_min: m0,
                    m_max: m0 + dm,
                    slots: Vec::new(),
                })
            }),
    ]
}

/// A point of the geometry's extent, moved by up to 2.5 ε on each axis.
fn near(g: &Geometry, a: f64, b: f64, offset: Vector3<f64>, eps: f64) -> Point3<f64> {
    let anchor = match g {
        Geometry::Point(c) => c.center,
        Geometry::Belt(l) => {
            l.point + l.direction.into_inner() * (l.t_min + a * (l.t_max - l.t_min))
        }
        Geometry::Table(t) => {
            t.point
                + t.axis_u.into_inner() * (t.u_min + a * (t.u_max - t.u_min))
                + t.axis_w.into_inner() * (t.w_min + b * (t.w_max - t.w_min))
        }
        Geometry::Fixture(f) => {
            let n = f64::from(f.n_min) + a * f64::from(f.n_max - f.n_min);
            let m = f64::from(f.m_min) + b * f64::from(f.m_max - f.m_min);
            f.origin + f.span1 * n.round() + f.span2 * m.round()
        }
    };
    anchor + offset * (2.5 * eps)
}

fn pose() -> impl Strategy<Value = Isometry3<f64>> {
    (position(), -3.2..3.2f64, -1.6..1.6f64, -3.2..3.2f64).prop_map(|(t, r, p, y)| {
        Isometry3::from_parts(
            Translation3::from(t.coords),
            UnitQuaternion::from_euler_angles(r, p, y),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// Two random constraints (the second changes the grid's extent and cell
    /// size), points near each, through the whole segmenter.
    #[test]
    fn fast_test_equals_reference_off_the_boundary(
        g1 in geometry(),
        g2 in geometry(),
        eps in 0.01..0.3f64,
        world_from_sensor in pose(),
        samples in proptest::collection::vec(
            (proptest::bool::ANY, -0.2..1.2f64, -0.2..1.2f64,
             -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64),
            48,
        ),
    ) {
        let cs = [constraint("c1", g1, eps), constraint("c2", g2, 0.12)];
        let segmenter = Segmenter::new(&cs);
        let sensor_from_world = world_from_sensor.inverse();
        for (second, a, b, x, y, z) in samples {
            let near_to = &cs[usize::from(second)];
            let p_world = near(&near_to.geometry, a, b, Vector3::new(x, y, z), near_to.epsilon);
            let p = sensor_from_world * p_world;
            let p32 = [p.x as f32, p.y as f32, p.z as f32];
            // The reference sees exactly the point the fast path decoded.
            let q = world_from_sensor
                * Point3::new(f64::from(p32[0]), f64::from(p32[1]), f64::from(p32[2]));
            let data = encode(&[p32], 12);
            let seg = segmenter.segment(&view(&data, 12), &world_from_sensor);
            for (c, region) in cs.iter().zip(&seg.regions) {
                let d = c.geometry.distance(&q);
                if (d - c.epsilon).abs() < 1e-4 {
                    continue;
                }
                prop_assert_eq!(
                    region.count() == 1, d < c.epsilon,
                    "{}: d = {}, ε = {}", c.id, d, c.epsilon
                );
            }
        }
    }
}
