//! The rotorcap of paper Section V as a procedural CAD mesh, and the
//! look-alike distractors.
//!
//! Object frame: origin at the centre of the bottom face, z up along the
//! symmetry axis, metres. The part is rotationally symmetric about z but for
//! the off-centre boss, which sits on +x: the yaw is observable only from it.
//!
//! ```text
//!            boss ⌀20, centre at x = 22 mm
//!              ┌──┐               z = 40 mm
//!    ┌─────────┘  └─────┐  ┌──┐   z = 32 mm  body ⌀80, bore ⌀16
//!    │                  │  │  │
//! ┌──┘  4 bolt holes ⌀5 └──┘  └──┐ z = 8 mm   flange ⌀96
//! └──────────────────────────────┘ z = 0
//! ```

use std::f64::consts::TAU;
use std::time::Instant;

use anyhow::Context;
use locus_server::locate::{ModelParams, PreparedModel, Prior};
use locus_server::mesh::{MeshFormat, Units, parse};
use locus_server::model_registry::predict;
use locus_server::segment_and_locate::resting_axes;

use crate::mesh::{Mesh, MeshBuilder, cylinder_mesh, wall};

/// Flange radius (m): the part's footprint.
pub const FLANGE_RADIUS: f64 = 0.048;
/// Flange thickness (m).
pub const FLANGE_HEIGHT: f64 = 0.008;
/// Body radius (m).
pub const BODY_RADIUS: f64 = 0.040;
/// Height of the body's top face (m).
pub const BODY_TOP: f64 = 0.032;
/// Central bore radius (m), through the flange and body.
pub const BORE_RADIUS: f64 = 0.008;
/// Boss radius (m).
pub const BOSS_RADIUS: f64 = 0.010;
/// Distance of the boss axis from the symmetry axis (m), along +x.
pub const BOSS_OFFSET: f64 = 0.022;
/// Height of the boss's top face (m): the part's total height.
pub const HEIGHT: f64 = 0.040;
/// Bolt hole radius (m).
pub const BOLT_HOLE_RADIUS: f64 = 0.0025;
/// Radius of the bolt circle (m): halfway across the flange's rim.
pub const BOLT_CIRCLE_RADIUS: f64 = 0.044;
/// Number of bolt holes, at 45°, 135°, 225° and 315°.
pub const BOLT_HOLES: usize = 4;

/// Angular segments of the revolved surfaces (3° each).
const SEGMENTS: usize = 120;

/// The rotorcap's analytic volume (m³), for checking the mesh.
#[must_use]
pub fn analytic_volume() -> f64 {
    let disc = |r: f64, h: f64| std::f64::consts::PI * r * r * h;
    disc(FLANGE_RADIUS, FLANGE_HEIGHT)
        + disc(BODY_RADIUS, BODY_TOP - FLANGE_HEIGHT)
        + disc(BOSS_RADIUS, HEIGHT - BODY_TOP)
        - disc(BORE_RADIUS, BODY_TOP)
        - BOLT_HOLES as f64 * disc(BOLT_HOLE_RADIUS, FLANGE_HEIGHT)
}

/// The rotorcap mesh: closed, outward-facing, about 7 000 triangles.
#[must_use]
pub fn rotorcap_mesh() -> Mesh {
    let mut b = MeshBuilder::default();
    let n = SEGMENTS as i64;
    let bolt_blocks = |ring0: usize, ring1: usize| -> Vec<Block> {
        (0..BOLT_HOLES as i64)
            .map(|h| {
                let j = n / 8 + h * n / BOLT_HOLES as i64;
                let (s, c) = (TAU * j as f64 / n as f64).sin_cos();
                Block {
                    rings: (ring0, ring1),
                    nodes: (j - 2, j + 2),
                    centre: [BOLT_CIRCLE_RADIUS * c, BOLT_CIRCLE_RADIUS * s],
                    radius: BOLT_HOLE_RADIUS,
                }
            })
            .collect()
    };
    let rim = [0.040, 0.042, 0.044, 0.046, 0.048];

    // Bottom face, z = 0, facing down: bore to flange rim, with the bolt holes.
    let mut bottom_rings = vec![BORE_RADIUS];
    bottom_rings.extend_from_slice(&rim);
    let bottom_holes = polar_face(&mut b, &bottom_rings, 0.0, false, &bolt_blocks(1, 5));

    // Flange top, z = 8 mm, facing up: body to rim, with the same holes.
    let flange_holes = polar_face(&mut b, &rim, FLANGE_HEIGHT, true, &bolt_blocks(0, 4));
    for (lo, hi) in bottom_holes.iter().zip(&flange_holes) {
        wall(&mut b, lo, hi, false);
    }

    // Body top, z = 32 mm, facing up: bore to body, 2 mm rings, with the boss.
    let mut top_rings: Vec<f64> = (0..16)
        .map(|i| BORE_RADIUS + 0.002 * f64::from(i))
        .collect();
    top_rings.push(BODY_RADIUS); // exactly the body wall's radius, so they share vertices
    let boss = Block {
        rings: (1, 13),   // r from 10 mm to 34 mm
        nodes: (-11, 11), // ±33°
        centre: [BOSS_OFFSET, 0.0],
        radius: BOSS_RADIUS,
    };
    let boss_foot = polar_face(&mut b, &top_rings, BODY_TOP, true, &[boss]);
    let boss_foot = &boss_foot[0];
    let boss_top: Vec<[f64; 3]> = boss_foot.iter().map(|p| [p[0], p[1], HEIGHT]).collect();
    wall(&mut b, boss_foot, &boss_top, true);
    crate::mesh::fan(&mut b, [BOSS_OFFSET, 0.0, HEIGHT], &boss_top, true);

    // Revolved walls: flange rim, body, bore.
    let ring = |r: f64, z: f64| polar_ring(r, z);
    wall(
        &mut b,
        &ring(FLANGE_RADIUS, 0.0),
        &ring(FLANGE_RADIUS, FLANGE_HEIGHT),
        true,
    );
    wall(
        &mut b,
        &ring(BODY_RADIUS, FLANGE_HEIGHT),
        &ring(BODY_RADIUS, BODY_TOP),
        true,
    );
    wall(
        &mut b,
        &ring(BORE_RADIUS, 0.0),
        &ring(BORE_RADIUS, BODY_TOP),
        false,
    );
    b.build()
}

/// The rotorcap as RegisterModel registers it, and the prior the service
/// searches a full scene for it with.
pub struct RegisteredRotorcap {
    /// Prepared with the default parameters from its STL file (metres).
    pub model: PreparedModel,
    /// The resting axes of the stable poses predicted from the CAD.
    pub full_prior: Prior,
    /// The wall time of preparing the model and predicting its stable
    /// poses (ms).
    pub registered_ms: f64,
}

/// [`rotorcap_mesh`] registered as RegisterModel registers it.
///
/// # Errors
/// If the STL does not parse or the model cannot be prepared.
pub fn registered_rotorcap() -> anyhow::Result<RegisteredRotorcap> {
    let mesh = parse(
        &rotorcap_mesh().to_stl_bytes(),
        MeshFormat::Stl,
        Units::Metres,
    )?;
    let t = Instant::now();
    let model = PreparedModel::prepare(&mesh.vertices, &mesh.triangles, &ModelParams::default())
        .context("preparing the rotorcap")?;
    let (predicted, _) = predict(&mesh, &model);
    let full_prior = Prior {
        resting: resting_axes(&predicted),
        ..Prior::NONE
    };
    Ok(RegisteredRotorcap {
        model,
        full_prior,
        registered_ms: t.elapsed().as_secs_f64() * 1e3,
    })
}

/// The plain-cylinder look-alike: the rotorcap's body size (⌀80 mm, 40 mm
/// tall), no flange, no boss, no holes. Same object frame.
#[must_use]
pub fn plain_cylinder_mesh() -> Mesh {
    cylinder_mesh(BODY_RADIUS, HEIGHT, SEGMENTS)
}

/// A rectangular block of cells in a polar grid, replaced by a circular hole
/// (or the footprint of a boss) about `centre`.
struct Block {
    /// Ring indices `(i0, i1)`, i0 < i1: the block spans radii[i0]..radii[i1].
    rings: (usize, usize),
    /// Angular node indices `(j0, j1)`, j0 < j1, taken modulo the segments.
    nodes: (i64, i64),
    /// Hole centre (m), xy.
    centre: [f64; 2],
    /// Hole radius (m).
    radius: f64,
}

/// A node of the polar grid: radius `r`, angular node `j`, height `z`.
/// Every face computes a shared node through this one function, so shared
/// vertices are bit-identical and merge.
fn node(r: f64, j: i64, z: f64) -> [f64; 3] {
    let j = j.rem_euclid(SEGMENTS as i64);
    let (s, c) = (TAU * j as f64 / SEGMENTS as f64).sin_cos();
    [r * c, r * s, z]
}

fn polar_ring(r: f64, z: f64) -> Vec<[f64; 3]> {
    (0..SEGMENTS as i64).map(|j| node(r, j, z)).collect()
}

/// A planar polar-grid face at height `z` between `radii[0]` and the last
/// radius, facing +z when `up`; each block becomes a hole whose loop
/// (counter-clockwise seen from +z) is returned, in block order.
///
/// The block's perimeter nodes are joined to as many points on the hole's
/// circle, each in the direction of its node from the centre: the block is
/// star-shaped about the centre, so the strip never folds.
fn polar_face(
    b: &mut MeshBuilder,
    radii: &[f64],
    z: f64,
    up: bool,
    blocks: &[Block],
) -> Vec<Vec<[f64; 3]>> {
    let n = SEGMENTS as i64;
    let in_block = |i: usize, j: i64| {
        blocks.iter().any(|bl| {
            (bl.rings.0..bl.rings.1).contains(&i)
                && (j - bl.nodes.0).rem_euclid(n) < bl.nodes.1 - bl.nodes.0
        })
    };
    for i in 0..radii.len() - 1 {
        for j in 0..n {
            if in_block(i, j) {
                continue;
            }
            let p = [
                node(radii[i], j, z),
                node(radii[i + 1], j, z),
                node(radii[i + 1], j + 1, z),
                node(radii[i], j + 1, z),
            ];
            if up {
                b.quad(p[0], p[1], p[2], p[3]);
            } else {
                b.quad(p[3], p[2], p[1], p[0]);
            }
        }
    }
    blocks
        .iter()
        .map(|bl| {
            let ((i0, i1), (j0, j1)) = (bl.rings, bl.nodes);
            // Counter-clockwise seen from +z: out along j0, round at i1,
            // back in along j1, round at i0.
            let mut perimeter = Vec::new();
            perimeter.extend((i0..i1).map(|i| node(radii[i], j0, z)));
            perimeter.extend((j0..j1).map(|j| node(radii[i1], j, z)));
            perimeter.extend((i0 + 1..=i1).rev().map(|i| node(radii[i], j1, z)));
            perimeter.extend((j0 + 1..=j1).rev().map(|j| node(radii[i0], j, z)));
            let hole: Vec<[f64; 3]> = perimeter
                .iter()
                .map(|p| {
                    let (dx, dy) = (p[0] - bl.centre[0], p[1] - bl.centre[1]);
                    let k = bl.radius / dx.hypot(dy);
                    [bl.centre[0] + k * dx, bl.centre[1] + k * dy, z]
                })
                .collect();
            crate::mesh::annulus(b, &perimeter, &hole, up);
            hole
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotorcap_is_closed_and_outward_with_the_analytic_volume() {
        let m = rotorcap_mesh();
        assert!(m.is_closed(), "every edge shared by exactly two triangles");
        let v = m.signed_volume();
        let expected = analytic_volume();
        assert!(v > 0.0, "outward-facing");
        assert!(
            (v - expected).abs() < 0.02 * expected,
            "volume {v} vs {expected}"
        );
        assert!(m.to_trimesh().is_ok());
    }

    #[test]
    fn rotorcap_has_the_drawn_extent_and_no_degenerate_faces() {
        let m = rotorcap_mesh();
        let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
        for v in &m.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        let close = |a: f32, b: f64| (f64::from(a) - b).abs() < 1e-6;
        assert!(close(lo[0], -FLANGE_RADIUS) && close(hi[0], FLANGE_RADIUS));
        assert!(close(lo[2], 0.0) && close(hi[2], HEIGHT));
        assert!(
            m.face_normals()
                .iter()
                .all(|n| (n.norm() - 1.0).abs() < 1e-4)
        );
    }

    #[test]
    fn boss_breaks_the_symmetry_on_plus_x() {
        // The only vertices above the body's top face belong to the boss.
        let m = rotorcap_mesh();
        let above: Vec<_> = m
            .vertices
            .iter()
            .filter(|v| f64::from(v.z) > BODY_TOP + 1e-6)
            .collect();
        assert!(!above.is_empty());
        for v in above {
            let d = (f64::from(v.x) - BOSS_OFFSET).hypot(f64::from(v.y));
            assert!(d < BOSS_RADIUS + 1e-6);
        }
    }

    #[test]
    fn the_trimesh_tells_material_from_holes() {
        use parry3d::math::Point;
        use parry3d::query::PointQuery;
        let t = rotorcap_mesh().to_trimesh().expect("a closed mesh");
        let inside = |x: f64, y: f64, z: f64| {
            t.contains_local_point(&Point::new(x as f32, y as f32, z as f32))
        };
        let d = std::f64::consts::FRAC_1_SQRT_2 * BOLT_CIRCLE_RADIUS;
        assert!(inside(0.03, 0.0, 0.02), "body");
        assert!(inside(-0.044, 0.0, 0.004), "flange");
        assert!(inside(BOSS_OFFSET, 0.0, 0.036), "boss");
        assert!(!inside(0.0, 0.0, 0.02), "bore");
        assert!(!inside(d, d, 0.004), "bolt hole");
        assert!(!inside(-BOSS_OFFSET, 0.0, 0.036), "no boss on -x");
        assert!(!inside(0.044, 0.0, 0.02), "above the flange");
    }

    #[test]
    fn plain_cylinder_is_closed() {
        let m = plain_cylinder_mesh();
        assert!(m.is_closed());
        assert!(m.signed_volume() > 0.0);
    }
}
