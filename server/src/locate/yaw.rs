//! Yaw search (docs/pose-estimation.md, step 4): with axis and centre known, sweep
//! the rotation about the symmetry axis and score each yaw by the visible
//! distinctive points: +1 supported, −1 in free space.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use super::PreparedModel;
use super::verify::{DepthMap, PoseView, Tolerances, tally};

/// The pose rotated by `angle` about the model's symmetry axis (object
/// frame): world_from_object · T(c) · R(a, angle) · T(−c).
pub(crate) fn about_axis(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    angle: f64,
) -> Isometry3<f64> {
    let Some(sym) = &model.symmetry else {
        return *pose;
    };
    let c = Vector3::from(sym.point).cast::<f64>();
    let a = Unit::new_normalize(Vector3::from(sym.axis).cast::<f64>());
    let r = UnitQuaternion::from_axis_angle(&a, angle);
    pose * (Translation3::from(c) * r * Translation3::from(-c))
}

/// Outcome of a sweep.
#[derive(Clone, Copy, Debug)]
pub(crate) struct YawResult {
    pub(crate) pose: Isometry3<f64>,
    /// Distinctive points the camera could see at the best yaw.
    pub(crate) seen: u32,
}

fn score(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    sensor: &Point3<f32>,
    depth: &DepthMap,
    tol: &Tolerances,
    stride: usize,
) -> (i32, u32, u32) {
    let pv = PoseView::new(model, pose, sensor);
    let t = tally(model, &pv, depth, tol, Some(&model.distinctive), stride);
    (t.inliers as i32 - t.violations as i32, t.seen(), t.inliers)
}

/// Coarse sweep in `coarse_deg` steps on every other distinctive point (the
/// boss spans several steps, so half its points place it), then `fine_deg`
/// steps around the best on all of them.
pub(crate) fn sweep(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    sensor: &Point3<f32>,
    depth: &DepthMap,
    tol: &Tolerances,
    coarse_deg: f64,
    fine_deg: f64,
) -> YawResult {
    let mut best = (i32::MIN, 0.0f64, 0u32, 0u32);
    let n = (360.0 / coarse_deg).round().max(1.0) as usize;
    for k in 0..n {
        let a = (k as f64 * coarse_deg).to_radians();
        let (s, seen, sup) = score(model, &about_axis(model, pose, a), sensor, depth, tol, 2);
        if s > best.0 {
            best = (s, a, seen, sup);
        }
    }
    let centre = best.1;
    best.0 = i32::MIN;
    // The truth is within half a coarse step of the best coarse yaw.
    let m = (0.5 * coarse_deg / fine_deg).ceil() as i32;
    for k in -m..=m {
        let a = centre + (k as f64 * fine_deg).to_radians();
        let (s, seen, sup) = score(model, &about_axis(model, pose, a), sensor, depth, tol, 1);
        if s > best.0 {
            best = (s, a, seen, sup);
        }
    }
    YawResult {
        pose: about_axis(model, pose, best.1),
        seen: best.2,
    }
}

/// The best yaw within ±`half_range_deg` of the current pose, in `step_deg`
/// steps (the current yaw wins ties).
pub(crate) fn refine_local(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    sensor: &Point3<f32>,
    depth: &DepthMap,
    tol: &Tolerances,
    half_range_deg: f64,
    step_deg: f64,
) -> Isometry3<f64> {
    let (mut best_score, ..) = score(model, pose, sensor, depth, tol, 1);
    let mut best = 0.0;
    let m = (half_range_deg / step_deg).round() as i32;
    for k in -m..=m {
        if k == 0 {
            continue;
        }
        let a = (k as f64 * step_deg).to_radians();
        let (s, ..) = score(model, &about_axis(model, pose, a), sensor, depth, tol, 1);
        if s > best_score {
            best_score = s;
            best = a;
        }
    }
    about_axis(model, pose, best)
}

/// The pose turned by `angle` about the world axis `up` through its
/// centroid.
fn about_world_axis(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    up: &Unit<Vector3<f64>>,
    angle: f64,
) -> Isometry3<f64> {
    let c = (pose * Point3::from(model.centroid).cast::<f64>()).coords;
    Translation3::from(c)
        * UnitQuaternion::from_axis_angle(up, angle)
        * Translation3::from(-c)
        * pose
}

/// The yaw and the in-plane position of a part resting on a support of
/// normal `up`, near the pose: scored on every visible model point (+1
/// supported, −1 seen through). ICP on a flat top leaves the yaw where the
/// vote put it, a bin or two off, and the position a pixel off where the
/// walls are lost at grazing incidence; the points over the support that a
/// wrong pose leaves in free space decide both. A yaw sweep of
/// ±`SETTLE_RANGE_DEG`, then a pattern search over (yaw, two translations
/// in the support plane) with halving steps from `SETTLE_FINE_DEG` and half
/// the inlier distance.
pub(crate) fn settle(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    up: &Unit<Vector3<f64>>,
    sensor: &Point3<f32>,
    depth: &DepthMap,
    tol: &Tolerances,
) -> Isometry3<f64> {
    let score = |p: &Isometry3<f64>, stride: usize| {
        let pv = PoseView::new(model, p, sensor);
        let t = tally(model, &pv, depth, tol, None, stride);
        t.inliers as i32 - t.violations as i32
    };
    let mut best = (score(pose, 2), 0.0f64);
    let coarse = (SETTLE_RANGE_DEG / SETTLE_COARSE_DEG).round() as i32;
    for k in -coarse..=coarse {
        if k == 0 {
            continue;
        }
        let a = (f64::from(k) * SETTLE_COARSE_DEG).to_radians();
        let s = score(&about_world_axis(model, pose, up, a), 2);
        if s > best.0 {
            best = (s, a);
        }
    }
    // Two directions in the support plane.
    let e1 = up
        .cross(&Vector3::x())
        .try_normalize(1e-6)
        .unwrap_or_else(|| up.cross(&Vector3::y()).normalize());
    let e2 = up.cross(&e1);
    let at = |x: &[f64; 3]| {
        Translation3::from(e1 * x[1] + e2 * x[2]) * about_world_axis(model, pose, up, x[0])
    };
    let mut x = [best.1, 0.0, 0.0];
    let mut current = score(&at(&x), 1);
    let mut steps = [
        SETTLE_FINE_DEG.to_radians(),
        0.5 * f64::from(tol.inlier),
        0.5 * f64::from(tol.inlier),
    ];
    for _ in 0..SETTLE_HALVINGS {
        // A few moves per step size: the pose is near, and on a wrong
        // hypothesis over clutter the score may climb a step at a time.
        for _ in 0..SETTLE_MOVES {
            let mut moved = false;
            for k in 0..3 {
                for sign in [1.0, -1.0] {
                    let mut y = x;
                    y[k] += sign * steps[k];
                    let s = score(&at(&y), 1);
                    if s > current {
                        (x, current, moved) = (y, s, true);
                        break;
                    }
                }
            }
            if !moved {
                break;
            }
        }
        steps = steps.map(|s| 0.5 * s);
    }
    at(&x)
}

/// The settling search: the vote's α bins are 12° wide, and a cluster
/// averages hypotheses up to 15° apart.
const SETTLE_RANGE_DEG: f64 = 15.0;
const SETTLE_COARSE_DEG: f64 = 3.0;
const SETTLE_FINE_DEG: f64 = 1.5;
const SETTLE_HALVINGS: usize = 3;
const SETTLE_MOVES: usize = 4;
