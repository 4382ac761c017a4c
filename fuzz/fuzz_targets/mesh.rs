//! STL and PLY parsing: arbitrary bytes, in a format chosen by the first
//! byte (STL, PLY or auto-detect; metres or millimetres), never panic, and a
//! mesh that parses is what `mesh::parse` promises: non-empty, finite, in
//! bounds, indices in range, no degenerate triangle, and it survives a round
//! trip through `write_binary_stl`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use locus_server::mesh::{
    self, MAX_EXTENT_M, MAX_TRIANGLES, MAX_VERTICES, MIN_EXTENT_M, MeshFormat, Units,
};

fuzz_target!(|data: &[u8]| {
    let Some((&selector, bytes)) = data.split_first() else {
        return;
    };
    let format = match selector % 3 {
        0 => MeshFormat::Stl,
        1 => MeshFormat::Ply,
        _ => MeshFormat::Detect,
    };
    let units = if selector & 0x80 == 0 {
        Units::Metres
    } else {
        Units::Millimetres
    };
    // Detection is total and agrees with the magic line.
    let detected = mesh::detect(bytes);
    assert_eq!(
        detected == MeshFormat::Ply,
        bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n")
    );
    let Ok(m) = mesh::parse(bytes, format, units) else {
        return;
    };
    assert!(!m.vertices.is_empty() && !m.triangles.is_empty());
    assert!(
        m.vertices.len() <= MAX_VERTICES,
        "{} vertices",
        m.vertices.len()
    );
    assert!(
        m.triangles.len() <= MAX_TRIANGLES,
        "{} triangles",
        m.triangles.len()
    );
    for v in &m.vertices {
        assert!(v.iter().all(|c| c.is_finite()), "vertex {v:?}");
    }
    let n = m.vertices.len();
    for t in &m.triangles {
        assert!(
            t.iter().all(|&i| (i as usize) < n),
            "triangle {t:?} of {n} vertices"
        );
        assert!(
            t[0] != t[1] && t[1] != t[2] && t[0] != t[2],
            "degenerate {t:?}"
        );
    }
    // The bounds hold for the f32 mesh that is returned.
    let (lo, hi) = m.bounding_box().expect("non-empty");
    let extent = (0..3)
        .map(|k| f64::from(hi[k]) - f64::from(lo[k]))
        .fold(0.0, f64::max);
    assert!(
        (MIN_EXTENT_M..=MAX_EXTENT_M).contains(&extent),
        "extent {extent} m"
    );
    // parry3d takes it, and it round-trips through binary STL: same
    // triangles (STL welds by coordinates, so vertices may merge).
    let _ = m.to_trimesh();
    let stl = mesh::write_binary_stl(&m);
    let back = mesh::parse(&stl, MeshFormat::Detect, Units::Metres)
        .unwrap_or_else(|e| panic!("written STL does not parse: {e}"));
    assert_eq!(back.triangles.len(), m.triangles.len());
    assert!(back.vertices.len() <= m.vertices.len());
});
