//! The four spatial constraints of paper Section III (equations 1–4), each
//! bounded by its observed extent, and their member tests.
//!
//! The types here are the shared vocabulary of the learner (which fits them),
//! the segmenter (which crops clouds to them) and the gRPC layer (which
//! converts them).

use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use crate::events::{ObjectType, Timestamp};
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

/// Where a constraint came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Origin {
    /// Fitted from events; ages out when not confirmed.
    Learned,
    /// Given by hand; never aged out.
    Declared,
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
    pub origin: Origin,
    /// RMS distance of the members to the geometry, metres.
    pub rms_residual: f64,
    /// Aged out: kept for history, no longer crops.
    pub retired: bool,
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
