//! A uniform grid of cells over the union of the regions' boxes. Each cell
//! lists the regions that may hold a point of it, and marks those that hold
//! all of it, so the per-point loop tests only the regions near the point.
//!
//! Cells are classified once with the reference distance d of
//! [`Geometry::distance`]: d is L-Lipschitz (L = 1 for a distance to a set),
//! so for a cell with centre c and half-diagonal r, every point q of the cell
//! has |d(q) − d(c)| ≤ L·r. A region is dropped from a cell when
//! d(c) − L·r > ε + margin and is all-in when d(c) + L·r + margin < ε; the
//! margin (0.1 mm) covers f32 rounding of the point and its cell index.

use nalgebra::Point3;
use rayon::prelude::*;

use super::region::{Aabb, BOX_MARGIN, RegionTest, fixture_nodes};
use crate::constraints::{Constraint, Geometry};

/// At most this many cells (64 KiB of offsets). Finer grids cost more to build
/// (a reference distance per cell and region) and gain nothing in the pass.
pub(crate) const MAX_CELLS: usize = 1 << 14;
/// Cells are never smaller than this, metres.
const MIN_CELL_EDGE: f64 = 0.02;
/// Set on an entry whose region holds the whole cell.
pub(crate) const ALL_IN: u32 = 1 << 31;
/// One region to consider in a cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Entry {
    /// The test's index, or'ed with [`ALL_IN`].
    pub test: u32,
    /// For a fixture of at most 64 nodes, the nodes (bit j for node j in
    /// the test's order) that can reach the cell; all bits otherwise.
    pub nodes: u64,
}

/// The cell of a point outside the grid (no cell has this index).
pub(crate) const OUTSIDE: u32 = u32::MAX;

#[derive(Clone, Debug)]
pub(crate) struct CellGrid {
    lo: [f32; 3],
    hi: [f32; 3],
    inv_edge: [f32; 3],
    /// dims − 1: the largest cell index on each axis.
    last: [u32; 3],
    /// Cell index strides (1, dims₀, dims₀·dims₁).
    stride: [u32; 3],
    /// Cell k's entries are `entries[offsets[k]..offsets[k + 1]]`.
    offsets: Vec<u32>,
    entries: Vec<Entry>,
}

impl CellGrid {
    /// A grid over `tests`, each with the constraint it was prepared from.
    pub(crate) fn new(tests: &[(&Constraint, &RegionTest)]) -> Self {
        let union = tests
            .iter()
            .fold(Aabb::EMPTY, |acc, (_, t)| acc.union(&t.aabb));
        if union.is_empty() {
            return Self::empty();
        }
        let layout = Layout::over(&union);
        // Per region, its (cell, entry) pairs, in parallel; regions stay in
        // order within each cell.
        let per_test: Vec<Vec<(u32, Entry)>> = tests
            .par_iter()
            .enumerate()
            .map(|(index, (constraint, test))| layout.entries(index, constraint, test))
            .collect();
        let (offsets, entries) = pack(&per_test, layout.dims.iter().product());
        let Layout { lo, dims, size, .. } = layout;
        Self {
            lo: lo.map(|v| v as f32),
            hi: union.hi.map(|v| v as f32),
            inv_edge: std::array::from_fn(|k| {
                if size[k] > 0.0 {
                    (1.0 / size[k]) as f32
                } else {
                    0.0
                }
            }),
            last: dims.map(|d| (d - 1) as u32),
            stride: [1, dims[0] as u32, (dims[0] * dims[1]) as u32],
            offsets,
            entries,
        }
    }

    /// No cells: every point is [`OUTSIDE`].
    fn empty() -> Self {
        Self {
            lo: [f32::INFINITY; 3],
            hi: [f32::NEG_INFINITY; 3],
            inv_edge: [0.0; 3],
            last: [0; 3],
            stride: [1, 1, 1],
            offsets: vec![0, 0],
            entries: Vec::new(),
        }
    }

    /// The grid's box (empty, lo > hi, without regions).
    pub(crate) fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        (self.lo, self.hi)
    }

    /// The cell holding `q`, or [`OUTSIDE`] when no region can hold it (or a
    /// coordinate is NaN). Branch-free.
    #[inline(always)]
    pub(crate) fn cell_of(&self, q: [f32; 3]) -> u32 {
        let (lo, hi) = (self.lo, self.hi);
        let inside = (q[0] >= lo[0])
            & (q[0] <= hi[0])
            & (q[1] >= lo[1])
            & (q[1] <= hi[1])
            & (q[2] >= lo[2])
            & (q[2] <= hi[2]);
        // In the box, x = (q − lo)/edge ∈ [0, dims]. Adding 1.5·2²³ to x − ½
        // rounds it to an integer (ulp 1 in [2²³, 2²⁴)) that lands in the low
        // mantissa bits, over 2²²: ⌊x⌋ with no branch and no saturating
        // conversion. A tie (x an integer) may give ⌊x⌋ − 1: the point is then
        // on the face shared by both cells, and each cell's classification
        // holds on its closure. `min` keeps q = hi in range, and any q
        // outside (whose bits are garbage) in range too.
        let index = |k: usize| {
            let shifted = ((q[k] - lo[k]) * self.inv_edge[k] - 0.5) + 12_582_912.0;
            ((shifted.to_bits() & 0x007f_ffff).wrapping_sub(0x0040_0000)).min(self.last[k])
        };
        let cell = index(0) + self.stride[1] * index(1) + self.stride[2] * index(2);
        if inside { cell } else { OUTSIDE }
    }

    /// The entries of a cell, empty for [`OUTSIDE`].
    #[inline]
    pub(crate) fn entries(&self, cell: u32) -> &[Entry] {
        let cell = cell as usize;
        match (self.offsets.get(cell), self.offsets.get(cell + 1)) {
            (Some(&a), Some(&b)) => self.entries.get(a as usize..b as usize).unwrap_or(&[]),
            _ => &[],
        }
    }

    /// (cells, entries, all-in entries): a measure of the grid's work.
    #[cfg(test)]
    pub(crate) fn stats(&self) -> (usize, usize, usize) {
        let all_in = self.entries.iter().filter(|e| e.test & ALL_IN != 0).count();
        (self.offsets.len() - 1, self.entries.len(), all_in)
    }
}

/// How a non-empty box is cut into cells, in f64.
struct Layout {
    lo: [f64; 3],
    dims: [usize; 3],
    /// A cell's edges, metres.
    size: [f64; 3],
    half_diagonal: f64,
}

impl Layout {
    /// Cubic-ish cells of at least [`MIN_CELL_EDGE`], at most
    /// [`MAX_CELLS`] of them.
    fn over(union: &Aabb) -> Self {
        let extent: [f64; 3] = std::array::from_fn(|k| union.hi[k] - union.lo[k]);
        let volume: f64 = extent.iter().map(|e| e.max(MIN_CELL_EDGE)).product();
        let mut edge = (volume / MAX_CELLS as f64).cbrt().max(MIN_CELL_EDGE);
        let dims = loop {
            let dims: [usize; 3] =
                std::array::from_fn(|k| ((extent[k] / edge).ceil() as usize).clamp(1, MAX_CELLS));
            if dims.iter().product::<usize>() <= MAX_CELLS {
                break dims;
            }
            edge *= 1.1;
        };
        let size: [f64; 3] = std::array::from_fn(|k| extent[k] / dims[k] as f64);
        let half_diagonal = 0.5 * size.iter().map(|s| s * s).sum::<f64>().sqrt();
        Self {
            lo: union.lo,
            dims,
            size,
            half_diagonal,
        }
    }

    /// The cell index range on each axis that `aabb` covers.
    fn cell_range(&self, aabb: &Aabb) -> [(usize, usize); 3] {
        std::array::from_fn(|k| {
            let cell = |v: f64| {
                if self.size[k] > 0.0 {
                    (((v - self.lo[k]) / self.size[k]).floor().max(0.0) as usize)
                        .min(self.dims[k] - 1)
                } else {
                    0
                }
            };
            (cell(aabb.lo[k]), cell(aabb.hi[k]))
        })
    }

    /// Test `index`'s (cell, entry) pairs: every cell of its box that it can
    /// reach, marked [`ALL_IN`] where it holds the whole cell.
    fn entries(
        &self,
        index: usize,
        constraint: &Constraint,
        test: &RegionTest,
    ) -> Vec<(u32, Entry)> {
        let (dims, size, lo) = (self.dims, self.size, self.lo);
        let range = self.cell_range(&test.aabb);
        let eps = constraint.epsilon;
        let reach = test.lipschitz * self.half_diagonal;
        // A fixture's nodes, to keep per cell only those that reach it.
        let nodes: Vec<Point3<f64>> = match &constraint.geometry {
            Geometry::Fixture(f) if test.classifiable => fixture_nodes(f).collect(),
            _ => Vec::new(),
        };
        let nodes = if nodes.len() <= 64 { nodes } else { Vec::new() };
        let mut out = Vec::new();
        for iz in range[2].0..=range[2].1 {
            for iy in range[1].0..=range[1].1 {
                for ix in range[0].0..=range[0].1 {
                    let cell = ix + dims[0] * (iy + dims[1] * iz);
                    let mut entry = Entry {
                        test: index as u32,
                        nodes: u64::MAX,
                    };
                    if test.classifiable {
                        let centre = Point3::new(
                            lo[0] + (ix as f64 + 0.5) * size[0],
                            lo[1] + (iy as f64 + 0.5) * size[1],
                            lo[2] + (iz as f64 + 0.5) * size[2],
                        );
                        let d = constraint.geometry.distance(&centre);
                        if d - reach > eps + BOX_MARGIN {
                            continue;
                        }
                        if d + reach + BOX_MARGIN < eps {
                            entry.test |= ALL_IN;
                        }
                        if !nodes.is_empty() {
                            entry.nodes = nodes
                                .iter()
                                .enumerate()
                                .filter(|(_, q)| (centre - **q).norm() - reach <= eps + BOX_MARGIN)
                                .fold(0, |m, (j, _)| m | 1 << j);
                        }
                    }
                    out.push((cell as u32, entry));
                }
            }
        }
        out
    }
}

/// The regions' (cell, entry) pairs as offsets and entries: cell k's are
/// `entries[offsets[k]..offsets[k + 1]]`, in region order.
fn pack(per_test: &[Vec<(u32, Entry)>], cells: usize) -> (Vec<u32>, Vec<Entry>) {
    let mut offsets = vec![0u32; cells + 1];
    for &(cell, _) in per_test.iter().flatten() {
        offsets[cell as usize + 1] += 1;
    }
    for k in 0..cells {
        offsets[k + 1] += offsets[k];
    }
    let mut fill = offsets.clone();
    let mut entries = vec![Entry { test: 0, nodes: 0 }; offsets[cells] as usize];
    for &(cell, entry) in per_test.iter().flatten() {
        let slot = &mut fill[cell as usize];
        entries[*slot as usize] = entry;
        *slot += 1;
    }
    (offsets, entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_of_is_the_floor_of_the_scaled_offset() {
        let grid = CellGrid {
            lo: [0.0; 3],
            hi: [1.0, 1.0, 1.0],
            inv_edge: [10.0; 3],
            last: [9; 3],
            stride: [1, 10, 100],
            offsets: vec![0; 1001],
            entries: Vec::new(),
        };
        for (x, want) in [
            (0.0, 0),
            (0.04, 0),
            (0.0999, 0),
            (0.1001, 1),
            (0.55, 5),
            (0.96, 9),
            (1.0, 9),
        ] {
            assert_eq!(grid.cell_of([x, 0.0, 0.0]), want, "x = {x}");
            assert_eq!(grid.cell_of([0.0, x, 0.0]), 10 * want, "y = {x}");
            assert_eq!(grid.cell_of([0.0, 0.0, x]), 100 * want, "z = {x}");
        }
        assert_eq!(grid.cell_of([-0.001, 0.5, 0.5]), OUTSIDE);
        assert_eq!(grid.cell_of([0.5, 1.001, 0.5]), OUTSIDE);
    }
}
