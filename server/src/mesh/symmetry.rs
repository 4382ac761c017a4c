//! The rotational symmetry of a part from its mesh: none, continuous about
//! an axis, or discrete N-fold about an axis.
//!
//! A rotation is a symmetry when it maps the surface onto itself: at least
//! [`SymmetryParams::min_fraction`] of area-uniform surface samples, rotated,
//! lie within [`SymmetryParams::distance_ratio`] · D of the surface (D the
//! part's diameter). Features smaller than the rest (a boss, bolt holes)
//! therefore do not break a symmetry: it is the part's near symmetry.

use std::f64::consts::TAU;

use nalgebra::{Point3, Rotation3, SymmetricEigen, Unit, Vector3};
use parry3d::query::PointQuery;
use parry3d::shape::TriMesh;
use serde::{Deserialize, Serialize};

use super::Mesh;
use crate::maths::centred_covariance;

/// How symmetry is tested. Lengths are ratios of the diameter D.
#[derive(Clone, Debug, PartialEq)]
pub struct SymmetryParams {
    /// Surface samples rotated per test.
    pub samples: usize,
    /// A rotated sample matches when it is within this · D of the surface.
    pub distance_ratio: f64,
    /// Fraction of rotated samples that must match.
    pub min_fraction: f64,
    /// The largest discrete order tested.
    pub max_order: u32,
}

impl Default for SymmetryParams {
    fn default() -> Self {
        Self {
            samples: 600,
            distance_ratio: 0.01,
            min_fraction: 0.9,
            max_order: 36,
        }
    }
}

/// The rotational symmetry of a part, object frame.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub enum PartSymmetry {
    /// No rotation maps the part onto itself.
    #[default]
    None,
    /// Every rotation about the axis does (a cylinder, a cone).
    Continuous {
        point: Point3<f64>,
        axis: Unit<Vector3<f64>>,
    },
    /// Rotations by multiples of 2π / order about the axis do (a hex prism:
    /// 6, a gear: its tooth count).
    Discrete {
        point: Point3<f64>,
        axis: Unit<Vector3<f64>>,
        order: u32,
    },
}

impl PartSymmetry {
    /// The axis (a point on it, its direction), if any.
    #[must_use]
    pub fn axis(&self) -> Option<(Point3<f64>, Unit<Vector3<f64>>)> {
        match self {
            Self::None => None,
            Self::Continuous { point, axis } | Self::Discrete { point, axis, .. } => {
                Some((*point, *axis))
            }
        }
    }

    /// The smallest angle between `v` and an image of `w` under the symmetry's
    /// rotations, radians.
    #[must_use]
    pub fn angle_modulo(&self, v: &Unit<Vector3<f64>>, w: &Unit<Vector3<f64>>) -> f64 {
        let angle = |a: &Vector3<f64>, b: &Vector3<f64>| a.dot(b).clamp(-1.0, 1.0).acos();
        match self {
            Self::None => angle(v, w),
            Self::Continuous { axis, .. } => (angle(v, axis) - angle(w, axis)).abs(),
            Self::Discrete { axis, order, .. } => (0..*order)
                .map(|k| {
                    let r =
                        Rotation3::from_axis_angle(axis, TAU * f64::from(k) / f64::from(*order));
                    angle(v, &(r * w.into_inner()))
                })
                .fold(f64::INFINITY, f64::min),
        }
    }
}

/// The part's symmetry. `hint` is an axis to try first (the estimator's,
/// [`crate::locate::PreparedModel::symmetry_axis`]); the principal axes of
/// the surface through its centroid are tried too, each but a degenerate
/// one (of an isotropic spread, such as a cube's). The highest order wins:
/// continuous, then the largest N; among equals, the first tried.
#[must_use]
pub fn detect(
    mesh: &Mesh,
    diameter: f64,
    hint: Option<(Point3<f64>, Unit<Vector3<f64>>)>,
    params: &SymmetryParams,
) -> PartSymmetry {
    let Ok(trimesh) = mesh.to_trimesh() else {
        return PartSymmetry::None;
    };
    let samples = surface_samples(mesh, params.samples);
    if samples.len() < 10 || diameter.is_nan() || diameter <= 0.0 {
        return PartSymmetry::None;
    }
    let test = Tester {
        mesh: &trimesh,
        samples: &samples,
        tolerance: params.distance_ratio * diameter,
        max_misses: ((1.0 - params.min_fraction) * samples.len() as f64).floor() as usize,
    };
    let mut candidates: Vec<(Point3<f64>, Unit<Vector3<f64>>)> = hint.into_iter().collect();
    candidates.extend(principal_axes(&samples));
    let mut best = PartSymmetry::None;
    let mut best_rank = 1;
    for (point, axis) in candidates {
        if test.continuous(&point, &axis) {
            return PartSymmetry::Continuous { point, axis };
        }
        if let Some(order) = (best_rank + 1..=params.max_order)
            .rev()
            .find(|&n| test.discrete(&point, &axis, n))
        {
            best_rank = order;
            best = PartSymmetry::Discrete { point, axis, order };
        }
    }
    best
}

struct Tester<'a> {
    mesh: &'a TriMesh,
    samples: &'a [Point3<f32>],
    tolerance: f64,
    max_misses: usize,
}

impl Tester<'_> {
    /// Whether the rotation by `angle` about the axis maps the surface onto
    /// itself (stops at the first miss too many).
    fn maps(&self, point: &Point3<f64>, axis: &Unit<Vector3<f64>>, angle: f64) -> bool {
        let r = Rotation3::from_axis_angle(axis, angle);
        let mut misses = 0;
        for p in self.samples {
            let q = point + r * (p.cast::<f64>() - point);
            let d = self.mesh.distance_to_local_point(&q.cast::<f32>(), false);
            if f64::from(d) > self.tolerance {
                misses += 1;
                if misses > self.max_misses {
                    return false;
                }
            }
        }
        true
    }

    /// Rotations by fractions of a turn that are no k/N for N ≤ 36 within
    /// half a degree.
    fn continuous(&self, point: &Point3<f64>, axis: &Unit<Vector3<f64>>) -> bool {
        [0.236_068, 0.414_214, 0.618_034, 0.732_051]
            .iter()
            .all(|f| self.maps(point, axis, TAU * f))
    }

    /// Every rotation by k·2π/N, k = 1 … N/2 (the others are their
    /// inverses).
    fn discrete(&self, point: &Point3<f64>, axis: &Unit<Vector3<f64>>, order: u32) -> bool {
        (1..=order / 2).all(|k| self.maps(point, axis, TAU * f64::from(k) / f64::from(order)))
    }
}

/// Area-uniform, deterministic samples: triangles at evenly spaced
/// quantiles of the cumulative area, points at golden-ratio barycentrics.
fn surface_samples(mesh: &Mesh, count: usize) -> Vec<Point3<f32>> {
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize].coords.cast::<f64>());
        total += 0.5 * (b - a).cross(&(c - a)).norm();
        cumulative.push(total);
    }
    if total <= 0.0 || count == 0 {
        return Vec::new();
    }
    let golden = 0.618_033_988_749_895_f64;
    (0..count)
        .map(|k| {
            let u = (k as f64 + 0.5) / count as f64 * total;
            let t = cumulative
                .partition_point(|&c| c < u)
                .min(mesh.triangles.len() - 1);
            let [a, b, c] =
                mesh.triangles[t].map(|i| mesh.vertices[i as usize].coords.cast::<f64>());
            let r1 = ((k as f64 * golden).fract()).sqrt();
            let r2 = (k as f64 * golden * golden).fract();
            Point3::from(a * (1.0 - r1) + b * (r1 * (1.0 - r2)) + c * (r1 * r2)).cast::<f32>()
        })
        .collect()
}

/// The principal axes of the samples through their centroid, the most
/// distinct first, without those whose eigenvalue another shares (within
/// 1 %), as their directions are arbitrary.
fn principal_axes(samples: &[Point3<f32>]) -> Vec<(Point3<f64>, Unit<Vector3<f64>>)> {
    let (centroid, covariance) = centred_covariance(samples);
    let eigen = SymmetricEigen::new(covariance);
    let values = eigen.eigenvalues;
    let scale = values.max().max(1e-30);
    let mut axes: Vec<(f64, Point3<f64>, Unit<Vector3<f64>>)> = (0..3)
        .filter_map(|i| {
            let gap = (0..3)
                .filter(|&j| j != i)
                .map(|j| (values[i] - values[j]).abs() / scale)
                .fold(f64::INFINITY, f64::min);
            let axis = Unit::try_new(eigen.eigenvectors.column(i).into_owned(), 1e-12)?;
            (gap > 0.01).then_some((gap, Point3::from(centroid), axis))
        })
        .collect();
    axes.sort_by(|a, b| b.0.total_cmp(&a.0));
    axes.into_iter().map(|(_, p, a)| (p, a)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    fn symmetry(mesh: &Mesh) -> PartSymmetry {
        detect(
            mesh,
            shapes::diameter(mesh),
            None,
            &SymmetryParams::default(),
        )
    }

    fn order(s: &PartSymmetry) -> Option<u32> {
        match s {
            PartSymmetry::Discrete { order, .. } => Some(*order),
            _ => None,
        }
    }

    #[test]
    fn a_hex_prism_is_six_fold_about_its_axis() {
        let s = symmetry(&shapes::prism(
            &shapes::regular_polygon(6, 0.012, 0.0),
            [0.0, 0.0],
            0.01,
        ));
        assert_eq!(order(&s), Some(6), "{s:?}");
        assert!(s.axis().unwrap().1.z.abs() > 0.999);
    }

    #[test]
    fn a_star_prism_has_its_tooth_count() {
        for teeth in [5, 12] {
            let s = symmetry(&shapes::star_prism(teeth, 0.04, 0.03, 0.015));
            assert_eq!(order(&s), Some(teeth as u32), "{teeth}: {s:?}");
        }
    }

    #[test]
    fn a_cylinder_is_continuous() {
        let s = symmetry(&shapes::cylinder(0.01, 0.08, 96));
        assert!(matches!(s, PartSymmetry::Continuous { .. }), "{s:?}");
        assert!(s.axis().unwrap().1.z.abs() > 0.999);
    }

    #[test]
    fn an_asymmetric_bracket_has_none() {
        assert_eq!(symmetry(&shapes::l_bracket()), PartSymmetry::None);
    }

    #[test]
    fn angles_are_taken_modulo_the_symmetry() {
        let axis = Vector3::z_axis();
        let point = Point3::origin();
        let x = Vector3::x_axis();
        let tilted = Unit::new_normalize(Vector3::new(0.0, 1.0, 0.1));
        let hex = PartSymmetry::Discrete {
            point,
            axis,
            order: 6,
        };
        let y60 = Unit::new_normalize(Vector3::new(0.5, 3f64.sqrt() / 2.0, 0.0));
        assert!(hex.angle_modulo(&x, &y60) < 1e-9);
        assert!((PartSymmetry::None.angle_modulo(&x, &y60) - TAU / 6.0).abs() < 1e-9);
        let round = PartSymmetry::Continuous { point, axis };
        assert!((round.angle_modulo(&x, &tilted) - 0.1f64.atan()).abs() < 1e-9);
    }
}
