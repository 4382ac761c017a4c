//! Hypotheses from flat faces at any tilt (docs/pose-estimation.md, step 3).
//! [`super::top`] places the faces a part shows upward when it rests on the
//! support. A part leaning on another, jumbled in a bin or propped on
//! clutter shows its faces at any tilt, and the vote is as blind to them
//! there: a plate seen face-on is one plane, and coplanar pairs fix no
//! rotation. Each blob's flat patches are found by their normals, and each
//! is matched in its own plane, as a top is on the support, against every
//! flat face of the part turned to face the sensor.

use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

use super::PreparedModel;
use super::cluster::Cluster;
use super::scene::Scene;
use super::top::{
    FacesByCell, Frame, MIN_FACE_CELLS, MIN_SEED_VOXELS, Patch, Tops, UP_DEG, YAW_STEPS, cell_for,
    faces,
};
use crate::maths::{RawMoments, sorted_eigen};

/// A flat face of the part: its normals lie within this angle (degrees) of
/// their mean. A CAD face's normals agree exactly; a curved surface's band
/// within it is cut into slices by height and fails the face's size.
const MODEL_FACE_DEG: f64 = 10.0;
/// A scene patch's voxel normals lie within this angle (degrees) of its
/// direction: PCA normals of a few voxels are noisy by several degrees.
const PATCH_DEG: f64 = 15.0;
/// A face holds at least this share of the model's points (of the sample).
const MIN_FACE_POINTS: f64 = 0.03;
/// A face smaller than this share of the part's largest is a ledge or a
/// chamfer its outline cannot pin.
const MIN_FACE_SHARE: f64 = 0.15;
/// A face is placed when, seen from in front of it, it is at least this
/// share of the part's projected surface: where it is most of what is
/// seen, the vote has only coplanar pairs to go on (a plate face-on, a
/// wedge's base); a nut's side, with two more sides beside it at 60°, is
/// half, and the vote pins it.
const DOMINANT_SHARE: f64 = 0.6;
/// A placement covers at least this share of the larger of face and patch,
/// less its outline's ring on the patch. Higher than a top's: at a tilt
/// nothing but the part's own outline bounds the patch.
const MIN_MATCH: f64 = 0.7;
/// A patch at a tilt is at most this many times the face's area: one
/// part, its area overcounted where its edge voxels straddle the band.
/// Coplanar neighbours are a row on the support, the tops' case; a larger
/// tilted plane is clutter's.
const MAX_SHARE: f64 = 1.5;
/// Normals sampled per model and per blob to find the directions.
const MODEL_SAMPLE: usize = 512;
const BLOB_SAMPLE: usize = 256;
/// Directions read per blob, most voxels first.
const MAX_BLOB_DIRECTIONS: usize = 8;
/// A patch's plane takes in the voxels within the inlier band of it whose
/// normals are within this angle (degrees): at a face's edge the normals
/// bend toward the side faces.
const EDGE_DEG: f64 = 25.0;

/// The outward normals of the part's flat faces (object frame).
pub(crate) fn face_axes(model: &PreparedModel) -> Vec<Unit<Vector3<f32>>> {
    let stride = model.fine_nrm.len().div_ceil(MODEL_SAMPLE).max(1);
    let normals: Vec<Vector3<f64>> = model
        .fine_nrm
        .iter()
        .step_by(stride)
        .map(|n| Vector3::from(*n).cast::<f64>())
        .collect();
    let min = ((normals.len() as f64 * MIN_FACE_POINTS).ceil() as usize).max(3);
    let face_cos = MODEL_FACE_DEG.to_radians().cos();
    directions(&normals, face_cos, min, usize::MAX)
        .into_iter()
        .filter(|m| {
            // Seen from in front of the face, the share of the part's
            // projected surface that is the face: where it is most of it,
            // the vote has only coplanar pairs to go on.
            let (mut face, mut all) = (0.0, 0.0);
            for n in &normals {
                let c = n.dot(m);
                if c > 0.0 {
                    all += c;
                    if c > face_cos {
                        face += c;
                    }
                }
            }
            face >= DOMINANT_SHARE * all
        })
        .map(|d| Unit::new_normalize(d.cast::<f32>()))
        .collect()
}

/// Peaks of a set of unit vectors, greedy: the vector with the most others
/// within `cos` of it, their mean, then the same on what is left, while a
/// peak holds at least `min` of them; at most `max`.
fn directions(normals: &[Vector3<f64>], cos: f64, min: usize, max: usize) -> Vec<Vector3<f64>> {
    let n = normals.len();
    let near = |i: usize, j: usize| normals[i].dot(&normals[j]) > cos;
    let mut count: Vec<usize> = (0..n)
        .map(|i| (0..n).filter(|&j| near(i, j)).count())
        .collect();
    let mut left = vec![true; n];
    let mut out = Vec::new();
    while out.len() < max {
        let Some(best) = (0..n).filter(|&i| left[i]).max_by_key(|&i| count[i]) else {
            break;
        };
        if count[best] < min {
            break;
        }
        let sum: Vector3<f64> = (0..n)
            .filter(|&j| left[j] && near(best, j))
            .map(|j| normals[j])
            .sum();
        let Some(mean) = sum.try_normalize(1e-9) else {
            break;
        };
        // What lies about the mean is this peak's: it is taken out, and the
        // counts of what is left lose it.
        for j in 0..n {
            if left[j] && normals[j].dot(&mean) > cos {
                left[j] = false;
                for i in 0..n {
                    if left[i] && near(i, j) {
                        count[i] -= 1;
                    }
                }
            }
        }
        left[best] = false;
        out.push(mean);
    }
    out
}

/// Clusters from every blob's flat patches matched against the part's flat
/// faces (`axes`, from [`face_axes`]), per blob, best match first. Patches
/// facing within [`UP_DEG`] of `skip_up` (the support normal, when the
/// resting tops were placed there) are left to [`super::top`]. `voxel` is
/// the scene's voxel; a face is `band` thick (the inlier distance).
pub(crate) fn face_clusters(
    model: &PreparedModel,
    scene: &Scene,
    axes: &[Unit<Vector3<f32>>],
    skip_up: Option<Unit<Vector3<f64>>>,
    pixel_angle: f32,
    voxel: f32,
    band: f32,
) -> Vec<Vec<(f64, Cluster)>> {
    let mut out: Vec<Vec<(f64, Cluster)>> = vec![Vec::new(); scene.blobs.len()];
    if axes.is_empty() {
        return out;
    }
    let canonical = Frame::new(Vector3::z_axis());
    let up_cos = f64::from(UP_DEG.to_radians().cos());
    let mut by_cell = FacesByCell::new();
    let sensor = scene.sensor.coords.cast::<f64>();
    let c_obj = Vector3::from(model.centroid).cast::<f64>();
    for patch in patches(scene, f64::from(band)) {
        if skip_up.is_some_and(|u| patch.n.dot(&u) > up_cos) {
            continue;
        }
        let frame = Frame::new(patch.n);
        let spacing = (patch.inner.centroid(&frame) - sensor).norm() * f64::from(pixel_angle);
        let (step, cell) = cell_for(spacing, voxel);
        let (faces, radius) = by_cell.get(step, || {
            let mut all = faces(model, axes.iter().copied(), &canonical, cell);
            // `faces` keeps each axis's own faces against its largest; a
            // face is kept here against the part's largest.
            let top = all.iter().map(|f| f.area).max().unwrap_or(0);
            all.retain(|f| f.area as f64 >= MIN_FACE_SHARE * top as f64);
            all
        });
        if faces.is_empty() {
            continue;
        }
        let basis = Matrix3::from_columns(&[frame.e1, frame.e2, frame.n]);
        let tops = Tops {
            n: patch.n,
            c_obj,
            yaws: YAW_STEPS,
            to_frame: UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
                basis,
            )),
            up: None,
            max_share: MAX_SHARE,
            min_match: MIN_MATCH,
            frame,
        };
        tops.place_on(
            &patch.inner,
            faces,
            *radius,
            cell,
            &mut out[patch.inner.blob as usize],
        );
    }
    for list in &mut out {
        list.sort_by(|a, b| b.0.total_cmp(&a.0));
    }
    out
}

/// A flat patch of a blob at any tilt: its normal toward the sensor, and
/// its voxels in its own plane's coordinates.
struct TiltedPatch {
    n: Unit<Vector3<f64>>,
    inner: Patch,
}

/// Each blob's flat patches: the directions its voxel normals gather
/// about, the connected voxels facing each, their plane refitted, and then
/// every voxel of the blob near that patch within `band` of its plane.
fn patches(scene: &Scene, band: f64) -> Vec<TiltedPatch> {
    let patch_cos = PATCH_DEG.to_radians().cos();
    let up_cos = f64::from(UP_DEG.to_radians().cos());
    let edge_cos = EDGE_DEG.to_radians().cos();
    let nrm = |v: usize| Vector3::from(scene.nrm[v]).cast::<f64>();
    // Each voxel's direction slot (the k-th of its blob's), so that one
    // component pass per slot finds every blob's patches facing that way.
    let mut slot = vec![u8::MAX; scene.pts.len()];
    let mut dirs: Vec<Vec<Vector3<f64>>> = Vec::with_capacity(scene.blobs.len());
    for blob in &scene.blobs {
        let known: Vec<u32> = blob
            .iter()
            .copied()
            .filter(|&v| nrm(v as usize).norm_squared() > 0.5)
            .collect();
        let stride = known.len().div_ceil(BLOB_SAMPLE).max(1);
        let sample: Vec<Vector3<f64>> = known
            .iter()
            .step_by(stride)
            .map(|&v| nrm(v as usize))
            .collect();
        let min = MIN_FACE_CELLS.div_ceil(stride).max(MIN_SEED_VOXELS);
        let found = directions(&sample, patch_cos, min, MAX_BLOB_DIRECTIONS);
        for &v in &known {
            let n = nrm(v as usize);
            let best = found
                .iter()
                .enumerate()
                .map(|(k, d)| (k, n.dot(d)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((k, c)) = best
                && c > up_cos
            {
                slot[v as usize] = k as u8;
            }
        }
        dirs.push(found);
    }
    let mut out: Vec<TiltedPatch> = Vec::new();
    for k in 0..MAX_BLOB_DIRECTIONS as u8 {
        let mask: Vec<bool> = slot.iter().map(|&s| s == k).collect();
        if !mask.iter().any(|&m| m) {
            continue;
        }
        let members = scene.component_members(&mask);
        for m in members.iter().filter(|m| m.len() >= MIN_SEED_VOXELS) {
            let blob = scene.blob[m[0] as usize];
            let dir = dirs[blob as usize][k as usize];
            if let Some(p) = patch(scene, blob, m, dir, band, edge_cos) {
                out.push(p);
            }
        }
    }
    // Largest first, so that a plane seen twice keeps its larger patch.
    out.sort_by_key(|p| std::cmp::Reverse(p.inner.plane.len()));
    let mut kept: Vec<TiltedPatch> = Vec::new();
    for p in out {
        if !kept.iter().any(|o| {
            o.inner.blob == p.inner.blob
                && o.n.dot(&p.n) > patch_cos
                && (o.level() - p.level_along(&o.n)).abs() < band
        }) {
            kept.push(p);
        }
    }
    kept
}

impl TiltedPatch {
    /// Its plane's offset along its normal (m).
    fn level(&self) -> f64 {
        self.level_along(&self.n)
    }

    /// Its mean height along `n` (m).
    fn level_along(&self, n: &Unit<Vector3<f64>>) -> f64 {
        let frame = Frame::new(self.n);
        self.inner.centroid(&frame).dot(n)
    }
}

/// The patch of `blob` seeded by the connected voxels `seed` facing about
/// `dir`: their plane (least spread, toward the sensor), and the blob's
/// voxels within `band` of it, near the seed, facing within the edge angle.
fn patch(
    scene: &Scene,
    blob: u32,
    seed: &[u32],
    dir: Vector3<f64>,
    band: f64,
    edge_cos: f64,
) -> Option<TiltedPatch> {
    let pos = |v: u32| Vector3::from(scene.pts[v as usize]).cast::<f64>();
    let origin = pos(seed[0]);
    let mut moments = RawMoments::default();
    let mut reach2: f64 = 0.0;
    for &v in seed {
        let q = pos(v) - origin;
        moments.add(q.x, q.y, q.z);
    }
    let mean = Vector3::from(moments.mean()) + origin;
    for &v in seed {
        reach2 = reach2.max((pos(v) - mean).norm_squared());
    }
    // Too few voxels, or a line of them, fix no plane: the direction does.
    let (vals, vecs) = sorted_eigen(&moments.covariance());
    let fitted = Vector3::new(vecs[(0, 0)], vecs[(1, 0)], vecs[(2, 0)]);
    let planar = vals[1] > 4.0 * vals[0].max(0.0);
    let mut n = if planar && fitted.dot(&dir).abs() > PATCH_DEG.to_radians().cos() {
        fitted
    } else {
        dir
    };
    if n.dot(&(scene.sensor.coords.cast::<f64>() - mean)) < 0.0 {
        n = -n;
    }
    let n = Unit::new_normalize(n);
    let frame = Frame::new(n);
    let level = mean.dot(&n);
    let reach = reach2.sqrt() + 2.0 / f64::from(scene.inv_step);
    let (mut plane, mut heights) = (Vec::new(), Vec::new());
    for &v in &scene.blobs[blob as usize] {
        let q = pos(v);
        let h = q.dot(&n);
        let normal = Vector3::from(scene.nrm[v as usize]).cast::<f64>();
        if (h - level).abs() < band
            && normal.dot(&n) > edge_cos
            && (q - mean).norm_squared() < reach * reach
        {
            plane.push(frame.plane(&q));
            heights.push(h);
        }
    }
    (plane.len() >= MIN_FACE_CELLS).then_some(TiltedPatch {
        n,
        inner: Patch {
            blob,
            plane,
            heights,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directions_are_the_peaks_of_the_normals() {
        // Two faces of 40 and 20 normals, 3° of scatter, and 10 strays.
        let mut normals = Vec::new();
        for i in 0..40 {
            let a = (i as f64 * 0.37).sin() * 3f64.to_radians();
            normals.push(Vector3::new(a.sin(), 0.0, a.cos()));
        }
        for i in 0..20 {
            let a = (i as f64 * 0.71).sin() * 3f64.to_radians();
            normals.push(Vector3::new(a.cos(), a.sin(), 0.0));
        }
        for i in 0..10 {
            let t = i as f64 * 0.6;
            normals.push(Vector3::new(t.cos(), t.sin(), 1.0).normalize() * -1.0);
        }
        let found = directions(&normals, 10f64.to_radians().cos(), 5, 8);
        assert_eq!(found.len(), 2, "{found:?}");
        assert!(found[0].dot(&Vector3::z()) > 0.999, "{:?}", found[0]);
        assert!(found[1].dot(&Vector3::x()) > 0.999, "{:?}", found[1]);
    }
}
