//! Segment-and-locate (paper IV, Fig. 4): crop the cloud to the object type's
//! constraints, estimate poses in each crop, filter by stable pose and
//! blacklist, and fall back to the full scene when the crops give nothing.

use std::time::Instant;

use nalgebra::{Isometry3, Point3};

use crate::cloud::{self, CloudView};
use crate::constraints::{Constraint, ConstraintId, Geometry};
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
    }
}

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

/// What a Locate call asks for, beside the cloud.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LocateOptions {
    pub mode: LocateMode,
    /// At most this many detections, best first.
    pub max_instances: usize,
    /// The parts rest on supports: the [`RestingRule`] applies on the full
    /// scene.
    pub resting: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocateMode {
    /// Crops first, the full scene when they give nothing.
    Auto,
    FullScene,
    ConstraintsOnly,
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
    pub points_searched: usize,
    pub dropped_stable_pose: u32,
    pub dropped_blacklist: u32,
}

/// The caller gave up (its client went away or its deadline passed) and the
/// search stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("the locate was stopped: the client went away or its deadline passed")]
pub struct Cancelled;

struct Search<'a> {
    model: &'a PreparedModel,
    stop: &'a (dyn Fn() -> bool + Sync),
    sensor: Point3<f32>,
    params: LocateParams,
    filter: &'a dyn Fn(&Isometry3<f64>, Option<&Constraint>) -> Verdict,
    resting: Option<RestingRule<'a>>,
    out: LocateOutcome,
}

impl Search<'_> {
    fn run(
        &mut self,
        points: &[[f32; 3]],
        constraint: Option<&Constraint>,
        prior: &Prior,
    ) -> Result<(), Cancelled> {
        let estimate = locate::locate_until(
            self.model,
            points,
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
            }
        }
        Ok(())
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

/// Segment-and-locate on one cloud. `constraints` are the object type's
/// active constraints and `segmenter` is prepared from them (the engine
/// keeps it between calls); `prior` says what each one's crop is known to hold
/// ([`structured_prior`], or [`Prior::NONE`]); `filter` applies the
/// stable-pose and blacklist rules to each detection, given the constraint
/// whose crop it came from (`None` on the full scene), and `resting`, when
/// given, the [`RestingRule`] to full-scene detections. `stop` is asked
/// between the stages; once it says so the search ends with [`Cancelled`].
#[allow(clippy::too_many_arguments)]
pub fn segment_and_locate(
    model: &PreparedModel,
    constraints: &[Constraint],
    segmenter: &Segmenter,
    cloud: &CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    mode: LocateMode,
    max_instances: usize,
    prior: &dyn Fn(&Constraint) -> Prior,
    filter: &dyn Fn(&Isometry3<f64>, Option<&Constraint>) -> Verdict,
    resting: Option<RestingRule<'_>>,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<LocateOutcome, Cancelled> {
    let started = Instant::now();
    let t = world_from_sensor.translation.vector;
    let mut search = Search {
        model,
        stop,
        sensor: Point3::new(t.x as f32, t.y as f32, t.z as f32),
        params: LocateParams {
            max_instances: max_instances.max(1) * 2,
            ..LocateParams::default()
        },
        filter,
        resting,
        out: LocateOutcome {
            detections: Vec::new(),
            path: LocatePath::FullScene,
            segment_ms: 0.0,
            estimate_ms: 0.0,
            refine_ms: 0.0,
            total_ms: 0.0,
            points_in: cloud.len(),
            points_searched: 0,
            dropped_stable_pose: 0,
            dropped_blacklist: 0,
        },
    };
    let use_crops = mode != LocateMode::FullScene && !constraints.is_empty();
    if use_crops {
        let t0 = Instant::now();
        let segmentation = segmenter.segment(cloud, world_from_sensor);
        search.out.segment_ms = t0.elapsed().as_secs_f64() * 1e3;
        for region in &segmentation.regions {
            let constraint = constraints.iter().find(|c| c.id == region.constraint_id);
            if region.points.len() >= MIN_REGION_POINTS {
                let known = constraint.map_or(Prior::NONE, prior);
                search.run(&region.points, constraint, &known)?;
            }
        }
        search.out.path = LocatePath::Constraint;
    } else if mode == LocateMode::ConstraintsOnly {
        search.out.path = LocatePath::Constraint;
    }
    if search.out.detections.is_empty() && mode != LocateMode::ConstraintsOnly {
        let world = cloud::to_world(cloud, world_from_sensor);
        if stop() {
            return Err(Cancelled);
        }
        search.run(&world.points, None, &Prior::NONE)?;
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
    use crate::constraints::{BeltConstraint, Origin};
    use crate::events::{ObjectType, Timestamp};
    use crate::locate::ModelParams;

    /// A cone 60 mm across and 60 mm high (base at z = 0 in its frame), and
    /// its predicted stable poses: on its base, or on its side.
    fn cone() -> (PreparedModel, PredictedStablePoses) {
        let mesh = crate::mesh::shapes::cone(0.03, 0.06, 48);
        let model =
            PreparedModel::prepare(&mesh.vertices, &mesh.triangles, &ModelParams::default())
                .expect("a cone prepares");
        let (predicted, _) = crate::models::predict(&mesh, &model);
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
            origin: Origin::Learned,
            rms_residual: 0.001,
            retired: false,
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
