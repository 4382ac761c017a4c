//! Where the search loses a known instance: for each true pose, whether its
//! points reached a blob, how near the nearest cluster came, what refining
//! that cluster gave, and whether the true pose itself verifies. For the
//! generality bench (`--diagnose`), not for the service.

use nalgebra::{Isometry3, Point3};

use super::cluster::Cluster;
use super::scene::NO_BLOB;
use super::verify::DepthMap;
use super::{
    LocateParams, MIN_RELATIVE_VOTES, PreparedModel, Prior, Refiner, build_scene, vote_and_cluster,
};

/// One true instance, traced through the stages.
#[derive(Clone, Debug, Default)]
pub struct TruthTrace {
    /// Scene voxels within the inlier distance of the posed model…
    pub on_part: usize,
    /// …and how many of them are in a blob (not a removed plane, not a
    /// dropped blob).
    pub in_blob: usize,
    /// Pose error ÷ D of the nearest cluster, before refinement.
    pub cluster_err: f64,
    /// That cluster's rank in its blob (0 = most votes), its votes ÷ the
    /// blob's best, and the clusters kept in that blob.
    pub cluster_rank: usize,
    pub cluster_share: f32,
    pub clusters_in_blob: usize,
    /// Refining that cluster: its error ÷ D, and "ok" or why it was
    /// rejected ("votes": it verifies but has too few votes to be tried).
    pub refined_err: f64,
    pub refined: &'static str,
    /// Refining from the true pose itself.
    pub truth_err: f64,
    pub truth: &'static str,
    /// The verification at the true pose itself, unrefined.
    pub truth_judged: Judged,
}

/// A pose's verification numbers: the tally (visible, inliers, violations,
/// occluded, unknown, edge, and near: the unknown points seen just behind
/// the model, which weigh into the violation ratio) and the outline sectors
/// (judged, flush).
#[derive(Clone, Copy, Debug, Default)]
pub struct Judged {
    pub tally: [u32; 7],
    pub outline: Option<(usize, usize)>,
    pub verdict: &'static str,
}

/// One detection `locate` returned, with its verification numbers.
#[derive(Clone, Copy, Debug)]
pub struct DetectionTrace {
    pub world_from_object: Isometry3<f64>,
    pub score: f64,
    pub judged: Judged,
}

/// Traces each of `truths` through `locate`'s stages on the same input.
/// `error(a, b)` is the pose error the caller scores with (ADD or ADD-S),
/// in metres.
#[doc(hidden)]
pub fn diagnose(
    model: &PreparedModel,
    points: &[[f32; 3]],
    sensor: Point3<f32>,
    prior: &Prior,
    params: &LocateParams,
    truths: &[Isometry3<f64>],
    error: &(dyn Fn(&Isometry3<f64>, &Isometry3<f64>) -> f64 + Sync),
) -> (Vec<TruthTrace>, Vec<DetectionTrace>) {
    let d = f64::from(model.diameter);
    let (scales, scene) = build_scene(model, points, sensor, prior, params);
    let clusters = vote_and_cluster(model, &scene, &scales, prior, params, &|| false)
        .map(|(c, _)| c)
        .unwrap_or_default();
    let depth = DepthMap::build(
        points,
        sensor,
        scales.depth_pixel,
        scales.edge_slack,
        scales.flying_reach,
    );
    let c_obj = Point3::from(model.centroid);
    let ctx = Refiner::new(model, &scene, &depth, sensor, prior, params, scales);
    let reason = |r: super::Reject| -> &'static str {
        match r {
            super::Reject::Icp => "icp",
            super::Reject::Quick => "quick",
            super::Reject::Seen => "seen",
            super::Reject::Verify => "verify",
            super::Reject::Distinctive => "distinctive",
            super::Reject::Flat => "flat",
        }
    };
    let judged = |pose: &Isometry3<f64>| {
        let c = pose.cast::<f32>() * Point3::from(model.centroid);
        let sc = ctx.scales.at_range(model, (c - sensor).norm());
        let j = ctx.judge(pose, &sc);
        let y = j.tally;
        Judged {
            tally: [
                y.visible,
                y.inliers,
                y.violations,
                y.occluded,
                y.unknown,
                y.edge,
                y.near,
            ],
            outline: j.outline,
            verdict: j.reject.map_or("ok", reason),
        }
    };
    let refine = |c: &Cluster| match ctx.refine_traced(c) {
        Ok(v) => (v.detection.world_from_object, "ok"),
        Err((r, pose)) => (pose, reason(r)),
    };
    let found = super::locate(model, points, sensor, prior, params);
    let detections = found
        .detections
        .iter()
        .map(|det| DetectionTrace {
            world_from_object: det.world_from_object,
            score: det.score,
            judged: judged(&det.world_from_object),
        })
        .collect();
    let truths = truths
        .iter()
        .map(|truth| {
            let mut t = TruthTrace {
                cluster_err: f64::INFINITY,
                refined_err: f64::INFINITY,
                refined: "none",
                ..TruthTrace::default()
            };
            let pose = truth.cast::<f32>();
            let reach2 = scales.inlier.max(scales.voxel).powi(2);
            let stride = (model.fine_pts.len() / 400).max(1);
            let mut seen = std::collections::HashSet::new();
            for p in model.fine_pts.iter().step_by(stride) {
                let q = pose * Point3::from(*p);
                if let Some((i, dist2)) = scene.nearest(&[q.x, q.y, q.z])
                    && dist2 < reach2
                    && seen.insert(i)
                {
                    t.on_part += 1;
                    t.in_blob += usize::from(scene.blob[i] != NO_BLOB);
                }
            }
            let mut best: Option<(&Cluster, usize, f32, usize)> = None;
            for blob in clusters.iter().flatten() {
                let top = blob.first().map_or(0.0, |c| c.votes);
                for (rank, c) in blob.iter().enumerate() {
                    let e = error(&c.pose, truth) / d;
                    if e < t.cluster_err {
                        t.cluster_err = e;
                        best = Some((c, rank, c.votes / top.max(1e-9), blob.len()));
                    }
                }
            }
            if let Some((c, rank, share, n)) = best {
                t.cluster_rank = rank;
                t.cluster_share = share;
                t.clusters_in_blob = n;
                let (p, r) = refine(c);
                t.refined_err = error(&p, truth) / d;
                t.refined = if share < MIN_RELATIVE_VOTES && r == "ok" {
                    "votes"
                } else {
                    r
                };
            }
            let own = Cluster {
                pose: *truth,
                votes: 0.0,
                centre: pose * c_obj,
                up: None,
            };
            let (p, r) = refine(&own);
            t.truth_err = error(&p, truth) / d;
            t.truth = r;
            t.truth_judged = judged(truth);
            t
        })
        .collect();
    (truths, detections)
}
