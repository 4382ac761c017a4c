//! Small linear algebra shared by the constraint fits, the mesh checks, the
//! segmenter and the pose estimator: the sorted eigen-decomposition of a
//! symmetric 3×3 and the smallest eigenvector of a scatter matrix, the
//! covariance of a point set about its centroid, raw second moments that
//! add up point by point and block by block, and `[f32; 3]` arithmetic for
//! the loops that keep points as contiguous f32 triples.

use nalgebra::{Matrix3, Point3, Vector3};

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

/// The centroid of `points` and their covariance about it,
/// Σ(p − c)(p − c)ᵀ/N, m², summed in f64. `points` is not empty.
pub(crate) fn centred_covariance(points: &[Point3<f32>]) -> (Vector3<f64>, Matrix3<f64>) {
    let n = points.len() as f64;
    let centroid = points
        .iter()
        .fold(Vector3::zeros(), |s, p| s + p.coords.cast::<f64>())
        / n;
    let mut scatter = Matrix3::zeros();
    for p in points {
        let d = p.coords.cast::<f64>() - centroid;
        scatter += d * d.transpose();
    }
    (centroid, scatter / n)
}

/// Count, Σq and the upper triangle of Σqqᵀ (xx, xy, xz, yy, yz, zz) of
/// points q, in f64: what a plane or normal fit needs, gathered in one pass
/// with no allocation. The moments of disjoint sets add
/// ([`RawMoments::merge`]). Keep q small (relative to a point nearby):
/// the central moments are differences of raw ones.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RawMoments {
    n: u32,
    sum: [f64; 3],
    sum2: [f64; 6],
}

impl RawMoments {
    #[inline]
    pub(crate) fn add(&mut self, x: f64, y: f64, z: f64) {
        self.n += 1;
        self.sum[0] += x;
        self.sum[1] += y;
        self.sum[2] += z;
        self.sum2[0] += x * x;
        self.sum2[1] += x * y;
        self.sum2[2] += x * z;
        self.sum2[3] += y * y;
        self.sum2[4] += y * z;
        self.sum2[5] += z * z;
    }

    #[inline]
    pub(crate) fn merge(&mut self, other: &Self) {
        self.n += other.n;
        for (a, b) in self.sum.iter_mut().zip(&other.sum) {
            *a += b;
        }
        for (a, b) in self.sum2.iter_mut().zip(&other.sum2) {
            *a += b;
        }
    }

    pub(crate) fn count(&self) -> u32 {
        self.n
    }

    /// Σq / N (the origin of an empty set).
    pub(crate) fn mean(&self) -> [f64; 3] {
        let n = f64::from(self.n.max(1));
        self.sum.map(|s| s / n)
    }

    /// The scatter about the mean, Σ(q − q̄)(q − q̄)ᵀ = Σqqᵀ − ΣqΣqᵀ/N, m²:
    /// the covariance times N, for fits that need only its eigenvectors.
    pub(crate) fn scatter(&self) -> Matrix3<f64> {
        let (s, s2) = (&self.sum, &self.sum2);
        let k = 1.0 / f64::from(self.n.max(1));
        let c = |a: usize, i: usize, j: usize| s2[a] - s[i] * s[j] * k;
        let (xy, xz, yz) = (c(1, 0, 1), c(2, 0, 2), c(4, 1, 2));
        Matrix3::new(c(0, 0, 0), xy, xz, xy, c(3, 1, 1), yz, xz, yz, c(5, 2, 2))
    }

    /// The plane the points lie closest to: their mean and the axis of
    /// their smallest spread.
    pub(crate) fn plane(&self) -> ([f64; 3], [f64; 3]) {
        let (_, vecs) = sorted_eigen(&self.covariance());
        (self.mean(), [vecs[(0, 0)], vecs[(1, 0)], vecs[(2, 0)]])
    }

    /// The covariance about the mean, Σqqᵀ/N − q̄q̄ᵀ, m².
    pub(crate) fn covariance(&self) -> Matrix3<f64> {
        let n = f64::from(self.n.max(1));
        let m = self.mean();
        let c = |a: usize, i: usize, j: usize| self.sum2[a] / n - m[i] * m[j];
        let (xy, xz, yz) = (c(1, 0, 1), c(2, 0, 2), c(4, 1, 2));
        Matrix3::new(c(0, 0, 0), xy, xz, xy, c(3, 1, 1), yz, xz, yz, c(5, 2, 2))
    }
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

/// A vector as an f32 triple.
#[inline]
pub(crate) fn f32x3(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    #[test]
    fn raw_moments_agree_with_the_centred_covariance_and_add_by_blocks() {
        let mut rng = Pcg64::seed_from_u64(5);
        let pts: Vec<Point3<f32>> = (0..300)
            .map(|_| {
                Point3::new(
                    0.1 * rng.random::<f32>(),
                    0.02 * rng.random::<f32>(),
                    0.05 * rng.random::<f32>() - 0.03,
                )
            })
            .collect();
        let (mut all, mut head, mut tail) = Default::default();
        for (i, p) in pts.iter().enumerate() {
            let q = p.coords.cast::<f64>();
            RawMoments::add(&mut all, q.x, q.y, q.z);
            let part: &mut RawMoments = if i < 100 { &mut head } else { &mut tail };
            part.add(q.x, q.y, q.z);
        }
        head.merge(&tail);
        assert_eq!(head.count(), 300);
        let (centroid, cov) = centred_covariance(&pts);
        for k in 0..3 {
            assert!((all.mean()[k] - centroid[k]).abs() < 1e-12);
            assert!((head.mean()[k] - centroid[k]).abs() < 1e-12);
        }
        assert!((all.covariance() - cov).abs().max() < 1e-12);
        assert!((head.scatter() / 300.0 - cov).abs().max() < 1e-12);
        // The thinnest axis is y: y spans 0.02, z 0.05, x 0.1.
        let (vals, vecs) = sorted_eigen(&all.covariance());
        assert!(vecs[(1, 0)].abs() > 0.99, "{vecs}");
        assert!(vals[0] > 0.0 && vals[0] < vals[1]);
    }

    #[test]
    fn adjugate_eigenvector_matches_nalgebra() {
        let mut rng = Pcg64::seed_from_u64(3);
        for _ in 0..200 {
            // A surface patch: one principal spread at most a fifth of the others.
            let r = nalgebra::Rotation3::from_scaled_axis(Vector3::from_fn(|_, _| {
                rng.random::<f64>() * 3.0
            }));
            let l = Vector3::new(
                0.2 * rng.random::<f64>(),
                0.5 + rng.random::<f64>(),
                1.0 + rng.random::<f64>(),
            );
            let a = r.matrix() * Matrix3::from_diagonal(&l) * r.matrix().transpose() * 1e-5;
            let (_, vecs) = sorted_eigen(&a);
            let e = smallest_eigenvector(&a).unwrap();
            assert!(e.dot(&vecs.column(0)).abs() > 0.999, "{a}");
        }
    }
}
