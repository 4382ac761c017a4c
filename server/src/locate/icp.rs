//! Point-to-plane ICP (docs/pose-estimation.md, step 4): visible fine model
//! points against scene voxel means and normals, Huber weights, a damped
//! small-angle 6×6 solve about the model's centre.
//!
//! For a (nearly) rotationally symmetric model only the symmetry-breaking
//! points constrain the rotation about the axis, weakly: the free solve
//! keeps turning the yaw by up to ~0.5° per iteration and seldom meets the
//! convergence test. The yaw belongs to the yaw search, which also scores
//! those points against free space, so ICP holds it (a stiff penalty on
//! rotation about the axis) and the remaining 5 degrees of freedom converge
//! in 2–3 iterations per stage.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

use super::PreparedModel;
use super::scene::LocalGrid;
use super::verify::PoseView;
use crate::maths::dot;

/// Penalty on rotation about the symmetry axis, relative to the mean
/// diagonal of the normal equations.
const YAW_LOCK: f64 = 1e3;

/// An update below both (radians, metres) ends the stage: 1e-3 rad moves a
/// point 50 mm from the centre by 0.05 mm, far below the 1 mm noise.
const CONVERGED_ROTATION: f64 = 1e-3;
const CONVERGED_TRANSLATION: f64 = 1e-4;

/// Refines `pose` (world_from_object) in stages of decreasing rejection
/// distance (metres); each stage runs `iters` iterations. Points are the
/// visible fine points, every `stride`-th. Returns the pairs of the last
/// iteration.
#[allow(clippy::too_many_arguments)]
pub(crate) fn refine(
    model: &PreparedModel,
    grid: &LocalGrid<'_>,
    sensor: &Point3<f32>,
    pose: &mut Isometry3<f64>,
    stages: &[f32],
    iters: usize,
    stride: usize,
    cos_normal: f32,
) -> usize {
    let mut stats = 0;
    let n_pts = model.fine_pts.len();
    let sym_axis = model
        .symmetry
        .as_ref()
        .map(|s| Vector3::from(s.axis).cast::<f64>().normalize());
    for &reject in stages {
        let reject2 = reject * reject;
        let huber = (reject / 3.0) as f64;
        for _ in 0..iters {
            let pv = PoseView::new(model, pose, sensor);
            let centre = pv.world(&model.centroid);
            let c = Vector3::new(centre[0] as f64, centre[1] as f64, centre[2] as f64);
            // The normal equations' upper triangle, row-major: JᵀWJ is
            // symmetric, so 21 of its 36 entries are accumulated.
            let mut h = [0.0f64; 21];
            let mut g = [0.0f64; 6];
            let mut pairs = 0usize;
            let mut i = 0;
            while i < n_pts {
                let k = i;
                i += stride;
                if !pv.sees(model, k, 0.1) {
                    continue;
                }
                let q = pv.world(&model.fine_pts[k]);
                let Some((j, d2)) = grid.nearest_within(&q, reject) else {
                    continue;
                };
                if d2 > reject2 {
                    continue;
                }
                let sn = &grid.scene.nrm[j];
                let mn = pv.rot * Vector3::from(model.fine_nrm[k]);
                let mn = [mn.x, mn.y, mn.z];
                if dot(sn, &mn) < cos_normal {
                    continue;
                }
                let sp = &grid.scene.pts[j];
                let n = Vector3::new(sn[0] as f64, sn[1] as f64, sn[2] as f64);
                let qv = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                let r = (qv - Vector3::new(sp[0] as f64, sp[1] as f64, sp[2] as f64)).dot(&n);
                let w = if r.abs() <= huber {
                    1.0
                } else {
                    huber / r.abs()
                };
                let a = (qv - c).cross(&n);
                let jrow = [a.x, a.y, a.z, n.x, n.y, n.z];
                let mut e = 0;
                for (row, &jr) in jrow.iter().enumerate() {
                    let wj = w * jr;
                    g[row] += wj * r;
                    for &jc in &jrow[row..] {
                        h[e] += wj * jc;
                        e += 1;
                    }
                }
                pairs += 1;
            }
            stats = pairs;
            if pairs < 12 {
                return stats;
            }
            let h = {
                let mut full = Matrix6::<f64>::zeros();
                let mut e = 0;
                for row in 0..6 {
                    for col in row..6 {
                        full[(row, col)] = h[e];
                        full[(col, row)] = h[e];
                        e += 1;
                    }
                }
                full
            };
            let g = Vector6::from(g);
            let scale = h.trace() / 6.0;
            let mut hd = h + Matrix6::identity() * (1e-6 * scale + 1e-12);
            if let Some(a) = &sym_axis {
                let a = pose.rotation * a;
                let lock = a * a.transpose() * (YAW_LOCK * scale);
                let mut block = hd.fixed_view_mut::<3, 3>(0, 0);
                block += lock;
            }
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
            if omega.norm() < CONVERGED_ROTATION && t.norm() < CONVERGED_TRANSLATION {
                break;
            }
        }
    }
    stats
}
