//! A pinhole depth camera that renders a [`Scene`] by ray casting every pixel,
//! with Gaussian range noise and real occlusion (the first hit wins).
//!
//! Sensor frame: the REP-103 optical frame — z forward along the optical
//! axis, x right, y down in the image — in metres.

use std::collections::HashMap;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use parry3d::bounding_volume::Aabb;
use parry3d::math::Isometry;
use parry3d::query::{PointQuery, Ray};
use parry3d::shape::Shape;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg32;
use rayon::prelude::*;

use crate::scene::{ObjectId, Scene};

/// Pinhole intrinsics: pixel `(u, v)` (column, row, from the top left) sees
/// the direction `((u − cx)/fx, (v − cy)/fy, 1)` of the sensor frame.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Intrinsics {
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
    /// Focal length along x (pixels).
    pub fx: f64,
    /// Focal length along y (pixels).
    pub fy: f64,
    /// Principal point, column (pixels).
    pub cx: f64,
    /// Principal point, row (pixels).
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, the principal point at the image centre and the given
    /// horizontal field of view (rad): fx = fy = (w / 2) / tan(hfov / 2).
    #[must_use]
    pub fn from_hfov(width: u32, height: u32, hfov: f64) -> Self {
        let f = 0.5 * f64::from(width) / (0.5 * hfov).tan();
        Self {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * f64::from(width.saturating_sub(1)),
            cy: 0.5 * f64::from(height.saturating_sub(1)),
        }
    }

    /// The unit direction of pixel `(u, v)` in the sensor frame.
    #[must_use]
    pub fn pixel_direction(&self, u: u32, v: u32) -> Vector3<f64> {
        Vector3::new(
            (f64::from(u) - self.cx) / self.fx,
            (f64::from(v) - self.cy) / self.fy,
            1.0,
        )
        .normalize()
    }
}

/// The world pose of an optical frame at `eye` looking at `target`, with
/// `up` (world) pointing up in the image: z = (target − eye)/‖·‖,
/// x = z × up normalised, y = z × x.
///
/// # Panics
/// When `eye == target` or the view direction is parallel to `up`.
#[must_use]
pub fn look_at(eye: Point3<f64>, target: Point3<f64>, up: Vector3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let x = z
        .cross(&up)
        .try_normalize(1e-9)
        .expect("the view direction is not parallel to up");
    let y = z.cross(&x);
    let rotation = Rotation3::from_basis_unchecked(&[x, y, z]);
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// A camera on a pan-tilt mount: at `pan = tilt = 0` it looks along world +x
/// with the image upright; `pan` turns it about world z (rad,
/// counter-clockwise from above), then `tilt` pitches it down (rad, positive
/// looks down).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct PanTilt {
    /// The optical centre in the world frame (m).
    pub mount: Point3<f64>,
    /// Rotation about world z (rad).
    pub pan: f64,
    /// Downward pitch (rad).
    pub tilt: f64,
}

impl PanTilt {
    /// The pose of the optical frame in the world frame:
    /// R = Rz(pan) · Ry(tilt) · R₀, with R₀ mapping optical (z forward,
    /// x right, y down) to world (+x forward, −y right, −z down).
    #[must_use]
    pub fn world_from_camera(&self) -> Isometry3<f64> {
        let r0 = Rotation3::from_basis_unchecked(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), self.pan)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), self.tilt)
            * r0;
        Isometry3::from_parts(
            Translation3::from(self.mount.coords),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }
}

/// A depth camera: intrinsics and the pose of its optical frame.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Camera {
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Pose of the sensor (optical) frame in the world frame.
    pub world_from_camera: Isometry3<f64>,
}

/// Sensor model of a render.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Standard deviation of the Gaussian range noise along each ray (m).
    pub noise_sigma: f64,
    /// Seed of the noise; the same seed gives the same cloud.
    pub seed: u64,
    /// Returns nearer than this are dropped (m, along the ray).
    pub min_range: f64,
    /// Returns farther than this are dropped (m, along the ray).
    pub max_range: f64,
}

impl Default for RenderOptions {
    /// 1 mm noise, seed 0, a 0.2–4 m working range.
    fn default() -> Self {
        Self {
            noise_sigma: 0.001,
            seed: 0,
            min_range: 0.2,
            max_range: 4.0,
        }
    }
}

/// An organised point cloud, row-major, with the object each ray hit.
#[derive(Clone, Debug)]
pub struct DepthFrame {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `width × height` points in the sensor frame (m), NaN for no return.
    pub points: Vec<[f32; 3]>,
    /// Per pixel, the object the ray hit first (ground truth), `None` for
    /// no return.
    pub labels: Vec<Option<ObjectId>>,
    /// Pose of the sensor frame in the world frame when the frame was taken.
    pub world_from_sensor: Isometry3<f64>,
}

/// Bytes per point of [`DepthFrame::to_pointcloud2_bytes`]: x y z float32 and
/// 4 bytes of padding.
pub const POINT_STEP: usize = 16;

impl DepthFrame {
    /// The number of pixels with a return.
    #[must_use]
    pub fn finite_count(&self) -> usize {
        self.labels.iter().filter(|l| l.is_some()).count()
    }

    /// The number of points on one object.
    #[must_use]
    pub fn points_on(&self, id: ObjectId) -> usize {
        self.labels.iter().filter(|&&l| l == Some(id)).count()
    }

    /// The number of points on each object that got any.
    #[must_use]
    pub fn points_per_object(&self) -> HashMap<ObjectId, usize> {
        let mut counts = HashMap::new();
        for id in self.labels.iter().flatten() {
            *counts.entry(*id).or_default() += 1;
        }
        counts
    }

    /// The points with a return, in the world frame (m):
    /// p_world = world_from_sensor · p_sensor.
    #[must_use]
    pub fn world_points(&self) -> Vec<Point3<f64>> {
        self.finite_points()
            .iter()
            .map(|p| self.world_from_sensor * Point3::new(p[0], p[1], p[2]).cast::<f64>())
            .collect()
    }

    /// The points with a return, sensor frame (m).
    #[must_use]
    pub fn finite_points(&self) -> Vec<[f32; 3]> {
        self.points
            .iter()
            .zip(&self.labels)
            .filter(|(_, l)| l.is_some())
            .map(|(p, _)| *p)
            .collect()
    }

    /// The cloud in the `sensor_msgs/PointCloud2` layout of the
    /// `locus.v1.PointCloud` message: organised (`width × height`),
    /// little-endian float32 x y z at offsets 0 4 8, zero padding to
    /// [`POINT_STEP`] bytes; NaN where there is no return.
    #[must_use]
    pub fn to_pointcloud2_bytes(&self) -> Vec<u8> {
        let mut out = vec![0; self.points.len() * POINT_STEP];
        for (bytes, p) in out.chunks_exact_mut(POINT_STEP).zip(&self.points) {
            for (field, c) in bytes.chunks_exact_mut(4).zip(p) {
                field.copy_from_slice(&c.to_le_bytes());
            }
        }
        out
    }
}

/// Renders `scene` from `camera`: one ray per pixel, the first hit wins, its
/// range perturbed by N(0, σ²) along the ray. Rows run in parallel (rayon);
/// the noise of row `v` comes from its own PCG stream, so a seed gives the
/// same frame on any number of threads.
///
/// Culling is in image space: each object is cast against only by the pixels
/// inside the projection of its world AABB, nearest object first.
#[must_use]
pub fn render(scene: &Scene, camera: &Camera, options: &RenderOptions) -> DepthFrame {
    let k = camera.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let targets = Targets::new(scene, camera);
    let pose = camera.world_from_camera.cast::<f32>();
    let origin = Point3::from(pose.translation.vector);
    let sigma = options.noise_sigma as f32;
    let (min_range, max_range) = (options.min_range as f32, options.max_range as f32);
    // Sensor-frame directions ((u − cx)/fx, (v − cy)/fy, 1), normalised per pixel.
    let xs: Vec<f32> = (0..k.width)
        .map(|u| ((f64::from(u) - k.cx) / k.fx) as f32)
        .collect();
    let mut points = vec![[f32::NAN; 3]; w * h];
    let mut labels = vec![None; w * h];
    points
        .par_chunks_mut(w.max(1))
        .zip(labels.par_chunks_mut(w.max(1)))
        .enumerate()
        .for_each_init(Vec::new, |row_targets, (v, (row_points, row_labels))| {
            let mut rng = Pcg32::new(options.seed, v as u64);
            let y = ((v as f64 - k.cy) / k.fy) as f32;
            row_targets.clear();
            row_targets.extend(targets.in_row(v as u32));
            for (u, (point, label)) in row_points.iter_mut().zip(row_labels.iter_mut()).enumerate()
            {
                let dir = Vector3::new(xs[u], y, 1.0).normalize();
                let ray = Ray::new(origin, pose.rotation * dir);
                let mut best: Option<(ObjectId, f32)> = None;
                for t in row_targets.iter().filter(|t| t.covers_column(u as u32)) {
                    let max_toi = best.map_or(max_range, |b| b.1);
                    if let Some(toi) = t.shape.cast_ray(&t.pose, &ray, max_toi, false)
                        && toi < max_toi
                    {
                        best = Some((t.id, toi));
                    }
                }
                let Some((id, toi)) = best else {
                    continue;
                };
                let noise: f32 = StandardNormal.sample(&mut rng);
                let range = toi + sigma * noise;
                if range < min_range || range > max_range {
                    continue;
                }
                *point = (dir * range).into();
                *label = Some(id);
            }
        });
    DepthFrame {
        width: k.width,
        height: k.height,
        points,
        labels,
        world_from_sensor: camera.world_from_camera,
    }
}

/// One object as the renderer sees it: f32 pose, shape and the pixel
/// rectangle that may see it.
struct Target<'a> {
    id: ObjectId,
    shape: &'a dyn Shape,
    pose: Isometry<f32>,
    /// Inclusive pixel bounds `[u0, u1] × [v0, v1]`.
    columns: (u32, u32),
    rows: (u32, u32),
}

impl Target<'_> {
    fn covers_column(&self, u: u32) -> bool {
        self.columns.0 <= u && u <= self.columns.1
    }
}

/// The scene's objects ordered nearest first, each with the pixel rectangle
/// of its projected world AABB.
struct Targets<'a> {
    targets: Vec<Target<'a>>,
}

impl<'a> Targets<'a> {
    fn new(scene: &'a Scene, camera: &Camera) -> Self {
        let k = camera.intrinsics;
        let camera_from_world = camera.world_from_camera.inverse();
        let eye = Point3::from(camera.world_from_camera.translation.vector);
        let (umax, vmax) = (k.width.saturating_sub(1), k.height.saturating_sub(1));
        let mut near: Vec<(f64, Target<'a>)> = scene
            .objects()
            .iter()
            .filter_map(|o| {
                let pose = o.world_from_object.cast::<f32>();
                let aabb = o.shape.compute_aabb(&pose);
                let distance = f64::from(aabb.distance_to_local_point(&eye.cast::<f32>(), true));
                let (columns, rows) = project_aabb(&aabb, &camera_from_world, &k)?;
                let target = Target {
                    id: o.id,
                    shape: o.shape.as_ref(),
                    pose,
                    columns: (columns.0, columns.1.min(umax)),
                    rows: (rows.0, rows.1.min(vmax)),
                };
                Some((distance, target))
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        Self {
            targets: near.into_iter().map(|(_, t)| t).collect(),
        }
    }

    fn in_row(&self, v: u32) -> impl Iterator<Item = &Target<'a>> {
        self.targets
            .iter()
            .filter(move |t| t.rows.0 <= v && v <= t.rows.1)
    }
}

/// The pixel rectangle (columns, rows; inclusive, grown by a pixel) that
/// contains the image of a world AABB: the bounds of its corners'
/// projections, which bound the projection of the whole (convex) box when
/// every corner is in front of the camera; the whole image otherwise.
/// `None` when the box is entirely behind the camera or off the image.
fn project_aabb(
    aabb: &Aabb,
    camera_from_world: &Isometry3<f64>,
    k: &Intrinsics,
) -> Option<((u32, u32), (u32, u32))> {
    let corners = aabb.vertices().map(|c| camera_from_world * c.cast::<f64>());
    if corners.iter().all(|c| c.z <= 0.0) {
        return None;
    }
    let whole = ((0, u32::MAX), (0, u32::MAX));
    if corners.iter().any(|c| c.z < 1e-3) {
        return Some(whole);
    }
    let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for c in &corners {
        let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
        (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
    }
    let (w, h) = (f64::from(k.width), f64::from(k.height));
    if u1 < -1.0 || v1 < -1.0 || u0 > w || v0 > h {
        return None;
    }
    let clamp = |x: f64, limit: f64| (x.clamp(0.0, limit)) as u32;
    Some((
        (clamp((u0 - 1.0).floor(), w), clamp((u1 + 1.0).ceil(), w)),
        (clamp((v0 - 1.0).floor(), h), clamp((v1 + 1.0).ceil(), h)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::ObjectKind;
    use parry3d::shape::SharedShape;

    fn camera_down(z: f64, width: u32, height: u32) -> Camera {
        Camera {
            intrinsics: Intrinsics::from_hfov(width, height, 60_f64.to_radians()),
            world_from_camera: PanTilt {
                mount: Point3::new(0.0, 0.0, z),
                pan: 0.0,
                tilt: std::f64::consts::FRAC_PI_2,
            }
            .world_from_camera(),
        }
    }

    fn slab(scene: &mut Scene, top: f64) -> ObjectId {
        scene.add(
            ObjectKind::Table,
            "slab",
            SharedShape::cuboid(5.0, 5.0, 0.05),
            Isometry3::translation(0.0, 0.0, top - 0.05),
        )
    }

    #[test]
    fn look_at_and_pan_tilt_agree_and_use_the_optical_convention() {
        let a = PanTilt {
            mount: Point3::new(0.0, -1.0, 2.0),
            pan: std::f64::consts::FRAC_PI_2,
            tilt: 45_f64.to_radians(),
        }
        .world_from_camera();
        let b = look_at(
            Point3::new(0.0, -1.0, 2.0),
            Point3::new(0.0, 0.0, 1.0),
            Vector3::z(),
        );
        assert!((a.rotation.angle_to(&b.rotation)) < 1e-9);
        // Looking along +y and down: image right is world +x, image down is
        // towards the viewer and down.
        let x = a.rotation * Vector3::x();
        assert!((x - Vector3::x()).norm() < 1e-9);
        let y = a.rotation * Vector3::y();
        assert!(y.z < 0.0 && y.y < 0.0);
    }

    #[test]
    fn a_plane_at_known_distance_gives_the_right_depth() {
        let mut scene = Scene::new();
        let id = slab(&mut scene, 0.0);
        let camera = camera_down(1.5, 64, 48);
        let options = RenderOptions {
            noise_sigma: 0.0,
            ..RenderOptions::default()
        };
        let frame = render(&scene, &camera, &options);
        assert_eq!(frame.finite_count(), 64 * 48);
        assert_eq!(frame.points_on(id), 64 * 48);
        for p in &frame.points {
            assert!((p[2] - 1.5).abs() < 1e-4, "depth {}", p[2]);
        }
        // The centre ray runs along the optical axis.
        let c = frame.points[24 * 64 + 32];
        assert!(c[0].abs() < 0.02 && c[1].abs() < 0.02);
        // Noise along the ray: a 1 mm σ shows in the spread of z.
        let noisy = render(&scene, &camera, &RenderOptions::default());
        let n = noisy.points.len() as f64;
        let mean_sq = noisy
            .points
            .iter()
            .zip(&frame.points)
            .map(|(a, b)| f64::from(a[2] - b[2]).powi(2))
            .sum::<f64>()
            / n;
        let sigma_z = mean_sq.sqrt();
        assert!(sigma_z > 0.0007 && sigma_z < 0.0012, "σz = {sigma_z}");
    }

    #[test]
    fn a_part_hidden_behind_a_box_gets_no_points() {
        let mut scene = Scene::new();
        slab(&mut scene, 0.0);
        let part = scene.add_part(Isometry3::identity());
        let camera = camera_down(1.0, 160, 120);
        let seen = render(&scene, &camera, &RenderOptions::default());
        assert!(seen.points_on(part) > 100);
        // A box between the camera and the part hides it completely.
        let cover = scene.add(
            ObjectKind::Distractor,
            "cover",
            SharedShape::cuboid(0.1, 0.1, 0.01),
            Isometry3::translation(0.0, 0.0, 0.5),
        );
        let hidden = render(&scene, &camera, &RenderOptions::default());
        assert_eq!(hidden.points_on(part), 0);
        assert!(hidden.points_on(cover) > 100);
    }

    #[test]
    fn a_seed_fixes_the_frame_and_pointcloud2_has_the_layout() {
        let mut scene = Scene::new();
        slab(&mut scene, 0.0);
        scene.add_part(Isometry3::translation(0.05, 0.0, 0.0));
        let camera = camera_down(1.0, 80, 60);
        let options = RenderOptions {
            seed: 7,
            ..RenderOptions::default()
        };
        let a = render(&scene, &camera, &options);
        let b = render(&scene, &camera, &options);
        let bytes = a.to_pointcloud2_bytes();
        assert_eq!(bytes, b.to_pointcloud2_bytes());
        assert_eq!(a.labels, b.labels);
        let one_thread = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("a thread pool");
        let c = one_thread.install(|| render(&scene, &camera, &options));
        assert_eq!(bytes, c.to_pointcloud2_bytes(), "the same on one thread");
        let other = render(&scene, &camera, &RenderOptions { seed: 8, ..options });
        assert_ne!(bytes, other.to_pointcloud2_bytes());
        assert_eq!(bytes.len(), 80 * 60 * POINT_STEP);
        let p = a.points[100];
        let x = f32::from_le_bytes([bytes[1600], bytes[1601], bytes[1602], bytes[1603]]);
        assert_eq!(x, p[0]);
    }
}
