//! Segment (paper Section IV, Fig. 4, step 1): keep the points of a cloud that
//! lie within ε of a constraint — a ball, a capsule, a slab or a union of
//! balls at grid nodes, each bounded — and return one crop per constraint so
//! that each region can be searched alone.
//!
//! One pass over the cloud: each record is decoded in place and transformed
//! to the world frame in f32. A grid of cells over the regions' ε-grown boxes
//! (see `grid`) says, per cell, which regions to test and which hold the
//! whole cell; consecutive points of one cell (organised clouds have long
//! runs) are tested together, once per region of their cell. Work is split
//! over rayon chunks; each chunk records its members as bit masks and spans,
//! and each region's buffer, sized exactly, is then filled in chunk order, so
//! the result is deterministic and in cloud order. No allocation per point.
//!
//! The member test agrees with the reference
//! [`Constraint::contains`](crate::constraints::Constraint::contains) (f64)
//! except for points within 1e-4 m of a region's boundary (a property test
//! checks it for every kind), for coordinates within tens of metres of the
//! world origin (f32).

mod cache;
mod grid;
mod region;

use nalgebra::Isometry3;
use rayon::prelude::*;

use crate::cloud::{CloudView, POINTS_PER_CHUNK, RigidF32, read_xyz};
use crate::constraints::{Constraint, ConstraintId, ConstraintKind};

pub use cache::SegmenterCache;
use grid::{ALL_IN, CellGrid, OUTSIDE};
pub use region::MAX_FIXTURE_NODES;
use region::RegionTest;

/// The crop of one constraint.
#[derive(Clone, Debug, PartialEq)]
pub struct Region {
    pub constraint_id: ConstraintId,
    pub kind: ConstraintKind,
    /// The member points, world frame, metres, in cloud order.
    pub points: Vec<[f32; 3]>,
}

impl Region {
    /// The number of member points.
    #[must_use]
    pub fn count(&self) -> usize {
        self.points.len()
    }

    /// The points as one flat `[x0, y0, z0, x1, …]` slice.
    #[must_use]
    pub fn as_flat(&self) -> &[f32] {
        self.points.as_flattened()
    }
}

/// The result of [`segment`]: one region per active constraint, in the order
/// given, and the point counts.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Segmentation {
    pub regions: Vec<Region>,
    /// Records in the cloud, finite or not.
    pub points_in: usize,
    /// Finite points in at least one region (a point in two regions counts
    /// once here and appears in both regions).
    pub points_kept: usize,
    /// Records skipped because a coordinate was NaN or infinite.
    pub non_finite: usize,
}

/// The finite world-frame points of a cloud inside a box round its
/// regions, kept by [`Segmenter::segment_around`] in cloud order.
#[derive(Clone, Debug, Default)]
pub struct Around {
    lo: [f32; 3],
    hi: [f32; 3],
    /// Per chunk of the cloud, its points in the box (and some beyond it).
    chunks: Vec<Vec<[f32; 3]>>,
}

impl Around {
    /// The cloud's finite world-frame points inside `[lo, hi]`, in cloud
    /// order, as [`crate::cloud::to_world_within`] gives them; `None` when
    /// that box is not inside the one kept.
    #[must_use]
    pub fn within(&self, lo: [f32; 3], hi: [f32; 3]) -> Option<Vec<[f32; 3]>> {
        if (0..3).any(|k| !(lo[k] >= self.lo[k] && hi[k] <= self.hi[k])) {
            return None;
        }
        let inside = |q: &[f32; 3]| (0..3).all(|k| q[k] >= lo[k] && q[k] <= hi[k]);
        let mut out = Vec::new();
        for chunk in &self.chunks {
            out.extend(chunk.iter().filter(|q| inside(q)));
        }
        Some(out)
    }
}

/// Constraints prepared once for many clouds: f32 parameters and boxes.
///
/// Build it when the constraint set changes and reuse it per cloud; [`segment`]
/// is the one-shot form.
#[derive(Clone, Debug)]
pub struct Segmenter {
    /// One per active (not retired) constraint, in input order.
    outputs: Vec<(ConstraintId, ConstraintKind)>,
    /// `(output index, test)` for the constraints that can hold a point.
    tests: Vec<(usize, RegionTest)>,
    /// Which tests each cell of space needs.
    grid: CellGrid,
}

/// The longest run of points of one cell handled at once (a u64 mask).
const MAX_RUN: usize = 64;

/// Members of one region among a chunk's points: `points[start..start +
/// span]` when `span > 0` (adjacent all-member runs merge into one span, one
/// copy), else bit i of `mask` is `points[start + i]`.
#[derive(Clone, Copy, Debug)]
struct Pick {
    start: u32,
    span: u32,
    mask: u64,
}

/// One chunk's points in coordinate lanes (x, y, z), so that the finite
/// count, the transform and the cell index are plain loops over
/// contiguous f32 that the compiler vectorises.
struct Lanes {
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
}

impl Lanes {
    /// Decodes the x y z of every `step`-byte record of `bytes`.
    #[inline]
    fn decode(bytes: &[u8], step: usize) -> Self {
        let n = bytes.len() / step;
        let (mut xs, mut ys, mut zs) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
        for (record, ((x, y), z)) in bytes
            .chunks_exact(step)
            .zip(xs.iter_mut().zip(ys.iter_mut()).zip(zs.iter_mut()))
        {
            [*x, *y, *z] = read_xyz(record);
        }
        Self { xs, ys, zs }
    }

    /// How many points have a non-finite coordinate.
    #[inline]
    fn non_finite(&self) -> usize {
        self.xs
            .iter()
            .zip(&self.ys)
            .zip(&self.zs)
            .map(|((x, y), z)| usize::from(!(x.is_finite() & y.is_finite() & z.is_finite())))
            .sum()
    }

    /// The points inside the grid (and, with `AROUND`, the box `around`
    /// round it), in order, with their `cells` (compacted in place).
    #[inline]
    fn keep<const AROUND: bool>(
        &self,
        mut cells: Vec<u32>,
        around: &([f32; 3], [f32; 3]),
    ) -> (Vec<[f32; 3]>, Vec<u32>) {
        let (xs, ys, zs) = (&self.xs, &self.ys, &self.zs);
        let n = xs.len();
        let (alo, ahi) = *around;
        let mut points = vec![[0.0f32; 3]; n];
        let mut kept_points = 0usize;
        for i in 0..n {
            let (Some(&cell), Some(&x), Some(&y), Some(&z)) =
                (cells.get(i), xs.get(i), ys.get(i), zs.get(i))
            else {
                break;
            };
            if let (Some(slot), Some(c)) = (points.get_mut(kept_points), cells.get_mut(kept_points))
            {
                *slot = [x, y, z];
                *c = cell;
            }
            let keep = if AROUND {
                (cell != OUTSIDE)
                    | ((x >= alo[0])
                        & (x <= ahi[0])
                        & (y >= alo[1])
                        & (y <= ahi[1])
                        & (z >= alo[2])
                        & (z <= ahi[2]))
            } else {
                cell != OUTSIDE
            };
            kept_points += usize::from(keep);
        }
        points.truncate(kept_points);
        cells.truncate(kept_points);
        (points, cells)
    }
}

/// What the first pass over one chunk of the cloud found.
struct ChunkOut {
    /// The chunk's finite points inside the grid, world frame, in order.
    points: Vec<[f32; 3]>,
    /// Per region, its members among `points`, in order.
    picks: Vec<Vec<Pick>>,
    /// Per region, the number of members.
    counts: Vec<usize>,
    kept: usize,
    non_finite: usize,
}

impl Segmenter {
    /// Prepares the active constraints of `constraints`; retired ones are
    /// skipped. A constraint whose parameters can hold no point (see
    /// [`MAX_FIXTURE_NODES`] and the invariants of
    /// [`Geometry`](crate::constraints::Geometry)) gets an empty region.
    #[must_use]
    pub fn new(constraints: &[Constraint]) -> Self {
        let active: Vec<&Constraint> = constraints.iter().filter(|c| !c.retired).collect();
        let outputs = active.iter().map(|c| (c.id.clone(), c.kind())).collect();
        let tests: Vec<(usize, RegionTest)> = active
            .iter()
            .enumerate()
            .filter_map(|(i, c)| RegionTest::new(c).map(|t| (i, t)))
            .collect();
        let pairs: Vec<(&Constraint, &RegionTest)> =
            tests.iter().map(|(i, t)| (active[*i], t)).collect();
        let grid = CellGrid::new(&pairs);
        Self {
            outputs,
            tests,
            grid,
        }
    }

    /// The number of regions a segmentation returns.
    #[must_use]
    pub fn len(&self) -> usize {
        self.outputs.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.outputs.is_empty()
    }

    /// Crops `cloud` (sensor frame) to the regions, in the world frame:
    /// p_world = world_from_sensor · p_sensor.
    ///
    /// Two steps: the first, parallel over chunks, decodes, transforms and
    /// tests each point once, keeping the chunk's points and, per region, bit
    /// masks of its members; the second, parallel over regions, copies each
    /// region's members into its buffer, sized exactly, in chunk order.
    #[must_use]
    pub fn segment(
        &self,
        cloud: &CloudView<'_>,
        world_from_sensor: &Isometry3<f64>,
    ) -> Segmentation {
        self.segment_impl::<false>(cloud, world_from_sensor, 0.0).0
    }

    /// [`Segmenter::segment`], and in the same pass the cloud's finite
    /// world-frame points within `grow` metres (per axis) of the box round
    /// the regions: what [`Around::within`] answers a box of, so that the
    /// surroundings of a crop need no second pass over the cloud.
    #[must_use]
    pub fn segment_around(
        &self,
        cloud: &CloudView<'_>,
        world_from_sensor: &Isometry3<f64>,
        grow: f32,
    ) -> (Segmentation, Around) {
        self.segment_impl::<true>(cloud, world_from_sensor, grow)
    }

    fn segment_impl<const AROUND: bool>(
        &self,
        cloud: &CloudView<'_>,
        world_from_sensor: &Isometry3<f64>,
        grow: f32,
    ) -> (Segmentation, Around) {
        let rigid = RigidF32::new(world_from_sensor);
        let (lo, hi) = self.grid.bounds();
        let around = (lo.map(|v| v - grow), hi.map(|v| v + grow));
        let parallel = cloud.len() > POINTS_PER_CHUNK;
        let chunks: Vec<ChunkOut> = if parallel {
            cloud
                .par_record_chunks(POINTS_PER_CHUNK)
                .map(|bytes| self.test_chunk::<AROUND>(bytes, cloud.point_step(), &rigid, &around))
                .collect()
        } else {
            vec![self.test_chunk::<AROUND>(cloud.data(), cloud.point_step(), &rigid, &around)]
        };

        let gather = |r: usize| {
            let total = chunks.iter().map(|c| c.counts[r]).sum();
            let mut points = Vec::with_capacity(total);
            for chunk in &chunks {
                append_picks(chunk, r, &mut points);
            }
            points
        };
        let points: Vec<Vec<[f32; 3]>> = if parallel {
            (0..self.outputs.len())
                .into_par_iter()
                .map(gather)
                .collect()
        } else {
            (0..self.outputs.len()).map(gather).collect()
        };

        let segmentation = Segmentation {
            regions: self
                .outputs
                .iter()
                .zip(points)
                .map(|((id, kind), points)| Region {
                    constraint_id: id.clone(),
                    kind: *kind,
                    points,
                })
                .collect(),
            points_in: cloud.len(),
            points_kept: chunks.iter().map(|c| c.kept).sum(),
            non_finite: chunks.iter().map(|c| c.non_finite).sum(),
        };
        let around = Around {
            lo: around.0,
            hi: around.1,
            chunks: if AROUND {
                chunks.into_iter().map(|c| c.points).collect()
            } else {
                Vec::new()
            },
        };
        (segmentation, around)
    }

    /// The first pass over one chunk. A branch-free loop decodes, transforms
    /// and finds the cell of every point, keeping those inside the grid;
    /// then runs of consecutive points in one cell (organised clouds have
    /// long runs) are each tested once per region of their cell.
    ///
    /// With `AROUND`, the points inside the box `around` are kept too
    /// (with the cell [`OUTSIDE`] when outside the grid), for [`Around`].
    fn test_chunk<const AROUND: bool>(
        &self,
        bytes: &[u8],
        step: usize,
        rigid: &RigidF32,
        around: &([f32; 3], [f32; 3]),
    ) -> ChunkOut {
        let regions = self.outputs.len();
        let mut lanes = Lanes::decode(bytes, step);
        let non_finite = lanes.non_finite();
        let cells = self.transform_lanes(&mut lanes, rigid);
        let (points, cells) = lanes.keep::<AROUND>(cells, around);
        let mut out = ChunkOut {
            points,
            picks: vec![Vec::new(); regions],
            counts: vec![0; regions],
            kept: 0,
            non_finite,
        };
        self.test_runs::<AROUND>(&mut out, &cells);
        out
    }

    /// Moves `lanes` into the world frame, in place, and gives each point
    /// its grid cell ([`OUTSIDE`] when outside the grid).
    #[inline]
    fn transform_lanes(&self, lanes: &mut Lanes, rigid: &RigidF32) -> Vec<u32> {
        let mut cells = vec![OUTSIDE; lanes.xs.len()];
        for (((x, y), z), c) in lanes
            .xs
            .iter_mut()
            .zip(lanes.ys.iter_mut())
            .zip(lanes.zs.iter_mut())
            .zip(cells.iter_mut())
        {
            let q = rigid.apply([*x, *y, *z]);
            [*x, *y, *z] = q;
            *c = self.grid.cell_of(q);
        }
        cells
    }

    /// Tests each run of consecutive kept points in one cell (at most
    /// [`MAX_RUN`] long) against its cell's regions; with `AROUND`, the
    /// points outside the grid are only kept.
    #[inline]
    fn test_runs<const AROUND: bool>(&self, out: &mut ChunkOut, cells: &[u32]) {
        let mut start = 0;
        while start < cells.len() {
            let cell = cells[start];
            let limit = cells.len().min(start + MAX_RUN);
            let mut end = start + 1;
            while end < limit && cells[end] == cell {
                end += 1;
            }
            if !AROUND || cell != OUTSIDE {
                self.test_run(out, start, end - start, cell);
            }
            start = end;
        }
    }

    /// Tests `out.points[start..start + len]` (one cell's run) against the
    /// cell's regions.
    #[inline]
    fn test_run(&self, out: &mut ChunkOut, start: usize, len: usize, cell: u32) {
        let Some(run) = out.points.get(start..start + len).filter(|r| !r.is_empty()) else {
            return;
        };
        let all = u64::MAX >> (64 - run.len().min(MAX_RUN));
        let mut any = 0u64;
        for entry in self.grid.entries(cell) {
            let Some((r, test)) = self.tests.get((entry.test & !ALL_IN) as usize) else {
                continue;
            };
            let mask = if entry.test & ALL_IN != 0 {
                all
            } else {
                test.select(run, entry.nodes)
            };
            if mask != 0 {
                if let (Some(picks), Some(count)) = (out.picks.get_mut(*r), out.counts.get_mut(*r))
                {
                    let n = mask.count_ones();
                    let start = start as u32;
                    if mask & mask.wrapping_add(1) != 0 {
                        picks.push(Pick {
                            start,
                            span: 0,
                            mask,
                        });
                    } else {
                        // The first n points of the run.
                        match picks.last_mut() {
                            Some(last) if last.span > 0 && last.start + last.span == start => {
                                last.span += n;
                            }
                            _ => picks.push(Pick {
                                start,
                                span: n,
                                mask: 0,
                            }),
                        }
                    }
                    *count += n as usize;
                }
                any |= mask;
            }
        }
        out.kept += any.count_ones() as usize;
    }
}

/// The second pass, for region `r` and one chunk: append its members in
/// order.
fn append_picks(chunk: &ChunkOut, r: usize, out: &mut Vec<[f32; 3]>) {
    let Some(picks) = chunk.picks.get(r) else {
        return;
    };
    for pick in picks {
        let Some(run) = chunk.points.get(pick.start as usize..) else {
            continue;
        };
        if pick.span > 0 {
            out.extend_from_slice(run.get(..pick.span as usize).unwrap_or(&[]));
        } else {
            let mut m = pick.mask;
            while m != 0 {
                if let Some(p) = run.get(m.trailing_zeros() as usize) {
                    out.push(*p);
                }
                m &= m - 1;
            }
        }
    }
}

/// Crops `cloud` (sensor frame, posed by `world_from_sensor`) to the active
/// constraints: per constraint, the world-frame points p with
/// `geometry.distance(p) < ε`. Retired constraints are skipped; a point in two
/// regions goes to both.
#[must_use]
pub fn segment(
    cloud: CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    constraints: &[Constraint],
) -> Segmentation {
    Segmenter::new(constraints).segment(&cloud, world_from_sensor)
}

#[cfg(test)]
mod tests;
