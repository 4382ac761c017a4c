//! The convex hull of a mesh as planar facets: the hull's triangles merged
//! where they are coplanar within an angle and a distance.

use std::collections::{HashMap, VecDeque};

use nalgebra::{Point2, Point3, SymmetricEigen, Unit, Vector3};
use parry3d::transformation::try_convex_hull;

use super::Mesh;
use crate::maths::centred_covariance;

/// When two hull triangles lie in one facet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FacetTolerance {
    /// Largest angle between a triangle's normal and the facet's, radians.
    pub angle: f64,
    /// Largest distance of a triangle's corner from the facet's plane,
    /// metres.
    pub distance: f64,
}

/// A planar face of the convex hull.
#[derive(Clone, Debug, PartialEq)]
pub struct HullFacet {
    /// Outward unit normal n, object frame.
    pub normal: Unit<Vector3<f64>>,
    /// The plane n·x = offset, metres.
    pub offset: f64,
    /// The facet's corners in its plane, counter-clockwise seen from outside.
    pub polygon: Vec<Point3<f64>>,
    /// m².
    pub area: f64,
}

impl HullFacet {
    /// Signed distance of `p`'s projection on the plane inside the polygon:
    /// the smallest distance to an edge, negative outside, metres.
    #[must_use]
    pub fn inset(&self, p: &Point3<f64>) -> f64 {
        let n = self.normal.into_inner();
        let k = self.polygon.len();
        let mut inset = f64::INFINITY;
        for i in 0..k {
            let (a, b) = (self.polygon[i], self.polygon[(i + 1) % k]);
            let edge = b - a;
            // Inward direction in the plane for a counter-clockwise polygon.
            let Some(inward) = Unit::try_new(n.cross(&edge), 1e-15) else {
                continue;
            };
            inset = inset.min((p - a).dot(&inward));
        }
        inset
    }
}

/// Why a mesh has no usable convex hull.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum HullError {
    #[error("the mesh has {count} distinct vertices; a convex hull needs 4 not in one plane")]
    TooFewPoints { count: usize },
    #[error(
        "the mesh is flat (its vertices lie in one plane or on one line): it has no volume to rest on"
    )]
    Flat,
    #[error("the convex hull could not be computed: {0}")]
    Failed(String),
}

/// The convex hull of the mesh's vertices, as planar facets.
pub fn hull_facets(mesh: &Mesh, tolerance: FacetTolerance) -> Result<Vec<HullFacet>, HullError> {
    let mut points: Vec<Point3<f32>> = mesh.vertices.clone();
    points.sort_unstable_by(|a, b| {
        a.coords
            .iter()
            .zip(b.coords.iter())
            .map(|(x, y)| x.total_cmp(y))
            .find(|o| o.is_ne())
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    points.dedup();
    if points.len() < 4 {
        return Err(HullError::TooFewPoints {
            count: points.len(),
        });
    }
    if is_flat(&points) {
        return Err(HullError::Flat);
    }
    // parry's quickhull returns errors for most degenerate inputs; the catch
    // keeps a numerical corner case it asserts on from taking the server down.
    let (hull_vertices, hull_triangles) = std::panic::catch_unwind(|| try_convex_hull(&points))
        .map_err(|_| HullError::Failed("quickhull failed on this input".to_owned()))?
        .map_err(|e| HullError::Failed(e.to_string()))?;
    let vertices: Vec<Point3<f64>> = hull_vertices.iter().map(|p| p.cast::<f64>()).collect();
    let facets = merge_coplanar(&vertices, &hull_triangles, tolerance);
    if facets.len() < 4 {
        return Err(HullError::Flat);
    }
    Ok(facets)
}

/// Whether the points lie within a millionth of their extent of one plane.
fn is_flat(points: &[Point3<f32>]) -> bool {
    let (_, covariance) = centred_covariance(points);
    let eigen = SymmetricEigen::new(covariance);
    let largest = eigen.eigenvalues.max();
    let smallest = eigen.eigenvalues.min().max(0.0);
    largest <= 0.0 || smallest.sqrt() <= 1e-6 * largest.sqrt()
}

/// Each triangle's unit normal pointing away from the vertices' centroid
/// (`None` when degenerate) and its area.
fn outward_normals_and_areas(
    vertices: &[Point3<f64>],
    triangles: &[[u32; 3]],
) -> (Vec<Option<Vector3<f64>>>, Vec<f64>) {
    let interior =
        vertices.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / vertices.len() as f64;
    let corner = |t: &[u32; 3], k: usize| vertices[t[k] as usize];
    let mut normals = Vec::with_capacity(triangles.len());
    let mut areas = Vec::with_capacity(triangles.len());
    for t in triangles {
        let (a, b, c) = (corner(t, 0), corner(t, 1), corner(t, 2));
        let cross = (b - a).cross(&(c - a));
        let centre = (a.coords + b.coords + c.coords) / 3.0;
        let outward = if cross.dot(&(centre - interior)) < 0.0 {
            -cross
        } else {
            cross
        };
        areas.push(0.5 * cross.norm());
        normals.push(outward.try_normalize(1e-300));
    }
    (normals, areas)
}

/// The triangles on each edge, the edge's vertex indices in order.
fn triangles_by_edge(triangles: &[[u32; 3]]) -> HashMap<(u32, u32), Vec<usize>> {
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (i, t) in triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(i);
        }
    }
    by_edge
}

/// Region growing over the hull's triangle adjacency, largest triangle
/// first: a neighbour joins a facet when its normal is within the angle of
/// the facet's area-weighted normal and its corners within the distance of
/// the facet's plane.
fn merge_coplanar(
    vertices: &[Point3<f64>],
    triangles: &[[u32; 3]],
    tolerance: FacetTolerance,
) -> Vec<HullFacet> {
    let corner = |t: &[u32; 3], k: usize| vertices[t[k] as usize];
    let (normals, areas) = outward_normals_and_areas(vertices, triangles);
    let by_edge = triangles_by_edge(triangles);
    let mut order: Vec<usize> = (0..triangles.len()).collect();
    order.sort_by(|&a, &b| areas[b].total_cmp(&areas[a]));
    let cos_max = tolerance.angle.cos();
    let mut assigned = vec![false; triangles.len()];
    let mut facets = Vec::new();
    for seed in order {
        let Some(seed_normal) = normals[seed] else {
            continue;
        };
        if assigned[seed] {
            continue;
        }
        assigned[seed] = true;
        let mut members = vec![seed];
        let mut weighted = seed_normal * areas[seed];
        let mut weighted_offset =
            seed_normal.dot(&corner(&triangles[seed], 0).coords) * areas[seed];
        let mut total_area = areas[seed];
        let mut queue = VecDeque::from([seed]);
        while let Some(i) = queue.pop_front() {
            let t = &triangles[i];
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                for &j in &by_edge[&(a.min(b), a.max(b))] {
                    if assigned[j] {
                        continue;
                    }
                    let Some(nj) = normals[j] else {
                        continue;
                    };
                    let n = weighted.normalize();
                    let offset = weighted_offset / total_area;
                    let near = (0..3).all(|c| {
                        (n.dot(&corner(&triangles[j], c).coords) - offset).abs()
                            <= tolerance.distance
                    });
                    if nj.dot(&n) >= cos_max && near {
                        assigned[j] = true;
                        members.push(j);
                        weighted += nj * areas[j];
                        weighted_offset += n.dot(&corner(&triangles[j], 0).coords) * areas[j];
                        total_area += areas[j];
                        queue.push_back(j);
                    }
                }
            }
        }
        let corners: Vec<Point3<f64>> = members
            .iter()
            .flat_map(|&i| triangles[i].iter().map(|&v| vertices[v as usize]))
            .collect();
        if let Some(facet) = facet_of(&corners, Unit::new_normalize(weighted)) {
            facets.push(facet);
        }
    }
    facets
}

/// The facet through `corners` with normal `normal`: their projections on
/// the plane, reduced to their convex polygon.
fn facet_of(corners: &[Point3<f64>], normal: Unit<Vector3<f64>>) -> Option<HullFacet> {
    let n = normal.into_inner();
    let offset = corners.iter().map(|p| n.dot(&p.coords)).sum::<f64>() / corners.len() as f64;
    let e1 = n
        .cross(&if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        })
        .normalize();
    let e2 = n.cross(&e1);
    let flat: Vec<Point2<f64>> = corners
        .iter()
        .map(|p| Point2::new(p.coords.dot(&e1), p.coords.dot(&e2)))
        .collect();
    let ring = convex_polygon(flat);
    if ring.len() < 3 {
        return None;
    }
    let mut area = 0.0;
    for i in 0..ring.len() {
        let (a, b) = (ring[i], ring[(i + 1) % ring.len()]);
        area += a.x * b.y - b.x * a.y;
    }
    let area = 0.5 * area;
    if area <= 0.0 {
        return None;
    }
    let polygon = ring
        .iter()
        .map(|q| Point3::from(e1 * q.x + e2 * q.y + n * offset))
        .collect();
    Some(HullFacet {
        normal,
        offset,
        polygon,
        area,
    })
}

/// Andrew's monotone chain: the convex polygon of 2D points,
/// counter-clockwise, without collinear corners.
fn convex_polygon(mut pts: Vec<Point2<f64>>) -> Vec<Point2<f64>> {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Point2<f64>>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for p in iter {
            while hull.len() >= start + 2
                && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(*p);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    fn tolerance() -> FacetTolerance {
        FacetTolerance {
            angle: 2f64.to_radians(),
            distance: 1e-5,
        }
    }

    #[test]
    fn a_box_has_six_rectangular_facets() {
        let facets = hull_facets(&shapes::cuboid(0.02, 0.04, 0.06), tolerance()).unwrap();
        assert_eq!(facets.len(), 6);
        for f in &facets {
            assert_eq!(f.polygon.len(), 4, "{f:?}");
        }
        let total: f64 = facets.iter().map(|f| f.area).sum();
        let expected = 2.0 * (0.02 * 0.04 + 0.02 * 0.06 + 0.04 * 0.06);
        assert!((total - expected).abs() < 1e-9);
        let top = facets.iter().find(|f| f.normal.z > 0.99).unwrap();
        assert!((top.offset - 0.06).abs() < 1e-7);
        assert!(top.inset(&Point3::new(0.01, 0.02, 0.0)) > 0.0099);
        assert!(top.inset(&Point3::new(0.03, 0.02, 0.0)) < 0.0);
    }

    #[test]
    fn a_star_prism_has_the_hull_of_its_tips() {
        // The hull of a 5-pointed star prism is a pentagonal prism.
        let facets = hull_facets(&shapes::star_prism(5, 0.03, 0.015, 0.01), tolerance()).unwrap();
        assert_eq!(facets.len(), 7);
        assert!(
            facets
                .iter()
                .any(|f| f.normal.z > 0.99 && f.polygon.len() == 5)
        );
    }

    #[test]
    fn a_flat_triangle_has_no_hull() {
        let mesh = shapes::flat_triangle();
        assert_eq!(
            hull_facets(&mesh, tolerance()),
            Err(HullError::TooFewPoints { count: 3 })
        );
        let square = shapes::cuboid(0.1, 0.1, 0.0);
        assert_eq!(hull_facets(&square, tolerance()), Err(HullError::Flat));
    }
}
