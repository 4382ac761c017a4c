//! One constraint prepared for the per-point loop: its member test in f32,
//! relative to a local centre, and its world-frame bounding box grown by ε.
//!
//! Each test is the bounded member test of eqs. (1)–(4) written as a squared
//! distance compared with ε², the same formula as
//! [`Geometry::distance`](crate::constraints::Geometry::distance) with no
//! square root.

use nalgebra::{Matrix3, Point3, Vector3};

use crate::maths::{dot, f32x3, sub};

use crate::constraints::{
    BeltConstraint, Constraint, FixtureConstraint, Geometry, TableConstraint,
};

/// Extra growth of every box, metres, so f32 rounding never cuts a member.
pub(crate) const BOX_MARGIN: f64 = 1e-4;

/// Fixtures with more nodes than this are not classified per grid cell (the
/// reference scan would cost too much to build); their points are tested.
pub(crate) const MAX_CLASSIFIED_NODES: usize = 256;

/// Fixtures with more nodes than this crop nothing: no cell has a grid of
/// 65 536 slots, and the node table would be unbounded.
pub const MAX_FIXTURE_NODES: usize = 1 << 16;

/// An axis-aligned box, world frame, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Aabb {
    pub lo: [f64; 3],
    pub hi: [f64; 3],
}

impl Aabb {
    pub(crate) const EMPTY: Aabb = Aabb {
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
    };

    fn of_points(points: impl IntoIterator<Item = Point3<f64>>, grow: f64) -> Self {
        let mut b = Self::EMPTY;
        for p in points {
            for k in 0..3 {
                b.lo[k] = b.lo[k].min(p[k] - grow);
                b.hi[k] = b.hi[k].max(p[k] + grow);
            }
        }
        b
    }

    pub(crate) fn union(&self, other: &Aabb) -> Aabb {
        let mut b = *self;
        for k in 0..3 {
            b.lo[k] = b.lo[k].min(other.lo[k]);
            b.hi[k] = b.hi[k].max(other.hi[k]);
        }
        b
    }

    pub(crate) fn is_empty(&self) -> bool {
        !(0..3).all(|k| self.lo[k] <= self.hi[k])
    }

    fn is_finite(&self) -> bool {
        self.lo.iter().chain(&self.hi).all(|v| v.is_finite())
    }
}

/// The f32 member test of one constraint kind, relative to `centre`.
#[derive(Clone, Debug)]
enum Shape {
    /// Eq. (1): ‖p − c‖² < ε².
    Ball,
    /// Eq. (2), bounded: t = clamp((p − c)·s, −h, h), ‖(p − c) − t s‖² < ε².
    Capsule { s: [f32; 3], h: f32 },
    /// Eq. (3), bounded: a = (p − c)·u, b = (p − c)·w, z = (p − c)·n,
    /// (|a| − h_u)₊² + (|b| − h_w)₊² + z² < ε².
    Slab {
        u: [f32; 3],
        w: [f32; 3],
        n: [f32; 3],
        hu: f32,
        hw: f32,
    },
    /// Eq. (4), bounded: ∃ node q: ‖p − q‖² < ε² (nodes relative to c).
    Nodes { nodes: Vec<[f32; 3]> },
}

/// A constraint ready for the per-point loop.
#[derive(Clone, Debug)]
pub(crate) struct RegionTest {
    shape: Shape,
    centre: [f32; 3],
    eps2: f32,
    /// The box holding every member, grown by ε and [`BOX_MARGIN`].
    pub aabb: Aabb,
    /// The Lipschitz constant of `Geometry::distance` for this shape (1 for a
    /// distance to a set; σ_max of the axes for a table with skewed axes).
    pub lipschitz: f64,
    /// Whether grid cells may be classified with `Geometry::distance`.
    pub classifiable: bool,
}

/// The bit mask of the points p of `run` (at most 64) with `inside(p − c)`.
#[inline(always)]
fn select_with(run: &[[f32; 3]], c: [f32; 3], inside: impl Fn([f32; 3]) -> bool) -> u64 {
    let mut mask = 0u64;
    for (i, &p) in run.iter().take(64).enumerate() {
        mask |= u64::from(inside(sub(&p, &c))) << i;
    }
    mask
}

/// A fixture's nodes in the order of its tests: row-major over (m, n).
pub(crate) fn fixture_nodes(f: &FixtureConstraint) -> impl Iterator<Item = Point3<f64>> + '_ {
    (f.m_min..=f.m_max).flat_map(move |m| (f.n_min..=f.n_max).map(move |n| f.node(n, m)))
}

/// What [`RegionTest::new`] derives from a geometry, before its checks.
struct Prepared {
    centre: Point3<f64>,
    shape: Shape,
    aabb: Aabb,
    lipschitz: f64,
    classifiable: bool,
}

impl Prepared {
    /// A capsule; `None` for an empty or non-finite extent.
    fn belt(b: &BeltConstraint, grow: f64) -> Option<Self> {
        if !(b.t_min.is_finite() && b.t_max.is_finite()) || b.t_min > b.t_max {
            return None;
        }
        let s = b.direction.into_inner();
        let centre = b.point + s * (0.5 * (b.t_min + b.t_max));
        let h = 0.5 * (b.t_max - b.t_min);
        let ends = [b.point + s * b.t_min, b.point + s * b.t_max];
        let shape = Shape::Capsule {
            s: f32x3(&s),
            h: h as f32,
        };
        Some(Self {
            centre,
            shape,
            aabb: Aabb::of_points(ends, grow),
            lipschitz: 1.0,
            classifiable: true,
        })
    }

    /// A slab; `None` when the axes are not independent.
    fn table(t: &TableConstraint, grow: f64) -> Option<Self> {
        let (u, w, n) = (
            t.axis_u.into_inner(),
            t.axis_w.into_inner(),
            t.normal.into_inner(),
        );
        let ca = 0.5 * (t.u_min + t.u_max);
        let cb = 0.5 * (t.w_min + t.w_max);
        let hu = 0.5 * (t.u_max - t.u_min);
        let hw = 0.5 * (t.w_max - t.w_min);
        // M's rows are u, w, n: M (p − v) = (a, b, z) of the
        // reference. The centre c has coordinates (c_a, c_b, 0), so
        // that (p − c)·u = a − c_a even when the axes are not
        // orthogonal.
        let m = Matrix3::from_rows(&[u.transpose(), w.transpose(), n.transpose()]);
        if m.determinant().abs() < 1e-6 {
            return None;
        }
        let m_inv = m.try_inverse()?;
        let centre = t.point + m_inv * Vector3::new(ca, cb, 0.0);
        // Members satisfy |a − c_a| < |h_u| + ε, |b − c_b| < |h_w| + ε,
        // |z| < ε: a parallelepiped with vertices c + M⁻¹ (±…, ±…, ±…).
        let half = Vector3::new(hu.abs() + grow, hw.abs() + grow, grow);
        let corners = (0..8).map(|i| {
            let sign = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
            let local = Vector3::new(sign(1) * half.x, sign(2) * half.y, sign(4) * half.z);
            centre + m_inv * local
        });
        let aabb = Aabb::of_points(corners, 0.0);
        let lipschitz = m.singular_values().max().max(1.0);
        let shape = Shape::Slab {
            u: f32x3(&u),
            w: f32x3(&w),
            n: f32x3(&n),
            hu: hu as f32,
            hw: hw as f32,
        };
        Some(Self {
            centre,
            shape,
            aabb,
            lipschitz,
            classifiable: true,
        })
    }

    /// Nodes; `None` for an empty extent or more than
    /// [`MAX_FIXTURE_NODES`] nodes.
    fn fixture(f: &FixtureConstraint, grow: f64) -> Option<Self> {
        if f.n_min > f.n_max || f.m_min > f.m_max {
            return None;
        }
        let count = (i64::from(f.n_max) - i64::from(f.n_min) + 1)
            * (i64::from(f.m_max) - i64::from(f.m_min) + 1);
        if count > MAX_FIXTURE_NODES as i64 {
            return None;
        }
        let centre = f.origin;
        let nodes: Vec<[f32; 3]> = fixture_nodes(f).map(|q| f32x3(&(q - centre))).collect();
        let corners = [
            f.node(f.n_min, f.m_min),
            f.node(f.n_max, f.m_min),
            f.node(f.n_min, f.m_max),
            f.node(f.n_max, f.m_max),
        ];
        let classifiable = count <= MAX_CLASSIFIED_NODES as i64;
        Some(Self {
            centre,
            shape: Shape::Nodes { nodes },
            aabb: Aabb::of_points(corners, grow),
            lipschitz: 1.0,
            classifiable,
        })
    }
}

impl RegionTest {
    /// Prepares `constraint`, or `None` when it can hold no point: ε not a
    /// positive finite number, parameters not finite, an empty extent (belt
    /// t_min > t_max, fixture n_min > n_max), table axes not independent, or
    /// a fixture of more than [`MAX_FIXTURE_NODES`] nodes.
    pub(crate) fn new(constraint: &Constraint) -> Option<Self> {
        let eps = constraint.epsilon;
        if !(eps.is_finite() && eps > 0.0) {
            return None;
        }
        let grow = eps + BOX_MARGIN;
        let Prepared {
            centre,
            shape,
            aabb,
            lipschitz,
            classifiable,
        } = match &constraint.geometry {
            Geometry::Point(c) => Prepared {
                centre: c.center,
                shape: Shape::Ball,
                aabb: Aabb::of_points([c.center], grow),
                lipschitz: 1.0,
                classifiable: true,
            },
            Geometry::Belt(b) => Prepared::belt(b, grow)?,
            Geometry::Table(t) => Prepared::table(t, grow)?,
            Geometry::Fixture(f) => Prepared::fixture(f, grow)?,
        };
        if !aabb.is_finite() || aabb.is_empty() || !centre.iter().all(|v| v.is_finite()) {
            return None;
        }
        let eps32 = eps as f32;
        Some(Self {
            shape,
            centre: f32x3(&centre.coords),
            eps2: eps32 * eps32,
            aabb,
            lipschitz,
            classifiable,
        })
    }

    /// The bit mask of the members of `run` (bit i for `run[i]`; only the
    /// first 64 points count). The kind is matched once per run, so each loop
    /// is tight. `node_mask` limits a fixture of at most 64 nodes to the
    /// nodes that can reach the run's cell.
    #[inline]
    pub(crate) fn select(&self, run: &[[f32; 3]], node_mask: u64) -> u64 {
        let c = self.centre;
        let eps2 = self.eps2;
        match &self.shape {
            Shape::Ball => select_with(run, c, |d| dot(&d, &d) < eps2),
            Shape::Capsule { s, h } => select_with(run, c, |d| {
                let t = dot(&d, s).max(-*h).min(*h);
                let e = [d[0] - t * s[0], d[1] - t * s[1], d[2] - t * s[2]];
                dot(&e, &e) < eps2
            }),
            Shape::Slab { u, w, n, hu, hw } => select_with(run, c, |d| {
                let z = dot(&d, n);
                let da = (dot(&d, u).abs() - hu).max(0.0);
                let db = (dot(&d, w).abs() - hw).max(0.0);
                da * da + db * db + z * z < eps2
            }),
            Shape::Nodes { nodes } if nodes.len() <= 64 => select_with(run, c, |d| {
                let mut m = node_mask;
                while m != 0 {
                    if let Some(q) = nodes.get(m.trailing_zeros() as usize) {
                        let e = sub(&d, q);
                        if dot(&e, &e) < eps2 {
                            return true;
                        }
                    }
                    m &= m - 1;
                }
                false
            }),
            Shape::Nodes { nodes } => select_with(run, c, |d| {
                nodes.iter().any(|q| {
                    let e = sub(&d, q);
                    dot(&e, &e) < eps2
                })
            }),
        }
    }
}
