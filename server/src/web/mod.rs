//! The live web view (`--http-listen`): one HTML page with its JS and SVG,
//! embedded in the binary, and the JSON it polls. It shows, per object type,
//! the constraints from above (extents, ε regions, roles, fixture slots in
//! fill order with occupancy), the stable poses and the last events; and the
//! last Locate calls, with a top view of the newest one's cloud.
//!
//! This module reads the [`Engine`]; [`http`] serves it. The JSON is built
//! here from domain types, with top-view outlines (world x, y) computed so
//! the page only draws.

pub mod http;
pub mod recent;

use std::collections::BTreeMap;

use serde::Serialize;

use crate::constraints::{Constraint, Geometry, Provenance};
use crate::engine::Engine;
use crate::events::ObjectType;

/// Dots per object type: its newest events, read from the type's index
/// (so a type recorded long ago, before many events of others, has its dots
/// too, and the page costs this many reads a type however large the store).
pub const EVENTS_PER_TYPE: usize = 300;

/// The page: HTML, CSS and JS in one file, no build step.
pub const PAGE: &str = include_str!("page.html");

#[derive(Debug, Serialize)]
pub struct Slot {
    /// Position in the order the fixture fills (0 first).
    pub order: usize,
    pub n: i32,
    pub m: i32,
    pub x: f64,
    pub y: f64,
    pub occupied: bool,
}

#[derive(Debug, Serialize)]
pub struct ConstraintView {
    pub id: String,
    pub kind: &'static str,
    /// "learned", "declared" or "provisional" (a region from one event).
    pub origin: &'static str,
    pub role: &'static str,
    /// ε as stored (ListConstraints).
    pub epsilon: f64,
    /// ε the crop uses (learned from the part for a learned constraint).
    pub crop_epsilon: f64,
    pub support: u64,
    pub stable_pose: Option<u32>,
    pub rms_residual: f64,
    /// Height of the extent (mean z), metres.
    pub z: f64,
    /// The extent from above: world (x, y), metres; one point for a point
    /// constraint, two ends for a belt, four corners for a table or fixture.
    pub outline: Vec<[f64; 2]>,
    pub closed: bool,
    /// A fixture's slots, in fill order.
    pub slots: Vec<Slot>,
}

#[derive(Debug, Serialize)]
pub struct LearnedPose {
    pub id: u32,
    pub count: u64,
    pub axis_in_object: [f64; 3],
    pub spread_deg: f64,
}

#[derive(Debug, Serialize)]
pub struct PredictedPose {
    pub index: usize,
    pub probability: f64,
    pub axis_in_object: [f64; 3],
}

#[derive(Debug, Serialize)]
pub struct EventDot {
    pub id: u64,
    pub action: &'static str,
    pub x: f64,
    pub y: f64,
}

#[derive(Debug, Serialize)]
pub struct TypeView {
    pub object_type: String,
    pub epsilon: f64,
    pub has_model: bool,
    pub constraints: Vec<ConstraintView>,
    pub learned_poses: Vec<LearnedPose>,
    pub predicted_poses: Vec<PredictedPose>,
    /// The type's newest [`EVENTS_PER_TYPE`] events, oldest first.
    pub events: Vec<EventDot>,
}

#[derive(Debug, Serialize)]
pub struct State {
    pub version: &'static str,
    pub events_stored: u64,
    pub last_event_id: u64,
    pub types: Vec<TypeView>,
    pub locates: Vec<recent::LocateSummary>,
    /// The [`recent::Picture::seq`] of the picture `/api/picture` gives.
    pub picture_seq: Option<u64>,
}

fn xy(p: &nalgebra::Point3<f64>) -> [f64; 2] {
    [p.x, p.y]
}

fn constraint_view(c: &Constraint, crop_epsilon: f64) -> ConstraintView {
    let (corners, closed, slots): (Vec<nalgebra::Point3<f64>>, bool, Vec<Slot>) = match &c.geometry
    {
        Geometry::Point(p) => (vec![p.center], false, Vec::new()),
        Geometry::Belt(b) => (
            vec![
                b.point + b.direction.into_inner() * b.t_min,
                b.point + b.direction.into_inner() * b.t_max,
            ],
            false,
            Vec::new(),
        ),
        Geometry::Table(t) => (
            [
                (t.u_min, t.w_min),
                (t.u_max, t.w_min),
                (t.u_max, t.w_max),
                (t.u_min, t.w_max),
            ]
            .into_iter()
            .map(|(a, b)| t.point + t.axis_u.into_inner() * a + t.axis_w.into_inner() * b)
            .collect(),
            true,
            Vec::new(),
        ),
        Geometry::Fixture(f) => {
            let mut slots: Vec<Slot> = f
                .fill_order()
                .into_iter()
                .enumerate()
                .filter_map(|(order, i)| {
                    let s = f.slots.get(i)?;
                    let p = f.node(s.n, s.m);
                    Some(Slot {
                        order,
                        n: s.n,
                        m: s.m,
                        x: p.x,
                        y: p.y,
                        occupied: s.occupied,
                    })
                })
                .collect();
            slots.sort_by_key(|s| s.order);
            (
                vec![
                    f.node(f.n_min, f.m_min),
                    f.node(f.n_max, f.m_min),
                    f.node(f.n_max, f.m_max),
                    f.node(f.n_min, f.m_max),
                ],
                true,
                slots,
            )
        }
    };
    let z = corners.iter().map(|p| p.z).sum::<f64>() / corners.len().max(1) as f64;
    ConstraintView {
        id: c.id.0.clone(),
        kind: c.kind().as_str(),
        origin: match c.origin {
            Provenance::Learned => "learned",
            Provenance::Declared => "declared",
        },
        role: c.role.as_str(),
        epsilon: c.epsilon,
        crop_epsilon,
        support: c.support,
        stable_pose: c.stable_pose.map(|s| s.0),
        rms_residual: c.rms_residual,
        z,
        outline: corners.iter().map(xy).collect(),
        closed,
        slots,
    }
}

/// Everything the page shows but the picture.
pub fn state(engine: &Engine) -> Result<State, crate::engine::EngineError> {
    let recent = engine.recent_locates();
    let (mut types, last_event_id) = type_views(engine)?;
    for (t, view) in &mut types {
        view.constraints = constraint_views(engine, t)?;
        if let Some(model) = engine.predicted_stable_poses(t) {
            view.predicted_poses = model
                .predicted
                .poses()
                .iter()
                .enumerate()
                .map(|(index, p)| PredictedPose {
                    index,
                    probability: p.probability,
                    axis_in_object: p.axis_in_object.into_inner().into(),
                })
                .collect();
        }
    }
    add_recent_events(engine, &mut types)?;
    Ok(State {
        version: env!("CARGO_PKG_VERSION"),
        events_stored: engine.event_count(),
        last_event_id,
        types: types.into_values().collect(),
        locates: recent.summaries(),
        picture_seq: recent.picture().map(|p| p.seq),
    })
}

/// A view per type the learner knows (with its learned poses) or a model
/// is registered for, and the last event's id.
fn type_views(
    engine: &Engine,
) -> Result<(BTreeMap<ObjectType, TypeView>, u64), crate::engine::EngineError> {
    let learner = engine.learner()?;
    let last_event_id = learner.last_event_id().map_or(0, |id| id.0);
    let mut types: BTreeMap<ObjectType, TypeView> = BTreeMap::new();
    let empty = |t: &ObjectType, epsilon: f64| TypeView {
        object_type: t.as_str().to_owned(),
        epsilon,
        has_model: false,
        constraints: Vec::new(),
        learned_poses: Vec::new(),
        predicted_poses: Vec::new(),
        events: Vec::new(),
    };
    for t in learner.object_types() {
        let mut view = empty(t, learner.epsilon(t));
        view.learned_poses = learner
            .stable_poses(t)
            .iter()
            .map(|p| LearnedPose {
                id: p.id.0,
                count: p.count,
                axis_in_object: p.axis_in_object.into_inner().into(),
                spread_deg: p.spread.to_degrees(),
            })
            .collect();
        types.insert(t.clone(), view);
    }
    let default_epsilon = learner.config().default_epsilon;
    drop(learner);
    for m in engine.list_models() {
        let t = m.object_type.clone();
        types
            .entry(t.clone())
            .or_insert_with(|| empty(&t, default_epsilon))
            .has_model = true;
    }
    Ok((types, last_event_id))
}

/// The regions `t`'s crop uses, each with its crop ε and the stored
/// constraint beside it (a provisional region has none).
fn constraint_views(
    engine: &Engine,
    t: &ObjectType,
) -> Result<Vec<ConstraintView>, crate::engine::EngineError> {
    let stored: BTreeMap<String, Constraint> = engine
        .learner()?
        .constraints_of(t)
        .map(|c| (c.id.0.clone(), c.clone()))
        .collect();
    let crop = engine.crop_constraints(t)?;
    Ok(crop
        .iter()
        .map(|c| {
            let mut v = constraint_view(stored.get(&c.id.0).unwrap_or(c), c.epsilon);
            v.crop_epsilon = c.epsilon;
            if !stored.contains_key(&c.id.0) {
                // A provisional region (Engine::crop_regions).
                v.origin = "provisional";
            }
            v
        })
        .collect())
}

/// The last [`EVENTS_PER_TYPE`] events of each type, oldest first.
fn add_recent_events(
    engine: &Engine,
    types: &mut BTreeMap<ObjectType, TypeView>,
) -> Result<(), crate::engine::EngineError> {
    for (t, view) in types.iter_mut() {
        view.events = engine
            .latest_events(t, EVENTS_PER_TYPE)?
            .iter()
            .map(|e| {
                let p = e.event.world_from_object.translation.vector;
                EventDot {
                    id: e.id.0,
                    action: e.event.action.as_str(),
                    x: p.x,
                    y: p.y,
                }
            })
            .collect();
    }
    Ok(())
}
