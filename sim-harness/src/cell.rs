//! The geometry of the paper's robot cell (Section V, Fig. 7): a table, a
//! conveyor belt the rotorcaps arrive on, a fixture of 3 × 4 slots they are
//! placed into, clutter, and the depth camera that sees it all.
//!
//! World frame: the cell's base frame, z up, origin on the floor under the
//! table's centre, the belt running along x.

use std::f64::consts::{FRAC_PI_2, TAU};

use anyhow::Context;
use locus_server::constraints::{
    BeltConstraint, Constraint, ConstraintId, Geometry, Provenance, Role,
};
use locus_server::events::{ObjectType, Timestamp};
use locus_server::stable_pose::{StablePose, StablePoseId};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::shape::SharedShape;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::camera::{Camera, Intrinsics, look_at};
use crate::mesh::tube_mesh;
use crate::rotorcap::{FLANGE_RADIUS, plain_cylinder_mesh};
use crate::scene::{ObjectId, ObjectKind, Scene, mesh_shape};

/// Rotorcaps per belt refill (paper V-C).
pub const PARTS_PER_REFILL: usize = 8;

/// The largest offset of a part from the belt's centre line across it (m).
pub const MAX_LATERAL_OFFSET: f64 = 0.010;

/// A box-shaped conveyor belt whose top surface carries the parts.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Belt {
    /// Centre of the belt's top surface (m, world).
    pub top_centre: Point3<f64>,
    /// Length along world x (m).
    pub length: f64,
    /// Width along world y (m).
    pub width: f64,
    /// Height of the belt's body above the table (m).
    pub height: f64,
}

/// A plate with a grid of slots; each slot holds one rotorcap upright.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Fixture {
    /// Centre of the plate's top surface (m, world).
    pub top_centre: Point3<f64>,
    /// Rows, along world y.
    pub rows: usize,
    /// Columns, along world x.
    pub cols: usize,
    /// Slot pitch (m), both ways.
    pub pitch: f64,
    /// Plate thickness (m).
    pub thickness: f64,
    /// Height of the collar ringing each slot (m), so an empty slot shows.
    pub collar_height: f64,
}

impl Fixture {
    /// The centre of slot `(row, col)` on the plate's top surface (m, world).
    #[must_use]
    pub fn slot_centre(&self, row: usize, col: usize) -> Point3<f64> {
        let dx = (col as f64 - 0.5 * (self.cols as f64 - 1.0)) * self.pitch;
        let dy = (row as f64 - 0.5 * (self.rows as f64 - 1.0)) * self.pitch;
        self.top_centre + Vector3::new(dx, dy, 0.0)
    }

    /// Every slot centre, row-major: index `row * cols + col`.
    #[must_use]
    pub fn slot_centres(&self) -> Vec<Point3<f64>> {
        (0..self.rows)
            .flat_map(|row| (0..self.cols).map(move |col| self.slot_centre(row, col)))
            .collect()
    }

    /// Whether a world point lies over the plate (x, y inside its outline,
    /// within 0.1 m above or below its top).
    #[must_use]
    pub fn covers(&self, p: &Point3<f64>) -> bool {
        let h = self.plate_half_extents();
        let d = p - self.top_centre;
        d.x.abs() <= h.x && d.y.abs() <= h.y && d.z.abs() < 0.1
    }

    /// Half extents of the plate (m): the slot grid plus a margin.
    #[must_use]
    pub fn plate_half_extents(&self) -> Vector3<f64> {
        Vector3::new(
            0.5 * self.cols as f64 * self.pitch + 0.03,
            0.5 * self.rows as f64 * self.pitch + 0.03,
            0.5 * self.thickness,
        )
    }
}

/// The cell's fixed geometry.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct CellLayout {
    /// Height of the table top (m).
    pub table_top: f64,
    /// Half extents of the table top in x and y (m).
    pub table_half_size: [f64; 2],
    /// The conveyor belt.
    pub belt: Belt,
    /// The fixture.
    pub fixture: Fixture,
}

impl Default for CellLayout {
    fn default() -> Self {
        Self::paper()
    }
}

/// Ground truth of a generated cell: which object is what, and the parts'
/// poses.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    /// The rotorcaps and their poses (world from object).
    pub parts: Vec<(ObjectId, Isometry3<f64>)>,
    /// The table top.
    pub table: ObjectId,
    /// The belt and its side rails.
    pub belt: Vec<ObjectId>,
    /// The fixture plate and its slot collars.
    pub fixture: Vec<ObjectId>,
    /// Boxes and plain cylinders.
    pub distractors: Vec<ObjectId>,
    /// The plain-cylinder look-alikes among the distractors.
    pub plain_cylinders: Vec<ObjectId>,
}

impl CellLayout {
    /// The paper's cell: a 1.6 m × 1.0 m table top at 0.75 m, a 1.1 m ×
    /// 0.18 m belt along x at y = 0.22 m (top at 0.81 m), a 3 × 4 fixture of
    /// pitch 0.12 m centred at (0.1, −0.2) m.
    #[must_use]
    pub fn paper() -> Self {
        let table_top = 0.75;
        Self {
            table_top,
            table_half_size: [0.8, 0.5],
            belt: Belt {
                top_centre: Point3::new(0.0, 0.22, table_top + 0.06),
                length: 1.1,
                width: 0.18,
                height: 0.06,
            },
            fixture: Fixture {
                top_centre: Point3::new(0.1, -0.2, table_top + 0.015),
                rows: 3,
                cols: 4,
                pitch: 0.12,
                thickness: 0.015,
                collar_height: 0.01,
            },
        }
    }

    /// The paper's cell with a wide belt (0.30 m across, centred at
    /// y = 0.2 m) on which parts lie anywhere, not in a row: the `wide-belt`
    /// and `bin` scenarios, learned as a table constraint.
    #[must_use]
    pub fn wide_belt() -> Self {
        let mut layout = Self::paper();
        layout.belt.width = 0.30;
        layout.belt.top_centre.y = 0.2;
        layout
    }

    /// A second 3 × 4 fixture, the source of the `fixture-to-fixture`
    /// scenario: where the belt is in the paper's cell, shifted to clear the
    /// clutter.
    #[must_use]
    pub fn source_fixture(&self) -> Fixture {
        Fixture {
            top_centre: Point3::new(0.2, 0.26, self.table_top + 0.015),
            ..self.fixture
        }
    }

    /// The pose of an upright rotorcap in slot `(row, col)`, turned by `yaw`
    /// (rad) about world z.
    #[must_use]
    pub fn slot_pose(&self, row: usize, col: usize, yaw: f64) -> Isometry3<f64> {
        upright(self.fixture.slot_centre(row, col), yaw)
    }

    /// Whether a part's origin lies on the belt's top surface (within 5 mm
    /// of it, inside its outline).
    #[must_use]
    pub fn is_on_belt(&self, world_from_object: &Isometry3<f64>) -> bool {
        let d = world_from_object.translation.vector - self.belt.top_centre.coords;
        d.x.abs() <= 0.5 * self.belt.length
            && d.y.abs() <= 0.5 * self.belt.width
            && d.z.abs() < 0.005
    }

    /// Poses for one belt refill: [`PARTS_PER_REFILL`] upright rotorcaps
    /// (one stable pose), random yaw, random spacing along the belt with no
    /// two flanges overlapping, a random offset across it of at most
    /// [`MAX_LATERAL_OFFSET`].
    pub fn belt_refill_poses(&self, rng: &mut impl Rng) -> Vec<Isometry3<f64>> {
        let belt = &self.belt;
        let margin = 0.02;
        let min_gap = 0.004;
        let footprint = 2.0 * FLANGE_RADIUS;
        let n = PARTS_PER_REFILL;
        let free = belt.length - 2.0 * margin - n as f64 * (footprint + min_gap);
        // Share the free length among the n + 1 gaps at random.
        let weights: Vec<f64> = (0..=n).map(|_| rng.random::<f64>() + 0.05).collect();
        let total: f64 = weights.iter().sum();
        // The belt's guide rails keep the parts within ±10 mm of its centre
        // line (and clear of the rails on a narrower belt): a line the
        // learner fits within its shape tolerance (ε/8 = 15 mm).
        let lateral = (0.5 * belt.width - FLANGE_RADIUS - 0.015).min(MAX_LATERAL_OFFSET);
        let mut x = belt.top_centre.x - 0.5 * belt.length + margin;
        weights[..n]
            .iter()
            .map(|w| {
                x += free * w / total + min_gap + FLANGE_RADIUS;
                let centre = Point3::new(
                    x,
                    belt.top_centre.y + rng.random_range(-lateral..=lateral),
                    belt.top_centre.z,
                );
                x += FLANGE_RADIUS;
                upright(centre, rng.random_range(0.0..TAU))
            })
            .collect()
    }

    /// Adds a belt refill to `scene` and returns the new parts.
    pub fn refill_belt(
        &self,
        scene: &mut Scene,
        rng: &mut impl Rng,
    ) -> Vec<(ObjectId, Isometry3<f64>)> {
        self.belt_refill_poses(rng)
            .into_iter()
            .map(|pose| (scene.add_part(pose), pose))
            .collect()
    }

    /// A scene with the cell's fixed geometry (table, belt, fixture,
    /// distractors) and no parts.
    #[must_use]
    pub fn static_scene(&self) -> (Scene, GroundTruth) {
        let mut scene = Scene::new();
        let cuboid = |h: Vector3<f64>| SharedShape::cuboid(h.x as f32, h.y as f32, h.z as f32);
        let z = self.table_top;

        let table_half = Vector3::new(self.table_half_size[0], self.table_half_size[1], 0.025);
        let table = scene.add(
            ObjectKind::Table,
            "table",
            cuboid(table_half),
            Isometry3::translation(0.0, 0.0, z - table_half.z),
        );

        let b = &self.belt;
        let belt_half = Vector3::new(0.5 * b.length, 0.5 * b.width, 0.5 * b.height);
        let mut belt = vec![scene.add(
            ObjectKind::Belt,
            "belt",
            cuboid(belt_half),
            Isometry3::translation(b.top_centre.x, b.top_centre.y, b.top_centre.z - belt_half.z),
        )];
        // Side rails: 10 mm wide, 20 mm above the belt, along both edges.
        let rail_half = Vector3::new(0.5 * b.length, 0.005, 0.5 * (b.height + 0.02));
        for (k, side) in [-1.0, 1.0].into_iter().enumerate() {
            belt.push(scene.add(
                ObjectKind::Belt,
                format!("belt rail {k}"),
                cuboid(rail_half),
                Isometry3::translation(
                    b.top_centre.x,
                    b.top_centre.y + side * (0.5 * b.width + rail_half.y),
                    z + rail_half.z,
                ),
            ));
        }

        let fixture = add_fixture(&mut scene, &self.fixture, "");

        let mut distractors = Vec::new();
        let mut plain_cylinders = Vec::new();
        let cylinder = mesh_shape(&plain_cylinder_mesh());
        for (k, (x, y)) in [(-0.36, -0.12), (0.5, -0.06)].into_iter().enumerate() {
            let id = scene.add(
                ObjectKind::Distractor,
                format!("plain cylinder {k}"),
                cylinder.clone(),
                upright(Point3::new(x, y, z), 0.3 * k as f64),
            );
            distractors.push(id);
            plain_cylinders.push(id);
        }
        let boxes = [
            (
                Point3::new(-0.46, -0.32, z),
                Vector3::new(0.08, 0.05, 0.04),
                0.35,
            ),
            (
                Point3::new(0.56, -0.3, z),
                Vector3::new(0.05, 0.05, 0.1),
                -0.25,
            ),
            (
                Point3::new(-0.25, 0.42, z),
                Vector3::new(0.1, 0.05, 0.03),
                0.08,
            ),
            (
                Point3::new(-0.15, -0.3, z),
                Vector3::new(0.03, 0.06, 0.02),
                FRAC_PI_2 / 3.0,
            ),
        ];
        for (k, (base, half, yaw)) in boxes.into_iter().enumerate() {
            distractors.push(scene.add(
                ObjectKind::Distractor,
                format!("box {k}"),
                cuboid(half),
                upright(base + Vector3::new(0.0, 0.0, half.z), yaw),
            ));
        }

        let truth = GroundTruth {
            parts: Vec::new(),
            table,
            belt,
            fixture,
            distractors,
            plain_cylinders,
        };
        (scene, truth)
    }

    /// The default depth camera: 640 × 480, 57° horizontal field of view
    /// (a Kinect-class sensor), 1.2 m above the table on the near side,
    /// looking down at the middle of the table so that it sees the whole belt
    /// and the whole fixture.
    #[must_use]
    pub fn camera(&self) -> Camera {
        self.camera_sized(640, 480)
    }

    /// The default camera's view at another resolution (a small one for
    /// quick tests); the field of view stays 57° across.
    #[must_use]
    pub fn camera_sized(&self, width: u32, height: u32) -> Camera {
        let eye = Point3::new(0.0, -0.7, self.table_top + 1.2);
        let target = Point3::new(0.0, -0.02, self.table_top);
        Camera {
            intrinsics: Intrinsics::from_hfov(width, height, 57_f64.to_radians()),
            world_from_camera: look_at(eye, target, Vector3::z()),
        }
    }
}

/// An upright pose (object z along world z) at `origin`, turned by `yaw`.
#[must_use]
pub fn upright(origin: Point3<f64>, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(origin.coords),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// An upside-down pose (object z along world −z) whose top face (the boss,
/// [`HEIGHT`](crate::rotorcap::HEIGHT) above the object origin) rests on a
/// support at `support`, turned by `yaw` about world z. The rotorcap's second
/// stable pose in the bin scenario.
#[must_use]
pub fn upside_down(support: Point3<f64>, yaw: f64) -> Isometry3<f64> {
    let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    Isometry3::from_parts(
        Translation3::new(support.x, support.y, support.z + crate::rotorcap::HEIGHT),
        turn * flip,
    )
}

/// Adds a fixture's plate and slot collars to `scene`; their names start
/// with `prefix` (`""` for the cell's fixture, `"source "` for a second one).
/// Returns the plate's id first, then the collars' row-major.
pub fn add_fixture(scene: &mut Scene, f: &Fixture, prefix: &str) -> Vec<ObjectId> {
    let plate_half = f.plate_half_extents();
    let mut ids = vec![scene.add(
        ObjectKind::Fixture,
        format!("{prefix}fixture plate"),
        SharedShape::cuboid(
            plate_half.x as f32,
            plate_half.y as f32,
            plate_half.z as f32,
        ),
        Isometry3::translation(
            f.top_centre.x,
            f.top_centre.y,
            f.top_centre.z - plate_half.z,
        ),
    )];
    let collar = mesh_shape(&tube_mesh(
        FLANGE_RADIUS + 0.002,
        FLANGE_RADIUS + 0.008,
        f.collar_height,
        96,
    ));
    for row in 0..f.rows {
        for col in 0..f.cols {
            let c = f.slot_centre(row, col);
            ids.push(scene.add(
                ObjectKind::Fixture,
                format!("{prefix}slot collar {row},{col}"),
                collar.clone(),
                Isometry3::translation(c.x, c.y, c.z),
            ));
        }
    }
    ids
}

/// `n` poses scattered uniformly over the rectangle `centre ± half` (world
/// x, y; the support at `centre.z`), no two flanges closer than 4 mm, each
/// upright or — with probability `p_upside_down` — upside down, random yaw.
/// Fewer than `n` when the rectangle is too crowded to place them.
pub fn scatter_poses(
    rng: &mut impl Rng,
    centre: Point3<f64>,
    half: [f64; 2],
    n: usize,
    p_upside_down: f64,
) -> Vec<Isometry3<f64>> {
    let min_distance = 2.0 * FLANGE_RADIUS + 0.004;
    let (hx, hy) = (
        (half[0] - FLANGE_RADIUS).max(0.0),
        (half[1] - FLANGE_RADIUS).max(0.0),
    );
    let mut centres: Vec<Point3<f64>> = Vec::with_capacity(n);
    for _ in 0..200 * n {
        if centres.len() == n {
            break;
        }
        let c = Point3::new(
            centre.x + rng.random_range(-hx..=hx),
            centre.y + rng.random_range(-hy..=hy),
            centre.z,
        );
        if centres.iter().all(|o| (o - c).norm() >= min_distance) {
            centres.push(c);
        }
    }
    centres
        .into_iter()
        .map(|c| {
            let yaw = rng.random_range(0.0..TAU);
            if rng.random::<f64>() < p_upside_down {
                upside_down(c, yaw)
            } else {
                upright(c, yaw)
            }
        })
        .collect()
}

/// The paper's cell after its first refill: the fixed geometry of
/// [`CellLayout::paper`] and 8 rotorcaps on the belt, placed from `seed`.
#[must_use]
pub fn paper_cell_scene(seed: u64) -> (Scene, GroundTruth) {
    let layout = CellLayout::paper();
    let (mut scene, mut truth) = layout.static_scene();
    let mut rng = Pcg64::seed_from_u64(seed);
    truth.parts = layout.refill_belt(&mut scene, &mut rng);
    (scene, truth)
}

/// What the learner holds once it has seen `parts` (rotorcaps) resting on
/// `belt`: the belt source constraint along world x through their mean
/// origin, over the belt's length, with `epsilon` and `rms_residual` (m),
/// and their common stable pose 0 (u = Rᵀ z, from the first part).
///
/// # Errors
/// Without parts.
pub fn learned_belt(
    belt: &Belt,
    parts: &[(ObjectId, Isometry3<f64>)],
    epsilon: f64,
    rms_residual: f64,
) -> anyhow::Result<(Constraint, StablePose)> {
    let first = parts.first().context("no parts on the belt")?.1;
    let mean = parts
        .iter()
        .fold(Vector3::zeros(), |a, (_, p)| a + p.translation.vector)
        / parts.len() as f64;
    let now = Timestamp::now();
    let constraint = Constraint {
        id: ConstraintId("bench-belt".into()),
        object_type: ObjectType::try_new("rotorcap")?,
        geometry: Geometry::Belt(BeltConstraint {
            point: Point3::new(belt.top_centre.x, mean.y, mean.z),
            direction: Vector3::x_axis(),
            t_min: -0.5 * belt.length,
            t_max: 0.5 * belt.length,
        }),
        stable_pose: Some(StablePoseId(0)),
        epsilon,
        support: parts.len() as u64,
        first_seen: now,
        last_seen: now,
        origin: Provenance::Learned,
        rms_residual,
        retired: false,
        role: Role::Source,
    };
    let up = Vector3::z_axis();
    let stable = StablePose {
        id: StablePoseId(0),
        axis_in_object: first.rotation.inverse() * up,
        support_normal: up,
        normal_estimated: false,
        count: parts.len() as u64,
        spread: 0.0,
        example: first,
    };
    Ok((constraint, stable))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{RenderOptions, render};

    #[test]
    fn a_refill_puts_8_upright_parts_on_the_belt_without_overlap() {
        let layout = CellLayout::paper();
        for seed in 0..20 {
            let poses = layout.belt_refill_poses(&mut Pcg64::seed_from_u64(seed));
            assert_eq!(poses.len(), PARTS_PER_REFILL);
            for (i, p) in poses.iter().enumerate() {
                assert!(layout.is_on_belt(p), "seed {seed} part {i}");
                let edge = (p.translation.y - layout.belt.top_centre.y).abs() + FLANGE_RADIUS;
                assert!(edge < 0.5 * layout.belt.width);
                assert!((p.translation.y - layout.belt.top_centre.y).abs() <= MAX_LATERAL_OFFSET);
                let up = p.rotation * Vector3::z();
                assert!((up - Vector3::z()).norm() < 1e-12);
                for q in &poses[..i] {
                    let d = (p.translation.vector - q.translation.vector).norm();
                    assert!(d > 2.0 * FLANGE_RADIUS, "seed {seed}: {d}");
                }
            }
        }
    }

    #[test]
    fn slots_lie_on_the_plate_at_the_pitch() {
        let layout = CellLayout::paper();
        let f = layout.fixture;
        let a = f.slot_centre(0, 0);
        let b = f.slot_centre(0, 1);
        let c = f.slot_centre(1, 0);
        assert!(((b - a).norm() - f.pitch).abs() < 1e-12);
        assert!(((c - a).norm() - f.pitch).abs() < 1e-12);
        let h = f.plate_half_extents();
        let far = f.slot_centre(f.rows - 1, f.cols - 1) - f.top_centre;
        assert!(far.x + FLANGE_RADIUS < h.x && far.y + FLANGE_RADIUS < h.y);
    }

    #[test]
    fn a_part_in_every_slot_is_seen_and_picking_removes_it() {
        let layout = CellLayout::paper();
        let (mut scene, _) = layout.static_scene();
        let mut placed = Vec::new();
        for row in 0..layout.fixture.rows {
            for col in 0..layout.fixture.cols {
                placed.push(scene.add_part(layout.slot_pose(row, col, 0.1 * col as f64)));
            }
        }
        let frame = render(&scene, &layout.camera(), &RenderOptions::default());
        let counts = frame.points_per_object();
        for id in &placed {
            assert!(counts.get(id).copied().unwrap_or(0) > 300, "{id:?}");
        }
        let pose = scene.remove_part(placed[0]).expect("a part");
        assert_eq!(pose, layout.slot_pose(0, 0, 0.0));
        assert_eq!(scene.parts().count(), placed.len() - 1);
        assert!(scene.remove_part(placed[0]).is_none());
        let frame = render(&scene, &layout.camera(), &RenderOptions::default());
        assert_eq!(frame.points_on(placed[0]), 0);
    }

    #[test]
    fn the_paper_cell_renders_like_a_real_sensor_with_every_part_seen() {
        let (scene, truth) = paper_cell_scene(1);
        let layout = CellLayout::paper();
        // The ideal sensor: the structured-light one's flying pixels lie
        // off every surface.
        let frame = render(&scene, &layout.camera(), &RenderOptions::ideal());
        let finite = frame.finite_count();
        assert_eq!(frame.world_points().len(), finite);
        // Each part's points, taken to its object frame through the sensor
        // pose and its ground truth, lie on it (give or take the noise).
        for (p, label) in frame.points.iter().zip(&frame.labels) {
            let Some((_, pose)) = truth.parts.iter().find(|(id, _)| Some(*id) == *label) else {
                continue;
            };
            let world = frame.world_from_sensor * Point3::new(p[0], p[1], p[2]).cast::<f64>();
            let q = pose.inverse_transform_point(&world);
            assert!(q.x.hypot(q.y) < FLANGE_RADIUS + 0.006, "{q:?}");
            assert!(
                q.z > -0.006 && q.z < crate::rotorcap::HEIGHT + 0.006,
                "{q:?}"
            );
        }
        assert!(
            (200_000..=300_000).contains(&finite),
            "{finite} finite points"
        );
        assert_eq!(truth.parts.len(), 8);
        for (id, _) in &truth.parts {
            assert!(
                frame.points_on(*id) > 300,
                "part {id:?}: {}",
                frame.points_on(*id)
            );
        }
        for id in truth
            .plain_cylinders
            .iter()
            .chain(&truth.belt)
            .chain([&truth.table])
        {
            assert!(frame.points_on(*id) > 100, "{id:?}");
        }
        for id in &truth.fixture {
            assert!(frame.points_on(*id) > 20, "{id:?}");
        }
        // A seed fixes the whole cloud.
        let again = render(
            &paper_cell_scene(1).0,
            &layout.camera(),
            &RenderOptions::ideal(),
        );
        assert!(frame.to_pointcloud2_bytes() == again.to_pointcloud2_bytes());
        assert_eq!(frame.labels, again.labels);
    }
}
