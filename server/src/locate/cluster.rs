//! Symmetry-aware pose clustering (docs/pose-estimation.md, step 3): hypotheses
//! agree when their transformed model centroids are within a distance and
//! their symmetry axes (or, for an asymmetric model, their rotations) within
//! an angle; yaw about the axis is ignored. Greedy by votes.

use nalgebra::{Isometry3, Point3, Translation3, Unit, Vector3};

use super::PreparedModel;

/// One voting peak turned into a pose.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hypothesis {
    pub(crate) pose: Isometry3<f32>,
    pub(crate) votes: f32,
}

/// A cluster of agreeing hypotheses.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Cluster {
    pub(crate) pose: Isometry3<f64>,
    pub(crate) votes: f32,
    pub(crate) centre: Point3<f32>,
    /// The support normal (world) of a resting axis's cluster: the part
    /// rests on it, so its yaw about it is searched before the fine ICP.
    pub(crate) up: Option<Unit<Vector3<f64>>>,
}

struct Acc {
    pose: Isometry3<f32>,
    centre: Point3<f32>,
    axis: Vector3<f32>,
    sum_centre: Vector3<f64>,
    weight: f64,
    votes: f32,
}

/// Clusters one blob's hypotheses (sorted here by votes) and returns the
/// best `keep` clusters by summed votes.
pub(crate) fn cluster(
    model: &PreparedModel,
    hyps: &mut [Hypothesis],
    centre_tol: f32,
    angle_tol: f32,
    keep: usize,
) -> Vec<Cluster> {
    hyps.sort_unstable_by(|a, b| b.votes.total_cmp(&a.votes));
    let c_obj = Point3::from(model.centroid);
    let axis_obj = model.symmetry.as_ref().map(|s| Vector3::from(s.axis));
    let cos_tol = angle_tol.cos();
    let tol2 = centre_tol * centre_tol;
    let mut acc: Vec<Acc> = Vec::new();
    for h in hyps.iter() {
        let centre = h.pose * c_obj;
        let axis = axis_obj
            .map(|a| h.pose.rotation * a)
            .unwrap_or_else(Vector3::zeros);
        let found = acc.iter_mut().find(|c| {
            if (c.centre - centre).norm_squared() > tol2 {
                return false;
            }
            match axis_obj {
                Some(_) => c.axis.dot(&axis) > cos_tol,
                None => c.pose.rotation.angle_to(&h.pose.rotation) < angle_tol,
            }
        });
        match found {
            Some(c) => {
                c.sum_centre += centre.coords.cast::<f64>() * h.votes as f64;
                c.weight += h.votes as f64;
                c.votes += h.votes;
            }
            None => acc.push(Acc {
                pose: h.pose,
                centre,
                axis,
                sum_centre: centre.coords.cast::<f64>() * h.votes as f64,
                weight: h.votes as f64,
                votes: h.votes,
            }),
        }
    }
    acc.sort_unstable_by(|a, b| b.votes.total_cmp(&a.votes));
    acc.truncate(keep);
    acc.into_iter()
        .map(|c| {
            // Move the best member so its centroid sits at the weighted mean.
            let mean = (c.sum_centre / c.weight.max(1e-12)).cast::<f32>();
            let shift = mean - c.centre.coords;
            let pose = Translation3::from(shift) * c.pose;
            Cluster {
                pose: pose.cast::<f64>(),
                votes: c.votes,
                centre: Point3::from(mean),
                up: None,
            }
        })
        .collect()
}

/// Whether two clusters are the same pose as [`cluster`] groups them:
/// centroids within `centre_tol`, axes (or rotations) within `angle_tol`.
pub(crate) fn agree(
    model: &PreparedModel,
    a: &Cluster,
    b: &Cluster,
    centre_tol: f32,
    angle_tol: f32,
) -> bool {
    if (a.centre - b.centre).norm() > centre_tol {
        return false;
    }
    match &model.symmetry {
        Some(s) => {
            let axis = Vector3::from(s.axis).cast::<f64>();
            (a.pose.rotation * axis).dot(&(b.pose.rotation * axis)) > f64::from(angle_tol).cos()
        }
        None => a.pose.rotation.angle_to(&b.pose.rotation) < f64::from(angle_tol),
    }
}
