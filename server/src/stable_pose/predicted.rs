//! Stable poses predicted from the CAD (quasi-static): the faces of the
//! part's convex hull on which its centre of mass projects inside, each
//! weighted by the solid angle it subtends from the centre of mass.
//!
//! A part at rest on a planar support touches it with a face of its convex
//! hull. With the centre of mass c and a hull facet F of outward normal n,
//! the part rests on F when c's projection along n falls inside F (by a
//! margin). Dropped from a random orientation it lands on F with probability
//! about P(F) = Ω(F) / 4π, Ω(F) the solid angle of F seen from c. Seen in the
//! object frame, the support normal of that stable pose is u = −n: the
//! convention of [`super::StablePose::axis_in_object`] (u = Rᵀn, paper
//! III-A).

use std::f64::consts::PI;

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::mesh::Mesh;
use crate::mesh::hull::{FacetTolerance, HullFacet, hull_facets};
use crate::mesh::mass::{CentreOfMass, MassSource, centre_of_mass};
use crate::mesh::symmetry::PartSymmetry;

/// How stable poses are predicted. Lengths are ratios of the part's
/// diameter D; nothing is tuned to a part.
#[derive(Clone, Debug, PartialEq)]
pub struct PredictionParams {
    /// Hull triangles within this angle of a facet's normal join it, radians.
    pub facet_angle: f64,
    /// … and within this · D of its plane.
    pub facet_distance_ratio: f64,
    /// The centre of mass must project at least this · D inside a facet.
    pub margin_ratio: f64,
    /// Facets whose u agree within this angle modulo the part's symmetry,
    /// radians, …
    pub merge_angle: f64,
    /// … and whose centre-of-mass heights agree within this · D are one
    /// stable pose.
    pub merge_height_ratio: f64,
}

impl Default for PredictionParams {
    fn default() -> Self {
        Self {
            facet_angle: 2f64.to_radians(),
            facet_distance_ratio: 0.002,
            margin_ratio: 0.001,
            merge_angle: 3f64.to_radians(),
            merge_height_ratio: 0.005,
        }
    }
}

/// One predicted resting orientation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PredictedStablePose {
    /// u = −n: the support normal (world up at rest) in object coordinates.
    pub axis_in_object: Unit<Vector3<f64>>,
    /// Quasi-static probability Σ Ω / 4π over its facets.
    pub probability: f64,
    /// Height of the centre of mass above the support, metres.
    pub com_height: f64,
    /// The u of every facet merged into this pose under the part's
    /// symmetry, this pose's first.
    pub equivalent_axes: Vec<Unit<Vector3<f64>>>,
}

/// The stable poses predicted from a part's mesh, most likely first.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PredictedStablePoses {
    poses: Vec<PredictedStablePose>,
    symmetry: PartSymmetry,
    centre_of_mass: Option<CentreOfMass>,
    /// Why there are none, or what to know about them (a centre of mass
    /// taken from an open surface).
    note: Option<String>,
}

impl PredictedStablePoses {
    /// None, for `reason` (a model stored before they were computed).
    #[must_use]
    pub fn absent(reason: impl Into<String>) -> Self {
        Self {
            poses: Vec::new(),
            symmetry: PartSymmetry::None,
            centre_of_mass: None,
            note: Some(reason.into()),
        }
    }

    /// Predicts the stable poses of `mesh` (object frame, metres) of
    /// diameter `diameter`, merging those equivalent under `symmetry`.
    /// Never fails: a mesh without a solid hull gets none, with the reason.
    #[must_use]
    pub fn predict(
        mesh: &Mesh,
        diameter: f64,
        symmetry: PartSymmetry,
        params: &PredictionParams,
    ) -> Self {
        let Some(com) = centre_of_mass(mesh) else {
            return Self {
                symmetry,
                ..Self::absent("the mesh has no area")
            };
        };
        let tolerance = FacetTolerance {
            angle: params.facet_angle,
            distance: params.facet_distance_ratio * diameter,
        };
        let facets = match hull_facets(mesh, tolerance) {
            Ok(f) => f,
            Err(e) => {
                return Self {
                    symmetry,
                    centre_of_mass: Some(com),
                    ..Self::absent(format!("no stable pose: {e}"))
                };
            }
        };
        let margin = params.margin_ratio * diameter;
        let mut resting: Vec<PredictedStablePose> = facets
            .iter()
            .filter(|f| f.inset(&com.point) >= margin)
            .map(|f| {
                let u = Unit::new_unchecked(-f.normal.into_inner());
                PredictedStablePose {
                    axis_in_object: u,
                    probability: solid_angle(f, &com.point) / (4.0 * PI),
                    com_height: f.offset - f.normal.dot(&com.point.coords),
                    equivalent_axes: vec![u],
                }
            })
            .collect();
        resting.sort_by(|a, b| b.probability.total_cmp(&a.probability));
        let mut poses: Vec<PredictedStablePose> = Vec::new();
        for pose in resting {
            let same = poses.iter_mut().find(|p| {
                (p.com_height - pose.com_height).abs() <= params.merge_height_ratio * diameter
                    && symmetry.angle_modulo(&p.axis_in_object, &pose.axis_in_object)
                        <= params.merge_angle
            });
            match same {
                Some(p) => {
                    p.probability += pose.probability;
                    p.equivalent_axes.push(pose.axis_in_object);
                }
                None => poses.push(pose),
            }
        }
        poses.sort_by(|a, b| b.probability.total_cmp(&a.probability));
        let note = if poses.is_empty() {
            Some("no hull facet holds the centre of mass inside".to_owned())
        } else if com.source == MassSource::SurfaceCentroid {
            Some(
                "the mesh is not closed, so the centre of mass is the surface's centroid"
                    .to_owned(),
            )
        } else {
            None
        };
        Self {
            poses,
            symmetry,
            centre_of_mass: Some(com),
            note,
        }
    }

    /// The predicted stable poses, most likely first.
    #[must_use]
    pub fn poses(&self) -> &[PredictedStablePose] {
        &self.poses
    }

    /// The symmetry the poses were merged under.
    #[must_use]
    pub fn symmetry(&self) -> &PartSymmetry {
        &self.symmetry
    }

    #[must_use]
    pub fn centre_of_mass(&self) -> Option<&CentreOfMass> {
        self.centre_of_mass.as_ref()
    }

    /// Why there are none, or a caveat about them.
    #[must_use]
    pub fn note(&self) -> Option<&str> {
        self.note.as_deref()
    }

    /// The predicted stable pose a pose resting on a support is in: the one
    /// whose u is nearest u = Rᵀn (R = world_from_object's rotation, n the
    /// support normal, world frame), modulo the part's symmetry, when the
    /// angle is under `tolerance` radians.
    #[must_use]
    pub fn matches(
        &self,
        world_from_object: &Isometry3<f64>,
        support_normal: &Unit<Vector3<f64>>,
        tolerance: f64,
    ) -> Option<usize> {
        let u = Unit::new_normalize(
            world_from_object
                .rotation
                .inverse_transform_vector(support_normal),
        );
        self.matches_axis(&u, tolerance)
    }

    /// The predicted stable pose nearest `axis_in_object` (a u), modulo the
    /// part's symmetry, when the angle is under `tolerance` radians.
    #[must_use]
    pub fn matches_axis(
        &self,
        axis_in_object: &Unit<Vector3<f64>>,
        tolerance: f64,
    ) -> Option<usize> {
        self.poses
            .iter()
            .enumerate()
            .map(|(i, p)| {
                (
                    i,
                    self.symmetry
                        .angle_modulo(axis_in_object, &p.axis_in_object),
                )
            })
            .filter(|(_, a)| *a < tolerance)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i)
    }

    /// A pose of the part at rest in stable pose `index` on the plane z = 0
    /// with world up z, its centre of mass above the origin
    /// (world_from_object).
    #[must_use]
    pub fn resting_pose(&self, index: usize) -> Option<Isometry3<f64>> {
        let pose = self.poses.get(index)?;
        let com = self.centre_of_mass?.point;
        let rotation = UnitQuaternion::rotation_between(&pose.axis_in_object, &Vector3::z())
            .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI));
        let t = Vector3::new(0.0, 0.0, pose.com_height) - rotation * com.coords;
        Some(Isometry3::from_parts(Translation3::from(t), rotation))
    }
}

/// Ω of a convex facet seen from `from`: the sum over its fan triangles of
/// 2·atan2(|a·(b×c)|, abc + (a·b)c + (a·c)b + (b·c)a) (Van Oosterom and
/// Strackee), steradians.
fn solid_angle(facet: &HullFacet, from: &Point3<f64>) -> f64 {
    let p = &facet.polygon;
    let a = p[0] - from;
    (1..p.len() - 1)
        .map(|i| {
            let (b, c) = (p[i] - from, p[i + 1] - from);
            let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
            let num = a.dot(&b.cross(&c)).abs();
            let den = la * lb * lc + a.dot(&b) * lc + a.dot(&c) * lb + b.dot(&c) * la;
            2.0 * num.atan2(den)
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;
    use crate::mesh::symmetry::{SymmetryParams, detect};

    fn predict(mesh: &Mesh) -> PredictedStablePoses {
        let d = shapes::diameter(mesh);
        let symmetry = detect(mesh, d, None, &SymmetryParams::default());
        PredictedStablePoses::predict(mesh, d, symmetry, &PredictionParams::default())
    }

    fn total(p: &PredictedStablePoses) -> f64 {
        p.poses().iter().map(|s| s.probability).sum()
    }

    #[test]
    fn a_cube_rests_on_its_six_faces_alike() {
        let p = predict(&shapes::cuboid(0.03, 0.03, 0.03));
        assert_eq!(p.poses().len(), 6, "{p:?}");
        for s in p.poses() {
            assert!((s.probability - 1.0 / 6.0).abs() < 1e-6, "{s:?}");
            assert!((s.com_height - 0.015).abs() < 1e-6);
        }
        assert!(p.note().is_none());
    }

    #[test]
    fn a_tall_box_rests_most_likely_on_its_large_faces() {
        // 10 × 20 × 60 mm: the 20 × 60 faces (normals ±x) subtend the most.
        let p = predict(&shapes::cuboid(0.01, 0.02, 0.06));
        assert!((total(&p) - 1.0).abs() < 1e-6);
        let first = &p.poses()[0];
        assert!(first.axis_in_object.x.abs() > 0.999, "{p:?}");
        assert!((first.com_height - 0.005).abs() < 1e-6);
        // Both large faces are in it, merged under the 2-fold symmetry, or
        // the first two poses are those faces.
        let large: usize = p
            .poses()
            .iter()
            .take(2)
            .flat_map(|s| &s.equivalent_axes)
            .filter(|u| u.x.abs() > 0.999)
            .count();
        assert_eq!(large, 2, "{p:?}");
        let ends = p
            .poses()
            .iter()
            .find(|s| s.axis_in_object.z.abs() > 0.999)
            .unwrap();
        assert!(ends.probability < first.probability / 2.0);
    }

    #[test]
    fn a_disc_rests_on_its_faces_and_on_its_side() {
        let p = predict(&shapes::cylinder(0.03, 0.01, 64));
        assert!(matches!(p.symmetry(), PartSymmetry::Continuous { .. }));
        assert_eq!(p.poses().len(), 3, "{p:?}");
        assert!((total(&p) - 1.0).abs() < 1e-6);
        let side = p
            .poses()
            .iter()
            .find(|s| s.axis_in_object.z.abs() < 0.01)
            .unwrap();
        assert_eq!(side.equivalent_axes.len(), 64);
        // A flat disc lies on a face far more often than on its rim.
        assert!(p.poses()[0].axis_in_object.z.abs() > 0.999);
        assert!(side.probability < 0.3);
    }

    #[test]
    fn a_hex_prism_has_two_ends_and_one_side_under_its_symmetry() {
        let p = predict(&shapes::prism(
            &shapes::regular_polygon(6, 0.02, 0.0),
            [0.0, 0.0],
            0.05,
        ));
        assert!(
            matches!(p.symmetry(), PartSymmetry::Discrete { order: 6, .. }),
            "{:?}",
            p.symmetry()
        );
        assert_eq!(p.poses().len(), 3, "{p:?}");
        let side = &p.poses()[0];
        assert_eq!(side.equivalent_axes.len(), 6);
        assert!(side.axis_in_object.z.abs() < 1e-6);
        assert!((side.com_height - 0.02 * 3f64.sqrt() / 2.0).abs() < 1e-6);
        assert!((total(&p) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn an_l_bracket_rests_on_facets_of_its_hull_that_hold_the_centre_of_mass() {
        let p = predict(&shapes::l_bracket());
        assert_eq!(*p.symmetry(), PartSymmetry::None);
        // Its hull is a pentagonal prism; the facets under the centre of mass.
        assert!(p.poses().len() >= 3 && p.poses().len() <= 7, "{p:?}");
        let com = p.centre_of_mass().unwrap().point;
        for (i, s) in p.poses().iter().enumerate() {
            assert!(s.com_height > 0.0);
            assert!(((p.resting_pose(i).unwrap() * com).z - s.com_height).abs() < 1e-9);
            assert_eq!(s.equivalent_axes.len(), 1);
        }
        assert!(total(&p) <= 1.0 + 1e-9);
    }

    #[test]
    fn a_cone_rests_on_its_base_or_its_side_never_its_tip() {
        let p = predict(&shapes::cone(0.02, 0.06, 64));
        assert!(matches!(p.symmetry(), PartSymmetry::Continuous { .. }));
        // Resting on the base: world up is +z in the object.
        assert!(p.poses().iter().any(|s| s.axis_in_object.z > 0.999));
        // Nothing stands on the tip (u = −z), and the side is one pose.
        assert!(p.poses().iter().all(|s| s.axis_in_object.z > -0.9));
        assert_eq!(p.poses().len(), 2, "{p:?}");
    }

    #[test]
    fn a_facet_beside_the_centre_of_mass_is_not_stable() {
        // A prism over an obtuse triangle: the centre of mass (x = 43 mm)
        // projects beyond the short side from (60, 0) to (70, 10).
        let mesh = shapes::prism(
            &[[0.0, 0.0], [0.06, 0.0], [0.07, 0.01]],
            [0.043, 0.003],
            0.01,
        );
        let p = predict(&mesh);
        let com = p.centre_of_mass().unwrap().point;
        assert!((com.x - 0.13 / 3.0).abs() < 1e-6);
        let short_side_u = Unit::new_normalize(Vector3::new(-1.0, 1.0, 0.0));
        assert!(!p.poses().is_empty());
        assert!(
            p.poses()
                .iter()
                .all(|s| s.axis_in_object.dot(&short_side_u) < 0.99),
            "{p:?}"
        );
        // Its solid angle is lost, not given to a neighbour.
        assert!(total(&p) < 1.0 - 1e-3);
    }

    #[test]
    fn a_flat_triangle_has_no_stable_pose_and_says_why() {
        let mesh = shapes::flat_triangle();
        let p = predict(&mesh);
        assert!(p.poses().is_empty());
        assert!(
            p.note().unwrap().contains("no stable pose"),
            "{:?}",
            p.note()
        );
    }

    #[test]
    fn an_open_mesh_says_its_centre_of_mass_is_the_surface_centroid() {
        let mut mesh = shapes::cuboid(0.02, 0.03, 0.04);
        mesh.triangles.pop();
        let p = predict(&mesh);
        assert!(!p.poses().is_empty());
        assert!(p.note().unwrap().contains("not closed"));
    }

    #[test]
    fn a_resting_pose_matches_its_stable_pose_whatever_its_yaw() {
        let p = predict(&shapes::cuboid(0.01, 0.02, 0.06));
        let tolerance = crate::stable_pose::DEFAULT_STABLE_POSE_ANGLE;
        let up = Vector3::z_axis();
        for i in 0..p.poses().len() {
            let rest = p.resting_pose(i).unwrap();
            let yaw = Isometry3::rotation(Vector3::new(0.0, 0.0, 1.3));
            assert_eq!(p.matches(&(yaw * rest), &up, tolerance), Some(i));
            // The centre of mass is at the pose's height above the plane.
            let com = p.centre_of_mass().unwrap().point;
            assert!(((rest * com).z - p.poses()[i].com_height).abs() < 1e-9);
        }
        // Tilted by 30° off any face: no stable pose.
        let tilted = Isometry3::rotation(Vector3::new(0.5, 0.0, 0.0)) * p.resting_pose(0).unwrap();
        assert_eq!(p.matches(&tilted, &up, tolerance), None);
    }
}
