//! Segment (paper Section IV, Fig. 4, step 1): keep the points of a cloud that
//! lie within ε of a constraint — a ball, a capsule, a slab or a union of
//! balls at grid nodes, each bounded — and return one crop per constraint so
//! that each region can be searched alone.
//!
//! One pass over the cloud: each record is decoded in place, transformed to
//! the world frame in f32, and tested only against the constraints whose
//! ε-grown box holds it. Work is split over rayon chunks with per-chunk output
//! buffers, concatenated in chunk order, so the result is deterministic and in
//! cloud order. No allocation per point.
//!
//! The member test agrees with the reference
//! [`Constraint::contains`](crate::constraints::Constraint::contains) (f64)
//! except for points within about 1e-5 m of a region's boundary.

mod grid;
mod region;

use nalgebra::Isometry3;
use rayon::prelude::*;

use crate::cloud::{CloudView, POINTS_PER_CHUNK, RigidF32, is_finite3, read_xyz};
use crate::constraints::{Constraint, ConstraintId, ConstraintKind};

use grid::{ALL_IN, CellGrid};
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

/// What one chunk of the cloud produced.
struct ChunkOut {
    regions: Vec<Vec<[f32; 3]>>,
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
    #[must_use]
    pub fn segment(
        &self,
        cloud: &CloudView<'_>,
        world_from_sensor: &Isometry3<f64>,
    ) -> Segmentation {
        let rigid = RigidF32::new(world_from_sensor);
        let chunks: Vec<ChunkOut> = if cloud.len() <= POINTS_PER_CHUNK {
            vec![self.run_chunk(cloud.data(), cloud.point_step(), &rigid)]
        } else {
            cloud
                .par_record_chunks(POINTS_PER_CHUNK)
                .map(|bytes| self.run_chunk(bytes, cloud.point_step(), &rigid))
                .collect()
        };
        self.gather(chunks, cloud.len())
    }

    fn run_chunk(&self, bytes: &[u8], step: usize, rigid: &RigidF32) -> ChunkOut {
        let mut regions: Vec<Vec<[f32; 3]>> = vec![Vec::new(); self.outputs.len()];
        let (mut kept, mut non_finite) = (0usize, 0usize);
        for record in bytes.chunks_exact(step) {
            let p = read_xyz(record);
            if !is_finite3(p) {
                non_finite += 1;
                continue;
            }
            let q = rigid.apply(p);
            let mut any = false;
            for &entry in self.grid.candidates(q) {
                let Some((out, test)) = self.tests.get((entry & !ALL_IN) as usize) else {
                    continue;
                };
                if entry & ALL_IN != 0 || test.contains(q) {
                    if let Some(region) = regions.get_mut(*out) {
                        region.push(q);
                    }
                    any = true;
                }
            }
            kept += usize::from(any);
        }
        ChunkOut {
            regions,
            kept,
            non_finite,
        }
    }

    fn gather(&self, chunks: Vec<ChunkOut>, points_in: usize) -> Segmentation {
        let mut kept = 0;
        let mut non_finite = 0;
        let mut totals = vec![0usize; self.outputs.len()];
        for c in &chunks {
            kept += c.kept;
            non_finite += c.non_finite;
            for (t, r) in totals.iter_mut().zip(&c.regions) {
                *t += r.len();
            }
        }
        let mut points: Vec<Vec<[f32; 3]>> =
            totals.iter().map(|&n| Vec::with_capacity(n)).collect();
        for c in &chunks {
            for (dst, src) in points.iter_mut().zip(&c.regions) {
                dst.extend_from_slice(src);
            }
        }
        let regions = self
            .outputs
            .iter()
            .zip(points)
            .map(|((id, kind), points)| Region {
                constraint_id: id.clone(),
                kind: *kind,
                points,
            })
            .collect();
        Segmentation {
            regions,
            points_in,
            points_kept: kept,
            non_finite,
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
