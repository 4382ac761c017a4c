//! The centre of mass of a part from its mesh: the solid's, by the
//! divergence theorem, when the mesh is closed; the surface's otherwise.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::Mesh;

/// Where a centre of mass came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MassSource {
    /// The solid of uniform density bounded by a closed, consistently wound
    /// mesh.
    Solid,
    /// The area-weighted centroid of the surface: the mesh is not closed (or
    /// encloses no volume), so it bounds no solid.
    SurfaceCentroid,
}

/// The centre of mass of a part, object frame, metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CentreOfMass {
    pub point: Point3<f64>,
    pub source: MassSource,
    /// The enclosed volume, m³ (0 for [`MassSource::SurfaceCentroid`]).
    pub volume: f64,
}

/// The centre of mass of `mesh`, or `None` when it has no area.
///
/// For a closed mesh, with each triangle (a, b, c) and the tetrahedron it
/// spans with a reference point o: V = Σ Vᵢ, Vᵢ = (a−o)·((b−o)×(c−o)) / 6 and
/// c = o + Σ Vᵢ (a + b + c − 3o) / 4 / V (the divergence theorem; independent
/// of o and of the global winding). A mesh is closed when every edge is shared
/// by exactly two triangles that traverse it in opposite directions.
#[must_use]
pub fn centre_of_mass(mesh: &Mesh) -> Option<CentreOfMass> {
    let o = reference_point(mesh)?;
    let corners = |t: &[u32; 3]| t.map(|i| mesh.vertices[i as usize].coords.cast::<f64>() - o);
    let mut area = 0.0;
    let mut area_moment = Vector3::zeros();
    let mut volume = 0.0;
    let mut volume_moment = Vector3::zeros();
    for t in &mesh.triangles {
        let [a, b, c] = corners(t);
        let twice_area = (b - a).cross(&(c - a)).norm();
        area += twice_area;
        area_moment += (a + b + c) * (twice_area / 3.0);
        let six_v = a.dot(&b.cross(&c));
        volume += six_v;
        volume_moment += (a + b + c) * (six_v / 4.0);
    }
    if area <= 0.0 {
        return None;
    }
    let extent = mesh
        .bounding_box()
        .map_or(0.0, |(lo, hi)| f64::from((hi - lo).norm()));
    // A volume below a millionth of the bounding box's is no solid.
    let solid = is_closed(&mesh.triangles) && (volume / 6.0).abs() > 1e-6 * extent.powi(3);
    Some(if solid {
        CentreOfMass {
            point: Point3::from(o + volume_moment / volume),
            source: MassSource::Solid,
            volume: (volume / 6.0).abs(),
        }
    } else {
        CentreOfMass {
            point: Point3::from(o + area_moment / area),
            source: MassSource::SurfaceCentroid,
            volume: 0.0,
        }
    })
}

/// The mean of the vertices (keeps the sums well conditioned far from the
/// origin).
fn reference_point(mesh: &Mesh) -> Option<Vector3<f64>> {
    if mesh.vertices.is_empty() || mesh.triangles.is_empty() {
        return None;
    }
    let sum = mesh
        .vertices
        .iter()
        .fold(Vector3::zeros(), |s, v| s + v.coords.cast::<f64>());
    Some(sum / mesh.vertices.len() as f64)
}

/// Every edge is used by exactly two triangles, once in each direction.
fn is_closed(triangles: &[[u32; 3]]) -> bool {
    // (low, high) → (uses, low→high minus high→low).
    let mut edges: HashMap<(u32, u32), (u32, i32)> = HashMap::with_capacity(triangles.len() * 2);
    for t in triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let (key, dir) = if a < b { ((a, b), 1) } else { ((b, a), -1) };
            let e = edges.entry(key).or_insert((0, 0));
            e.0 += 1;
            e.1 += dir;
        }
    }
    !edges.is_empty() && edges.values().all(|&(uses, net)| uses == 2 && net == 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn a_closed_box_has_its_centre_and_volume() {
        let c = centre_of_mass(&shapes::cuboid(0.02, 0.04, 0.06)).unwrap();
        assert_eq!(c.source, MassSource::Solid);
        assert!((c.point - Point3::new(0.01, 0.02, 0.03)).norm() < 1e-7);
        assert!((c.volume - 0.02 * 0.04 * 0.06).abs() < 1e-9);
    }

    #[test]
    fn a_cone_has_its_centre_at_a_quarter_of_its_height() {
        let c = centre_of_mass(&shapes::cone(0.03, 0.08, 96)).unwrap();
        assert_eq!(c.source, MassSource::Solid);
        assert!(
            (c.point - Point3::new(0.0, 0.0, 0.02)).norm() < 1e-5,
            "{c:?}"
        );
    }

    #[test]
    fn an_inward_wound_mesh_has_the_same_centre() {
        let mut mesh = shapes::cone(0.03, 0.08, 48);
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
        let c = centre_of_mass(&mesh).unwrap();
        assert_eq!(c.source, MassSource::Solid);
        assert!((c.point.z - 0.02).abs() < 1e-5);
    }

    #[test]
    fn an_open_mesh_falls_back_to_the_surface_centroid() {
        let mut mesh = shapes::cone(0.03, 0.08, 48);
        // Drop the base: the mantle alone has its centroid at a third of the
        // height.
        mesh.triangles.retain(|t| !t.contains(&48));
        let c = centre_of_mass(&mesh).unwrap();
        assert_eq!(c.source, MassSource::SurfaceCentroid);
        assert!((c.point.z - 0.08 / 3.0).abs() < 1e-5, "{c:?}");
        assert_eq!(c.volume, 0.0);
    }

    #[test]
    fn no_triangles_have_no_centre() {
        assert!(centre_of_mass(&Mesh::default()).is_none());
    }
}
