//! Verification (docs/pose-estimation.md, step 5) against a min-range map
//! projected from the cloud: each visible model point is an inlier, a
//! free-space violation (the camera saw through where the model would be),
//! occluded, or at an edge (seen through, but a pixel next to it holds a
//! surface at the point's range: a depth edge blurred by mixed and flying
//! pixels, or a pose a pixel off, is no evidence either way).

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use super::PreparedModel;
use crate::maths::{RawMoments, dot, sorted_eigen};

/// A pinhole min-range image of the cloud around the sensor.
pub(crate) struct DepthMap {
    origin: [f32; 3],
    /// Rows: camera x, y, z (optical axis) in world coordinates.
    rot: [[f32; 3]; 3],
    f: f32,
    u0: f32,
    v0: f32,
    w: usize,
    h: usize,
    range: Vec<f32>,
    /// How many pixels round a pixel a surface may be and still count as
    /// there: a model point seen through only at the edge of its surface,
    /// by a mixed or flying pixel or a pose a pixel off, is not free space.
    slack: usize,
    /// The reach of [`DepthMap::flying`], map pixels.
    fly_slack: usize,
}

const MAX_PIXELS: usize = 4_000_000;

/// A pixel seen behind the model is a flying pixel only if fewer than one
/// in this many of the pixels round it are at its range, and at least one
/// in this many at the model's: a rim is a surface, and a flying pixel
/// sits on none (the scene's own flying pixels, at random ranges, are no
/// rim).
const FLYING_SHARE: usize = 4;

impl DepthMap {
    /// `pixel_angle`: the map's pixel; `slack_angle`: how far round a
    /// pixel a surface may be to count as there; `flying_angle`: how far
    /// round it [`DepthMap::flying`] looks (radians).
    pub(crate) fn build(
        points: &[[f32; 3]],
        sensor: Point3<f32>,
        pixel_angle: f32,
        slack_angle: f32,
        flying_angle: f32,
    ) -> Self {
        let o = [sensor.x, sensor.y, sensor.z];
        // Optical axis: mean viewing direction of a subsample.
        let stride = (points.len() / 4096).max(1);
        let mut axis = Vector3::<f64>::zeros();
        for p in points.iter().step_by(stride) {
            let d = Vector3::new(
                (p[0] - o[0]) as f64,
                (p[1] - o[1]) as f64,
                (p[2] - o[2]) as f64,
            );
            let n = d.norm();
            if n > 1e-9 && n.is_finite() {
                axis += d / n;
            }
        }
        let z = if axis.norm() > 1e-9 {
            axis.normalize().cast::<f32>()
        } else {
            Vector3::z()
        };
        let x = z
            .cross(&if z.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            })
            .normalize();
        let y = z.cross(&x);
        let rot: [[f32; 3]; 3] = [x.into(), y.into(), z.into()];
        let project = |p: &[f32; 3]| -> Option<(f32, f32, f32)> {
            let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
            let cz = rot[2][0] * d[0] + rot[2][1] * d[1] + rot[2][2] * d[2];
            if cz.is_nan() || cz <= 1e-3 {
                return None;
            }
            let cx = rot[0][0] * d[0] + rot[0][1] * d[1] + rot[0][2] * d[2];
            let cy = rot[1][0] * d[0] + rot[1][1] * d[1] + rot[1][2] * d[2];
            let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            Some((cx / cz, cy / cz, r))
        };
        let (mut umin, mut umax, mut vmin, mut vmax) = (
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
        );
        for p in points {
            if let Some((u, v, _)) = project(p)
                && u.is_finite()
                && v.is_finite()
            {
                umin = umin.min(u);
                umax = umax.max(u);
                vmin = vmin.min(v);
                vmax = vmax.max(v);
            }
        }
        if !umin.is_finite() {
            return Self {
                origin: o,
                rot,
                f: 1.0,
                u0: 0.0,
                v0: 0.0,
                w: 0,
                h: 0,
                range: Vec::new(),
                slack: 0,
                fly_slack: 0,
            };
        }
        // Widen by a margin so model points just outside the cloud project.
        let margin = 0.05 * ((umax - umin).max(vmax - vmin)).max(0.05);
        umin -= margin;
        vmin -= margin;
        umax += margin;
        vmax += margin;
        let mut pix = pixel_angle.max(1e-5);
        while ((umax - umin) / pix) as usize * ((vmax - vmin) / pix) as usize > MAX_PIXELS {
            pix *= 1.25;
        }
        let f = 1.0 / pix;
        let w = ((umax - umin) * f) as usize + 1;
        let h = ((vmax - vmin) * f) as usize + 1;
        let mut range = vec![f32::INFINITY; w * h];
        for p in points {
            if let Some((u, v, r)) = project(p) {
                let (x, y) = ((u - umin) * f, (v - vmin) * f);
                if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
                    let cell = &mut range[y as usize * w + x as usize];
                    if r < *cell {
                        *cell = r;
                    }
                }
            }
        }
        let slack = ((slack_angle * f).ceil() as usize).min(8);
        let fly_slack = ((flying_angle * f).ceil() as usize).min(8);
        Self {
            origin: o,
            rot,
            f,
            u0: umin,
            v0: vmin,
            w,
            h,
            range,
            slack,
            fly_slack,
        }
    }

    /// The map pixel (column, row; fractional) that sees `q`, and the range
    /// of `q`. `None` behind the sensor or outside the map.
    #[inline]
    pub(crate) fn project(&self, q: &[f32; 3]) -> Option<(f32, f32, f32)> {
        let o = self.origin;
        let d = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
        let r = &self.rot;
        let cz = r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2];
        if cz <= 1e-3 {
            return None;
        }
        let cx = r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2];
        let cy = r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2];
        let x = (cx / cz - self.u0) * self.f;
        let y = (cy / cz - self.v0) * self.f;
        if !(x >= 0.0 && y >= 0.0) || x as usize >= self.w || y as usize >= self.h {
            return None;
        }
        let range = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        Some((x, y, range))
    }

    /// The unit world direction of the ray through the centre of pixel
    /// (x, y).
    #[inline]
    pub(crate) fn ray(&self, x: usize, y: usize) -> [f32; 3] {
        let u = (x as f32 + 0.5) / self.f + self.u0;
        let v = (y as f32 + 0.5) / self.f + self.v0;
        let r = &self.rot;
        let d = [
            r[0][0] * u + r[1][0] * v + r[2][0],
            r[0][1] * u + r[1][1] * v + r[2][1],
            r[0][2] * u + r[1][2] * v + r[2][2],
        ];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        [d[0] / n, d[1] / n, d[2] / n]
    }

    /// The sensor origin, world frame.
    /// Whether map pixel `at` holds a return of its own (not one borrowed
    /// from a neighbour by `lookup_at`).
    #[inline]
    pub(crate) fn returned(&self, at: usize) -> bool {
        self.range.get(at).is_some_and(|r| r.is_finite())
    }

    pub(crate) fn origin(&self) -> [f32; 3] {
        self.origin
    }

    /// The observed range of pixel (x, y), if the cloud has one there.
    #[inline]
    pub(crate) fn observed(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.w && y < self.h)
            .then(|| self.range[y * self.w + x])
            .filter(|r| r.is_finite())
    }

    /// The angle one map pixel spans, radians.
    pub(crate) fn pixel_angle(&self) -> f32 {
        1.0 / self.f
    }

    /// The map's size in pixels (columns, rows).
    pub(crate) fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    /// (observed range along the ray through q, range of q). The pixel's own
    /// value, or the nearest of the 3×3 around it when it is empty.
    #[inline]
    pub(crate) fn lookup(&self, q: &[f32; 3]) -> Option<(f32, f32)> {
        self.lookup_at(q).map(|(obs, r, _)| (obs, r))
    }

    /// Whether a pixel within the edge slack of pixel `at` (an index from
    /// [`DepthMap::lookup_at`]) sees a surface in `lo..=hi` (ranges).
    #[inline]
    pub(crate) fn surface_near(&self, at: usize, lo: f32, hi: f32) -> bool {
        let k = self.slack;
        let (x, y) = (at % self.w.max(1), at / self.w.max(1));
        (y.saturating_sub(k)..(y + k + 1).min(self.h)).any(|yy| {
            self.range[yy * self.w + x.saturating_sub(k)..yy * self.w + (x + k + 1).min(self.w)]
                .iter()
                .any(|&v| v >= lo && v <= hi)
        })
    }

    /// Whether pixel `at`, seen at range `obs` behind a model point at range
    /// `r`, may be a flying pixel of the model's own rim: within the map's
    /// flying reach of it (`Scales::flying_reach`), a surface within `tol`
    /// of `r` (the rim it flew from), one behind `obs` (the background it
    /// flew towards), and few pixels near `obs` itself: a flying pixel
    /// lies between surfaces, on none (`FLYING_SHARE`). A pose overhanging
    /// a real rim sees a surface there, which its neighbours continue.
    #[inline]
    pub(crate) fn flying(&self, at: usize, r: f32, obs: f32, tol: f32) -> bool {
        let k = self.fly_slack;
        let (x, y) = (at % self.w.max(1), at / self.w.max(1));
        let mut behind = false;
        let (mut populated, mut on_obs, mut rim) = (0usize, 0usize, 0usize);
        for yy in y.saturating_sub(k)..(y + k + 1).min(self.h) {
            let row = yy * self.w;
            for xx in x.saturating_sub(k)..(x + k + 1).min(self.w) {
                let v = self.range[row + xx];
                if !v.is_finite() || row + xx == at {
                    continue;
                }
                populated += 1;
                rim += usize::from((v - r).abs() <= tol);
                behind |= v > obs + tol;
                on_obs += usize::from((v - obs).abs() <= tol);
            }
        }
        behind && on_obs * FLYING_SHARE < populated && rim * FLYING_SHARE >= populated
    }

    /// [`DepthMap::lookup`] with the index of q's pixel.
    #[inline]
    pub(crate) fn lookup_at(&self, q: &[f32; 3]) -> Option<(f32, f32, usize)> {
        let o = self.origin;
        let d = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
        let r = &self.rot;
        let cz = r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2];
        if cz <= 1e-3 {
            return None;
        }
        let cx = r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2];
        let cy = r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2];
        let x = (cx / cz - self.u0) * self.f;
        let y = (cy / cz - self.v0) * self.f;
        if !(x >= 0.0 && y >= 0.0) || x as usize >= self.w || y as usize >= self.h {
            return None;
        }
        let (x, y) = (x as usize, y as usize);
        let range = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let at = y * self.w + x;
        let own = self.range[at];
        if own.is_finite() {
            return Some((own, range, at));
        }
        let mut best = f32::INFINITY;
        let mut best_diff = f32::INFINITY;
        for yy in y.saturating_sub(1)..(y + 2).min(self.h) {
            for xx in x.saturating_sub(1)..(x + 2).min(self.w) {
                let v = self.range[yy * self.w + xx];
                if v.is_finite() && (v - range).abs() < best_diff {
                    best_diff = (v - range).abs();
                    best = v;
                }
            }
        }
        best.is_finite().then_some((best, range, at))
    }
}

/// Classification thresholds, metres.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Tolerances {
    pub(crate) inlier: f32,
    pub(crate) free_space: f32,
}

/// Counts over visible model points.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Tally {
    pub(crate) visible: u32,
    pub(crate) inliers: u32,
    pub(crate) violations: u32,
    pub(crate) occluded: u32,
    pub(crate) unknown: u32,
    /// Seen through only at the edge of a surface: within the edge slack of
    /// the pixel, the surface is there (not judged either way).
    pub(crate) edge: u32,
    /// Of the unknown: seen behind the model by more than the inlier band
    /// and less than the free-space band (a near miss).
    pub(crate) near: u32,
    /// Σ over the inliers of 1 − (δ / inlier band)², δ the range residual:
    /// the inliers weighted by how well they fit. A true pose's residuals
    /// are the noise (a weight of about 0.9 each); a pose a step of the
    /// scene off over part of its surface, within the band at range (a
    /// plate turned over, its hole over the real plate's top, 3 σ at
    /// 1.2 m), loses that part's weight while its inlier count stays.
    pub(crate) fit: f64,
    /// The inliers' moments, object frame.
    support: RawMoments,
}

impl Tally {
    /// Visible points the camera could have seen (not occluded, not unknown).
    pub(crate) fn seen(&self) -> u32 {
        self.visible - self.occluded - self.unknown - self.edge
    }

    /// The plane the inliers lie closest to, object frame: their centroid
    /// and the axis of their smallest spread.
    pub(crate) fn plane(&self) -> ([f64; 3], [f64; 3]) {
        self.support.plane()
    }

    /// The smallest principal standard deviation of the inliers (metres):
    /// near zero when all the support lies in one plane.
    pub(crate) fn thickness(&self) -> f64 {
        sorted_eigen(&self.support.covariance()).0[0]
            .max(0.0)
            .sqrt()
    }
}

/// The world-frame view of a pose: the object-frame direction to the sensor,
/// the rotation and translation as f32.
pub(crate) struct PoseView {
    pub(crate) rot: Matrix3<f32>,
    pub(crate) trans: Vector3<f32>,
    pub(crate) view: usize,
    pub(crate) dir_obj: [f32; 3],
}

impl PoseView {
    pub(crate) fn new(model: &PreparedModel, pose: &Isometry3<f64>, sensor: &Point3<f32>) -> Self {
        let pose = pose.cast::<f32>();
        let rot = *pose.rotation.to_rotation_matrix().matrix();
        let trans = pose.translation.vector;
        let c = pose * Point3::from(model.centroid);
        let d = rot.transpose() * (sensor - c);
        let d = d.normalize();
        let dir_obj: [f32; 3] = d.into();
        Self {
            rot,
            trans,
            view: model.nearest_view(&dir_obj),
            dir_obj,
        }
    }

    #[inline]
    pub(crate) fn world(&self, p: &[f32; 3]) -> [f32; 3] {
        let q = self.rot * Vector3::from(*p) + self.trans;
        [q.x, q.y, q.z]
    }

    /// Whether fine point i is visible and faces the sensor at more than
    /// `min_cos` (object-frame approximation of the view ray).
    #[inline]
    pub(crate) fn sees(&self, model: &PreparedModel, i: usize, min_cos: f32) -> bool {
        model.visible(self.view, i) && dot(&model.fine_nrm[i], &self.dir_obj) > min_cos
    }
}

/// Classifies the fine points `indices` (or all, when `None`) at a pose.
pub(crate) fn tally(
    model: &PreparedModel,
    pv: &PoseView,
    depth: &DepthMap,
    tol: &Tolerances,
    indices: Option<&[u32]>,
    stride: usize,
) -> Tally {
    let mut t = Tally::default();
    let mut visit = |i: usize| {
        if !pv.sees(model, i, 0.2) {
            return;
        }
        t.visible += 1;
        let q = pv.world(&model.fine_pts[i]);
        match depth.lookup_at(&q) {
            None => t.unknown += 1,
            Some((obs, r, at)) => {
                let delta = obs - r;
                if delta.abs() < tol.inlier {
                    t.inliers += 1;
                    t.fit += f64::from(1.0 - (delta / tol.inlier).powi(2));
                    let p = &model.fine_pts[i];
                    t.support.add(p[0] as f64, p[1] as f64, p[2] as f64);
                } else if delta > tol.free_space {
                    if depth.surface_near(at, r - tol.inlier, r + tol.inlier)
                        || depth.flying(at, r, obs, tol.inlier)
                        || (!depth.returned(at)
                            && grazing(pv, &model.fine_nrm[i], &q, &depth.origin()))
                    {
                        t.edge += 1;
                    } else {
                        t.violations += 1;
                    }
                } else if delta < -tol.inlier {
                    t.occluded += 1;
                } else {
                    t.unknown += 1;
                    t.near += u32::from(delta > 0.0);
                }
            }
        }
    };
    match indices {
        Some(idx) => idx
            .iter()
            .step_by(stride.max(1))
            .for_each(|&i| visit(i as usize)),
        None => (0..model.fine_pts.len())
            .step_by(stride.max(1))
            .for_each(visit),
    }
    t
}

/// Past this incidence (70°) a depth sensor's return is unreliable:
/// structured light and time of flight drop most of it, and the surface
/// projects into less than a pixel of its own. Where such a point's own
/// map pixel holds no return, the range `lookup_at` borrows from a
/// neighbour is what lies beside or behind the dropped surface, no evidence
/// against the pose: at true poses on the generality bench nearly all the
/// free-space violations were such points (a bracket upright: 44 of 46).
/// A return of its own behind it still is (a part sunk into a nest). The
/// map is finer than the sensor (`DEPTH_PIXEL_PER_PITCH`), so on a surface
/// that did return about half the map pixels hold one: a grazing face over
/// bare table is still seen through at about half its points, one in a
/// dropout at none.
const GRAZING_COS: f32 = 0.34;

/// Whether the surface at model point `q` (world), with object-frame normal
/// `n`, is seen at grazing incidence from `origin`.
fn grazing(pv: &PoseView, n: &[f32; 3], q: &[f32; 3], origin: &[f32; 3]) -> bool {
    let v = Vector3::new(origin[0] - q[0], origin[1] - q[1], origin[2] - q[2]);
    let n = pv.rot * Vector3::from(*n);
    n.dot(&v) < GRAZING_COS * v.norm()
}

/// The plane of the face a flat support lies on, object frame: the inliers
/// whose normal is within `FACE_COS` of `normal` (the support's least-spread
/// axis, `Tally::plane`), their centroid and least-spread axis; `None` when
/// they are under `FACE_SHARE` of the support's `inliers` (a curved strip,
/// a pin's top matched onto a rail, is no face: its least-spread plane
/// stays). The walls seen at a face's edge (a flange's rim, a
/// bore's near side) are inliers too, within the inlier band of the surface
/// the face lies on: on one side of it they tilt the support's plane by a
/// few degrees, and 50 mm out a plane tilted 4° is 3.5 mm off the surface
/// it continues.
pub(crate) fn face_plane(
    model: &PreparedModel,
    pv: &PoseView,
    depth: &DepthMap,
    tol: &Tolerances,
    normal: [f64; 3],
    inliers: u32,
) -> Option<([f64; 3], [f64; 3])> {
    const FACE_COS: f64 = 0.9;
    const FACE_SHARE: f64 = 0.8;
    let n = Vector3::from(normal);
    let mut face = RawMoments::default();
    for i in 0..model.fine_pts.len() {
        let m = Vector3::from(model.fine_nrm[i]).cast::<f64>();
        if m.dot(&n).abs() < FACE_COS || !pv.sees(model, i, 0.2) {
            continue;
        }
        let q = pv.world(&model.fine_pts[i]);
        if let Some((obs, r, _)) = depth.lookup_at(&q)
            && (obs - r).abs() < tol.inlier
        {
            let p = &model.fine_pts[i];
            face.add(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        }
    }
    if face.count() < 3 || f64::from(face.count()) < FACE_SHARE * f64::from(inliers) {
        return None;
    }
    Some(face.plane())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sensor at the origin looking along +z, pixels `pitch` apart: a
    /// surface at 0.5 m left of column 20, one at 0.6 m right of the
    /// columns `middle`, and those at 0.55 m between them (one column: a
    /// flying pixel; more: a ledge).
    fn edge_map_with(pitch: f32, middle: std::ops::Range<usize>) -> DepthMap {
        let mut pts = Vec::new();
        for j in 0..40 {
            for i in 0..40 {
                let range = match i {
                    0..20 => 0.5,
                    i if middle.contains(&i) => 0.55,
                    _ => 0.6,
                };
                let d = Vector3::new((i as f32 - 20.0) * pitch, (j as f32 - 20.0) * pitch, 1.0)
                    .normalize();
                pts.push((d * range).into());
            }
        }
        DepthMap::build(
            &pts,
            Point3::origin(),
            0.7 * pitch,
            0.7 * pitch,
            1.5 * pitch,
        )
    }

    fn edge_map(pitch: f32) -> DepthMap {
        edge_map_with(pitch, 20..21)
    }

    /// Where a model point at `range` in the direction of pixel (i, 20) looks.
    fn at(map: &DepthMap, pitch: f32, i: f32, range: f32) -> (f32, f32, usize) {
        let d = Vector3::new((i - 20.0) * pitch, 0.0, 1.0).normalize() * range;
        map.lookup_at(&[d.x, d.y, d.z]).expect("inside the map")
    }

    /// The rim's own pixel, flown back towards the background, is no
    /// evidence against the rim; a pose overhanging the rim sees the
    /// background itself, with nothing behind it, and is.
    #[test]
    fn a_flying_pixel_is_told_from_a_pose_overhanging_a_rim() {
        let pitch = 0.002;
        let map = edge_map(pitch);
        let tol = 0.002;
        let (obs, r, px) = at(&map, pitch, 20.0, 0.5);
        assert!(
            (obs - 0.55).abs() < 1e-3 && (r - 0.5).abs() < 1e-3,
            "{obs} {r}"
        );
        assert!(map.flying(px, r, obs, tol));
        // One pixel past the rim: the rim is in reach, nothing behind 0.6 m.
        let (obs, r, px) = at(&map, pitch, 21.0, 0.5);
        assert!((obs - 0.6).abs() < 1e-3, "{obs}");
        assert!(!map.flying(px, r, obs, tol));
        // Deep in the background: no rim in reach.
        let (obs, r, px) = at(&map, pitch, 30.0, 0.5);
        assert!(!map.flying(px, r, obs - 0.05, tol));
        // A ledge two pixels wide at 0.55 m, the rim and the background both
        // in reach: a surface, which its own pixels continue.
        let ledge = edge_map_with(pitch, 20..22);
        let (obs, r, px) = at(&ledge, pitch, 20.0, 0.5);
        assert!((obs - 0.55).abs() < 1e-3, "{obs}");
        assert!(!ledge.flying(px, r, obs, tol));
    }
}
