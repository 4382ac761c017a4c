//! Where the search loses a known instance: for each true pose, whether its
//! points reached a blob, how near the nearest cluster came, what refining
//! that cluster gave, and whether the true pose itself verifies. For the
//! generality bench (`--diagnose`), not for the service.

use nalgebra::{Isometry3, Point3};

use super::cluster::Cluster;
use super::scene::{NO_BLOB, Scene};
use super::verify::DepthMap;
use super::{
    BlobClusters, LocateParams, MIN_RELATIVE_VOTES, PreparedModel, Prior, Refiner, Reject,
    build_scene, vote_and_cluster,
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
    pub face: Option<super::FaceEvidence>,
    pub verdict: &'static str,
}

/// One detection `locate` returned, with its verification numbers.
#[derive(Clone, Copy, Debug)]
pub struct DetectionTrace {
    pub world_from_object: Isometry3<f64>,
    pub score: f64,
    pub judged: Judged,
}

/// The pose error a [`diagnose`] caller scores with (ADD or ADD-S), in
/// metres.
type PoseError<'a> = &'a (dyn Fn(&Isometry3<f64>, &Isometry3<f64>) -> f64 + Sync);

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
    error: PoseError<'_>,
) -> (Vec<TruthTrace>, Vec<DetectionTrace>) {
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
    let tracer = Tracer {
        model,
        scene: &scene,
        clusters,
        sensor,
        error,
        ctx: Refiner::new(model, &scene, &depth, sensor, prior, params, scales),
    };
    let found = super::locate(model, points, sensor, prior, params);
    let detections = found
        .detections
        .iter()
        .map(|det| DetectionTrace {
            world_from_object: det.world_from_object,
            score: det.score,
            judged: tracer.judged(&det.world_from_object),
        })
        .collect();
    let truths = truths.iter().map(|truth| tracer.trace(truth)).collect();
    (truths, detections)
}

/// The name a trace gives a rejection.
fn reason(r: Reject) -> &'static str {
    match r {
        Reject::Icp => "icp",
        Reject::Quick => "quick",
        Reject::Seen => "seen",
        Reject::Verify => "verify",
        Reject::Distinctive => "distinctive",
        Reject::Flat => "flat",
    }
}

/// One [`diagnose`] call's search, stage by stage: the scene, the clusters
/// the vote kept, and the refiner and verifier `locate` uses.
struct Tracer<'a> {
    model: &'a PreparedModel,
    scene: &'a Scene,
    clusters: Vec<BlobClusters>,
    sensor: Point3<f32>,
    error: PoseError<'a>,
    ctx: Refiner<'a>,
}

/// The cluster nearest a true pose: its error ÷ D, its rank in its blob,
/// its votes ÷ the blob's best, and the clusters kept in that blob.
struct Nearest<'c> {
    cluster: &'c Cluster,
    err: f64,
    rank: usize,
    share: f32,
    in_blob: usize,
}

impl Tracer<'_> {
    /// The verification numbers of `pose` (world_from_object), unrefined.
    fn judged(&self, pose: &Isometry3<f64>) -> Judged {
        let model = self.model;
        let c = pose.cast::<f32>() * Point3::from(model.centroid);
        let sc = self.ctx.scales.at_range(model, (c - self.sensor).norm());
        let j = self.ctx.judge(pose, &sc);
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
            face: j.face,
            verdict: j.reject.map_or("ok", reason),
        }
    }

    /// Refines `c` as `locate` does: the pose it ends at, and "ok" or why
    /// it was rejected.
    fn refine(&self, c: &Cluster) -> (Isometry3<f64>, &'static str) {
        match self.ctx.refine_traced(c) {
            Ok(v) => (v.detection.world_from_object, "ok"),
            Err((r, pose)) => (pose, reason(r)),
        }
    }

    /// `truth` through the stages: its points in the scene, the nearest
    /// cluster and what refining it gives, and what refining and verifying
    /// the true pose itself gives.
    fn trace(&self, truth: &Isometry3<f64>) -> TruthTrace {
        let d = f64::from(self.model.diameter);
        let mut t = TruthTrace {
            cluster_err: f64::INFINITY,
            refined_err: f64::INFINITY,
            refined: "none",
            ..TruthTrace::default()
        };
        (t.on_part, t.in_blob) = self.scene_points_on(truth);
        if let Some(near) = self.nearest_cluster(truth) {
            t.cluster_err = near.err;
            t.cluster_rank = near.rank;
            t.cluster_share = near.share;
            t.clusters_in_blob = near.in_blob;
            let (p, r) = self.refine(near.cluster);
            t.refined_err = (self.error)(&p, truth) / d;
            t.refined = if near.share < MIN_RELATIVE_VOTES && r == "ok" {
                "votes"
            } else {
                r
            };
        }
        let own = Cluster {
            pose: *truth,
            votes: 0.0,
            centre: truth.cast::<f32>() * Point3::from(self.model.centroid),
            up: None,
        };
        let (p, r) = self.refine(&own);
        t.truth_err = (self.error)(&p, truth) / d;
        t.truth = r;
        t.truth_judged = self.judged(truth);
        t
    }

    /// The scene voxels within reach (the inlier distance, at least a
    /// voxel) of ~400 of the model's fine points posed at `truth`, and how
    /// many of them are in a blob.
    fn scene_points_on(&self, truth: &Isometry3<f64>) -> (usize, usize) {
        let (model, scene, scales) = (self.model, self.scene, &self.ctx.scales);
        let pose = truth.cast::<f32>();
        let reach2 = scales.inlier.max(scales.voxel).powi(2);
        let stride = (model.fine_pts.len() / 400).max(1);
        let mut seen = std::collections::HashSet::new();
        let (mut on_part, mut in_blob) = (0, 0);
        for p in model.fine_pts.iter().step_by(stride) {
            let q = pose * Point3::from(*p);
            if let Some((i, dist2)) = scene.nearest(&[q.x, q.y, q.z])
                && dist2 < reach2
                && seen.insert(i)
            {
                on_part += 1;
                in_blob += usize::from(scene.blob[i] != NO_BLOB);
            }
        }
        (on_part, in_blob)
    }

    /// The cluster of any blob with the least error to `truth`; `None` if
    /// none has a finite one.
    fn nearest_cluster(&self, truth: &Isometry3<f64>) -> Option<Nearest<'_>> {
        let d = f64::from(self.model.diameter);
        let mut best: Option<Nearest<'_>> = None;
        for blob in self.clusters.iter().flatten() {
            let top = blob.first().map_or(0.0, |c| c.votes);
            for (rank, c) in blob.iter().enumerate() {
                let err = (self.error)(&c.pose, truth) / d;
                if err < best.as_ref().map_or(f64::INFINITY, |b| b.err) {
                    best = Some(Nearest {
                        cluster: c,
                        err,
                        rank,
                        share: c.votes / top.max(1e-9),
                        in_blob: blob.len(),
                    });
                }
            }
        }
        best
    }
}
