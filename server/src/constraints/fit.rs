//! Fitting the four kinds of eqs. (1)–(4) to a few noisy positions: moments
//! (sufficient statistics for the least-squares fits, O(1) to update) and a
//! robust model selection over a group's short list of recent members.
//!
//! # The selection rule
//!
//! Given the members M (at most [`MAX_MEMBERS`] positions), each kind k is
//! fitted robustly — exhaustive minimal subsets (a centre, a pair, a triple,
//! a lattice basis), then least squares over the inliers — and is
//! *admissible* when
//!
//! - its inliers number at least `min_support(k)` (point 2, belt 3, table 4,
//!   fixture 5) and at least ⌈f·|M|⌉ (f = [`SelectionTolerances::min_fraction`], 0.75:
//!   a quarter of the recent members may be outliers), and
//! - the inliers really have the kind's shape:
//!   - point — all within τ of the centre;
//!   - fixture — within τ_g of the lattice nodes; spans ≥ 4·τ_g and ≥ 45°
//!     apart; a cell area |s₁ × s₂| ≥ 10·π·τ_g² (a random position is
//!     within τ_g of a node with chance ≤ 1/10); at least a quarter of the
//!     index range's nodes occupied; two rows and two columns each holding
//!     two distinct occupied nodes (so no collinear set is a fixture);
//!   - belt — within τ of the line, at ≥ 3 positions more than τ_g apart;
//!   - table — within τ of the plane, with at least two distinct inliers
//!     (more than τ apart; one among at most four members) off the best
//!     line through the inliers;
//!   - and, given the support normal n ([`SelectionTolerances::support`]): a table's
//!     normal within the tilt of ±n, a belt's direction and a fixture's
//!     spans within the tilt of the plane ⟂ n (parts rest on what they lie
//!     on; a chance plane or line of scattered outliers rarely is).
//!
//! The chosen kind is the first admissible one in the order point → fixture
//! → belt → table (most specific first), except that a later admissible kind
//! replaces it when it explains at least [`PREFER_MORE_INLIERS`] (2) more
//! members — one more while the group has at most four members: with five
//! or more, a single off-model member is treated as an outlier and two make
//! the less specific kind; four positions of which three are in a row are a
//! table (the target: a table after 4 events), not a belt with an outlier.
//!
//! A group that already has a constraint keeps its kind against a less
//! specific one (and its place against the same kind elsewhere) as long as
//! it still explains ⌈f·|M|⌉ members, or half of a full member list
//! (hysteresis, in the learner), so outliers next to an established belt do
//! not make it a table.
//!
//! τ (the shape tolerance) is ε/3 — parts spread across a belt
//! (±27 mm on the simulated 0.18 m belt) must still make a line — and τ_g (the lattice tolerance) is
//! max(5 mm, 4σ) for position noise σ; see [`SelectionTolerances`].

use nalgebra::{Matrix2, Matrix3, Point3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::ConstraintKind;
use crate::maths::sorted_eigen;

/// The longest member list a group keeps for model selection.
pub const MAX_MEMBERS: usize = 12;

/// The least sine of the angle between a fixture's spans.
pub const MIN_SPAN_SINE: f64 = 0.7;

/// A less specific kind wins when it explains this many more members (one
/// more among at most four members).
pub const PREFER_MORE_INLIERS: usize = 2;

/// The margin of [`PREFER_MORE_INLIERS`] for a group of `members`.
#[must_use]
pub fn prefer_more_inliers(members: usize) -> usize {
    if members <= 4 { 1 } else { PREFER_MORE_INLIERS }
}

/// The least number of members that make each kind.
#[must_use]
pub fn min_support(kind: ConstraintKind) -> usize {
    match kind {
        ConstraintKind::Point => 2,
        ConstraintKind::Belt => 3,
        ConstraintKind::Table => 4,
        ConstraintKind::Fixture => 5,
    }
}

/// The thresholds of the selection rule, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SelectionTolerances {
    /// τ: the largest distance of a point, belt or table member from the
    /// fitted centre, line or plane.
    pub shape: f64,
    /// τ_g: the largest distance of a fixture member from its lattice node.
    pub lattice: f64,
    /// The shortest lattice span.
    pub min_span: f64,
    /// The least fraction of the members a kind must explain.
    pub min_fraction: f64,
    /// The support normal n (world frame) and the largest tilt, radians, of
    /// a structure from the support: a table's normal within it of ±n, a
    /// belt's direction and a fixture's spans within it of the plane ⟂ n.
    /// Parts rest on what they lie on, so a random set of positions (a
    /// chance plane of outliers) rarely passes. `None`: no check.
    pub support: Option<(Unit<Vector3<f64>>, f64)>,
}

impl SelectionTolerances {
    /// τ = ε/3, τ_g = max(5 mm, 4σ), spans ≥ 4τ_g, f = 0.75.
    #[must_use]
    pub fn new(epsilon: f64, position_noise: f64) -> Self {
        let lattice = (4.0 * position_noise).max(0.005);
        Self {
            shape: epsilon / 3.0,
            lattice,
            min_span: 4.0 * lattice,
            min_fraction: 0.75,
            support: None,
        }
    }

    /// With the support check of [`SelectionTolerances::support`].
    #[must_use]
    pub fn with_support(mut self, normal: Unit<Vector3<f64>>, max_tilt: f64) -> Self {
        self.support = Some((normal, max_tilt));
        self
    }

    /// True when `v` lies within the tilt of the support plane (⟂ n).
    fn along_support(&self, v: &Vector3<f64>) -> bool {
        self.support.is_none_or(|(n, tilt)| {
            let norm = v.norm();
            norm > 0.0 && (v.dot(&n) / norm).abs() <= tilt.sin()
        })
    }

    /// True when `normal` is within the tilt of ±n.
    fn facing_support(&self, normal: &Unit<Vector3<f64>>) -> bool {
        self.support
            .is_none_or(|(n, tilt)| normal.dot(&n).abs() >= tilt.cos())
    }

    /// The inliers kind `kind` needs among `members` members.
    #[must_use]
    pub fn need(&self, kind: ConstraintKind, members: usize) -> usize {
        let fraction = (self.min_fraction * members as f64 - 1e-9).ceil();
        min_support(kind).max(fraction as usize)
    }
}

/// Count, Σd and Σddᵀ of positions d = p − reference, in f64: the sufficient
/// statistics of the point, line and plane fits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PositionMoments {
    reference: Point3<f64>,
    count: u64,
    sum: Vector3<f64>,
    scatter: Matrix3<f64>,
}

impl PositionMoments {
    /// Empty moments about `reference` (a nearby point, for precision).
    #[must_use]
    pub fn new(reference: Point3<f64>) -> Self {
        Self {
            reference,
            count: 0,
            sum: Vector3::zeros(),
            scatter: Matrix3::zeros(),
        }
    }

    pub fn add(&mut self, p: &Point3<f64>) {
        let d = p - self.reference;
        self.count += 1;
        self.sum += d;
        self.scatter += d * d.transpose();
    }

    #[must_use]
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The centroid c = reference + Σd/N.
    #[must_use]
    pub fn mean(&self) -> Point3<f64> {
        if self.count == 0 {
            return self.reference;
        }
        self.reference + self.sum / self.count as f64
    }

    /// The covariance Σddᵀ/N − d̄d̄ᵀ, m².
    #[must_use]
    pub fn covariance(&self) -> Matrix3<f64> {
        if self.count == 0 {
            return Matrix3::zeros();
        }
        let n = self.count as f64;
        let mean = self.sum / n;
        self.scatter / n - mean * mean.transpose()
    }

    /// Least-squares point (eq. 1): the centroid, and the RMS distance to it.
    #[must_use]
    pub fn point(&self) -> (Point3<f64>, f64) {
        (self.mean(), self.covariance().trace().max(0.0).sqrt())
    }

    /// Least-squares line (eq. 2): through the centroid along the principal
    /// axis of the covariance, and the RMS perpendicular residual √(λ₂+λ₃).
    #[must_use]
    pub fn line(&self) -> (Point3<f64>, Unit<Vector3<f64>>, f64) {
        let (values, vectors) = sorted_eigen(&self.covariance());
        let direction = canonical(vectors.column(2).into_owned());
        (
            self.mean(),
            direction,
            (values[0] + values[1]).max(0.0).sqrt(),
        )
    }

    /// Least-squares plane (eq. 3): through the centroid, normal to the least
    /// principal axis, and the RMS residual √λ₁.
    #[must_use]
    pub fn plane(&self) -> (Point3<f64>, Unit<Vector3<f64>>, f64) {
        let (values, vectors) = sorted_eigen(&self.covariance());
        (
            self.mean(),
            canonical(vectors.column(0).into_owned()),
            values[0].max(0.0).sqrt(),
        )
    }
}

/// A unit vector with its largest component positive, so that fits of the
/// same data agree on the sign (the x axis when `v` is zero).
#[must_use]
pub fn canonical(v: Vector3<f64>) -> Unit<Vector3<f64>> {
    let i = v.iamax();
    let v = if v[i] < 0.0 { -v } else { v };
    Unit::try_new(v, 1e-12).unwrap_or_else(Vector3::x_axis)
}

/// Σaaᵀ and Σa(p − reference)ᵀ for a = (1, n, m): the sufficient statistics
/// of the least-squares lattice p ≈ v + n·s₁ + m·s₂ (eq. 4) with known
/// indices.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatticeMoments {
    reference: Point3<f64>,
    normal: Matrix3<f64>,
    rhs: Matrix3<f64>,
}

impl LatticeMoments {
    #[must_use]
    pub fn new(reference: Point3<f64>) -> Self {
        Self {
            reference,
            normal: Matrix3::zeros(),
            rhs: Matrix3::zeros(),
        }
    }

    pub fn add(&mut self, n: i32, m: i32, p: &Point3<f64>) {
        let a = Vector3::new(1.0, f64::from(n), f64::from(m));
        self.normal += a * a.transpose();
        self.rhs += a * (p - self.reference).transpose();
    }

    /// The least-squares lattice (v, s₁, s₂); `None` while the nodes seen are
    /// collinear in index space.
    #[must_use]
    pub fn solve(&self) -> Option<Lattice> {
        let det = self.normal.determinant();
        if det.abs() < 1e-9 {
            return None;
        }
        let x = self.normal.try_inverse()? * self.rhs;
        Some(Lattice {
            origin: self.reference + x.row(0).transpose(),
            span1: x.row(1).transpose(),
            span2: x.row(2).transpose(),
        })
    }
}

/// An unbounded lattice of eq. (4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lattice {
    pub origin: Point3<f64>,
    pub span1: Vector3<f64>,
    pub span2: Vector3<f64>,
}

impl Lattice {
    /// The dual basis (d₁, d₂) with dᵢ·sⱼ = δᵢⱼ in the lattice plane: the
    /// lattice coordinates of p are (d₁·(p − v), d₂·(p − v)).
    #[must_use]
    pub fn dual(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let gram = Matrix2::new(
            self.span1.norm_squared(),
            self.span1.dot(&self.span2),
            self.span1.dot(&self.span2),
            self.span2.norm_squared(),
        );
        let inv = gram.try_inverse()?;
        let d1 = self.span1 * inv[(0, 0)] + self.span2 * inv[(0, 1)];
        let d2 = self.span1 * inv[(1, 0)] + self.span2 * inv[(1, 1)];
        Some((d1, d2))
    }

    /// [`Lattice::nearest`] with a precomputed [`Lattice::dual`].
    #[must_use]
    pub fn nearest_with(
        &self,
        dual: &(Vector3<f64>, Vector3<f64>),
        p: &Point3<f64>,
    ) -> Option<((i32, i32), f64)> {
        let d = p - self.origin;
        let ab = Vector2::new(dual.0.dot(&d), dual.1.dot(&d));
        if !(ab.x.is_finite() && ab.y.is_finite()) || ab.x.abs() > 1e6 || ab.y.abs() > 1e6 {
            return None;
        }
        let (n, m) = (ab.x.round() as i32, ab.y.round() as i32);
        let node = self.origin + self.span1 * f64::from(n) + self.span2 * f64::from(m);
        Some(((n, m), (p - node).norm()))
    }

    /// The index (n, m) of the node nearest `p` (rounded lattice
    /// coordinates, exact for a reduced basis near the nodes) and the
    /// distance to it.
    #[must_use]
    pub fn nearest(&self, p: &Point3<f64>) -> Option<((i32, i32), f64)> {
        self.nearest_with(&self.dual()?, p)
    }
}

/// A fitted unbounded model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Model {
    Point {
        center: Point3<f64>,
    },
    Line {
        point: Point3<f64>,
        direction: Unit<Vector3<f64>>,
    },
    Plane {
        point: Point3<f64>,
        normal: Unit<Vector3<f64>>,
    },
    Lattice(Lattice),
}

impl Model {
    #[must_use]
    pub fn kind(&self) -> ConstraintKind {
        match self {
            Model::Point { .. } => ConstraintKind::Point,
            Model::Line { .. } => ConstraintKind::Belt,
            Model::Plane { .. } => ConstraintKind::Table,
            Model::Lattice(_) => ConstraintKind::Fixture,
        }
    }

    /// The unbounded residual of eqs. (1)–(4): distance to the centre, to the
    /// line, to the plane or to the nearest lattice node, metres.
    #[must_use]
    pub fn residual(&self, p: &Point3<f64>) -> f64 {
        match self {
            Model::Point { center } => (p - center).norm(),
            Model::Line { point, direction } => {
                let d = p - point;
                (d - direction.into_inner() * d.dot(direction)).norm()
            }
            Model::Plane { point, normal } => (p - point).dot(normal).abs(),
            Model::Lattice(lattice) => lattice.nearest(p).map_or(f64::INFINITY, |(_, r)| r),
        }
    }

    /// The tolerance of this kind's residual.
    #[must_use]
    pub fn tolerance(&self, tol: &SelectionTolerances) -> f64 {
        match self {
            Model::Lattice(_) => tol.lattice,
            _ => tol.shape,
        }
    }
}

/// The members with residual within the tolerance, as a bit mask.
fn inliers(model: &Model, points: &[Point3<f64>], tolerance: f64) -> u32 {
    let mut mask = 0u32;
    for (i, p) in points.iter().enumerate() {
        if model.residual(p) <= tolerance {
            mask |= 1 << i;
        }
    }
    mask
}

/// The robust searches' running best: the inlier mask of the candidate
/// with the most members within τ so far.
struct MostInliers<'a> {
    points: &'a [Point3<f64>],
    tolerance: f64,
    best: u32,
}

impl<'a> MostInliers<'a> {
    fn new(points: &'a [Point3<f64>], tolerance: f64) -> Self {
        Self {
            points,
            tolerance,
            best: 0,
        }
    }

    /// Keeps `candidate`'s inliers when they outnumber the best so far;
    /// `true` once every member is one (no candidate can do better).
    fn offer(&mut self, candidate: &Model) -> bool {
        let mask = inliers(candidate, self.points, self.tolerance);
        if mask.count_ones() > self.best.count_ones() {
            self.best = mask;
            return self.best.count_ones() as usize == self.points.len();
        }
        false
    }
}

fn moments_of(points: &[Point3<f64>], mask: u32) -> PositionMoments {
    let mut moments = PositionMoments::new(points[mask.trailing_zeros() as usize]);
    for (i, p) in points.iter().enumerate() {
        if mask & (1 << i) != 0 {
            moments.add(p);
        }
    }
    moments
}

/// A model with the members it explains.
#[derive(Clone, Debug, PartialEq)]
pub struct Fit {
    pub model: Model,
    /// Bit i set when member i is an inlier.
    pub inliers: u32,
}

impl Fit {
    #[must_use]
    pub fn count(&self) -> usize {
        self.inliers.count_ones() as usize
    }
}

/// Refines a model by least squares over the inliers of a minimal-subset
/// candidate, then recounts (twice: the refit can gain members).
fn refine(
    kind: ConstraintKind,
    mut mask: u32,
    points: &[Point3<f64>],
    tolerance: f64,
) -> Option<Fit> {
    let mut model = None;
    for _ in 0..2 {
        if mask == 0 {
            return None;
        }
        let moments = moments_of(points, mask);
        let m = match kind {
            ConstraintKind::Point => Model::Point {
                center: moments.mean(),
            },
            ConstraintKind::Belt => {
                let (point, direction, _) = moments.line();
                Model::Line { point, direction }
            }
            ConstraintKind::Table => {
                let (point, normal, _) = moments.plane();
                Model::Plane { point, normal }
            }
            ConstraintKind::Fixture => return None,
        };
        mask = inliers(&m, points, tolerance);
        model = Some(m);
    }
    model.map(|model| Fit {
        model,
        inliers: mask,
    })
}

/// Eq. (1), robustly: the centre candidate (each member) with the most
/// members within τ, refined to their centroid.
#[must_use]
pub fn best_point(points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<Fit> {
    let mut most = MostInliers::new(points, tol.shape);
    for c in points {
        if most.offer(&Model::Point { center: *c }) {
            break;
        }
    }
    refine(ConstraintKind::Point, most.best, points, tol.shape)
}

/// Eq. (2), robustly: the line through the pair of members with the most
/// members within τ, refined by least squares.
#[must_use]
pub fn best_line(points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<Fit> {
    let mut most = MostInliers::new(points, tol.shape);
    'search: for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            let Some(direction) = Unit::try_new(b - a, tol.shape) else {
                continue;
            };
            if most.offer(&Model::Line {
                point: *a,
                direction,
            }) {
                break 'search;
            }
        }
    }
    refine(ConstraintKind::Belt, most.best, points, tol.shape)
}

/// Eq. (3), robustly: the plane through the triple of members with the most
/// members within τ, refined by least squares.
#[must_use]
pub fn best_plane(points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<Fit> {
    let mut most = MostInliers::new(points, tol.shape);
    'search: for (i, a) in points.iter().enumerate() {
        for (j, b) in points.iter().enumerate().skip(i + 1) {
            let ab = b - a;
            let ab_len = ab.norm();
            if ab_len < tol.shape {
                continue;
            }
            for c in &points[j + 1..] {
                let cross = ab.cross(&(c - a));
                // c must lie farther than τ from the line ab.
                if cross.norm() < tol.shape * ab_len {
                    continue;
                }
                if most.offer(&Model::Plane {
                    point: *a,
                    normal: Unit::new_normalize(cross),
                }) {
                    break 'search;
                }
            }
        }
    }
    refine(ConstraintKind::Table, most.best, points, tol.shape)
}

/// Lagrange–Gauss reduction of a 2-D lattice basis: afterwards |s₁| ≤ |s₂|
/// and |s₁·s₂| ≤ |s₁|²/2, so rounding lattice coordinates finds the nearest
/// node.
fn gauss_reduce(mut s1: Vector3<f64>, mut s2: Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    for _ in 0..32 {
        if s2.norm_squared() < s1.norm_squared() {
            std::mem::swap(&mut s1, &mut s2);
        }
        let mu = (s1.dot(&s2) / s1.norm_squared()).round();
        if mu == 0.0 {
            break;
        }
        s2 -= s1 * mu;
    }
    (s1, s2)
}

/// A lattice fit with the node index of each member.
#[derive(Clone, Debug, PartialEq)]
pub struct LatticeFit {
    pub lattice: Lattice,
    pub inliers: u32,
    /// The node (n, m) of each member (meaningful for inliers).
    pub indices: [(i32, i32); MAX_MEMBERS],
}

fn assign(
    lattice: &Lattice,
    points: &[Point3<f64>],
    tolerance: f64,
) -> (u32, [(i32, i32); MAX_MEMBERS], f64) {
    let mut mask = 0u32;
    let mut indices = [(0, 0); MAX_MEMBERS];
    let mut residual_sum = 0.0;
    let Some(dual) = lattice.dual() else {
        return (mask, indices, residual_sum);
    };
    for (i, p) in points.iter().enumerate().take(MAX_MEMBERS) {
        if let Some((nm, r)) = lattice.nearest_with(&dual, p) {
            indices[i] = nm;
            if r <= tolerance {
                mask |= 1 << i;
                residual_sum += r;
            }
        }
    }
    (mask, indices, residual_sum)
}

/// Eq. (4), robustly. Candidate spans are the shortest pairwise differences
/// (at least `min_span` long): s₁ one of the three shortest, s₂ the shortest
/// not parallel to it, Gauss-reduced. Each member is tried as the origin
/// and the candidate explaining the most members within 2τ_g wins; it is
/// refined by least squares over the integer indices and recounted within
/// τ_g. The result is oriented (s₁ the span nearer the world x axis and
/// pointing along +x, s₁ × s₂ along +z) and its origin moved to the lowest
/// indices of the inliers.
#[must_use]
pub fn best_lattice(points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<LatticeFit> {
    let points = &points[..points.len().min(MAX_MEMBERS)];
    if points.len() < min_support(ConstraintKind::Fixture) {
        return None;
    }
    let min_span_sq = tol.min_span * tol.min_span;
    let mut storage = [Vector3::zeros(); MAX_MEMBERS * (MAX_MEMBERS - 1) / 2];
    let mut count = 0;
    for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            let d = b - a;
            if d.norm_squared() >= min_span_sq {
                storage[count] = d;
                count += 1;
            }
        }
    }
    let diffs = &storage[..count];
    let loose = 2.0 * tol.lattice;
    let mut best: Option<(u32, f64, Lattice)> = None;
    for a in three_shortest(diffs)
        .into_iter()
        .filter(|&a| a != usize::MAX)
    {
        let Some((s1, s2)) = span_pair(diffs, a, tol, loose) else {
            continue;
        };
        for origin in points {
            let lattice = Lattice {
                origin: *origin,
                span1: s1,
                span2: s2,
            };
            let (mask, _, residual) = assign(&lattice, points, loose);
            let better = best.as_ref().is_none_or(|(m, r, _)| {
                mask.count_ones() > m.count_ones()
                    || (mask.count_ones() == m.count_ones() && residual < *r)
            });
            if better {
                best = Some((mask, residual, lattice));
            }
        }
    }
    let (mask, _, lattice) = best?;
    let (lattice, mask, indices) = refine_lattice(lattice, mask, points, [loose, tol.lattice])?;
    if lattice.span1.norm() < tol.min_span || lattice.span2.norm() < tol.min_span {
        return None;
    }
    Some(orient(lattice, mask, indices, points.len()))
}

/// The indices of the three shortest differences (ties: the first;
/// `usize::MAX` where there are fewer), without sorting.
fn three_shortest(diffs: &[Vector3<f64>]) -> [usize; 3] {
    let length = |i: usize| diffs[i].norm_squared();
    let mut shortest = [usize::MAX; 3];
    for i in 0..diffs.len() {
        let mut candidate = i;
        for slot in &mut shortest {
            if *slot == usize::MAX || length(candidate) < length(*slot) {
                std::mem::swap(slot, &mut candidate);
                if candidate == usize::MAX {
                    break;
                }
            }
        }
    }
    shortest
}

/// The spans s₁ = `diffs[a]` and s₂, the shortest difference not parallel
/// to it, Gauss-reduced; `None` when s₁ does not recur (within `loose`)
/// or either span is under `min_span`.
fn span_pair(
    diffs: &[Vector3<f64>],
    a: usize,
    tol: &SelectionTolerances,
    loose: f64,
) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let loose_sq = loose * loose;
    let s1 = &diffs[a];
    // On a lattice with two rows and two columns each of two nodes, a
    // span recurs: some other difference is ±s₁ (within 2τ_g).
    let recurs = diffs.iter().enumerate().any(|(b, d)| {
        b != a && ((d - s1).norm_squared() <= loose_sq || (d + s1).norm_squared() <= loose_sq)
    });
    if !recurs {
        return None;
    }
    let s1_unit = Unit::try_new(*s1, 1e-12)?;
    // s₂: the shortest difference not parallel to s₁.
    let mut s2: Option<Vector3<f64>> = None;
    for (b, d) in diffs.iter().enumerate() {
        let perpendicular = d - s1_unit.into_inner() * d.dot(&s1_unit);
        if b != a
            && perpendicular.norm() >= tol.min_span
            && s2.is_none_or(|s| d.norm_squared() < s.norm_squared())
        {
            s2 = Some(*d);
        }
    }
    let (s1, s2) = gauss_reduce(*s1, s2?);
    if s1.norm() < tol.min_span || s2.norm() < tol.min_span {
        return None;
    }
    Some((s1, s2))
}

/// Each member's integer indices (n, m) on a lattice.
type LatticeIndices = [(i32, i32); MAX_MEMBERS];

/// Least squares over the integer indices of the members in `mask`, then
/// the members recounted, once per tolerance in turn.
fn refine_lattice(
    mut lattice: Lattice,
    mut mask: u32,
    points: &[Point3<f64>],
    tolerances: [f64; 2],
) -> Option<(Lattice, u32, LatticeIndices)> {
    let mut indices;
    (_, indices, _) = assign(&lattice, points, tolerances[0]);
    for tolerance in tolerances {
        let mut moments = LatticeMoments::new(lattice.origin);
        for (i, p) in points.iter().enumerate() {
            if mask & (1 << i) != 0 {
                moments.add(indices[i].0, indices[i].1, p);
            }
        }
        lattice = moments.solve()?;
        (mask, indices, _) = assign(&lattice, points, tolerance);
    }
    Some((lattice, mask, indices))
}

/// Orients a lattice canonically and moves its origin to the lowest indices.
fn orient(
    mut lattice: Lattice,
    mask: u32,
    mut indices: [(i32, i32); MAX_MEMBERS],
    len: usize,
) -> LatticeFit {
    if lattice.span2.x.abs() > lattice.span1.x.abs() {
        std::mem::swap(&mut lattice.span1, &mut lattice.span2);
        for nm in &mut indices {
            *nm = (nm.1, nm.0);
        }
    }
    if lattice.span1.x < 0.0 {
        lattice.span1 = -lattice.span1;
        for nm in &mut indices {
            nm.0 = -nm.0;
        }
    }
    if lattice.span1.cross(&lattice.span2).z < 0.0 {
        lattice.span2 = -lattice.span2;
        for nm in &mut indices {
            nm.1 = -nm.1;
        }
    }
    let inlier_indices = || {
        (0..len)
            .filter(|i| mask & (1 << i) != 0)
            .map(|i| indices[i])
    };
    let n_min = inlier_indices().map(|nm| nm.0).min().unwrap_or(0);
    let m_min = inlier_indices().map(|nm| nm.1).min().unwrap_or(0);
    lattice.origin += lattice.span1 * f64::from(n_min) + lattice.span2 * f64::from(m_min);
    for nm in &mut indices {
        *nm = (nm.0 - n_min, nm.1 - m_min);
    }
    LatticeFit {
        lattice,
        inliers: mask,
        indices,
    }
}

/// The number of members more than `apart` from every earlier counted one.
fn distinct_positions(points: &[Point3<f64>], mask: u32, apart: f64) -> usize {
    let mut chosen = 0u32;
    for (i, p) in points.iter().enumerate() {
        if mask & (1 << i) == 0 {
            continue;
        }
        let far = points
            .iter()
            .enumerate()
            .filter(|(j, _)| chosen & (1 << j) != 0)
            .all(|(_, q)| (p - q).norm() > apart);
        if far {
            chosen |= 1 << i;
        }
    }
    chosen.count_ones() as usize
}

/// The outcome of model selection.
#[derive(Clone, Debug, PartialEq)]
pub struct Selection {
    pub model: Model,
    pub inliers: u32,
    /// For a fixture: the node of each member.
    pub indices: Option<[(i32, i32); MAX_MEMBERS]>,
}

impl Selection {
    #[must_use]
    pub fn count(&self) -> usize {
        self.inliers.count_ones() as usize
    }
}

/// The fixture candidate on its own, with its admissibility (used to upgrade
/// a belt or table to a fixture without a full selection).
#[must_use]
pub fn admissible_fixture(points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<Selection> {
    let fit = best_lattice(points, tol)?;
    let count = fit.inliers.count_ones() as usize;
    if count < tol.need(ConstraintKind::Fixture, points.len()) {
        return None;
    }
    let nodes = || {
        (0..points.len())
            .filter(|i| fit.inliers & (1 << i) != 0)
            .map(|i| fit.indices[i])
    };
    let distinct_n = nodes().any(|nm| nm.0 != 0);
    let distinct_m = nodes().any(|nm| nm.1 != 0);
    // After `orient` the lowest indices are 0, so a non-zero index means at
    // least two distinct values.
    if !(distinct_n && distinct_m) {
        return None;
    }
    // A fine or skewed lattice fits anything: a random position lies within
    // τ_g of a node with chance π·τ_g²/|s₁ × s₂|. Require that chance to be
    // at most 1/10, and the spans to be at least 45° apart.
    let (s1, s2) = (&fit.lattice.span1, &fit.lattice.span2);
    if !(tol.along_support(s1) && tol.along_support(s2)) {
        return None;
    }
    let area = s1.cross(s2).norm();
    if area < 10.0 * std::f64::consts::PI * tol.lattice * tol.lattice
        || area < MIN_SPAN_SINE * s1.norm() * s2.norm()
    {
        return None;
    }
    // The members must cover a quarter of the nodes of their index range.
    let (n_max, m_max) = nodes().fold((0, 0), |(a, b), nm| (a.max(nm.0), b.max(nm.1)));
    let range_nodes = (i64::from(n_max) + 1) * (i64::from(m_max) + 1);
    let mut distinct = 0i64;
    for (k, nm) in nodes().enumerate() {
        if nodes().take(k).all(|other| other != nm) {
            distinct += 1;
        }
    }
    if 4 * distinct < range_nodes {
        return None;
    }
    // Two rows and two columns each hold two distinct nodes: no collinear
    // set of members is a fixture (a line through a lattice meets each row
    // or each column at most once).
    let mut rows = 0;
    let mut columns = 0;
    for (k, nm) in nodes().enumerate() {
        let first_of_row = nodes().take(k).all(|o| o.1 != nm.1);
        if first_of_row && nodes().filter(|o| o.1 == nm.1 && o.0 != nm.0).count() >= 1 {
            rows += 1;
        }
        let first_of_column = nodes().take(k).all(|o| o.0 != nm.0);
        if first_of_column && nodes().filter(|o| o.0 == nm.0 && o.1 != nm.1).count() >= 1 {
            columns += 1;
        }
    }
    if rows < 2 || columns < 2 {
        return None;
    }
    Some(Selection {
        model: Model::Lattice(fit.lattice),
        inliers: fit.inliers,
        indices: Some(fit.indices),
    })
}

/// Selects the kind that explains `points` by the rule in the module doc.
#[must_use]
pub fn select(points: &[Point3<f64>], tol: &SelectionTolerances) -> Option<Selection> {
    let points = &points[..points.len().min(MAX_MEMBERS)];
    let len = points.len();
    let plain = |fit: Fit| Selection {
        model: fit.model,
        inliers: fit.inliers,
        indices: None,
    };
    let mut best: Option<Selection> = None;
    // Once a kind explains every member no later kind can explain more, so
    // the remaining fits are skipped.
    let done = |best: &Option<Selection>| best.as_ref().is_some_and(|b| b.count() == len);
    let consider = |best: &mut Option<Selection>, candidate: Option<Selection>| {
        if let Some(c) = candidate {
            let replace = best
                .as_ref()
                .is_none_or(|b| c.count() >= b.count() + prefer_more_inliers(len));
            if replace {
                *best = Some(c);
            }
        }
    };
    consider(
        &mut best,
        best_point(points, tol)
            .filter(|f| f.count() >= tol.need(ConstraintKind::Point, len))
            .map(plain),
    );
    if done(&best) {
        return best;
    }
    consider(&mut best, admissible_fixture(points, tol));
    if done(&best) {
        return best;
    }
    consider(
        &mut best,
        best_line(points, tol)
            .filter(|f| {
                f.count() >= tol.need(ConstraintKind::Belt, len)
                    && distinct_positions(points, f.inliers, tol.lattice) >= 3
                    && matches!(&f.model, Model::Line { direction, .. }
                        if tol.along_support(direction))
            })
            .map(plain),
    );
    if done(&best) {
        return best;
    }
    consider(
        &mut best,
        best_plane(points, tol)
            .filter(|f| {
                if f.count() < tol.need(ConstraintKind::Table, len) {
                    return false;
                }
                if !matches!(&f.model, Model::Plane { normal, .. } if tol.facing_support(normal)) {
                    return false;
                }
                // Not all within τ of one line: at least two distinct
                // inliers (more than τ apart; one among four members) are
                // off the best line through the inliers.
                let mut subset = [Point3::origin(); MAX_MEMBERS];
                let mut n = 0;
                for (i, p) in points.iter().enumerate() {
                    if f.inliers & (1 << i) != 0 {
                        subset[n] = *p;
                        n += 1;
                    }
                }
                let subset = &subset[..n];
                let on_line = best_line(subset, tol).map_or(0, |l| l.inliers);
                let off = !on_line & ((1u32 << n) - 1);
                distinct_positions(subset, off, tol.shape) >= prefer_more_inliers(len)
            })
            .map(plain),
    );
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tol() -> SelectionTolerances {
        SelectionTolerances::new(0.12, 0.002)
    }

    /// A deterministic ±1 mm jitter.
    fn jitter(i: usize) -> Vector3<f64> {
        let f = |k: usize| (((i * 7919 + k * 104_729) % 1000) as f64 / 1000.0 - 0.5) * 0.002;
        Vector3::new(f(1), f(2), f(3))
    }

    fn kind_of(points: &[Point3<f64>]) -> Option<ConstraintKind> {
        select(points, &tol()).map(|s| s.model.kind())
    }

    #[test]
    fn two_close_positions_are_a_point_and_two_far_ones_nothing() {
        let a = Point3::new(0.5, 0.2, 0.1);
        assert_eq!(kind_of(&[a, a + jitter(1)]), Some(ConstraintKind::Point));
        assert_eq!(kind_of(&[a, a + Vector3::new(0.3, 0.0, 0.0)]), None);
    }

    #[test]
    fn kinds_are_chosen_most_specific_first() {
        let on_line: Vec<_> = [0.0, 0.13, 0.41]
            .iter()
            .enumerate()
            .map(|(i, t)| Point3::new(*t, 0.3 * t, 0.8) + jitter(i))
            .collect();
        assert_eq!(kind_of(&on_line), Some(ConstraintKind::Belt));
        let on_plane: Vec<_> = [(0.0, 0.0), (0.3, 0.05), (0.1, 0.4), (0.45, 0.35)]
            .iter()
            .enumerate()
            .map(|(i, (x, y))| Point3::new(*x, *y, 0.7) + jitter(i))
            .collect();
        assert_eq!(kind_of(&on_plane), Some(ConstraintKind::Table));
        let grid: Vec<_> = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1)]
            .iter()
            .enumerate()
            .map(|(i, (n, m))| {
                Point3::new(0.2 + 0.1 * f64::from(*n), 0.1 * f64::from(*m), 0.7) + jitter(i)
            })
            .collect();
        assert_eq!(kind_of(&grid[..3]), Some(ConstraintKind::Belt));
        // Three in a row and one off it: among four members one more is
        // enough for the table.
        assert_eq!(kind_of(&grid[..4]), Some(ConstraintKind::Table));
        // Among five, a single member off the belt is an outlier.
        let mut belt_and_outlier: Vec<_> = [0.0, 0.13, 0.41, 0.3]
            .iter()
            .enumerate()
            .map(|(i, t)| Point3::new(*t, 0.3 * t, 0.8) + jitter(i))
            .collect();
        belt_and_outlier.push(Point3::new(0.2, 0.4, 0.8));
        assert_eq!(kind_of(&belt_and_outlier), Some(ConstraintKind::Belt));
        assert_eq!(kind_of(&grid), Some(ConstraintKind::Fixture));
    }

    #[test]
    fn a_wall_is_no_table_and_a_vertical_line_no_belt_given_the_support() {
        let up = SelectionTolerances::new(0.12, 0.002).with_support(Vector3::z_axis(), 0.35);
        let wall: Vec<_> = [(0.0, 0.0), (0.3, 0.05), (0.1, 0.4), (0.45, 0.35)]
            .iter()
            .enumerate()
            .map(|(i, (x, z))| Point3::new(*x, 0.5, 0.5 + *z) + jitter(i))
            .collect();
        assert_eq!(kind_of(&wall), Some(ConstraintKind::Table));
        assert_eq!(select(&wall, &up).map(|s| s.model.kind()), None);
        let pole: Vec<_> = [0.0, 0.13, 0.41]
            .iter()
            .enumerate()
            .map(|(i, z)| Point3::new(0.2, 0.1, 0.5 + z) + jitter(i))
            .collect();
        assert_eq!(kind_of(&pole), Some(ConstraintKind::Belt));
        assert_eq!(select(&pole, &up).map(|s| s.model.kind()), None);
        let floor: Vec<_> = wall.iter().map(|p| Point3::new(p.x, p.z, 0.7)).collect();
        assert_eq!(
            select(&floor, &up).map(|s| s.model.kind()),
            Some(ConstraintKind::Table)
        );
    }

    #[test]
    fn a_point_and_one_outlier_is_not_a_belt() {
        let a = Point3::new(0.5, 0.2, 0.1);
        let points = [
            a,
            a + jitter(1),
            a + Vector3::new(0.3, 0.1, 0.0),
            a + jitter(2),
        ];
        assert_eq!(kind_of(&points), Some(ConstraintKind::Point));
        assert_eq!(kind_of(&points[..3]), None);
    }

    #[test]
    fn lattice_fit_recovers_spans_from_a_shuffled_fill() {
        let s1 = Vector3::new(0.1, 0.02, 0.0);
        let s2 = Vector3::new(-0.015, 0.08, 0.0);
        let v = Point3::new(1.0, -0.5, 0.3);
        let order = [(2, 3), (0, 0), (1, 2), (2, 0), (0, 3), (1, 1), (2, 2)];
        let points: Vec<_> = order
            .iter()
            .enumerate()
            .map(|(i, (n, m))| v + s1 * f64::from(*n) + s2 * f64::from(*m) + jitter(i))
            .collect();
        let fit = best_lattice(&points, &tol()).expect("a lattice");
        assert_eq!(fit.inliers.count_ones(), 7);
        assert!((fit.lattice.span1 - s1).norm() < 0.002, "{:?}", fit.lattice);
        assert!((fit.lattice.span2 - s2).norm() < 0.002, "{:?}", fit.lattice);
        assert!((fit.lattice.origin - v).norm() < 0.002);
        for (i, nm) in order.iter().enumerate() {
            assert_eq!(fit.indices[i], *nm);
        }
    }

    #[test]
    fn moments_fit_a_line_and_a_plane() {
        let mut m = PositionMoments::new(Point3::new(1.0, 1.0, 1.0));
        for k in 0..10 {
            let t = f64::from(k) * 0.1;
            m.add(&Point3::new(1.0 + t, 2.0 + 2.0 * t, 0.5));
        }
        let (_, direction, rms) = m.line();
        let expected = Vector3::new(1.0, 2.0, 0.0).normalize();
        assert!((direction.into_inner() - expected).norm() < 1e-9);
        assert!(rms < 1e-6);
        let mut m = PositionMoments::new(Point3::origin());
        for (x, y) in [(0.0, 0.0), (0.3, 0.1), (-0.2, 0.4), (0.5, -0.3)] {
            m.add(&Point3::new(x, y, 0.5 + 0.1 * x));
        }
        let (point, normal, rms) = m.plane();
        let expected = Vector3::new(-0.1, 0.0, 1.0).normalize();
        assert!((normal.into_inner() - expected).norm() < 1e-9);
        assert!(((point - Point3::new(0.0, 0.0, 0.5)).dot(&expected)).abs() < 1e-9);
        assert!(rms < 1e-6);
    }
}
