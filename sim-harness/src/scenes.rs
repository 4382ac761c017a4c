//! Scene categories for measuring Locate on any part of the
//! [corpus](crate::parts): a generator per category takes (part, seed) and
//! gives a scene, its 720 × 540 camera, the rendered frame and the ground
//! truth of every instance — its pose and its visible fraction (the points on
//! it in the scene ÷ the points on it rendered alone with the same camera and
//! sensor).
//!
//! World frame: z up, the table top at z = 0. Lengths scale with the part's
//! diameter D where a layout needs it; the camera is raised (from 0.6 m up)
//! until the layout fits its view. Objects never interpenetrate (their
//! convex hulls are disjoint); touching means a gap of 0–1 mm between hulls.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Isometry;
use parry3d::query;
use parry3d::shape::SharedShape;
use rand::Rng;
use rand_pcg::Pcg32;

use crate::camera::{Camera, DepthFrame, Intrinsics, RenderOptions, look_at, render};
use crate::mesh::tube_mesh;
use crate::parts::Part;
use crate::scene::{ObjectId, ObjectKind, Scene, mesh_shape};

/// Image size of every category's camera.
pub const WIDTH: u32 = 720;
/// Image height of every category's camera.
pub const HEIGHT: u32 = 540;
/// Horizontal field of view (rad).
pub const HFOV: f64 = 60.0 * PI / 180.0;
/// Largest gap between touching objects (m); the smallest is a tenth of it.
pub const TOUCH_GAP: f64 = 0.001;

/// A scene category.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Category {
    /// 1–3 parts apart from each other on a table, top-down camera.
    Isolated,
    /// Touching parts: a row of 4–6 on a belt (even seeds) or a cluster of
    /// 3–6 (odd seeds).
    Touching,
    /// 2–3 parts each touching clutter: boxes, cylinders and a different
    /// corpus part of similar size.
    Clutter,
    /// No part: flat-topped clutter (even seeds) or an empty fixture whose
    /// nests fit the part's footprint (odd seeds). Every detection is
    /// false.
    Trap,
    /// Flat-topped clutter with 2–3 parts resting on the tops.
    OnClutter,
    /// One instance in each of the part's stable poses.
    StablePoses,
    /// 3 parts and 2 boxes seen by a camera 50° from vertical.
    Oblique,
    /// 3–5 parts seen from 1.2 m.
    Far,
    /// 6–10 parts dropped into a bin in arbitrary orientations.
    Bin,
}

impl Category {
    /// Every category, in report order.
    pub const ALL: [Category; 9] = [
        Category::Isolated,
        Category::Touching,
        Category::Clutter,
        Category::Trap,
        Category::OnClutter,
        Category::StablePoses,
        Category::Oblique,
        Category::Far,
        Category::Bin,
    ];

    /// Its name in reports and on the command line.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Category::Isolated => "isolated",
            Category::Touching => "touching",
            Category::Clutter => "clutter",
            Category::Trap => "trap",
            Category::OnClutter => "on_clutter",
            Category::StablePoses => "stable_poses",
            Category::Oblique => "oblique",
            Category::Far => "far",
            Category::Bin => "bin",
        }
    }

    /// The category of this name.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The visible fraction from which an instance counts in recall: 25 %,
    /// 50 % in the bin.
    #[must_use]
    pub fn min_visible(self) -> f64 {
        if self == Category::Bin { 0.5 } else { 0.25 }
    }
}

/// One instance of the part in a scene.
#[derive(Clone, Debug)]
pub struct Instance {
    /// Its object in the scene.
    pub id: ObjectId,
    /// Its ground-truth pose.
    pub world_from_object: Isometry3<f64>,
    /// Points on it in the frame.
    pub points: usize,
    /// Points on it in the frame ÷ points on it rendered alone.
    pub visible_fraction: f64,
}

/// A generated, rendered scene with its ground truth.
#[derive(Clone)]
pub struct SceneCase {
    /// Its category.
    pub category: Category,
    /// Its seed.
    pub seed: u64,
    /// The objects.
    pub scene: Scene,
    /// The camera.
    pub camera: Camera,
    /// The rendered frame.
    pub frame: DepthFrame,
    /// The part's instances.
    pub instances: Vec<Instance>,
}

/// Generates and renders the scene of `category` for `part` with `seed`.
/// `corpus` gives the look-alikes of [`Category::Clutter`]; `options` the
/// sensor (its seed is replaced by `seed`).
#[must_use]
pub fn generate(
    category: Category,
    part: &Part,
    corpus: &[Part],
    seed: u64,
    options: &RenderOptions,
) -> SceneCase {
    let mut rng = Pcg32::new(seed, category as u64 + 1);
    let mut b = Builder::new(part);
    let camera = match category {
        Category::Isolated => isolated(&mut b, &mut rng),
        Category::Touching => touching(&mut b, &mut rng, seed),
        Category::Clutter => clutter(&mut b, &mut rng, part, corpus),
        Category::Trap if seed % 2 == 1 => empty_fixture(&mut b, &mut rng),
        Category::Trap => flat_tops(&mut b, &mut rng, 0),
        Category::OnClutter => {
            let n = rng.random_range(2..=3);
            flat_tops(&mut b, &mut rng, n)
        }
        Category::StablePoses => stable_poses(&mut b, &mut rng),
        Category::Oblique => oblique(&mut b, &mut rng),
        Category::Far => far(&mut b, &mut rng),
        Category::Bin => bin(&mut b, &mut rng),
    };
    let options = RenderOptions { seed, ..*options };
    let frame = render(&b.scene, &camera, &options);
    let counts = frame.points_per_object();
    let instances = b
        .parts
        .iter()
        .map(|&(id, pose)| {
            let mut alone = Scene::new();
            alone.add(ObjectKind::Part, "alone", b.shape.clone(), pose);
            let points = counts.get(&id).copied().unwrap_or(0);
            let alone_points = render(&alone, &camera, &options).finite_count();
            Instance {
                id,
                world_from_object: pose,
                points,
                visible_fraction: if alone_points == 0 {
                    0.0
                } else {
                    points as f64 / alone_points as f64
                },
            }
        })
        .collect();
    SceneCase {
        category,
        seed,
        scene: b.scene,
        camera,
        frame,
        instances,
    }
}

/// An object's collision proxy: its convex hull (or primitive) at a pose.
#[derive(Clone)]
struct Placed {
    shape: SharedShape,
    pose: Isometry3<f64>,
}

/// The scene under construction and what is placed in it.
struct Builder<'a> {
    part: &'a Part,
    d: f64,
    shape: SharedShape,
    hull: SharedShape,
    scene: Scene,
    placed: Vec<Placed>,
    parts: Vec<(ObjectId, Isometry3<f64>)>,
}

fn iso32(p: &Isometry3<f64>) -> Isometry<f32> {
    p.cast::<f32>()
}

fn hull_of(part: &Part) -> SharedShape {
    SharedShape::convex_hull(&part.mesh.vertices).expect("a corpus part has a 3-D hull")
}

impl<'a> Builder<'a> {
    fn new(part: &'a Part) -> Self {
        let mut scene = Scene::new();
        scene.add(
            ObjectKind::Table,
            "table",
            SharedShape::cuboid(2.0, 2.0, 0.05),
            Isometry3::translation(0.0, 0.0, -0.05),
        );
        Self {
            part,
            d: part.diameter(),
            shape: mesh_shape(&part.mesh),
            hull: hull_of(part),
            scene,
            placed: Vec::new(),
            parts: Vec::new(),
        }
    }

    /// Whether `shape` at `pose` keeps clear of everything placed.
    fn clear(&self, shape: &SharedShape, pose: &Isometry3<f64>) -> bool {
        self.placed.iter().all(|o| {
            !query::intersection_test(
                &iso32(pose),
                shape.as_ref(),
                &iso32(&o.pose),
                o.shape.as_ref(),
            )
            .unwrap_or(true)
        })
    }

    /// The distance from `shape` at `pose` to the nearest placed object (m).
    fn gap(&self, shape: &SharedShape, pose: &Isometry3<f64>) -> f64 {
        self.placed
            .iter()
            .map(|o| {
                f64::from(
                    query::distance(
                        &iso32(pose),
                        shape.as_ref(),
                        &iso32(&o.pose),
                        o.shape.as_ref(),
                    )
                    .unwrap_or(0.0),
                )
            })
            .fold(f64::INFINITY, f64::min)
    }

    fn add_part(&mut self, pose: Isometry3<f64>) -> ObjectId {
        let id = self.scene.add(
            ObjectKind::Part,
            format!("{} {}", self.part.name, self.parts.len()),
            self.shape.clone(),
            pose,
        );
        self.placed.push(Placed {
            shape: self.hull.clone(),
            pose,
        });
        self.parts.push((id, pose));
        id
    }

    fn add_clutter(
        &mut self,
        name: &str,
        shape: SharedShape,
        hull: SharedShape,
        pose: Isometry3<f64>,
    ) {
        self.scene.add(ObjectKind::Distractor, name, shape, pose);
        self.placed.push(Placed { shape: hull, pose });
    }

    /// A resting pose of the part: stable pose `k` turned by `yaw`, its
    /// bounding box centred on (x, y), its lowest point 0.1 mm over `top`.
    fn resting(&self, k: usize, yaw: f64, x: f64, y: f64, top: f64) -> Isometry3<f64> {
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
            * self.part.stable_poses[k].rotation();
        placed_on(self.part, r, x, y, top)
    }

    /// `shape` with rotation `r` moved from `from` along the horizontal
    /// `dir` to 0–1 mm (uniform) from the nearest placed object; `None`
    /// when it collides at every distance tried.
    fn slide_to_touch(
        &self,
        rng: &mut Pcg32,
        shape: &SharedShape,
        start: Isometry3<f64>,
        dir: Vector3<f64>,
    ) -> Option<Isometry3<f64>> {
        let want = rng.random_range(0.1 * TOUCH_GAP..TOUCH_GAP);
        let at = |s: f64| {
            let mut p = start;
            p.translation.vector += dir * s;
            p
        };
        // Out until clear, then bisect back to the wanted gap.
        let mut far = self.d.max(0.02);
        let mut tries = 0;
        while !self.clear(shape, &at(far)) {
            far *= 1.5;
            tries += 1;
            if tries > 20 {
                return None;
            }
        }
        let (mut lo, mut hi) = (0.0, far);
        if self.clear(shape, &at(0.0)) && self.gap(shape, &at(0.0)) <= want + 1e-4 {
            return Some(at(0.0));
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            let p = at(mid);
            if self.clear(shape, &p) && self.gap(shape, &p) >= want {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let p = at(hi);
        (self.clear(shape, &p) && self.gap(shape, &p) <= want + 2e-4).then_some(p)
    }
}

/// Rotation `r` with the part's bounding box centred on (x, y) and its
/// lowest point 0.1 mm over `top`.
fn placed_on(part: &Part, r: UnitQuaternion<f64>, x: f64, y: f64, top: f64) -> Isometry3<f64> {
    let (lo, hi) = rotated_bounds(part, &r);
    let c = 0.5 * (lo + hi);
    Isometry3::from_parts(Translation3::new(x - c.x, y - c.y, top + 1e-4 - lo.z), r)
}

fn rotated_bounds(part: &Part, r: &UnitQuaternion<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for v in &part.mesh.vertices {
        let p = r * v.coords.cast::<f64>();
        lo = lo.inf(&p);
        hi = hi.sup(&p);
    }
    (lo, hi)
}

fn random_yaw(rng: &mut Pcg32) -> f64 {
    rng.random_range(0.0..TAU)
}

fn random_pose_index(rng: &mut Pcg32, part: &Part) -> usize {
    rng.random_range(0..part.stable_poses.len())
}

fn intrinsics() -> Intrinsics {
    Intrinsics::from_hfov(WIDTH, HEIGHT, HFOV)
}

/// A top-down camera over the placed objects, high enough (from `base` m
/// over the table) that their footprint fits 90 % of the view.
fn camera_over(b: &Builder<'_>, base: f64) -> Camera {
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for o in &b.placed {
        let aabb = o.shape.compute_aabb(&iso32(&o.pose));
        lo = lo.inf(&aabb.mins.coords.cast::<f64>());
        hi = hi.sup(&aabb.maxs.coords.cast::<f64>());
    }
    if !lo.x.is_finite() {
        (lo, hi) = (Vector3::zeros(), Vector3::zeros());
    }
    let k = intrinsics();
    let (tx, ty) = (
        0.5 * f64::from(k.width) / k.fx,
        0.5 * f64::from(k.height) / k.fy,
    );
    let c = 0.5 * (lo + hi);
    let half = 0.5 * (hi - lo);
    let need = (half.x / (0.9 * tx)).max(half.y / (0.9 * ty)) + hi.z.max(0.0);
    let h = base.max(need);
    let eye = Point3::new(c.x, c.y, h);
    Camera {
        intrinsics: k,
        world_from_camera: look_at(eye, Point3::new(c.x, c.y, 0.0), Vector3::y()),
    }
}

/// Places `n` parts in random stable poses at random spots of a square of
/// half side `half`, each at least `spacing` (m, between hulls) from the
/// others; fewer when the square is full.
fn scatter(b: &mut Builder<'_>, rng: &mut Pcg32, n: usize, half: f64, spacing: f64) {
    let mut placed = 0;
    for _ in 0..200 {
        if placed == n {
            break;
        }
        let k = random_pose_index(rng, b.part);
        let pose = b.resting(
            k,
            random_yaw(rng),
            rng.random_range(-half..half),
            rng.random_range(-half..half),
            0.0,
        );
        if b.clear(&b.hull.clone(), &pose) && b.gap(&b.hull.clone(), &pose) >= spacing {
            b.add_part(pose);
            placed += 1;
        }
    }
}

fn isolated(b: &mut Builder<'_>, rng: &mut Pcg32) -> Camera {
    let n = rng.random_range(1..=3);
    let d = b.d;
    scatter(b, rng, n, 1.5 * d, 0.5 * d);
    camera_over(b, 0.7)
}

fn touching(b: &mut Builder<'_>, rng: &mut Pcg32, seed: u64) -> Camera {
    let d = b.d;
    let hull = b.hull.clone();
    if seed.is_multiple_of(2) {
        // A row on a belt, in the most likely stable pose, along +x.
        let n = rng.random_range(4..=6);
        let belt_top = 0.03;
        let belt_half_width = (0.7 * d).max(0.05);
        let belt = SharedShape::cuboid(1.5, belt_half_width as f32, 0.015);
        let pose = Isometry3::translation(0.0, 0.0, belt_top - 0.015);
        b.scene.add(ObjectKind::Belt, "belt", belt, pose);
        let first = b.resting(0, random_yaw(rng), -1.5 * d, 0.0, belt_top);
        b.add_part(first);
        for _ in 1..n {
            let start = b.resting(0, random_yaw(rng), -1.5 * d, 0.0, belt_top);
            let last = b.parts[b.parts.len() - 1].1.translation.vector;
            let mut start = start;
            start.translation.vector.x = last.x;
            if let Some(p) = b.slide_to_touch(rng, &hull, start, Vector3::x()) {
                b.add_part(p);
            }
        }
    } else {
        // A cluster: each new part touches a random placed one.
        let n = rng.random_range(3..=6);
        let k = random_pose_index(rng, b.part);
        let first = b.resting(k, random_yaw(rng), 0.0, 0.0, 0.0);
        b.add_part(first);
        let mut tries = 0;
        while b.parts.len() < n && tries < 50 {
            tries += 1;
            let anchor = b.parts[rng.random_range(0..b.parts.len())]
                .1
                .translation
                .vector;
            let k = random_pose_index(rng, b.part);
            let mut start = b.resting(k, random_yaw(rng), 0.0, 0.0, 0.0);
            start.translation.vector.x += anchor.x;
            start.translation.vector.y += anchor.y;
            let a = random_yaw(rng);
            let dir = Vector3::new(a.cos(), a.sin(), 0.0);
            if let Some(p) = b.slide_to_touch(rng, &hull, start, dir) {
                b.add_part(p);
            }
        }
    }
    camera_over(b, 0.7)
}

/// A box of the given half extents (m) resting on the table at (x, y).
fn box_at(b: &mut Builder<'_>, name: &str, half: Vector3<f64>, x: f64, y: f64, yaw: f64) -> bool {
    let shape = SharedShape::cuboid(half.x as f32, half.y as f32, half.z as f32);
    let pose = Isometry3::from_parts(
        Translation3::new(x, y, half.z + 1e-4),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    );
    if !b.clear(&shape, &pose) {
        return false;
    }
    b.add_clutter(name, shape.clone(), shape, pose);
    true
}

/// An upright cylinder of radius r, height h (m) on the table at (x, y).
fn cylinder_at(b: &mut Builder<'_>, r: f64, h: f64, x: f64, y: f64) -> bool {
    // parry's cylinder is about y: turn it upright.
    let shape = SharedShape::cylinder((0.5 * h) as f32, r as f32);
    let pose = Isometry3::from_parts(
        Translation3::new(x, y, 0.5 * h + 1e-4),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2),
    );
    if !b.clear(&shape, &pose) {
        return false;
    }
    b.add_clutter("cylinder", shape.clone(), shape, pose);
    true
}

fn clutter(b: &mut Builder<'_>, rng: &mut Pcg32, part: &Part, corpus: &[Part]) -> Camera {
    let d = b.d.max(0.03);
    // Boxes and cylinders about the part's size, and a look-alike.
    let half = 2.0 * d;
    let mut objects = 0;
    for i in 0..40 {
        if objects >= 4 {
            break;
        }
        let (x, y) = (rng.random_range(-half..half), rng.random_range(-half..half));
        let ok = if i % 2 == 0 {
            let e = Vector3::new(
                rng.random_range(0.3..0.8) * d,
                rng.random_range(0.3..0.8) * d,
                rng.random_range(0.15..0.5) * d,
            );
            box_at(b, "box", e, x, y, random_yaw(rng))
        } else {
            cylinder_at(
                b,
                rng.random_range(0.15..0.35) * d,
                rng.random_range(0.3..0.8) * d,
                x,
                y,
            )
        };
        objects += usize::from(ok);
    }
    // The look-alike: the other tuning part nearest in size.
    if let Some(other) = corpus
        .iter()
        .filter(|p| p.name != part.name && !p.held_out)
        .min_by(|a, c| {
            (a.diameter() / b.d)
                .ln()
                .abs()
                .total_cmp(&(c.diameter() / b.d).ln().abs())
        })
    {
        let shape = mesh_shape(&other.mesh);
        let hull = hull_of(other);
        for _ in 0..40 {
            let k = rng.random_range(0..other.stable_poses.len());
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), random_yaw(rng))
                * other.stable_poses[k].rotation();
            let pose = placed_on(
                other,
                r,
                rng.random_range(-half..half),
                rng.random_range(-half..half),
                0.0,
            );
            if b.clear(&hull, &pose) {
                b.add_clutter(other.name, shape, hull, pose);
                break;
            }
        }
    }
    // The parts, each pushed against a clutter object from a random side.
    let n = rng.random_range(2..=3);
    let anchors: Vec<Vector3<f64>> = b.placed.iter().map(|o| o.pose.translation.vector).collect();
    let hull = b.hull.clone();
    let mut tries = 0;
    while b.parts.len() < n && tries < 40 {
        tries += 1;
        let anchor = anchors[rng.random_range(0..anchors.len())];
        let k = random_pose_index(rng, b.part);
        let start = b.resting(k, random_yaw(rng), anchor.x, anchor.y, 0.0);
        let a = random_yaw(rng);
        if let Some(p) = b.slide_to_touch(rng, &hull, start, Vector3::new(a.cos(), a.sin(), 0.0)) {
            b.add_part(p);
        }
    }
    camera_over(b, 0.8)
}

/// Flat-topped boxes (tops 1–3 D across, 20–150 mm high) and two
/// cylinders, then `parts` parts resting on box tops.
fn flat_tops(b: &mut Builder<'_>, rng: &mut Pcg32, parts: usize) -> Camera {
    let d = b.d.max(0.03);
    let half = 2.5 * d;
    let mut tops: Vec<(Isometry3<f64>, Vector3<f64>)> = Vec::new();
    for _ in 0..60 {
        if tops.len() >= 5 {
            break;
        }
        let e = Vector3::new(
            rng.random_range(0.5..1.5) * d,
            rng.random_range(0.5..1.5) * d,
            0.5 * rng.random_range(0.02..0.15),
        );
        let (x, y, yaw) = (
            rng.random_range(-half..half),
            rng.random_range(-half..half),
            random_yaw(rng),
        );
        if box_at(b, "box", e, x, y, yaw) {
            tops.push((b.placed[b.placed.len() - 1].pose, e));
        }
    }
    for _ in 0..10 {
        let (x, y) = (rng.random_range(-half..half), rng.random_range(-half..half));
        if cylinder_at(
            b,
            rng.random_range(0.3..0.6) * d,
            rng.random_range(0.03..0.1),
            x,
            y,
        ) {
            break;
        }
    }
    let hull = b.hull.clone();
    let mut tries = 0;
    let mut placed = 0;
    while placed < parts && tries < 100 && !tops.is_empty() {
        tries += 1;
        let (top_pose, e) = tops[rng.random_range(0..tops.len())];
        let local = Vector3::new(
            rng.random_range(-0.5..0.5) * e.x,
            rng.random_range(-0.5..0.5) * e.y,
            e.z,
        );
        let at = top_pose * Point3::from(local);
        let k = random_pose_index(rng, b.part);
        let pose = b.resting(k, random_yaw(rng), at.x, at.y, at.z);
        if b.clear(&hull, &pose) {
            b.add_part(pose);
            placed += 1;
        }
    }
    camera_over(b, 0.8)
}

/// An empty fixture: a plate on the table with a 2 × 2 grid of nests, each a
/// collar ringing the footprint of the part's first stable pose a small gap
/// out (as the paper cell's slots ring the rotorcap's flange). Inside a nest
/// the plate shows a disc of about the part's footprint, recessed below the
/// collar: where a part's face sunk into the plate would fit.
fn empty_fixture(b: &mut Builder<'_>, rng: &mut Pcg32) -> Camera {
    let d = b.d;
    let r0 = b.part.stable_poses[0].rotation();
    let (lo, hi) = rotated_bounds(b.part, &r0);
    let c = 0.5 * (lo + hi);
    let footprint = b
        .part
        .mesh
        .vertices
        .iter()
        .map(|v| {
            let p = r0 * v.coords.cast::<f64>() - c;
            p.x.hypot(p.y)
        })
        .fold(0.0, f64::max);
    let inner = footprint + (0.02 * d).max(0.001);
    let outer = inner + (0.06 * d).max(0.003);
    let collar_height = (0.1 * d).clamp(0.004, 0.015);
    let pitch = 2.0 * outer + rng.random_range(0.2..0.5) * d;
    let plate = Vector3::new(pitch + outer + 0.3 * d, pitch + outer + 0.3 * d, 0.005);
    let (x0, y0, yaw) = (
        rng.random_range(-0.5..0.5) * d,
        rng.random_range(-0.5..0.5) * d,
        random_yaw(rng),
    );
    box_at(b, "fixture plate", 0.5 * plate, x0, y0, yaw);
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let collar = mesh_shape(&tube_mesh(inner, outer, collar_height, 96));
    for (i, j) in [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)] {
        let at = turn * Vector3::new(i * pitch, j * pitch, 0.0);
        let pose = Isometry3::translation(x0 + at.x, y0 + at.y, plate.z + 2e-4);
        b.add_clutter("nest collar", collar.clone(), collar.clone(), pose);
    }
    camera_over(b, 0.8)
}

fn stable_poses(b: &mut Builder<'_>, rng: &mut Pcg32) -> Camera {
    let d = b.d;
    let n = b.part.stable_poses.len();
    let cols = (n as f64).sqrt().ceil() as usize;
    let hull = b.hull.clone();
    for k in 0..n {
        let (i, j) = ((k % cols) as f64, (k / cols) as f64);
        for _ in 0..20 {
            let (x, y) = (
                1.6 * d * i + rng.random_range(-0.1..0.1) * d,
                1.6 * d * j + rng.random_range(-0.1..0.1) * d,
            );
            let pose = b.resting(k, random_yaw(rng), x, y, 0.0);
            if b.clear(&hull, &pose) {
                b.add_part(pose);
                break;
            }
        }
    }
    camera_over(b, 0.7)
}

fn oblique(b: &mut Builder<'_>, rng: &mut Pcg32) -> Camera {
    let d = b.d.max(0.03);
    scatter(b, rng, 3, 1.5 * d, 0.3 * d);
    for _ in 0..20 {
        let e = Vector3::new(
            rng.random_range(0.3..0.7) * d,
            rng.random_range(0.3..0.7) * d,
            rng.random_range(0.2..0.5) * d,
        );
        let (x, y) = (
            rng.random_range(-2.5..2.5) * d,
            rng.random_range(-2.5..2.5) * d,
        );
        box_at(b, "box", e, x, y, random_yaw(rng));
        if b.placed.len() >= b.parts.len() + 2 {
            break;
        }
    }
    let top = camera_over(b, 0.6);
    let range = top.world_from_camera.translation.vector.z.max(0.8);
    let target = Point3::new(
        top.world_from_camera.translation.vector.x,
        top.world_from_camera.translation.vector.y,
        0.0,
    );
    let azimuth = random_yaw(rng);
    let tilt = 50_f64.to_radians();
    let eye = target
        + Vector3::new(
            azimuth.cos() * tilt.sin(),
            azimuth.sin() * tilt.sin(),
            tilt.cos(),
        ) * range;
    Camera {
        intrinsics: intrinsics(),
        world_from_camera: look_at(eye, target, Vector3::z()),
    }
}

fn far(b: &mut Builder<'_>, rng: &mut Pcg32) -> Camera {
    let n = rng.random_range(3..=5);
    let d = b.d;
    scatter(b, rng, n, 2.0 * d, 0.3 * d);
    let e = Vector3::new(0.5 * d, 0.4 * d, 0.3 * d);
    box_at(b, "box", e, 3.0 * d, 0.0, random_yaw(rng));
    let top = camera_over(b, 1.2);
    let c = top.world_from_camera.translation.vector;
    Camera {
        intrinsics: intrinsics(),
        world_from_camera: look_at(
            Point3::new(c.x, c.y, c.z),
            Point3::new(c.x, c.y, 0.0),
            Vector3::y(),
        ),
    }
}

fn bin(b: &mut Builder<'_>, rng: &mut Pcg32) -> Camera {
    let d = b.d;
    let (hx, hy) = ((2.0 * d).max(0.1), (1.5 * d).max(0.075));
    let wall_h = (0.8 * d).max(0.04);
    let t = 0.005;
    // Floor and four walls, inner floor at z = t.
    let floor = SharedShape::cuboid((hx + t) as f32, (hy + t) as f32, (0.5 * t) as f32);
    b.add_clutter(
        "bin floor",
        floor.clone(),
        floor,
        Isometry3::translation(0.0, 0.0, 0.5 * t),
    );
    for (x, y, ex, ey) in [
        (hx + 0.5 * t, 0.0, 0.5 * t, hy + t),
        (-hx - 0.5 * t, 0.0, 0.5 * t, hy + t),
        (0.0, hy + 0.5 * t, hx, 0.5 * t),
        (0.0, -hy - 0.5 * t, hx, 0.5 * t),
    ] {
        let wall = SharedShape::cuboid(ex as f32, ey as f32, (0.5 * wall_h) as f32);
        let pose = Isometry3::translation(x, y, t + 0.5 * wall_h);
        b.add_clutter("bin wall", wall.clone(), wall, pose);
    }
    let n = rng.random_range(6..=10);
    let hull = b.hull.clone();
    let mut tries = 0;
    while b.parts.len() < n && tries < 60 {
        tries += 1;
        let r = random_rotation(rng);
        let (lo, hi) = rotated_bounds(b.part, &r);
        let half = 0.5 * (hi - lo);
        if half.x >= hx || half.y >= hy {
            continue;
        }
        let (x, y) = (
            rng.random_range(-(hx - half.x)..(hx - half.x)),
            rng.random_range(-(hy - half.y)..(hy - half.y)),
        );
        let high = placed_on(b.part, r, x, y, t + wall_h + 0.5 * d);
        if !b.clear(&hull, &high) {
            continue;
        }
        // Lower it until it touches the floor or a part.
        let at = |dz: f64| {
            let mut p = high;
            p.translation.vector.z -= dz;
            p
        };
        let (mut lo_dz, mut hi_dz) = (0.0, 0.0);
        let step = 0.05 * d;
        loop {
            hi_dz += step;
            if !b.clear(&hull, &at(hi_dz)) {
                break;
            }
            lo_dz = hi_dz;
        }
        for _ in 0..30 {
            let mid = 0.5 * (lo_dz + hi_dz);
            if b.clear(&hull, &at(mid)) {
                lo_dz = mid;
            } else {
                hi_dz = mid;
            }
        }
        // 0.1 mm of clearance: contact, not a tie at float precision.
        b.add_part(at((lo_dz - 1e-4).max(0.0)));
    }
    camera_over(b, 0.9)
}

/// A rotation uniform on SO(3), from three uniforms (Shoemake's method).
fn random_rotation(rng: &mut Pcg32) -> UnitQuaternion<f64> {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let q = nalgebra::Quaternion::new(
        b * (TAU * u3).cos(),
        a * (TAU * u2).sin(),
        a * (TAU * u2).cos(),
        b * (TAU * u3).sin(),
    );
    UnitQuaternion::from_quaternion(q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parts::corpus;

    fn ideal() -> RenderOptions {
        RenderOptions::ideal()
    }

    /// Hull pairs of every placed object are disjoint (no interpenetration)
    /// and every part is on or over the table.
    fn assert_no_interpenetration(case: &SceneCase, part: &Part) {
        let hull = hull_of(part);
        let parts: Vec<&Instance> = case.instances.iter().collect();
        for (i, a) in parts.iter().enumerate() {
            for o in case.scene.objects() {
                if o.id == a.id || o.kind == ObjectKind::Table || o.kind == ObjectKind::Belt {
                    continue;
                }
                let other: SharedShape = if o.kind == ObjectKind::Part {
                    hull.clone()
                } else {
                    o.shape.clone()
                };
                let hit = query::intersection_test(
                    &iso32(&a.world_from_object),
                    hull.as_ref(),
                    &iso32(&o.world_from_object),
                    other.as_ref(),
                )
                .unwrap_or(true);
                // Clutter look-alikes are meshes: a hull test on a mesh is
                // its triangles', enough to catch overlaps.
                assert!(!hit, "{}: part {i} meets {}", case.category.name(), o.name);
            }
            let (lo, _) = rotated_bounds(part, &a.world_from_object.rotation);
            assert!(lo.z + a.world_from_object.translation.vector.z > -1e-6);
        }
    }

    #[test]
    fn every_category_gives_its_instances_for_a_few_seeds() {
        let parts = corpus();
        for part in parts
            .iter()
            .filter(|p| ["nut", "bracket", "housing"].contains(&p.name))
        {
            for category in Category::ALL {
                for seed in 1..=2 {
                    let case = generate(category, part, &parts, seed, &ideal());
                    let n = case.instances.len();
                    match category {
                        Category::Trap => assert_eq!(n, 0),
                        Category::Isolated => assert!((1..=3).contains(&n)),
                        Category::Touching => assert!(n >= 3, "{} touching: {n}", part.name),
                        Category::Bin => assert!(n >= 4, "{} bin: {n}", part.name),
                        Category::StablePoses => assert_eq!(n, part.stable_poses.len()),
                        _ => assert!(n >= 2, "{} {}: {n}", part.name, category.name()),
                    }
                    assert_no_interpenetration(&case, part);
                    for i in &case.instances {
                        assert!(i.visible_fraction >= 0.0 && i.visible_fraction <= 1.2);
                    }
                    if category != Category::Bin && category != Category::Trap {
                        let seen = case
                            .instances
                            .iter()
                            .filter(|i| i.visible_fraction > 0.5)
                            .count();
                        assert!(
                            seen >= 1,
                            "{} {}: nothing in view",
                            part.name,
                            category.name()
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn touching_parts_touch_and_a_seed_fixes_the_scene() {
        let parts = corpus();
        let nut = parts.iter().find(|p| p.name == "nut").expect("the nut");
        let hull = hull_of(nut);
        for seed in [1, 2] {
            let case = generate(Category::Touching, nut, &parts, seed, &ideal());
            // Each part is within 1 mm of another one.
            for a in &case.instances {
                let nearest = case
                    .instances
                    .iter()
                    .filter(|b| b.id != a.id)
                    .map(|b| {
                        query::distance(
                            &iso32(&a.world_from_object),
                            hull.as_ref(),
                            &iso32(&b.world_from_object),
                            hull.as_ref(),
                        )
                        .unwrap_or(f32::INFINITY)
                    })
                    .fold(f32::INFINITY, f32::min);
                assert!(nearest <= 0.0012, "seed {seed}: gap {nearest}");
            }
            let again = generate(Category::Touching, nut, &parts, seed, &ideal());
            assert_eq!(
                case.frame.to_pointcloud2_bytes(),
                again.frame.to_pointcloud2_bytes()
            );
        }
    }

    #[test]
    fn the_oblique_camera_is_50_degrees_from_vertical_and_far_is_at_1_2_m() {
        let parts = corpus();
        let gear = parts.iter().find(|p| p.name == "gear").expect("the gear");
        let o = generate(Category::Oblique, gear, &parts, 1, &ideal());
        let axis = o.camera.world_from_camera.rotation * Vector3::z();
        let from_vertical = (-axis.z).acos().to_degrees();
        assert!((from_vertical - 50.0).abs() < 1.0, "{from_vertical}");
        let f = generate(Category::Far, gear, &parts, 1, &ideal());
        let h = f.camera.world_from_camera.translation.vector.z;
        assert!((1.19..1.3).contains(&h), "{h}");
        assert_eq!((f.frame.width, f.frame.height), (WIDTH, HEIGHT));
    }

    #[test]
    fn a_part_hidden_under_another_has_a_small_visible_fraction() {
        let parts = corpus();
        let plate = parts.iter().find(|p| p.name == "plate").expect("the plate");
        let mut seen_partial = false;
        for seed in 1..=4 {
            let case = generate(Category::Bin, plate, &parts, seed, &ideal());
            for i in &case.instances {
                if i.visible_fraction < 0.9 {
                    seen_partial = true;
                }
            }
        }
        assert!(seen_partial, "a bin of plates has occluded plates");
    }
}
