//! Where to place next: the next free slot of an object type's target
//! fixture, in the learned fill order, with occupancy from the events or,
//! given a frame, from vision (the paper's future work: use the constraints
//! for placing).

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::constraints::{Constraint, ConstraintId, FixtureConstraint, Geometry, Role};
use crate::stable_pose::StablePose;

/// Points above a slot, in the part's height band, that make it occupied.
pub const MIN_OCCUPIED_POINTS: u32 = 10;
/// How far below the part's bottom (along the support normal) the column
/// of a slot starts for the visibility test, metres.
const BELOW_PART: f64 = 0.03;

/// How a slot's occupancy was decided.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Evidence {
    /// The pose events (the last at the slot was a place: occupied).
    Events,
    /// The frame: points in the part's height band above the slot.
    Vision,
}

/// One slot of the target fixture.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotState {
    /// Index into the fixture's slots.
    pub index: usize,
    pub n: i32,
    pub m: i32,
    /// Where a placed part's origin is (the learned place position).
    pub position: Point3<f64>,
    pub occupied: bool,
    pub evidence: Evidence,
    /// Vision: points in the part's height band above the slot.
    pub points: u32,
}

/// Where to put the next part.
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceSuggestion {
    pub world_from_object: Isometry3<f64>,
    pub constraint_id: ConstraintId,
    pub slot_index: usize,
    /// Every slot, in the learned fill order.
    pub slots: Vec<SlotState>,
}

/// Why there is no suggestion.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PlaceError {
    #[error(
        "object type {0:?} has no target fixture: record places (or declare a fixture with role TARGET)"
    )]
    NoTarget(String),
    #[error("target fixture {constraint_id} has no free slot ({slots} slots, all occupied)")]
    NoFreeSlot {
        constraint_id: ConstraintId,
        slots: usize,
    },
}

/// The part's extent along the support normal and its radius about it,
/// relative to the object's origin, metres: what vision looks for above a
/// slot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PartExtent {
    /// Lowest and highest model point along u = Rᵀn.
    pub low: f64,
    pub high: f64,
    /// Largest distance of a model point from the axis through the origin
    /// along u.
    pub radius: f64,
}

impl PartExtent {
    /// From the model's surface points (object frame) and u, the support
    /// normal in object coordinates.
    #[must_use]
    pub fn of_points(points: &[[f32; 3]], axis_in_object: &Unit<Vector3<f64>>) -> Option<Self> {
        let u = axis_in_object.into_inner();
        let mut out = PartExtent {
            low: f64::INFINITY,
            high: f64::NEG_INFINITY,
            radius: 0.0,
        };
        for p in points {
            let x = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let h = x.dot(&u);
            out.low = out.low.min(h);
            out.high = out.high.max(h);
            out.radius = out.radius.max((x - u * h).norm());
        }
        (out.low <= out.high).then_some(out)
    }
}

/// The target fixture of a type's active constraints: the most recently
/// supported fixture with role [`Role::Target`], then the best supported.
#[must_use]
pub fn target_fixture(constraints: &[Constraint]) -> Option<(&Constraint, &FixtureConstraint)> {
    constraints
        .iter()
        .filter(|c| c.role == Role::Target && !c.retired)
        .filter_map(|c| match &c.geometry {
            Geometry::Fixture(f) => Some((c, f)),
            _ => None,
        })
        .max_by(|a, b| {
            a.0.last_seen
                .cmp(&b.0.last_seen)
                .then(a.0.support.cmp(&b.0.support))
        })
}

/// What vision needs: the frame's world points, the part's extent and the
/// support normal n (world frame).
pub struct Vision<'a> {
    pub points: &'a [[f32; 3]],
    pub part: PartExtent,
    pub support_normal: Unit<Vector3<f64>>,
}

/// Counts per slot: (points in the part's height band, points anywhere in
/// the slot's column). A slot is occupied when the first is at least
/// [`MIN_OCCUPIED_POINTS`]; free when it is not but the column was seen
/// (the plate under an empty slot); unseen (the events decide) otherwise.
fn count_slots(fixture: &FixtureConstraint, vision: &Vision<'_>) -> Vec<(u32, u32)> {
    let n = vision.support_normal.into_inner();
    let span = fixture.span1.norm().min(fixture.span2.norm());
    let radius = vision.part.radius.min(0.45 * span);
    let r2 = radius * radius;
    // The upper half of the part: above a collar or plate the fixture may
    // have around its lower part.
    let band_lo = 0.5 * (vision.part.low + vision.part.high);
    let band_hi = vision.part.high + 0.01;
    let column_lo = vision.part.low - BELOW_PART;
    let nodes: Vec<Point3<f64>> = fixture
        .slots
        .iter()
        .map(|s| fixture.node(s.n, s.m))
        .collect();
    let mut counts = vec![(0u32, 0u32); nodes.len()];
    for p in vision.points {
        let p = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        for (node, count) in nodes.iter().zip(counts.iter_mut()) {
            let d = p - node;
            let h = d.dot(&n);
            if h < column_lo || h > band_hi {
                continue;
            }
            if (d - n * h).norm_squared() < r2 {
                count.1 += 1;
                if h >= band_lo {
                    count.0 += 1;
                }
            }
        }
    }
    counts
}

/// The place orientation: the example pose of the fixture's stable pose
/// (of the most observed one when it is unstructured), identity without
/// stable poses.
fn place_rotation(constraint: &Constraint, stable_poses: &[StablePose]) -> UnitQuaternion<f64> {
    constraint
        .stable_pose
        .and_then(|id| stable_poses.iter().find(|s| s.id == id))
        .or_else(|| stable_poses.iter().max_by_key(|s| s.count))
        .map_or(UnitQuaternion::identity(), |s| s.example.rotation)
}

/// The next place of a type: the first free slot of its target fixture
/// ([`target_fixture`]) in the learned fill order
/// ([`FixtureConstraint::fill_order`]), at the slot's learned position in the
/// learned place orientation. With `vision`, a slot's occupancy is what the
/// frame shows wherever it shows the slot.
pub fn suggest(
    object_type: &str,
    constraints: &[Constraint],
    stable_poses: &[StablePose],
    vision: Option<&Vision<'_>>,
) -> Result<PlaceSuggestion, PlaceError> {
    let (constraint, fixture) =
        target_fixture(constraints).ok_or_else(|| PlaceError::NoTarget(object_type.to_owned()))?;
    let counts = vision.map(|v| count_slots(fixture, v));
    let slots: Vec<SlotState> = fixture
        .fill_order()
        .into_iter()
        .map(|i| {
            let s = &fixture.slots[i];
            let (occupied, evidence, points) = match counts.as_ref().map(|c| c[i]) {
                Some((band, column)) if band >= MIN_OCCUPIED_POINTS || column > band => {
                    (band >= MIN_OCCUPIED_POINTS, Evidence::Vision, band)
                }
                Some((band, _)) => (s.occupied, Evidence::Events, band),
                None => (s.occupied, Evidence::Events, 0),
            };
            SlotState {
                index: i,
                n: s.n,
                m: s.m,
                position: fixture.node(s.n, s.m),
                occupied,
                evidence,
                points,
            }
        })
        .collect();
    let Some(next) = slots.iter().find(|s| !s.occupied) else {
        return Err(PlaceError::NoFreeSlot {
            constraint_id: constraint.id.clone(),
            slots: slots.len(),
        });
    };
    let world_from_object = Isometry3::from_parts(
        Translation3::from(next.position.coords),
        place_rotation(constraint, stable_poses),
    );
    Ok(PlaceSuggestion {
        world_from_object,
        constraint_id: constraint.id.clone(),
        slot_index: next.index,
        slots,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::Provenance;
    use crate::events::{ObjectType, Timestamp};

    fn fixture(role: Role, occupied: &[bool]) -> Constraint {
        let mut f = FixtureConstraint {
            origin: Point3::new(0.0, 0.0, 0.8),
            span1: Vector3::new(0.1, 0.0, 0.0),
            span2: Vector3::new(0.0, 0.1, 0.0),
            n_min: 0,
            n_max: 1,
            m_min: 0,
            m_max: 1,
            slots: Vec::new(),
        };
        f.slots = f.slots_in_range(|_, _| false);
        for (s, &o) in f.slots.iter_mut().zip(occupied) {
            s.occupied = o;
        }
        Constraint {
            id: ConstraintId("cap/fixture-0".into()),
            object_type: ObjectType::try_new("cap").expect("valid type"),
            geometry: Geometry::Fixture(f),
            stable_pose: None,
            epsilon: 0.05,
            support: 4,
            first_seen: Timestamp(0),
            last_seen: Timestamp(0),
            origin: Provenance::Learned,
            rms_residual: 0.0,
            retired: false,
            role,
        }
    }

    /// A 20 mm-high, 20 mm-radius part whose origin is at its bottom.
    const PART: PartExtent = PartExtent {
        low: 0.0,
        high: 0.02,
        radius: 0.02,
    };

    /// A column of points at (x, y), from z0 to z1.
    fn column(x: f64, y: f64, z0: f64, z1: f64) -> Vec<[f32; 3]> {
        (0..20)
            .map(|k| {
                let z = z0 + (z1 - z0) * f64::from(k) / 19.0;
                [x as f32, y as f32, z as f32]
            })
            .collect()
    }

    #[test]
    fn the_first_free_slot_in_fill_order_is_suggested_and_errors_are_typed() {
        let c = fixture(Role::Target, &[true, false, false, true]);
        let s = suggest("cap", std::slice::from_ref(&c), &[], None).expect("a free slot");
        assert_eq!(s.slot_index, 1);
        assert!(
            (s.world_from_object.translation.vector - Vector3::new(0.1, 0.0, 0.8)).norm() < 1e-12
        );
        assert!(s.slots.iter().all(|s| s.evidence == Evidence::Events));
        let full = fixture(Role::Target, &[true; 4]);
        assert!(matches!(
            suggest("cap", &[full], &[], None),
            Err(PlaceError::NoFreeSlot { slots: 4, .. })
        ));
        // A source fixture is no place target.
        let source = fixture(Role::Source, &[false; 4]);
        assert!(matches!(
            suggest("cap", &[source], &[], None),
            Err(PlaceError::NoTarget(_))
        ));
    }

    #[test]
    fn vision_overrides_the_events_where_it_sees_the_slot() {
        // The events say slot 0 is full and slots 1-3 free; the frame shows
        // slot 0 empty (the plate only), a part in slot 1, and nothing at
        // all of slots 2 and 3 (occluded).
        let c = fixture(Role::Target, &[true, false, false, false]);
        let mut points = column(0.0, 0.0, 0.79, 0.795);
        points.extend(column(0.1, 0.0, 0.8, 0.83));
        let vision = Vision {
            points: &points,
            part: PART,
            support_normal: Vector3::z_axis(),
        };
        let s = suggest("cap", &[c], &[], Some(&vision)).expect("a free slot");
        let states: Vec<_> = s.slots.iter().map(|s| (s.occupied, s.evidence)).collect();
        assert_eq!(
            states,
            vec![
                (false, Evidence::Vision),
                (true, Evidence::Vision),
                (false, Evidence::Events),
                (false, Evidence::Events),
            ]
        );
        assert_eq!(s.slot_index, 0);
    }

    #[test]
    fn the_extent_of_a_part_is_along_its_up_axis() {
        let points = [[0.0, 0.0, -0.01], [0.03, 0.0, 0.02], [0.0, -0.04, 0.0]];
        let e = PartExtent::of_points(&points, &Vector3::z_axis()).expect("points");
        assert!((e.low + 0.01).abs() < 1e-6 && (e.high - 0.02).abs() < 1e-6);
        assert!((e.radius - 0.04).abs() < 1e-6);
    }
}
