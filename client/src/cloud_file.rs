//! Point clouds from the files integrators record: PCD (PCL's format, `DATA
//! ascii`, `binary` and `binary_compressed`, any field layout) and PLY
//! (ascii, binary little- and big-endian), read into sensor-frame x, y, z.
//!
//! Only x, y and z are kept; every other field (rgb, intensity, normals,
//! padding) is skipped by its declared size. NaN points stay in place, so an
//! organised PCD stays organised.

use std::path::Path;

/// The x, y, z of a cloud file, row-major, with its organisation.
#[derive(Clone, Debug, PartialEq)]
pub struct CloudFile {
    pub points: Vec<[f32; 3]>,
    /// Points per row (the number of points when unorganised).
    pub width: u32,
    /// Rows; 1 when unorganised.
    pub height: u32,
}

/// Why a cloud file cannot be read; the message names the file's part at fault.
#[derive(Debug, thiserror::Error)]
pub enum CloudFileError {
    #[error("reading {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("not a PCD or PLY file (it starts with neither a PCD header nor \"ply\")")]
    UnknownFormat,
    #[error("PCD header: {0}")]
    PcdHeader(String),
    #[error("PCD data: {0}")]
    PcdData(String),
    #[error("PLY header: {0}")]
    PlyHeader(String),
    #[error("PLY data: {0}")]
    PlyData(String),
}

type Result<T> = std::result::Result<T, CloudFileError>;

/// Reads a `.pcd` or `.ply` file, told apart by its first bytes.
pub fn read_cloud_file(path: &Path) -> Result<CloudFile> {
    let bytes = std::fs::read(path).map_err(|source| CloudFileError::Io {
        path: path.display().to_string(),
        source,
    })?;
    parse_cloud(&bytes)
}

/// Parses PCD or PLY bytes.
pub fn parse_cloud(bytes: &[u8]) -> Result<CloudFile> {
    if bytes.starts_with(b"ply") {
        parse_ply(bytes)
    } else if bytes.starts_with(b"#")
        || bytes.starts_with(b"VERSION")
        || bytes.starts_with(b"FIELDS")
    {
        parse_pcd(bytes)
    } else {
        Err(CloudFileError::UnknownFormat)
    }
}

/// A scalar type of a PCD field or a PLY property.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    /// The value at the start of `b` (at least `size()` bytes).
    fn read(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        match self {
            Scalar::I8 => f64::from(num!(i8, 1)),
            Scalar::U8 => f64::from(num!(u8, 1)),
            Scalar::I16 => f64::from(num!(i16, 2)),
            Scalar::U16 => f64::from(num!(u16, 2)),
            Scalar::I32 => f64::from(num!(i32, 4)),
            Scalar::U32 => f64::from(num!(u32, 4)),
            Scalar::I64 => num!(i64, 8) as f64,
            Scalar::U64 => num!(u64, 8) as f64,
            Scalar::F32 => f64::from(num!(f32, 4)),
            Scalar::F64 => num!(f64, 8),
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }
}

// --- PCD ---------------------------------------------------------------------

struct PcdField {
    name: String,
    scalar: Scalar,
    count: usize,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum PcdData {
    Ascii,
    Binary,
    BinaryCompressed,
}

/// A PCD header's lines as written, before defaults and checks.
#[derive(Default)]
struct PcdHeaderLines {
    names: Vec<String>,
    sizes: Vec<usize>,
    types: Vec<char>,
    counts: Vec<usize>,
    width: Option<usize>,
    height: Option<usize>,
    points: Option<usize>,
    data: Option<PcdData>,
}

fn pcd_header_err(m: String) -> CloudFileError {
    CloudFileError::PcdHeader(m)
}

/// Parses a PCD file (versions 0.6 and 0.7 headers).
pub fn parse_pcd(bytes: &[u8]) -> Result<CloudFile> {
    let (lines, at) = read_pcd_header(bytes)?;
    let PcdHeaderLines {
        names,
        sizes,
        types,
        counts,
        width,
        height,
        points,
        data,
    } = lines;
    let data = data.unwrap_or(PcdData::Ascii);
    let fields = pcd_fields(names, sizes, types, counts, data)?;
    let width = width.ok_or_else(|| pcd_header_err("no WIDTH line".into()))?;
    let height = height.unwrap_or(1);
    let n = points.unwrap_or(width * height);
    if n != width * height {
        return Err(pcd_header_err(format!(
            "POINTS {n} is not WIDTH {width} x HEIGHT {height}"
        )));
    }
    let xyz = pcd_xyz(&fields)?;
    let body = &bytes[at..];
    let out = match data {
        PcdData::Ascii => pcd_ascii(body, &fields, &xyz, n)?,
        PcdData::Binary => pcd_binary(body, &fields, &xyz, n)?,
        PcdData::BinaryCompressed => pcd_compressed(body, &fields, &xyz, n)?,
    };
    Ok(CloudFile {
        points: out,
        width: u32::try_from(width).map_err(|_| pcd_header_err("WIDTH is too large".into()))?,
        height: u32::try_from(height).map_err(|_| pcd_header_err("HEIGHT is too large".into()))?,
    })
}

/// Reads the header's lines up to and including DATA; returns them and
/// where the body starts.
fn read_pcd_header(bytes: &[u8]) -> Result<(PcdHeaderLines, usize)> {
    let mut header = PcdHeaderLines::default();
    let mut at = 0;
    while header.data.is_none() {
        let Some(len) = bytes[at..].iter().position(|&b| b == b'\n') else {
            return Err(pcd_header_err("ends before its DATA line".into()));
        };
        let line = std::str::from_utf8(&bytes[at..at + len])
            .map_err(|_| pcd_header_err("a header line is not UTF-8".into()))?
            .trim();
        at += len + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        read_pcd_header_line(&mut header, line)?;
    }
    Ok((header, at))
}

/// One header line (not empty, not a comment) into `header`.
fn read_pcd_header_line(header: &mut PcdHeaderLines, line: &str) -> Result<()> {
    let mut words = line.split_whitespace();
    let key = words.next().unwrap_or_default().to_ascii_uppercase();
    let rest: Vec<&str> = words.collect();
    let number = |w: &str, what: &str| -> Result<usize> {
        w.parse()
            .map_err(|_| pcd_header_err(format!("{what} {w:?} is not a whole number")))
    };
    let one = |what: &str| -> Result<usize> {
        match rest.as_slice() {
            [w] => number(w, what),
            _ => Err(pcd_header_err(format!(
                "{what} takes one number, got {line:?}"
            ))),
        }
    };
    match key.as_str() {
        "VERSION" | "VIEWPOINT" => {}
        "FIELDS" | "COLUMNS" => header.names = rest.iter().map(|s| (*s).to_owned()).collect(),
        "SIZE" => {
            header.sizes = rest
                .iter()
                .map(|w| number(w, "SIZE"))
                .collect::<Result<_>>()?;
        }
        "TYPE" => {
            header.types = rest
                .iter()
                .map(|w| match *w {
                    "I" | "i" => Ok('I'),
                    "U" | "u" => Ok('U'),
                    "F" | "f" => Ok('F'),
                    other => Err(pcd_header_err(format!("TYPE {other:?} is not I, U or F"))),
                })
                .collect::<Result<_>>()?;
        }
        "COUNT" => {
            header.counts = rest
                .iter()
                .map(|w| number(w, "COUNT"))
                .collect::<Result<_>>()?;
        }
        "WIDTH" => header.width = Some(one("WIDTH")?),
        "HEIGHT" => header.height = Some(one("HEIGHT")?),
        "POINTS" => header.points = Some(one("POINTS")?),
        "DATA" => {
            header.data = Some(
                match rest.first().map(|s| s.to_ascii_lowercase()).as_deref() {
                    Some("ascii") => PcdData::Ascii,
                    Some("binary") => PcdData::Binary,
                    Some("binary_compressed") => PcdData::BinaryCompressed,
                    other => {
                        return Err(pcd_header_err(format!(
                            "DATA {other:?} is not ascii, binary or binary_compressed"
                        )));
                    }
                },
            );
        }
        other => return Err(pcd_header_err(format!("unknown line {other:?}"))),
    }
    Ok(())
}

/// The fields from FIELDS, SIZE, TYPE and COUNT, with their defaults (one
/// value each; F 4 in an ascii file without SIZE and TYPE).
fn pcd_fields(
    names: Vec<String>,
    mut sizes: Vec<usize>,
    mut types: Vec<char>,
    mut counts: Vec<usize>,
    data: PcdData,
) -> Result<Vec<PcdField>> {
    if names.is_empty() {
        return Err(pcd_header_err("no FIELDS line".into()));
    }
    if counts.is_empty() {
        counts = vec![1; names.len()];
    }
    if data != PcdData::Ascii && (sizes.is_empty() || types.is_empty()) {
        return Err(pcd_header_err("a binary PCD needs SIZE and TYPE".into()));
    }
    if sizes.is_empty() {
        sizes = vec![4; names.len()];
        types = vec!['F'; names.len()];
    }
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(pcd_header_err(format!(
            "{} FIELDS but {} SIZE, {} TYPE and {} COUNT",
            names.len(),
            sizes.len(),
            types.len(),
            counts.len()
        )));
    }
    let mut fields = Vec::with_capacity(names.len());
    for (((name, size), ty), count) in names.into_iter().zip(sizes).zip(types).zip(counts) {
        let scalar = match (ty, size) {
            ('I', 1) => Scalar::I8,
            ('I', 2) => Scalar::I16,
            ('I', 4) => Scalar::I32,
            ('I', 8) => Scalar::I64,
            ('U', 1) => Scalar::U8,
            ('U', 2) => Scalar::U16,
            ('U', 4) => Scalar::U32,
            ('U', 8) => Scalar::U64,
            ('F', 4) => Scalar::F32,
            ('F', 8) => Scalar::F64,
            _ => {
                return Err(pcd_header_err(format!(
                    "field {name:?}: TYPE {ty} with SIZE {size} is not a PCD type"
                )));
            }
        };
        fields.push(PcdField {
            name,
            scalar,
            count,
        });
    }
    Ok(fields)
}

/// Where x, y, z are: (field index, byte offset in a point, scalar).
fn pcd_xyz(fields: &[PcdField]) -> Result<[(usize, usize, Scalar); 3]> {
    let mut xyz = [(0usize, 0usize, Scalar::F32); 3];
    for (slot, axis) in xyz.iter_mut().zip(["x", "y", "z"]) {
        let mut offset = 0;
        let mut found = false;
        for (i, f) in fields.iter().enumerate() {
            if f.name == axis {
                if !f.scalar.is_float() || f.count != 1 {
                    return Err(pcd_header_err(format!(
                        "field {axis:?} must be one F 4 or F 8 value"
                    )));
                }
                *slot = (i, offset, f.scalar);
                found = true;
                break;
            }
            offset += f.scalar.size() * f.count;
        }
        if !found {
            return Err(pcd_header_err(format!("no {axis:?} field")));
        }
    }
    Ok(xyz)
}

fn pcd_binary(
    body: &[u8],
    fields: &[PcdField],
    xyz: &[(usize, usize, Scalar); 3],
    n: usize,
) -> Result<Vec<[f32; 3]>> {
    let step: usize = fields.iter().map(|f| f.scalar.size() * f.count).sum();
    let need = step * n;
    if body.len() < need {
        return Err(CloudFileError::PcdData(format!(
            "{} bytes for {n} points of {step} bytes ({need})",
            body.len()
        )));
    }
    Ok((0..n)
        .map(|i| {
            let p = &body[i * step..];
            xyz.map(|(_, off, s)| s.read(&p[off..], false) as f32)
        })
        .collect())
}

fn pcd_ascii(
    body: &[u8],
    fields: &[PcdField],
    xyz: &[(usize, usize, Scalar); 3],
    n: usize,
) -> Result<Vec<[f32; 3]>> {
    let text = std::str::from_utf8(body)
        .map_err(|_| CloudFileError::PcdData("ascii data is not UTF-8".into()))?;
    // The column of each of x, y, z (counts widen fields).
    let mut columns = [0usize; 3];
    for (col, (field, _, _)) in columns.iter_mut().zip(xyz) {
        *col = fields[..*field].iter().map(|f| f.count).sum();
    }
    let mut out = Vec::with_capacity(n);
    for (row, line) in text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .enumerate()
    {
        if out.len() == n {
            break;
        }
        let values: Vec<&str> = line.split_whitespace().collect();
        let mut p = [0f32; 3];
        for (v, col) in p.iter_mut().zip(columns) {
            let word = values.get(col).ok_or_else(|| {
                CloudFileError::PcdData(format!("point {row} has {} values", values.len()))
            })?;
            *v = word.parse().map_err(|_| {
                CloudFileError::PcdData(format!("point {row}: {word:?} is not a number"))
            })?;
        }
        out.push(p);
    }
    if out.len() != n {
        return Err(CloudFileError::PcdData(format!(
            "{} points of the {n} the header gives",
            out.len()
        )));
    }
    Ok(out)
}

fn pcd_compressed(
    body: &[u8],
    fields: &[PcdField],
    xyz: &[(usize, usize, Scalar); 3],
    n: usize,
) -> Result<Vec<[f32; 3]>> {
    let err = |m: String| CloudFileError::PcdData(m);
    if body.len() < 8 {
        return Err(err("no compressed sizes".into()));
    }
    let word = |i: usize| u32::from_le_bytes([body[i], body[i + 1], body[i + 2], body[i + 3]]);
    let (packed, unpacked) = (word(0) as usize, word(4) as usize);
    let step: usize = fields.iter().map(|f| f.scalar.size() * f.count).sum();
    if unpacked != step * n {
        return Err(err(format!(
            "uncompressed size {unpacked} is not {n} points x {step} bytes"
        )));
    }
    let src = body
        .get(8..8 + packed)
        .ok_or_else(|| err(format!("{} bytes for {packed} compressed", body.len() - 8)))?;
    let raw = lzf_decompress(src, unpacked).map_err(err)?;
    // Field-major: every point's first field, then every point's second, ...
    let mut starts = [0usize; 3];
    for (start, (field, _, _)) in starts.iter_mut().zip(xyz) {
        *start = fields[..*field]
            .iter()
            .map(|f| f.scalar.size() * f.count * n)
            .sum();
    }
    Ok((0..n)
        .map(|i| {
            let mut p = [0f32; 3];
            for (k, v) in p.iter_mut().enumerate() {
                let s = xyz[k].2;
                *v = s.read(&raw[starts[k] + i * s.size()..], false) as f32;
            }
            p
        })
        .collect())
}

/// LZF (liblzf's format, as PCL writes it) into exactly `len` bytes.
fn lzf_decompress(src: &[u8], len: usize) -> std::result::Result<Vec<u8>, String> {
    let corrupt = || "binary_compressed data is corrupt (LZF)".to_owned();
    let mut out = Vec::with_capacity(len);
    let mut i = 0;
    while i < src.len() {
        let ctrl = usize::from(src[i]);
        i += 1;
        if ctrl < 32 {
            let run = ctrl + 1;
            let lit = src.get(i..i + run).ok_or_else(corrupt)?;
            out.extend_from_slice(lit);
            i += run;
        } else {
            let mut run = ctrl >> 5;
            if run == 7 {
                run += usize::from(*src.get(i).ok_or_else(corrupt)?);
                i += 1;
            }
            let back = ((ctrl & 0x1f) << 8) + usize::from(*src.get(i).ok_or_else(corrupt)?) + 1;
            i += 1;
            let from = out.len().checked_sub(back).ok_or_else(corrupt)?;
            for k in 0..run + 2 {
                let b = out[from + k];
                out.push(b);
            }
        }
        if out.len() > len {
            return Err(corrupt());
        }
    }
    if out.len() != len {
        return Err(format!(
            "binary_compressed data unpacks to {} bytes, not {len}",
            out.len()
        ));
    }
    Ok(out)
}

// --- PLY ---------------------------------------------------------------------

enum PlyProperty {
    Scalar(String, Scalar),
    List { count: Scalar, item: Scalar },
}

struct PlyElement {
    name: String,
    count: usize,
    properties: Vec<PlyProperty>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum PlyFormat {
    Ascii,
    Little,
    Big,
}

fn ply_scalar(word: &str) -> Result<Scalar> {
    Ok(match word {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        other => {
            return Err(CloudFileError::PlyHeader(format!(
                "{other:?} is not a PLY type"
            )));
        }
    })
}

/// Parses the `vertex` element of a PLY file (faces, if any, are ignored).
pub fn parse_ply(bytes: &[u8]) -> Result<CloudFile> {
    let (format, elements, at) = read_ply_header(bytes)?;
    let vertex_index = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| ply_header_err("no vertex element".into()))?;
    let axes = ply_axes(&elements[vertex_index])?;
    let body = &bytes[at..];
    // Every element up to the vertices is read, to find where they start.
    let elements = &elements[..=vertex_index];
    let points = match format {
        PlyFormat::Ascii => ply_ascii(body, elements, &axes)?,
        PlyFormat::Little | PlyFormat::Big => {
            ply_binary(body, elements, &axes, format == PlyFormat::Big)?
        }
    };
    let width = u32::try_from(points.len())
        .map_err(|_| CloudFileError::PlyData("too many vertices".into()))?;
    Ok(CloudFile {
        points,
        width,
        height: 1,
    })
}

fn ply_header_err(m: String) -> CloudFileError {
    CloudFileError::PlyHeader(m)
}

/// Reads the header up to `end_header`: the format, the elements, and
/// where the body starts.
fn read_ply_header(bytes: &[u8]) -> Result<(PlyFormat, Vec<PlyElement>, usize)> {
    let header_err = ply_header_err;
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    let mut at = 0;
    loop {
        let Some(len) = bytes[at..].iter().position(|&b| b == b'\n') else {
            return Err(header_err("no end_header line".into()));
        };
        let line = std::str::from_utf8(&bytes[at..at + len])
            .map_err(|_| header_err("a header line is not UTF-8".into()))?
            .trim();
        at += len + 1;
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["ply"] | [] => {}
            ["comment" | "obj_info", ..] => {}
            ["format", f, _version] => {
                format = Some(match *f {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::Little,
                    "binary_big_endian" => PlyFormat::Big,
                    other => return Err(header_err(format!("format {other:?}"))),
                });
            }
            ["element", name, count] => elements.push(PlyElement {
                name: (*name).to_owned(),
                count: count
                    .parse()
                    .map_err(|_| header_err(format!("element {name} count {count:?}")))?,
                properties: Vec::new(),
            }),
            ["property", "list", count, item, _name] => elements
                .last_mut()
                .ok_or_else(|| header_err("a property before any element".into()))?
                .properties
                .push(PlyProperty::List {
                    count: ply_scalar(count)?,
                    item: ply_scalar(item)?,
                }),
            ["property", ty, name] => elements
                .last_mut()
                .ok_or_else(|| header_err("a property before any element".into()))?
                .properties
                .push(PlyProperty::Scalar((*name).to_owned(), ply_scalar(ty)?)),
            ["end_header"] => break,
            _ => return Err(header_err(format!("unknown line {line:?}"))),
        }
    }
    let format = format.ok_or_else(|| header_err("no format line".into()))?;
    Ok((format, elements, at))
}

/// The indices of the vertex's x, y and z properties.
fn ply_axes(vertex: &PlyElement) -> Result<[usize; 3]> {
    let mut axes = [usize::MAX; 3];
    for (slot, axis) in axes.iter_mut().zip(["x", "y", "z"]) {
        *slot = vertex
            .properties
            .iter()
            .position(|p| matches!(p, PlyProperty::Scalar(n, _) if n == axis))
            .ok_or_else(|| ply_header_err(format!("vertex has no {axis:?} property")))?;
    }
    Ok(axes)
}

/// The vertices of an ascii body; `elements` ends with the vertex element.
fn ply_ascii(body: &[u8], elements: &[PlyElement], axes: &[usize; 3]) -> Result<Vec<[f32; 3]>> {
    let data_err = |m: String| CloudFileError::PlyData(m);
    let mut points = Vec::new();
    let text = std::str::from_utf8(body).map_err(|_| data_err("not UTF-8".into()))?;
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
    for e in elements {
        for row in 0..e.count {
            let line = lines
                .next()
                .ok_or_else(|| data_err(format!("{} {row} is missing", e.name)))?;
            if e.name != "vertex" {
                continue;
            }
            let values: Vec<&str> = line.split_whitespace().collect();
            let mut p = [0f32; 3];
            for (v, &col) in p.iter_mut().zip(axes) {
                // Lists come after x, y, z in every vertex layout we know;
                // a list before them shifts the columns, so refuse it.
                if e.properties[..col]
                    .iter()
                    .any(|p| matches!(p, PlyProperty::List { .. }))
                {
                    return Err(ply_header_err(
                        "a vertex list property before x, y, z".into(),
                    ));
                }
                let word = values
                    .get(col)
                    .ok_or_else(|| data_err(format!("vertex {row} has {} values", values.len())))?;
                *v = word
                    .parse()
                    .map_err(|_| data_err(format!("vertex {row}: {word:?} is not a number")))?;
            }
            points.push(p);
        }
    }
    Ok(points)
}

/// The vertices of a binary body (`big`-endian or little); `elements` ends
/// with the vertex element.
fn ply_binary(
    body: &[u8],
    elements: &[PlyElement],
    axes: &[usize; 3],
    big: bool,
) -> Result<Vec<[f32; 3]>> {
    let data_err = |m: String| CloudFileError::PlyData(m);
    let mut points = Vec::new();
    let mut i = 0;
    let take = |i: &mut usize, n: usize| -> Result<&[u8]> {
        let s = body
            .get(*i..*i + n)
            .ok_or_else(|| data_err(format!("ends at byte {}", *i)))?;
        *i += n;
        Ok(s)
    };
    for e in elements {
        for _ in 0..e.count {
            let mut p = [0f32; 3];
            for (k, prop) in e.properties.iter().enumerate() {
                match prop {
                    PlyProperty::Scalar(_, s) => {
                        let b = take(&mut i, s.size())?;
                        if let Some(axis) = axes.iter().position(|&a| a == k) {
                            p[axis] = s.read(b, big) as f32;
                        }
                    }
                    PlyProperty::List { count, item } => {
                        let c = count.read(take(&mut i, count.size())?, big);
                        if !(0.0..=1e7).contains(&c) {
                            return Err(data_err(format!("a list of {c} items")));
                        }
                        take(&mut i, item.size() * c as usize)?;
                    }
                }
            }
            if e.name == "vertex" {
                points.push(p);
            }
        }
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ascii_pcd_with_extra_fields_and_counts_keeps_xyz_and_organisation() {
        let pcd = "# .PCD v0.7\nVERSION 0.7\nFIELDS rgb x normal y z\nSIZE 4 4 4 4 4\n\
                   TYPE F F F F F\nCOUNT 1 1 3 1 1\nWIDTH 2\nHEIGHT 2\n\
                   VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA ascii\n\
                   7 1 0 0 1 2 3\n7 4 0 0 1 5 6\n7 nan 0 0 1 nan nan\n7 7 0 0 1 8 9\n";
        let c = parse_pcd(pcd.as_bytes()).unwrap();
        assert_eq!((c.width, c.height), (2, 2));
        assert_eq!(c.points[0], [1.0, 2.0, 3.0]);
        assert_eq!(c.points[3], [7.0, 8.0, 9.0]);
        assert!(c.points[2][0].is_nan());
    }

    fn binary_pcd(data: &str, body: &[u8]) -> Vec<u8> {
        let mut b = format!(
            "VERSION .7\nFIELDS x y z intensity\nSIZE 4 8 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\n\
             WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA {data}\n"
        )
        .into_bytes();
        b.extend_from_slice(body);
        b
    }

    const PTS: [[f32; 3]; 3] = [[1.0, 2.0, 3.0], [-1.5, 0.25, 9.0], [0.0, 0.0, 1.0]];

    #[test]
    fn a_binary_pcd_reads_f8_fields_and_skips_others() {
        let mut body = Vec::new();
        for p in PTS {
            body.extend_from_slice(&p[0].to_le_bytes());
            body.extend_from_slice(&f64::from(p[1]).to_le_bytes());
            body.extend_from_slice(&p[2].to_le_bytes());
            body.extend_from_slice(&7u16.to_le_bytes());
        }
        let c = parse_pcd(&binary_pcd("binary", &body)).unwrap();
        assert_eq!(c.points, PTS);
        let short = &binary_pcd("binary", &body)[..binary_pcd("binary", &body).len() - 1];
        assert!(matches!(parse_pcd(short), Err(CloudFileError::PcdData(_))));
    }

    #[test]
    fn a_binary_compressed_pcd_unpacks_field_major_data() {
        let mut raw = Vec::new();
        for p in PTS {
            raw.extend_from_slice(&p[0].to_le_bytes());
        }
        for p in PTS {
            raw.extend_from_slice(&f64::from(p[1]).to_le_bytes());
        }
        for p in PTS {
            raw.extend_from_slice(&p[2].to_le_bytes());
        }
        raw.extend_from_slice(&[0; 6]);
        // LZF: literal runs of all bytes but the last 6 zeros.
        let lit = raw.len() - 6;
        let mut packed = Vec::new();
        for chunk in raw[..lit].chunks(32) {
            packed.push(u8::try_from(chunk.len() - 1).unwrap());
            packed.extend_from_slice(chunk);
        }
        // The zeros: a literal zero, then 5 copied from 1 byte back (3 + 2).
        packed.extend_from_slice(&[0, 0, 3 << 5, 0]);
        let mut body = Vec::new();
        body.extend_from_slice(&u32::try_from(packed.len()).unwrap().to_le_bytes());
        body.extend_from_slice(&u32::try_from(raw.len()).unwrap().to_le_bytes());
        body.extend_from_slice(&packed);
        let c = parse_pcd(&binary_pcd("binary_compressed", &body)).unwrap();
        assert_eq!(c.points, PTS);
        // A back-reference before the start is corrupt, not a panic.
        let bad_len = u32::try_from(raw.len()).unwrap().to_le_bytes();
        let mut bad = vec![2, 0, 0, 0];
        bad.extend_from_slice(&bad_len);
        bad.extend_from_slice(&[0x20, 0x05]);
        assert!(parse_pcd(&binary_pcd("binary_compressed", &bad)).is_err());
    }

    #[test]
    fn pcd_headers_that_cannot_be_read_are_named() {
        let no_z = "FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nDATA ascii\n1 2\n";
        assert!(
            parse_pcd(no_z.as_bytes())
                .unwrap_err()
                .to_string()
                .contains("no \"z\"")
        );
        let int_x = "FIELDS x y z\nSIZE 2 4 4\nTYPE I F F\nWIDTH 1\nDATA binary\n";
        assert!(
            parse_pcd(int_x.as_bytes())
                .unwrap_err()
                .to_string()
                .contains("\"x\" must")
        );
        let bad = "FIELDS x y z\nWIDTH 2\nHEIGHT 2\nPOINTS 3\nDATA ascii\n";
        assert!(
            parse_pcd(bad.as_bytes())
                .unwrap_err()
                .to_string()
                .contains("POINTS 3")
        );
        assert!(matches!(
            parse_cloud(b"hello"),
            Err(CloudFileError::UnknownFormat)
        ));
    }

    #[test]
    fn ply_ascii_and_binary_read_the_vertex_element_only() {
        let ascii = "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 2\n\
                     property float x\nproperty float y\nproperty float z\nproperty uchar red\n\
                     element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                     1 2 3 255\n4 5 6 0\n3 0 1 1\n";
        let c = parse_cloud(ascii.as_bytes()).unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!((c.width, c.height), (2, 1));

        // Big-endian, a face element first, double z.
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement face 1\n\
                      property list uchar int vertex_indices\nelement vertex 2\n\
                      property float x\nproperty float y\nproperty double z\nend_header\n"
            .to_vec();
        b.push(3);
        for i in [0i32, 1, 1] {
            b.extend_from_slice(&i.to_be_bytes());
        }
        for p in &PTS[..2] {
            b.extend_from_slice(&p[0].to_be_bytes());
            b.extend_from_slice(&p[1].to_be_bytes());
            b.extend_from_slice(&f64::from(p[2]).to_be_bytes());
        }
        assert_eq!(parse_cloud(&b).unwrap().points, PTS[..2].to_vec());
        assert!(parse_cloud(&b[..b.len() - 1]).is_err());
    }
}
