//! Synthetic fixtures: a procedural rotorcap-like mesh, a plain cylinder, a
//! table, and a ray-cast depth camera with 1 mm noise.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use super::*;

type Mesh = (Vec<Point3<f32>>, Vec<[u32; 3]>);

/// A surface of revolution about z from a (r, z) profile (metres), closed
/// where the profile touches the axis, centred at (cx, cy).
fn revolve(profile: &[(f32, f32)], cx: f32, cy: f32, segments: usize) -> Mesh {
    let mut v = Vec::new();
    let mut rings: Vec<Vec<u32>> = Vec::new();
    for &(r, z) in profile {
        if r == 0.0 {
            v.push(Point3::new(cx, cy, z));
            rings.push(vec![(v.len() - 1) as u32; segments]);
        } else {
            let ring = (0..segments)
                .map(|k| {
                    let a = k as f32 / segments as f32 * std::f32::consts::TAU;
                    v.push(Point3::new(cx + r * a.cos(), cy + r * a.sin(), z));
                    (v.len() - 1) as u32
                })
                .collect();
            rings.push(ring);
        }
    }
    let mut t = Vec::new();
    for w in rings.windows(2) {
        for k in 0..segments {
            let k1 = (k + 1) % segments;
            let (a, b, c, d) = (w[0][k], w[0][k1], w[1][k1], w[1][k]);
            if a != b {
                t.push([a, b, c]);
            }
            if c != d {
                t.push([a, c, d]);
            }
        }
    }
    (v, t)
}

fn merge(meshes: &[Mesh]) -> Mesh {
    let mut v = Vec::new();
    let mut t = Vec::new();
    for (mv, mt) in meshes {
        let base = v.len() as u32;
        v.extend_from_slice(mv);
        t.extend(mt.iter().map(|tri| tri.map(|i| i + base)));
    }
    (v, t)
}

fn transformed(mesh: &Mesh, pose: &Isometry3<f32>) -> Mesh {
    (mesh.0.iter().map(|p| pose * p).collect(), mesh.1.clone())
}

/// 80 mm body, 96 mm flange 6 mm thick, 40 mm tall, and a 20 mm boss
/// 22 mm off axis standing 8 mm above the top.
fn cap_mesh() -> Mesh {
    let body = revolve(
        &[
            (0.0, 0.0),
            (0.048, 0.0),
            (0.048, 0.006),
            (0.040, 0.006),
            (0.040, 0.040),
            (0.0, 0.040),
        ],
        0.0,
        0.0,
        72,
    );
    let boss = revolve(
        &[(0.0, 0.038), (0.010, 0.038), (0.010, 0.048), (0.0, 0.048)],
        0.022,
        0.0,
        32,
    );
    merge(&[body, boss])
}

/// A closed cylinder of radius `r` and height `h` on z = 0, axis z.
fn cylinder_mesh(r: f32, h: f32, segments: usize) -> Mesh {
    revolve(
        &[(0.0, 0.0), (r, 0.0), (r, h), (0.0, h)],
        0.0,
        0.0,
        segments,
    )
}

fn plain_cylinder_mesh() -> Mesh {
    cylinder_mesh(0.040, 0.040, 72)
}

/// An axis-aligned box from `lo` to `hi`, outward triangles.
pub(crate) fn box_mesh(lo: [f32; 3], hi: [f32; 3]) -> Mesh {
    let v: Vec<Point3<f32>> = (0..8)
        .map(|i| {
            Point3::new(
                if i & 1 == 0 { lo[0] } else { hi[0] },
                if i & 2 == 0 { lo[1] } else { hi[1] },
                if i & 4 == 0 { lo[2] } else { hi[2] },
            )
        })
        .collect();
    let t = vec![
        [4, 5, 7],
        [4, 7, 6],
        [0, 2, 3],
        [0, 3, 1],
        [0, 1, 5],
        [0, 5, 4],
        [2, 6, 7],
        [2, 7, 3],
        [0, 4, 6],
        [0, 6, 2],
        [1, 3, 7],
        [1, 7, 5],
    ];
    (v, t)
}

fn table_mesh() -> Mesh {
    box_mesh([-0.4, -0.3, -0.02], [0.4, 0.3, 0.0])
}

fn model() -> &'static PreparedModel {
    static MODEL: OnceLock<PreparedModel> = OnceLock::new();
    MODEL.get_or_init(|| {
        let (v, t) = cap_mesh();
        PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("cap prepares")
    })
}

const EYE: [f32; 3] = [0.05, -0.35, 0.75];

/// Ray casts a pinhole camera at EYE looking at the origin, 1 mm noise
/// along the ray.
fn render(mesh: &Mesh, w: usize, h: usize, seed: u64) -> Vec<[f32; 3]> {
    let tm = TriMesh::new(mesh.0.clone(), mesh.1.clone()).expect("scene mesh");
    let eye = Point3::from(EYE);
    let fwd = (Point3::origin() - eye).normalize();
    let right = fwd.cross(&Vector3::z()).normalize();
    let up = right.cross(&fwd);
    let f = (w as f32 / 2.0) / (25f32.to_radians()).tan();
    let noise = Normal::new(0.0f32, 0.001).expect("normal");
    (0..h)
        .into_par_iter()
        .flat_map_iter(|y| {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ (y as u64 * 7919));
            let mut out = Vec::with_capacity(w);
            for x in 0..w {
                let dir = (fwd * f + right * (x as f32 - w as f32 / 2.0)
                    - up * (y as f32 - h as f32 / 2.0))
                    .normalize();
                if let Some(toi) = tm.cast_local_ray(&Ray::new(eye, dir), 10.0, false) {
                    let p = eye + dir * (toi + noise.sample(&mut rng));
                    out.push([p.x, p.y, p.z]);
                }
            }
            out
        })
        .collect()
}

fn pose(x: f32, y: f32, yaw_deg: f32) -> Isometry3<f32> {
    Isometry3::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
    )
}

fn scene_with(parts: &[(Mesh, Isometry3<f32>)]) -> Vec<[f32; 3]> {
    let mut meshes = vec![table_mesh()];
    meshes.extend(parts.iter().map(|(m, p)| transformed(m, p)));
    render(&merge(&meshes), 320, 240, 7)
}

/// Matches detections to truths by ADD; returns per-truth ADD ÷ D and the
/// number of unmatched detections.
fn score(est: &Estimate, truths: &[Isometry3<f32>]) -> (Vec<f64>, usize) {
    let m = model();
    let d = m.diameter() as f64;
    let mut used = vec![false; est.detections.len()];
    let errs = truths
        .iter()
        .map(|t| {
            let t = t.cast::<f64>();
            let mut best = (f64::INFINITY, usize::MAX);
            for (i, det) in est.detections.iter().enumerate() {
                let e = add_error(m, &det.world_from_object, &t) / d;
                if e < best.0 {
                    best = (e, i);
                }
            }
            if best.1 != usize::MAX {
                used[best.1] = true;
            }
            best.0
        })
        .collect();
    (errs, used.iter().filter(|u| !**u).count())
}

#[test]
fn model_finds_its_symmetry_axis_and_boss() {
    let m = model();
    eprintln!(
        "model: D {} fine {} vote {} refs {} entries {} distinctive {}",
        m.diameter(),
        m.surface_points(),
        m.voting_points(),
        m.reference_points(),
        m.table_entries(),
        m.distinctive_points()
    );
    assert!(
        (m.diameter() - 0.0965).abs() < 0.005,
        "diameter {}",
        m.diameter()
    );
    let axis = m.symmetry_axis().expect("the cap is nearly symmetric");
    assert!(axis.z.abs() > 0.99, "axis {axis:?}");
    let c = m.symmetry_axis_point().expect("axis point");
    assert!(c.x.abs() < 0.002 && c.y.abs() < 0.002, "axis point {c:?}");
    assert!(m.distinctive_points() > 20);
    // Distinctive points lie on the boss (or the top around its foot).
    for &i in &m.distinctive {
        let p = m.fine_pts[i as usize];
        let on_boss = ((p[0] - 0.022).powi(2) + p[1].powi(2)).sqrt() < 0.016 && p[2] > 0.034;
        assert!(on_boss, "distinctive point {p:?} off the boss");
    }
    assert!(m.reference_points() < m.voting_points() / 2);
    let json = serde_json::to_vec(m).expect("serialises");
    let back: PreparedModel = serde_json::from_slice(&json).expect("deserialises");
    assert_eq!(back.voting_points(), m.voting_points());
}

#[test]
fn a_plain_cylinder_has_no_distinctive_points() {
    let (v, t) = plain_cylinder_mesh();
    let m = PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("prepares");
    assert!(m.symmetry_axis().is_some());
    assert_eq!(m.distinctive_points(), 0);
}

#[test]
fn bad_meshes_are_rejected() {
    let p = ModelParams::default();
    assert_eq!(
        PreparedModel::prepare(&[], &[], &p).err(),
        Some(ModelError::Empty)
    );
    let v = vec![
        Point3::new(0.0, 0.0, 0.0),
        Point3::new(f32::NAN, 0.0, 0.0),
        Point3::new(0.0, 1.0, 0.0),
    ];
    assert!(matches!(
        PreparedModel::prepare(&v, &[[0, 1, 2]], &p),
        Err(ModelError::NonFiniteVertex { index: 1 })
    ));
    let v = vec![
        Point3::new(0.0, 0.0, 0.0),
        Point3::new(0.1, 0.0, 0.0),
        Point3::new(0.0, 0.1, 0.0),
    ];
    assert!(matches!(
        PreparedModel::prepare(&v, &[[0, 1, 3]], &p),
        Err(ModelError::BadIndex { .. })
    ));
}

#[test]
fn single_cap_is_located_with_its_yaw() {
    let truth = pose(0.02, 0.03, 63.0);
    let pts = scene_with(&[(cap_mesh(), truth)]);
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    let (errs, extra) = score(&est, &[truth]);
    eprintln!(
        "dets {:?}\nADD/D {errs:?} {} pts stats {:?} {:.1}+{:.1} ms",
        est.detections,
        pts.len(),
        est.stats,
        est.estimate_ms,
        est.refine_ms
    );
    assert!(
        errs[0] < 0.1,
        "ADD/D {errs:?} stats {:?} dets {:?}",
        est.stats,
        est.detections
    );
    assert_eq!(extra, 0, "false positives: {:?}", est.detections);
    assert!(est.detections[0].yaw_observable);
}

#[test]
fn several_caps_side_by_side_are_all_found() {
    let truths = [
        pose(-0.105, 0.0, 10.0),
        pose(0.0, 0.0, 150.0),
        pose(0.102, 0.01, 275.0),
        pose(0.0, 0.13, 200.0),
    ];
    let parts: Vec<(Mesh, Isometry3<f32>)> = truths.iter().map(|t| (cap_mesh(), *t)).collect();
    let pts = scene_with(&parts);
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    let (errs, extra) = score(&est, &truths);
    eprintln!(
        "ADD/D {errs:?} {} pts stats {:?} {:.1}+{:.1} ms",
        pts.len(),
        est.stats,
        est.estimate_ms,
        est.refine_ms
    );
    assert!(
        errs.iter().all(|e| *e < 0.1),
        "ADD/D {errs:?} stats {:?}",
        est.stats
    );
    assert_eq!(extra, 0, "false positives: {:?}", est.detections);
}

/// Asked for fewer parts than the scene holds, the search stops once it has
/// them: it refines fewer hypotheses than the search for all of them, it
/// returns exactly as many as asked, each one of the caps, as well placed,
/// and the same each time.
#[test]
fn a_search_asked_for_fewer_parts_stops_when_it_has_them() {
    // Four caps apart, each a blob of its own.
    let truths = [
        pose(-0.2, -0.12, 10.0),
        pose(0.2, -0.12, 150.0),
        pose(-0.16, 0.14, 275.0),
        pose(0.16, 0.14, 200.0),
    ];
    let parts: Vec<(Mesh, Isometry3<f32>)> = truths.iter().map(|t| (cap_mesh(), *t)).collect();
    let pts = scene_with(&parts);
    let all = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    assert_eq!(all.detections.len(), truths.len(), "{:?}", all.stats);
    let (errs, _) = score(&all, &truths);
    assert!(errs.iter().all(|e| *e < 0.1), "ADD/D {errs:?}");
    for asked in [1, 2] {
        let params = LocateParams {
            max_instances: asked,
            ..LocateParams::default()
        };
        let few = locate(model(), &pts, Point3::from(EYE), &Prior::NONE, &params);
        assert_eq!(few.detections.len(), asked, "{:?}", few.stats);
        assert!(
            few.stats.refined < all.stats.refined,
            "asked for {asked}: refined {} against {} for all",
            few.stats.refined,
            all.stats.refined
        );
        let (errs, extra) = score(&few, &truths);
        assert_eq!(extra, 0, "{:?}", few.detections);
        assert_eq!(
            errs.iter().filter(|e| **e < 0.1).count(),
            asked,
            "ADD/D {errs:?}"
        );
        let again = locate(model(), &pts, Point3::from(EYE), &Prior::NONE, &params);
        assert_eq!(again.detections, few.detections, "asked for {asked}");
    }
}

#[test]
fn the_support_plane_hint_gives_the_same_answer() {
    let truth = pose(-0.05, 0.05, 200.0);
    let pts = scene_with(&[(cap_mesh(), truth)]);
    let plane = SupportPlane {
        point: Point3::origin(),
        normal: Vector3::z_axis(),
    };
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::support(plane),
        &LocateParams::default(),
    );
    let (errs, extra) = score(&est, &[truth]);
    eprintln!("hint ADD/D {errs:?} stats {:?}", est.stats);
    assert!(
        errs[0] < 0.1 && extra == 0,
        "ADD/D {errs:?}, {} extra",
        extra
    );
}

#[test]
fn an_empty_table_gives_no_detections() {
    let pts = scene_with(&[]);
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    assert!(est.detections.is_empty(), "{:?}", est.detections);
    assert!(est.stats.planes_removed >= 1);
}

#[test]
fn a_plain_cylinder_alone_gives_no_detections() {
    let pts = scene_with(&[(plain_cylinder_mesh(), pose(0.0, 0.0, 0.0))]);
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    assert!(
        est.detections.is_empty(),
        "{:?} stats {:?}",
        est.detections,
        est.stats
    );
}

#[test]
fn no_points_and_non_finite_points_give_nothing() {
    let est = locate(
        model(),
        &[],
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    assert!(est.detections.is_empty());
    let pts = vec![[f32::NAN, 0.0, 0.0]; 100];
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    assert!(est.detections.is_empty());
}

#[test]
#[ignore = "timing probe, run by hand"]
fn timing_probe() {
    let truths = [
        pose(-0.105, 0.0, 10.0),
        pose(0.0, 0.0, 150.0),
        pose(0.102, 0.01, 275.0),
        pose(0.0, 0.13, 200.0),
    ];
    let parts: Vec<(Mesh, Isometry3<f32>)> = truths.iter().map(|t| (cap_mesh(), *t)).collect();
    let pts = scene_with(&parts);
    let cpu = || -> f64 {
        let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
        let f: Vec<&str> = stat
            .rsplit(')')
            .next()
            .unwrap_or("")
            .split_whitespace()
            .collect();
        (f[11].parse::<f64>().unwrap_or(0.0) + f[12].parse::<f64>().unwrap_or(0.0)) * 10.0
    };
    let n = 20;
    let (c0, t0) = (cpu(), std::time::Instant::now());
    let mut last = None;
    for _ in 0..n {
        last = Some(locate(
            model(),
            &pts,
            Point3::from(EYE),
            &Prior::NONE,
            &LocateParams::default(),
        ));
    }
    let est = last.unwrap();
    eprintln!(
        "mean wall {:.1} ms, cpu {:.1} ms per call; last {:?}",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64,
        (cpu() - c0) / n as f64,
        est.stats
    );
}

/// A puck (⌀100 mm, 12 mm tall) on the table: its top matches the cap's flat
/// bottom face alone, and support in one plane must not be a detection.
#[test]
fn a_flat_puck_gives_no_detections() {
    let disc = revolve(
        &[(0.0, 0.0), (0.050, 0.0), (0.050, 0.012), (0.0, 0.012)],
        0.0,
        0.0,
        72,
    );
    let pts = scene_with(&[(disc, pose(0.0, 0.0, 0.0))]);
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    assert!(
        est.detections.is_empty(),
        "{:?} stats {:?}",
        est.detections,
        est.stats
    );
}

/// The same code on a crop (points within 0.1 m of the cap) finds the same
/// pose.
#[test]
fn a_crop_around_the_part_gives_the_same_pose() {
    let truth = pose(0.03, -0.02, 300.0);
    let pts = scene_with(&[
        (cap_mesh(), truth),
        (plain_cylinder_mesh(), pose(-0.15, 0.1, 0.0)),
    ]);
    let c = truth.translation.vector;
    let crop: Vec<[f32; 3]> = pts
        .iter()
        .filter(|p| (Vector3::from(**p) - c).norm() < 0.1)
        .copied()
        .collect();
    assert!(crop.len() < pts.len() / 4);
    let full = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    let part = locate(
        model(),
        &crop,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    let (e_full, x_full) = score(&full, &[truth]);
    let (e_crop, x_crop) = score(&part, &[truth]);
    assert!(
        e_full[0] < 0.1 && e_crop[0] < 0.1,
        "ADD/D full {e_full:?} crop {e_crop:?}"
    );
    assert_eq!(
        (x_full, x_crop),
        (0, 0),
        "false positives: {:?} / {:?}",
        full.detections,
        part.detections
    );
}

fn up_prior(axis_in_object: Vector3<f32>, guess_height: f32) -> Prior {
    Prior {
        support: Some(SupportPlane {
            point: Point3::new(0.0, 0.0, guess_height),
            normal: Vector3::z_axis(),
        }),
        support_band: 0.015,
        stable: Some(StableUp {
            axis_in_object: Unit::new_normalize(axis_in_object),
            support_normal: Vector3::z_axis(),
        }),
        resting: RestingAxes::NONE,
    }
}

/// The predicted support is good to millimetres; the table top (z = 0) is
/// the densest height near it.
#[test]
fn the_support_settles_on_the_table_top() {
    let pts = scene_with(&[(cap_mesh(), pose(0.0, 0.0, 0.0))]);
    for guess in [0.006f32, -0.008, 0.0] {
        let plane = SupportPlane {
            point: Point3::new(0.1, -0.05, guess),
            normal: Vector3::z_axis(),
        };
        let settled = scene::settle_support(&pts, &plane, 0.015, 0.003);
        assert!(
            settled.point.z.abs() < 0.001,
            "guess {guess} settled at {}",
            settled.point.z
        );
        assert_eq!(settled.normal, plane.normal);
    }
    // Nothing in the band: the plane stays as given.
    let far = SupportPlane {
        point: Point3::new(0.0, 0.0, 0.5),
        normal: Vector3::z_axis(),
    };
    assert_eq!(scene::settle_support(&pts, &far, 0.015, 0.003), far);
}

/// A structured crop's prior (stable pose upright, support 4 mm off) finds
/// the same caps, searching only the points above the table.
#[test]
fn a_structured_prior_finds_the_same_caps_above_the_support() {
    let truths = [
        pose(-0.105, 0.0, 10.0),
        pose(0.0, 0.0, 100.0),
        pose(0.105, 0.0, 250.0),
        pose(0.0, 0.11, 40.0),
    ];
    let parts: Vec<_> = truths.iter().map(|t| (cap_mesh(), *t)).collect();
    let pts = scene_with(&parts);
    let plain = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    let known = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &up_prior(Vector3::z(), 0.004),
        &LocateParams::default(),
    );
    let (errs, extra) = score(&known, &truths);
    assert!(
        errs.iter().all(|e| *e < 0.1),
        "ADD/D {errs:?} stats {:?}",
        known.stats
    );
    assert_eq!(extra, 0, "false positives: {:?}", known.detections);
    assert!(
        2 * known.stats.voxels < plain.stats.voxels,
        "the table's points are not searched: {} voxels with the prior, {} without",
        known.stats.voxels,
        plain.stats.voxels
    );
}

/// The prior of a constraint whose parts lie on their side: upright caps are
/// not in its stable pose and give no detection.
#[test]
fn a_prior_in_another_stable_pose_finds_nothing() {
    let pts = scene_with(&[
        (cap_mesh(), pose(-0.06, 0.0, 30.0)),
        (cap_mesh(), pose(0.06, 0.02, 200.0)),
    ]);
    let est = locate(
        model(),
        &pts,
        Point3::from(EYE),
        &up_prior(Vector3::x(), 0.0),
        &LocateParams::default(),
    );
    assert!(
        est.detections.is_empty(),
        "{:?} stats {:?}",
        est.detections,
        est.stats
    );
}

/// A search told to stop gives up with `None` at its next check; one never
/// told finds the cap.
#[test]
fn a_stopped_search_gives_up() {
    let truth = pose(0.0, 0.02, 120.0);
    let pts = scene_with(&[(cap_mesh(), truth)]);
    let params = LocateParams::default();
    let eye = Point3::from(EYE);
    assert!(locate_until(model(), &pts, &pts, eye, &Prior::NONE, &params, &|| true).is_none());
    // Stopped after the scene is built: the voting never runs.
    let asked = std::sync::atomic::AtomicUsize::new(0);
    let stop = || asked.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= 1;
    assert!(locate_until(model(), &pts, &pts, eye, &Prior::NONE, &params, &stop).is_none());
    assert_eq!(asked.load(std::sync::atomic::Ordering::Relaxed), 2);
    let full = locate_until(model(), &pts, &pts, eye, &Prior::NONE, &params, &|| false)
        .expect("not stopped");
    let (errs, _) = score(&full, &[truth]);
    assert!(errs[0] < 0.1, "{errs:?}");
}

/// ICP leaves the yaw of a nearly symmetric part to the yaw search: started
/// 6° off in yaw and 3 mm off in x, it corrects the offset and keeps the yaw.
/// The scene ICP reads: every voxel, no plane removed.
fn icp_scene(m: &PreparedModel, pts: &[[f32; 3]]) -> Scene {
    let sp = SceneParams {
        step: m.step,
        plane_dist: 0.003,
        plane_cos: 15f32.to_radians().cos(),
        plane_min_patch: usize::MAX,
        max_planes: 0,
        min_blob: 8,
        min_blob_spread: 0.0,
        min_blob_rise: f32::NEG_INFINITY,
        part_heights: Vec::new(),
    };
    Scene::build(pts, Point3::from(EYE), None, &sp)
}

#[test]
fn icp_holds_the_yaw_of_a_symmetric_part() {
    let m = model();
    let truth = pose(0.01, -0.02, 40.0);
    let pts = scene_with(&[(cap_mesh(), truth)]);
    let scene = icp_scene(m, &pts);
    let grid = scene.local_grid(&[-0.15; 3], &[0.15; 3]);
    let truth = truth.cast::<f64>();
    let start =
        Translation3::new(0.003, 0.0, 0.0) * (truth * symmetry_rotation(m, 6f64.to_radians()));
    let mut refined = start;
    let pairs = icp::refine(
        m,
        &grid,
        &Point3::from(EYE),
        &mut refined,
        &[0.005, 0.0025],
        3,
        4,
        std::f32::consts::FRAC_1_SQRT_2,
    );
    assert!(pairs > 100, "{pairs} pairs");
    // The rotation ICP applied, about the symmetry axis (world frame).
    let axis_in_object = m.symmetry_axis().expect("the cap is symmetric");
    let axis = start.rotation * axis_in_object.into_inner().cast::<f64>();
    let applied = (refined.rotation * start.rotation.inverse()).scaled_axis();
    let yaw_change = applied.dot(&axis).to_degrees();
    let c = Point3::from(m.centroid).cast::<f64>();
    let offset = ((refined * c) - (truth * c)).norm();
    assert!(
        yaw_change.abs() < 0.2,
        "ICP turned the yaw by {yaw_change:.3}°"
    );
    assert!(offset < 0.001, "centre still {:.2} mm off", offset * 1e3);
}

/// The voting scratch is kept per thread between searches: a second search
/// of the same scene finds exactly what the first did.
#[test]
fn a_repeated_search_finds_the_same() {
    let truths = [pose(-0.06, 0.0, 10.0), pose(0.06, 0.02, 200.0)];
    let parts: Vec<_> = truths.iter().map(|t| (cap_mesh(), *t)).collect();
    let pts = scene_with(&parts);
    let run = || {
        locate(
            model(),
            &pts,
            Point3::from(EYE),
            &Prior::NONE,
            &LocateParams::default(),
        )
    };
    let (first, second) = (run(), run());
    assert_eq!(first.detections.len(), 2, "{:?}", first.stats);
    assert_eq!(first.detections, second.detections);
    assert_eq!(first.stats.hypotheses, second.stats.hypotheses);
}

/// A part cut by a crop's boundary is found with its pose or not at all:
/// the cut-away side holds no data to contradict a wrong yaw, so a pose
/// whose visible surface falls largely there is not accepted.
#[test]
fn a_part_cut_by_the_crop_is_not_given_a_wrong_pose() {
    let mut wrong = Vec::new();
    let mut found = 0;
    for yaw in [0.0f32, 60.0, 120.0, 180.0, 240.0, 300.0] {
        let truth = pose(0.0, 0.0, yaw);
        let pts = scene_with(&[(cap_mesh(), truth)]);
        for cut in [-0.01f32, 0.0, 0.01, 0.02] {
            for axis in [0, 1] {
                let crop: Vec<[f32; 3]> = pts.iter().filter(|p| p[axis] <= cut).copied().collect();
                let est = locate(
                    model(),
                    &crop,
                    Point3::from(EYE),
                    &up_prior(Vector3::z(), 0.0),
                    &LocateParams::default(),
                );
                let (errs, extra) = score(&est, &[truth]);
                if errs[0] < 0.1 {
                    found += 1;
                } else if errs[0].is_finite() || extra > 0 {
                    wrong.push((yaw, cut, axis, errs[0]));
                }
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "wrong poses (yaw, cut, axis, ADD/D): {wrong:?}"
    );
    eprintln!("{found} of 48 cut parts found with their pose");
}

/// A 70 × 45 × 4 mm plate: one large face, seen from above a single plane.
/// A 70 × 45 × 4 mm plate, its bottom face on z = 0.
fn plate_mesh() -> Mesh {
    box_mesh([-0.035, -0.0225, 0.0], [0.035, 0.0225, 0.004])
}

fn plate_model() -> &'static PreparedModel {
    static MODEL: OnceLock<PreparedModel> = OnceLock::new();
    MODEL.get_or_init(|| {
        let (v, t) = plate_mesh();
        PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("plate prepares")
    })
}

/// The outline of a pose, judged against the plane of the plate's top face.
fn plate_outline(pts: &[[f32; 3]], pose: &Isometry3<f32>) -> outline::Outline {
    let m = plate_model();
    let eye = Point3::from(EYE);
    let sensor = sensor::SensorScale::estimate(pts, &eye).expect("a cloud");
    let depth = DepthMap::build(pts, eye, sensor.pixel_angle, 0.0, 0.0);
    let pose = pose.cast::<f64>();
    let pv = PoseView::new(m, &pose, &eye);
    let flush = outline::Continuation::Plane {
        point: pv.world(&[0.0, 0.0, 0.004]),
        normal: (pv.rot * Vector3::z()).into(),
    };
    outline::outline(m, &pv, &depth, flush, 0.003).expect("the plate projects")
}

/// A plate lying on the table stands 4 mm above it all round its outline;
/// the same pose with nothing there, on the bare table, is flush all round;
/// a pose straddling a box's edge is flush on the box side only.
#[test]
fn the_outline_shows_whether_a_flat_face_stands_out() {
    let on_table = pose(0.03, -0.02, 25.0);
    let plate = plate_mesh();
    let with_plate = scene_with(&[(plate, on_table)]);
    let (judged, flush) = plate_outline(&with_plate, &on_table).flush_sectors(0.002, false);
    assert!(
        judged >= outline::SECTORS - 1 && flush == 0,
        "{judged} judged, {flush} flush"
    );

    let bare = scene_with(&[]);
    let sunk = Translation3::new(0.0, 0.0, -0.004) * on_table;
    let (judged, flush) = plate_outline(&bare, &sunk).flush_sectors(0.002, false);
    assert!(
        judged >= outline::SECTORS - 1 && flush == judged,
        "{judged} judged, {flush} flush"
    );

    // A box 30 mm tall whose top edge runs under the plate's middle: its
    // top goes on flush on one side, the table lies 30 mm below on the other.
    let block = box_mesh([-0.2, -0.2, 0.0], [0.03, 0.2, 0.03]);
    let at_edge = Translation3::new(0.0, 0.0, 0.026) * pose(0.03, 0.0, 0.0);
    let edge = scene_with(&[(block, Isometry3::identity())]);
    let (judged, flush) = plate_outline(&edge, &at_edge).flush_sectors(0.002, false);
    assert!(
        flush >= judged / 3 && flush < judged,
        "{judged} judged, {flush} flush"
    );
}

/// A flat face's surroundings, fitted as one plane, say how far it stands
/// off them: a plate with a twin touching one long side stands its 4 mm off
/// the table, though the twin's top goes on flush along that side (which
/// the sectors alone count against it); the same pose sunk into the bare
/// table stands none off it.
#[test]
fn a_flat_face_stands_its_thickness_off_its_surroundings() {
    let on_table = pose(0.03, -0.02, 25.0);
    let twin = on_table * Translation3::new(0.0, 0.0455, 0.0);
    let row = scene_with(&[(plate_mesh(), on_table), (plate_mesh(), twin)]);
    let o = plate_outline(&row, &on_table);
    let s = o
        .surround
        .expect("the table round the plate fits one plane");
    assert!(
        (s.offset.abs() - 0.004).abs() < 0.001 && s.share >= 0.6 && s.tilt_cos > 0.99,
        "{s:?}"
    );
    let (judged, flush) = o.flush_sectors(0.002, false);
    assert!(
        flush >= 1 && (flush as f32) <= judged as f32 / 3.0,
        "{judged} judged, {flush} flush"
    );

    let bare = scene_with(&[]);
    let sunk = Translation3::new(0.0, 0.0, -0.004) * on_table;
    let s = plate_outline(&bare, &sunk)
        .surround
        .expect("the bare table fits one plane");
    assert!(s.offset.abs() < 0.001 && s.share > 0.8, "{s:?}");
}

/// The plane a flat support is judged against is its face's. The plate sunk
/// flush into the bare table shows its top face and, within the inlier band
/// of the table in front of it, the upper part of its near side walls: with
/// them, the support's least-spread axis tilts (about 1° for these 4 mm
/// walls, 4° for a rotorcap's 8 mm flange seen at 320 × 240), and 50 mm out
/// a plane tilted 4° reads a 3.5 mm step where the surface goes on flush.
/// The face's own points do not tilt.
#[test]
fn a_flat_supports_plane_is_its_faces() {
    let m = plate_model();
    let bare = scene_with(&[]);
    let sunk = Translation3::new(0.0, 0.0, -0.004) * pose(0.03, -0.02, 25.0);
    let eye = Point3::from(EYE);
    let sensor = sensor::SensorScale::estimate(&bare, &eye).expect("a cloud");
    let depth = DepthMap::build(&bare, eye, sensor.pixel_angle, 0.0, 0.0);
    let pv = PoseView::new(m, &sunk.cast::<f64>(), &eye);
    let tol = verify::Tolerances {
        inlier: 0.005,
        free_space: 0.01,
    };
    let t = verify::tally(m, &pv, &depth, &tol, None, 1);
    let (_, support) = t.plane();
    let (_, face) =
        verify::face_plane(m, &pv, &depth, &tol, support, t.inliers).expect("the face is seen");
    let tilt = |n: [f64; 3]| n[2].abs().min(1.0).acos().to_degrees();
    assert!(
        tilt(face) < 0.2 && tilt(support) > 0.5,
        "face tilted {:.2}°, support {:.2}°",
        tilt(face),
        tilt(support)
    );
}

/// A rod 12 mm across and 120 mm long, its axis along z.
fn rod_mesh() -> Mesh {
    cylinder_mesh(0.006, 0.12, 48)
}

fn rod_model() -> &'static PreparedModel {
    static MODEL: OnceLock<PreparedModel> = OnceLock::new();
    MODEL.get_or_init(|| {
        let (v, t) = rod_mesh();
        PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("rod prepares")
    })
}

/// Flush sectors of a rod pose's outline, each silhouette point's tangent
/// continued.
fn rod_flush(pts: &[[f32; 3]], pose: &Isometry3<f32>) -> (usize, usize) {
    let m = rod_model();
    let eye = Point3::from(EYE);
    let sensor = sensor::SensorScale::estimate(pts, &eye).expect("a cloud");
    let depth = DepthMap::build(pts, eye, sensor.pixel_angle, 0.0, 0.0);
    let pv = PoseView::new(m, &pose.cast::<f64>(), &eye);
    outline::outline(m, &pv, &depth, outline::Continuation::Tangent, 0.003)
        .expect("the rod projects")
        .flush_sectors(0.002, false)
}

/// A rod's curved side leaves its silhouette grazing, where its tangent
/// plane cannot be continued; a rod matched into a box's edge fits both
/// faces within a noisy sensor's tolerance. The scene's own surface,
/// continued in along its slope, tells them apart: on the table the rod's
/// rim stands out of what is behind it, in the box's edge the faces run
/// on into it.
#[test]
fn a_surface_running_on_into_the_rim_is_flush() {
    // Lying along x: the rod's z axis turned onto x.
    let lying = |y: f32, z: f32| {
        Translation3::new(-0.06, y, z)
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f32::consts::FRAC_PI_2)
    };
    let on_table = lying(-0.05, 0.006);
    let with_rod = scene_with(&[(rod_mesh(), on_table)]);
    let (judged, flush) = rod_flush(&with_rod, &on_table);
    assert!(
        judged >= outline::SECTORS / 3 && 4 * flush <= judged,
        "on the table: {judged} judged, {flush} flush"
    );

    // A box 60 mm tall whose edge facing the camera runs along x at
    // y = 0, z = 60 mm; the rod's axis 4 mm inside it both ways.
    let block = box_mesh([-0.15, 0.0, 0.0], [0.15, 0.2, 0.06]);
    let in_edge = lying(0.004, 0.056);
    let edge = scene_with(&[(block, Isometry3::identity())]);
    let (judged, flush) = rod_flush(&edge, &in_edge);
    assert!(
        judged >= outline::SECTORS / 3 && 2 * flush >= judged,
        "in the box's edge: {judged} judged, {flush} flush"
    );
}

/// Of two poses at one place, the one the scene supports better (its fit)
/// points is kept, though the other scores higher on what it leaves in
/// view; a pose elsewhere is kept too, and the result is ordered by score.
#[test]
fn suppression_keeps_the_best_supported_pose_at_a_place() {
    let m = model();
    let verified = |x: f64, yaw: f64, score: f64, support: f64| Verified {
        detection: Detection {
            world_from_object: Isometry3::new(Vector3::new(x, 0.0, 0.0), Vector3::z() * yaw),
            score,
            yaw_observable: true,
        },
        support,
        rivals: 0,
    };
    let hiding = verified(0.0, 0.0, 0.99, 300.0);
    let supported = verified(0.002, 1.0, 0.95, 500.0);
    let elsewhere = verified(0.3, 0.0, 0.97, 200.0);
    let kept = suppress(m, vec![hiding, supported, elsewhere], 16);
    assert_eq!(kept.len(), 2, "{kept:?}");
    assert_eq!(kept[0], elsewhere.detection);
    assert_eq!(kept[1], supported.detection);
    assert_eq!(
        suppress(m, vec![hiding, supported, elsewhere], 1),
        vec![supported.detection]
    );
}

/// ICP's coarse stage pulls a pose that starts several voxels off back in:
/// its nearest-voxel query looks as far as the stage's rejection distance,
/// not only in the voxels next to each model point.
#[test]
fn icp_pulls_in_a_pose_several_voxels_off() {
    let m = model();
    let truth = pose(0.01, -0.02, 40.0);
    let pts = scene_with(&[(cap_mesh(), truth)]);
    let scene = icp_scene(m, &pts);
    let grid = scene.local_grid(&[-0.15; 3], &[0.15; 3]);
    let truth = truth.cast::<f64>();
    let off = 3.0 * f64::from(m.step);
    let start = Translation3::new(off * 0.8, -off * 0.6, 0.0) * truth;
    let reach = 4.0 * m.step;
    let mut refined = start;
    let pairs = icp::refine(
        m,
        &grid,
        &Point3::from(EYE),
        &mut refined,
        &[reach, 0.5 * reach, 0.005, 0.0025],
        4,
        4,
        std::f32::consts::FRAC_1_SQRT_2,
    );
    let c = Point3::from(m.centroid).cast::<f64>();
    let offset = ((refined * c) - (truth * c)).norm();
    assert!(pairs > 100, "{pairs} pairs");
    assert!(
        offset < 0.002,
        "started {:.1} mm off, still {:.2} mm off",
        off * 1e3,
        offset * 1e3
    );
}

/// The 70 × 45 × 4 mm plate on the table, turned 25°: its pose and the
/// rendered cloud.
fn plate_on_table() -> (Isometry3<f32>, Vec<[f32; 3]>) {
    let on_table = pose(0.03, -0.02, 25.0);
    let plate = plate_mesh();
    (on_table, scene_with(&[(plate, on_table)]))
}

/// A pose half a pixel off along a depth edge sees the table through its rim;
/// within the edge slack that is not free space, beyond it it is.
#[test]
fn a_pose_a_pixel_off_is_not_seen_through_at_its_edge() {
    let m = plate_model();
    let (on_table, pts) = plate_on_table();
    let eye = Point3::from(EYE);
    let sensor = sensor::SensorScale::estimate(&pts, &eye).expect("a cloud");
    // Half a pixel at the plate's range, sideways.
    let pixel = 0.5 * f64::from(sensor.pixel_angle) * 0.75;
    let off = Translation3::new(pixel, 0.0, 0.0) * on_table.cast::<f64>();
    let tol = Tolerances {
        inlier: 0.0015,
        free_space: 0.003,
    };
    let count = |slack: f32, pose: &Isometry3<f64>| {
        let depth = DepthMap::build(&pts, eye, 0.7 * sensor.pixel_angle, slack, 0.0);
        tally(m, &PoseView::new(m, pose, &eye), &depth, &tol, None, 1)
    };
    let strict = count(0.0, &off);
    let slack = count(0.7 * sensor.pixel_angle, &off);
    assert!(strict.violations > 10, "{strict:?}");
    assert!(
        slack.violations * 10 < strict.violations && slack.edge > 0,
        "{slack:?} against {strict:?}"
    );
    // A pose well off the plate is seen through with or without slack.
    let far_off = Translation3::new(0.02, 0.0, 0.0) * on_table.cast::<f64>();
    let t = count(0.7 * sensor.pixel_angle, &far_off);
    assert!(t.violations > t.seen() / 10, "{t:?}");
}

/// A plate lifted toward the camera by between the inlier and the
/// free-space distance is a near miss over most of its face: neither
/// supported nor seen through (a pose with that many is rejected for its
/// unknown share; one with a few is charged `NEAR_MISS_WEIGHT` of a
/// violation for each); on its true place almost none is.
#[test]
fn a_pose_lifted_within_the_free_space_band_is_a_near_miss() {
    let m = plate_model();
    let (on_table, pts) = plate_on_table();
    let eye = Point3::from(EYE);
    let sensor = sensor::SensorScale::estimate(&pts, &eye).expect("a cloud");
    // The scene's noise is 1 mm along the ray: 3 and 5 σ.
    let tol = Tolerances {
        inlier: 0.003,
        free_space: 0.005,
    };
    let depth = DepthMap::build(
        &pts,
        eye,
        0.7 * sensor.pixel_angle,
        0.7 * sensor.pixel_angle,
        1.5 * sensor.pixel_angle,
    );
    let at = |lift: f64| {
        let pose = Translation3::new(0.0, 0.0, lift) * on_table.cast::<f64>();
        tally(m, &PoseView::new(m, &pose, &eye), &depth, &tol, None, 1)
    };
    let truth = at(0.0);
    assert!(truth.near * 20 < truth.visible, "{truth:?}");
    assert!(truth.inliers * 10 > truth.visible * 9, "{truth:?}");
    // 4 mm up is about 3.7 mm nearer along the oblique rays.
    let lifted = at(0.004);
    assert!(lifted.near * 2 > lifted.visible, "{lifted:?}");
    assert!(lifted.violations * 10 < lifted.visible, "{lifted:?}");
}

/// A square frame, 60 mm across and 4 mm thick, round a 24 mm square hole.
fn frame_mesh() -> Mesh {
    merge(&[
        box_mesh([-0.03, -0.03, 0.0], [0.03, -0.012, 0.004]),
        box_mesh([-0.03, 0.012, 0.0], [0.03, 0.03, 0.004]),
        box_mesh([-0.03, -0.012, 0.0], [-0.012, 0.012, 0.004]),
        box_mesh([0.012, -0.012, 0.0], [0.03, 0.012, 0.004]),
    ])
}

/// Through a frame's hole the table shows, 4 mm below its face; the same
/// pose matched onto a solid block of the frame's size shows the block's
/// top there, flush: both stand out all round their outline.
#[test]
fn a_hole_shows_what_lies_behind_the_part() {
    static MODEL: OnceLock<PreparedModel> = OnceLock::new();
    let m = MODEL.get_or_init(|| {
        let (v, t) = frame_mesh();
        PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("frame prepares")
    });
    let at = pose(0.02, -0.01, 20.0);
    let eye = Point3::from(EYE);
    let judge = |pts: &[[f32; 3]]| {
        let sensor = sensor::SensorScale::estimate(pts, &eye).expect("a cloud");
        let depth = DepthMap::build(pts, eye, 0.7 * sensor.pixel_angle, 0.0, 0.0);
        let pv = PoseView::new(m, &at.cast::<f64>(), &eye);
        let flush = outline::Continuation::Plane {
            point: pv.world(&[0.0, 0.0, 0.004]),
            normal: (pv.rot * Vector3::z()).into(),
        };
        outline::outline(m, &pv, &depth, flush, 0.003).expect("the frame projects")
    };
    let real = judge(&scene_with(&[(frame_mesh(), at)]));
    let hole = real.hole_step.expect("the hole is in view");
    assert!(hole > 0.003, "step {:.1} mm through the hole", hole * 1e3);
    let block = box_mesh([-0.03, -0.03, 0.0], [0.03, 0.03, 0.004]);
    let filled = judge(&scene_with(&[(block, at)]));
    let (judged, flush) = filled.flush_sectors(0.002, false);
    assert!(
        judged >= outline::SECTORS - 1 && flush == 0,
        "{judged} judged, {flush} flush"
    );
    let hole = filled.hole_step.expect("the hole is in view");
    assert!(
        hole.abs() < 0.001,
        "step {:.1} mm through the hole",
        hole * 1e3
    );
}

/// A 40 × 30 × 8 mm block with a 14 × 14 × 10 mm boss off its centre:
/// seen from above, two flat faces and little else.
fn stepped_mesh() -> Mesh {
    merge(&[
        box_mesh([-0.02, -0.015, 0.0], [0.02, 0.015, 0.008]),
        box_mesh([0.001, -0.003, 0.008], [0.015, 0.011, 0.018]),
    ])
}

/// A part resting on the table is read in its resting axes: those
/// readings' clusters lie on the support with the axis exactly along its
/// normal and repeat none of the free vote's, and `locate` finds the part.
#[test]
fn a_resting_axis_reading_gives_the_part_in_its_resting_pose() {
    let (v, t) = stepped_mesh();
    let m = PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("block prepares");
    let d = f64::from(m.diameter());
    let truth = pose(0.02, 0.01, 35.0);
    let pts = scene_with(&[(stepped_mesh(), truth)]);
    let sensor = Point3::from(EYE);
    let params = LocateParams::default();
    let prior = Prior {
        resting: RestingAxes::new([Vector3::z_axis(), -Vector3::z_axis()]),
        ..Prior::NONE
    };
    let (scales, scene) = build_scene(&m, &pts, sensor, &prior, &params);
    let n = Vector3::from(scene.support_normal.expect("the table is the support"));
    assert!(n.z > 0.999, "support normal {n:?}");
    let (clusters, _) =
        vote_and_cluster(&m, &scene, &scales, &prior, &params, &|| false).expect("not stopped");
    // The lists after the free vote's are the resting axes' and the tops';
    // the last is the flat faces at any tilt, which rest on nothing.
    for b in &clusters {
        let faces = b.last().expect("a blob has its lists");
        assert!(faces.iter().all(|c| c.up.is_none()), "a face rests");
    }
    let resting: Vec<&Cluster> = clusters
        .iter()
        .flat_map(|b| b[1..b.len() - 1].iter().flatten())
        .collect();
    assert!(!resting.is_empty(), "no resting cluster");
    for c in &resting {
        let up = c.up.expect("a resting cluster knows its support");
        let axis = c.pose.rotation * Vector3::z();
        let down = c.pose.rotation * -Vector3::z();
        let along = axis.dot(&up).max(down.dot(&up));
        assert!(
            along > 1.0 - 1e-6,
            "axis {axis:?} off the support normal {up:?}"
        );
    }
    let t64 = truth.cast::<f64>();
    // What the free vote holds already is not refined again.
    for b in &clusters {
        for c in b[1..].iter().flatten() {
            assert!(
                !b[0]
                    .iter()
                    .any(|f| cluster::agree(&m, f, c, 0.1 * m.diameter(), 0.26)),
                "a resting cluster repeats a free one"
            );
        }
    }
    let near = clusters.iter().flatten().flatten().any(|c| {
        add_error(&m, &c.pose, &t64) < 0.1 * d && c.pose.rotation.angle_to(&t64.rotation) < 0.26
    });
    assert!(near, "no cluster near the part");
    let est = locate(&m, &pts, sensor, &prior, &params);
    let best = est
        .detections
        .iter()
        .map(|det| add_error(&m, &det.world_from_object, &t64) / d)
        .fold(f64::INFINITY, f64::min);
    assert!(
        best < 0.05,
        "best ADD {best:.3} D of {} detections",
        est.detections.len()
    );
}

/// A resting pose a vote bin off in yaw and a pixel or two off in place
/// settles back onto the part: its points over the bare table decide.
#[test]
fn settling_a_resting_pose_recovers_its_yaw_and_place() {
    let (v, t) = stepped_mesh();
    let m = PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("block prepares");
    let d = f64::from(m.diameter());
    let truth = pose(-0.01, 0.02, -20.0).cast::<f64>();
    let pts = scene_with(&[(stepped_mesh(), truth.cast::<f32>())]);
    let sensor = Point3::from(EYE);
    let (scales, _) = build_scene(&m, &pts, sensor, &Prior::NONE, &LocateParams::default());
    let depth = DepthMap::build(
        &pts,
        sensor,
        scales.depth_pixel,
        scales.edge_slack,
        scales.flying_reach,
    );
    let tol = Tolerances {
        inlier: scales.inlier,
        free_space: scales.free_space,
    };
    let up = Vector3::z_axis();
    let c = truth * Point3::from(m.centroid).cast::<f64>();
    let off = Translation3::new(0.0015, -0.001, 0.0)
        * Translation3::from(c.coords)
        * UnitQuaternion::from_axis_angle(&up, 8f64.to_radians())
        * Translation3::from(-c.coords)
        * truth;
    let before = add_error(&m, &off, &truth) / d;
    let settled = yaw::settle(&m, &off, &up, &sensor, &depth, &tol);
    let after = add_error(&m, &settled, &truth) / d;
    assert!(before > 0.04, "the start is {before:.3} D off");
    assert!(after < 0.015, "settled {after:.3} D off (from {before:.3})");
    let yaw_left = settled.rotation.angle_to(&truth.rotation).to_degrees();
    assert!(yaw_left < 2.0, "{yaw_left:.1}° of yaw left");
}

/// The plate's ADD ÷ D from a truth, or from the truth turned half round
/// about the plate's normal (a plain box's top outline cannot tell).
/// ADD ÷ D up to the box plate's symmetries: a half turn about each of its
/// axes through its centre (upside down is the same plate).
fn plate_error(m: &PreparedModel, pose: &Isometry3<f64>, truth: &Isometry3<f64>) -> f64 {
    let d = f64::from(m.diameter());
    let centre = Translation3::new(0.0, 0.0, 0.002);
    let half = |axis: Vector3<f64>| {
        centre * Isometry3::rotation(axis * std::f64::consts::PI) * centre.inverse()
    };
    [
        Isometry3::identity(),
        half(Vector3::x()),
        half(Vector3::y()),
        half(Vector3::z()),
    ]
    .iter()
    .map(|s| add_error(m, pose, &(truth * s)) / d)
    .fold(f64::INFINITY, f64::min)
}

/// The plate resting face up or down, as a full-scene Locate's prior has it.
fn plate_prior() -> Prior {
    Prior {
        resting: RestingAxes::new([Vector3::z_axis(), -Vector3::z_axis()]),
        ..Prior::NONE
    }
}

/// The plate's flat-top placements in a cloud, per blob.
fn plate_tops(pts: &[[f32; 3]]) -> Vec<Vec<(f64, Cluster)>> {
    let m = plate_model();
    let prior = plate_prior();
    let (scales, scene) = build_scene(m, pts, Point3::from(EYE), &prior, &LocateParams::default());
    let n = Unit::new_normalize(Vector3::from(scene.support_normal.expect("a table")).cast());
    top::top_clusters(
        m,
        &scene,
        prior.resting.axes(),
        n,
        &scene.sensor,
        scales.pixel_angle,
        scales.voxel,
        scales.inlier,
    )
}

/// A plate face up shows one plane: the vote has no pair to go on, but its
/// top face's outline, matched on the up-facing patch, places it, and
/// `locate` finds it.
#[test]
fn a_flat_top_is_placed_by_its_outline() {
    let m = plate_model();
    let truth = pose(0.01, 0.02, 30.0);
    let plate = plate_mesh();
    let pts = scene_with(&[(plate, truth)]);
    let t64 = truth.cast::<f64>();
    let tops = plate_tops(&pts);
    let best = tops
        .iter()
        .flatten()
        .map(|(_, c)| plate_error(m, &c.pose, &t64))
        .fold(f64::INFINITY, f64::min);
    assert!(best < 0.05, "nearest top placement {best:.3} D");
    let est = locate(
        m,
        &pts,
        Point3::from(EYE),
        &plate_prior(),
        &LocateParams::default(),
    );
    assert_eq!(est.detections.len(), 1, "{:?}", est.detections);
    let e = plate_error(m, &est.detections[0].world_from_object, &t64);
    assert!(e < 0.03, "ADD {e:.3} D");
}

/// A box top larger than the plate is flat all round a plate-sized piece
/// of it: no placement of the plate's face on it scores, and nothing is
/// found.
#[test]
fn a_larger_flat_top_gives_no_placement() {
    let m = plate_model();
    let slab = box_mesh([-0.07, -0.05, 0.0], [0.07, 0.05, 0.004]);
    let pts = scene_with(&[(slab, pose(0.0, 0.0, 20.0))]);
    let tops = plate_tops(&pts);
    assert!(
        tops.iter().all(Vec::is_empty),
        "{} placements",
        tops.iter().map(Vec::len).sum::<usize>()
    );
    let est = locate(
        m,
        &pts,
        Point3::from(EYE),
        &plate_prior(),
        &LocateParams::default(),
    );
    assert!(est.detections.is_empty(), "{:?}", est.detections);
}

/// A small part on a noisy table: the table's noise, where its voxel
/// normals are too noisy for the plane test, leaves no blob (every blob is
/// the part's), and the support is refitted level.
#[test]
fn the_tables_noise_leaves_no_blob_and_a_level_support() {
    let part = box_mesh([-0.01, -0.01, 0.0], [0.01, 0.01, 0.008]);
    let (v, t) = part.clone();
    let m = PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("block prepares");
    let truth = pose(0.02, -0.01, 10.0);
    let pts = scene_with(&[(part, truth)]);
    let (_, scene) = build_scene(
        &m,
        &pts,
        Point3::from(EYE),
        &Prior::NONE,
        &LocateParams::default(),
    );
    let n = Vector3::from(scene.support_normal.expect("the table is the support"));
    assert!(
        n.z > (0.05f32).to_radians().cos(),
        "support tilted {:.3}°",
        n.z.acos().to_degrees()
    );
    assert!(!scene.blobs.is_empty(), "the part has no blob");
    let centre = truth.translation.vector;
    for b in &scene.blobs {
        let far = b
            .iter()
            .filter(|&&v| {
                let p = Vector3::from(scene.pts[v as usize]);
                (p.xy() - centre.xy()).norm() > 0.03
            })
            .count();
        assert_eq!(far, 0, "a blob of {} voxels lies off the part", b.len());
    }
}

/// An asymmetric part's twins are the three half turns about its principal
/// axes through its centroid; a part with an axis of symmetry has one, and
/// it turns that axis over.
#[test]
fn twins_are_half_turns_about_the_principal_axes() {
    let wedge = {
        let (v, t) = box_mesh([-0.03, -0.01, 0.0], [0.03, 0.01, 0.02]);
        // Lean the box's vertices into an asymmetric solid: x scaled by height.
        let v: Vec<Point3<f32>> = v
            .iter()
            .map(|p| Point3::new(p.x * (1.0 + 20.0 * p.z) + 5.0 * p.y * p.y, p.y, p.z))
            .collect();
        PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("prepares")
    };
    assert!(wedge.symmetry_axis().is_none());
    let c = Point3::from(wedge.centroid).cast::<f64>();
    let (_, axes) = wedge.principal_axes();
    let turns = twins(&wedge, None);
    assert_eq!(turns.len(), 3);
    for (k, t) in turns.iter().enumerate() {
        assert!((t * c - c).norm() < 1e-9, "twin {k} moves the centroid");
        assert!((t.rotation.angle() - std::f64::consts::PI).abs() < 1e-9);
        let a = axes.column(k).into_owned();
        assert!(
            (t.rotation * a - a).norm() < 1e-9,
            "twin {k} turns about axis {k}"
        );
    }
    let cap = model();
    let axis = cap
        .symmetry_axis()
        .expect("the cap is symmetric")
        .cast::<f64>();
    let turns = twins(cap, None);
    assert_eq!(turns.len(), 1);
    assert!((turns[0].rotation * axis.into_inner() + axis.into_inner()).norm() < 1e-6);
    // In a known stable pose only the turns that keep its up axis are left:
    // none of the cap's, one of the wedge's.
    let up = |u: Vector3<f64>| StableUp {
        axis_in_object: Unit::new_normalize(u.cast::<f32>()),
        support_normal: Vector3::z_axis(),
    };
    assert!(twins(cap, Some(&up(axis.into_inner()))).is_empty());
    let kept = twins(&wedge, Some(&up(axes.column(0).into_owned())));
    assert_eq!(kept.len(), 1);
    assert!((kept[0].rotation * axes.column(0) - axes.column(0)).norm() < 1e-9);
}

/// A disc ⌀60 mm, 3 mm thick, has an axis of symmetry: its flat tops are
/// placed face up or down (the resting axes along its axis), not on its
/// edge; a plate's, with none, in every resting axis.
#[test]
fn a_symmetric_parts_tops_are_placed_along_its_axis_only() {
    let (v, t) = revolve(
        &[(0.0, 0.0), (0.030, 0.0), (0.030, 0.003), (0.0, 0.003)],
        0.0,
        0.0,
        72,
    );
    let disc = PreparedModel::prepare(&v, &t, &ModelParams::default()).expect("disc prepares");
    let axis = disc.symmetry_axis().expect("the disc is symmetric");
    let resting = RestingAxes::new([Vector3::z_axis(), -Vector3::z_axis(), Vector3::x_axis()]);
    let kept = top_axes(&disc, &resting);
    assert_eq!(kept.len(), 2, "{kept:?}");
    assert!(kept.iter().all(|a| a.dot(&axis).abs() > 0.99), "{kept:?}");
    assert!(plate_model().symmetry_axis().is_none());
    assert_eq!(top_axes(plate_model(), &resting).len(), 3);
}

/// A plate's face seen at 75° incidence returns nothing (a structured-light
/// sensor drops it past about 70°). Where its pixels hold no return, the
/// table the lookup borrows from beside them is no evidence against the
/// pose; a return of the pixel's own behind it is (nothing is there), and
/// so is a borrowed one at a pose facing the camera.
#[test]
fn a_dropped_grazing_face_is_not_seen_through() {
    let m = plate_model();
    let eye = Point3::from(EYE);
    let centre = Point3::new(0.0, 0.0, 0.03);
    let to_eye = (eye - centre).normalize();
    let across = to_eye.cross(&Vector3::z()).normalize();
    let posed = |incidence_deg: f32| {
        let n = UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(across),
            incidence_deg.to_radians(),
        ) * to_eye;
        let rot = UnitQuaternion::rotation_between(&Vector3::z(), &n).expect("not opposite");
        // The top face's centre at `centre`.
        let pose = Isometry3::from_parts(Translation3::from(centre.coords), rot)
            * Translation3::new(0.0, 0.0, -0.004);
        let cos = (pose.rotation * Vector3::z()).dot(&to_eye);
        assert!((cos - incidence_deg.to_radians().cos()).abs() < 1e-3);
        pose
    };
    let table = scene_with(&[]);
    // The table less what the plate at `pose` would hide: the plate is
    // there, and its face returned nothing.
    let dropped = |pose: &Isometry3<f32>| -> Vec<[f32; 3]> {
        let (v, t) = transformed(&plate_mesh(), pose);
        let plate = TriMesh::new(v, t).expect("plate mesh");
        table
            .iter()
            .copied()
            .filter(|p| {
                let d = Point3::from(*p) - eye;
                let ray = Ray::new(eye, d.normalize());
                plate.cast_local_ray(&ray, d.norm(), false).is_none()
            })
            .collect()
    };
    let sensor = sensor::SensorScale::estimate(&table, &eye).expect("a cloud");
    let tol = Tolerances {
        inlier: 0.003,
        free_space: 0.005,
    };
    let count = |pts: &[[f32; 3]], pose: &Isometry3<f32>| {
        let depth = DepthMap::build(pts, eye, 0.7 * sensor.pixel_angle, 0.0, 0.0);
        tally(
            m,
            &PoseView::new(m, &pose.cast::<f64>(), &eye),
            &depth,
            &tol,
            None,
            1,
        )
    };
    let grazing = posed(75.0);
    let t = count(&dropped(&grazing), &grazing);
    assert!(t.visible > 50, "{t:?}");
    assert!(t.violations * 20 < t.visible, "{t:?}");
    assert!(
        t.edge > 3 * t.violations,
        "borrowed returns judged as edges: {t:?}"
    );
    // With nothing there, the table behind is seen through: in the map
    // pixels with returns of their own, about half of them (the map is
    // finer than the sensor's pixels), which is still far past any bound.
    let bare = count(&table, &grazing);
    assert!(bare.violations * 3 > bare.visible, "{bare:?}");
    let facing = posed(20.0);
    let f = count(&dropped(&facing), &facing);
    assert!(f.violations > 10, "{f:?}");
}

/// Two poses whose visible surfaces are nearly all within the inlier band
/// (3 mm, 1 mm noise) are told apart by how well the points fit: the plate
/// where it lies against the same plate 2 mm up, where a turned-over twin
/// lands when its hole is within the band of the real top. `suppress`
/// ranks by that weight, not by the count.
#[test]
fn the_fit_tells_a_pose_from_one_within_the_band() {
    let m = plate_model();
    let eye = Point3::from(EYE);
    let lying = Isometry3::identity();
    let pts = scene_with(&[(plate_mesh(), lying)]);
    let sensor = sensor::SensorScale::estimate(&pts, &eye).expect("a cloud");
    let depth = DepthMap::build(&pts, eye, 0.7 * sensor.pixel_angle, 0.0, 0.0);
    let tol = Tolerances {
        inlier: 0.003,
        free_space: 0.005,
    };
    let at = |pose: &Isometry3<f32>| {
        let pv = PoseView::new(m, &pose.cast::<f64>(), &eye);
        tally(m, &pv, &depth, &tol, None, 1)
    };
    let (truth, raised) = (at(&lying), at(&Isometry3::translation(0.0, 0.0, 0.002)));
    assert!(truth.seen() > 200, "{truth:?}");
    // The count barely tells them apart …
    assert!(
        raised.inliers * 10 > truth.inliers * 7,
        "{truth:?} {raised:?}"
    );
    // … the fit does.
    assert!(
        truth.fit > 1.25 * raised.fit,
        "{} {}",
        truth.fit,
        raised.fit
    );
    assert!(truth.fit > 0.8 * f64::from(truth.inliers), "{truth:?}");
}

/// A plate leaning 35° on a block shows one tilted plane: the vote has only
/// coplanar pairs, and the tops are placed on the table only. Its face is
/// placed in the patch's own plane and found.
#[test]
fn a_plate_leaning_on_a_block_is_found_by_its_face() {
    let m = plate_model();
    let d = f64::from(m.diameter());
    let tilt = 35f32.to_radians();
    // Its low long edge on the table, its underside on the block's edge,
    // 15 mm up.
    let truth = Isometry3::from_parts(
        Translation3::new(0.01, 0.0, 0.0225 * tilt.sin()),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt),
    );
    let rest = truth * Point3::new(0.0, (0.015 - 0.0225 * tilt.sin()) / tilt.sin(), 0.0);
    let block = box_mesh([-0.06, rest.y + 0.0005, 0.0], [0.06, rest.y + 0.04, 0.015]);
    let pts = scene_with(&[(plate_mesh(), truth), (block, Isometry3::identity())]);
    let sensor = Point3::from(EYE);
    let params = LocateParams::default();
    // As the service searches a part with no constraint: its resting axes
    // (the plate face up and face down) beside the free vote.
    let prior = Prior {
        resting: RestingAxes::new([Vector3::z_axis(), -Vector3::z_axis()]),
        ..Prior::NONE
    };
    let axes = face::face_axes(m);
    for z in [1.0, -1.0] {
        assert!(
            axes.iter().any(|a| a.z * z > 0.99),
            "the plate's face {z} is not among its faces: {axes:?}"
        );
    }
    let est = locate(m, &pts, sensor, &prior, &params);
    // The plain box is itself turned half round about each of its axes
    // through its centre: the error is the least over those.
    let centre = Translation3::new(0.0, 0.0, 0.002);
    let turns: Vec<Isometry3<f64>> = [Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis()]
        .iter()
        .map(|a| {
            (centre * UnitQuaternion::from_axis_angle(a, std::f32::consts::PI) * centre.inverse())
                .cast::<f64>()
        })
        .chain([Isometry3::identity()])
        .collect();
    let t64 = truth.cast::<f64>();
    let errs: Vec<f64> = est
        .detections
        .iter()
        .map(|det| {
            turns
                .iter()
                .map(|s| add_error(m, &det.world_from_object, &(t64 * s)) / d)
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    assert!(
        errs.iter().any(|&e| e < 0.1),
        "ADD ÷ D of the detections: {errs:?}"
    );
}
