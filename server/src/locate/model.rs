//! Offline preparation of a CAD model (docs/pose-estimation.md, inputs): surface
//! samples with outward normals, the diameter, the symmetry axis and the
//! distinctive points that break it, the PPF table and per-view visibility.

use nalgebra::{Matrix3, Point3, Unit, Vector3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ppf::{PpfTable, Quantizer};
use super::sampling::SplitMix64;
use super::voxel::{KeyIndex, cell_of, sorted_by_voxel};
use crate::maths::{dot, norm2, sorted_eigen, sub};

/// How a model is prepared. Lengths are ratios of the model diameter D.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelParams {
    /// Voting sampling step s ÷ D (distance bin of the pair feature).
    pub sampling_ratio: f32,
    /// Fine sampling step ÷ D, for ICP and verification.
    pub fine_ratio: f32,
    /// Angle bins of the pair feature over [0, π] (15 → 12°).
    pub angle_bins: u32,
    /// Icosphere subdivisions of the view directions (2 → 162 views).
    pub view_subdivisions: u32,
    /// Fraction of surface points that must map onto the surface under
    /// rotation about an axis for the model to count as rotationally
    /// symmetric about it.
    pub symmetry_min_fraction: f32,
    /// Limits that keep a hostile mesh from exhausting the server.
    pub max_triangles: usize,
    /// Smallest and largest accepted diameter, metres.
    pub min_diameter: f32,
    pub max_diameter: f32,
}

impl Default for ModelParams {
    fn default() -> Self {
        Self {
            sampling_ratio: 0.05,
            fine_ratio: 0.025,
            angle_bins: 15,
            view_subdivisions: 2,
            symmetry_min_fraction: 0.8,
            max_triangles: 2_000_000,
            min_diameter: 0.002,
            max_diameter: 5.0,
        }
    }
}

/// Why a mesh cannot be prepared.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("the mesh has no triangles")]
    Empty,
    #[error("vertex {index} is not finite")]
    NonFiniteVertex { index: usize },
    #[error("triangle {triangle} refers to vertex {index}, but the mesh has {vertices} vertices")]
    BadIndex {
        triangle: usize,
        index: u32,
        vertices: usize,
    },
    #[error("the mesh has {triangles} triangles, more than the limit {limit}")]
    TooManyTriangles { triangles: usize, limit: usize },
    #[error("the mesh has zero surface area")]
    ZeroArea,
    #[error("the model diameter {diameter} m is outside [{min}, {max}] m")]
    BadDiameter { diameter: f32, min: f32, max: f32 },
    #[error("the model has {count} reference points, more than the limit {limit}")]
    TooManyReferencePoints { count: usize, limit: usize },
    #[error("invalid parameters: {0}")]
    BadParams(&'static str),
    #[error("the mesh cannot be indexed for ray casting: {0}")]
    Mesh(String),
}

/// A symmetry axis in the object frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Symmetry {
    pub(crate) point: [f32; 3],
    pub(crate) axis: [f32; 3],
}

/// A model ready for `locate`: all arrays are object-frame f32.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PreparedModel {
    pub(crate) diameter: f32,
    /// Voting step s.
    pub(crate) step: f32,
    pub(crate) fine_step: f32,
    pub(crate) centroid: [f32; 3],
    pub(crate) fine_pts: Vec<[f32; 3]>,
    pub(crate) fine_nrm: Vec<[f32; 3]>,
    /// Indices of fine points that break the rotational symmetry.
    pub(crate) distinctive: Vec<u32>,
    pub(crate) vote_pts: Vec<[f32; 3]>,
    pub(crate) vote_nrm: Vec<[f32; 3]>,
    pub(crate) symmetry: Option<Symmetry>,
    pub(crate) ref_pts: Vec<[f32; 3]>,
    pub(crate) ref_nrm: Vec<[f32; 3]>,
    pub(crate) table: PpfTable,
    pub(crate) views: Vec<[f32; 3]>,
    /// views × words bitset: bit i of view v set when fine point i is seen
    /// from direction v (object frame, pointing from the object to the camera).
    pub(crate) visibility: Vec<u64>,
    pub(crate) words: usize,
}

/// The model's surface sampled at the fine step (ICP and verification) and
/// at the voting step s (the pair table), metres, object frame.
struct Sampled {
    step: f32,
    fine_step: f32,
    fine_pts: Vec<[f32; 3]>,
    fine_nrm: Vec<[f32; 3]>,
    vote_pts: Vec<[f32; 3]>,
    vote_nrm: Vec<[f32; 3]>,
}

impl Sampled {
    fn new(
        vertices: &[Point3<f32>],
        tris: &[[u32; 3]],
        diameter: f32,
        params: &ModelParams,
    ) -> Result<Self, ModelError> {
        let step = params.sampling_ratio * diameter;
        let fine_step = params.fine_ratio * diameter;
        let (dense, dense_nrm) = sample_surface(vertices, tris, fine_step)?;
        let (fine_pts, fine_nrm) = downsample(&dense, &dense_nrm, fine_step);
        let (vote_pts, vote_nrm) = downsample(&dense, &dense_nrm, step);
        Ok(Self {
            step,
            fine_step,
            fine_pts,
            fine_nrm,
            vote_pts,
            vote_nrm,
        })
    }

    /// The distinctive fine points (indices) and the reference points and
    /// normals of the pair table: for a symmetric model, the voting points
    /// that break its symmetry (and none distinctive otherwise), else every
    /// voting point.
    fn references(
        &self,
        symmetry: Option<&Symmetry>,
        grid: &PointGrid,
    ) -> (Vec<u32>, Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (fine_pts, fine_nrm) = (&self.fine_pts, &self.fine_nrm);
        match symmetry {
            Some(sym) => {
                let distinctive: Vec<u32> = (0..fine_pts.len())
                    .filter(|&i| {
                        is_distinctive(&fine_pts[i], &fine_nrm[i], sym, grid, fine_pts, fine_nrm)
                    })
                    .map(|i| i as u32)
                    .collect();
                let (rp, rn) = symmetric_references(
                    &self.vote_pts,
                    &self.vote_nrm,
                    sym,
                    self.step,
                    grid,
                    fine_pts,
                    fine_nrm,
                );
                (distinctive, rp, rn)
            }
            None => (Vec::new(), self.vote_pts.clone(), self.vote_nrm.clone()),
        }
    }
}

/// What the model's views see of its own mesh: the view directions
/// (object frame, unit) and the lengths the visibility test reads (m).
struct Seen<'a> {
    mesh: &'a TriMesh,
    views: &'a [[f32; 3]],
    fine_step: f32,
    diameter: f32,
}

impl Seen<'_> {
    /// The pair table of the reference points against the voting points,
    /// keeping only pairs that some view sees together.
    fn pair_table(
        &self,
        sampled: &Sampled,
        ref_pts: &[[f32; 3]],
        ref_nrm: &[[f32; 3]],
        angle_bins: u32,
    ) -> PpfTable {
        let (mesh, views) = (self.mesh, self.views);
        let (fine_step, diameter) = (self.fine_step, self.diameter);
        let (vote_pts, vote_nrm) = (&sampled.vote_pts, &sampled.vote_nrm);
        let ref_views = view_masks(mesh, views, ref_pts, ref_nrm, fine_step, diameter);
        let vote_views = view_masks(mesh, views, vote_pts, vote_nrm, fine_step, diameter);
        let vw = views.len().div_ceil(64);
        let co_visible = |r: usize, i: usize| {
            (0..vw).any(|w| ref_views[r * vw + w] & vote_views[i * vw + w] != 0)
        };
        let quant = Quantizer::new(sampled.step, diameter, angle_bins.max(3));
        PpfTable::build(ref_pts, ref_nrm, vote_pts, vote_nrm, quant, co_visible)
    }

    /// The views × words bitset of which fine points each view sees, and
    /// its words per view.
    fn visibility(&self, sampled: &Sampled) -> (Vec<u64>, usize) {
        let (fine_pts, fine_nrm) = (&sampled.fine_pts, &sampled.fine_nrm);
        let words = fine_pts.len().div_ceil(64);
        let visibility: Vec<u64> = self
            .views
            .par_iter()
            .flat_map_iter(|v| {
                view_bits(
                    self.mesh,
                    v,
                    fine_pts,
                    fine_nrm,
                    self.fine_step,
                    self.diameter,
                    words,
                )
            })
            .collect();
        (visibility, words)
    }
}

impl PreparedModel {
    /// Prepares a mesh given in metres in the object frame.
    pub fn prepare(
        vertices: &[Point3<f32>],
        triangles: &[[u32; 3]],
        params: &ModelParams,
    ) -> Result<Self, ModelError> {
        validate(vertices, triangles, params)?;
        let tris = oriented(vertices, triangles);
        let diameter = diameter_of(vertices, &tris);
        if !(params.min_diameter..=params.max_diameter).contains(&diameter) {
            return Err(ModelError::BadDiameter {
                diameter,
                min: params.min_diameter,
                max: params.max_diameter,
            });
        }
        let sampled = Sampled::new(vertices, &tris, diameter, params)?;
        let centroid = mean(&sampled.fine_pts);
        let grid = PointGrid::new(&sampled.fine_pts, 1.5 * sampled.fine_step);
        let symmetry = detect_symmetry(
            &sampled.fine_pts,
            &sampled.fine_nrm,
            centroid,
            &grid,
            params,
        );
        let (distinctive, ref_pts, ref_nrm) = sampled.references(symmetry.as_ref(), &grid);
        if ref_pts.len() > u16::MAX as usize {
            return Err(ModelError::TooManyReferencePoints {
                count: ref_pts.len(),
                limit: u16::MAX as usize,
            });
        }
        let mesh =
            TriMesh::new(vertices.to_vec(), tris).map_err(|e| ModelError::Mesh(e.to_string()))?;
        let views: Vec<[f32; 3]> = icosphere(params.view_subdivisions.min(4))
            .into_iter()
            .map(Into::into)
            .collect();
        let seen = Seen {
            mesh: &mesh,
            views: &views,
            fine_step: sampled.fine_step,
            diameter,
        };
        let table = seen.pair_table(&sampled, &ref_pts, &ref_nrm, params.angle_bins);
        let (visibility, words) = seen.visibility(&sampled);
        let Sampled {
            step,
            fine_step,
            fine_pts,
            fine_nrm,
            vote_pts,
            vote_nrm,
        } = sampled;

        Ok(Self {
            diameter,
            step,
            fine_step,
            centroid,
            fine_pts,
            fine_nrm,
            distinctive,
            vote_pts,
            vote_nrm,
            symmetry,
            ref_pts,
            ref_nrm,
            table,
            views,
            visibility,
            words,
        })
    }

    /// How far the surface reaches past the plane through `point` along its
    /// unit normal `n` (object frame), metres; 0 when none of it does.
    pub(crate) fn reach_past(&self, point: &[f32; 3], n: &[f32; 3]) -> f32 {
        self.fine_pts
            .iter()
            .map(|p| (p[0] - point[0]) * n[0] + (p[1] - point[1]) * n[1] + (p[2] - point[2]) * n[2])
            .fold(0.0, f32::max)
    }

    /// The largest distance between two surface points, metres.
    #[must_use]
    pub fn diameter(&self) -> f32 {
        self.diameter
    }

    /// The part's extent along its thinnest principal axis (metres): the
    /// thickness of a plate or a washer, the width of a pin.
    #[must_use]
    pub fn thinnest_extent(&self) -> f32 {
        let (_, axes) = self.principal_axes();
        let axis = axes.column(0).into_owned().cast::<f32>();
        let (lo, hi) =
            self.fine_pts
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                    let t = Vector3::from(*p).dot(&axis);
                    (lo.min(t), hi.max(t))
                });
        if hi >= lo { hi - lo } else { 0.0 }
    }

    /// Standard deviations of the surface along its principal axes,
    /// ascending (metres).
    #[must_use]
    pub fn principal_spreads(&self) -> [f32; 3] {
        self.principal_axes().0.map(|v| v.max(0.0).sqrt() as f32)
    }

    /// Eigen-decomposition of the surface samples' covariance, ascending.
    pub(crate) fn principal_axes(&self) -> ([f64; 3], Matrix3<f64>) {
        let c = Vector3::from(self.centroid).cast::<f64>();
        let mut cov = Matrix3::<f64>::zeros();
        for p in &self.fine_pts {
            let d = Vector3::from(*p).cast::<f64>() - c;
            cov += d * d.transpose();
        }
        sorted_eigen(&(cov / self.fine_pts.len().max(1) as f64))
    }

    /// Fine surface samples (ICP and verification).
    #[must_use]
    pub fn surface_points(&self) -> usize {
        self.fine_pts.len()
    }

    /// Samples at the voting step.
    #[must_use]
    pub fn voting_points(&self) -> usize {
        self.vote_pts.len()
    }

    /// Model reference points of the pair table (symmetry-reduced).
    #[must_use]
    pub fn reference_points(&self) -> usize {
        self.ref_pts.len()
    }

    /// Entries of the pair table.
    #[must_use]
    pub fn table_entries(&self) -> usize {
        self.table.entries()
    }

    /// Fine points that break the rotational symmetry (e.g. a boss).
    #[must_use]
    pub fn distinctive_points(&self) -> usize {
        self.distinctive.len()
    }

    /// The axis of (near) rotational symmetry in the object frame, if any.
    #[must_use]
    pub fn symmetry_axis(&self) -> Option<Unit<Vector3<f32>>> {
        self.symmetry
            .as_ref()
            .map(|s| Unit::new_normalize(Vector3::from(s.axis)))
    }

    /// A point on the symmetry axis, object frame.
    #[must_use]
    pub fn symmetry_axis_point(&self) -> Option<Point3<f32>> {
        self.symmetry.as_ref().map(|s| Point3::from(s.point))
    }

    /// Fine surface points in the object frame (for ADD and tests).
    #[must_use]
    pub fn surface(&self) -> &[[f32; 3]] {
        &self.fine_pts
    }

    /// The view index nearest a direction in the object frame.
    pub(crate) fn nearest_view(&self, dir: &[f32; 3]) -> usize {
        let mut best = 0;
        let mut best_dot = f32::NEG_INFINITY;
        for (i, v) in self.views.iter().enumerate() {
            let d = dot(v, dir);
            if d > best_dot {
                best_dot = d;
                best = i;
            }
        }
        best
    }

    #[inline]
    pub(crate) fn visible(&self, view: usize, i: usize) -> bool {
        self.visibility[view * self.words + i / 64] >> (i % 64) & 1 == 1
    }
}

fn validate(
    vertices: &[Point3<f32>],
    triangles: &[[u32; 3]],
    params: &ModelParams,
) -> Result<(), ModelError> {
    if !(params.sampling_ratio > 0.005 && params.sampling_ratio <= 0.5) {
        return Err(ModelError::BadParams(
            "sampling_ratio must be in (0.005, 0.5]",
        ));
    }
    if !(params.fine_ratio > 0.004 && params.fine_ratio <= params.sampling_ratio) {
        return Err(ModelError::BadParams(
            "fine_ratio must be in (0.004, sampling_ratio]",
        ));
    }
    if !(3..=30).contains(&params.angle_bins) {
        return Err(ModelError::BadParams("angle_bins must be in 3..=30"));
    }
    if triangles.is_empty() {
        return Err(ModelError::Empty);
    }
    if triangles.len() > params.max_triangles {
        return Err(ModelError::TooManyTriangles {
            triangles: triangles.len(),
            limit: params.max_triangles,
        });
    }
    if let Some(index) = vertices
        .iter()
        .position(|v| !v.coords.iter().all(|c| c.is_finite()))
    {
        return Err(ModelError::NonFiniteVertex { index });
    }
    for (t, tri) in triangles.iter().enumerate() {
        if let Some(&index) = tri.iter().find(|&&i| i as usize >= vertices.len()) {
            return Err(ModelError::BadIndex {
                triangle: t,
                index,
                vertices: vertices.len(),
            });
        }
    }
    Ok(())
}

/// Triangles wound so that normals point outward (positive signed volume),
/// degenerate ones dropped.
fn oriented(vertices: &[Point3<f32>], triangles: &[[u32; 3]]) -> Vec<[u32; 3]> {
    let mut volume = 0.0f64;
    let c = vertices
        .iter()
        .fold(Vector3::<f64>::zeros(), |s, v| s + v.coords.cast::<f64>())
        / vertices.len().max(1) as f64;
    let mut out = Vec::with_capacity(triangles.len());
    for t in triangles {
        let [a, b, d] = t.map(|i| vertices[i as usize].coords.cast::<f64>() - c);
        let cross = (b - a).cross(&(d - a));
        if cross.norm_squared() <= 0.0 {
            continue;
        }
        volume += a.dot(&b.cross(&d));
        out.push(*t);
    }
    if volume < 0.0 {
        for t in &mut out {
            t.swap(1, 2);
        }
    }
    out
}

/// Largest distance between used vertices: exact over the extreme vertices
/// along 512 directions (the farthest pair is a pair of hull vertices).
fn diameter_of(vertices: &[Point3<f32>], triangles: &[[u32; 3]]) -> f32 {
    let mut used = vec![false; vertices.len()];
    for t in triangles {
        for &i in t {
            used[i as usize] = true;
        }
    }
    let pts: Vec<[f32; 3]> = vertices
        .iter()
        .zip(&used)
        .filter(|(_, u)| **u)
        .map(|(v, _)| [v.x, v.y, v.z])
        .collect();
    if pts.len() < 2 {
        return 0.0;
    }
    let candidates: Vec<usize> = if pts.len() <= 2000 {
        (0..pts.len()).collect()
    } else {
        let n = 512;
        let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
        let mut c: Vec<usize> = (0..n)
            .flat_map(|k| {
                let z = 1.0 - 2.0 * (k as f32 + 0.5) / n as f32;
                let r = (1.0 - z * z).sqrt();
                let dir = [
                    r * (golden * k as f32).cos(),
                    r * (golden * k as f32).sin(),
                    z,
                ];
                let (mut lo, mut hi) = (0, 0);
                let (mut lo_v, mut hi_v) = (f32::INFINITY, f32::NEG_INFINITY);
                for (i, p) in pts.iter().enumerate() {
                    let d = dot(p, &dir);
                    if d < lo_v {
                        lo_v = d;
                        lo = i;
                    }
                    if d > hi_v {
                        hi_v = d;
                        hi = i;
                    }
                }
                [lo, hi]
            })
            .collect();
        c.sort_unstable();
        c.dedup();
        c
    };
    let mut best = 0.0f32;
    for (k, &i) in candidates.iter().enumerate() {
        for &j in &candidates[k + 1..] {
            best = best.max(norm2(&sub(&pts[i], &pts[j])));
        }
    }
    best.sqrt()
}

/// Area-uniform random samples (seeded), about 8 per fine cell.
/// Points and their unit normals.
type Samples = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// (r, h) cell of the half-plane → normal clusters (Σ position, Σ normal, count).
type ProfileCells = std::collections::BTreeMap<(i32, i32), Vec<(Vector3<f64>, Vector3<f32>, u32)>>;

fn sample_surface(
    vertices: &[Point3<f32>],
    triangles: &[[u32; 3]],
    fine_step: f32,
) -> Result<Samples, ModelError> {
    let mut cum = Vec::with_capacity(triangles.len());
    let mut total = 0.0f64;
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize].coords);
        total += 0.5 * (b - a).cross(&(c - a)).norm() as f64;
        cum.push(total);
    }
    if total <= 0.0 {
        return Err(ModelError::ZeroArea);
    }
    let n = ((8.0 * total / (fine_step as f64 * fine_step as f64)) as usize).clamp(20_000, 600_000);
    let mut rng = SplitMix64::new(0x10c0_5eed);
    let mut pts = Vec::with_capacity(n);
    let mut nrm = Vec::with_capacity(n);
    for _ in 0..n {
        let u = rng.next_f32() as f64 * total;
        let t = cum.partition_point(|&c| c < u).min(triangles.len() - 1);
        let [a, b, c] = triangles[t].map(|i| vertices[i as usize].coords);
        let (r1, r2) = (rng.next_f32().sqrt(), rng.next_f32());
        let p = a * (1.0 - r1) + b * (r1 * (1.0 - r2)) + c * (r1 * r2);
        let nv = (b - a).cross(&(c - a)).normalize();
        pts.push([p.x, p.y, p.z]);
        nrm.push([nv.x, nv.y, nv.z]);
    }
    Ok((pts, nrm))
}

/// Voxel-grid downsampling that keeps one point per voxel and normal
/// cluster (normals > 30° apart stay separate, so thin walls and edges keep
/// both sides).
fn downsample(pts: &[[f32; 3]], nrm: &[[f32; 3]], step: f32) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let keyed = sorted_by_voxel(pts, 1.0 / step);
    let cos30 = 30f32.to_radians().cos();
    let mut out_p = Vec::new();
    let mut out_n = Vec::new();
    let mut clusters: Vec<([f64; 3], [f32; 3], u32)> = Vec::new();
    let mut start = 0;
    while start < keyed.len() {
        let key = keyed[start].0;
        let mut end = start;
        clusters.clear();
        while end < keyed.len() && keyed[end].0 == key {
            let i = keyed[end].1 as usize;
            let n = &nrm[i];
            match clusters.iter_mut().find(|c| {
                let m = norm2(&c.1).sqrt();
                m > 0.0 && dot(&c.1, n) / m > cos30
            }) {
                Some(c) => {
                    for a in 0..3 {
                        c.0[a] += pts[i][a] as f64;
                        c.1[a] += n[a];
                    }
                    c.2 += 1;
                }
                None => clusters.push((
                    [pts[i][0] as f64, pts[i][1] as f64, pts[i][2] as f64],
                    *n,
                    1,
                )),
            }
            end += 1;
        }
        for c in &clusters {
            let m = norm2(&c.1).sqrt();
            if m <= 0.0 {
                continue;
            }
            let k = c.2 as f64;
            out_p.push([
                (c.0[0] / k) as f32,
                (c.0[1] / k) as f32,
                (c.0[2] / k) as f32,
            ]);
            out_n.push([c.1[0] / m, c.1[1] / m, c.1[2] / m]);
        }
        start = end;
    }
    (out_p, out_n)
}

fn mean(pts: &[[f32; 3]]) -> [f32; 3] {
    let mut s = [0f64; 3];
    for p in pts {
        for a in 0..3 {
            s[a] += p[a] as f64;
        }
    }
    let n = pts.len().max(1) as f64;
    [(s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32]
}

/// A uniform hash grid over points for radius queries ≤ its cell size.
pub(crate) struct PointGrid {
    inv: f32,
    radius2: f32,
    starts: Vec<u32>,
    order: Vec<u32>,
    index: KeyIndex,
}

impl PointGrid {
    pub(crate) fn new(pts: &[[f32; 3]], cell: f32) -> Self {
        let inv = 1.0 / cell;
        let keyed = sorted_by_voxel(pts, inv);
        let mut index = KeyIndex::with_capacity(keyed.len());
        let mut starts = Vec::new();
        let mut order = Vec::with_capacity(keyed.len());
        for (j, &(k, i)) in keyed.iter().enumerate() {
            if j == 0 || keyed[j - 1].0 != k {
                index.insert(k, starts.len() as u32);
                starts.push(j as u32);
            }
            order.push(i);
        }
        starts.push(keyed.len() as u32);
        Self {
            inv,
            radius2: cell * cell,
            starts,
            order,
            index,
        }
    }

    /// Whether some point within the cell size of `p` has a normal within
    /// `cos_min` of `n`.
    pub(crate) fn has_match(
        &self,
        p: &[f32; 3],
        n: &[f32; 3],
        cos_min: f32,
        pts: &[[f32; 3]],
        nrm: &[[f32; 3]],
    ) -> bool {
        let c = cell_of(p, self.inv);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(cell) = self.index.get_cell([c[0] + dx, c[1] + dy, c[2] + dz]) else {
                        continue;
                    };
                    let (a, b) = (
                        self.starts[cell as usize] as usize,
                        self.starts[cell as usize + 1] as usize,
                    );
                    for &i in &self.order[a..b] {
                        let i = i as usize;
                        if norm2(&sub(&pts[i], p)) <= self.radius2 && dot(&nrm[i], n) >= cos_min {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }
}

/// Rotates a point and a normal by `angle` about an axis through `point`.
fn rotate_about(p: &[f32; 3], n: &[f32; 3], sym: &Symmetry, angle: f32) -> ([f32; 3], [f32; 3]) {
    let r =
        nalgebra::Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(sym.axis)), angle);
    let c = Vector3::from(sym.point);
    let q = r * (Vector3::from(*p) - c) + c;
    let m = r * Vector3::from(*n);
    (q.into(), m.into())
}

const TEST_ANGLES_DEG: [f32; 7] = [40.0, 85.0, 130.0, 175.0, 220.0, 265.0, 310.0];
const NORMAL_MATCH_DEG: f32 = 25.0;

fn self_similar_fraction(
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    sym: &Symmetry,
    grid: &PointGrid,
    angles: &[f32],
) -> f32 {
    let cos_min = NORMAL_MATCH_DEG.to_radians().cos();
    let stride = (pts.len() / 1500).max(1);
    let mut hits = 0usize;
    let mut total = 0usize;
    for i in (0..pts.len()).step_by(stride) {
        for &a in angles {
            let (q, m) = rotate_about(&pts[i], &nrm[i], sym, a.to_radians());
            total += 1;
            if grid.has_match(&q, &m, cos_min, pts, nrm) {
                hits += 1;
            }
        }
    }
    hits as f32 / total.max(1) as f32
}

fn is_distinctive(
    p: &[f32; 3],
    n: &[f32; 3],
    sym: &Symmetry,
    grid: &PointGrid,
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
) -> bool {
    let cos_min = NORMAL_MATCH_DEG.to_radians().cos();
    let misses = TEST_ANGLES_DEG
        .iter()
        .filter(|&&a| {
            let (q, m) = rotate_about(p, n, sym, a.to_radians());
            !grid.has_match(&q, &m, cos_min, pts, nrm)
        })
        .count();
    misses * 4 > TEST_ANGLES_DEG.len()
}

fn pca(pts: &[[f32; 3]], c: [f32; 3]) -> Matrix3<f64> {
    let mut m = Matrix3::<f64>::zeros();
    for p in pts {
        let d = Vector3::new(
            (p[0] - c[0]) as f64,
            (p[1] - c[1]) as f64,
            (p[2] - c[2]) as f64,
        );
        m += d * d.transpose();
    }
    m
}

/// Finds an axis of (near) continuous rotational symmetry: each principal
/// axis through the centroid is tested by rotating the surface about it;
/// the best is refined from the points that are not distinctive.
fn detect_symmetry(
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    centroid: [f32; 3],
    grid: &PointGrid,
    params: &ModelParams,
) -> Option<Symmetry> {
    let (_, vecs) = sorted_eigen(&pca(pts, centroid));
    let mut best: Option<(f32, Symmetry)> = None;
    for k in 0..3 {
        let a = vecs.column(k).into_owned().cast::<f32>().normalize();
        let sym = Symmetry {
            point: centroid,
            axis: a.into(),
        };
        let f = self_similar_fraction(pts, nrm, &sym, grid, &TEST_ANGLES_DEG);
        if best.as_ref().is_none_or(|b| f > b.0) {
            best = Some((f, sym));
        }
    }
    let (f, mut sym) = best?;
    if f < params.symmetry_min_fraction {
        return None;
    }
    // Refine: the axis of the symmetric part passes through its centroid.
    for _ in 0..3 {
        let keep: Vec<[f32; 3]> = (0..pts.len())
            .filter(|&i| !is_distinctive(&pts[i], &nrm[i], &sym, grid, pts, nrm))
            .map(|i| pts[i])
            .collect();
        if keep.len() < 10 {
            break;
        }
        let c = mean(&keep);
        let (_, vecs) = sorted_eigen(&pca(&keep, c));
        let cur = Vector3::from(sym.axis);
        let mut axis = cur;
        let mut best_dot = 0.0;
        for k in 0..3 {
            let v = vecs.column(k).into_owned().cast::<f32>().normalize();
            let d = v.dot(&cur);
            if d.abs() > best_dot {
                best_dot = d.abs();
                axis = if d < 0.0 { -v } else { v };
            }
        }
        sym = Symmetry {
            point: c,
            axis: axis.into(),
        };
    }
    Some(sym)
}

/// The reference set of a symmetric model: one canonical copy of each
/// symmetric profile point (rotated onto a half-plane, deduplicated at the
/// voting step), plus every distinctive voting point.
fn symmetric_references(
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    sym: &Symmetry,
    step: f32,
    grid: &PointGrid,
    fine_pts: &[[f32; 3]],
    fine_nrm: &[[f32; 3]],
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let a = Vector3::from(sym.axis).normalize();
    let c = Vector3::from(sym.point);
    let e1 = a
        .cross(&if a.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        })
        .normalize();
    let e2 = a.cross(&e1);
    let cos30 = 30f32.to_radians().cos();
    // (r, h) cell → clusters of (Σ position, Σ normal, count) in the half-plane.
    let mut cells: ProfileCells = Default::default();
    let mut out_p = Vec::new();
    let mut out_n = Vec::new();
    for (p, n) in pts.iter().zip(nrm) {
        if is_distinctive(p, n, sym, grid, fine_pts, fine_nrm) {
            out_p.push(*p);
            out_n.push(*n);
            continue;
        }
        let v = Vector3::from(*p) - c;
        let h = v.dot(&a);
        let radial = v - a * h;
        let r = radial.norm();
        let (u, w) = if r > 1e-6 {
            (radial / r, a.cross(&(radial / r)))
        } else {
            (e1, e2)
        };
        let nv = Vector3::from(*n);
        let canon_p = c + a * h + e1 * r;
        let canon_n = a * nv.dot(&a) + e1 * nv.dot(&u) + e2 * nv.dot(&w);
        let key = ((r / step).floor() as i32, (h / step).floor() as i32);
        let list = cells.entry(key).or_default();
        match list
            .iter_mut()
            .find(|e| e.1.normalize().dot(&canon_n) > cos30)
        {
            Some(e) => {
                e.0 += canon_p.cast::<f64>();
                e.1 += canon_n;
                e.2 += 1;
            }
            None => list.push((canon_p.cast::<f64>(), canon_n, 1)),
        }
    }
    for list in cells.values() {
        for (sp, sn, k) in list {
            let p = (sp / *k as f64).cast::<f32>();
            let n = sn.normalize();
            out_p.push(p.into());
            out_n.push(n.into());
        }
    }
    (out_p, out_n)
}

/// Per point, a bitset of the views that see it (`views.len()` bits,
/// rounded up to words).
fn view_masks(
    mesh: &TriMesh,
    views: &[[f32; 3]],
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    fine_step: f32,
    diameter: f32,
) -> Vec<u64> {
    let vw = views.len().div_ceil(64);
    let per_view: Vec<Vec<u64>> = views
        .par_iter()
        .map(|v| {
            view_bits(
                mesh,
                v,
                pts,
                nrm,
                fine_step,
                diameter,
                pts.len().div_ceil(64),
            )
        })
        .collect();
    let mut out = vec![0u64; pts.len() * vw];
    for (v, bits) in per_view.iter().enumerate() {
        for i in 0..pts.len() {
            if bits[i / 64] >> (i % 64) & 1 == 1 {
                out[i * vw + v / 64] |= 1 << (v % 64);
            }
        }
    }
    out
}

/// Visibility bits of the fine points from direction `v` (orthographic).
fn view_bits(
    mesh: &TriMesh,
    v: &[f32; 3],
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    fine_step: f32,
    diameter: f32,
    words: usize,
) -> Vec<u64> {
    let mut bits = vec![0u64; words];
    let dir = Vector3::from(*v);
    for (i, (p, n)) in pts.iter().zip(nrm).enumerate() {
        if dot(n, v) < 0.05 {
            continue;
        }
        let origin =
            Point3::from(*p) + Vector3::from(*n) * (0.1 * fine_step) + dir * (0.1 * fine_step);
        let ray = Ray::new(origin, dir);
        if mesh.cast_local_ray(&ray, 2.0 * diameter, false).is_none() {
            bits[i / 64] |= 1 << (i % 64);
        }
    }
    bits
}

/// Vertices of an icosphere with `subdivisions` levels (12, 42, 162, 642 …).
pub(crate) fn icosphere(subdivisions: u32) -> Vec<Vector3<f32>> {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut verts: Vec<Vector3<f32>> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|v| Vector3::new(v[0], v[1], v[2]).normalize())
    .collect();
    let mut faces: Vec<[usize; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(faces.len() * 4);
        let mut midpoint = |a: usize, b: usize, verts: &mut Vec<Vector3<f32>>| -> usize {
            let k = (a.min(b), a.max(b));
            *mid.entry(k).or_insert_with(|| {
                verts.push((verts[a] + verts[b]).normalize());
                verts.len() - 1
            })
        };
        for f in &faces {
            let ab = midpoint(f[0], f[1], &mut verts);
            let bc = midpoint(f[1], f[2], &mut verts);
            let ca = midpoint(f[2], f[0], &mut verts);
            next.push([f[0], ab, ca]);
            next.push([f[1], bc, ab]);
            next.push([f[2], ca, bc]);
            next.push([ab, bc, ca]);
        }
        faces = next;
    }
    verts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_icosphere_of_two_levels_has_162_vertices() {
        assert_eq!(icosphere(2).len(), 162);
    }
}
