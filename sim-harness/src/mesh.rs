//! Indexed triangle meshes: the CAD models of the simulated cell, their export
//! as binary STL and their conversion into parry3d shapes.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};
use parry3d::shape::{TriMesh, TriMeshBuilderError, TriMeshFlags};

/// A triangle mesh in its object frame, in metres.
///
/// Triangles wind counter-clockwise seen from outside, so the right-hand
/// normal `(b − a) × (c − a)` points out of the solid.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    /// Vertex positions (m), object frame.
    pub vertices: Vec<Point3<f32>>,
    /// Triangles as indices into `vertices`, counter-clockwise from outside.
    pub indices: Vec<[u32; 3]>,
}

impl Mesh {
    /// The unit outward normal of every triangle (zero for a degenerate one).
    #[must_use]
    pub fn face_normals(&self) -> Vec<Vector3<f32>> {
        self.indices
            .iter()
            .map(|&[a, b, c]| {
                let [a, b, c] = [a, b, c].map(|i| self.vertices[i as usize]);
                (b - a)
                    .cross(&(c - a))
                    .try_normalize(0.0)
                    .unwrap_or_default()
            })
            .collect()
    }

    /// The signed volume V = ⅙ Σ a · (b × c) (m³): positive for a closed mesh
    /// whose triangles face outwards.
    #[must_use]
    pub fn signed_volume(&self) -> f64 {
        self.indices
            .iter()
            .map(|&[a, b, c]| {
                let [a, b, c] = [a, b, c].map(|i| self.vertices[i as usize].coords.cast::<f64>());
                a.dot(&b.cross(&c))
            })
            .sum::<f64>()
            / 6.0
    }

    /// The total surface area (m²).
    #[must_use]
    pub fn area(&self) -> f64 {
        self.indices
            .iter()
            .map(|&[a, b, c]| {
                let [a, b, c] = [a, b, c].map(|i| self.vertices[i as usize].coords.cast::<f64>());
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// Whether every undirected edge is shared by exactly two triangles, and
    /// in opposite directions (a closed, consistently wound 2-manifold).
    #[must_use]
    pub fn is_closed(&self) -> bool {
        let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
        for &[a, b, c] in &self.indices {
            for e in [(a, b), (b, c), (c, a)] {
                *directed.entry(e).or_default() += 1;
            }
        }
        directed
            .iter()
            .all(|(&(a, b), &n)| n == 1 && directed.get(&(b, a)) == Some(&1))
    }

    /// The mesh as a parry3d shape, for ray casting and point queries, with
    /// [`TriMeshFlags::ORIENTED`] so that `contains_point` and
    /// `project_point_and_get_location` can tell inside from outside.
    ///
    /// # Errors
    /// When the mesh has no triangles or is not a consistently wound
    /// manifold.
    pub fn to_trimesh(&self) -> Result<TriMesh, TriMeshBuilderError> {
        TriMesh::with_flags(
            self.vertices.clone(),
            self.indices.clone(),
            TriMeshFlags::ORIENTED,
        )
    }

    /// The mesh as a binary STL file (little-endian, metres): an 80-byte
    /// header, the triangle count, then per triangle the normal, three
    /// vertices and a zero attribute word (50 bytes).
    #[must_use]
    pub fn to_stl_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(84 + 50 * self.indices.len());
        let mut header = [0_u8; 80];
        let title = b"locus sim-harness binary STL, metres";
        header[..title.len()].copy_from_slice(title);
        out.extend_from_slice(&header);
        let count = u32::try_from(self.indices.len()).expect("STL holds at most 2^32 triangles");
        out.extend_from_slice(&count.to_le_bytes());
        for (tri, normal) in self.indices.iter().zip(self.face_normals()) {
            for v in
                std::iter::once(normal).chain(tri.iter().map(|&i| self.vertices[i as usize].coords))
            {
                for c in v.iter() {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
            out.extend_from_slice(&0_u16.to_le_bytes());
        }
        out
    }
}

/// Builds a [`Mesh`] from triangles given by vertex positions, merging
/// vertices whose positions are bit-identical.
#[derive(Default)]
pub(crate) struct MeshBuilder {
    vertices: Vec<Point3<f32>>,
    indices: Vec<[u32; 3]>,
    lookup: HashMap<[u64; 3], u32>,
}

impl MeshBuilder {
    /// The index of the vertex at `p` (m), added if new. `-0.0` and `0.0`
    /// are the same vertex.
    pub(crate) fn vertex(&mut self, p: [f64; 3]) -> u32 {
        let key = p.map(|c| (c + 0.0).to_bits());
        if let Some(&i) = self.lookup.get(&key) {
            return i;
        }
        let i = u32::try_from(self.vertices.len()).expect("fewer than 2^32 vertices");
        self.vertices
            .push(Point3::new(p[0] as f32, p[1] as f32, p[2] as f32));
        self.lookup.insert(key, i);
        i
    }

    /// A triangle, counter-clockwise seen from outside.
    pub(crate) fn triangle(&mut self, a: [f64; 3], b: [f64; 3], c: [f64; 3]) {
        let t = [self.vertex(a), self.vertex(b), self.vertex(c)];
        if t[0] != t[1] && t[1] != t[2] && t[2] != t[0] {
            self.indices.push(t);
        }
    }

    /// A planar quad `a b c d`, counter-clockwise seen from outside.
    pub(crate) fn quad(&mut self, a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) {
        self.triangle(a, b, c);
        self.triangle(a, c, d);
    }

    pub(crate) fn build(self) -> Mesh {
        Mesh {
            vertices: self.vertices,
            indices: self.indices,
        }
    }
}

/// Points on a circle of radius `r` (m) about the z axis at height `z`,
/// counter-clockwise seen from +z: `n` points from angle 0.
pub(crate) fn circle(n: usize, r: f64, z: f64) -> Vec<[f64; 3]> {
    (0..n)
        .map(|j| {
            let (s, c) = (std::f64::consts::TAU * j as f64 / n as f64).sin_cos();
            [r * c, r * s, z]
        })
        .collect()
}

/// The side wall between two copies of a closed loop, `bottom` and `top`
/// (same length, counter-clockwise seen from +z). `outward` walls face away
/// from the loop's inside (a boss), inward ones towards it (a hole).
pub(crate) fn wall(b: &mut MeshBuilder, bottom: &[[f64; 3]], top: &[[f64; 3]], outward: bool) {
    let n = bottom.len();
    for j in 0..n {
        let k = (j + 1) % n;
        if outward {
            b.quad(bottom[j], bottom[k], top[k], top[j]);
        } else {
            b.quad(bottom[k], bottom[j], top[j], top[k]);
        }
    }
}

/// A fan closing a loop (counter-clockwise seen from +z) around `centre`,
/// facing +z when `up`, −z otherwise.
pub(crate) fn fan(b: &mut MeshBuilder, centre: [f64; 3], lp: &[[f64; 3]], up: bool) {
    let n = lp.len();
    for j in 0..n {
        let k = (j + 1) % n;
        if up {
            b.triangle(centre, lp[j], lp[k]);
        } else {
            b.triangle(centre, lp[k], lp[j]);
        }
    }
}

/// The planar annulus between two loops of equal length at one height
/// (`outer` and `inner`, both counter-clockwise seen from +z, point `j` of
/// one facing point `j` of the other), facing +z when `up`.
pub(crate) fn annulus(b: &mut MeshBuilder, outer: &[[f64; 3]], inner: &[[f64; 3]], up: bool) {
    let n = outer.len();
    for j in 0..n {
        let k = (j + 1) % n;
        if up {
            b.quad(outer[j], outer[k], inner[k], inner[j]);
        } else {
            b.quad(outer[k], outer[j], inner[j], inner[k]);
        }
    }
}

/// A closed cylinder about the z axis, bottom face at z = 0 (m).
#[must_use]
pub fn cylinder_mesh(radius: f64, height: f64, segments: usize) -> Mesh {
    let mut b = MeshBuilder::default();
    let bottom = circle(segments, radius, 0.0);
    let top = circle(segments, radius, height);
    wall(&mut b, &bottom, &top, true);
    fan(&mut b, [0.0, 0.0, height], &top, true);
    fan(&mut b, [0.0, 0.0, 0.0], &bottom, false);
    b.build()
}

/// A tube (a thick ring) about the z axis, bottom face at z = 0 (m).
#[must_use]
pub fn tube_mesh(inner_radius: f64, outer_radius: f64, height: f64, segments: usize) -> Mesh {
    let mut b = MeshBuilder::default();
    let [ob, ot, ib, it] = [
        (outer_radius, 0.0),
        (outer_radius, height),
        (inner_radius, 0.0),
        (inner_radius, height),
    ]
    .map(|(r, z)| circle(segments, r, z));
    wall(&mut b, &ob, &ot, true);
    wall(&mut b, &ib, &it, false);
    annulus(&mut b, &ot, &it, true);
    annulus(&mut b, &ob, &ib, false);
    b.build()
}

/// An axis-aligned box centred on the origin, with the given half extents (m).
#[must_use]
pub fn box_mesh(half_extents: Vector3<f64>) -> Mesh {
    let h = half_extents;
    let corner = |i: usize| {
        [
            if i & 1 == 0 { -h.x } else { h.x },
            if i & 2 == 0 { -h.y } else { h.y },
            if i & 4 == 0 { -h.z } else { h.z },
        ]
    };
    let mut b = MeshBuilder::default();
    // Each face as four corner indices, counter-clockwise from outside.
    for [p, q, r, s] in [
        [0, 2, 3, 1], // -z
        [4, 5, 7, 6], // +z
        [0, 1, 5, 4], // -y
        [2, 6, 7, 3], // +y
        [0, 4, 6, 2], // -x
        [1, 3, 7, 5], // +x
    ] {
        b.quad(corner(p), corner(q), corner(r), corner(s));
    }
    b.build()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_is_closed_with_the_right_volume_and_stl_size() {
        let m = box_mesh(Vector3::new(0.1, 0.2, 0.3));
        assert_eq!(m.indices.len(), 12);
        assert!(m.is_closed());
        assert!((m.signed_volume() - 0.2 * 0.4 * 0.6).abs() < 1e-6 * 0.048);
        let stl = m.to_stl_bytes();
        assert_eq!(stl.len(), 84 + 50 * 12);
        assert_eq!(u32::from_le_bytes([stl[80], stl[81], stl[82], stl[83]]), 12);
        assert!(m.to_trimesh().is_ok());
    }

    #[test]
    fn stl_bytes_read_back_as_the_mesh_triangles() {
        let m = crate::rotorcap::rotorcap_mesh();
        let stl = m.to_stl_bytes();
        let f = |at: usize| f32::from_le_bytes([stl[at], stl[at + 1], stl[at + 2], stl[at + 3]]);
        let count = u32::from_le_bytes([stl[80], stl[81], stl[82], stl[83]]) as usize;
        assert_eq!(count, m.indices.len());
        assert_eq!(stl.len(), 84 + 50 * count);
        let normals = m.face_normals();
        for (t, tri) in m.indices.iter().enumerate() {
            let at = 84 + 50 * t;
            for (k, n) in normals[t].iter().enumerate() {
                assert_eq!(f(at + 4 * k), *n);
                for (c, &i) in tri.iter().enumerate() {
                    assert_eq!(f(at + 12 + 12 * c + 4 * k), m.vertices[i as usize][k]);
                }
            }
        }
    }

    #[test]
    fn cylinder_and_tube_are_closed_with_nearly_analytic_volumes() {
        let pi = std::f64::consts::PI;
        let c = cylinder_mesh(0.04, 0.04, 120);
        assert!(c.is_closed());
        let v = pi * 0.04 * 0.04 * 0.04;
        assert!((c.signed_volume() - v).abs() < 1e-3 * v);
        let t = tube_mesh(0.05, 0.056, 0.01, 120);
        assert!(t.is_closed());
        let v = pi * (0.056 * 0.056 - 0.05 * 0.05) * 0.01;
        assert!((t.signed_volume() - v).abs() < 1e-3 * v);
    }
}
