//! Segment-and-locate (paper IV, Fig. 4): crop the cloud to the object type's
//! constraints, estimate poses in each crop, filter by stable pose and
//! blacklist, and fall back to the full scene when the crops give nothing.

use std::time::Instant;

use nalgebra::{Isometry3, Point3};

use crate::cloud::{self, CloudView};
use crate::constraints::{Constraint, ConstraintId};
use crate::locate::{self, LocateParams, PreparedModel};
use crate::segment::Segmenter;
use crate::stable_pose::StablePoseId;

/// Regions with fewer points than this are not searched: no part fits.
pub const MIN_REGION_POINTS: usize = 30;
/// Detections whose centres are closer than this fraction of the diameter
/// are one instance (found in two overlapping crops).
const SAME_INSTANCE: f64 = 0.5;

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

struct Search<'a> {
    model: &'a PreparedModel,
    sensor: Point3<f32>,
    params: LocateParams,
    filter: &'a dyn Fn(&Isometry3<f64>, Option<&Constraint>) -> Verdict,
    out: LocateOutcome,
}

impl Search<'_> {
    fn run(&mut self, points: &[[f32; 3]], constraint: Option<&Constraint>) {
        let estimate = locate::locate(self.model, points, self.sensor, None, &self.params);
        self.out.estimate_ms += estimate.estimate_ms;
        self.out.refine_ms += estimate.refine_ms;
        self.out.points_searched += points.len();
        for d in estimate.detections {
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
    }
}

/// Keeps the best-scoring detection of each instance, best first.
fn suppress_duplicates(parts: &mut Vec<LocatedPart>, diameter: f64) {
    parts.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<LocatedPart> = Vec::with_capacity(parts.len());
    for p in parts.drain(..) {
        let c = p.world_from_object.translation.vector;
        if kept.iter().all(|k| {
            (k.world_from_object.translation.vector - c).norm() >= SAME_INSTANCE * diameter
        }) {
            kept.push(p);
        }
    }
    *parts = kept;
}

/// Segment-and-locate on one cloud. `constraints` are the object type's
/// active constraints; `filter` applies the stable-pose and blacklist rules
/// to each detection, given the constraint whose crop it came from (`None`
/// on the full scene).
pub fn segment_and_locate(
    model: &PreparedModel,
    constraints: &[Constraint],
    cloud: &CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    mode: LocateMode,
    max_instances: usize,
    filter: &dyn Fn(&Isometry3<f64>, Option<&Constraint>) -> Verdict,
) -> LocateOutcome {
    let started = Instant::now();
    let t = world_from_sensor.translation.vector;
    let mut search = Search {
        model,
        sensor: Point3::new(t.x as f32, t.y as f32, t.z as f32),
        params: LocateParams {
            max_instances: max_instances.max(1) * 2,
            ..LocateParams::default()
        },
        filter,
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
        let segmentation = Segmenter::new(constraints).segment(cloud, world_from_sensor);
        search.out.segment_ms = t0.elapsed().as_secs_f64() * 1e3;
        for region in &segmentation.regions {
            let constraint = constraints.iter().find(|c| c.id == region.constraint_id);
            if region.points.len() >= MIN_REGION_POINTS {
                search.run(&region.points, constraint);
            }
        }
        search.out.path = LocatePath::Constraint;
    } else if mode == LocateMode::ConstraintsOnly {
        search.out.path = LocatePath::Constraint;
    }
    if search.out.detections.is_empty() && mode != LocateMode::ConstraintsOnly {
        let world = cloud::to_world(cloud, world_from_sensor);
        search.run(&world.points, None);
        search.out.path = if use_crops {
            LocatePath::Fallback
        } else {
            LocatePath::FullScene
        };
    }
    let mut out = search.out;
    suppress_duplicates(&mut out.detections, f64::from(model.diameter()));
    out.detections.truncate(max_instances.max(1));
    out.total_ms = started.elapsed().as_secs_f64() * 1e3;
    out
}
