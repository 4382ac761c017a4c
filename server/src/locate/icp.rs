//! Point-to-plane ICP (POSE_ESTIMATION.md stages 4–5): visible fine model
//! points against scene voxel means and normals, Huber weights, a damped
//! small-angle 6×6 solve about the model's centre.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

use super::PreparedModel;
use super::scene::Scene;
use super::util::dot;
use super::verify::PoseView;

/// Refines `pose` (world_from_object) in stages of decreasing rejection
/// distance (metres); each stage runs `iters` iterations. Points are the
/// visible fine points, every `stride`-th. Returns the pairs of the last
/// iteration.
#[allow(clippy::too_many_arguments)]
pub(crate) fn refine(
    model: &PreparedModel,
    scene: &Scene,
    sensor: &Point3<f32>,
    pose: &mut Isometry3<f64>,
    stages: &[f32],
    iters: usize,
    stride: usize,
    cos_normal: f32,
) -> usize {
    let mut stats = 0;
    let n_pts = model.fine_pts.len();
    for &reject in stages {
        let reject2 = reject * reject;
        let huber = (reject / 3.0) as f64;
        for _ in 0..iters {
            let pv = PoseView::new(model, pose, sensor);
            let centre = pv.world(&model.centroid);
            let c = Vector3::new(centre[0] as f64, centre[1] as f64, centre[2] as f64);
            let mut h = Matrix6::<f64>::zeros();
            let mut g = Vector6::<f64>::zeros();
            let mut pairs = 0usize;
            let mut i = 0;
            while i < n_pts {
                let k = i;
                i += stride;
                if !pv.sees(model, k, 0.1) {
                    continue;
                }
                let q = pv.world(&model.fine_pts[k]);
                let Some((j, d2)) = scene.nearest(&q, false) else {
                    continue;
                };
                if d2 > reject2 {
                    continue;
                }
                let sn = &scene.nrm[j];
                let mn = pv.rot * Vector3::from(model.fine_nrm[k]);
                let mn = [mn.x, mn.y, mn.z];
                if dot(sn, &mn) < cos_normal {
                    continue;
                }
                let sp = &scene.pts[j];
                let n = Vector3::new(sn[0] as f64, sn[1] as f64, sn[2] as f64);
                let qv = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                let r = (qv - Vector3::new(sp[0] as f64, sp[1] as f64, sp[2] as f64)).dot(&n);
                let w = if r.abs() <= huber {
                    1.0
                } else {
                    huber / r.abs()
                };
                let a = (qv - c).cross(&n);
                let jrow = Vector6::new(a.x, a.y, a.z, n.x, n.y, n.z);
                h += jrow * jrow.transpose() * w;
                g += jrow * (w * r);
                pairs += 1;
            }
            stats = pairs;
            if pairs < 12 {
                return stats;
            }
            let damping = 1e-6 * (h.trace() / 6.0) + 1e-12;
            let hd = h + Matrix6::identity() * damping;
            let Some(chol) = hd.cholesky() else {
                return stats;
            };
            let x = chol.solve(&(-g));
            let omega = Vector3::new(x[0], x[1], x[2]);
            let t = Vector3::new(x[3], x[4], x[5]);
            let dr = UnitQuaternion::from_scaled_axis(omega);
            // q' = R(ω)(q − c) + c + t
            let delta = Translation3::from(c + t) * dr * Translation3::from(-c);
            *pose = delta * *pose;
            if omega.norm() < 1e-5 && t.norm() < 1e-5 {
                break;
            }
        }
    }
    stats
}
