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
    let icp = Icp {
        model,
        grid,
        stride,
        cos_normal,
        sym_axis: model
            .symmetry
            .as_ref()
            .map(|s| Vector3::from(s.axis).cast::<f64>().normalize()),
    };
    let mut stats = 0;
    for &reject in stages {
        let gate = Gate::new(reject);
        for _ in 0..iters {
            let pv = PoseView::new(model, pose, sensor);
            let centre = pv.world(&model.centroid);
            let c = Vector3::new(centre[0] as f64, centre[1] as f64, centre[2] as f64);
            let equations = icp.normal_equations(&pv, &c, &gate);
            stats = equations.pairs;
            if equations.pairs < 12 {
                return stats;
            }
            let held_axis = icp.sym_axis.as_ref().map(|a| pose.rotation * a);
            let Some((omega, t)) = equations.solve(held_axis) else {
                return stats;
            };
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

/// What every iteration of one [`refine`] reads: the model, the scene's
/// grid, which points take part, and the symmetry axis whose rotation ICP
/// holds (object frame).
struct Icp<'a> {
    model: &'a PreparedModel,
    grid: &'a LocalGrid<'a>,
    stride: usize,
    cos_normal: f32,
    sym_axis: Option<Vector3<f64>>,
}

/// One stage's rejection distance (m), its square, and the Huber threshold
/// (a third of it).
struct Gate {
    reject: f32,
    reject2: f32,
    huber: f64,
}

impl Gate {
    fn new(reject: f32) -> Self {
        Self {
            reject,
            reject2: reject * reject,
            huber: (reject / 3.0) as f64,
        }
    }

    /// The Huber weight of residual `r` (m).
    fn weight(&self, r: f64) -> f64 {
        if r.abs() <= self.huber {
            1.0
        } else {
            self.huber / r.abs()
        }
    }
}

impl Icp<'_> {
    /// The point-to-plane normal equations of the pose `pv` about its
    /// centre `c` (world, m): each visible fine point paired with its
    /// nearest scene voxel within the gate whose normal agrees.
    fn normal_equations(&self, pv: &PoseView, c: &Vector3<f64>, gate: &Gate) -> NormalEquations {
        let (model, grid) = (self.model, self.grid);
        let mut equations = NormalEquations::default();
        for k in (0..model.fine_pts.len()).step_by(self.stride) {
            if !pv.sees(model, k, 0.1) {
                continue;
            }
            let q = pv.world(&model.fine_pts[k]);
            let Some((j, d2)) = grid.nearest_within(&q, gate.reject) else {
                continue;
            };
            if d2 > gate.reject2 {
                continue;
            }
            let sn = &grid.scene.nrm[j];
            let mn = pv.rot * Vector3::from(model.fine_nrm[k]);
            let mn = [mn.x, mn.y, mn.z];
            if dot(sn, &mn) < self.cos_normal {
                continue;
            }
            let sp = &grid.scene.pts[j];
            let n = Vector3::new(sn[0] as f64, sn[1] as f64, sn[2] as f64);
            let qv = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            let r = (qv - Vector3::new(sp[0] as f64, sp[1] as f64, sp[2] as f64)).dot(&n);
            let a = (qv - c).cross(&n);
            equations.add([a.x, a.y, a.z, n.x, n.y, n.z], gate.weight(r), r);
        }
        equations
    }
}

/// JᵀWJ and JᵀWr of the small-angle update x = (ω, t), accumulated pair by
/// pair. JᵀWJ is symmetric, so only its upper triangle is kept, row-major:
/// 21 of its 36 entries.
#[derive(Default)]
struct NormalEquations {
    h: [f64; 21],
    g: [f64; 6],
    pairs: usize,
}

impl NormalEquations {
    /// Adds one pair: Jacobian row `jrow`, weight `w`, residual `r`.
    fn add(&mut self, jrow: [f64; 6], w: f64, r: f64) {
        let mut e = 0;
        for (row, &jr) in jrow.iter().enumerate() {
            let wj = w * jr;
            self.g[row] += wj * r;
            for &jc in &jrow[row..] {
                self.h[e] += wj * jc;
                e += 1;
            }
        }
        self.pairs += 1;
    }

    /// The damped update (ω, t) (rad, m), with the rotation about
    /// `held_axis` (world) penalised by [`YAW_LOCK`]; `None` if the system
    /// is not positive definite.
    fn solve(&self, held_axis: Option<Vector3<f64>>) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let mut h = Matrix6::<f64>::zeros();
        let mut e = 0;
        for row in 0..6 {
            for col in row..6 {
                h[(row, col)] = self.h[e];
                h[(col, row)] = self.h[e];
                e += 1;
            }
        }
        let g = Vector6::from(self.g);
        let scale = h.trace() / 6.0;
        let mut hd = h + Matrix6::identity() * (1e-6 * scale + 1e-12);
        if let Some(a) = held_axis {
            let lock = a * a.transpose() * (YAW_LOCK * scale);
            let mut block = hd.fixed_view_mut::<3, 3>(0, 0);
            block += lock;
        }
        let x = hd.cholesky()?.solve(&(-g));
        Some((
            Vector3::new(x[0], x[1], x[2]),
            Vector3::new(x[3], x[4], x[5]),
        ))
    }
}
