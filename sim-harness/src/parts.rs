//! A corpus of rigid parts for measuring Locate on more than the rotorcap:
//! each generated in code as a closed, outward-facing triangle mesh, written
//! out as the file a user would register (binary or ASCII STL, or PLY, in
//! metres or millimetres), with its diameter, its symmetry and the poses it
//! rests in on a plane.
//!
//! | part | file | D (mm) | symmetry |
//! |---|---|---|---|
//! | rotorcap | binary STL, m | ≈ 99 | none (the boss) |
//! | bracket (L, gusset web) | ASCII STL, mm | ≈ 86 | none |
//! | hex nut M10 | binary STL, mm | ≈ 21 | 6 about z |
//! | plate with an off-centre hole | ASCII PLY, mm | ≈ 62 | none |
//! | dowel pin 120 × 12 | binary STL, m | ≈ 120 | continuous about z |
//! | pipe elbow, unequal legs | ASCII STL, m | ≈ 71 | none |
//! | spur gear, 16 teeth | binary STL, mm | ≈ 61 | 16 about z |
//! | housing with flange and boss | binary STL, mm | ≈ 181 | 2 about z |
//! | star knob (held out) | ASCII STL, mm | ≈ 40 | 5 about z |
//!
//! The diameter D is the largest distance between two vertices, the
//! definition of the server's `PreparedModel::diameter` (exact there up to
//! 2 000 vertices, an extremal-direction approximation beyond).

use std::f64::consts::{PI, TAU};
use std::fmt::Write as _;

use locus_server::mesh::{Mesh as ServerMesh, MeshError, MeshFormat, Units, parse};
use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};

use crate::mesh::{Mesh, MeshBuilder, annulus, fan, wall};
use crate::rotorcap::rotorcap_mesh;

/// How a part's file gives its geometry.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum FileFormat {
    BinaryStl,
    AsciiStl,
    AsciiPly,
}

/// The length unit of a part's file.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum FileUnits {
    Metres,
    Millimetres,
}

impl FileUnits {
    /// File units per metre.
    #[must_use]
    pub fn per_metre(self) -> f64 {
        match self {
            FileUnits::Metres => 1.0,
            FileUnits::Millimetres => 1e3,
        }
    }
}

/// The rotations that map a part onto itself.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Symmetry {
    /// Only the identity (ADD is the metric).
    None,
    /// Any rotation about an object-frame axis (ADD-S).
    Continuous { axis: Vector3<f64> },
    /// Rotations by multiples of 2π / n about an object-frame axis (ADD-S).
    Discrete { axis: Vector3<f64>, order: u32 },
}

impl Symmetry {
    /// Whether the part has any symmetry (then ADD-S, else ADD).
    #[must_use]
    pub fn is_symmetric(&self) -> bool {
        !matches!(self, Symmetry::None)
    }
}

/// A resting pose: the object-frame outward direction that points down
/// (the normal of the face it rests on); any yaw about world z rests too.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct StablePose {
    /// A short name (`"flange down"`).
    pub name: &'static str,
    /// Unit object-frame direction that points along world −z.
    pub down: Vector3<f64>,
}

impl StablePose {
    /// The world-from-object rotation of this pose at zero yaw: R · down = −z.
    #[must_use]
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        let down = self.down.normalize();
        UnitQuaternion::rotation_between(&down, &-Vector3::z()).unwrap_or_else(|| {
            // down = +z: turn over about x.
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI)
        })
    }
}

/// One part of the corpus.
#[derive(Clone, Debug)]
pub struct Part {
    /// Its name, also its object type when registered (`"nut"`).
    pub name: &'static str,
    /// The mesh in its object frame (m).
    pub mesh: Mesh,
    /// Its symmetry.
    pub symmetry: Symmetry,
    /// The poses it rests in on a plane, most likely first.
    pub stable_poses: Vec<StablePose>,
    /// The file format it is registered from.
    pub format: FileFormat,
    /// The file's length unit.
    pub units: FileUnits,
    /// Kept out of all tuning: reported on its own.
    pub held_out: bool,
}

impl Part {
    /// The largest distance between two vertices (m).
    #[must_use]
    pub fn diameter(&self) -> f64 {
        max_vertex_distance(&self.mesh)
    }

    /// The centre of mass of the solid (uniform density), object frame (m).
    #[must_use]
    pub fn centre_of_mass(&self) -> Point3<f64> {
        centre_of_mass(&self.mesh)
    }

    /// [`Part::file_bytes`] read by the server's parser, as a user's
    /// registration would: in its declared format and units.
    ///
    /// # Errors
    /// The parser's, if the file does not read back.
    pub fn parse_file(&self) -> Result<ServerMesh, MeshError> {
        let format = match self.format {
            FileFormat::BinaryStl | FileFormat::AsciiStl => MeshFormat::Stl,
            FileFormat::AsciiPly => MeshFormat::Ply,
        };
        let units = match self.units {
            FileUnits::Metres => Units::Metres,
            FileUnits::Millimetres => Units::Millimetres,
        };
        parse(&self.file_bytes(), format, units)
    }

    /// The file a user would register: [`Part::format`] in [`Part::units`].
    #[must_use]
    pub fn file_bytes(&self) -> Vec<u8> {
        let scale = self.units.per_metre();
        match self.format {
            FileFormat::BinaryStl => binary_stl(&self.mesh, scale),
            FileFormat::AsciiStl => ascii_stl(&self.mesh, scale, self.name),
            FileFormat::AsciiPly => ascii_ply(&self.mesh, scale),
        }
    }
}

/// The corpus: the tuning parts, then the held-out one.
#[must_use]
pub fn corpus() -> Vec<Part> {
    vec![
        rotorcap(),
        bracket(),
        nut(),
        plate(),
        pin(),
        elbow(),
        gear(),
        housing(),
        knob(),
        washer(),
        wedge(),
    ]
}

/// The part of the corpus with this name.
#[must_use]
pub fn by_name(name: &str) -> Option<Part> {
    corpus().into_iter().find(|p| p.name == name)
}

fn pose(name: &'static str, down: [f64; 3]) -> StablePose {
    StablePose {
        name,
        down: Vector3::from(down).normalize(),
    }
}

/// The paper's rotorcap (metres, binary STL): it rests on its flange.
#[must_use]
pub fn rotorcap() -> Part {
    Part {
        name: "rotorcap",
        mesh: rotorcap_mesh(),
        symmetry: Symmetry::None,
        stable_poses: vec![pose("flange down", [0.0, 0.0, -1.0])],
        format: FileFormat::BinaryStl,
        units: FileUnits::Metres,
        held_out: false,
    }
}

/// An L bracket, 64 × 48 × 32 mm, 5 mm stock, with a 6 mm gusset web in
/// the middle of its width (ASCII STL, mm). Profile in the object xy plane
/// (base leg along x, upright leg along y), extruded along z.
#[must_use]
pub fn bracket() -> Part {
    let mm = 1e-3;
    let (l, h, t, w) = (64.0 * mm, 48.0 * mm, 5.0 * mm, 32.0 * mm);
    let g = 22.0 * mm; // gusset legs from the inner corner
    let (z1, z2) = (13.0 * mm, 19.0 * mm); // the web
    // The L with the web's corners on its inner edges, counter-clockwise.
    let a = [
        [0.0, 0.0],
        [l, 0.0],
        [l, t],
        [t + g, t],
        [t, t],
        [t, t + g],
        [t, h],
        [0.0, h],
    ];
    let mut b = MeshBuilder::default();
    let p = |q: [f64; 2], z: f64| [q[0], q[1], z];
    // Caps: a fan from the outer corner (the L is star-shaped from it).
    for k in 1..a.len() - 1 {
        b.triangle(p(a[0], w), p(a[k], w), p(a[k + 1], w));
        b.triangle(p(a[0], 0.0), p(a[k + 1], 0.0), p(a[k], 0.0));
    }
    let side = |b: &mut MeshBuilder, q0: [f64; 2], q1: [f64; 2], za: f64, zb: f64| {
        b.quad(p(q0, za), p(q1, za), p(q1, zb), p(q0, zb));
    };
    let slabs = [(0.0, z1), (z1, z2), (z2, w)];
    for j in 0..a.len() {
        let (q0, q1) = (a[j], a[(j + 1) % a.len()]);
        // The inner-corner edges (3→4, 4→5) are inside the web's slab.
        let inner = j == 3 || j == 4;
        for (k, &(za, zb)) in slabs.iter().enumerate() {
            if !(inner && k == 1) {
                side(&mut b, q0, q1, za, zb);
            }
        }
    }
    // The web: its hypotenuse wall and its two triangular faces.
    side(&mut b, a[3], a[5], z1, z2);
    b.triangle(p(a[4], z1), p(a[5], z1), p(a[3], z1));
    b.triangle(p(a[4], z2), p(a[3], z2), p(a[5], z2));
    Part {
        name: "bracket",
        mesh: b.build(),
        symmetry: Symmetry::None,
        stable_poses: vec![
            pose("base leg down", [0.0, -1.0, 0.0]),
            pose("upright leg down", [-1.0, 0.0, 0.0]),
            pose("on its side", [0.0, 0.0, -1.0]),
            pose("on its other side", [0.0, 0.0, 1.0]),
            pose("on both leg ends", [h - t, l - t, 0.0]),
        ],
        format: FileFormat::AsciiStl,
        units: FileUnits::Millimetres,
        held_out: false,
    }
}

/// A hexagonal nut, M10-like: 17 mm across flats, 8 mm thick, a ⌀8.5 mm
/// hole and 30° chamfers on both faces (binary STL, mm). Corners at 0°,
/// 60°, …; flats face 30°, 90°, ….
#[must_use]
pub fn nut() -> Part {
    let mm = 1e-3;
    let (apothem, thick, hole, chamfer_r) = (8.5 * mm, 8.0 * mm, 4.25 * mm, 8.5 * mm);
    let corner = apothem / (PI / 6.0).cos();
    let dz = (corner - chamfer_r) * (PI / 6.0).tan();
    let angles = uniform_angles(72);
    let hex = |t: f64| apothem / (t.rem_euclid(PI / 3.0) - PI / 6.0).cos();
    let ring = |z: f64, r: &dyn Fn(f64) -> f64| -> Vec<[f64; 3]> {
        angles.iter().map(|&t| polar(t, r(t), z)).collect()
    };
    let chamfered = |t: f64| hex(t).min(chamfer_r);
    let levels = vec![
        ring(0.0, &chamfered),
        ring(dz, &hex),
        ring(thick - dz, &hex),
        ring(thick, &chamfered),
    ];
    let bore: Vec<Vec<[f64; 3]>> = [0.0, thick]
        .iter()
        .map(|&z| angles.iter().map(|&t| polar(t, hole, z)).collect())
        .collect();
    let flat = [(PI / 6.0).cos(), (PI / 6.0).sin(), 0.0];
    Part {
        name: "nut",
        mesh: stacked(&levels, Some(bore.as_slice())),
        symmetry: Symmetry::Discrete {
            axis: Vector3::z(),
            order: 6,
        },
        stable_poses: vec![
            pose("face down", [0.0, 0.0, -1.0]),
            pose("other face down", [0.0, 0.0, 1.0]),
            pose("on a flat", flat),
        ],
        format: FileFormat::BinaryStl,
        units: FileUnits::Millimetres,
        held_out: false,
    }
}

/// A 50 × 36 × 3 mm plate with one ⌀10 mm hole 12 mm from a short and a
/// long edge (ASCII PLY, mm): mostly one plane. The origin is the hole's
/// centre.
#[must_use]
pub fn plate() -> Part {
    let mm = 1e-3;
    let (x0, x1, y0, y1) = (-12.0 * mm, 38.0 * mm, -12.0 * mm, 24.0 * mm);
    let (thick, hole) = (3.0 * mm, 5.0 * mm);
    let mut angles = uniform_angles(96);
    angles.extend([(y0, x0), (y0, x1), (y1, x0), (y1, x1)].map(|(y, x)| f64::atan2(y, x)));
    let angles = sorted_angles(angles);
    let rect = |t: f64| {
        let (s, c) = t.sin_cos();
        let rx = if c > 0.0 { x1 / c } else { x0 / c };
        let ry = if s > 0.0 { y1 / s } else { y0 / s };
        let rx = if c.abs() < 1e-12 { f64::INFINITY } else { rx };
        let ry = if s.abs() < 1e-12 { f64::INFINITY } else { ry };
        rx.min(ry)
    };
    let levels: Vec<Vec<[f64; 3]>> = [0.0, thick]
        .iter()
        .map(|&z| angles.iter().map(|&t| polar(t, rect(t), z)).collect())
        .collect();
    let bore: Vec<Vec<[f64; 3]>> = [0.0, thick]
        .iter()
        .map(|&z| angles.iter().map(|&t| polar(t, hole, z)).collect())
        .collect();
    Part {
        name: "plate",
        mesh: stacked(&levels, Some(bore.as_slice())),
        symmetry: Symmetry::None,
        stable_poses: vec![
            pose("face down", [0.0, 0.0, -1.0]),
            pose("other face down", [0.0, 0.0, 1.0]),
        ],
        format: FileFormat::AsciiPly,
        units: FileUnits::Millimetres,
        held_out: false,
    }
}

/// A dowel pin, ⌀12 × 120 mm with 1 mm chamfers at both ends (binary STL,
/// m), its axis along z.
#[must_use]
pub fn pin() -> Part {
    let mm = 1e-3;
    let n = 48;
    // Side facets face (j + ½) · 2π / n: a facet normal at angle π / n.
    let angles = uniform_angles(n);
    let profile = [
        (5.0 * mm, 0.0),
        (6.0 * mm, 1.0 * mm),
        (6.0 * mm, 119.0 * mm),
        (5.0 * mm, 120.0 * mm),
    ];
    let levels: Vec<Vec<[f64; 3]>> = profile
        .iter()
        .map(|&(r, z)| angles.iter().map(|&t| polar(t, r, z)).collect())
        .collect();
    let (s, c) = (PI / n as f64).sin_cos();
    Part {
        name: "pin",
        mesh: stacked(&levels, None),
        symmetry: Symmetry::Continuous { axis: Vector3::z() },
        stable_poses: vec![
            pose("lying", [c, s, 0.0]),
            pose("standing on an end", [0.0, 0.0, -1.0]),
        ],
        format: FileFormat::BinaryStl,
        units: FileUnits::Metres,
        held_out: false,
    }
}

/// A 90° pipe elbow, ⌀20 / ⌀14 mm tube on a 22 mm bend radius, with
/// straight legs of 10 and 22 mm (ASCII STL, m). The bend's centre is the
/// origin; the tube's centre line lies in the z = 0 plane.
#[must_use]
pub fn elbow() -> Part {
    let mm = 1e-3;
    let (bend, outer, inner) = (22.0 * mm, 10.0 * mm, 7.0 * mm);
    let (leg1, leg2) = (10.0 * mm, 22.0 * mm);
    // The centre line as (point, in-plane normal) stations; the binormal
    // is z throughout.
    let mut stations: Vec<(Vector3<f64>, Vector3<f64>)> =
        vec![(Vector3::new(bend, -leg1, 0.0), Vector3::x())];
    let arc = 18;
    for k in 0..=arc {
        let phi = 0.5 * PI * k as f64 / arc as f64;
        let (s, c) = phi.sin_cos();
        stations.push((
            Vector3::new(bend * c, bend * s, 0.0),
            Vector3::new(c, s, 0.0),
        ));
    }
    stations.push((Vector3::new(-leg2, bend, 0.0), Vector3::y()));
    let n = 48;
    let ring = |(c, nrm): &(Vector3<f64>, Vector3<f64>), r: f64| -> Vec<[f64; 3]> {
        (0..n)
            .map(|j| {
                let (s, co) = (TAU * j as f64 / n as f64).sin_cos();
                let p = c + nrm * (r * co) + Vector3::z() * (r * s);
                [p.x, p.y, p.z]
            })
            .collect()
    };
    let outer_rings: Vec<_> = stations.iter().map(|s| ring(s, outer)).collect();
    let inner_rings: Vec<_> = stations.iter().map(|s| ring(s, inner)).collect();
    let mut b = MeshBuilder::default();
    for k in 0..stations.len() - 1 {
        for j in 0..n {
            let m = (j + 1) % n;
            let (o0, o1) = (&outer_rings[k], &outer_rings[k + 1]);
            let (i0, i1) = (&inner_rings[k], &inner_rings[k + 1]);
            b.quad(o0[j], o1[j], o1[m], o0[m]);
            b.quad(i0[j], i0[m], i1[m], i1[j]);
        }
    }
    let last = stations.len() - 1;
    for j in 0..n {
        let m = (j + 1) % n;
        let (o, i) = (&outer_rings[0], &inner_rings[0]);
        b.quad(o[j], o[m], i[m], i[j]);
        let (o, i) = (&outer_rings[last], &inner_rings[last]);
        b.quad(o[m], o[j], i[j], i[m]);
    }
    let mesh = oriented(b.build());
    Part {
        name: "elbow",
        mesh,
        symmetry: Symmetry::None,
        stable_poses: vec![
            pose("lying", [0.0, 0.0, -1.0]),
            pose("lying, turned over", [0.0, 0.0, 1.0]),
        ],
        format: FileFormat::AsciiStl,
        units: FileUnits::Metres,
        held_out: false,
    }
}

/// A spur gear: 16 trapezoidal teeth, tip radius 30 mm, root radius
/// 25.5 mm, 10 mm thick, a ⌀12 mm bore (binary STL, mm).
#[must_use]
pub fn gear() -> Part {
    let mm = 1e-3;
    let (teeth, tip, root, thick, bore_r) = (16, 30.0 * mm, 25.5 * mm, 10.0 * mm, 6.0 * mm);
    let per = 12;
    let angles = uniform_angles(teeth * per);
    // Within one tooth pitch (12 steps): root 0–2, flank 3–4, tip 5–7,
    // flank 8–9, root 10–11.
    let radius = |k: usize| match k % per {
        0..=2 | 10 | 11 => root,
        3 | 9 => root + (tip - root) / 3.0,
        4 | 8 => root + 2.0 * (tip - root) / 3.0,
        _ => tip,
    };
    let levels: Vec<Vec<[f64; 3]>> = [0.0, thick]
        .iter()
        .map(|&z| {
            angles
                .iter()
                .enumerate()
                .map(|(k, &t)| polar(t, radius(k), z))
                .collect()
        })
        .collect();
    let bore: Vec<Vec<[f64; 3]>> = [0.0, thick]
        .iter()
        .map(|&z| angles.iter().map(|&t| polar(t, bore_r, z)).collect())
        .collect();
    Part {
        name: "gear",
        mesh: stacked(&levels, Some(bore.as_slice())),
        symmetry: Symmetry::Discrete {
            axis: Vector3::z(),
            order: teeth as u32,
        },
        stable_poses: vec![
            pose("face down", [0.0, 0.0, -1.0]),
            pose("other face down", [0.0, 0.0, 1.0]),
        ],
        format: FileFormat::BinaryStl,
        units: FileUnits::Millimetres,
        held_out: false,
    }
}

/// A housing: a 150 × 100 × 8 mm flange under a 120 × 70 × 50 mm body with
/// a ⌀40 × 10 mm boss on top (binary STL, mm), D ≈ 181 mm.
#[must_use]
pub fn housing() -> Part {
    let mm = 1e-3;
    let (fx, fy, fz) = (75.0 * mm, 50.0 * mm, 8.0 * mm);
    let (bx, by, bz) = (60.0 * mm, 35.0 * mm, 58.0 * mm);
    let (boss_r, top) = (20.0 * mm, 68.0 * mm);
    let mut angles = uniform_angles(96);
    for (x, y) in [(fx, fy), (bx, by)] {
        for (sx, sy) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)] {
            angles.push(f64::atan2(sy * y, sx * x));
        }
    }
    let angles = sorted_angles(angles);
    let rect = |a: f64, b: f64| {
        move |t: f64| {
            let (s, c) = t.sin_cos();
            let rx = if c.abs() < 1e-12 {
                f64::INFINITY
            } else {
                a / c.abs()
            };
            let ry = if s.abs() < 1e-12 {
                f64::INFINITY
            } else {
                b / s.abs()
            };
            rx.min(ry)
        }
    };
    let (flange, body) = (rect(fx, fy), rect(bx, by));
    let ring = |z: f64, r: &dyn Fn(f64) -> f64| -> Vec<[f64; 3]> {
        angles.iter().map(|&t| polar(t, r(t), z)).collect()
    };
    let levels = vec![
        ring(0.0, &flange),
        ring(fz, &flange),
        ring(fz, &body),
        ring(bz, &body),
        ring(bz, &|_: f64| boss_r),
        ring(top, &|_: f64| boss_r),
    ];
    // The long side rests on the flange's top edge and the body's top edge.
    let side = |rise: f64| [-(bz - fz), 0.0, rise];
    let long = side(fy - by);
    Part {
        name: "housing",
        mesh: stacked(&levels, None),
        symmetry: Symmetry::Discrete {
            axis: Vector3::z(),
            order: 2,
        },
        stable_poses: vec![
            pose("flange down", [0.0, 0.0, -1.0]),
            pose("on its boss", [0.0, 0.0, 1.0]),
            pose("on a long side", [0.0, long[0], long[2]]),
            pose("on a short side", side(fx - bx)),
        ],
        format: FileFormat::BinaryStl,
        units: FileUnits::Millimetres,
        held_out: false,
    }
}

/// A five-lobed star knob, ⌀36 mm lobes 14 mm high under a ⌀14 × 16 mm
/// stem (ASCII STL, mm). Held out of all tuning.
#[must_use]
pub fn knob() -> Part {
    let mm = 1e-3;
    let angles = uniform_angles(120);
    let lobes = |t: f64| (14.0 + 4.0 * (5.0 * t).cos()) * mm;
    let stem = |_: f64| 7.0 * mm;
    let ring = |z: f64, r: &dyn Fn(f64) -> f64| -> Vec<[f64; 3]> {
        angles.iter().map(|&t| polar(t, r(t), z)).collect()
    };
    let levels = vec![
        ring(0.0, &lobes),
        ring(14.0 * mm, &lobes),
        ring(14.0 * mm, &stem),
        ring(30.0 * mm, &stem),
    ];
    Part {
        name: "knob",
        mesh: stacked(&levels, None),
        symmetry: Symmetry::Discrete {
            axis: Vector3::z(),
            order: 5,
        },
        stable_poses: vec![
            pose("lobes down", [0.0, 0.0, -1.0]),
            pose("on its stem", [0.0, 0.0, 1.0]),
        ],
        format: FileFormat::AsciiStl,
        units: FileUnits::Millimetres,
        held_out: true,
    }
}

/// An M12 flat washer, ⌀24 / ⌀13 × 2.5 mm (ASCII PLY, mm): one plane from
/// above, with an axis of symmetry. Held out of all tuning; added after the
/// flat tops, which leave symmetric parts out.
#[must_use]
pub fn washer() -> Part {
    let mm = 1e-3;
    let angles = uniform_angles(96);
    let ring =
        |z: f64, r: f64| -> Vec<[f64; 3]> { angles.iter().map(|&t| polar(t, r, z)).collect() };
    let levels = vec![ring(0.0, 12.0 * mm), ring(2.5 * mm, 12.0 * mm)];
    let bore = vec![ring(0.0, 6.5 * mm), ring(2.5 * mm, 6.5 * mm)];
    Part {
        name: "washer",
        mesh: stacked(&levels, Some(bore.as_slice())),
        symmetry: Symmetry::Continuous { axis: Vector3::z() },
        stable_poses: vec![
            pose("face down", [0.0, 0.0, -1.0]),
            pose("other face down", [0.0, 0.0, 1.0]),
        ],
        format: FileFormat::AsciiPly,
        units: FileUnits::Millimetres,
        held_out: true,
    }
}

/// A wedge: a right triangle with legs of 60 and 30 mm, extruded 20 mm
/// (binary STL, m), the origin at the triangle's centroid. No symmetry,
/// flat faces only. Held out of all tuning; added after the flat tops.
#[must_use]
pub fn wedge() -> Part {
    let mm = 1e-3;
    let corners: [[f64; 2]; 3] = [
        [-20.0 * mm, -10.0 * mm],
        [40.0 * mm, -10.0 * mm],
        [-20.0 * mm, 20.0 * mm],
    ];
    // Each edge as (outward unit normal, offset): the polygon is
    // n · p ≤ h for every edge.
    let edges: Vec<([f64; 2], f64)> = (0..3)
        .map(|k| {
            let (a, b) = (corners[k], corners[(k + 1) % 3]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = dx.hypot(dy);
            let n = [dy / len, -dx / len];
            (n, n[0] * a[0] + n[1] * a[1])
        })
        .collect();
    let radius = |t: f64| {
        let (s, c) = t.sin_cos();
        edges
            .iter()
            .filter_map(|(n, h)| {
                let along = n[0] * c + n[1] * s;
                (along > 1e-12).then(|| h / along)
            })
            .fold(f64::INFINITY, f64::min)
    };
    let mut angles = uniform_angles(96);
    angles.extend(corners.iter().map(|c| f64::atan2(c[1], c[0])));
    let angles = sorted_angles(angles);
    let levels: Vec<Vec<[f64; 3]>> = [0.0, 20.0 * mm]
        .iter()
        .map(|&z| angles.iter().map(|&t| polar(t, radius(t), z)).collect())
        .collect();
    let side = |k: usize| {
        let (n, _) = edges[k];
        [n[0], n[1], 0.0]
    };
    Part {
        name: "wedge",
        mesh: stacked(&levels, None),
        symmetry: Symmetry::None,
        stable_poses: vec![
            pose("triangle down", [0.0, 0.0, -1.0]),
            pose("other triangle down", [0.0, 0.0, 1.0]),
            pose("on the long leg", side(0)),
            pose("on the slope", side(1)),
            pose("on the short leg", side(2)),
        ],
        format: FileFormat::BinaryStl,
        units: FileUnits::Metres,
        held_out: true,
    }
}

fn polar(t: f64, r: f64, z: f64) -> [f64; 3] {
    let (s, c) = t.sin_cos();
    [r * c, r * s, z]
}

fn uniform_angles(n: usize) -> Vec<f64> {
    (0..n).map(|j| TAU * j as f64 / n as f64).collect()
}

/// Angles in [0, 2π), sorted, without near-duplicates.
fn sorted_angles(angles: Vec<f64>) -> Vec<f64> {
    let mut a: Vec<f64> = angles.into_iter().map(|t| t.rem_euclid(TAU)).collect();
    a.sort_by(f64::total_cmp);
    a.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
    a
}

/// A solid of stacked loops about z: `levels[i]` are loops of the same
/// length, star-shaped about the z axis and counter-clockwise seen from +z,
/// at non-decreasing heights. Consecutive loops at different heights are
/// joined by a wall; at the same height by a step face (up when the upper
/// loop is inside the lower one, down when outside). With `bore` (two loops,
/// at the first and the last level's heights, inside every level) the solid
/// has a through hole; without, fans close the bottom and the top.
fn stacked(levels: &[Vec<[f64; 3]>], bore: Option<&[Vec<[f64; 3]>]>) -> Mesh {
    let mut b = MeshBuilder::default();
    for pair in levels.windows(2) {
        let (lo, hi) = (&pair[0], &pair[1]);
        if (lo[0][2] - hi[0][2]).abs() > 1e-12 {
            wall(&mut b, lo, hi, true);
        } else {
            let r2 = |p: &[f64; 3]| p[0] * p[0] + p[1] * p[1];
            if r2(&hi[0]) <= r2(&lo[0]) {
                annulus(&mut b, lo, hi, true);
            } else {
                annulus(&mut b, hi, lo, false);
            }
        }
    }
    let (first, last) = (&levels[0], &levels[levels.len() - 1]);
    match bore {
        Some(bore) => {
            let (bottom, top) = (&bore[0], &bore[bore.len() - 1]);
            wall(&mut b, bottom, top, false);
            annulus(&mut b, first, bottom, false);
            annulus(&mut b, last, top, true);
        }
        None => {
            fan(&mut b, [0.0, 0.0, first[0][2]], first, false);
            fan(&mut b, [0.0, 0.0, last[0][2]], last, true);
        }
    }
    b.build()
}

/// The mesh with its triangles turned over when its signed volume is
/// negative (a consistently wound mesh built inside out).
fn oriented(mut mesh: Mesh) -> Mesh {
    if mesh.signed_volume() < 0.0 {
        for t in &mut mesh.indices {
            t.swap(1, 2);
        }
    }
    mesh
}

/// The largest distance between two vertices (m): over the convex hull's
/// vertices, which hold every farthest pair.
#[must_use]
pub fn max_vertex_distance(mesh: &Mesh) -> f64 {
    let (hull, _) = parry3d::transformation::convex_hull(&mesh.vertices);
    let pts: Vec<Point3<f64>> = hull.iter().map(|p| p.cast::<f64>()).collect();
    let mut best = 0.0_f64;
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            best = best.max((a - b).norm_squared());
        }
    }
    best.sqrt()
}

/// The centre of mass of the closed mesh's solid (uniform density):
/// Σ Vₜ (a + b + c) / 4 ÷ Σ Vₜ over the tetrahedra (0, a, b, c).
#[must_use]
pub fn centre_of_mass(mesh: &Mesh) -> Point3<f64> {
    let (mut volume, mut moment) = (0.0, Vector3::zeros());
    for &[a, b, c] in &mesh.indices {
        let [a, b, c] = [a, b, c].map(|i| mesh.vertices[i as usize].coords.cast::<f64>());
        let v = a.dot(&b.cross(&c)) / 6.0;
        volume += v;
        moment += (a + b + c) * (v / 4.0);
    }
    Point3::from(moment / volume)
}

/// Binary STL with coordinates multiplied by `scale` (file units per metre).
fn binary_stl(mesh: &Mesh, scale: f64) -> Vec<u8> {
    let mut scaled = mesh.clone();
    for v in &mut scaled.vertices {
        *v = (v.cast::<f64>() * scale).cast::<f32>();
    }
    scaled.to_stl_bytes()
}

/// ASCII STL (`solid … endsolid`), coordinates in file units.
fn ascii_stl(mesh: &Mesh, scale: f64, name: &str) -> Vec<u8> {
    let mut s = format!("solid {name}\n");
    for (tri, n) in mesh.indices.iter().zip(mesh.face_normals()) {
        let _ = writeln!(s, "  facet normal {:e} {:e} {:e}", n.x, n.y, n.z);
        s.push_str("    outer loop\n");
        for &i in tri {
            let v = mesh.vertices[i as usize].cast::<f64>() * scale;
            let _ = writeln!(s, "      vertex {:e} {:e} {:e}", v.x, v.y, v.z);
        }
        s.push_str("    endloop\n  endfacet\n");
    }
    let _ = writeln!(s, "endsolid {name}");
    s.into_bytes()
}

/// ASCII PLY with float vertices and `uchar int` face lists.
fn ascii_ply(mesh: &Mesh, scale: f64) -> Vec<u8> {
    let mut s = format!(
        "ply\nformat ascii 1.0\ncomment locus sim-harness corpus\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.indices.len()
    );
    for v in &mesh.vertices {
        let v = v.cast::<f64>() * scale;
        let _ = writeln!(s, "{:e} {:e} {:e}", v.x, v.y, v.z);
    }
    for t in &mesh.indices {
        let _ = writeln!(s, "3 {} {} {}", t[0], t[1], t[2]);
    }
    s.into_bytes()
}

/// Whether `p` is inside (or within `tol` of) the convex hull of `pts`
/// (2-D; a hull of one or two points is a point or a segment).
#[must_use]
pub fn in_support_polygon(pts: &[Point2<f64>], p: Point2<f64>, tol: f64) -> bool {
    let hull = convex_hull_2d(pts);
    match hull.len() {
        0 => false,
        1 => (hull[0] - p).norm() <= tol,
        2 => segment_distance(hull[0], hull[1], p) <= tol,
        n => (0..n).all(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % n]);
            let e = b - a;
            let cross = e.x * (p.y - a.y) - e.y * (p.x - a.x);
            cross >= -tol * e.norm()
        }),
    }
}

fn segment_distance(a: Point2<f64>, b: Point2<f64>, p: Point2<f64>) -> f64 {
    let e = b - a;
    let t = ((p - a).dot(&e) / e.norm_squared().max(1e-30)).clamp(0.0, 1.0);
    (a + e * t - p).norm()
}

/// Andrew's monotone chain, counter-clockwise.
fn convex_hull_2d(pts: &[Point2<f64>]) -> Vec<Point2<f64>> {
    let mut p: Vec<Point2<f64>> = pts.to_vec();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup_by(|a, b| (*a - *b).norm() < 1e-12);
    if p.len() < 3 {
        return p;
    }
    let cross = |o: Point2<f64>, a: Point2<f64>, b: Point2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Point2<f64>>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// Whether a stable pose rests: with the mesh turned by the pose, the
/// vertices within `tol` (m) of the lowest form a support polygon that
/// holds the centre of mass's projection.
#[must_use]
pub fn rests(part: &Part, pose: &StablePose, tol: f64) -> bool {
    let r = pose.rotation();
    let pts: Vec<Point3<f64>> = part
        .mesh
        .vertices
        .iter()
        .map(|v| r * v.cast::<f64>())
        .collect();
    let lowest = pts.iter().map(|p| p.z).fold(f64::INFINITY, f64::min);
    let support: Vec<Point2<f64>> = pts
        .iter()
        .filter(|p| p.z <= lowest + tol)
        .map(|p| Point2::new(p.x, p.y))
        .collect();
    let com = r * part.centre_of_mass();
    in_support_polygon(&support, Point2::new(com.x, com.y), 1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_part_is_closed_outward_and_watertight() {
        for part in corpus() {
            let m = &part.mesh;
            assert!(m.is_closed(), "{} is not closed", part.name);
            assert!(m.signed_volume() > 0.0, "{} faces inwards", part.name);
            assert!(m.to_trimesh().is_ok(), "{}: parry rejects it", part.name);
        }
    }

    #[test]
    fn diameters_span_20_to_200_mm_and_are_as_documented() {
        let expect = [
            ("rotorcap", 99.0),
            ("bracket", 86.2),
            ("nut", 21.2),
            ("plate", 61.7),
            ("pin", 120.4),
            ("elbow", 71.0),
            ("gear", 60.8),
            ("housing", 180.5),
            ("knob", 40.0),
            ("washer", 24.0),
            ("wedge", 72.0),
        ];
        for (name, d_mm) in expect {
            let part = by_name(name).expect("a corpus part");
            let d = part.diameter() * 1e3;
            assert!(
                (d - d_mm).abs() < 0.06 * d_mm,
                "{name}: D = {d:.1} mm, documented {d_mm}"
            );
        }
        assert_eq!(corpus().iter().filter(|p| p.held_out).count(), 3);
    }

    #[test]
    fn every_declared_stable_pose_rests_and_an_unstable_one_does_not() {
        for part in corpus() {
            assert!(!part.stable_poses.is_empty(), "{}", part.name);
            let tol = 1e-3 * part.diameter();
            for pose in &part.stable_poses {
                assert!(
                    rests(&part, pose, tol),
                    "{}: {} does not rest",
                    part.name,
                    pose.name
                );
            }
        }
        // The rotorcap on its boss tips over; the pin on a tilted axis too.
        let cap = rotorcap();
        assert!(!rests(&cap, &pose("boss down", [0.0, 0.0, 1.0]), 1e-4));
        let pin = pin();
        assert!(!rests(&pin, &pose("tilted", [0.3, 0.0, -1.0]), 1e-4));
    }

    #[test]
    fn the_files_parse_through_the_servers_parser_in_their_units() {
        for part in corpus() {
            let units = match part.units {
                FileUnits::Metres => Units::Metres,
                FileUnits::Millimetres => Units::Millimetres,
            };
            let bytes = part.file_bytes();
            let mesh = parse(&bytes, MeshFormat::Detect, units)
                .unwrap_or_else(|e| panic!("{}: {e}", part.name));
            assert_eq!(
                mesh.triangles.len(),
                part.mesh.indices.len(),
                "{}",
                part.name
            );
            let (lo, hi) = mesh.bounding_box().expect("vertices");
            let extent = (hi - lo).norm() as f64;
            let (mlo, mhi) = bbox(&part.mesh);
            assert!(
                (extent - (mhi - mlo).norm()).abs() < 1e-5,
                "{}: the file's extent {extent} m is not the mesh's",
                part.name
            );
        }
        let formats: Vec<FileFormat> = corpus().iter().map(|p| p.format).collect();
        for f in [
            FileFormat::BinaryStl,
            FileFormat::AsciiStl,
            FileFormat::AsciiPly,
        ] {
            assert!(formats.contains(&f), "{f:?} is in the corpus");
        }
    }

    fn bbox(m: &Mesh) -> (Vector3<f64>, Vector3<f64>) {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for v in &m.vertices {
            let v = v.coords.cast::<f64>();
            lo = lo.inf(&v);
            hi = hi.sup(&v);
        }
        (lo, hi)
    }

    #[test]
    fn the_nut_has_its_hole_and_the_plate_is_mostly_one_plane() {
        let nut = nut();
        let shape = nut.mesh.to_trimesh().expect("a trimesh");
        use parry3d::query::PointQuery;
        let id = parry3d::math::Isometry::identity();
        assert!(!shape.contains_point(&id, &Point3::new(0.0, 0.0, 0.004)));
        assert!(shape.contains_point(&id, &Point3::new(0.007, 0.0, 0.004)));
        let plate = plate();
        let area = plate.mesh.area();
        let faces: f64 = plate
            .mesh
            .indices
            .iter()
            .zip(plate.mesh.face_normals())
            .filter(|(_, n)| n.z.abs() > 0.99)
            .map(|(&[a, b, c], _)| {
                let [a, b, c] =
                    [a, b, c].map(|i| plate.mesh.vertices[i as usize].coords.cast::<f64>());
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum();
        assert!(faces > 0.8 * area, "{faces} of {area}");
    }
}
