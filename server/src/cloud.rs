//! A zero-copy view of a point cloud in the ROS `sensor_msgs/PointCloud2`
//! layout (packed little-endian f32 x, y, z at byte offsets 0, 4, 8 of each
//! `point_step`-byte record), its validation, and its transformation into a
//! contiguous world-frame buffer.
//!
//! The view never copies: readers decode the three floats of each record in
//! place with `f32::from_le_bytes`. Clouds are in the sensor frame; the caller
//! gives `world_from_sensor` and gets world-frame points (metres, z up).

use nalgebra::{Isometry3, Matrix3, Vector3};
use rayon::prelude::*;

/// The smallest record: three f32 coordinates.
pub const MIN_POINT_STEP: usize = 12;

/// Points per rayon task. Below this many points in all, work stays on the
/// calling thread.
pub const POINTS_PER_CHUNK: usize = 16 * 1024;

/// Why a buffer is not a valid cloud.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloudError {
    #[error("point_step is {point_step} bytes; it must be at least 12 (x, y, z as f32)")]
    PointStepTooSmall { point_step: u32 },
    #[error("data is {len} bytes, not a multiple of point_step {point_step}")]
    LengthNotMultiple { len: usize, point_step: u32 },
    #[error(
        "width × height is {width} × {height} = {product}, but data holds {points} points \
         (use 0 × 0 for an unorganised cloud)"
    )]
    ShapeMismatch {
        width: u32,
        height: u32,
        product: u64,
        points: usize,
    },
    #[error("the cloud has {points} points, more than the limit of {limit}")]
    TooManyPoints { points: usize, limit: usize },
}

/// A validated, borrowed PointCloud2-layout buffer in the sensor frame.
#[derive(Clone, Copy, Debug)]
pub struct CloudView<'a> {
    data: &'a [u8],
    point_step: usize,
    width: u32,
    height: u32,
}

impl<'a> CloudView<'a> {
    /// Validates `data` as `len / point_step` records.
    ///
    /// `width`, `height` are the organised shape (row-major image order); 0 × 0
    /// means unorganised. `max_points` is the server's `--max-points`.
    pub fn try_new(
        data: &'a [u8],
        point_step: u32,
        width: u32,
        height: u32,
        max_points: usize,
    ) -> Result<Self, CloudError> {
        let step = point_step as usize;
        if step < MIN_POINT_STEP {
            return Err(CloudError::PointStepTooSmall { point_step });
        }
        if !data.len().is_multiple_of(step) {
            return Err(CloudError::LengthNotMultiple {
                len: data.len(),
                point_step,
            });
        }
        let points = data.len() / step;
        if points > max_points {
            return Err(CloudError::TooManyPoints {
                points,
                limit: max_points,
            });
        }
        if width != 0 || height != 0 {
            let product = u64::from(width) * u64::from(height);
            if product != points as u64 {
                return Err(CloudError::ShapeMismatch {
                    width,
                    height,
                    product,
                    points,
                });
            }
        }
        Ok(Self {
            data,
            point_step: step,
            width,
            height,
        })
    }

    /// The number of records, finite or not.
    #[must_use]
    pub fn len(&self) -> usize {
        self.data.len() / self.point_step
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Bytes per record (≥ 12).
    #[must_use]
    pub fn point_step(&self) -> usize {
        self.point_step
    }

    /// The organised shape (width, height), or `None` when unorganised.
    #[must_use]
    pub fn shape(&self) -> Option<(u32, u32)> {
        (self.width != 0).then_some((self.width, self.height))
    }

    /// The raw bytes.
    #[must_use]
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Record `i` in the sensor frame (possibly not finite).
    #[must_use]
    pub fn get(&self, i: usize) -> Option<[f32; 3]> {
        let start = i.checked_mul(self.point_step)?;
        let record = self.data.get(start..start.checked_add(MIN_POINT_STEP)?)?;
        Some(read_xyz(record))
    }

    /// Every record in order, in the sensor frame (possibly not finite).
    pub fn iter(&self) -> impl ExactSizeIterator<Item = [f32; 3]> + 'a {
        self.data.chunks_exact(self.point_step).map(read_xyz)
    }

    /// The records as byte slices of whole records, `points_per_chunk` records
    /// each (the last may be shorter), for parallel loops.
    pub(crate) fn par_record_chunks(
        &self,
        points_per_chunk: usize,
    ) -> rayon::slice::Chunks<'a, u8> {
        self.data
            .par_chunks(self.point_step * points_per_chunk.max(1))
    }
}

/// Decodes x, y, z from the first 12 bytes of a record.
///
/// Records come from `chunks_exact(point_step)` with `point_step ≥ 12`, so the
/// short case never happens; it decodes as NaN, which callers skip.
#[inline(always)]
pub(crate) fn read_xyz(record: &[u8]) -> [f32; 3] {
    match record.first_chunk::<12>() {
        Some(b) => [
            f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            f32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            f32::from_le_bytes([b[8], b[9], b[10], b[11]]),
        ],
        None => [f32::NAN; 3],
    }
}

/// `world_from_sensor` as f32 rotation rows and translation, for hot loops.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RigidF32 {
    r: [[f32; 3]; 3],
    t: [f32; 3],
}

impl RigidF32 {
    pub(crate) fn new(world_from_sensor: &Isometry3<f64>) -> Self {
        let m: Matrix3<f64> = world_from_sensor.rotation.to_rotation_matrix().into_inner();
        let t: Vector3<f64> = world_from_sensor.translation.vector;
        let mut r = [[0.0f32; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = m[(i, j)] as f32;
            }
        }
        Self {
            r,
            t: [t.x as f32, t.y as f32, t.z as f32],
        }
    }

    /// p_world = R · p_sensor + t.
    #[inline(always)]
    pub(crate) fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let r = &self.r;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + self.t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + self.t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + self.t[2],
        ]
    }
}

/// True when all three coordinates are finite.
#[inline(always)]
pub(crate) fn is_finite3(p: [f32; 3]) -> bool {
    p[0].is_finite() && p[1].is_finite() && p[2].is_finite()
}

/// The points of a cloud that are finite in the world frame, contiguous, in
/// cloud order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WorldCloud {
    /// World-frame points, metres.
    pub points: Vec<[f32; 3]>,
    /// Records skipped because a coordinate was NaN or infinite, in the
    /// sensor frame or after the transform (a finite coordinate near
    /// `f32::MAX` can overflow when rotated).
    pub non_finite: usize,
}

impl WorldCloud {
    /// The points as one flat `[x0, y0, z0, x1, …]` slice.
    #[must_use]
    pub fn as_flat(&self) -> &[f32] {
        self.points.as_flattened()
    }
}

/// Transforms every finite point of `cloud` into the world frame,
/// p_world = world_from_sensor · p_sensor, skipping and counting the records
/// that are not finite before or after the transform (the full-scene path).
/// Parallel over chunks for large clouds; the output keeps cloud order.
#[must_use]
pub fn to_world(cloud: &CloudView<'_>, world_from_sensor: &Isometry3<f64>) -> WorldCloud {
    to_world_where(cloud, world_from_sensor, cloud.len(), |_| true)
}

/// The finite world-frame points of `cloud` inside the box `[lo, hi]`, in
/// cloud order: the surroundings of a crop, which verification reads.
#[must_use]
pub fn to_world_within(
    cloud: &CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    lo: [f32; 3],
    hi: [f32; 3],
) -> Vec<[f32; 3]> {
    let inside = |q: &[f32; 3]| (0..3).all(|k| q[k] >= lo[k] && q[k] <= hi[k]);
    // A box holds a small share of a cloud: grow as needed.
    to_world_where(cloud, world_from_sensor, 0, inside).points
}

/// [`to_world`] keeping only the points `keep` accepts (`non_finite` counts
/// only the records that are not finite); `capacity` is the expected count.
fn to_world_where(
    cloud: &CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    capacity: usize,
    keep: impl Fn(&[f32; 3]) -> bool + Sync,
) -> WorldCloud {
    let rigid = RigidF32::new(world_from_sensor);
    let step = cloud.point_step;
    let run = |bytes: &[u8], out: &mut Vec<[f32; 3]>| -> usize {
        let mut skipped = 0;
        for record in bytes.chunks_exact(step) {
            let p = read_xyz(record);
            let q = rigid.apply(p);
            if is_finite3(p) && is_finite3(q) {
                if keep(&q) {
                    out.push(q);
                }
            } else {
                skipped += 1;
            }
        }
        skipped
    };
    if cloud.len() <= POINTS_PER_CHUNK {
        let mut points = Vec::with_capacity(capacity);
        let non_finite = run(cloud.data, &mut points);
        return WorldCloud { points, non_finite };
    }
    let chunk_capacity = capacity.min(POINTS_PER_CHUNK);
    let parts: Vec<(Vec<[f32; 3]>, usize)> = cloud
        .par_record_chunks(POINTS_PER_CHUNK)
        .map(|bytes| {
            let mut out = Vec::with_capacity(chunk_capacity.min(bytes.len() / step));
            let skipped = run(bytes, &mut out);
            (out, skipped)
        })
        .collect();
    let total: usize = parts.iter().map(|(p, _)| p.len()).sum();
    let mut points = Vec::with_capacity(total);
    let mut non_finite = 0;
    for (part, skipped) in parts {
        points.extend_from_slice(&part);
        non_finite += skipped;
    }
    WorldCloud { points, non_finite }
}

/// Encodes points as a PointCloud2-layout buffer with `point_step` bytes per
/// record (at least 12; padding zeroed). For tests, benches and the harness.
#[must_use]
pub fn encode(points: &[[f32; 3]], point_step: usize) -> Vec<u8> {
    let point_step = point_step.max(MIN_POINT_STEP);
    let mut data = vec![0u8; points.len() * point_step];
    for (record, p) in data.chunks_exact_mut(point_step).zip(points) {
        for (k, v) in p.iter().enumerate() {
            record[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
        }
    }
    data
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Translation3, UnitQuaternion};

    #[test]
    fn padded_records_decode_in_place() {
        let pts = [[1.0, 2.0, 3.0], [-4.5, 0.25, 1e-3]];
        let mut data = encode(&pts, 16);
        // Garbage in the padding must not matter.
        data[12..16].copy_from_slice(&[0xde, 0xad, 0xbe, 0xef]);
        let view = CloudView::try_new(&data, 16, 0, 0, 10).expect("valid");
        assert_eq!(view.len(), 2);
        assert_eq!(view.iter().collect::<Vec<_>>(), pts.to_vec());
        assert_eq!(view.get(1), Some(pts[1]));
        assert_eq!(view.get(2), None);
        assert_eq!(view.shape(), None);
    }

    #[test]
    fn bad_layouts_are_rejected_with_their_values() {
        let data = vec![0u8; 48];
        assert_eq!(
            CloudView::try_new(&data, 8, 0, 0, 100).err(),
            Some(CloudError::PointStepTooSmall { point_step: 8 })
        );
        assert_eq!(
            CloudView::try_new(&data[..47], 16, 0, 0, 100).err(),
            Some(CloudError::LengthNotMultiple {
                len: 47,
                point_step: 16
            })
        );
        assert_eq!(
            CloudView::try_new(&data, 16, 2, 2, 100).err(),
            Some(CloudError::ShapeMismatch {
                width: 2,
                height: 2,
                product: 4,
                points: 3
            })
        );
        // Only one of width, height given is inconsistent too.
        assert!(matches!(
            CloudView::try_new(&data, 16, 3, 0, 100),
            Err(CloudError::ShapeMismatch { .. })
        ));
        assert_eq!(
            CloudView::try_new(&data, 12, 0, 0, 3).err(),
            Some(CloudError::TooManyPoints {
                points: 4,
                limit: 3
            })
        );
        let ok = CloudView::try_new(&data, 16, 3, 1, 3).expect("3 × 1 is 3 points");
        assert_eq!(ok.shape(), Some((3, 1)));
        let msg = CloudError::LengthNotMultiple {
            len: 47,
            point_step: 16,
        }
        .to_string();
        assert!(msg.contains("47") && msg.contains("16"), "{msg}");
    }

    #[test]
    fn empty_cloud_is_valid_and_empty() {
        let view = CloudView::try_new(&[], 16, 0, 0, 10).expect("valid");
        assert!(view.is_empty());
        assert_eq!(
            to_world(&view, &Isometry3::identity()),
            WorldCloud::default()
        );
    }

    #[test]
    fn non_finite_points_are_skipped_and_counted() {
        let pts = [
            [0.0, 0.0, 1.0],
            [f32::NAN, 0.0, 1.0],
            [0.5, f32::INFINITY, 1.0],
            [0.5, 0.5, f32::NEG_INFINITY],
            [1.0, 2.0, 3.0],
        ];
        let data = encode(&pts, 16);
        let view = CloudView::try_new(&data, 16, 5, 1, 100).expect("valid");
        let world_from_sensor = Isometry3::from_parts(
            Translation3::new(0.1, -0.2, 1.2),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.3),
        );
        let world = to_world(&view, &world_from_sensor);
        assert_eq!(world.non_finite, 3);
        assert_eq!(world.points.len(), 2);
        assert_eq!(world.as_flat().len(), 6);
        for (got, src) in world.points.iter().zip([pts[0], pts[4]]) {
            let want = world_from_sensor
                * Point3::new(f64::from(src[0]), f64::from(src[1]), f64::from(src[2]));
            for k in 0..3 {
                assert!(
                    (f64::from(got[k]) - want[k]).abs() < 1e-6,
                    "{got:?} vs {want}"
                );
            }
        }
    }

    /// Found by the `cloud` fuzz target: a finite record near `f32::MAX`,
    /// rotated, overflowed to infinity and was returned as a world point.
    #[test]
    fn points_that_overflow_in_the_transform_are_skipped_and_counted() {
        let big = f32::MAX;
        let pts = [[big, big, 0.0], [big, 0.0, 0.0], [0.5, 0.25, 1.0]];
        let data = encode(&pts, 12);
        let view = CloudView::try_new(&data, 12, 0, 0, 10).expect("valid");
        // 45° about z: (big, big) goes to (0, √2·big), beyond f32.
        let world_from_sensor = Isometry3::rotation(Vector3::z() * std::f64::consts::FRAC_PI_4);
        let world = to_world(&view, &world_from_sensor);
        assert_eq!(world.non_finite, 1);
        assert_eq!(world.points.len(), 2);
        assert!(world.as_flat().iter().all(|c| c.is_finite()), "{world:?}");
    }

    #[test]
    fn parallel_path_keeps_order_and_counts() {
        let n = 3 * POINTS_PER_CHUNK + 17;
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|i| {
                if i % 7 == 3 {
                    [f32::NAN; 3]
                } else {
                    [i as f32 * 1e-4, 0.0, 1.0]
                }
            })
            .collect();
        let data = encode(&pts, 12);
        let view = CloudView::try_new(&data, 12, 0, 0, n).expect("valid");
        let world = to_world(&view, &Isometry3::translation(0.0, 0.0, 1.0));
        let want: Vec<[f32; 3]> = pts
            .iter()
            .filter(|p| p[0].is_finite())
            .map(|p| [p[0], p[1], p[2] + 1.0])
            .collect();
        assert_eq!(world.non_finite, n - want.len());
        assert_eq!(world.points, want);
    }
}
