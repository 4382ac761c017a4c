//! Small shared tools: a seeded RNG, an open-addressing voxel index, voxel keys
//! and the rigid frame that moves an oriented point onto the x axis.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};

/// SplitMix64: deterministic, seedable, good enough for sampling.
#[derive(Clone, Debug)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub(crate) fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [0, n); n > 0.
    pub(crate) fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 11) % n as u64) as usize
    }
}

pub(crate) const KEY_BITS: u32 = 21;
const KEY_OFFSET: i64 = 1 << (KEY_BITS - 1);
const KEY_MASK: u64 = (1 << KEY_BITS) - 1;

/// Packs integer voxel coordinates into one key; `None` beyond ±2²⁰ cells.
#[inline]
pub(crate) fn voxel_key(c: [i32; 3]) -> Option<u64> {
    let mut key = 0u64;
    for (axis, &v) in c.iter().enumerate() {
        let shifted = v as i64 + KEY_OFFSET;
        if !(0..(1 << KEY_BITS)).contains(&shifted) {
            return None;
        }
        key |= (shifted as u64 & KEY_MASK) << (KEY_BITS * (2 - axis as u32));
    }
    Some(key)
}

/// Integer cell of a point for a grid of pitch `inv_step`⁻¹.
#[inline]
pub(crate) fn cell_of(p: &[f32; 3], inv_step: f32) -> [i32; 3] {
    [
        (p[0] * inv_step).floor() as i32,
        (p[1] * inv_step).floor() as i32,
        (p[2] * inv_step).floor() as i32,
    ]
}

/// An open-addressing map from a voxel key to a dense index (no deletion).
#[derive(Clone, Debug)]
pub(crate) struct KeyIndex {
    keys: Vec<u64>,
    vals: Vec<u32>,
    shift: u32,
}

const EMPTY: u64 = u64::MAX;

impl KeyIndex {
    pub(crate) fn with_capacity(n: usize) -> Self {
        let cap = (2 * n.max(8)).next_power_of_two();
        Self {
            keys: vec![EMPTY; cap],
            vals: vec![0; cap],
            shift: 64 - cap.trailing_zeros(),
        }
    }

    #[inline]
    fn slot(&self, key: u64) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize
    }

    /// Inserts or overwrites.
    pub(crate) fn insert(&mut self, key: u64, val: u32) {
        let mask = self.keys.len() - 1;
        let mut i = self.slot(key);
        loop {
            if self.keys[i] == EMPTY || self.keys[i] == key {
                self.keys[i] = key;
                self.vals[i] = val;
                return;
            }
            i = (i + 1) & mask;
        }
    }

    #[inline]
    pub(crate) fn get(&self, key: u64) -> Option<u32> {
        let mask = self.keys.len() - 1;
        let mut i = self.slot(key);
        loop {
            let k = self.keys[i];
            if k == key {
                return Some(self.vals[i]);
            }
            if k == EMPTY {
                return None;
            }
            i = (i + 1) & mask;
        }
    }

    #[inline]
    pub(crate) fn get_cell(&self, c: [i32; 3]) -> Option<u32> {
        voxel_key(c).and_then(|k| self.get(k))
    }
}

/// The rigid transform T with T·p = 0 and T·n = +x (Drost et al. 2010, Fig. 3).
pub(crate) fn frame_to_x(p: &Point3<f32>, n: &Vector3<f32>) -> Isometry3<f32> {
    let rot = UnitQuaternion::rotation_between(n, &Vector3::x()).unwrap_or_else(|| {
        // n = −x: any half turn about an axis ⟂ x.
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f32::consts::PI)
    });
    let t = -(rot * p.coords);
    Isometry3::from_parts(Translation3::from(t), rot)
}

/// Eigen-decomposition of a symmetric 3×3: (eigenvalues ascending, vectors as
/// columns in the same order).
pub(crate) fn sorted_eigen(c: &Matrix3<f64>) -> ([f64; 3], Matrix3<f64>) {
    let eig = c.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let vals = [
        eig.eigenvalues[order[0]],
        eig.eigenvalues[order[1]],
        eig.eigenvalues[order[2]],
    ];
    let vecs = Matrix3::from_columns(&[
        eig.eigenvectors.column(order[0]).into_owned(),
        eig.eigenvectors.column(order[1]).into_owned(),
        eig.eigenvectors.column(order[2]).into_owned(),
    ]);
    (vals, vecs)
}

/// The unit eigenvector of the smallest eigenvalue of a symmetric positive
/// semi-definite 3×3 (a scatter matrix). adj(A) = det(A)·A⁻¹ has the same
/// eigenvectors with eigenvalues λ₁λ₂ ≥ λ₀λ₂ ≥ λ₀λ₁, so its widest column,
/// refined by three power steps, is the normal of a surface patch. `None`
/// when A has rank ≤ 1 (points on a line or at one spot).
pub(crate) fn smallest_eigenvector(a: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let (a00, a01, a02, a11, a12, a22) = (
        a[(0, 0)],
        a[(0, 1)],
        a[(0, 2)],
        a[(1, 1)],
        a[(1, 2)],
        a[(2, 2)],
    );
    let adj = Matrix3::new(
        a11 * a22 - a12 * a12,
        a02 * a12 - a01 * a22,
        a01 * a12 - a02 * a11,
        a02 * a12 - a01 * a22,
        a00 * a22 - a02 * a02,
        a01 * a02 - a00 * a12,
        a01 * a12 - a02 * a11,
        a01 * a02 - a00 * a12,
        a00 * a11 - a01 * a01,
    );
    let mut v = (0..3)
        .map(|c| adj.column(c).into_owned())
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
    for _ in 0..3 {
        let n = v.norm();
        if !(n > 0.0 && n.is_finite()) {
            return None;
        }
        v = adj * (v / n);
    }
    let n = v.norm();
    (n > 0.0 && n.is_finite()).then(|| v / n)
}

#[inline]
pub(crate) fn sub(a: &[f32; 3], b: &[f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub(crate) fn dot(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn norm2(a: &[f32; 3]) -> f32 {
    dot(a, a)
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
    fn frame_to_x_maps_point_and_normal() {
        let p = Point3::new(0.1, -0.2, 0.3);
        for n in [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(-1.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.4, 0.5).normalize(),
        ] {
            let t = frame_to_x(&p, &n);
            assert!((t * p).coords.norm() < 1e-6);
            assert!((t * n - Vector3::x()).norm() < 1e-5);
        }
    }

    #[test]
    fn adjugate_eigenvector_matches_nalgebra() {
        let mut rng = SplitMix64::new(3);
        for _ in 0..200 {
            // A surface patch: one principal spread at most a fifth of the others.
            let r = nalgebra::Rotation3::from_scaled_axis(Vector3::from_fn(|_, _| {
                rng.next_f32() as f64 * 3.0
            }));
            let l = Vector3::new(
                0.2 * rng.next_f32() as f64,
                0.5 + rng.next_f32() as f64,
                1.0 + rng.next_f32() as f64,
            );
            let a = r.matrix() * Matrix3::from_diagonal(&l) * r.matrix().transpose() * 1e-5;
            let (_, vecs) = sorted_eigen(&a);
            let e = smallest_eigenvector(&a).unwrap();
            assert!(e.dot(&vecs.column(0)).abs() > 0.999, "{a}");
        }
    }

    #[test]
    fn key_index_round_trip() {
        let mut idx = KeyIndex::with_capacity(100);
        for i in 0..100i32 {
            idx.insert(voxel_key([i, -i, 3 * i]).unwrap(), i as u32);
        }
        for i in 0..100i32 {
            assert_eq!(idx.get_cell([i, -i, 3 * i]), Some(i as u32));
        }
        assert_eq!(idx.get_cell([1, 1, 1]), None);
        assert_eq!(icosphere(2).len(), 162);
    }
}
