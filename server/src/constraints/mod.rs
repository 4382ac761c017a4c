//! The four spatial constraints of paper Section III (equations 1–4), each
//! bounded by its observed extent, and their member tests.
//!
//! The types here are the shared vocabulary of the learner (which fits them),
//! the segmenter (which crops clouds to them) and the gRPC layer (which
//! converts them).

use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use crate::events::{Action, Compact, MAX_ABS_COORDINATE, ObjectType, Timestamp};
use crate::stable_pose::StablePoseId;

pub mod fit;

/// The paper's default member threshold ε, metres (Section V-A).
pub const DEFAULT_EPSILON: f64 = 0.12;

/// The four kinds, from most to least specific.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ConstraintKind {
    Point,
    Fixture,
    Belt,
    Table,
}

impl ConstraintKind {
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            ConstraintKind::Point => "point",
            ConstraintKind::Fixture => "fixture",
            ConstraintKind::Belt => "belt",
            ConstraintKind::Table => "table",
        }
    }
}

/// A stable constraint id, e.g. `rotorcap/belt-3`.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ConstraintId(pub String);

impl std::fmt::Display for ConstraintId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Eq. (1): a point, the ball of radius ε about `center`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointConstraint {
    pub center: Point3<f64>,
}

/// Eq. (2), bounded: the segment `point + t·direction`, t ∈ [t_min, t_max].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BeltConstraint {
    /// v, a point on the line (metres, world frame).
    pub point: Point3<f64>,
    /// s, the line's unit direction.
    pub direction: Unit<Vector3<f64>>,
    /// Observed extent along s relative to v, metres.
    pub t_min: f64,
    pub t_max: f64,
}

/// Eq. (3), bounded: the rectangle `point + a·axis_u + b·axis_w`,
/// a ∈ [u_min, u_max], b ∈ [w_min, w_max].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TableConstraint {
    /// v, a point on the plane.
    pub point: Point3<f64>,
    /// n, the plane's unit normal.
    pub normal: Unit<Vector3<f64>>,
    /// In-plane unit axes, axis_u × axis_w = n.
    pub axis_u: Unit<Vector3<f64>>,
    pub axis_w: Unit<Vector3<f64>>,
    pub u_min: f64,
    pub u_max: f64,
    pub w_min: f64,
    pub w_max: f64,
}

/// One grid node of a fixture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FixtureSlot {
    pub n: i32,
    pub m: i32,
    /// True when the last event at this slot was a place.
    pub occupied: bool,
    /// The time of the place that last filled it; the slots' fill order is
    /// learned from these. Absent in snapshots from before it was kept.
    #[serde(default)]
    pub filled_at: Option<Timestamp>,
}

/// Eq. (4), bounded to the observed index range: nodes `origin + n·span1 +
/// m·span2`, n ∈ [n_min, n_max], m ∈ [m_min, m_max].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FixtureConstraint {
    /// v, the node (0, 0).
    pub origin: Point3<f64>,
    /// s₁, s₂, metres (not unit).
    pub span1: Vector3<f64>,
    pub span2: Vector3<f64>,
    pub n_min: i32,
    pub n_max: i32,
    pub m_min: i32,
    pub m_max: i32,
    /// Every node of the index range, in fill order (row-major over (m, n)).
    pub slots: Vec<FixtureSlot>,
}

/// A fixture's index range: any i32 is a valid index; the range must not be
/// empty (its size is bounded by [`MAX_FIXTURE_SLOTS`] after).
fn check_index_range(field: &'static str, min: i32, max: i32) -> Result<(), GeometryError> {
    if min > max {
        return Err(GeometryError::EmptyIndexRange { field, min, max });
    }
    Ok(())
}

impl FixtureConstraint {
    /// The world position of node (n, m).
    #[must_use]
    pub fn node(&self, n: i32, m: i32) -> Point3<f64> {
        self.origin + self.span1 * f64::from(n) + self.span2 * f64::from(m)
    }
}

/// The geometry of a constraint: exactly one of the paper's four.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Geometry {
    Point(PointConstraint),
    Belt(BeltConstraint),
    Table(TableConstraint),
    Fixture(FixtureConstraint),
}

impl Geometry {
    #[must_use]
    pub fn kind(&self) -> ConstraintKind {
        match self {
            Geometry::Point(_) => ConstraintKind::Point,
            Geometry::Belt(_) => ConstraintKind::Belt,
            Geometry::Table(_) => ConstraintKind::Table,
            Geometry::Fixture(_) => ConstraintKind::Fixture,
        }
    }

    /// Distance from `p` to the bounded geometry (0 inside its extent), metres.
    /// A point is a member (eqs. 1–4, bounded) when this is below ε.
    #[must_use]
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        match self {
            Geometry::Point(c) => (p - c.center).norm(),
            Geometry::Belt(b) => {
                let d = p - b.point;
                let t = d.dot(&b.direction).clamp(b.t_min, b.t_max);
                (d - b.direction.into_inner() * t).norm()
            }
            Geometry::Table(t) => {
                let d = p - t.point;
                let a = d.dot(&t.axis_u);
                let b = d.dot(&t.axis_w);
                let h = d.dot(&t.normal);
                let da = (t.u_min - a).max(a - t.u_max).max(0.0);
                let db = (t.w_min - b).max(b - t.w_max).max(0.0);
                (da * da + db * db + h * h).sqrt()
            }
            Geometry::Fixture(f) => {
                // The nearest node in the index range. Grids are small (tens of
                // nodes), so a scan is exact and cheap.
                let mut best = f64::INFINITY;
                for m in f.m_min..=f.m_max {
                    for n in f.n_min..=f.n_max {
                        best = best.min((p - f.node(n, m)).norm());
                    }
                }
                best
            }
        }
    }
}

/// The most nodes a fixture's index range may hold.
pub const MAX_FIXTURE_SLOTS: u64 = 4096;
/// How far a unit vector's norm may be from 1.
pub const UNIT_TOLERANCE: f64 = 1e-6;
/// The shortest fixture span, metres.
pub const MIN_SPAN: f64 = 1e-3;

/// Why a geometry is invalid; each names the offending field and value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("{field} is {}, not a finite number within ±{MAX_ABS_COORDINATE} m", Compact(*.value))]
    BadNumber { field: &'static str, value: f64 },
    #[error("{field} has norm {}, not a unit vector", Compact(*.norm))]
    NotUnit { field: &'static str, norm: f64 },
    #[error("{field}: {} > {}, the range is empty", Compact(*.min), Compact(*.max))]
    EmptyRange {
        field: &'static str,
        min: f64,
        max: f64,
    },
    #[error("{field}: {min} > {max}, the index range is empty")]
    EmptyIndexRange {
        field: &'static str,
        min: i32,
        max: i32,
    },
    #[error("axis_u and axis_w are not orthogonal (|axis_u·axis_w| = {})", Compact(*.0))]
    NotOrthogonal(f64),
    #[error(
        "normal is not axis_u × axis_w (|axis_u × axis_w − normal| = {}): the frame is left-handed or the normal is tilted",
        Compact(*.0)
    )]
    NotRightHanded(f64),
    #[error("{field} is {length} m long, shorter than {MIN_SPAN} m")]
    ShortSpan { field: &'static str, length: f64 },
    #[error("span1 and span2 are parallel (|sin angle| = {0})")]
    ParallelSpans(f64),
    #[error("the index range holds {0} nodes, more than {MAX_FIXTURE_SLOTS}")]
    TooManySlots(u64),
    #[error("slot ({n}, {m}) is outside the index range")]
    SlotOutOfRange { n: i32, m: i32 },
}

fn check_number(field: &'static str, value: f64) -> Result<(), GeometryError> {
    if value.is_finite() && value.abs() <= MAX_ABS_COORDINATE {
        Ok(())
    } else {
        Err(GeometryError::BadNumber { field, value })
    }
}

fn check_vector(field: [&'static str; 3], v: &Vector3<f64>) -> Result<(), GeometryError> {
    for (value, name) in v.iter().zip(field) {
        check_number(name, *value)?;
    }
    Ok(())
}

fn check_unit(field: [&'static str; 3], v: &Unit<Vector3<f64>>) -> Result<(), GeometryError> {
    check_vector(field, v.as_ref())?;
    let norm = v.norm();
    if (norm - 1.0).abs() > UNIT_TOLERANCE {
        return Err(GeometryError::NotUnit {
            field: field[0],
            norm,
        });
    }
    Ok(())
}

fn check_range(field: &'static str, min: f64, max: f64) -> Result<(), GeometryError> {
    check_number(field, min)?;
    check_number(field, max)?;
    if min > max {
        return Err(GeometryError::EmptyRange { field, min, max });
    }
    Ok(())
}

impl FixtureConstraint {
    /// The nodes of the index range in fill order (row-major over (m, n)),
    /// occupied where `occupied(n, m)` says so.
    #[must_use]
    pub fn slots_in_range(&self, occupied: impl Fn(i32, i32) -> bool) -> Vec<FixtureSlot> {
        let mut slots = Vec::new();
        for m in self.m_min..=self.m_max {
            for n in self.n_min..=self.n_max {
                slots.push(FixtureSlot {
                    n,
                    m,
                    occupied: occupied(n, m),
                    filled_at: None,
                });
            }
        }
        slots
    }

    /// Gives the slots the fill times `old` has for the same nodes.
    pub fn keep_fill_times(&mut self, old: &[FixtureSlot]) {
        for s in &mut self.slots {
            s.filled_at = old
                .iter()
                .find(|o| o.n == s.n && o.m == s.m)
                .and_then(|o| o.filled_at);
        }
    }

    /// Indices into `slots` in the learned fill order: the slots in the
    /// order they were last filled in (by [`FixtureSlot::filled_at`]), then
    /// the never-filled ones in slot order. While a fixture fills again,
    /// its free slots keep the times of the previous fill, so the next free
    /// one in this order is the next the cell filled last time.
    #[must_use]
    pub fn fill_order(&self) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.slots.len()).collect();
        order.sort_by_key(|&i| match self.slots[i].filled_at {
            Some(t) => (0, t, i),
            None => (1, Timestamp(0), i),
        });
        order
    }

    /// The number of nodes in the index range.
    #[must_use]
    pub fn node_count(&self) -> u64 {
        let count =
            |min: i32, max: i32| u64::try_from(i64::from(max) - i64::from(min) + 1).unwrap_or(0);
        // Each factor is at most 2³², so the product saturates, never wraps.
        count(self.n_min, self.n_max).saturating_mul(count(self.m_min, self.m_max))
    }
}

impl Geometry {
    /// Checks a geometry given by hand: finite numbers within the cell, unit
    /// vectors, an orthonormal table frame, non-degenerate fixture spans and
    /// non-empty ranges. A fixture's `slots` are rebuilt to hold every node
    /// of the range in fill order, keeping the given `occupied` flags.
    pub fn validate(mut self) -> Result<Self, GeometryError> {
        match &mut self {
            Geometry::Point(c) => {
                check_vector(["center.x", "center.y", "center.z"], &c.center.coords)?;
            }
            Geometry::Belt(b) => {
                check_vector(["point.x", "point.y", "point.z"], &b.point.coords)?;
                check_unit(["direction.x", "direction.y", "direction.z"], &b.direction)?;
                check_range("t_min..t_max", b.t_min, b.t_max)?;
            }
            Geometry::Table(t) => {
                check_vector(["point.x", "point.y", "point.z"], &t.point.coords)?;
                check_unit(["normal.x", "normal.y", "normal.z"], &t.normal)?;
                check_unit(["axis_u.x", "axis_u.y", "axis_u.z"], &t.axis_u)?;
                check_unit(["axis_w.x", "axis_w.y", "axis_w.z"], &t.axis_w)?;
                let dot = t.axis_u.dot(&t.axis_w).abs();
                if dot > 1e-3 {
                    return Err(GeometryError::NotOrthogonal(dot));
                }
                let handed = (t.axis_u.cross(&t.axis_w) - t.normal.into_inner()).norm();
                if handed > 1e-3 {
                    return Err(GeometryError::NotRightHanded(handed));
                }
                check_range("u_min..u_max", t.u_min, t.u_max)?;
                check_range("w_min..w_max", t.w_min, t.w_max)?;
            }
            Geometry::Fixture(f) => {
                check_vector(["origin.x", "origin.y", "origin.z"], &f.origin.coords)?;
                check_vector(["span1.x", "span1.y", "span1.z"], &f.span1)?;
                check_vector(["span2.x", "span2.y", "span2.z"], &f.span2)?;
                for (field, span) in [("span1", &f.span1), ("span2", &f.span2)] {
                    let length = span.norm();
                    if length < MIN_SPAN {
                        return Err(GeometryError::ShortSpan { field, length });
                    }
                }
                let sin = f.span1.cross(&f.span2).norm() / (f.span1.norm() * f.span2.norm());
                if sin < 1e-2 {
                    return Err(GeometryError::ParallelSpans(sin));
                }
                check_index_range("n_min..n_max", f.n_min, f.n_max)?;
                check_index_range("m_min..m_max", f.m_min, f.m_max)?;
                let count = f.node_count();
                if count > MAX_FIXTURE_SLOTS {
                    return Err(GeometryError::TooManySlots(count));
                }
                if let Some(s) = f
                    .slots
                    .iter()
                    .find(|s| s.n < f.n_min || s.n > f.n_max || s.m < f.m_min || s.m > f.m_max)
                {
                    return Err(GeometryError::SlotOutOfRange { n: s.n, m: s.m });
                }
                let given = std::mem::take(&mut f.slots);
                f.slots = f.slots_in_range(|n, m| {
                    given.iter().any(|s| s.n == n && s.m == m && s.occupied)
                });
                f.keep_fill_times(&given);
            }
        }
        Ok(self)
    }

    /// True when the two differ by more than `position` metres in a point,
    /// offset or extent, or `angle` radians in a direction, or in any index,
    /// range or slot: the threshold for reporting an update.
    #[must_use]
    pub fn differs(&self, other: &Geometry, position: f64, angle: f64) -> bool {
        let far = |a: &Point3<f64>, b: &Point3<f64>| (a - b).norm() > position;
        let turned = |a: &Unit<Vector3<f64>>, b: &Unit<Vector3<f64>>| {
            a.dot(b).clamp(-1.0, 1.0).acos() > angle
        };
        let moved = |a: f64, b: f64| (a - b).abs() > position;
        match (self, other) {
            (Geometry::Point(a), Geometry::Point(b)) => far(&a.center, &b.center),
            (Geometry::Belt(a), Geometry::Belt(b)) => {
                far(&a.point, &b.point)
                    || turned(&a.direction, &b.direction)
                    || moved(a.t_min, b.t_min)
                    || moved(a.t_max, b.t_max)
            }
            (Geometry::Table(a), Geometry::Table(b)) => {
                far(&a.point, &b.point)
                    || turned(&a.normal, &b.normal)
                    || turned(&a.axis_u, &b.axis_u)
                    || moved(a.u_min, b.u_min)
                    || moved(a.u_max, b.u_max)
                    || moved(a.w_min, b.w_min)
                    || moved(a.w_max, b.w_max)
            }
            (Geometry::Fixture(a), Geometry::Fixture(b)) => {
                far(&a.origin, &b.origin)
                    || (a.span1 - b.span1).norm() > position
                    || (a.span2 - b.span2).norm() > position
                    || (a.n_min, a.n_max, a.m_min, a.m_max) != (b.n_min, b.n_max, b.m_min, b.m_max)
                    || a.slots != b.slots
            }
            _ => true,
        }
    }
}

/// Where a constraint came from (on the wire `ConstraintOrigin`, in
/// [`Constraint::origin`]); not a point, unlike a fixture's `origin`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Provenance {
    /// Fitted from events; ages out when not confirmed.
    Learned,
    /// Given by hand; never aged out.
    Declared,
}

/// What a constraint's parts are there for.
///
/// A learned constraint takes the role of its events' action: the learner
/// never puts two actions in one group, so a group is never mixed. Picks make
/// a [`Role::Source`], places a [`Role::Target`], observations and
/// teleoperated poses (an operator showing where a part is, neither taking
/// from nor putting into the region) a [`Role::Observed`]. A declared
/// constraint has the role it was declared with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Role {
    /// No role (a declared constraint that did not state one; a snapshot
    /// from before roles, until [`crate::learner::Learner`] restores them).
    #[default]
    Unspecified,
    /// Parts are taken from here (learned from picks).
    Source,
    /// Parts are put here (learned from places).
    Target,
    /// Parts are seen here (learned from observations).
    Observed,
}

impl Role {
    /// The role a learned constraint of events of `action` has.
    #[must_use]
    pub fn of_action(action: Action) -> Self {
        match action {
            Action::Pick => Role::Source,
            Action::Place => Role::Target,
            Action::Observe | Action::Teleop => Role::Observed,
        }
    }

    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Unspecified => "unspecified",
            Role::Source => "source",
            Role::Target => "target",
            Role::Observed => "observed",
        }
    }
}

/// A region where parts of one type occur.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Constraint {
    pub id: ConstraintId,
    pub object_type: ObjectType,
    pub geometry: Geometry,
    /// Structured: `Some` stable pose. Unstructured: any stable pose.
    pub stable_pose: Option<StablePoseId>,
    /// Member threshold ε, metres.
    pub epsilon: f64,
    /// Events that support it.
    pub support: u64,
    pub first_seen: Timestamp,
    pub last_seen: Timestamp,
    pub origin: Provenance,
    /// RMS distance of the members to the geometry, metres.
    pub rms_residual: f64,
    /// Aged out: kept for history, no longer crops.
    pub retired: bool,
    /// What its parts are there for. Absent in snapshots from before roles
    /// (read as [`Role::Unspecified`]).
    #[serde(default)]
    pub role: Role,
}

impl Constraint {
    #[must_use]
    pub fn kind(&self) -> ConstraintKind {
        self.geometry.kind()
    }

    /// The bounded member test of eqs. (1)–(4) on position only.
    #[must_use]
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        self.geometry.distance(p) < self.epsilon
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn belt() -> Geometry {
        Geometry::Belt(BeltConstraint {
            point: Point3::origin(),
            direction: Vector3::x_axis(),
            t_min: -0.5,
            t_max: 0.5,
        })
    }

    #[test]
    fn belt_distance_is_perpendicular_inside_extent_and_to_the_end_outside() {
        let g = belt();
        assert!((g.distance(&Point3::new(0.3, 0.04, 0.0)) - 0.04).abs() < 1e-12);
        assert!((g.distance(&Point3::new(0.8, 0.0, 0.0)) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn validation_names_the_offending_value() {
        let bad = Geometry::Belt(BeltConstraint {
            point: Point3::new(0.0, f64::NAN, 0.0),
            direction: Vector3::x_axis(),
            t_min: 0.0,
            t_max: 1.0,
        });
        let err = bad.validate().unwrap_err();
        assert!(matches!(
            err,
            GeometryError::BadNumber {
                field: "point.y",
                ..
            }
        ));
        let reversed = Geometry::Belt(BeltConstraint {
            point: Point3::origin(),
            direction: Vector3::x_axis(),
            t_min: 1.0,
            t_max: 0.0,
        });
        assert!(
            reversed
                .validate()
                .unwrap_err()
                .to_string()
                .contains("t_min..t_max")
        );
        let parallel = Geometry::Fixture(FixtureConstraint {
            origin: Point3::origin(),
            span1: Vector3::new(0.1, 0.0, 0.0),
            span2: Vector3::new(0.2, 0.0, 0.0),
            n_min: 0,
            n_max: 1,
            m_min: 0,
            m_max: 1,
            slots: Vec::new(),
        });
        assert!(matches!(
            parallel.validate(),
            Err(GeometryError::ParallelSpans(_))
        ));
    }

    #[test]
    fn a_left_handed_table_and_a_full_i32_index_range_get_the_right_message() {
        let left_handed = Geometry::Table(TableConstraint {
            point: Point3::origin(),
            normal: -Vector3::z_axis(),
            axis_u: Vector3::x_axis(),
            axis_w: Vector3::y_axis(),
            u_min: -0.1,
            u_max: 0.1,
            w_min: -0.1,
            w_max: 0.1,
        });
        let err = left_handed.validate().unwrap_err();
        assert_eq!(err, GeometryError::NotRightHanded(2.0));
        assert!(
            err.to_string().starts_with("normal is not axis_u × axis_w"),
            "{err}"
        );
        let huge = Geometry::Fixture(FixtureConstraint {
            origin: Point3::origin(),
            span1: Vector3::new(0.1, 0.0, 0.0),
            span2: Vector3::new(0.0, 0.1, 0.0),
            n_min: i32::MIN,
            n_max: i32::MAX,
            m_min: i32::MIN,
            m_max: i32::MAX,
            slots: Vec::new(),
        });
        assert_eq!(huge.validate(), Err(GeometryError::TooManySlots(u64::MAX)));
    }

    #[test]
    fn validation_fills_fixture_slots_in_fill_order() {
        let g = Geometry::Fixture(FixtureConstraint {
            origin: Point3::origin(),
            span1: Vector3::new(0.1, 0.0, 0.0),
            span2: Vector3::new(0.0, 0.1, 0.0),
            n_min: 0,
            n_max: 2,
            m_min: 0,
            m_max: 1,
            slots: vec![FixtureSlot {
                n: 1,
                m: 1,
                occupied: true,
                filled_at: None,
            }],
        })
        .validate()
        .unwrap();
        let Geometry::Fixture(f) = g else {
            panic!("not a fixture")
        };
        let order: Vec<_> = f.slots.iter().map(|s| (s.n, s.m, s.occupied)).collect();
        assert_eq!(
            order,
            vec![
                (0, 0, false),
                (1, 0, false),
                (2, 0, false),
                (0, 1, false),
                (1, 1, true),
                (2, 1, false)
            ]
        );
    }

    #[test]
    fn fixture_distance_is_to_the_nearest_node_in_range() {
        let g = Geometry::Fixture(FixtureConstraint {
            origin: Point3::origin(),
            span1: Vector3::new(0.1, 0.0, 0.0),
            span2: Vector3::new(0.0, 0.1, 0.0),
            n_min: 0,
            n_max: 2,
            m_min: 0,
            m_max: 3,
            slots: Vec::new(),
        });
        assert!((g.distance(&Point3::new(0.21, 0.29, 0.0)) - (0.01f64.hypot(0.01))).abs() < 1e-12);
        assert!((g.distance(&Point3::new(0.5, 0.0, 0.0)) - 0.3).abs() < 1e-12);
    }
}
