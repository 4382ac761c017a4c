//! Segment-and-locate (paper IV, Fig. 4): crop the cloud to the object type's
//! constraints, estimate poses in each crop, filter by stable pose and
//! blacklist, and fall back to the full scene when the crops give nothing.

use std::time::Instant;

use nalgebra::{Isometry3, Point3};

use crate::cloud::{self, CloudView};
use crate::constraints::{Constraint, ConstraintId, Geometry, Role};
use crate::locate::{self, LocateParams, PreparedModel, Prior, StableUp, SupportPlane};
use crate::segment::Segmenter;
use crate::stable_pose::predicted::PredictedStablePoses;
use crate::stable_pose::{StablePose, StablePoseId};

/// Regions with fewer points than this are not searched: no part fits.
pub const MIN_REGION_POINTS: usize = 30;
/// Detections whose centres are closer than this fraction of the diameter
/// are one instance (found in two overlapping crops).
const SAME_INSTANCE: f64 = 0.5;
/// How far the predicted support plane may be from the real surface, metres:
/// the learned poses' noise plus the model's fit to the real part.
pub const SUPPORT_BAND: f32 = 0.015;

/// What a structured constraint tells the estimator about its crop (paper
/// IV): the parts are in its stable pose, so they rest on a plane with
/// normal n at the locus's level lowered by the model's lowest point along
/// u = Rᵀn (the same for every yaw). The plane is left out when the locus is
/// not level in n (a tilted belt with parts upright on it); `None` for an
/// unstructured constraint.
#[must_use]
pub fn structured_prior(
    model: &PreparedModel,
    constraint: &Constraint,
    stable_pose: &StablePose,
) -> Prior {
    let u = stable_pose.axis_in_object.cast::<f32>();
    let n = stable_pose.support_normal.cast::<f32>();
    let stable = Some(StableUp {
        axis_in_object: nalgebra::Unit::new_normalize(u.into_inner()),
        support_normal: nalgebra::Unit::new_normalize(n.into_inner()),
    });
    let corners: Vec<Point3<f64>> = match &constraint.geometry {
        Geometry::Point(c) => vec![c.center],
        Geometry::Belt(b) => vec![
            b.point + b.direction.into_inner() * b.t_min,
            b.point + b.direction.into_inner() * b.t_max,
        ],
        Geometry::Table(t) => [
            (t.u_min, t.w_min),
            (t.u_max, t.w_min),
            (t.u_min, t.w_max),
            (t.u_max, t.w_max),
        ]
        .into_iter()
        .map(|(a, b)| t.point + t.axis_u.into_inner() * a + t.axis_w.into_inner() * b)
        .collect(),
        Geometry::Fixture(f) => vec![
            f.node(f.n_min, f.m_min),
            f.node(f.n_max, f.m_min),
            f.node(f.n_min, f.m_max),
            f.node(f.n_max, f.m_max),
        ],
    };
    let n64 = stable_pose.support_normal.into_inner();
    let heights: Vec<f64> = corners.iter().map(|p| n64.dot(&p.coords)).collect();
    let (lo, hi) = heights
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), h| {
            (lo.min(*h), hi.max(*h))
        });
    let level_ok = lo.is_finite() && hi.is_finite() && hi - lo <= f64::from(SUPPORT_BAND);
    let lowest = model
        .surface()
        .iter()
        .map(|p| u.dot(&nalgebra::Vector3::from(*p)))
        .fold(f32::INFINITY, f32::min);
    let support = (level_ok && lowest.is_finite()).then(|| {
        let centre = corners
            .iter()
            .fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords)
            / corners.len() as f64;
        let centre = centre.cast::<f32>();
        SupportPlane {
            point: Point3::from(centre + n.into_inner() * lowest),
            normal: nalgebra::Unit::new_normalize(n.into_inner()),
        }
    });
    Prior {
        support,
        support_band: SUPPORT_BAND,
        stable,
        resting: locate::RestingAxes::NONE,
    }
}

/// The resting axes a search reads beside its free vote
/// ([`locate::RestingAxes`]): the part's predicted stable poses, likeliest
/// first, down to one in [`RESTING_AXIS_MIN_PROBABILITY`]; a pose rarer
/// than that is left to the free vote.
#[must_use]
pub fn resting_axes(predicted: &PredictedStablePoses) -> locate::RestingAxes {
    locate::RestingAxes::new(
        predicted
            .poses()
            .iter()
            .filter(|p| p.probability >= RESTING_AXIS_MIN_PROBABILITY)
            .map(|p| nalgebra::Unit::new_normalize(p.axis_in_object.into_inner().cast::<f32>())),
    )
}

/// See [`resting_axes`].
pub const RESTING_AXIS_MIN_PROBABILITY: f64 = 0.01;

/// The full-scene rule of resting parts (paper III-A, with the stable poses
/// predicted from the CAD): a part that rests on a support under gravity
/// alone lies in one of its stable poses. A detection resting on a support
/// in none of them — a flange matched upside down on a box top, a part
/// on its side at a belt's rail — is dropped. The request turns it on
/// (`resting`): a part in a bin leans on others in any orientation, and on
/// the generality bench's bins the rule halved recall.
#[derive(Clone, Copy, Debug)]
pub struct RestingRule<'a> {
    pub poses: &'a PredictedStablePoses,
    /// World up: the support normal of a level support.
    pub up: nalgebra::Unit<nalgebra::Vector3<f64>>,
    /// How far a resting part's u may be from a predicted one, radians.
    pub tolerance: f64,
}

/// Angle within which a detection counts as in a predicted stable pose: the
/// estimator's rotation error, and a part resting a little tilted on a
/// neighbour's edge.
pub const RESTING_TOLERANCE_DEG: f64 = 20.0;

impl RestingRule<'_> {
    /// Whether a detection breaks the rule: it rests on a support (a surface
    /// at its lowest point's height continues outside its footprint on
    /// several sides) and is in no predicted stable pose.
    fn breaks(&self, model: &PreparedModel, pose: &Isometry3<f64>, points: &[[f32; 3]]) -> bool {
        if self.poses.poses().is_empty()
            || self.poses.matches(pose, &self.up, self.tolerance).is_some()
        {
            return false;
        }
        rests_on_support(model, pose, points, &self.up)
    }
}

/// Sectors around a part's footprint judged for a support, and how many
/// must show one.
const SUPPORT_SECTORS: usize = 8;
const SUPPORT_MIN_SECTORS: usize = 3;

/// Whether a surface at the height of the part's lowest point (along `up`)
/// is seen just outside its footprint in at least `SUPPORT_MIN_SECTORS` of
/// `SUPPORT_SECTORS` directions: the part stands on something wider than
/// itself (a table, a box top, a belt), not on a pile of others.
fn rests_on_support(
    model: &PreparedModel,
    pose: &Isometry3<f64>,
    points: &[[f32; 3]],
    up: &nalgebra::Unit<nalgebra::Vector3<f64>>,
) -> bool {
    let d = f64::from(model.diameter());
    let up = up.into_inner();
    // Footprint: the model's surface under the pose, projected on the plane
    // normal to up (a frame e1, e2 on it).
    let e1 = up.cross(&if up.x.abs() < 0.9 {
        nalgebra::Vector3::x()
    } else {
        nalgebra::Vector3::y()
    });
    let e1 = e1.normalize();
    let e2 = up.cross(&e1);
    let surface: Vec<nalgebra::Vector3<f64>> = model
        .surface()
        .iter()
        .map(|p| (pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))).coords)
        .collect();
    let Some(base) = surface.iter().map(|q| q.dot(&up)).min_by(f64::total_cmp) else {
        return false;
    };
    let centre = surface.iter().sum::<nalgebra::Vector3<f64>>() / surface.len() as f64;
    let (c1, c2) = (centre.dot(&e1), centre.dot(&e2));
    // The footprint's reach in each sector, from the centre.
    let sector = |a: f64, b: f64| -> usize {
        let t = b.atan2(a).rem_euclid(std::f64::consts::TAU);
        ((t / std::f64::consts::TAU * SUPPORT_SECTORS as f64) as usize).min(SUPPORT_SECTORS - 1)
    };
    let mut reach = [0.0f64; SUPPORT_SECTORS];
    for q in &surface {
        let (a, b) = (q.dot(&e1) - c1, q.dot(&e2) - c2);
        let k = sector(a, b);
        reach[k] = reach[k].max(a.hypot(b));
    }
    let max_reach = reach.iter().copied().fold(0.0, f64::max);
    // A support is seen 2–20 % of D beyond the footprint, within 3 % of D
    // of the base height (the sensor's noise at working range is below it).
    let band = 0.03 * d;
    let (near, far) = (0.02 * d, 0.2 * d);
    let mut seen = [false; SUPPORT_SECTORS];
    for p in points {
        let q = nalgebra::Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let h = q.dot(&up) - base;
        if h.is_nan() || h.abs() >= band {
            continue;
        }
        let (a, b) = (q.dot(&e1) - c1, q.dot(&e2) - c2);
        let r = a.hypot(b);
        if r > max_reach + far {
            continue;
        }
        let k = sector(a, b);
        if r > reach[k] + near && r < reach[k] + far {
            seen[k] = true;
        }
    }
    seen.iter().filter(|&&s| s).count() >= SUPPORT_MIN_SECTORS
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocateMode {
    /// Crops first, the full scene when they give nothing.
    Auto,
    FullScene,
    ConstraintsOnly,
}

/// What the caller will do with the detections.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LocatePurpose {
    /// Everything: every constraint is cropped, nothing dropped by role.
    #[default]
    Inspect,
    /// Parts to pick: only [`Role::Source`] constraints are cropped, and a
    /// detection inside a [`Role::Target`] region (a part already placed)
    /// is dropped, on any path ([`in_target`]).
    Pick,
}

/// Whether `p` lies in a target region: within ε of it, and for a fixture
/// at one of its nodes (within ε and less than half the shorter span, the
/// reach of a slot), so a part on a belt beside a fixture is not taken for
/// a placed one.
#[must_use]
pub fn in_target(target: &Constraint, p: &Point3<f64>) -> bool {
    match &target.geometry {
        Geometry::Fixture(f) => {
            let reach = target
                .epsilon
                .min(0.45 * f.span1.norm().min(f.span2.norm()));
            target.geometry.distance(p) < reach
        }
        _ => target.contains(p),
    }
}

/// A recent place, as a target region: the ball of `radius` about it (id
/// `{type}/provisional-place`, never cropped).
#[must_use]
pub fn provisional_target(
    object_type: &crate::events::ObjectType,
    at: Point3<f64>,
    radius: f64,
    now: crate::events::Timestamp,
) -> Constraint {
    Constraint {
        id: ConstraintId(format!("{object_type}/provisional-place")),
        object_type: object_type.clone(),
        geometry: Geometry::Point(crate::constraints::PointConstraint { center: at }),
        stable_pose: None,
        epsilon: radius,
        support: 1,
        first_seen: now,
        last_seen: now,
        origin: crate::constraints::Provenance::Learned,
        rms_residual: 0.0,
        retired: false,
        role: Role::Target,
    }
}

/// A provisional region (issue 14.7; paper IV crops around a part's first
/// pick already): the ball of `epsilon` (the type's ε: one event says
/// nothing of the spread a learned ε needs) about a part acted on once, in
/// that event's stable pose, with the role of its action. Id
/// `{type}/provisional-{role}-{k}`. The engine keeps the detections that
/// reach into the ball (centred within `epsilon` + r, r the part's radius)
/// and crops it grown by 2r, so none of them is cut.
#[must_use]
pub fn provisional_region(
    object_type: &crate::events::ObjectType,
    role: Role,
    k: usize,
    at: Point3<f64>,
    stable_pose: StablePoseId,
    epsilon: f64,
    time: crate::events::Timestamp,
) -> Constraint {
    Constraint {
        id: ConstraintId(format!("{object_type}/provisional-{}-{k}", role.as_str())),
        object_type: object_type.clone(),
        geometry: Geometry::Point(crate::constraints::PointConstraint { center: at }),
        stable_pose: Some(stable_pose),
        epsilon,
        support: 1,
        first_seen: time,
        last_seen: time,
        origin: crate::constraints::Provenance::Learned,
        rms_residual: 0.0,
        retired: false,
        role,
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocatePath {
    Constraint,
    Fallback,
    FullScene,
}

/// A detection that passed the filters.
#[derive(Clone, Debug, PartialEq)]
pub struct LocatedPart {
    pub world_from_object: Isometry3<f64>,
    pub score: f64,
    pub stable_pose: Option<StablePoseId>,
    pub constraint_id: Option<ConstraintId>,
    pub yaw_observable: bool,
}

/// What the filters say of a detection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Keep(Option<StablePoseId>),
    OutsideStablePoses,
    Blacklisted,
    /// Centred outside the member test of the region it was found in (a
    /// provisional region crops wider than it holds): not counted.
    OutsideRegion,
}

#[derive(Clone, Debug, PartialEq)]
pub struct LocateOutcome {
    pub detections: Vec<LocatedPart>,
    pub path: LocatePath,
    pub segment_ms: f64,
    pub estimate_ms: f64,
    pub refine_ms: f64,
    pub total_ms: f64,
    pub points_in: usize,
    /// Points searched, summed over the searches: each crop's (a point in
    /// two crops counts twice), then the full scene's finite points when
    /// the search fell back, so a fallback gives more than `points_in`.
    pub points_searched: usize,
    pub dropped_stable_pose: u32,
    pub dropped_blacklist: u32,
    /// [`LocatePurpose::Pick`]: detections dropped for lying in a target
    /// region.
    pub dropped_target: u32,
    /// Constraint regions the estimator searched.
    pub regions_searched: u32,
}

impl LocateOutcome {
    /// Before the search: no detection, the full scene, no time spent.
    fn nothing_yet(points_in: usize) -> Self {
        Self {
            detections: Vec::new(),
            path: LocatePath::FullScene,
            segment_ms: 0.0,
            estimate_ms: 0.0,
            refine_ms: 0.0,
            total_ms: 0.0,
            points_in,
            points_searched: 0,
            dropped_stable_pose: 0,
            dropped_blacklist: 0,
            dropped_target: 0,
            regions_searched: 0,
        }
    }
}

/// The caller gave up (its client went away or its deadline passed) and the
/// search stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("the locate was stopped: the client went away or its deadline passed")]
pub struct Cancelled;

struct Search<'a> {
    model: &'a PreparedModel,
    /// The whole cloud, for the surroundings of each crop.
    cloud: &'a CloudView<'a>,
    world_from_sensor: &'a Isometry3<f64>,
    stop: &'a (dyn Fn() -> bool + Sync),
    sensor: Point3<f32>,
    params: LocateParams,
    filter: &'a dyn Fn(&Isometry3<f64>, Option<&Constraint>) -> Verdict,
    resting: Option<RestingRule<'a>>,
    /// PICK: the target regions whose detections are dropped.
    targets: Vec<&'a Constraint>,
    /// The cloud round the crops, from the segmentation's pass.
    around: crate::segment::Around,
    out: LocateOutcome,
}

impl Search<'_> {
    /// Segments the cloud and searches each region of a `searched`
    /// constraint big enough to hold a part; `first_only` (one instance
    /// asked) searches them by prior and stops at the first found.
    fn search_crops(
        &mut self,
        segmenter: &Segmenter,
        constraints: &[Constraint],
        searched: &dyn Fn(&Constraint) -> bool,
        first_only: bool,
        prior: &dyn Fn(Option<&Constraint>) -> Prior,
    ) -> Result<(), Cancelled> {
        let t0 = Instant::now();
        // The crops, and in the same pass the points round them that their
        // surroundings are cut from.
        let (segmentation, around) =
            segmenter.segment_around(self.cloud, self.world_from_sensor, self.model.diameter());
        self.around = around;
        self.out.segment_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut regions: Vec<(&crate::segment::Region, &Constraint)> = segmentation
            .regions
            .iter()
            .filter(|r| r.points.len() >= MIN_REGION_POINTS)
            .filter_map(|r| {
                let c = constraints.iter().find(|c| c.id == r.constraint_id)?;
                searched(c).then_some((r, c))
            })
            .collect();
        if first_only {
            // Stable: equal priors keep the segmenter's order.
            regions.sort_by(|a, b| by_prior(a.1, b.1));
        }
        for (region, constraint) in regions {
            self.out.regions_searched += 1;
            let prior = prior(Some(constraint));
            if first_only {
                // The first part: the stretches of a long crop that show
                // parts standing on its support go first, each alone.
                // A stretch is voted on as sparsely as its crop would be:
                // the dense voting of small scenes is for crops that hold
                // a part or two, not for a piece of a long one.
                let sparse = LocateParams {
                    dense_below_voxels: 0,
                    ..self.params.clone()
                };
                let whole = std::mem::replace(&mut self.params, sparse);
                let mut found = Ok(());
                for stretch in stretches(self.model, &region.points, constraint, &prior) {
                    found = self.run(&stretch, Some(constraint), &prior);
                    if found.is_err() || !self.out.detections.is_empty() {
                        break;
                    }
                }
                self.params = whole;
                found?;
                if !self.out.detections.is_empty() {
                    return Ok(());
                }
            }
            self.run(&region.points, Some(constraint), &prior)?;
            if first_only && !self.out.detections.is_empty() {
                break;
            }
        }
        Ok(())
    }

    /// The cloud's points within a diameter of the box round `points`.
    fn surroundings(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let grow = self.model.diameter();
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if lo[0] > hi[0] {
            return Vec::new();
        }
        let (lo, hi) = (lo.map(|v| v - grow), hi.map(|v| v + grow));
        self.around
            .within(lo, hi)
            .unwrap_or_else(|| cloud::to_world_within(self.cloud, self.world_from_sensor, lo, hi))
    }

    fn run(
        &mut self,
        points: &[[f32; 3]],
        constraint: Option<&Constraint>,
        prior: &Prior,
    ) -> Result<(), Cancelled> {
        // A crop's poses are verified against its surroundings too: ε may
        // cut close round a part, and its outline is judged just beyond.
        let surroundings;
        let evidence = if constraint.is_some() {
            surroundings = self.surroundings(points);
            &surroundings[..]
        } else {
            points
        };
        let estimate = locate::locate_until(
            self.model,
            points,
            evidence,
            self.sensor,
            prior,
            &self.params,
            self.stop,
        )
        .ok_or(Cancelled)?;
        self.out.estimate_ms += estimate.estimate_ms;
        self.out.refine_ms += estimate.refine_ms;
        self.out.points_searched += points.len();
        for d in estimate.detections {
            let at = Point3::from(d.world_from_object.translation.vector);
            if self.targets.iter().any(|t| in_target(t, &at)) {
                self.out.dropped_target += 1;
                continue;
            }
            // A constraint's crop has its own stable-pose rule (the filter);
            // the full scene has the resting rule.
            if constraint.is_none()
                && self
                    .resting
                    .is_some_and(|r| r.breaks(self.model, &d.world_from_object, points))
            {
                self.out.dropped_stable_pose += 1;
                continue;
            }
            match (self.filter)(&d.world_from_object, constraint) {
                Verdict::Keep(stable_pose) => self.out.detections.push(LocatedPart {
                    world_from_object: d.world_from_object,
                    score: d.score,
                    stable_pose,
                    constraint_id: constraint.map(|c| c.id.clone()),
                    yaw_observable: d.yaw_observable,
                }),
                Verdict::OutsideStablePoses => self.out.dropped_stable_pose += 1,
                Verdict::Blacklisted => self.out.dropped_blacklist += 1,
                // Another region's part (or the fallback's) seen at the edge.
                Verdict::OutsideRegion => {}
            }
        }
        Ok(())
    }
}

/// A stretch of a belt's crop is this many part diameters long…
const STRETCH_DIAMETERS: f32 = 3.0;
/// …and overlaps the next by this many, so that a part (at most a diameter
/// along the belt) lies whole in one of them.
const STRETCH_OVERLAP_DIAMETERS: f32 = 1.0;
/// A point stands on the support when it is higher above it than this share
/// of the part's height in its stable pose.
const STANDING_HEIGHT_SHARE: f32 = 0.5;

/// The first part to pick (max_instances 1) on a belt whose crop is more
/// than a stretch long, with the structured prior's stable pose and support:
/// the crop's points in stretches along the belt, [`STRETCH_DIAMETERS`] long,
/// overlapping by [`STRETCH_OVERLAP_DIAMETERS`], those with the most points
/// standing above the support (higher than [`STANDING_HEIGHT_SHARE`] of the
/// part's height) first, and none that has no such point. Each is searched
/// alone until one gives a detection, and the whole crop after them: a
/// part is found in the stretch that shows it, at a fraction of the cost
/// of the whole crop. Empty otherwise.
///
/// Each point's position along the belt and whether it stands are found
/// once; a stretch's points are copied out only when it is searched (the
/// first one usually gives the part).
fn stretches<'a>(
    model: &PreparedModel,
    points: &'a [[f32; 3]],
    constraint: &Constraint,
    prior: &Prior,
) -> Stretches<'a> {
    let none = Stretches {
        points,
        along: Vec::new(),
        bounds: Vec::new().into_iter(),
    };
    let (Geometry::Belt(belt), Some(stable), Some(support)) = (
        &constraint.geometry,
        prior.stable.as_ref(),
        prior.support.as_ref(),
    ) else {
        return none;
    };
    let d = model.diameter();
    let (length, step) = (
        STRETCH_DIAMETERS * d,
        (STRETCH_DIAMETERS - STRETCH_OVERLAP_DIAMETERS) * d,
    );
    let dir = belt.direction.into_inner().cast::<f32>();
    let o = belt.point.cast::<f32>();
    let along: Vec<f32> = points
        .iter()
        .map(|p| dir.x * (p[0] - o.x) + dir.y * (p[1] - o.y) + dir.z * (p[2] - o.z))
        .collect();
    let (lo, hi) = along
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &t| {
            (lo.min(t), hi.max(t))
        });
    let long = hi - lo > length + step && step > 0.0;
    if !long {
        return none;
    }
    let u = stable.axis_in_object.into_inner();
    let (bottom, top) = model
        .surface()
        .iter()
        .map(|p| u.dot(&nalgebra::Vector3::from(*p)))
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), h| {
            (lo.min(h), hi.max(h))
        });
    let standing = STANDING_HEIGHT_SHARE * (top - bottom);
    let n = support.normal.into_inner();
    let stands: Vec<bool> = points
        .iter()
        .map(|p| {
            n.x * (p[0] - support.point.x)
                + n.y * (p[1] - support.point.y)
                + n.z * (p[2] - support.point.z)
                > standing
        })
        .collect();
    let count = ((hi - lo - length) / step).ceil().max(0.0) as usize + 1;
    let mut found: Vec<(usize, usize, f32, f32)> = (0..count)
        .map(|k| {
            let start = lo + k as f32 * step;
            let end = if k + 1 == count { hi } else { start + length };
            // Counted without branches over the whole crop: a handful of
            // stretches, each a vectorised pass.
            let (total, standing) =
                along
                    .iter()
                    .zip(&stands)
                    .fold((0usize, 0usize), |(total, standing), (t, &up)| {
                        let inside = (start..=end).contains(t);
                        (
                            total + usize::from(inside),
                            standing + usize::from(inside & up),
                        )
                    });
            (standing, total, start, end)
        })
        .enumerate()
        .filter(|(_, (standing, total, ..))| *standing > 0 && *total >= MIN_REGION_POINTS)
        .map(|(k, (standing, _, start, end))| (standing, k, start, end))
        .collect();
    // Most standing points first; equal ones in order along the belt.
    found.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    Stretches {
        points,
        along,
        bounds: found
            .into_iter()
            .map(|(.., start, end)| (start, end))
            .collect::<Vec<_>>()
            .into_iter(),
    }
}

/// The stretches of [`stretches`], in search order, each copied out of the
/// crop when asked for.
struct Stretches<'a> {
    points: &'a [[f32; 3]],
    /// Each point's position along the belt.
    along: Vec<f32>,
    /// Each stretch's `start..=end` along the belt, those not yet given.
    bounds: std::vec::IntoIter<(f32, f32)>,
}

impl Iterator for Stretches<'_> {
    type Item = Vec<[f32; 3]>;

    fn next(&mut self) -> Option<Vec<[f32; 3]>> {
        let (start, end) = self.bounds.next()?;
        Some(
            self.points
                .iter()
                .zip(&self.along)
                .filter(|(_, t)| (start..=end).contains(*t))
                .map(|(p, _)| *p)
                .collect(),
        )
    }
}

/// Keeps the best-scoring detection of each instance, best first.
fn suppress_duplicates(
    parts: &mut Vec<LocatedPart>,
    diameter: f64,
    centroid: nalgebra::Vector3<f32>,
) {
    parts.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<LocatedPart> = Vec::with_capacity(parts.len());
    // Centres, not mesh origins: a mesh whose origin is at one end (a pin)
    // has its flipped twin a diameter away from it.
    let centre = |p: &LocatedPart| p.world_from_object * Point3::from(centroid.cast::<f64>());
    for p in parts.drain(..) {
        let c = centre(&p);
        if kept
            .iter()
            .all(|k| (centre(k) - c).norm() >= SAME_INSTANCE * diameter)
        {
            kept.push(p);
        }
    }
    *parts = kept;
}

/// The margin of a learned ε beyond the members' spread and the part's
/// radius, metres.
pub const EPSILON_MARGIN: f64 = 0.01;
/// Bounds of a learned ε, metres.
pub const MIN_LEARNED_EPSILON: f64 = 0.02;
pub const MAX_LEARNED_EPSILON: f64 = crate::constraints::DEFAULT_EPSILON;

/// The part's radius about its origin: the farthest model surface point,
/// metres.
#[must_use]
pub fn part_radius(model: &PreparedModel) -> f64 {
    model
        .surface()
        .iter()
        .map(|p| {
            f64::from(p[0])
                .hypot(f64::from(p[1]))
                .hypot(f64::from(p[2]))
        })
        .fold(0.0, f64::max)
}

/// ε learned for a constraint's crop (issue 14.5): the members' spread
/// across it (2σ, σ its RMS residual), plus the part's radius r about its
/// origin, plus [`EPSILON_MARGIN`], rounded up to the millimetre (so a
/// residual moving by less does not rebuild the segmenter) and bounded to
/// [[`MIN_LEARNED_EPSILON`], max(r + margin, the constraint's own ε)]:
///
/// ε = clamp(⌈2σ + r + 0.01 m⌉₁ₘₘ, 0.02 m, max(r + 0.01 m, ε₀)).
///
/// Every kind is bounded by its extent grown by ε, so a part whose origin
/// lies at an end of the extent (the last pick on a belt) is inside the
/// crop out to r + margin: it is not cut.
#[must_use]
pub fn learned_epsilon(constraint: &Constraint, part_radius: f64) -> f64 {
    let raw = 2.0 * constraint.rms_residual + part_radius + EPSILON_MARGIN;
    let hi = (part_radius + EPSILON_MARGIN).max(constraint.epsilon.min(MAX_LEARNED_EPSILON));
    ((raw * 1e3).ceil() / 1e3).clamp(MIN_LEARNED_EPSILON, hi.max(MIN_LEARNED_EPSILON))
}

/// What a locate asks for: the mode, how many instances, and what for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LocateAsk {
    pub mode: LocateMode,
    /// At most this many detections (at least 1).
    pub max_instances: usize,
    pub purpose: LocatePurpose,
    /// The parts rest on supports: the [`RestingRule`] applies on the full
    /// scene.
    pub resting: bool,
}

/// The order regions are searched in for the first part (max_instances 1):
/// the most recently supported constraint first, then the best supported,
/// then as listed.
fn by_prior(a: &Constraint, b: &Constraint) -> std::cmp::Ordering {
    b.last_seen
        .cmp(&a.last_seen)
        .then(b.support.cmp(&a.support))
}

/// Segment-and-locate on one cloud. `constraints` are the object type's
/// active constraints and `segmenter` is prepared from them (the engine
/// keeps it between calls); `prior` says what each one's crop is known to hold
/// ([`structured_prior`], or [`Prior::NONE`]), and with `None` what the
/// full scene is (the part's [`resting_axes`]); `filter` applies the
/// stable-pose and blacklist rules to each detection, given the constraint
/// whose crop it came from (`None` on the full scene), and `resting`, when
/// given, the [`RestingRule`] to full-scene detections. `stop` is asked
/// between the stages; once it says so the search ends with [`Cancelled`].
///
/// [`LocatePurpose::Pick`] searches only the crops of source constraints
/// and drops detections in target regions. With `max_instances` 1 the crops
/// are searched in order of prior ([`by_prior`]) and the search stops at the
/// first region that gives a detection.
#[allow(clippy::too_many_arguments)]
pub fn segment_and_locate(
    model: &PreparedModel,
    constraints: &[Constraint],
    segmenter: &Segmenter,
    cloud: &CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    ask: LocateAsk,
    prior: &dyn Fn(Option<&Constraint>) -> Prior,
    filter: &dyn Fn(&Isometry3<f64>, Option<&Constraint>) -> Verdict,
    resting: Option<RestingRule<'_>>,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<LocateOutcome, Cancelled> {
    let LocateAsk {
        mode,
        max_instances,
        purpose,
        resting: _,
    } = ask;
    let pick = purpose == LocatePurpose::Pick;
    let searched = |c: &Constraint| !pick || c.role == Role::Source;
    let started = Instant::now();
    let t = world_from_sensor.translation.vector;
    let mut search = Search {
        model,
        cloud,
        world_from_sensor,
        stop,
        sensor: Point3::new(t.x as f32, t.y as f32, t.z as f32),
        params: LocateParams {
            max_instances: max_instances.max(1) * 2,
            ..LocateParams::default()
        },
        filter,
        resting,
        targets: if pick {
            constraints
                .iter()
                .filter(|c| c.role == Role::Target)
                .collect()
        } else {
            Vec::new()
        },
        around: crate::segment::Around::default(),
        out: LocateOutcome::nothing_yet(cloud.len()),
    };
    let use_crops = mode != LocateMode::FullScene && constraints.iter().any(searched);
    if use_crops {
        search.search_crops(segmenter, constraints, &searched, max_instances <= 1, prior)?;
        search.out.path = LocatePath::Constraint;
    } else if mode == LocateMode::ConstraintsOnly {
        search.out.path = LocatePath::Constraint;
    }
    if search.out.detections.is_empty() && mode != LocateMode::ConstraintsOnly {
        let world = cloud::to_world(cloud, world_from_sensor);
        if stop() {
            return Err(Cancelled);
        }
        search.run(&world.points, None, &prior(None))?;
        search.out.path = if use_crops {
            LocatePath::Fallback
        } else {
            LocatePath::FullScene
        };
    }
    let mut out = search.out;
    suppress_duplicates(
        &mut out.detections,
        f64::from(model.diameter()),
        nalgebra::Vector3::from(model.centroid),
    );
    out.detections.truncate(max_instances.max(1));
    out.total_ms = started.elapsed().as_secs_f64() * 1e3;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};

    use super::*;
    use crate::constraints::{BeltConstraint, Provenance};
    use crate::events::{ObjectType, Timestamp};
    use crate::locate::ModelParams;

    /// A cone 60 mm across and 60 mm high (base at z = 0 in its frame), and
    /// its predicted stable poses: on its base, or on its side.
    fn cone() -> (PreparedModel, PredictedStablePoses) {
        let mesh = crate::mesh::shapes::cone(0.03, 0.06, 48);
        let model =
            PreparedModel::prepare(&mesh.vertices, &mesh.triangles, &ModelParams::default())
                .expect("a cone prepares");
        let (predicted, _) = crate::model_registry::predict(&mesh, &model);
        (model, predicted)
    }

    /// A level table top at z = 0, 0.4 m square, points every 4 mm.
    fn table() -> Vec<[f32; 3]> {
        (-50..=50)
            .flat_map(|i| (-50..=50).map(move |j| [i as f32 * 0.004, j as f32 * 0.004, 0.0]))
            .collect()
    }

    #[test]
    fn the_resting_rule_drops_a_part_on_its_tip_on_a_table_and_nothing_else() {
        let (model, predicted) = cone();
        let rule = RestingRule {
            poses: &predicted,
            up: Vector3::z_axis(),
            tolerance: RESTING_TOLERANCE_DEG.to_radians(),
        };
        let table = table();
        // Upright on its base, turned: a stable pose.
        let upright = Isometry3::new(Vector3::new(0.05, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.7));
        assert!(!rule.breaks(&model, &upright, &table));
        // Balanced on its tip, the apex on the table: resting, in no stable pose.
        let on_tip = Isometry3::new(
            Vector3::new(0.05, 0.0, 0.06),
            Vector3::new(std::f64::consts::PI, 0.0, 0.0),
        );
        assert!(rule.breaks(&model, &on_tip, &table));
        // The same pose with nothing at its tip's height around it (held
        // up by other parts in a pile): it does not rest on a support.
        let lifted = Isometry3::translation(0.0, 0.0, 0.05) * on_tip;
        assert!(!rule.breaks(&model, &lifted, &table));
    }

    /// A 60 × 60 × 40 mm box whose origin is at its centre.
    fn box_model() -> PreparedModel {
        let (v, t) = crate::locate::tests::box_mesh([-0.03, -0.03, -0.02], [0.03, 0.03, 0.02]);
        PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("a box prepares")
    }

    fn belt(direction: Vector3<f64>) -> Constraint {
        Constraint {
            id: ConstraintId("belt".into()),
            object_type: ObjectType::try_new("box").expect("a valid type"),
            geometry: Geometry::Belt(BeltConstraint {
                point: Point3::new(0.2, 0.1, 0.5),
                direction: nalgebra::Unit::new_normalize(direction),
                t_min: -0.3,
                t_max: 0.3,
            }),
            stable_pose: Some(StablePoseId(0)),
            epsilon: 0.1,
            support: 5,
            first_seen: Timestamp::now(),
            last_seen: Timestamp::now(),
            origin: Provenance::Learned,
            rms_residual: 0.001,
            retired: false,
            role: crate::constraints::Role::Source,
        }
    }

    fn stable(axis_in_object: Vector3<f64>) -> StablePose {
        StablePose {
            id: StablePoseId(0),
            axis_in_object: nalgebra::Unit::new_normalize(axis_in_object),
            support_normal: Vector3::z_axis(),
            normal_estimated: false,
            count: 5,
            spread: 0.0,
            example: Isometry3::identity(),
        }
    }

    #[test]
    fn a_level_belt_predicts_the_plane_under_the_parts() {
        let model = box_model();
        // Resting on its 60 × 60 face: the lowest point is 20 mm below the
        // origin; on its side (u = x), 30 mm.
        for (u, depth) in [(Vector3::z(), 0.02f32), (Vector3::x(), 0.03)] {
            let prior = structured_prior(&model, &belt(Vector3::x()), &stable(u));
            let plane = prior.support.expect("a level belt has a support plane");
            assert!(
                (plane.point.z - (0.5 - depth)).abs() < 0.002,
                "u {u:?}: support at {}",
                plane.point.z
            );
            assert!((plane.normal.z - 1.0).abs() < 1e-6);
            let up = prior.stable.expect("the stable pose is known");
            assert!((up.axis_in_object.into_inner() - u.cast::<f32>()).norm() < 1e-6);
            assert_eq!(prior.support_band, SUPPORT_BAND);
        }
    }

    /// A long belt crop is cut into overlapping stretches along the belt;
    /// the one holding a standing part whole comes first, and one with no
    /// standing point, or a crop no longer than two stretches, gives none.
    #[test]
    fn the_first_part_is_searched_in_the_stretch_that_shows_it() {
        let model = box_model();
        let d = model.diameter();
        let c = belt(Vector3::x());
        let prior = structured_prior(&model, &c, &stable(Vector3::z()));
        // The support under the belt (20 mm below the origins, 0.48 m), from
        // x = −0.1 to 0.5, and a box's top 40 mm above it at x 0.32–0.38.
        let mut points: Vec<[f32; 3]> = (0..=120)
            .flat_map(|i| {
                (0..5).map(move |j| [-0.1 + 0.005 * i as f32, 0.09 + 0.005 * j as f32, 0.48])
            })
            .collect();
        let part: Vec<[f32; 3]> = (0..=12)
            .flat_map(|i| {
                (0..=12).map(move |j| [0.32 + 0.005 * i as f32, 0.07 + 0.005 * j as f32, 0.52])
            })
            .collect();
        points.extend(&part);
        let found: Vec<Vec<[f32; 3]>> = stretches(&model, &points, &c, &prior).collect();
        assert_eq!(found.len(), 2, "the stretch at the far end has no part");
        for p in &part {
            assert!(
                found[0].contains(p),
                "the first stretch holds the part whole"
            );
        }
        for stretch in &found {
            let (lo, hi) = stretch
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                    (lo.min(p[0]), hi.max(p[0]))
                });
            assert!(hi - lo <= STRETCH_DIAMETERS * d + 1e-4, "{lo}..{hi}");
        }
        // Short: one stretch and a bit.
        let short: Vec<[f32; 3]> = points.iter().filter(|p| p[0] >= 0.1).copied().collect();
        assert!(stretches(&model, &short, &c, &prior).next().is_none());
        // Without the structured prior's support: no stretches.
        let loose = Prior {
            support: None,
            ..prior
        };
        assert!(stretches(&model, &points, &c, &loose).next().is_none());
    }

    #[test]
    fn a_learned_epsilon_keeps_a_part_at_the_belts_end_whole_and_is_bounded() {
        let model = box_model();
        let r = part_radius(&model);
        // The box's corner: √(0.03² + 0.03² + 0.02²).
        assert!((r - 0.0469).abs() < 0.002, "{r}");
        let mut c = belt(Vector3::x());
        c.epsilon = 0.12;
        c.rms_residual = 0.003;
        let e = learned_epsilon(&c, r);
        assert!(e > r + 0.006 + 0.009 && e < 0.07, "{e}");
        // A part whose origin is at the belt's end (t = t_max), any yaw:
        // every model point is in the crop.
        let Geometry::Belt(b) = &c.geometry else {
            panic!("a belt")
        };
        let end = b.point + b.direction.into_inner() * b.t_max;
        for yaw in [0.0, 0.7, 1.9] {
            let pose = Isometry3::from_parts(
                nalgebra::Translation3::from(end.coords),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            );
            for p in model.surface() {
                let p = pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                assert!(c.geometry.distance(&p) < e, "yaw {yaw}: cut at {p:?}");
            }
        }
        // Bounded: a scattered constraint does not crop more than its ε.
        c.rms_residual = 0.2;
        assert_eq!(learned_epsilon(&c, r), 0.12);
        c.rms_residual = 0.0;
        assert!(learned_epsilon(&c, 0.001) >= MIN_LEARNED_EPSILON);
    }

    #[test]
    fn a_tilted_belt_keeps_the_stable_pose_but_no_plane() {
        let model = box_model();
        // Rising 10 cm over its 60 cm: not level in the support normal.
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -10f64.to_radians());
        let prior = structured_prior(&model, &belt(tilt * Vector3::x()), &stable(Vector3::z()));
        assert!(prior.support.is_none(), "{:?}", prior.support);
        assert!(prior.stable.is_some());
    }
}
