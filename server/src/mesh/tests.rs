use super::*;

/// A unit square in z = 0 as two triangles, 0.1 m a side.
const SQUARE: [[[f32; 3]; 3]; 2] = [
    [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.1, 0.0]],
    [[0.0, 0.0, 0.0], [0.1, 0.1, 0.0], [0.0, 0.1, 0.0]],
];

fn binary_stl(header: &[u8], declared: u32, triangles: &[[[f32; 3]; 3]]) -> Vec<u8> {
    let mut out = vec![0u8; 80];
    out[..header.len()].copy_from_slice(header);
    out.extend_from_slice(&declared.to_le_bytes());
    for t in triangles {
        out.extend_from_slice(&[0u8; 12]);
        for v in t {
            for c in v {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out.extend_from_slice(&[0u8; 2]);
    }
    out
}

fn ascii_stl(triangles: &[[[f32; 3]; 3]]) -> String {
    let mut s = String::from("solid square\n");
    for t in triangles {
        s.push_str("  facet normal 0 0 1\n    outer loop\n");
        for v in t {
            s.push_str(&format!("      vertex {:e} {} {}\n", v[0], v[1], v[2]));
        }
        s.push_str("    endloop\n  endfacet\n");
    }
    s.push_str("endsolid square\n");
    s
}

fn parse_m(bytes: &[u8], format: MeshFormat) -> Result<Mesh, MeshError> {
    parse(bytes, format, Units::Metres)
}

fn assert_square(mesh: &Mesh, scale: f32) {
    assert_eq!(mesh.vertices.len(), 4, "corners are welded");
    assert_eq!(mesh.triangles.len(), 2);
    let (lo, hi) = mesh.bounding_box().expect("vertices");
    assert!((hi.x - lo.x - 0.1 * scale).abs() < 1e-6, "{lo} {hi}");
    assert!((hi.y - lo.y - 0.1 * scale).abs() < 1e-6);
}

#[test]
fn binary_stl_is_read_and_welded() {
    let bytes = binary_stl(b"test", 2, &SQUARE);
    assert_eq!(detect(&bytes), MeshFormat::Stl);
    let mesh = parse_m(&bytes, MeshFormat::Detect).expect("valid");
    assert_square(&mesh, 1.0);
    assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn binary_stl_whose_header_says_solid_is_still_binary() {
    let bytes = binary_stl(b"solid made by a careless exporter", 2, &SQUARE);
    assert_square(&parse_m(&bytes, MeshFormat::Stl).expect("valid"), 1.0);
}

#[test]
fn ascii_stl_is_read() {
    let text = ascii_stl(&SQUARE);
    let mesh = parse_m(text.as_bytes(), MeshFormat::Detect).expect("valid");
    assert_square(&mesh, 1.0);
}

#[test]
fn millimetres_are_scaled_to_metres() {
    let mm: Vec<[[f32; 3]; 3]> = SQUARE
        .iter()
        .map(|t| t.map(|v| v.map(|c| c * 1000.0)))
        .collect();
    let mesh = parse(
        &binary_stl(b"", 2, &mm),
        MeshFormat::Stl,
        Units::Millimetres,
    )
    .expect("valid");
    assert_square(&mesh, 1.0);
}

/// A 0.1 m cube's top as one quad, and a triangle, with extra properties
/// and an extra element to skip.
const ASCII_PLY: &str = "ply\r
format ascii 1.0\r
comment made by hand\r
element vertex 5\r
property double x\r
property float y\r
property float z\r
property uchar red\r
element face 2\r
property list uchar int vertex_indices\r
element edge 1\r
property int vertex1\r
property int vertex2\r
end_header\r
0 0 0.1 255\r
0.1 0 0.1 0\r
0.1 0.1 0.1 0\r
0 0.1 0.1 0\r
0.05 0.05 0.2 7\r
4 0 1 2 3\r
3 0 1 4\r
0 1\r
";

#[test]
fn ascii_ply_is_read_and_polygons_are_fans() {
    assert_eq!(detect(ASCII_PLY.as_bytes()), MeshFormat::Ply);
    let mesh = parse_m(ASCII_PLY.as_bytes(), MeshFormat::Detect).expect("valid");
    assert_eq!(mesh.vertices.len(), 5);
    assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 4]]);
    assert!((mesh.vertices[4].z - 0.2).abs() < 1e-7);
}

fn binary_ply(vertices: &[[f32; 3]], faces: &[&[i32]], double: bool) -> Vec<u8> {
    let ty = if double { "double" } else { "float" };
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty {ty} x\n\
         property {ty} y\nproperty {ty} z\nproperty uchar flags\nelement face {}\n\
         property list uchar int vertex_indices\nend_header\n",
        vertices.len(),
        faces.len()
    )
    .into_bytes();
    for v in vertices {
        for c in v {
            if double {
                out.extend_from_slice(&f64::from(*c).to_le_bytes());
            } else {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out.push(9);
    }
    for f in faces {
        out.push(f.len() as u8);
        for i in *f {
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
    out
}

const QUAD: [[f32; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [0.1, 0.0, 0.0],
    [0.1, 0.1, 0.0],
    [0.0, 0.1, 0.0],
];

#[test]
fn binary_ply_float_and_double_are_read() {
    for double in [false, true] {
        let bytes = binary_ply(&QUAD, &[&[0, 1, 2, 3]], double);
        let mesh = parse_m(&bytes, MeshFormat::Ply).expect("valid");
        assert_square(&mesh, 1.0);
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }
}

#[test]
fn empty_meshes_are_rejected() {
    assert_eq!(
        parse_m(&binary_stl(b"", 0, &[]), MeshFormat::Stl),
        Err(MeshError::Empty { what: "vertices" })
    );
    assert_eq!(
        parse_m(&binary_ply(&QUAD, &[], false), MeshFormat::Ply),
        Err(MeshError::Empty { what: "triangles" })
    );
    assert!(matches!(
        parse_m(b"", MeshFormat::Detect),
        Err(MeshError::Truncated { .. })
    ));
}

#[test]
fn non_finite_coordinates_are_rejected() {
    let mut t = SQUARE;
    t[1][2][1] = f32::NAN;
    assert!(matches!(
        parse_m(&binary_stl(b"", 2, &t), MeshFormat::Stl),
        Err(MeshError::NonFinite { vertex: 3, .. })
    ));
    // Finite in the file, infinite as f32 metres.
    let text = ASCII_PLY.replace("0.05 0.05 0.2 7", "0.05 1e300 0.2 7");
    assert!(matches!(
        parse_m(text.as_bytes(), MeshFormat::Ply),
        Err(MeshError::NonFinite { vertex: 4, .. })
    ));
}

#[test]
fn out_of_range_indices_are_rejected() {
    let bytes = binary_ply(&QUAD, &[&[0, 1, 2], &[0, 2, 9]], false);
    assert_eq!(
        parse_m(&bytes, MeshFormat::Ply),
        Err(MeshError::IndexOutOfRange {
            face: 1,
            index: 9,
            vertices: 4
        })
    );
    let bytes = binary_ply(&QUAD, &[&[0, -1, 2]], false);
    assert!(matches!(
        parse_m(&bytes, MeshFormat::Ply),
        Err(MeshError::IndexOutOfRange { index: -1, .. })
    ));
    let bytes = binary_ply(&QUAD, &[&[0, 1]], false);
    assert_eq!(
        parse_m(&bytes, MeshFormat::Ply),
        Err(MeshError::FaceTooSmall {
            face: 0,
            corners: 2
        })
    );
}

#[test]
fn truncated_files_are_rejected() {
    let full = binary_stl(b"", 2, &SQUARE);
    let e = parse_m(&full[..full.len() - 10], MeshFormat::Stl).expect_err("truncated");
    assert!(matches!(e, MeshError::Truncated { .. }), "{e}");
    assert!(e.to_string().contains("declares 2 triangles"), "{e}");

    let ply = binary_ply(&QUAD, &[&[0, 1, 2, 3]], false);
    assert!(matches!(
        parse_m(&ply[..ply.len() - 3], MeshFormat::Ply),
        Err(MeshError::Truncated { .. })
    ));
    let header_only = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n";
    assert!(matches!(
        parse_m(header_only, MeshFormat::Ply),
        Err(MeshError::Truncated { .. })
    ));
    let ascii = ascii_stl(&SQUARE);
    let cut = ascii.find("endloop").expect("has endloop");
    assert!(matches!(
        parse_m(&ascii.as_bytes()[..cut], MeshFormat::Stl),
        Err(MeshError::Truncated { .. })
    ));
}

#[test]
fn too_many_triangles_are_rejected_before_reading_them() {
    let bytes = binary_stl(b"", 1_000_001, &SQUARE);
    assert_eq!(
        parse_m(&bytes, MeshFormat::Stl),
        Err(MeshError::TooManyTriangles {
            count: 1_000_001,
            limit: MAX_TRIANGLES
        })
    );
    let ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
               property float z\nelement face 2000000\nproperty list uchar int vertex_indices\n\
               end_header\n0 0 0\n1 0 0\n0 1 0\n";
    assert!(matches!(
        parse_m(ply.as_bytes(), MeshFormat::Ply),
        Err(MeshError::TooManyTriangles { .. })
    ));
}

#[test]
fn bounding_box_limits_catch_wrong_units() {
    let big: Vec<[[f32; 3]; 3]> = SQUARE
        .iter()
        .map(|t| t.map(|v| v.map(|c| c * 110.0)))
        .collect();
    assert!(matches!(
        parse_m(&binary_stl(b"", 2, &big), MeshFormat::Stl),
        Err(MeshError::TooLarge { .. })
    ));
    // A 0.1-unit square read as millimetres is 0.1 mm.
    let e = parse(
        &binary_stl(b"", 2, &SQUARE),
        MeshFormat::Stl,
        Units::Millimetres,
    )
    .expect_err("too small");
    assert!(matches!(e, MeshError::TooSmall { .. }), "{e}");
    assert!(e.to_string().contains("check units"), "{e}");
}

#[test]
fn all_degenerate_meshes_are_rejected_and_some_degenerate_dropped() {
    let collinear = [[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]]];
    assert_eq!(
        parse_m(&binary_stl(b"", 1, &collinear), MeshFormat::Stl),
        Err(MeshError::AllDegenerate { triangles: 1 })
    );
    let bytes = binary_ply(&QUAD, &[&[0, 0, 1], &[0, 1, 2]], false);
    let mesh = parse_m(&bytes, MeshFormat::Ply).expect("one good triangle");
    assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
}

#[test]
fn big_endian_ply_is_unsupported() {
    let bytes = b"ply\nformat binary_big_endian 1.0\nelement vertex 0\nend_header\n";
    assert!(matches!(
        parse_m(bytes, MeshFormat::Ply),
        Err(MeshError::UnsupportedPly { .. })
    ));
}

#[test]
fn garbage_is_an_error_not_a_panic() {
    for bytes in [
        &b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 1 2 nope\n"[..],
        b"solid x\nvertex 1 2 3\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
        b"ply\nformat ascii 1.0\nproperty float x\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
          property float z\nend_header\n0.5 0.5 zz\n",
        &[0xff; 83],
    ] {
        assert!(parse_m(bytes, MeshFormat::Detect).is_err());
    }
}

#[test]
fn binary_stl_round_trips() {
    let mesh = parse_m(ASCII_PLY.as_bytes(), MeshFormat::Ply).expect("valid");
    let bytes = write_binary_stl(&mesh);
    assert_eq!(bytes.len(), 84 + 50 * mesh.triangles.len());
    let back = parse_m(&bytes, MeshFormat::Detect).expect("valid");
    assert_eq!(back.triangles.len(), mesh.triangles.len());
    for (a, b) in mesh.triangles.iter().zip(&back.triangles) {
        for k in 0..3 {
            assert_eq!(mesh.vertices[a[k] as usize], back.vertices[b[k] as usize]);
        }
    }
    // The normal of the first facet is the +z of its winding.
    let n: Vec<f32> = (0..3)
        .map(|k| f32::from_le_bytes(bytes[84 + 4 * k..88 + 4 * k].try_into().expect("4 bytes")))
        .collect();
    assert_eq!(n, vec![0.0, 0.0, 1.0]);
}

#[test]
fn to_trimesh_builds_a_parry_mesh() {
    let tetra = binary_ply(
        &[
            [0.0, 0.0, 0.0],
            [0.1, 0.0, 0.0],
            [0.0, 0.1, 0.0],
            [0.0, 0.0, 0.1],
        ],
        &[&[0, 2, 1], &[0, 1, 3], &[0, 3, 2], &[1, 2, 3]],
        false,
    );
    let mesh = parse_m(&tetra, MeshFormat::Ply).expect("valid");
    let trimesh = mesh.to_trimesh().expect("valid trimesh");
    assert_eq!(trimesh.indices().len(), 4);
    assert_eq!(trimesh.vertices().len(), 4);
}

proptest::proptest! {
    /// Any prefix of a valid file, with any byte changed, parses or fails
    /// with an error: never a panic.
    #[test]
    fn damaged_files_never_panic(
        which in 0usize..4,
        cut in 0.0..1.0f64,
        at in 0.0..1.0f64,
        byte in proptest::num::u8::ANY,
    ) {
        let mut bytes = match which {
            0 => binary_stl(b"", 2, &SQUARE),
            1 => ascii_stl(&SQUARE).into_bytes(),
            2 => ASCII_PLY.as_bytes().to_vec(),
            _ => binary_ply(&QUAD, &[&[0, 1, 2, 3]], true),
        };
        bytes.truncate((bytes.len() as f64 * cut) as usize + 1);
        let i = ((bytes.len() as f64 * at) as usize).min(bytes.len() - 1);
        bytes[i] = byte;
        let _ = parse(&bytes, MeshFormat::Detect, Units::Millimetres);
        let _ = parse(&bytes, MeshFormat::Detect, Units::Metres);
    }
}

/// Found by the `mesh` fuzz target: a cube whose triangle centres differ by
/// subnormal amounts (one corner at (2.4e-38, 1.4e-43, 0)) parsed, and then
/// parry3d's BVH build panicked with an index out of bounds.
#[test]
fn subnormal_coordinates_are_zero_and_the_trimesh_builds() {
    let (o, h) = (0.0f32, 0.05f32);
    let tiny = [f32::MIN_POSITIVE, f32::from_bits(100), 0.0];
    let triangles = [
        [[o, o, o], [h, o, o], [h, o, h]],
        [tiny, [h, o, h], [o, o, h]],
        [[o, o, o], [o, o, h], [o, h, h]],
        [[o, o, o], [o, h, h], [o, h, o]],
        [[o, h, o], [o, h, h], [h, h, h]],
        [[h, o, o], [h, h, o], [h, h, h]],
    ];
    let bytes = binary_stl(b"fuzz", triangles.len() as u32, &triangles);
    let mesh = parse_m(&bytes, MeshFormat::Stl).expect("valid");
    assert!(
        mesh.vertices
            .iter()
            .flat_map(|v| v.iter())
            .all(|&c| c == 0.0 || c.abs() >= 1e-9),
        "{:?}",
        mesh.vertices
    );
    mesh.to_trimesh().expect("parry3d takes it");
    // Within the units too: 1e-7 mm is 1e-10 m.
    let ascii = ascii_stl(&[[[1e-7, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0]]]);
    let mesh = parse(ascii.as_bytes(), MeshFormat::Stl, Units::Millimetres).expect("valid");
    assert!(mesh.vertices.iter().any(|v| v == &Point3::origin()));
}

/// Found by review while writing the `mesh` fuzz target: each vertex
/// element was checked against the limit alone, so two of them could hold
/// twice `MAX_VERTICES`.
#[test]
fn several_vertex_elements_count_together() {
    let ply = "ply\nformat binary_little_endian 1.0\nelement vertex 2000000\nproperty char x\n\
               property char y\nproperty char z\nelement vertex 2000000\nproperty char x\n\
               property char y\nproperty char z\nend_header\n";
    assert_eq!(
        parse_m(ply.as_bytes(), MeshFormat::Ply),
        Err(MeshError::TooManyVertices {
            count: 4_000_000,
            limit: MAX_VERTICES
        })
    );
}

/// Found while looking into the `mesh` fuzz target's slow inputs: the rows
/// of an element with no properties were counted one by one, reading
/// nothing, so a huge count was a denial of service.
#[test]
fn an_element_without_properties_is_skipped_whatever_its_count() {
    let ply = "ply\nformat ascii 1.0\nelement padding 18446744073709551615\n\
               element vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
               element face 1\nproperty list uchar int vertex_indices\nend_header\n\
               0 0 0\n0.1 0 0\n0 0.1 0\n3 0 1 2\n";
    let started = std::time::Instant::now();
    let mesh = parse_m(ply.as_bytes(), MeshFormat::Ply).expect("valid");
    assert_eq!(mesh.triangles.len(), 1);
    assert!(started.elapsed().as_secs() < 5);
}
