//! Closed, outward-wound test solids built in code (metres, z up): boxes,
//! prisms over star-shaped polygons, cylinders and cones.

use std::f64::consts::TAU;

use nalgebra::Point3;

use super::Mesh;

/// A prism of height `height` over a polygon counter-clockwise in the xy
/// plane that is star-shaped about `centre`, from z = 0 up.
pub(crate) fn prism(polygon: &[[f64; 2]], centre: [f64; 2], height: f64) -> Mesh {
    let n = polygon.len() as u32;
    let mut vertices: Vec<Point3<f32>> = Vec::new();
    for z in [0.0, height] {
        for p in polygon {
            vertices.push(Point3::new(p[0] as f32, p[1] as f32, z as f32));
        }
    }
    let (c0, c1) = (2 * n, 2 * n + 1);
    vertices.push(Point3::new(centre[0] as f32, centre[1] as f32, 0.0));
    vertices.push(Point3::new(
        centre[0] as f32,
        centre[1] as f32,
        height as f32,
    ));
    let mut triangles = Vec::new();
    for i in 0..n {
        let j = (i + 1) % n;
        triangles.push([c0, j, i]);
        triangles.push([c1, n + i, n + j]);
        triangles.push([i, j, n + j]);
        triangles.push([i, n + j, n + i]);
    }
    Mesh {
        vertices,
        triangles,
    }
}

/// A box of sides `x` × `y` × `z` with a corner at the origin.
pub(crate) fn cuboid(x: f64, y: f64, z: f64) -> Mesh {
    prism(
        &[[0.0, 0.0], [x, 0.0], [x, y], [0.0, y]],
        [x / 2.0, y / 2.0],
        z,
    )
}

/// A regular `n`-gon of circumradius `radius` about the origin, the first
/// corner on +x, rotated by `phase` radians.
pub(crate) fn regular_polygon(n: usize, radius: f64, phase: f64) -> Vec<[f64; 2]> {
    (0..n)
        .map(|k| {
            let a = phase + TAU * k as f64 / n as f64;
            [radius * a.cos(), radius * a.sin()]
        })
        .collect()
}

/// A cylinder (an `n`-gon prism) about the z axis.
pub(crate) fn cylinder(radius: f64, height: f64, n: usize) -> Mesh {
    prism(&regular_polygon(n, radius, 0.0), [0.0, 0.0], height)
}

/// A star prism: `teeth` tips at `outer`, gaps at `inner`, like a gear.
pub(crate) fn star_prism(teeth: usize, outer: f64, inner: f64, height: f64) -> Mesh {
    let polygon: Vec<[f64; 2]> = (0..2 * teeth)
        .map(|k| {
            let r = if k % 2 == 0 { outer } else { inner };
            let a = TAU * k as f64 / (2 * teeth) as f64;
            [r * a.cos(), r * a.sin()]
        })
        .collect();
    prism(&polygon, [0.0, 0.0], height)
}

/// An L-bracket with unequal legs and thicknesses (no rotational symmetry):
/// a 60 × 40 mm L, legs 10 and 6 mm thick, 25 mm deep.
pub(crate) fn l_bracket() -> Mesh {
    prism(
        &[
            [0.0, 0.0],
            [0.060, 0.0],
            [0.060, 0.010],
            [0.006, 0.010],
            [0.006, 0.040],
            [0.0, 0.040],
        ],
        [0.003, 0.005],
        0.025,
    )
}

/// A cone over an `n`-gon base at z = 0, apex at z = `height`.
pub(crate) fn cone(radius: f64, height: f64, n: usize) -> Mesh {
    let n32 = n as u32;
    let mut vertices: Vec<Point3<f32>> = regular_polygon(n, radius, 0.0)
        .iter()
        .map(|p| Point3::new(p[0] as f32, p[1] as f32, 0.0))
        .collect();
    vertices.push(Point3::origin());
    vertices.push(Point3::new(0.0, 0.0, height as f32));
    let (base, apex) = (n32, n32 + 1);
    let mut triangles = Vec::new();
    for i in 0..n32 {
        let j = (i + 1) % n32;
        triangles.push([base, j, i]);
        triangles.push([i, j, apex]);
    }
    Mesh {
        vertices,
        triangles,
    }
}

/// The largest distance between two vertices (metres): the server's D.
pub(crate) fn diameter(mesh: &Mesh) -> f64 {
    let mut d = 0.0f64;
    for a in &mesh.vertices {
        for b in &mesh.vertices {
            d = d.max(f64::from((a - b).norm()));
        }
    }
    d
}

/// A single 0.1 m right triangle in the xy plane: a mesh with no volume.
pub(crate) fn flat_triangle() -> Mesh {
    Mesh {
        vertices: vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.1, 0.0, 0.0),
            Point3::new(0.0, 0.1, 0.0),
        ],
        triangles: vec![[0, 1, 2]],
    }
}
