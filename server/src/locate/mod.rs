//! CAD-based detection and 6D pose of every instance of a rigid part in a
//! (cropped) point cloud (paper Section IV, step "estimate"; described in
//! `docs/pose-estimation.md`).
//!
//! Pipeline: voxelise at s ≈ 0.05 D with PCA normals toward the sensor →
//! remove large support planes → 26-connected blobs → point-pair-feature
//! voting (Drost et al. 2010) for axis and centre with a symmetry-reduced
//! model reference set, read freely and in each resting axis on the support
//! → symmetry-aware clustering per blob and reading → point-to-plane ICP →
//! yaw sweep on the distinctive points, or a resting pose settled on its
//! support → verification against a range map projected from the cloud →
//! instance suppression.
//!
//! All poses are world_from_object: object coordinates are the mesh's.
//!
//! ```text
//! let model = PreparedModel::prepare(&vertices, &triangles, &ModelParams::default())?; // once, store it
//! let est = locate(&model, &world_points, sensor_origin, &Prior::NONE, &LocateParams::default());
//! for d in &est.detections { /* d.world_from_object, d.score, d.yaw_observable */ }
//! ```
//!
//! Stages and where they live:
//! - `model`: surface samples (fine ≈ 0.025 D, voting s = 0.05 D) with
//!   outward normals, the diameter, the symmetry axis found by testing each
//!   principal axis for rotational self-similarity, the distinctive points
//!   that break it, the symmetry-reduced reference set, the CSR pair table
//!   (pairs never seen together from any of 162 views dropped) and per-view
//!   visibility bitsets.
//! - `scene`: voxels (sorted packed keys, f64 moments), block PCA normals
//!   toward the sensor (a monotone walk over sorted keys, no hashing),
//!   normal-aided RANSAC that removes large planar patches (or the hinted
//!   support), blobs that are large and wide enough to hold the model.
//! - `ppf`: dense keys, duplicate-vote flags per (key, α_s bin), integer α
//!   bins, a per-thread L1-sized accumulator, rayon over reference points.
//! - `top`, `face`: hypotheses from flat faces the vote cannot pin (their
//!   pairs are coplanar), placed by their outline: tops on the support in
//!   the resting axes, and faces at any tilt in a patch's own plane.
//! - `cluster`, `icp`, `yaw`, `verify`: as named.
//!
//! Verification rejects a pose unless the visible model surface is mostly
//! seen (`min_seen_fraction`), seldom where the cloud has no data (a part cut
//! by a crop's boundary: `max_unknown_fraction`), mostly supported (`min_coverage`), seldom in
//! free space (`min_inlier_ratio`, `max_violation_ratio`), unless it
//! stands out: a depth step along most of its outline (`outline`: a plate
//! on a table has one, a flange's face matched onto a box top has none)
//! and, through its holes, what lies behind it (a nut matched onto a flat
//! top shows the top there),
//! and, when the symmetry-breaking points are in view, supported there too
//! (`min_distinctive_support`). Every length comes from the part's
//! diameter and the sensor's measured pitch and noise (`scale`, `sensor`).

mod cluster;
#[doc(hidden)]
pub mod diagnose;
mod face;
mod icp;
mod model;
mod outline;
mod ppf;
mod sampling;
mod scale;
mod scene;
mod sensor;
mod top;
mod verify;
mod voxel;
mod yaw;

#[cfg(test)]
pub(crate) mod tests;

use std::time::Instant;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use model::{ModelError, ModelParams, PreparedModel};

use cluster::{Cluster, Hypothesis};
use outline::Continuation;
use ppf::{Peak, SceneRef, StableRows, VoteScratch};
use scale::Scales;
use scene::{CoarseGrid, Scene, SceneParams};
use sensor::SensorScale;
use verify::{DepthMap, PoseView, Tolerances, tally};

use crate::maths::dot;

/// A known support plane (a table constraint): a point on it and its normal,
/// world frame, the normal pointing toward the side the parts rest on.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SupportPlane {
    pub point: Point3<f32>,
    pub normal: Unit<Vector3<f32>>,
}

/// A stable pose (paper III-A): the object axis u that points along the
/// world support normal n in every resting pose, u = Rᵀn.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StableUp {
    pub axis_in_object: Unit<Vector3<f32>>,
    pub support_normal: Unit<Vector3<f32>>,
}

/// What the context knows before the search (paper IV: a structured
/// constraint fixes the stable pose, and with it the plane the part rests on).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// The plane the parts rest on, known to within `support_band`: its
    /// exact level is the densest height of the points in that band, and
    /// points on or below it are not searched (they cannot be the part's).
    pub support: Option<SupportPlane>,
    pub support_band: f32,
    /// The parts' stable pose: hypotheses more than
    /// `LocateParams::stable_pose_tolerance` from it are dropped before
    /// clustering, so fewer voting references suffice
    /// (`LocateParams::stable_reference_stride`).
    pub stable: Option<StableUp>,
    /// Without a stable pose: the orientations the part may rest in on a
    /// support (predicted from its CAD), searched beside the free search.
    pub resting: RestingAxes,
}

impl Prior {
    /// No prior knowledge: the full-scene search.
    pub const NONE: Prior = Prior {
        support: None,
        support_band: 0.0,
        stable: None,
        resting: RestingAxes::NONE,
    };

    /// A support plane known exactly (a declared table).
    #[must_use]
    pub fn support(plane: SupportPlane) -> Self {
        Self {
            support: Some(plane),
            ..Self::NONE
        }
    }
}

/// The object axes u (u = Rᵀn, paper III-A) that may point along a
/// support's normal when the part rests on it, most likely first.
///
/// A part resting on a support has one degree of rotational freedom left
/// (its yaw), and seen from above its visible surface may not pin the
/// other two: a knob or a plate shows flat faces whose pair features match
/// many places on the model, and the free vote's best hypotheses lie on
/// their side. The vote is therefore also read once per resting axis, in
/// the model rows that axis allows ([`ppf::StableRows`]); their hypotheses
/// are clustered apart from the free vote's, and verification picks. Parts
/// with an axis of symmetry are not read so (see [`readings`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RestingAxes {
    axes: [[f32; 3]; MAX_RESTING_AXES],
    len: usize,
}

/// Resting axes read per search: each costs a peak search per reference
/// point (their clusters share one list).
pub const MAX_RESTING_AXES: usize = 12;

impl RestingAxes {
    pub const NONE: RestingAxes = RestingAxes {
        axes: [[0.0; 3]; MAX_RESTING_AXES],
        len: 0,
    };

    /// The first [`MAX_RESTING_AXES`] of `axes` (most likely first).
    #[must_use]
    pub fn new(axes: impl IntoIterator<Item = Unit<Vector3<f32>>>) -> Self {
        let mut out = Self::NONE;
        for a in axes.into_iter().take(MAX_RESTING_AXES) {
            out.axes[out.len] = [a.x, a.y, a.z];
            out.len += 1;
        }
        out
    }

    pub fn axes(&self) -> impl Iterator<Item = Unit<Vector3<f32>>> + '_ {
        self.axes[..self.len]
            .iter()
            .map(|a| Unit::new_normalize(Vector3::from(*a)))
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Thresholds of `locate`. Distances in metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LocateParams {
    /// At most this many detections, ordered by score. The blobs are
    /// refined best-voted first, in waves, and no wave starts once this
    /// many places have verified; of the places found, the ones kept are
    /// those the scene supports at the most model points (see `suppress`).
    pub max_instances: usize,
    /// Every n-th voxel of a blob is a voting reference point…
    pub reference_stride: usize,
    /// …every n-th when the stable pose is known: 3 of the 6 degrees of
    /// freedom are fixed, so a few references per instance give a clear peak.
    pub stable_reference_stride: usize,
    /// A hypothesis whose R·u is farther than this from n is not in the
    /// prior's stable pose (radians).
    pub stable_pose_tolerance: f32,
    /// Each reference pairs with every n-th voxel within D of it.
    pub pair_stride: usize,
    /// …and every 2nd when the blobs hold fewer voxels than this.
    pub dense_below_voxels: usize,
    /// Clusters refined per expected instance in a blob.
    pub hypotheses_per_instance: usize,
    /// Accept: inliers ÷ seen visible model points.
    pub min_coverage: f64,
    /// Accept: at least this fraction of the model points facing the camera
    /// must be seen (not occluded). A pose mostly hidden inside other
    /// surfaces (a cap sunk into a look-alike cylinder) explains nothing.
    pub min_seen_fraction: f64,
    /// Accept: at most this fraction of the model points facing the camera
    /// may fall where the cloud has no data or is a near miss (seen behind
    /// them between the inlier and free-space distances). A part cut by a crop's boundary
    /// has its far side there: nothing can contradict a wrong pose on it, so
    /// a wrong yaw would verify as well as the right one.
    pub max_unknown_fraction: f64,
    /// Accept: inliers ÷ (inliers + violations).
    pub min_inlier_ratio: f64,
    /// Accept: (violations + `NEAR_MISS_WEIGHT` × near misses) ÷ seen
    /// visible model points.
    pub max_violation_ratio: f64,
    /// Accept: when enough distinctive points are seen, this fraction of
    /// them must be supported.
    pub min_distinctive_support: f64,
    /// Support-plane normal angle (radians). Every length (inlier and
    /// free-space tolerances, the plane distance, ICP's stages) comes from
    /// the part and the measured sensor: `scale`.
    pub plane_angle: f32,
    /// Large planes removed by RANSAC when the prior names no support.
    pub max_planes: usize,
}

impl Default for LocateParams {
    fn default() -> Self {
        Self {
            max_instances: 32,
            reference_stride: 20,
            stable_reference_stride: 80,
            stable_pose_tolerance: 15f32.to_radians(),
            pair_stride: 2,
            dense_below_voxels: 1500,
            hypotheses_per_instance: 3,
            min_coverage: 0.5,
            min_seen_fraction: 0.6,
            max_unknown_fraction: 0.25,
            min_inlier_ratio: 0.85,
            max_violation_ratio: 0.08,
            min_distinctive_support: 0.5,
            plane_angle: 15f32.to_radians(),
            max_planes: 10,
        }
    }
}

/// One verified instance.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub world_from_object: Isometry3<f64>,
    /// Verification score in [0, 1]: the fraction of the visible model
    /// surface supported by the scene.
    pub score: f64,
    /// False when too few symmetry-breaking points were seen to fix the
    /// rotation about the symmetry axis (the yaw is then a guess).
    pub yaw_observable: bool,
}

/// What `locate` found and how long it took.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub detections: Vec<Detection>,
    /// Scene preparation + voting + clustering, milliseconds.
    pub estimate_ms: f64,
    /// ICP + yaw + verification, milliseconds.
    pub refine_ms: f64,
    pub stats: LocateStats,
}

/// Counters for logs and benchmarks.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LocateStats {
    pub voxels: usize,
    pub planes_removed: usize,
    pub blobs: usize,
    pub reference_points: usize,
    pub hypotheses: usize,
    pub clusters: usize,
    pub refined: usize,
    /// Refined hypotheses rejected by: too few ICP pairs, the quick check
    /// after coarse ICP, too little of the model seen, the verification
    /// thresholds, unsupported distinctive points, support in one plane.
    pub rejected: [usize; 6],
    /// Stage times, milliseconds: voxels + normals, planes + blobs, voting,
    /// clustering.
    pub voxel_ms: f64,
    pub plane_ms: f64,
    pub vote_ms: f64,
    pub cluster_ms: f64,
}

/// Finds every instance of `model` in world-frame points seen from
/// `sensor_origin_world`. Non-finite points are ignored.
pub fn locate(
    model: &PreparedModel,
    scene_points_world: &[[f32; 3]],
    sensor_origin_world: Point3<f32>,
    prior: &Prior,
    params: &LocateParams,
) -> Estimate {
    locate_until(
        model,
        scene_points_world,
        scene_points_world,
        sensor_origin_world,
        prior,
        params,
        &|| false,
    )
    .unwrap_or_default()
}

/// [`locate`] that gives up, with `None`, once `stop()` says so: it is asked
/// between the stages and before each blob's refinement, so a call whose
/// client went away frees its core within a few milliseconds.
///
/// Hypotheses come from `scene_points_world` (a crop, or the whole scene);
/// they are verified against `evidence`, the points around them, which must
/// hold the search points: a crop cut close round a part still has the
/// surface beyond its outline to show the part standing out (`outline`),
/// and the free space in front of it.
#[allow(clippy::too_many_arguments)]
pub fn locate_until(
    model: &PreparedModel,
    scene_points_world: &[[f32; 3]],
    evidence: &[[f32; 3]],
    sensor_origin_world: Point3<f32>,
    prior: &Prior,
    params: &LocateParams,
    stop: &(dyn Fn() -> bool + Sync),
) -> Option<Estimate> {
    let t0 = Instant::now();
    let (scales, scene) = build_scene(
        model,
        scene_points_world,
        sensor_origin_world,
        prior,
        params,
    );
    let mut stats = LocateStats {
        voxels: scene.pts.len(),
        planes_removed: scene.planes_removed,
        blobs: scene.blobs.len(),
        voxel_ms: scene.voxel_ms,
        plane_ms: ms(t0) - scene.voxel_ms,
        ..LocateStats::default()
    };
    if stop() {
        return None;
    }
    if scene.blobs.is_empty() {
        return Some(Estimate {
            estimate_ms: ms(t0),
            stats,
            ..Estimate::default()
        });
    }

    let (clusters, voted) = vote_and_cluster(model, &scene, &scales, prior, params, stop)?;
    stats.reference_points = voted.reference_points;
    stats.hypotheses = voted.hypotheses;
    stats.clusters = voted.clusters;
    stats.vote_ms = voted.vote_ms;
    stats.cluster_ms = voted.cluster_ms;
    let estimate_ms = ms(t0);

    // Refinement and verification.
    let t1 = Instant::now();
    let depth = DepthMap::build(
        evidence,
        sensor_origin_world,
        scales.depth_pixel,
        scales.edge_slack,
        scales.flying_reach,
    );
    let ctx = Refiner::new(
        model,
        &scene,
        &depth,
        sensor_origin_world,
        prior,
        params,
        scales,
    );
    let refined = refine_in_waves(&ctx, &clusters, params.max_instances, stop);
    for (_, _, r) in &refined {
        for (total, n) in stats.rejected.iter_mut().zip(r) {
            *total += n;
        }
    }
    stats.refined =
        stats.rejected.iter().sum::<usize>() + refined.iter().map(|r| r.1.len()).sum::<usize>();
    if stop() {
        return None;
    }
    let all: Vec<Verified> = refined.into_iter().flat_map(|r| r.1).collect();
    let detections = suppress(model, all, params.max_instances);
    Some(Estimate {
        detections,
        estimate_ms,
        refine_ms: ms(t1),
        stats,
    })
}

/// The blobs' refinements, in blob order, per blob: what verified and the
/// rejections by reason.
///
/// Blobs are refined in waves, best-voted first; once `suppress` would
/// keep `max_instances` places of what has verified, no further wave
/// starts (a first part for a pick is found and the rest of the crop is
/// not searched, issue 14.3). A wave's blobs are refined whole and a
/// wave's size is fixed, so what is found depends neither on which
/// thread finishes first nor on the machine's cores, and the places
/// found keep their rivals and twins. The results are put back in blob
/// order: a search that never has enough places returns what it
/// returned before.
fn refine_in_waves(
    ctx: &Refiner<'_>,
    clusters: &[BlobClusters],
    max_instances: usize,
    stop: &(dyn Fn() -> bool + Sync),
) -> Vec<(usize, Vec<Verified>, [usize; 6])> {
    let model = ctx.model;
    let blob_votes: Vec<f32> = clusters
        .iter()
        .map(|lists| {
            lists
                .iter()
                .filter_map(|l| l.first())
                .map(|c| c.votes)
                .fold(0.0f32, f32::max)
        })
        .collect();
    let mut order: Vec<usize> = (0..clusters.len()).collect();
    order.sort_by(|&a, &b| blob_votes[b].total_cmp(&blob_votes[a]));
    let wave = max_instances.max(REFINE_WAVE);
    let mut refined: Vec<(usize, Vec<Verified>, [usize; 6])> = Vec::new();
    for blobs in order.chunks(wave) {
        refined.par_extend(blobs.par_iter().map(|&b| {
            let (found, rejected) = refine_blob(ctx, &clusters[b], stop);
            (b, found, rejected)
        }));
        // The places found so far, as `suppress` will count them.
        let so_far: Vec<Verified> = refined.iter().flat_map(|r| r.1.iter().copied()).collect();
        if suppress(model, so_far, max_instances).len() >= max_instances {
            break;
        }
    }
    refined.sort_unstable_by_key(|r| r.0);
    refined
}

/// Refines one blob's clusters, list by list, best voted first, with a few
/// rivals per place found and each found pose's twins: what verified, and
/// the rejections by reason.
fn refine_blob(
    ctx: &Refiner<'_>,
    lists: &BlobClusters,
    stop: &(dyn Fn() -> bool + Sync),
) -> (Vec<Verified>, [usize; 6]) {
    let model = ctx.model;
    let d = model.diameter;
    let mut found: Vec<Verified> = Vec::new();
    let mut rejected = [0usize; 6];
    if stop() {
        return (found, rejected);
    }
    for cl in lists {
        let best_votes = cl.first().map_or(0.0, |c| c.votes);
        for c in cl {
            if c.votes < MIN_RELATIVE_VOTES * best_votes {
                break;
            }
            // The first pose verified at a place need not be the
            // right one (a plate turned over where its hole cannot
            // be seen, a pose hiding its unsupported side in a
            // neighbour): a few more of the place's hypotheses are
            // refined, and `suppress` keeps the best supported. A
            // rival that verifies is a place of its own, with its
            // own budget, so a place whose poses drift apart gets
            // more than MAX_RIVALS.
            if let Some(f) = found
                .iter_mut()
                .find(|f| near(&f.detection.world_from_object, &c.centre, model, 0.5 * d))
            {
                if f.rivals >= MAX_RIVALS {
                    continue;
                }
                f.rivals += 1;
            }
            match ctx.refine(c) {
                Ok(det) => found.push(det),
                Err(r) => rejected[r as usize] += 1,
            }
        }
    }
    // Each pose's twins are refined too: the one feature that
    // tells a part from itself turned over (a plate's hole, a
    // wedge's slope) is a few per cent of its surface, too little
    // for the votes to tell, and `suppress` keeps the twin the
    // scene supports best.
    for i in 0..found.len() {
        let base = found[i].detection.world_from_object;
        let centre = base.cast::<f32>() * Point3::from(model.centroid);
        for twin in &ctx.twins {
            let c = Cluster {
                pose: base * twin,
                votes: 0.0,
                centre,
                up: None,
            };
            match ctx.refine(&c) {
                Ok(det) => found.push(det),
                Err(r) => rejected[r as usize] += 1,
            }
        }
    }
    (found, rejected)
}

/// The sensor's scale measured on the points, the lengths that follow from
/// it and the part, and the scene voxelised, its planes removed and its
/// blobs found.
fn build_scene(
    model: &PreparedModel,
    scene_points_world: &[[f32; 3]],
    sensor_origin_world: Point3<f32>,
    prior: &Prior,
    params: &LocateParams,
) -> (Scales, Scene) {
    let d = model.diameter;
    let sensor = SensorScale::estimate(scene_points_world, &sensor_origin_world)
        .unwrap_or_else(|| SensorScale::assumed(model, scene_points_world, &sensor_origin_world));
    let scales = Scales::new(model, &sensor);
    // Counts of scene voxels scale with the part's area in voxels.
    let area_voxels = (model.step / scales.voxel).powi(2);
    let sp = SceneParams {
        step: scales.voxel,
        plane_dist: scales.plane_distance,
        plane_cos: params.plane_angle.cos(),
        plane_min_patch: (std::f32::consts::FRAC_PI_2 * (d / scales.voxel).powi(2)) as usize,
        // A prior that names the support leaves no plane to search for: the
        // largest planes left in such a crop are the parts' own coplanar
        // tops, which must stay.
        max_planes: if prior.support.is_some() {
            0
        } else {
            params.max_planes
        },
        // A blob of 2.5 % of the part's surface: a visible surface is cut
        // into pieces where voxel normals are unknown (a nut's top ring
        // into arcs at its hole and chamfer, 35–58 voxels against the 61
        // a 5 % bound asked of it).
        min_blob: ((model.vote_pts.len() as f32 * area_voxels / 40.0) as usize).max(8),
        // A blob narrower than a third of the part's own second spread is
        // a rail, an edge or a wire; a pin's strip is as narrow as the pin.
        min_blob_spread: BLOB_SPREAD_RATIO * model.principal_spreads()[1],
        min_blob_rise: (BLOB_RISE_RATIO * model.thinnest_extent())
            .min(BLOB_RISE_SIGMAS * scales.noise),
        // The part's height in each resting axis: the extent of the model
        // along it.
        part_heights: prior
            .resting
            .axes()
            .map(|u| {
                let (lo, hi) = model.fine_pts.iter().fold(
                    (f32::INFINITY, f32::NEG_INFINITY),
                    |(lo, hi), p| {
                        let h = p[0] * u.x + p[1] * u.y + p[2] * u.z;
                        (lo.min(h), hi.max(h))
                    },
                );
                hi - lo
            })
            .collect(),
    };
    let support = prior.support.map(|plane| {
        scene::settle_support(
            scene_points_world,
            &plane,
            prior.support_band,
            scales.plane_distance,
        )
    });
    let scene = Scene::build(
        scene_points_world,
        sensor_origin_world,
        support.as_ref(),
        &sp,
    );
    (scales, scene)
}

/// Counters of [`vote_and_cluster`] for [`LocateStats`].
#[derive(Default)]
struct Voted {
    reference_points: usize,
    hypotheses: usize,
    clusters: usize,
    vote_ms: f64,
    cluster_ms: f64,
}

/// The clusters of one blob, one list per kind of vote reading (the free
/// vote, then the resting axes'), each list best first: votes are
/// comparable within a list only.
pub(crate) type BlobClusters = Vec<Vec<Cluster>>;

/// Point-pair-feature voting from every `stride`-th blob voxel, then
/// clusters per blob and reading, best first. The accumulator of each
/// reference point is read once freely, or in the prior's stable pose, and
/// once more per resting axis on the scene's support ([`RestingAxes`]).
/// `None` once `stop()` says so.
fn vote_and_cluster(
    model: &PreparedModel,
    scene: &Scene,
    scales: &Scales,
    prior: &Prior,
    params: &LocateParams,
    stop: &(dyn Fn() -> bool + Sync),
) -> Option<(Vec<BlobClusters>, Voted)> {
    let t_vote = Instant::now();
    let d = model.diameter;
    // A part shows about 30 % of its surface; in scene voxels.
    let expected_visible =
        (model.vote_pts.len() as f32 * 0.3 * (model.step / scales.voxel).powi(2)).max(10.0);
    let mut voted = Voted::default();
    let grid = CoarseGrid::new(scene, d);
    let blob_voxels: usize = scene.blobs.iter().map(Vec::len).sum();
    let stride = if blob_voxels < params.dense_below_voxels {
        2
    } else if prior.stable.is_some() {
        params.stable_reference_stride.max(1)
    } else {
        params.reference_stride.max(1)
    };
    let refs: Vec<u32> = scene
        .blobs
        .iter()
        .flat_map(|b| b.iter().step_by(stride).copied())
        .collect();
    voted.reference_points = refs.len();
    let readings = readings(model, scene, prior);
    let peaks = vote(model, scene, &grid, &refs, &readings, params);
    voted.vote_ms = ms(t_vote);
    if stop() {
        return None;
    }
    let t_cluster = Instant::now();
    let per_blob = hypotheses(model, scene, &readings, &peaks, params);
    voted.hypotheses = per_blob.iter().flatten().map(Vec::len).sum();
    let mut clusters = cluster_blobs(
        model,
        scene,
        &readings,
        prior,
        params,
        expected_visible,
        per_blob,
    );
    let tops_on = add_top_clusters(model, scene, scales, prior, expected_visible, &mut clusters);
    add_face_clusters(
        model,
        scene,
        scales,
        prior,
        tops_on,
        expected_visible,
        &mut clusters,
    );
    voted.clusters = clusters.iter().flatten().map(Vec::len).sum();
    voted.cluster_ms = ms(t_cluster);
    Some((clusters, voted))
}

/// Each reference voxel's accumulator peaks, per reading, and the voxel.
fn vote(
    model: &PreparedModel,
    scene: &Scene,
    grid: &CoarseGrid,
    refs: &[u32],
    readings: &[Reading],
    params: &LocateParams,
) -> Vec<(Readings, u32)> {
    let d = model.diameter;
    refs.par_iter()
        .map(|&v| {
            let v = v as usize;
            let sref = SceneRef::new(scene.pts[v], scene.nrm[v]);
            let mut ranges: [std::ops::Range<usize>; 27] = std::array::from_fn(|_| 0..0);
            let k = grid.ranges(&scene.pts[v], scene.blob[v], &mut ranges);
            let mut out: Readings = [([Peak::default(); 3], 0); 1 + MAX_RESTING_AXES];
            let n_s = &scene.nrm[v];
            let tol = params.stable_pose_tolerance;
            VoteScratch::with(&model.table, model.ref_pts.len(), |scratch| {
                let first = readings[0].rows(n_s, tol);
                out[0].1 = ppf::vote(
                    &model.table,
                    &sref,
                    &grid.pts,
                    &grid.nrm,
                    &ranges[..k],
                    d * d,
                    params.pair_stride.max(1),
                    0.9,
                    first.as_ref(),
                    scratch,
                    &mut out[0].0,
                );
                for (r, o) in readings.iter().zip(out.iter_mut()).skip(1) {
                    o.1 = ppf::reread(scratch, 0.9, r.rows(n_s, tol).as_ref(), &mut o.0);
                }
            });
            (out, v as u32)
        })
        .collect()
}

/// The peaks turned into poses, per blob and cluster list; a resting
/// reading's only within the stable-pose tolerance of its axis.
fn hypotheses(
    model: &PreparedModel,
    scene: &Scene,
    readings: &[Reading],
    peaks: &[(Readings, u32)],
    params: &LocateParams,
) -> Vec<Vec<Vec<Hypothesis>>> {
    let model_frames: Vec<Isometry3<f32>> = model
        .ref_pts
        .iter()
        .zip(&model.ref_nrm)
        .map(|(p, n)| ppf::frame_to_x(&Point3::from(*p), &Vector3::from(*n)))
        .collect();
    let stable_cos = params.stable_pose_tolerance.cos();
    let lists = readings.iter().map(|r| r.list + 1).max().unwrap_or(1);
    let mut per_blob: Vec<Vec<Vec<Hypothesis>>> = vec![vec![Vec::new(); lists]; scene.blobs.len()];
    for (out, v) in peaks {
        let v = *v as usize;
        let t_s = ppf::frame_to_x(&Point3::from(scene.pts[v]), &Vector3::from(scene.nrm[v]));
        let t_s_inv = t_s.inverse();
        for (reading, (found, n)) in readings.iter().zip(out) {
            for pk in &found[..*n] {
                let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), pk.alpha);
                let pose = t_s_inv
                    * Isometry3::from_parts(Translation3::identity(), rx.into())
                    * model_frames[pk.model_ref as usize];
                if let Some(up) = &reading.up
                    && (pose.rotation * up.axis_in_object).dot(&up.support_normal) < stable_cos
                {
                    continue;
                }
                per_blob[scene.blob[v] as usize][reading.list].push(Hypothesis {
                    pose,
                    votes: pk.votes,
                });
            }
        }
    }
    per_blob
}

/// Each blob's hypotheses clustered, per reading, best first: a resting
/// reading's clusters settled on the support, without what an earlier
/// list holds.
fn cluster_blobs(
    model: &PreparedModel,
    scene: &Scene,
    readings: &[Reading],
    prior: &Prior,
    params: &LocateParams,
    expected_visible: f32,
    mut per_blob: Vec<Vec<Vec<Hypothesis>>>,
) -> Vec<BlobClusters> {
    let d = model.diameter;
    per_blob
        .par_iter_mut()
        .enumerate()
        .map(|(b, lists)| {
            let instances = 1 + (scene.blobs[b].len() as f32 / expected_visible) as usize;
            let keep = params.hypotheses_per_instance.max(1) * instances;
            lists
                .iter_mut()
                .enumerate()
                .map(|(k, hyps)| {
                    // A resting axis fixes two of the three rotations, so
                    // its reading (not the prior's stable pose, which is
                    // the only reading then) keeps its best cluster per
                    // part; a blob that would hold more parts
                    // than a touching group is clutter or a heap, and the
                    // free vote is left to it.
                    let up = readings[k].up.filter(|_| prior.stable.is_none());
                    let keep = match up {
                        Some(_) if instances > MAX_RESTING_INSTANCES => 0,
                        Some(_) => instances,
                        None => keep,
                    };
                    (
                        up,
                        cluster::cluster(model, hyps, 0.1 * d, 15f32.to_radians(), keep),
                    )
                })
                .fold(Vec::new(), |mut lists: BlobClusters, (up, mut found)| {
                    if let Some(up) = up {
                        // What an earlier list holds already is refined once.
                        found.retain(|c| {
                            !lists
                                .iter()
                                .flatten()
                                .any(|e| cluster::agree(model, e, c, 0.1 * d, 15f32.to_radians()))
                        });
                        for c in &mut found {
                            rest_on(model, c, &up);
                        }
                    }
                    lists.push(found);
                    lists
                })
        })
        .collect()
}

/// The resting axes whose flat tops are placed. A part with an axis of
/// symmetry has its tops placed only in the resting axes along that axis (a
/// washer or a gear face up, a pin on its end), where its profile shows
/// nothing the vote can pair. Across it the profile pins the pose, and on
/// the paper cell's empty scene a rotorcap's top placed on a fixture's
/// collar verified on its side.
fn top_axes(model: &PreparedModel, resting: &RestingAxes) -> Vec<Unit<Vector3<f32>>> {
    let along = model.symmetry_axis();
    resting
        .axes()
        .filter(|a| along.is_none_or(|s| a.dot(&s).abs() > 0.985))
        .collect()
}

/// Placements of the part's up-facing faces in its resting axes on the
/// blobs' up-facing patches ([`top`]), a list of their own after the
/// vote's, without what those hold already: a flat top the vote cannot
/// see. At most [`TOP_PER_INSTANCE`] per part the blob could hold. The
/// support normal they were placed on, if they were.
fn add_top_clusters(
    model: &PreparedModel,
    scene: &Scene,
    scales: &Scales,
    prior: &Prior,
    expected_visible: f32,
    clusters: &mut [BlobClusters],
) -> Option<Unit<Vector3<f64>>> {
    let n = scene.support_normal?;
    if prior.stable.is_some() || prior.resting.is_empty() {
        return None;
    }
    let axes = top_axes(model, &prior.resting);
    if axes.is_empty() {
        return None;
    }
    let n = Unit::new_normalize(Vector3::from(n).cast::<f64>());
    let tops = top::top_clusters(
        model,
        scene,
        axes.into_iter(),
        n,
        &scene.sensor,
        scales.pixel_angle,
        scales.voxel,
        scales.inlier,
    );
    push_new_lists(model, scene, expected_visible, clusters, tops);
    Some(n)
}

/// Top-face placements refined per part a blob could hold.
const TOP_PER_INSTANCE: usize = 8;

/// Appends to each blob's lists its `found` placements (best first) as a
/// list of their own, without what its lists hold already, at most
/// [`TOP_PER_INSTANCE`] per part the blob could hold.
fn push_new_lists(
    model: &PreparedModel,
    scene: &Scene,
    expected_visible: f32,
    clusters: &mut [BlobClusters],
    found: Vec<Vec<(f64, Cluster)>>,
) {
    let d = model.diameter;
    for (b, (lists, found)) in clusters.iter_mut().zip(found).enumerate() {
        let instances = 1 + (scene.blobs[b].len() as f32 / expected_visible) as usize;
        let mut list: Vec<Cluster> = Vec::new();
        for (_, c) in found {
            if list.len() >= TOP_PER_INSTANCE * instances {
                break;
            }
            let known = lists
                .iter()
                .flatten()
                .chain(&list)
                .any(|e| cluster::agree(model, e, &c, 0.1 * d, 15f32.to_radians()));
            if !known {
                list.push(c);
            }
        }
        lists.push(list);
    }
}

/// Placements of the part's flat faces on the blobs' flat patches at any
/// tilt ([`face`]), a list of their own after the others, without what
/// those hold already: a plate leaning on another, or a face of a part
/// jumbled in a bin, is one plane the vote cannot pin. Patches facing the
/// support the tops were placed on (`tops_on`) are left to them. None in the
/// prior's stable pose, which fixes the tilt. At most
/// [`TOP_PER_INSTANCE`] per part the blob could hold.
fn add_face_clusters(
    model: &PreparedModel,
    scene: &Scene,
    scales: &Scales,
    prior: &Prior,
    tops_on: Option<Unit<Vector3<f64>>>,
    expected_visible: f32,
    clusters: &mut [BlobClusters],
) {
    if prior.stable.is_some() {
        return;
    }
    let axes = face::face_axes(model);
    let found = face::face_clusters(
        model,
        scene,
        &axes,
        tops_on,
        scales.pixel_angle,
        scales.voxel,
        scales.inlier,
    );
    push_new_lists(model, scene, expected_visible, clusters, found);
}

/// Tilts a resting axis's cluster so that its axis points exactly along
/// the support normal (about its centroid), and marks it for the yaw
/// search: the vote left it within the stable-pose tolerance.
fn rest_on(model: &PreparedModel, c: &mut Cluster, up: &StableUp) {
    let n = up.support_normal.into_inner().cast::<f64>();
    let u_world = c.pose.rotation * up.axis_in_object.into_inner().cast::<f64>();
    let Some(tilt) = UnitQuaternion::rotation_between(&u_world, &n) else {
        return;
    };
    let centre = c.pose * Point3::from(model.centroid).cast::<f64>();
    c.pose = Translation3::from(centre.coords) * tilt * Translation3::from(-centre.coords) * c.pose;
    c.up = Some(Unit::new_normalize(n));
}

/// Resting axes are read in blobs that could hold at most this many parts
/// (a group of touching parts; a row of six on a belt).
const MAX_RESTING_INSTANCES: usize = 6;

/// The peaks of one reference point, per reading, and how many.
type Readings = [([Peak; 3], usize); 1 + MAX_RESTING_AXES];

/// One reading of the accumulators: free (`up` none) or in one stable pose,
/// with ∠(n_m, u) of each model reference point, and the cluster list its
/// hypotheses join. Each resting axis has its own: pooled, the axes whose
/// resting part shows the most surface (a knob on its side) out-vote the
/// one it rests in.
struct Reading {
    list: usize,
    up: Option<StableUp>,
    model_angles: Vec<f32>,
}

impl Reading {
    /// The model rows a scene reference of normal `n_s` may match in this
    /// reading's stable pose (all of them when free).
    fn rows(&self, n_s: &[f32; 3], tolerance: f32) -> Option<StableRows<'_>> {
        self.up.map(|up| StableRows {
            model_angles: &self.model_angles,
            scene_angle: dot(n_s, &up.support_normal.into_inner().into())
                .clamp(-1.0, 1.0)
                .acos(),
            tolerance,
        })
    }
}

/// The readings of one search: the prior's stable pose alone; or the free
/// reading, then one per resting axis when the scene shows a support and
/// the part has no axis of symmetry.
fn readings(model: &PreparedModel, scene: &Scene, prior: &Prior) -> Vec<Reading> {
    let angles = |up: &StableUp| -> Vec<f32> {
        model
            .ref_nrm
            .iter()
            .map(|n| {
                dot(n, &up.axis_in_object.into_inner().into())
                    .clamp(-1.0, 1.0)
                    .acos()
            })
            .collect()
    };
    let reading = |list: usize, up: Option<StableUp>| Reading {
        list,
        model_angles: up.as_ref().map_or_else(Vec::new, angles),
        up,
    };
    if let Some(up) = prior.stable {
        return vec![reading(0, Some(up))];
    }
    let mut out = vec![reading(0, None)];
    // A part with an axis of symmetry is voted by its profile, which pins
    // the axis, and its yaw is swept: the resting readings are for the
    // others (on the paper cell's empty scene they gave a rotorcap upside
    // down on a fixture's collar).
    if model.symmetry.is_some() {
        return out;
    }
    if let Some(n) = scene.support_normal {
        let support_normal = Unit::new_normalize(Vector3::from(n));
        for axis_in_object in prior.resting.axes() {
            let up = StableUp {
                axis_in_object,
                support_normal,
            };
            out.push(reading(out.len(), Some(up)));
        }
    }
    out
}

/// Detections best first, none within 0.5 D of a better one, at most
/// `max_instances`. Of poses at one place the one the scene supports at
/// the most model points wins: coverage (inliers ÷ seen) rewards a pose for
/// hiding its unsupported surface behind observed surfaces. The result is
/// ordered by score.
fn suppress(model: &PreparedModel, mut all: Vec<Verified>, max_instances: usize) -> Vec<Detection> {
    let d = model.diameter;
    let c_obj = Point3::from(model.centroid);
    all.sort_by(|a, b| {
        b.support
            .total_cmp(&a.support)
            .then(b.detection.score.total_cmp(&a.detection.score))
    });
    let mut kept: Vec<Detection> = Vec::new();
    for det in all.into_iter().map(|v| v.detection) {
        if kept.len() >= max_instances {
            break;
        }
        let c = det.world_from_object.cast::<f32>() * c_obj;
        if !kept
            .iter()
            .any(|k| near(&k.world_from_object, &c, model, 0.5 * d))
        {
            kept.push(det);
        }
    }
    kept.sort_by(|a, b| b.score.total_cmp(&a.score));
    kept
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn near(pose: &Isometry3<f64>, centre: &Point3<f32>, model: &PreparedModel, dist: f32) -> bool {
    let c = pose.cast::<f32>() * Point3::from(model.centroid);
    (c - centre).norm_squared() < dist * dist
}

struct Refiner<'a> {
    model: &'a PreparedModel,
    /// The farthest fine point from the centroid.
    radius: f32,
    scene: &'a Scene,
    depth: &'a DepthMap,
    sensor: Point3<f32>,
    params: &'a LocateParams,
    scales: Scales,
    /// Half turns about the model's principal axes through its centroid,
    /// object frame (`twins`).
    twins: Vec<Isometry3<f64>>,
}

/// Half turns about the model's principal axes through its centroid: the
/// poses a part is most often confused with, its faces swapped. About a
/// symmetry axis a half turn changes nothing, and about the two axes across
/// it the turns differ by a symmetry: one is kept. When a structured
/// constraint fixes the stable pose, a turn of its up axis over leaves it,
/// and would cost a refinement on the crop path for nothing.
fn twins(model: &PreparedModel, stable: Option<&StableUp>) -> Vec<Isometry3<f64>> {
    let mut c = Vector3::from(model.centroid).cast::<f64>();
    let (_, axes) = model.principal_axes();
    let sym = model
        .symmetry_axis()
        .zip(model.symmetry_axis_point())
        .map(|(a, p)| (a.into_inner().cast::<f64>(), p.coords.cast::<f64>()));
    let mut out = Vec::new();
    for k in 0..3 {
        let mut axis = axes.column(k).into_owned();
        if let Some((s, p)) = &sym {
            // Across the symmetry axis, exactly, and through it.
            if axis.dot(s).abs() > 0.9 || !out.is_empty() {
                continue;
            }
            axis -= *s * axis.dot(s);
            c = p + *s * (c - p).dot(s);
        }
        let turn =
            UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), std::f64::consts::PI);
        out.push(Translation3::from(c) * turn * Translation3::from(-c));
    }
    if let Some(up) = stable {
        let u = up.axis_in_object.into_inner().cast::<f64>();
        out.retain(|t| (t.rotation * u).dot(&u) > 0.9);
    }
    out
}

impl<'a> Refiner<'a> {
    fn new(
        model: &'a PreparedModel,
        scene: &'a Scene,
        depth: &'a DepthMap,
        sensor: Point3<f32>,
        prior: &Prior,
        params: &'a LocateParams,
        scales: Scales,
    ) -> Self {
        let c_obj = Point3::from(model.centroid);
        let radius = model
            .fine_pts
            .iter()
            .map(|p| (Point3::from(*p) - c_obj).norm())
            .fold(0.0f32, f32::max);
        Self {
            model,
            radius,
            scene,
            depth,
            sensor,
            params,
            scales,
            twins: twins(model, prior.stable.as_ref()),
        }
    }
}

/// Why a hypothesis was rejected (indexes `LocateStats::rejected`).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Reject {
    Icp,
    Quick,
    Seen,
    Verify,
    Distinctive,
    Flat,
}

/// Clusters of a blob with fewer votes than this fraction of its best are
/// not refined.
const MIN_RELATIVE_VOTES: f32 = 0.25;

/// Inliers whose smallest principal spread is below this fraction of D lie
/// in one plane.
const FLAT_SUPPORT_RATIO: f64 = 0.07;

/// A blob's second principal spread ÷ the model's, below which it cannot
/// hold the part.
const BLOB_SPREAD_RATIO: f32 = 0.3;
/// A blob must reach this share of the part's thinnest extent above the
/// support (the plane removal keeps what lies beyond 0.4 of it, `scale`,
/// so a flat part on the support reaches past 0.5), or this many times
/// the noise σ measured at the median range, if less: the support's noise
/// left behind reaches about 4σ at the far clamp of 1.5 σ (`Scales`),
/// while a lower piece of a part cut off from its top by occlusion (a
/// knob's lobes below its stem) may be less than half its extent high.
const BLOB_RISE_RATIO: f32 = 0.5;
const BLOB_RISE_SIGMAS: f32 = 6.0;

/// A pose's outline must be judged (seen, not occluded) in at least half
/// of its sectors, at most this share of them flush (a depth step below the
/// noise and `OUTLINE_MIN_STEP_RATIO` of D): parts touching others or a
/// wall leave a sector or two flush; a face matched onto a larger surface
/// leaves all of them. A real part stands out on at least half its outline,
/// also in a bin or a row (on the generality bench every true detection was
/// judged in 6 or more of 12); a pose fitted into a corner of clutter, a
/// sunk part or a sliver of a surface is judged on a few sectors only.
const MIN_OUTLINE_SECTORS: usize = outline::SECTORS / 2;
const MAX_FLUSH_SHARE: f32 = 0.25;
/// …and a pose supported by one plane, with at most one in eight flush.
const FLAT_MIN_SECTORS: usize = outline::SECTORS / 2;
const FLAT_MAX_FLUSH: f32 = 1.0 / 8.0;
const OUTLINE_MIN_STEP_RATIO: f32 = 0.01;
/// A flat face's surroundings are judged as one plane when at least this
/// share of its outline lies in it, within 20° of parallel to the face…
const SURROUND_MIN_SHARE: f32 = 0.5;
const SURROUND_MIN_TILT_COS: f32 = 0.94;
/// …and then the face must stand this many steps off it (the plane's
/// offset averages hundreds of pixels; a face fitted onto noise stands a
/// fraction of a step off), with up to this share of sectors flush.
const SURROUND_MIN_OFFSET_STEPS: f32 = 1.5;
const SURROUND_MAX_FLUSH: f32 = 1.0 / 3.0;
/// …when at least this share of the outline lies in that plane (a row of
/// touching plates on a table); less, and the sectors rule as before.
const SURROUND_CLEAR_SHARE: f32 = 0.75;
/// …and at least this share of how far the part reaches behind the face,
/// towards its surroundings: a part lying on them stands that far off.
const SURROUND_MIN_REACH_SHARE: f32 = 0.5;
/// …or, with less of the outline in it, when the face stands off it by
/// that reach within a step or this share of it.
const LIES_ON_TOLERANCE: f32 = 0.25;
/// A part whose nearest point stands this share of D in front of its
/// surroundings is not sunk into them: a step up at its outline is the rim
/// of a pocket it sits in (a fixture's collar), not a surface it is sunk
/// into. At least five noise σ: a pose sunk into a noisy surface has
/// confirmed points a few σ in front of it.
const POCKET_MIN_RISE_RATIO: f32 = 0.2;
const POCKET_MIN_RISE_SIGMAS: f32 = 5.0;

/// Accept: at most this share of the visible model surface hidden behind
/// observed surfaces. A part sunk into a table or a box, or straddling a
/// box's edge, has its sides inside them; a true part is seldom hidden that
/// much where it counts (the bin counts parts at least half visible, and
/// `min_seen_fraction` bounds hidden and unknown together).
const MAX_OCCLUDED_SHARE: f64 = 0.3;

/// A near miss (a point seen behind the model by 3 to 5 σ: past the inlier
/// band, short of the free-space one) counts this much of a violation.
/// A true surface seldom reads there (0.13 % of its points under Gaussian
/// noise), but a depth edge's mixed pixels often do; a face fitted a step
/// of the scene away, where a sensor's noise at range makes that step only
/// 5 σ (a cap's 8 mm flange at 1 m), reads there all over.
const NEAR_MISS_WEIGHT: f64 = 0.3;

/// Distinctive points that must be seen for the yaw to count as observed.
const MIN_DISTINCTIVE_SEEN: u32 = 8;

impl Refiner<'_> {
    fn refine(&self, c: &Cluster) -> Result<Verified, Reject> {
        self.refine_traced(c).map_err(|(r, _)| r)
    }

    /// [`Refiner::refine`], with the pose reached when it is rejected.
    fn refine_traced(&self, c: &Cluster) -> Result<Verified, (Reject, Isometry3<f64>)> {
        let m = self.model;
        let cos45 = std::f32::consts::FRAC_1_SQRT_2;
        let mut pose = c.pose;
        // The noise was measured at the cloud's median range and grows with
        // the square of the range: judge this hypothesis at its own.
        let scales = self.scales.at_range(m, (c.centre - self.sensor).norm());
        let tol = Tolerances {
            inlier: scales.inlier,
            free_space: scales.free_space,
        };
        // ICP's correspondences lie within the model's sphere grown by the
        // coarse rejection distance and what the pose may still move.
        let reach = self.radius + scales.icp_margin;
        let centre = c.centre;
        let grid = self.scene.local_grid(
            &[centre.x - reach, centre.y - reach, centre.z - reach],
            &[centre.x + reach, centre.y + reach, centre.z + reach],
        );
        let coarse_stride = (m.fine_pts.len() / 700).max(1);
        let pairs = icp::refine(
            m,
            &grid,
            &self.sensor,
            &mut pose,
            &scales.icp_coarse,
            2,
            coarse_stride,
            cos45,
        );
        if pairs < 12 {
            return Err((Reject::Icp, pose));
        }
        // A cheap early rejection before the yaw sweep, on a quarter of the
        // points; on all of them when a quarter are too few to judge by (a
        // pin on its end shows its top disc, some thirty points).
        let pv = PoseView::new(m, &pose, &self.sensor);
        let mut quick = tally(m, &pv, self.depth, &tol, None, QUICK_STRIDE);
        if quick.seen() < MIN_SEEN {
            quick = tally(m, &pv, self.depth, &tol, None, 1);
        }
        // The final criteria, relaxed: the yaw and fine ICP are still to come.
        // Before the yaw sweep, a symmetric part's features (a knob's lobes,
        // a gear's teeth) may still lie in the gaps between the scene's,
        // over free space: only its coverage is asked of it yet.
        let seen = quick.seen().max(1) as f64;
        let sweeps = m.symmetry.is_some() && !m.distinctive.is_empty();
        if quick.seen() < MIN_SEEN
            || (quick.inliers as f64) < 0.6 * self.params.min_coverage * seen
            || (!sweeps && (quick.violations as f64) > 3.0 * self.params.max_violation_ratio * seen)
        {
            return Err((Reject::Quick, pose));
        }
        // The yaw is scored on how many distinctive points land within 1.5 σ
        // (half the inlier band): at 3 σ a yaw a few degrees off still
        // counts its points in, and the optimum spreads.
        let yaw_tol = Tolerances {
            inlier: (0.5 * tol.inlier).max(0.01 * m.diameter),
            free_space: tol.free_space,
        };
        let mut yaw_observable = m.symmetry.is_none();
        if m.symmetry.is_some() && !m.distinctive.is_empty() {
            let y = yaw::sweep(m, &pose, &self.sensor, self.depth, &yaw_tol, 10.0, 2.0);
            pose = y.pose;
            yaw_observable = y.seen >= MIN_DISTINCTIVE_SEEN;
        } else if let Some(up) = &c.up {
            // Settling costs some fifty tallies, and a resting axis's best
            // cluster on a blob of clutter is often sunk into it: what the
            // final check would reject for hidden surface (loosened by a
            // quarter: ICP and the yaw are still to come) goes first.
            if self.hides_too_much(&quick, 0.75, 1.25) {
                return Err((Reject::Seen, pose));
            }
            // A resting part's flat top leaves ICP its yaw free; its
            // outline over the support pins it.
            pose = yaw::settle(m, &pose, up, &self.sensor, self.depth, &tol);
        }
        let fine_stride = (m.fine_pts.len() as f32 / 1300.0).round().max(1.0) as usize;
        icp::refine(
            m,
            &grid,
            &self.sensor,
            &mut pose,
            &scales.icp_fine,
            3,
            fine_stride,
            cos45,
        );
        if m.symmetry.is_some() && !m.distinctive.is_empty() {
            pose = yaw::refine_local(m, &pose, &self.sensor, self.depth, &yaw_tol, 2.0, 0.5);
        } else if let Some(up) = &c.up {
            pose = yaw::settle(m, &pose, up, &self.sensor, self.depth, &tol);
        }
        let j = self.judge(&pose, &scales);
        if let Some(r) = j.reject {
            return Err((r, pose));
        }
        Ok(Verified {
            detection: Detection {
                world_from_object: pose,
                score: j.coverage,
                yaw_observable,
            },
            support: j.tally.fit,
            rivals: 0,
        })
    }
    /// The `Seen` rule: too little of the visible surface seen, or too much
    /// of it hidden behind observed surfaces or where the cloud has no data;
    /// its seen bound scaled by `seen_scale`, its hidden bounds by
    /// `hidden_scale` (the final check is 1, 1).
    fn hides_too_much(&self, t: &verify::Tally, seen_scale: f64, hidden_scale: f64) -> bool {
        let visible = f64::from(t.visible);
        f64::from(t.seen()) < seen_scale * self.params.min_seen_fraction * visible
            || f64::from(t.occluded) > hidden_scale * MAX_OCCLUDED_SHARE * visible
            || f64::from(t.unknown) > hidden_scale * self.params.max_unknown_fraction * visible
    }

    /// The verification of a refined pose (see the module doc): the tally,
    /// the outline, the distinctive points, and the first rule it breaks.
    fn judge(&self, pose: &Isometry3<f64>, scales: &Scales) -> Judgement {
        let m = self.model;
        let tol = Tolerances {
            inlier: scales.inlier,
            free_space: scales.free_space,
        };
        let pv = PoseView::new(m, pose, &self.sensor);
        let t = tally(m, &pv, self.depth, &tol, None, 1);
        let seen = t.seen() as f64;
        let mut j = Judgement {
            tally: t,
            coverage: t.inliers as f64 / seen.max(1.0),
            outline: None,
            face: None,
            reject: None,
        };
        if t.seen() < MIN_SEEN || self.hides_too_much(&t, 1.0, 1.0) {
            j.reject = Some(Reject::Seen);
            return j;
        }
        let inlier_ratio = t.inliers as f64 / (t.inliers + t.violations).max(1) as f64;
        let violation_ratio = (t.violations as f64 + NEAR_MISS_WEIGHT * t.near as f64) / seen;
        tracing::trace!(
            ?t,
            coverage = j.coverage,
            inlier_ratio,
            violation_ratio,
            "verified hypothesis"
        );
        if j.coverage < self.params.min_coverage
            || inlier_ratio < self.params.min_inlier_ratio
            || violation_ratio > self.params.max_violation_ratio
        {
            j.reject = Some(Reject::Verify);
            return j;
        }
        // A pose must stand out from its surroundings: a depth step along
        // most of its outline. A flange's face matched onto a box top, or a
        // small part sunk flush into a table within a noisy sensor's
        // tolerance, has none.
        // Support in one plane is judged against that plane continued;
        // any other against each silhouette point's tangent plane.
        let flush = if t.thickness() < FLAT_SUPPORT_RATIO * f64::from(m.diameter) {
            let (c, n) = t.plane();
            let (c, n) =
                verify::face_plane(m, &pv, self.depth, &tol, n, t.inliers).unwrap_or((c, n));
            let to_f32 = |v: [f64; 3]| Vector3::new(v[0] as f32, v[1] as f32, v[2] as f32);
            Continuation::Plane {
                point: pv.world(&to_f32(c).into()),
                normal: (pv.rot * to_f32(n)).into(),
            }
        } else {
            Continuation::Tangent
        };
        let step_needed = scales.noise.max(OUTLINE_MIN_STEP_RATIO * m.diameter);
        let evidence = outline::outline(m, &pv, self.depth, flush, scales.inlier);
        // One plane fixes a pose only by its outline: it must step down
        // nearly all round. A part with depth of its own may touch others
        // or a wall along part of it.
        let (min_judged, max_flush) = match flush {
            Continuation::Plane { .. } => (FLAT_MIN_SECTORS, FLAT_MAX_FLUSH),
            Continuation::Tangent => (MIN_OUTLINE_SECTORS, MAX_FLUSH_SHARE),
        };
        j.outline = evidence.map(|o| {
            // A part with depth of its own that rises well above its
            // surroundings may sit in a pocket: its rim is an edge too.
            let rims = matches!(flush, Continuation::Tangent)
                && o.rise
                    >= (POCKET_MIN_RISE_RATIO * m.diameter)
                        .max(POCKET_MIN_RISE_SIGMAS * scales.noise);
            o.flush_sectors(step_needed, rims)
        });
        // Through a hole, a true part shows what lies behind it.
        let hole_step = evidence.and_then(|o| o.hole_step);
        let hole_filled = hole_step.is_some_and(|s| s < step_needed);
        // A flat face whose surroundings fit one plane parallel to it is
        // judged by that plane's offset: a part lying on its surroundings
        // stands as far off them as it reaches behind the face (a plate's
        // thickness, a housing's height); a face matched onto a surface
        // stands none off it. Most of the outline decides, so neighbours
        // touching a few sectors (a row of plates) do not, nor a pose a
        // little tilted within the noise.
        let fitted = evidence.and_then(|o| o.surround);
        let surround = match flush {
            Continuation::Plane { point, normal } => fitted
                .filter(|s| s.share >= SURROUND_MIN_SHARE && s.tilt_cos >= SURROUND_MIN_TILT_COS)
                .map(|s| {
                    // The face plane in the object frame, its normal towards
                    // the surroundings.
                    let inv = pv.rot.transpose();
                    let n = inv * Vector3::from(normal) * s.offset.signum();
                    let c = inv * (Vector3::from(point) - pv.trans);
                    (s, m.reach_past(&c.into(), &n.into()))
                }),
            Continuation::Tangent => None,
        };
        if matches!(flush, Continuation::Plane { .. }) {
            j.face = Some(FaceEvidence {
                share: fitted.map_or(0.0, |s| s.share),
                offset: fitted.map_or(0.0, |s| s.offset),
                reach: surround.map_or(0.0, |(_, r)| r),
                hole_step,
            });
        }
        let stands_off = surround.is_none_or(|(s, reach)| {
            s.offset.abs()
                >= (SURROUND_MIN_OFFSET_STEPS * step_needed).max(SURROUND_MIN_REACH_SHARE * reach)
        });
        // A face standing off that plane by the part's own reach, within
        // a step or a quarter of it, lies on it: what is flush round the
        // rest of its outline is neighbours touching (a row of plates
        // holds a plate on two sides), as when most of the outline is in
        // it.
        // Only with its hole in view and open: touching plates without
        // one, their gaps below the sensor's resolution, are one surface,
        // and a pose straddling two of them is as flush as a true one.
        let hole_open = hole_step.is_some_and(|s| s >= step_needed);
        let lies_on = |s: &outline::Surround, reach: f32| {
            hole_open
                && (s.offset.abs() - reach).abs() <= step_needed.max(LIES_ON_TOLERANCE * reach)
        };
        let max_flush = if surround
            .is_some_and(|(s, reach)| s.share >= SURROUND_CLEAR_SHARE || lies_on(&s, reach))
        {
            SURROUND_MAX_FLUSH
        } else {
            max_flush
        };
        let pinned = !hole_filled
            && stands_off
            && j.outline.is_some_and(|(judged, flush)| {
                judged >= min_judged && flush as f32 <= max_flush * judged as f32
            });
        if !pinned {
            j.reject = Some(Reject::Flat);
            return j;
        }
        if !m.distinctive.is_empty() {
            let b = tally(m, &pv, self.depth, &tol, Some(&m.distinctive), 1);
            if b.seen() >= MIN_DISTINCTIVE_SEEN
                && (b.inliers as f64) < self.params.min_distinctive_support * b.seen() as f64
            {
                j.reject = Some(Reject::Distinctive);
            }
        }
        j
    }
}

/// A refined detection and what ranks it against others at its place.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Verified {
    pub(crate) detection: Detection,
    /// Visible model points the scene supports, weighted by how well
    /// they fit (`Tally::fit`).
    pub(crate) support: f64,
    /// Hypotheses at its place refined after it.
    pub(crate) rivals: usize,
}

/// A pose is judged on at least this many seen model points.
const MIN_SEEN: u32 = 20;

/// The quick check before the yaw sweep tallies every n-th model point.
const QUICK_STRIDE: usize = 4;

/// Blobs refined at once (in parallel) before the search looks whether it
/// has `max_instances` places, when that is fewer: fixed, not the number of
/// cores, so that a search finds the same on every machine.
const REFINE_WAVE: usize = 2;

/// Hypotheses refined at a place after a pose there verified, charged to
/// the first found pose within 0.5 D (`stats.refined` counts them). On the
/// generality bench's 3 seeds: 0 rivals 636 found and 52 false positives,
/// 1–2 rivals 638 and 51, 4 rivals 641 and 48, all of them 642 and 48 at
/// 9 % more CPU (4: none measurable).
const MAX_RIVALS: usize = 4;

/// What [`Refiner::judge`] found at a pose.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Judgement {
    pub(crate) tally: verify::Tally,
    /// Inliers ÷ seen: the detection's score.
    pub(crate) coverage: f64,
    /// Outline sectors (judged, flush), when it came to that.
    pub(crate) outline: Option<(usize, usize)>,
    /// A flat face's evidence, when it came to that: the share of the
    /// outline in one plane, the face's offset off it and how far the
    /// part reaches behind the face (metres), and the step seen through
    /// the hole.
    pub(crate) face: Option<FaceEvidence>,
    pub(crate) reject: Option<Reject>,
}

/// See [`Judgement::face`].
#[derive(Clone, Copy, Debug, Default)]
pub struct FaceEvidence {
    pub share: f32,
    pub offset: f32,
    pub reach: f32,
    pub hole_step: Option<f32>,
}

/// ADD: mean distance between the model's surface points under two poses.
#[must_use]
pub fn add_error(model: &PreparedModel, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let n = model.fine_pts.len().max(1) as f64;
    model
        .fine_pts
        .iter()
        .map(|p| {
            let p = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            (a * p - b * p).norm()
        })
        .sum::<f64>()
        / n
}

/// A rotation of `angle` about the model's symmetry axis, as a pose change
/// in the object frame (identity for an asymmetric model).
#[must_use]
pub fn symmetry_rotation(model: &PreparedModel, angle: f64) -> Isometry3<f64> {
    yaw::about_axis(model, &Isometry3::identity(), angle)
}
