//! CAD meshes: binary and ASCII STL, binary little-endian and ASCII PLY,
//! parsed into one indexed triangle mesh in metres and validated, and written
//! back as binary STL.
//!
//! Every malformed input is a typed [`MeshError`] naming the value at fault;
//! no input panics. Polygons are triangulated as fans, STL's unindexed
//! corners are welded by exact coordinates, and degenerate triangles (a
//! repeated index or zero area) are dropped.

pub mod hull;
pub mod mass;
#[cfg(test)]
pub(crate) mod shapes;
pub mod symmetry;

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};
use parry3d::shape::TriMesh;

/// At most this many triangles (after triangulation).
pub const MAX_TRIANGLES: usize = 1_000_000;
/// At most this many vertices.
pub const MAX_VERTICES: usize = 3 * MAX_TRIANGLES;
/// The largest side of the bounding box, metres.
pub const MAX_EXTENT_M: f64 = 10.0;
/// The smallest largest side of the bounding box, metres.
pub const MIN_EXTENT_M: f64 = 1e-3;

/// A twice-area below this (m²) makes a triangle degenerate.
const DEGENERATE_CROSS: f64 = 1e-14;

/// Coordinates nearer zero than this (metres, after units) are read as zero.
/// Far below f32 resolution at millimetre scale, so no shape changes; but
/// triangle centres that differ only by subnormal amounts make parry3d's BVH
/// build divide by their spread, overflow to infinity and index out of
/// bounds (a panic in [`Mesh::to_trimesh`]). With every non-zero coordinate
/// at least 1 nm, centres differ by zero or by more than 1e-17 m.
const FLUSH_TO_ZERO_M: f64 = 1e-9;

/// The file format of a mesh.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    Stl,
    Ply,
    /// Decide from the bytes: `ply` magic, else STL.
    Detect,
}

/// The length unit of a mesh file's coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Units {
    #[default]
    Metres,
    Millimetres,
}

impl Units {
    /// Metres per file unit.
    #[must_use]
    pub fn to_metres(self) -> f64 {
        match self {
            Units::Metres => 1.0,
            Units::Millimetres => 1e-3,
        }
    }
}

/// Why bytes are not a usable mesh.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("the mesh has no {what}")]
    Empty { what: &'static str },
    #[error("the file is truncated: {what}")]
    Truncated { what: String },
    #[error("{format} syntax error at {at}: {message}")]
    Syntax {
        format: &'static str,
        at: String,
        message: String,
    },
    #[error("unsupported PLY: {message}")]
    UnsupportedPly { message: String },
    #[error("vertex {vertex} has a coordinate that is not finite (after units): {value}")]
    NonFinite { vertex: usize, value: f64 },
    #[error("face {face} refers to vertex {index}, but there are {vertices} vertices")]
    IndexOutOfRange {
        face: usize,
        index: i64,
        vertices: usize,
    },
    #[error("face {face} has {corners} corners; a face needs at least 3")]
    FaceTooSmall { face: usize, corners: usize },
    #[error("the mesh has {count} triangles, more than the limit of {limit}")]
    TooManyTriangles { count: u64, limit: usize },
    #[error("the mesh has {count} vertices, more than the limit of {limit}")]
    TooManyVertices { count: u64, limit: usize },
    #[error("the bounding box's largest side is {extent_m} m, more than {limit_m} m (check units)")]
    TooLarge { extent_m: f64, limit_m: f64 },
    #[error("the bounding box's largest side is {extent_m} m, less than {limit_m} m (check units)")]
    TooSmall { extent_m: f64, limit_m: f64 },
    #[error(
        "the mesh lies {distance_m:.0} m from its own origin, more than {limit_m} m: give the vertices in the part's frame (check units)"
    )]
    FarFromOrigin { distance_m: f64, limit_m: f64 },
    #[error(
        "binary STL declares {count} triangles ({expected} bytes after the header) but has {trailing} bytes more"
    )]
    TrailingBytes {
        count: usize,
        expected: usize,
        trailing: usize,
    },
    #[error(
        "the mesh gives no surface samples to search for (its {triangles} triangles are too small or too thin)"
    )]
    NoSurfaceSamples { triangles: usize },
    #[error("all {triangles} triangles are degenerate (repeated corners or zero area)")]
    AllDegenerate { triangles: usize },
    #[error("parry3d rejected the mesh: {message}")]
    TriMesh { message: String },
}

/// An indexed triangle mesh in metres, in the part's own frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<Point3<f32>>,
    /// Counter-clockwise seen from outside, as in the file.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// The bounding box (min, max), or `None` when there are no vertices.
    #[must_use]
    pub fn bounding_box(&self) -> Option<(Point3<f32>, Point3<f32>)> {
        let first = *self.vertices.first()?;
        Some(
            self.vertices
                .iter()
                .fold((first, first), |(lo, hi), v| (lo.inf(v), hi.sup(v))),
        )
    }

    /// The mesh as parry3d's `TriMesh` (for ray casts and point queries).
    pub fn to_trimesh(&self) -> Result<TriMesh, MeshError> {
        TriMesh::new(self.vertices.clone(), self.triangles.clone()).map_err(|e| {
            MeshError::TriMesh {
                message: e.to_string(),
            }
        })
    }
}

/// Parses and validates a mesh file; coordinates are scaled by `units` to
/// metres.
pub fn parse(bytes: &[u8], format: MeshFormat, units: Units) -> Result<Mesh, MeshError> {
    let format = match format {
        MeshFormat::Detect => detect(bytes),
        f => f,
    };
    let raw = match format {
        MeshFormat::Ply => parse_ply(bytes)?,
        _ => parse_stl(bytes)?,
    };
    finish(raw, units.to_metres())
}

/// `Ply` when the bytes start with the `ply` magic line, else `Stl`.
#[must_use]
pub fn detect(bytes: &[u8]) -> MeshFormat {
    if bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n") {
        MeshFormat::Ply
    } else {
        MeshFormat::Stl
    }
}

/// A mesh as read, before units and validation: vertices in file units and
/// faces already triangulated.
struct RawMesh {
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
}

/// Scales, checks and cleans a raw mesh.
fn finish(raw: RawMesh, scale: f64) -> Result<Mesh, MeshError> {
    if raw.vertices.is_empty() {
        return Err(MeshError::Empty { what: "vertices" });
    }
    if raw.triangles.is_empty() {
        return Err(MeshError::Empty { what: "triangles" });
    }
    let (vertices, bounds) = scaled_vertices(&raw.vertices, scale)?;
    check_extent(&bounds)?;
    let triangles = kept_triangles(&raw.triangles, &vertices)?;
    if triangles.is_empty() {
        return Err(MeshError::AllDegenerate {
            triangles: raw.triangles.len(),
        });
    }
    Ok(Mesh {
        vertices,
        triangles,
    })
}

/// The vertices in metres as f32, tiny coordinates flushed to zero, and
/// their bounding box.
fn scaled_vertices(raw: &[[f64; 3]], scale: f64) -> Result<(Vec<Point3<f32>>, Bounds), MeshError> {
    let mut vertices = Vec::with_capacity(raw.len());
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for (i, v) in raw.iter().enumerate() {
        let m = v.map(|c| {
            let c = c * scale;
            if c.abs() < FLUSH_TO_ZERO_M { 0.0 } else { c }
        });
        for k in 0..3 {
            // Finite in f64 and in f32 after the conversion.
            if !m[k].is_finite() || !(m[k] as f32).is_finite() {
                return Err(MeshError::NonFinite {
                    vertex: i,
                    value: m[k],
                });
            }
            lo[k] = lo[k].min(m[k]);
            hi[k] = hi[k].max(m[k]);
        }
        vertices.push(Point3::new(m[0] as f32, m[1] as f32, m[2] as f32));
    }
    Ok((vertices, Bounds { lo, hi }))
}

/// A box, (lo, hi) per axis, metres.
struct Bounds {
    lo: [f64; 3],
    hi: [f64; 3],
}

/// A part's size within [`MIN_EXTENT_M`, `MAX_EXTENT_M`], its box near its
/// origin.
fn check_extent(bounds: &Bounds) -> Result<(), MeshError> {
    let Bounds { lo, hi } = bounds;
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    if extent > MAX_EXTENT_M {
        return Err(MeshError::TooLarge {
            extent_m: extent,
            limit_m: MAX_EXTENT_M,
        });
    }
    if extent < MIN_EXTENT_M {
        return Err(MeshError::TooSmall {
            extent_m: extent,
            limit_m: MIN_EXTENT_M,
        });
    }
    // A part's vertices are in its own frame, near its origin: far away,
    // f32 coordinates lose the part's detail and a pose means nothing.
    let distance = (0..3)
        .map(|k| (lo[k].max(0.0) + (-hi[k]).max(0.0)).powi(2))
        .sum::<f64>()
        .sqrt();
    if distance > MAX_EXTENT_M {
        return Err(MeshError::FarFromOrigin {
            distance_m: distance,
            limit_m: MAX_EXTENT_M,
        });
    }
    Ok(())
}

/// The triangles whose indices are in range, without the degenerate ones
/// (a repeated corner, or a cross product under [`DEGENERATE_CROSS`]).
fn kept_triangles(raw: &[[u32; 3]], vertices: &[Point3<f32>]) -> Result<Vec<[u32; 3]>, MeshError> {
    let n = vertices.len();
    let mut triangles = Vec::with_capacity(raw.len());
    for (face, t) in raw.iter().enumerate() {
        if let Some(&bad) = t.iter().find(|&&i| i as usize >= n) {
            return Err(MeshError::IndexOutOfRange {
                face,
                index: i64::from(bad),
                vertices: n,
            });
        }
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
            continue;
        }
        let [a, b, c] = t.map(|i| vertices[i as usize].cast::<f64>());
        let cross: Vector3<f64> = (b - a).cross(&(c - a));
        if cross.norm() < DEGENERATE_CROSS {
            continue;
        }
        triangles.push(*t);
    }
    Ok(triangles)
}

fn check_triangle_count(count: u64) -> Result<(), MeshError> {
    if count > MAX_TRIANGLES as u64 {
        return Err(MeshError::TooManyTriangles {
            count,
            limit: MAX_TRIANGLES,
        });
    }
    Ok(())
}

fn check_vertex_count(count: u64) -> Result<(), MeshError> {
    if count > MAX_VERTICES as u64 {
        return Err(MeshError::TooManyVertices {
            count,
            limit: MAX_VERTICES,
        });
    }
    Ok(())
}

// ---- STL ----

const STL_HEADER: usize = 80;
const STL_RECORD: usize = 50;

/// Welds STL corners by exact coordinates (−0 = +0).
#[derive(Default)]
struct Welder {
    index: HashMap<[u64; 3], u32>,
    vertices: Vec<[f64; 3]>,
}

impl Welder {
    fn add(&mut self, v: [f64; 3]) -> Result<u32, MeshError> {
        let key = v.map(|c| (c + 0.0).to_bits());
        if let Some(&i) = self.index.get(&key) {
            return Ok(i);
        }
        check_vertex_count(self.vertices.len() as u64 + 1)?;
        let i = self.vertices.len() as u32;
        self.vertices.push(v);
        self.index.insert(key, i);
        Ok(i)
    }
}

fn parse_stl(bytes: &[u8]) -> Result<RawMesh, MeshError> {
    let ascii = trim_start(bytes).starts_with(b"solid");
    // Some binary files start with "solid" too: their size gives them away.
    let binary_size_fits = bytes.len() >= STL_HEADER + 4 && {
        let count = u32_le(bytes, STL_HEADER).unwrap_or(0) as usize;
        count
            .checked_mul(STL_RECORD)
            .and_then(|b| b.checked_add(STL_HEADER + 4))
            == Some(bytes.len())
    };
    if ascii && !binary_size_fits {
        parse_stl_ascii(bytes)
    } else {
        parse_stl_binary(bytes)
    }
}

fn trim_start(bytes: &[u8]) -> &[u8] {
    let skip = bytes.iter().take_while(|b| b.is_ascii_whitespace()).count();
    bytes.get(skip..).unwrap_or(&[])
}

fn u32_le(bytes: &[u8], at: usize) -> Option<u32> {
    let b: [u8; 4] = bytes.get(at..at + 4)?.try_into().ok()?;
    Some(u32::from_le_bytes(b))
}

fn f32_le(bytes: &[u8], at: usize) -> Option<f32> {
    let b: [u8; 4] = bytes.get(at..at + 4)?.try_into().ok()?;
    Some(f32::from_le_bytes(b))
}

fn parse_stl_binary(bytes: &[u8]) -> Result<RawMesh, MeshError> {
    let count = u32_le(bytes, STL_HEADER).ok_or_else(|| MeshError::Truncated {
        what: format!(
            "binary STL needs an 84-byte header and count, got {} bytes",
            bytes.len()
        ),
    })?;
    check_triangle_count(u64::from(count))?;
    let count = count as usize;
    let body = bytes.get(STL_HEADER + 4..).unwrap_or(&[]);
    if body.len() < count * STL_RECORD {
        return Err(MeshError::Truncated {
            what: format!(
                "binary STL declares {count} triangles ({} bytes) but has {} bytes of them",
                count * STL_RECORD,
                body.len()
            ),
        });
    }
    if body.len() > count * STL_RECORD {
        return Err(MeshError::TrailingBytes {
            count,
            expected: count * STL_RECORD,
            trailing: body.len() - count * STL_RECORD,
        });
    }
    let mut welder = Welder::default();
    let mut triangles = Vec::with_capacity(count);
    for record in body.chunks_exact(STL_RECORD).take(count) {
        let mut t = [0u32; 3];
        for (corner, slot) in t.iter_mut().enumerate() {
            let at = 12 + 12 * corner;
            let v: [f64; 3] =
                std::array::from_fn(|k| f32_le(record, at + 4 * k).map_or(f64::NAN, f64::from));
            *slot = welder.add(v)?;
        }
        triangles.push(t);
    }
    Ok(RawMesh {
        vertices: welder.vertices,
        triangles,
    })
}

/// Whitespace-separated tokens with their 1-based line numbers.
struct Tokens<'a> {
    text: &'a str,
    pos: usize,
    line: usize,
}

impl<'a> Tokens<'a> {
    fn new(text: &'a str) -> Self {
        Self {
            text,
            pos: 0,
            line: 1,
        }
    }

    fn next_token(&mut self) -> Option<&'a str> {
        let rest = self.text.get(self.pos..)?;
        let mut start = None;
        for (i, ch) in rest.char_indices() {
            match (start, ch.is_whitespace()) {
                (None, true) => {
                    if ch == '\n' {
                        self.line += 1;
                    }
                }
                (None, false) => start = Some(i),
                (Some(s), true) => {
                    self.pos += i;
                    return rest.get(s..i);
                }
                (Some(_), false) => {}
            }
        }
        self.pos = self.text.len();
        start.and_then(|s| rest.get(s..))
    }
}

fn ascii_text<'a>(bytes: &'a [u8], format: &'static str) -> Result<&'a str, MeshError> {
    std::str::from_utf8(bytes).map_err(|e| MeshError::Syntax {
        format,
        at: format!("byte {}", e.valid_up_to()),
        message: "not UTF-8 text".to_owned(),
    })
}

fn parse_stl_ascii(bytes: &[u8]) -> Result<RawMesh, MeshError> {
    let text = ascii_text(bytes, "STL")?;
    let mut tokens = Tokens::new(text);
    let syntax = |line: usize, message: String| MeshError::Syntax {
        format: "ASCII STL",
        at: format!("line {line}"),
        message,
    };
    let mut welder = Welder::default();
    let mut triangles = Vec::new();
    let mut corners: Vec<u32> = Vec::with_capacity(3);
    let mut in_facet = false;
    while let Some(token) = tokens.next_token() {
        match token {
            "facet" => {
                if in_facet {
                    return Err(syntax(tokens.line, "facet inside a facet".to_owned()));
                }
                in_facet = true;
                corners.clear();
            }
            "vertex" => {
                if !in_facet {
                    return Err(syntax(tokens.line, "vertex outside a facet".to_owned()));
                }
                let mut v = [0.0f64; 3];
                for c in &mut v {
                    let Some(t) = tokens.next_token() else {
                        return Err(MeshError::Truncated {
                            what: format!("ASCII STL ends inside a vertex at line {}", tokens.line),
                        });
                    };
                    *c = t.parse().map_err(|_| {
                        syntax(
                            tokens.line,
                            format!("vertex coordinate {t:?} is not a number"),
                        )
                    })?;
                }
                corners.push(welder.add(v)?);
            }
            "endfacet" => {
                if !in_facet {
                    return Err(syntax(tokens.line, "endfacet without facet".to_owned()));
                }
                in_facet = false;
                if corners.len() < 3 {
                    return Err(MeshError::FaceTooSmall {
                        face: triangles.len(),
                        corners: corners.len(),
                    });
                }
                fan(&corners, &mut triangles)?;
            }
            _ => {}
        }
    }
    if in_facet {
        return Err(MeshError::Truncated {
            what: "ASCII STL ends inside a facet (no endfacet)".to_owned(),
        });
    }
    Ok(RawMesh {
        vertices: welder.vertices,
        triangles,
    })
}

/// Triangulates a polygon as a fan about its first corner.
fn fan(corners: &[u32], triangles: &mut Vec<[u32; 3]>) -> Result<(), MeshError> {
    check_triangle_count((triangles.len() + corners.len() - 2) as u64)?;
    if let Some((&first, rest)) = corners.split_first() {
        for pair in rest.windows(2) {
            triangles.push([first, pair[0], pair[1]]);
        }
    }
    Ok(())
}

// ---- PLY ----

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Clone, Debug)]
enum Property {
    Scalar {
        name: String,
        ty: Scalar,
    },
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    properties: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum PlyEncoding {
    Ascii,
    BinaryLittleEndian,
}

/// Reads the header; returns the encoding, the elements and the body offset.
fn ply_header(bytes: &[u8]) -> Result<(PlyEncoding, Vec<Element>, usize), MeshError> {
    let end = find(bytes, b"end_header").ok_or_else(|| MeshError::Truncated {
        what: "PLY header has no end_header".to_owned(),
    })?;
    // The body starts after the end_header line's newline.
    let newline = bytes
        .get(end..)
        .and_then(|rest| rest.iter().position(|&b| b == b'\n'))
        .ok_or_else(|| MeshError::Truncated {
            what: "PLY header ends without a newline after end_header".to_owned(),
        })?;
    let body = end + newline + 1;
    let header = ascii_text(bytes.get(..end).unwrap_or(&[]), "PLY")?;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    for (i, line) in header.lines().enumerate() {
        ply_header_line(line, i, &mut encoding, &mut elements)?;
    }
    let encoding = encoding.ok_or_else(|| MeshError::Syntax {
        format: "PLY",
        at: "header".to_owned(),
        message: "no format line".to_owned(),
    })?;
    Ok((encoding, elements, body))
}

/// Header line `i` (from 0) into the encoding or the elements.
fn ply_header_line(
    line: &str,
    i: usize,
    encoding: &mut Option<PlyEncoding>,
    elements: &mut Vec<Element>,
) -> Result<(), MeshError> {
    let unsupported = |message: String| MeshError::UnsupportedPly { message };
    let syntax = |message: String| MeshError::Syntax {
        format: "PLY",
        at: format!("header line {}", i + 1),
        message,
    };
    let words: Vec<&str> = line.split_whitespace().collect();
    match words.as_slice() {
        [] | ["ply"] | ["comment", ..] | ["obj_info", ..] => {}
        ["format", "ascii", _] => *encoding = Some(PlyEncoding::Ascii),
        ["format", "binary_little_endian", _] => {
            *encoding = Some(PlyEncoding::BinaryLittleEndian);
        }
        ["format", other, ..] => {
            return Err(unsupported(format!(
                "format {other} (ascii and binary_little_endian are supported)"
            )));
        }
        ["element", name, count] => {
            let count = count
                .parse()
                .map_err(|_| syntax(format!("element count {count:?} is not a number")))?;
            elements.push(Element {
                name: (*name).to_owned(),
                count,
                properties: Vec::new(),
            });
        }
        ["property", "list", count, item, name] => {
            let (Some(count), Some(item)) = (Scalar::parse(count), Scalar::parse(item)) else {
                return Err(syntax(format!("unknown list types in {line:?}")));
            };
            if !count.is_integer() {
                return Err(syntax(format!(
                    "list count type must be an integer in {line:?}"
                )));
            }
            let element = elements
                .last_mut()
                .ok_or_else(|| syntax("property before any element".to_owned()))?;
            element.properties.push(Property::List {
                name: (*name).to_owned(),
                count,
                item,
            });
        }
        ["property", ty, name] => {
            let ty =
                Scalar::parse(ty).ok_or_else(|| syntax(format!("unknown property type {ty:?}")))?;
            let element = elements
                .last_mut()
                .ok_or_else(|| syntax("property before any element".to_owned()))?;
            element.properties.push(Property::Scalar {
                name: (*name).to_owned(),
                ty,
            });
        }
        _ => return Err(syntax(format!("unexpected header line {line:?}"))),
    }
    Ok(())
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// Reads PLY body values one at a time, as f64, in either encoding.
enum PlyReader<'a> {
    Ascii(Tokens<'a>),
    Binary { bytes: &'a [u8], pos: usize },
}

impl PlyReader<'_> {
    fn value(&mut self, ty: Scalar, what: &dyn Fn() -> String) -> Result<f64, MeshError> {
        match self {
            PlyReader::Ascii(tokens) => {
                let token = tokens.next_token().ok_or_else(|| MeshError::Truncated {
                    what: format!("ASCII PLY ends before {}", what()),
                })?;
                let v: f64 = token.parse().map_err(|_| MeshError::Syntax {
                    format: "ASCII PLY",
                    at: format!("line {}", tokens.line),
                    message: format!("{} is {token:?}, not a number", what()),
                })?;
                if ty.is_integer() && v.fract() != 0.0 {
                    return Err(MeshError::Syntax {
                        format: "ASCII PLY",
                        at: format!("line {}", tokens.line),
                        message: format!("{} is {token:?}, not an integer", what()),
                    });
                }
                Ok(v)
            }
            PlyReader::Binary { bytes, pos } => {
                let size = ty.size();
                let b = bytes
                    .get(*pos..*pos + size)
                    .ok_or_else(|| MeshError::Truncated {
                        what: format!("binary PLY ends before {} (byte {pos})", what()),
                    })?;
                *pos += size;
                let mut raw = [0u8; 8];
                raw[..size].copy_from_slice(b);
                Ok(match ty {
                    Scalar::I8 => f64::from(raw[0] as i8),
                    Scalar::U8 => f64::from(raw[0]),
                    Scalar::I16 => f64::from(i16::from_le_bytes([raw[0], raw[1]])),
                    Scalar::U16 => f64::from(u16::from_le_bytes([raw[0], raw[1]])),
                    Scalar::I32 => f64::from(i32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]])),
                    Scalar::U32 => f64::from(u32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]])),
                    Scalar::F32 => f64::from(f32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]])),
                    Scalar::F64 => f64::from_le_bytes(raw),
                })
            }
        }
    }
}

fn parse_ply(bytes: &[u8]) -> Result<RawMesh, MeshError> {
    let (encoding, elements, body) = ply_header(bytes)?;
    let body_bytes = bytes.get(body..).unwrap_or(&[]);
    let mut reader = match encoding {
        PlyEncoding::Ascii => PlyReader::Ascii(Tokens::new(ascii_text(body_bytes, "PLY")?)),
        PlyEncoding::BinaryLittleEndian => PlyReader::Binary {
            bytes: body_bytes,
            pos: 0,
        },
    };
    // Several vertex elements add up: check their total before reading any.
    check_vertex_count(
        elements
            .iter()
            .filter(|e| e.name == "vertex")
            .fold(0u64, |total, e| total.saturating_add(e.count)),
    )?;
    let mut mesh = RawMesh {
        vertices: Vec::new(),
        triangles: Vec::new(),
    };
    let mut seen_vertex = false;
    let mut corners: Vec<u32> = Vec::new();
    for element in &elements {
        let layout = PlyLayout::of(element, &mut seen_vertex)?;
        // A row with no property reads nothing: without this, `element foo
        // 18446744073709551615` alone would spin for centuries.
        if element.properties.is_empty() {
            continue;
        }
        for row in 0..element.count {
            read_ply_row(&mut reader, element, &layout, row, &mut corners, &mut mesh)?;
        }
    }
    Ok(mesh)
}

/// Where an element keeps what a mesh needs: a vertex's x, y, z, a face's
/// index list.
struct PlyLayout {
    is_vertex: bool,
    is_face: bool,
    xyz: [Option<usize>; 3],
    indices: Option<usize>,
}

impl PlyLayout {
    /// Checks a vertex element has x, y, z and a face element an index list,
    /// after the vertices; `seen_vertex` is set at the first vertex element.
    fn of(element: &Element, seen_vertex: &mut bool) -> Result<Self, MeshError> {
        let is_vertex = element.name == "vertex";
        let is_face = element.name == "face";
        let xyz: [Option<usize>; 3] = ["x", "y", "z"].map(|axis| {
            element
                .properties
                .iter()
                .position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
        });
        if is_vertex {
            if xyz.iter().any(Option::is_none) {
                return Err(MeshError::UnsupportedPly {
                    message: "the vertex element lacks an x, y or z property".to_owned(),
                });
            }
            check_vertex_count(element.count)?;
            *seen_vertex = true;
        }
        let indices = element.properties.iter().position(|p| {
            matches!(p, Property::List { name, .. } if name == "vertex_indices" || name == "vertex_index")
        });
        if is_face {
            if indices.is_none() {
                return Err(MeshError::UnsupportedPly {
                    message: "the face element lacks a vertex_indices list".to_owned(),
                });
            }
            if !*seen_vertex {
                return Err(MeshError::UnsupportedPly {
                    message: "faces come before vertices".to_owned(),
                });
            }
            check_triangle_count(element.count)?;
        }
        Ok(Self {
            is_vertex,
            is_face,
            xyz,
            indices,
        })
    }
}

/// Row `row` of `element`: a vertex is added to the mesh, a face's polygon
/// fanned into its triangles, anything else read past. `corners` is
/// scratch space.
fn read_ply_row(
    reader: &mut PlyReader<'_>,
    element: &Element,
    layout: &PlyLayout,
    row: u64,
    corners: &mut Vec<u32>,
    mesh: &mut RawMesh,
) -> Result<(), MeshError> {
    let mut v = [0.0f64; 3];
    for (p, property) in element.properties.iter().enumerate() {
        match property {
            Property::Scalar { name, ty } => {
                let value =
                    reader.value(*ty, &|| format!("{} {row} property {name}", element.name))?;
                if layout.is_vertex {
                    for (k, slot) in layout.xyz.iter().enumerate() {
                        if *slot == Some(p) {
                            v[k] = value;
                        }
                    }
                }
            }
            Property::List { name, count, item } => {
                let what = || format!("{} {row} list {name}", element.name);
                let n = reader.value(*count, &what)?;
                if !(0.0..=f64::from(u32::MAX)).contains(&n) {
                    return Err(MeshError::Syntax {
                        format: "PLY",
                        at: what(),
                        message: format!("list length {n}"),
                    });
                }
                let take = layout.is_face && layout.indices == Some(p);
                corners.clear();
                for _ in 0..n as u64 {
                    let index = reader.value(*item, &what)?;
                    if take {
                        if !(0.0..f64::from(u32::MAX)).contains(&index)
                            || index >= mesh.vertices.len() as f64
                        {
                            return Err(MeshError::IndexOutOfRange {
                                face: row as usize,
                                index: index as i64,
                                vertices: mesh.vertices.len(),
                            });
                        }
                        corners.push(index as u32);
                    }
                }
                if take {
                    if corners.len() < 3 {
                        return Err(MeshError::FaceTooSmall {
                            face: row as usize,
                            corners: corners.len(),
                        });
                    }
                    fan(corners, &mut mesh.triangles)?;
                }
            }
        }
    }
    if layout.is_vertex {
        mesh.vertices.push(v);
    }
    Ok(())
}

// ---- writing ----

/// The mesh as binary STL (metres, little-endian), with facet normals from
/// the corner order.
#[must_use]
pub fn write_binary_stl(mesh: &Mesh) -> Vec<u8> {
    let mut out = Vec::with_capacity(STL_HEADER + 4 + STL_RECORD * mesh.triangles.len());
    let mut header = [b' '; STL_HEADER];
    let title = b"binary STL written by locus (metres)";
    header[..title.len()].copy_from_slice(title);
    out.extend_from_slice(&header);
    out.extend_from_slice(&(mesh.triangles.len() as u32).to_le_bytes());
    let corner = |i: u32| {
        mesh.vertices
            .get(i as usize)
            .copied()
            .unwrap_or_else(Point3::origin)
    };
    for t in &mesh.triangles {
        let [a, b, c] = t.map(corner);
        let n = (b - a)
            .cross(&(c - a))
            .try_normalize(0.0)
            .unwrap_or_else(Vector3::zeros);
        for v in [n, a.coords, b.coords, c.coords] {
            for k in 0..3 {
                out.extend_from_slice(&v[k].to_le_bytes());
            }
        }
        out.extend_from_slice(&0u16.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests;
