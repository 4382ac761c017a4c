//! A pinhole depth camera that renders a [`Scene`] by ray casting every pixel,
//! with Gaussian range noise and real occlusion (the first hit wins).
//!
//! Sensor frame: the REP-103 optical frame — z forward along the optical
//! axis, x right, y down in the image — in metres.

use std::collections::HashMap;

use locus_server::cloud::{CloudError, CloudView};
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use parry3d::bounding_volume::Aabb;
use parry3d::math::Isometry;
use parry3d::query::{PointQuery, Ray, RayIntersection};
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
    /// Standard deviation of the Gaussian range noise along each ray (m), of
    /// [`Sensor::Ideal`] only.
    pub noise_sigma: f64,
    /// Seed of the noise; the same seed gives the same cloud.
    pub seed: u64,
    /// Returns nearer than this are dropped (m, along the ray).
    pub min_range: f64,
    /// Returns farther than this are dropped (m, along the ray).
    pub max_range: f64,
    /// What the sensor does to the ideal ray-cast depth.
    pub sensor: Sensor,
}

impl Default for RenderOptions {
    /// The structured-light sensor ([`StructuredLight::default`]), seed 0,
    /// a 0.2–4 m working range; 1 mm σ when switched to [`Sensor::Ideal`].
    fn default() -> Self {
        Self {
            noise_sigma: 0.001,
            seed: 0,
            min_range: 0.2,
            max_range: 4.0,
            sensor: Sensor::default(),
        }
    }
}

impl RenderOptions {
    /// The ideal sensor: every ray returns, with N(0, σ²) range noise of
    /// [`RenderOptions::noise_sigma`] and nothing else.
    #[must_use]
    pub fn ideal() -> Self {
        Self {
            sensor: Sensor::Ideal,
            ..Self::default()
        }
    }
}

/// The depth-sensor model.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Sensor {
    /// The ray-cast depth with Gaussian range noise of constant σ.
    Ideal,
    /// A structured-light / stereo sensor: see [`StructuredLight`].
    StructuredLight(StructuredLight),
}

impl Default for Sensor {
    fn default() -> Self {
        Sensor::StructuredLight(StructuredLight::default())
    }
}

impl Sensor {
    /// `ideal` or `realistic` (the structured-light default), as a CLI flag
    /// or the `LOCUS_SENSOR` variable names it; `None` for anything else.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "ideal" => Some(Sensor::Ideal),
            "realistic" | "structured-light" => Some(Sensor::default()),
            _ => None,
        }
    }

    /// The sensor `LOCUS_SENSOR` names (`ideal` or `realistic`), the
    /// realistic one when it is unset or unknown.
    #[must_use]
    pub fn from_env() -> Self {
        std::env::var("LOCUS_SENSOR")
            .ok()
            .and_then(|s| Self::from_name(&s))
            .unwrap_or_default()
    }
}

/// A structured-light depth sensor (a projector and a camera with a short
/// baseline: Kinect v1, RealSense D4xx, Zivid-like), applied per pixel in
/// this order:
///
/// 1. **random dropout** with probability [`dropout`](Self::dropout);
/// 2. **grazing dropout**: with θ the angle between the ray and the surface
///    normal, the pixel drops with probability
///    (θ − θ₀) / (θ₁ − θ₀) clamped to [0, 1]: none below θ₀ = 70°, all
///    past θ₁ = 82°;
/// 3. **flying pixels**: a pixel whose 3 × 3 neighbourhood of ideal depths
///    spans a jump of more than [`edge_jump`](Self::edge_jump) gets, with
///    probability [`flying`](Self::flying), the depth
///    z_fg + t (z_bg − z_fg), t ~ U(0, 1), between the neighbourhood's
///    nearest (foreground) and farthest (background) depth, along its ray;
/// 4. **range noise** along the ray, N(0, σ(z)²) with
///    σ(z) = σ₀ + k z² (z the depth along the optical axis, m);
/// 5. **quantisation** of the disparity: depth is stored as
///    z = c / round(c / z), a step Δz ≈ z² / c; c is set by the step at
///    0.5 m (Δz = 0.25 m² / c).
///
/// Defaults: σ₀ = 0.2 mm, k = 0.8 mm/m² (σ = 0.4 mm at 0.5 m, 1.35 mm at
/// 1.2 m), 1 % dropout, θ₀ = 70°, θ₁ = 82°, a 5 mm edge jump, flying
/// probability 0.5, a 0.05 mm step at 0.5 m (0.29 mm at 1.2 m).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct StructuredLight {
    /// σ₀ (m).
    pub sigma0: f64,
    /// k (m⁻¹: σ in m = σ₀ + k · z², z in m).
    pub sigma_k: f64,
    /// Probability that a pixel drops at random.
    pub dropout: f64,
    /// θ₀: grazing dropout starts past this angle (rad).
    pub grazing_start: f64,
    /// θ₁: every pixel past this angle drops (rad).
    pub grazing_end: f64,
    /// Smallest depth jump in a 3 × 3 neighbourhood that gives flying pixels (m).
    pub edge_jump: f64,
    /// Probability that a pixel at a depth edge flies.
    pub flying: f64,
    /// The depth step at 0.5 m (m); 0 turns quantisation off.
    pub step_at_half_metre: f64,
}

impl Default for StructuredLight {
    fn default() -> Self {
        Self {
            sigma0: 0.0002,
            sigma_k: 0.0008,
            dropout: 0.01,
            grazing_start: 70_f64.to_radians(),
            grazing_end: 82_f64.to_radians(),
            edge_jump: 0.005,
            flying: 0.5,
            step_at_half_metre: 0.000_05,
        }
    }
}

impl StructuredLight {
    /// σ(z) = σ₀ + k z² (m), z the depth (m).
    #[must_use]
    pub fn sigma(&self, z: f64) -> f64 {
        self.sigma0 + self.sigma_k * z * z
    }

    /// The probability of a grazing dropout at angle θ (rad) between the
    /// ray and the surface normal.
    #[must_use]
    pub fn grazing_dropout(&self, theta: f64) -> f64 {
        ((theta - self.grazing_start) / (self.grazing_end - self.grazing_start).max(1e-9))
            .clamp(0.0, 1.0)
    }

    /// The depth `z` (m) quantised in disparity: c / round(c / z).
    #[must_use]
    pub fn quantise(&self, z: f64) -> f64 {
        if self.step_at_half_metre <= 0.0 || z <= 0.0 {
            return z;
        }
        let c = 0.25 / self.step_at_half_metre;
        let d = (c / z).round().max(1.0);
        c / d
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

/// Bytes per point of [`DepthFrame::to_pointcloud2_bytes`]: x y z float32
/// and a packed rgb at offset 12.
pub const POINT_STEP: usize = 16;

/// Offset of the packed `rgb` field (uint32 0x00RRGGBB, read as the float32
/// of ROS's `rgb` field) in a [`POINT_STEP`] record.
pub const RGB_OFFSET: usize = 12;

/// The grey-ish colour of an object in the cloud (0x00RRGGBB): a hash of its
/// id, so neighbouring objects differ.
#[must_use]
pub fn object_rgb(id: ObjectId) -> u32 {
    let h = id.0.wrapping_mul(0x9E37_79B9).rotate_left(13);
    let c = |s: u32| 0x40 + ((h >> s) & 0x7F);
    (c(0) << 16) | (c(8) << 8) | c(16)
}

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
    /// little-endian float32 x y z at offsets 0 4 8 and the packed rgb of
    /// the object hit at [`RGB_OFFSET`] ([`object_rgb`]), [`POINT_STEP`]
    /// bytes a point; NaN x y z and rgb 0 where there is no return.
    #[must_use]
    pub fn to_pointcloud2_bytes(&self) -> Vec<u8> {
        let mut out = vec![0; self.points.len() * POINT_STEP];
        for ((bytes, p), label) in out
            .chunks_exact_mut(POINT_STEP)
            .zip(&self.points)
            .zip(&self.labels)
        {
            for (field, c) in bytes.chunks_exact_mut(4).zip(p) {
                field.copy_from_slice(&c.to_le_bytes());
            }
            let rgb = label.map_or(0, object_rgb);
            bytes[RGB_OFFSET..RGB_OFFSET + 4].copy_from_slice(&rgb.to_le_bytes());
        }
        out
    }

    /// The frame as the server receives it: the
    /// [`to_pointcloud2_bytes`](Self::to_pointcloud2_bytes) record with its
    /// organised shape, for [`SensorCloud::view`].
    #[must_use]
    pub fn to_sensor_cloud(&self) -> SensorCloud {
        SensorCloud {
            bytes: self.to_pointcloud2_bytes(),
            width: self.width,
            height: self.height,
        }
    }
}

/// A [`DepthFrame`]'s organised cloud in the `PointCloud2` layout (sensor
/// frame, [`POINT_STEP`] bytes a point), owning the bytes that a
/// [`CloudView`] borrows.
#[derive(Clone, Debug)]
pub struct SensorCloud {
    bytes: Vec<u8>,
    width: u32,
    height: u32,
}

impl SensorCloud {
    /// The cloud as the server's Locate and Segment read it: organised
    /// `width × height`, no point limit.
    ///
    /// # Errors
    /// Never for a rendered frame; [`CloudError`] if the bytes and the
    /// shape disagree.
    pub fn view(&self) -> Result<CloudView<'_>, CloudError> {
        CloudView::try_new(
            &self.bytes,
            POINT_STEP as u32,
            self.width,
            self.height,
            usize::MAX,
        )
    }
}

impl DepthFrame {
    /// The frame as a `16UC1` depth image: z in millimetres, rounded, row
    /// by row; 0 where there is no return (or z is beyond 65.535 m).
    #[must_use]
    pub fn to_depth_mm(&self) -> Vec<u16> {
        self.points
            .iter()
            .map(|p| {
                let mm = (p[2] * 1000.0).round();
                if mm.is_finite() && mm > 0.0 && mm <= f32::from(u16::MAX) {
                    mm as u16
                } else {
                    0
                }
            })
            .collect()
    }
}

/// Renders `scene` from `camera`: one ray per pixel, the first hit wins,
/// then the sensor model of `options` ([`Sensor`]) turns the ideal depth
/// into what the sensor reports. Rows run in parallel (rayon); the noise of
/// row `v` comes from its own PCG stream, so a seed gives the same frame on
/// any number of threads.
///
/// Culling is in image space: each object is cast against only by the pixels
/// inside the projection of its world AABB, nearest object first.
#[must_use]
pub fn render(scene: &Scene, camera: &Camera, options: &RenderOptions) -> DepthFrame {
    let k = camera.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let hits = cast(scene, camera, options.max_range as f32);
    let (min_range, max_range) = (options.min_range, options.max_range);
    let mut points = vec![[f32::NAN; 3]; w * h];
    let mut labels = vec![None; w * h];
    points
        .par_chunks_mut(w.max(1))
        .zip(labels.par_chunks_mut(w.max(1)))
        .enumerate()
        .for_each(|(v, (row_points, row_labels))| {
            let mut rng = Pcg32::new(options.seed, v as u64);
            for (u, (point, label)) in row_points.iter_mut().zip(row_labels.iter_mut()).enumerate()
            {
                let Some(hit) = hits.hits[v * w + u] else {
                    continue;
                };
                let dir = hits.directions[u + v * w];
                let (range, id) = match options.sensor {
                    Sensor::Ideal => {
                        let noise: f64 = StandardNormal.sample(&mut rng);
                        (f64::from(hit.range) + options.noise_sigma * noise, hit.id)
                    }
                    Sensor::StructuredLight(sl) => {
                        match structured_light(&sl, &hits, u, v, &hit, dir, &mut rng) {
                            Some(r) => r,
                            None => continue,
                        }
                    }
                };
                if range < min_range || range > max_range {
                    continue;
                }
                *point = (dir * range as f32).into();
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

/// The structured-light model at pixel `(u, v)`: the range it reports along
/// the ray (m) and the object it is labelled with (a flying pixel's is the
/// surface it lies nearer to), `None` when it drops. See
/// [`StructuredLight`] for the steps.
fn structured_light(
    sl: &StructuredLight,
    hits: &Hits,
    u: usize,
    v: usize,
    hit: &Hit,
    dir: Vector3<f32>,
    rng: &mut Pcg32,
) -> Option<(f64, ObjectId)> {
    // Every draw is made whatever the outcome, so one pixel's fate never
    // shifts the stream of the next.
    let [d_random, d_grazing, d_fly, t_fly]: [f64; 4] =
        std::array::from_fn(|_| rand::Rng::random::<f64>(rng));
    let noise: f64 = StandardNormal.sample(rng);
    if d_random < sl.dropout {
        return None;
    }
    let cos = f64::from(hit.cos_incidence).clamp(0.0, 1.0);
    if d_grazing < sl.grazing_dropout(cos.acos()) {
        return None;
    }
    let cos_axis = f64::from(dir.z).max(1e-6);
    let mut z = f64::from(hit.range) * cos_axis;
    let mut id = hit.id;
    if let Some(((near, fg), (far, bg))) = hits.edge(u, v)
        && far - near > sl.edge_jump
        && d_fly < sl.flying
    {
        z = near + t_fly * (far - near);
        id = if t_fly < 0.5 { fg } else { bg };
    }
    z += sl.sigma(z) * noise;
    Some((sl.quantise(z) / cos_axis, id))
}

/// The first hit of one pixel's ray.
#[derive(Copy, Clone, Debug)]
struct Hit {
    id: ObjectId,
    /// Distance along the ray (m).
    range: f32,
    /// |cos| of the angle between the ray and the surface normal.
    cos_incidence: f32,
}

/// The ideal ray cast of a whole frame.
struct Hits {
    width: usize,
    height: usize,
    hits: Vec<Option<Hit>>,
    /// Unit sensor-frame direction per pixel, row-major.
    directions: Vec<Vector3<f32>>,
}

impl Hits {
    /// The ideal depth (m, along the optical axis) of pixel `(u, v)`.
    fn depth(&self, u: usize, v: usize) -> Option<f64> {
        let i = v * self.width + u;
        self.hits[i].map(|h| f64::from(h.range) * f64::from(self.directions[i].z))
    }

    /// The nearest and farthest ideal depth in the 3 × 3 neighbourhood of
    /// `(u, v)` (pixels without a hit left out).
    #[cfg(test)]
    fn depth_span(&self, u: usize, v: usize) -> Option<(f64, f64)> {
        self.edge(u, v).map(|((near, _), (far, _))| (near, far))
    }

    /// The nearest and farthest ideal depth in the 3 × 3 neighbourhood of
    /// `(u, v)`, each with the object hit there.
    #[allow(clippy::type_complexity)]
    fn edge(&self, u: usize, v: usize) -> Option<((f64, ObjectId), (f64, ObjectId))> {
        let mut span: Option<((f64, ObjectId), (f64, ObjectId))> = None;
        for dv in -1_i64..=1 {
            for du in -1_i64..=1 {
                let (x, y) = (u as i64 + du, v as i64 + dv);
                if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
                    continue;
                }
                let (x, y) = (x as usize, y as usize);
                if let (Some(z), Some(h)) = (self.depth(x, y), self.hits[y * self.width + x]) {
                    let here = (z, h.id);
                    span = Some(span.map_or((here, here), |(a, b)| {
                        (
                            if z < a.0 { here } else { a },
                            if z > b.0 { here } else { b },
                        )
                    }));
                }
            }
        }
        span
    }
}

/// Casts every pixel's ray: the first hit within `max_range`, its range and
/// incidence.
fn cast(scene: &Scene, camera: &Camera, max_range: f32) -> Hits {
    let k = camera.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let targets = Targets::new(scene, camera);
    let pose = camera.world_from_camera.cast::<f32>();
    let origin = Point3::from(pose.translation.vector);
    // Sensor-frame directions ((u − cx)/fx, (v − cy)/fy, 1), normalised per pixel.
    let xs: Vec<f32> = (0..k.width)
        .map(|u| ((f64::from(u) - k.cx) / k.fx) as f32)
        .collect();
    let directions: Vec<Vector3<f32>> = (0..h)
        .flat_map(|v| {
            let y = ((v as f64 - k.cy) / k.fy) as f32;
            xs.iter().map(move |&x| Vector3::new(x, y, 1.0).normalize())
        })
        .collect();
    let mut hits = vec![None; w * h];
    hits.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each_init(Vec::new, |row_targets, (v, row)| {
            row_targets.clear();
            row_targets.extend(targets.in_row(v as u32));
            for (u, slot) in row.iter_mut().enumerate() {
                let dir = directions[v * w + u];
                let ray = Ray::new(origin, pose.rotation * dir);
                let mut best: Option<(ObjectId, RayIntersection)> = None;
                for t in row_targets.iter().filter(|t| t.covers_column(u as u32)) {
                    let max_toi = best.map_or(max_range, |b| b.1.time_of_impact);
                    if let Some(hit) = t
                        .shape
                        .cast_ray_and_get_normal(&t.pose, &ray, max_toi, false)
                        && hit.time_of_impact < max_toi
                    {
                        best = Some((t.id, hit));
                    }
                }
                *slot = best.map(|(id, hit)| Hit {
                    id,
                    range: hit.time_of_impact,
                    cos_incidence: ray.dir.dot(&hit.normal).abs() / ray.dir.norm().max(1e-12),
                });
            }
        });
    Hits {
        width: w,
        height: h,
        hits,
        directions,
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
            ..RenderOptions::ideal()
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
        let noisy = render(&scene, &camera, &RenderOptions::ideal());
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

    /// Only the one effect under test: no random dropout, no flying pixels,
    /// no quantisation, no noise, unless set.
    fn bare() -> StructuredLight {
        StructuredLight {
            sigma0: 0.0,
            sigma_k: 0.0,
            dropout: 0.0,
            flying: 0.0,
            step_at_half_metre: 0.0,
            ..StructuredLight::default()
        }
    }

    fn with(sl: StructuredLight) -> RenderOptions {
        RenderOptions {
            sensor: Sensor::StructuredLight(sl),
            seed: 3,
            ..RenderOptions::default()
        }
    }

    /// RMS of the depth error over the pixels both frames see.
    fn depth_rms(a: &DepthFrame, b: &DepthFrame) -> f64 {
        let (mut sum, mut n) = (0.0, 0usize);
        for (p, q) in a.points.iter().zip(&b.points) {
            if p[2].is_finite() && q[2].is_finite() {
                sum += f64::from(p[2] - q[2]).powi(2);
                n += 1;
            }
        }
        (sum / n.max(1) as f64).sqrt()
    }

    #[test]
    fn structured_light_noise_grows_with_depth_squared() {
        let mut scene = Scene::new();
        slab(&mut scene, 0.0);
        let noisy = with(StructuredLight {
            sigma0: 0.0002,
            sigma_k: 0.0008,
            ..bare()
        });
        let mut sigmas = Vec::new();
        for z in [0.5, 1.2] {
            let camera = camera_down(z, 120, 90);
            let clean = render(&scene, &camera, &with(bare()));
            let frame = render(&scene, &camera, &noisy);
            let got = depth_rms(&frame, &clean);
            let want = 0.0002 + 0.0008 * z * z;
            assert!(
                (got / want - 1.0).abs() < 0.1,
                "z {z}: σ {got}, model {want}"
            );
            sigmas.push(got);
        }
        assert!(sigmas[1] > 3.0 * sigmas[0], "{sigmas:?}");
    }

    #[test]
    fn grazing_pixels_drop_past_70_degrees_and_all_past_82() {
        // A narrow view: every ray within 5° of the optical axis.
        let camera = Camera {
            intrinsics: Intrinsics::from_hfov(100, 100, 10_f64.to_radians()),
            ..camera_down(1.0, 100, 100)
        };
        let mut seen = Vec::new();
        for deg in [60.0, 76.0, 88.0] {
            let mut scene = Scene::new();
            // A big plane through (0, 0, 0.2) tilted by `deg` about x: its
            // normal makes about `deg` with the (near-vertical) rays.
            let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), f64::to_radians(deg));
            scene.add(
                ObjectKind::Table,
                "tilted",
                SharedShape::cuboid(3.0, 3.0, 0.001),
                Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.2), tilt),
            );
            let ideal = render(&scene, &camera, &RenderOptions::ideal()).finite_count();
            let real = render(&scene, &camera, &with(bare())).finite_count();
            seen.push(real as f64 / ideal as f64);
        }
        assert!(seen[0] > 0.99, "60°: {seen:?}");
        assert!(seen[1] > 0.2 && seen[1] < 0.8, "76°: {seen:?}");
        assert!(seen[2] < 0.01, "88°: {seen:?}");
    }

    #[test]
    fn flying_pixels_appear_only_at_depth_edges_and_between_the_surfaces() {
        let mut scene = Scene::new();
        slab(&mut scene, 0.0);
        scene.add(
            ObjectKind::Distractor,
            "block",
            SharedShape::cuboid(0.05, 0.05, 0.05),
            Isometry3::translation(0.0, 0.0, 0.05),
        );
        let camera = camera_down(0.8, 160, 120);
        let clean = render(&scene, &camera, &with(bare()));
        let flying = render(
            &scene,
            &camera,
            &with(StructuredLight {
                flying: 1.0,
                ..bare()
            }),
        );
        let hits = cast(&scene, &camera, 4.0);
        let (w, h) = (160, 120);
        let mut moved = 0;
        for v in 0..h {
            for u in 0..w {
                let (a, b) = (clean.points[v * w + u][2], flying.points[v * w + u][2]);
                if (a - b).abs() > 1e-4 {
                    moved += 1;
                    let (near, far) = hits.depth_span(u, v).expect("a neighbourhood");
                    assert!(far - near > 0.005, "({u}, {v}) moved off an edge");
                    let b = f64::from(b);
                    assert!(
                        b >= near - 1e-4 && b <= far + 1e-4,
                        "({u}, {v}): {b} outside"
                    );
                }
            }
        }
        // The block's outline is about 4 × 60 pixels long, two pixels wide.
        assert!(moved > 100, "{moved} flying pixels");
        assert!(moved < 1000, "{moved} flying pixels");
    }

    #[test]
    fn random_dropout_gives_nan_and_the_cloud_keeps_its_layout() {
        let mut scene = Scene::new();
        let table = slab(&mut scene, 0.0);
        let camera = camera_down(0.7, 200, 150);
        let frame = render(
            &scene,
            &camera,
            &with(StructuredLight {
                dropout: 0.01,
                ..bare()
            }),
        );
        let n = 200 * 150;
        let missing = n - frame.finite_count();
        assert!(
            missing > n / 200 && missing < n * 3 / 200,
            "{missing} of {n}"
        );
        let bytes = frame.to_pointcloud2_bytes();
        assert_eq!(bytes.len(), n * POINT_STEP);
        let f = |at: usize| {
            f32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let u = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let mut nan = 0;
        for (i, label) in frame.labels.iter().enumerate() {
            let at = i * POINT_STEP;
            match label {
                None => {
                    assert!(f(at).is_nan() && f(at + 4).is_nan() && f(at + 8).is_nan());
                    assert_eq!(u(at + RGB_OFFSET), 0);
                    nan += 1;
                }
                Some(id) => {
                    assert_eq!(f(at + 8), frame.points[i][2]);
                    assert_eq!(u(at + RGB_OFFSET), object_rgb(*id));
                    assert_eq!(*id, table);
                }
            }
        }
        assert_eq!(nan, missing);
        // The server's view of the same bytes: organised, point for point.
        let sensor_cloud = frame.to_sensor_cloud();
        let view = sensor_cloud
            .view()
            .expect("a rendered frame is a valid cloud");
        assert_eq!(view.shape(), Some((200, 150)));
        assert_eq!(view.data(), &bytes[..]);
    }

    #[test]
    fn depth_is_quantised_in_disparity() {
        let sl = StructuredLight::default();
        // Neighbouring levels near 0.5 m and 1.2 m.
        let c = 0.25 / sl.step_at_half_metre;
        let gap = |z: f64| {
            let d = (c / z).round();
            c / (d - 1.0) - c / d
        };
        assert!((gap(0.5) - 0.000_05).abs() < 2e-6, "{}", gap(0.5));
        assert!((gap(1.2) - 0.000_288).abs() < 1e-5, "{}", gap(1.2));
        let mut scene = Scene::new();
        slab(&mut scene, 0.0);
        let frame = render(
            &scene,
            &camera_down(0.5, 64, 48),
            &with(StructuredLight {
                step_at_half_metre: 0.000_05,
                sigma0: 0.0005,
                ..bare()
            }),
        );
        for p in frame.points.iter().filter(|p| p[2].is_finite()) {
            let z = f64::from(p[2]);
            let d = c / z;
            assert!(
                (d - d.round()).abs() < 0.01,
                "z {z} is off the disparity grid"
            );
        }
    }
}
