//! Accuracy and speed of `locus_server::locate` on the paper's cell: the
//! full 640×480 scene against the constraint crop (points within 0.12 m of the
//! belt line) searched with the belt's structured prior (its stable pose and
//! support plane, as the service does) and without it, and the cell with no
//! parts. The full scene and the empty cell get the service's full-scene
//! prior: the resting axes of the stable poses predicted from the CAD.
//!
//! `cargo run --release -p sim-harness --example locate_bench -- [seeds] [runs]`
//!
//! For each seed it renders the cell (8 rotorcaps on the belt, table,
//! fixture, boxes, two plain cylinders; the structured-light sensor, or
//! 1 mm Gaussian noise with `LOCUS_SENSOR=ideal`), locates the rotorcap and
//! matches detections to the ground truth by ADD. An instance is *visible*
//! when at least 25 % of the points it shows when rendered alone… here
//! approximated by ≥ 400 labelled points. Times are the median of `runs`
//! calls after one warm-up; CPU time is the process's user + system time
//! per call, which the machine's load inflates less than wall time.

use std::time::Instant;

use locus_server::locate::{Estimate, LocateParams, PreparedModel, Prior, add_error, locate};
use locus_server::segment::Segmenter;
use locus_server::segment_and_locate::{
    LocateAsk, LocateMode, LocateOutcome, LocatePurpose, Verdict, segment_and_locate,
    structured_prior,
};
use nalgebra::{Isometry3, Point3};
use sim_harness::camera::{RenderOptions, Sensor, render};
use sim_harness::cell::{Belt, CellLayout, learned_belt, paper_cell_scene};
use sim_harness::output::process_cpu_ms;
use sim_harness::rotorcap::{RegisteredRotorcap, registered_rotorcap};

const VISIBLE_POINTS: usize = 400;
const CROP_RADIUS: f64 = 0.12;

struct Timed {
    est: Estimate,
    wall_ms: f64,
    cpu_ms: f64,
}

fn timed(
    model: &PreparedModel,
    pts: &[[f32; 3]],
    sensor: Point3<f32>,
    prior: &Prior,
    runs: usize,
) -> Timed {
    let params = LocateParams::default();
    let mut est = locate(model, pts, sensor, prior, &params);
    let mut walls = Vec::with_capacity(runs);
    let c0 = process_cpu_ms();
    for _ in 0..runs {
        let t = Instant::now();
        est = locate(model, pts, sensor, prior, &params);
        walls.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let cpu = (process_cpu_ms() - c0) / runs.max(1) as f64;
    walls.sort_by(f64::total_cmp);
    Timed {
        est,
        wall_ms: walls[walls.len() / 2],
        cpu_ms: cpu,
    }
}

/// (found, worst ADD ÷ D over found, mean ADD ÷ D, false positives,
/// yaw-unobservable among found, worst rotation error over found in degrees)
fn score(
    model: &PreparedModel,
    est: &Estimate,
    visible: &[Isometry3<f64>],
) -> (usize, f64, f64, usize, usize, f64) {
    let d = f64::from(model.diameter());
    let mut matched = vec![false; est.detections.len()];
    let mut found = 0;
    let mut worst: f64 = 0.0;
    let mut sum = 0.0;
    let mut unobservable = 0;
    let mut worst_deg: f64 = 0.0;
    for truth in visible {
        let best = est
            .detections
            .iter()
            .enumerate()
            .filter(|(i, _)| !matched[*i])
            .map(|(i, det)| (i, add_error(model, &det.world_from_object, truth) / d))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, e)) = best
            && e < 0.1
        {
            matched[i] = true;
            found += 1;
            worst = worst.max(e);
            sum += e;
            let rot = &est.detections[i].world_from_object.rotation;
            worst_deg = worst_deg.max(rot.angle_to(&truth.rotation).to_degrees());
            if !est.detections[i].yaw_observable {
                unobservable += 1;
            }
        }
    }
    // A detection matching no visible truth within 10 % D is a false positive.
    let fp = matched.iter().filter(|m| !**m).count();
    (
        found,
        worst,
        sum / found.max(1) as f64,
        fp,
        unobservable,
        worst_deg,
    )
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let seeds: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(5);
    let runs: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);

    // Registered as RegisterModel registers it: from its STL file. The
    // full scene is searched as the service searches it: with the resting
    // axes of the stable poses RegisterModel predicts from the CAD.
    let RegisteredRotorcap {
        model,
        full_prior,
        registered_ms,
    } = registered_rotorcap()?;
    println!(
        "model: prepared in {:.0} ms; D {:.1} mm, {} surface points, {} voting points, {} reference points, {} table entries, {} distinctive points, symmetry axis {:?}; {} threads",
        registered_ms,
        model.diameter() * 1e3,
        model.surface_points(),
        model.voting_points(),
        model.reference_points(),
        model.table_entries(),
        model.distinctive_points(),
        model.symmetry_axis().map(|a| [a.x, a.y, a.z]),
        rayon::current_num_threads()
    );

    let layout = CellLayout::paper();
    let camera = layout.camera();
    let belt = layout.belt;
    println!(
        "| seed | path | points | found / visible | worst ADD / D | mean ADD / D | worst rot. err. (deg) | false pos. | yaw unobs. | wall ms (median) | cpu ms | estimate + refine ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    // LOCATE_BENCH_ONLY=<path> runs one path (for profiling); the
    // belt-and-fixture and empty-cell scenes are full-scene runs.
    let only = std::env::var("LOCATE_BENCH_ONLY").unwrap_or_default();
    let mut totals = [(0usize, 0usize, 0usize, 0.0f64, 0.0f64, 0.0f64, 0.0f64); 3];
    for seed in 1..=seeds {
        let (scene, truth) = paper_cell_scene(seed);
        let View {
            sensor,
            world,
            visible,
        } = view(&scene, &camera, seed, &truth.parts);
        // The constraint crop: within 0.12 m of the belt's centre line, bounded
        // by the belt's length grown by the same radius.
        let (c, half) = (belt.top_centre, 0.5 * belt.length + CROP_RADIUS);
        let crop: Vec<[f32; 3]> = world
            .iter()
            .filter(|p| {
                let (x, y, z) = (
                    f64::from(p[0]) - c.x,
                    f64::from(p[1]) - c.y,
                    f64::from(p[2]) - c.z,
                );
                x.abs() <= half && y * y + z * z <= CROP_RADIUS * CROP_RADIUS
            })
            .copied()
            .collect();
        // What the service knows of this crop once the belt is learned: the
        // structured belt constraint through the parts' origins and their
        // stable pose (the axis that points up in every one of them).
        let prior = belt_prior(&model, &truth.parts, &belt)?;
        for (k, (name, pts, prior)) in [
            ("full", &world, &full_prior),
            ("crop", &crop, &prior),
            ("crop, no prior", &crop, &Prior::NONE),
        ]
        .into_iter()
        .enumerate()
        {
            if !only.is_empty() && only != name {
                continue;
            }
            let r = timed(&model, pts, sensor, prior, runs);
            let (found, worst, mean, fp, unobs, deg) = score(&model, &r.est, &visible);
            println!(
                "| {seed} | {name} | {} | {found} / {} | {worst:.3} | {mean:.3} | {deg:.1} | {fp} | {unobs} | {:.1} | {:.1} | {:.1} + {:.1} |",
                pts.len(),
                visible.len(),
                r.wall_ms,
                r.cpu_ms,
                r.est.estimate_ms,
                r.est.refine_ms
            );
            if std::env::var_os("LOCATE_BENCH_VERBOSE").is_some() {
                println!("    stats {:?}", r.est.stats);
                for det in &r.est.detections {
                    let t = det.world_from_object.translation.vector;
                    println!(
                        "    det ({:.3}, {:.3}, {:.3}) score {:.2} yaw_obs {}",
                        t.x, t.y, t.z, det.score, det.yaw_observable
                    );
                }
            }
            let tot = &mut totals[k];
            tot.0 += found;
            tot.1 += visible.len();
            tot.2 += fp;
            tot.3 = tot.3.max(worst);
            tot.6 = tot.6.max(deg);
            tot.4 += r.wall_ms;
            tot.5 += r.cpu_ms;
        }
    }
    // Belt and fixture: the first seed's belt plus rotorcaps in five of the
    // fixture's slots (inside their collars), full scene.
    if only.is_empty() || only == "full" {
        let (mut scene, mut truth) = paper_cell_scene(1);
        for (k, (row, col)) in [(0, 0), (0, 3), (1, 1), (2, 2), (2, 0)]
            .into_iter()
            .enumerate()
        {
            let pose = layout.slot_pose(row, col, 0.7 * k as f64 + 0.2);
            truth.parts.push((scene.add_part(pose), pose));
        }
        let View {
            sensor,
            world,
            visible,
        } = view(&scene, &camera, RenderOptions::default().seed, &truth.parts);
        let r = timed(&model, &world, sensor, &full_prior, runs);
        let (found, worst, mean, fp, unobs, deg) = score(&model, &r.est, &visible);
        println!(
            "| 1+fixture | full | {} | {found} / {} | {worst:.3} | {mean:.3} | {deg:.1} | {fp} | {unobs} | {:.1} | {:.1} | {:.1} + {:.1} |",
            world.len(),
            visible.len(),
            r.wall_ms,
            r.cpu_ms,
            r.est.estimate_ms,
            r.est.refine_ms
        );
    }
    // The cell with no parts: every detection is a false positive. Searched
    // as a full-scene Locate searches it (`segment_and_locate` on the
    // organised cloud, whose pixel grid is the depth map verification reads),
    // at the camera's 640 × 480 and at 320 × 240 (the end-to-end tests'
    // size), whose coarser pixels blur a fixture's collar.
    if only.is_empty() || only == "full" {
        let (scene, _) = layout.static_scene();
        for (name, camera) in [
            ("empty cell", layout.camera()),
            ("empty cell, 320 × 240", layout.camera_sized(320, 240)),
        ] {
            let frame = render(
                &scene,
                &camera,
                &RenderOptions {
                    sensor: Sensor::from_env(),
                    ..RenderOptions::default()
                },
            );
            let (outcome, wall_ms, cpu_ms) = full_scene_locate(&model, &full_prior, &frame, runs)?;
            println!(
                "| - | {name} | {} | 0 / 0 | - | - | - | {} | - | {wall_ms:.1} | {cpu_ms:.1} | {:.1} + {:.1} |",
                outcome.points_in,
                outcome.detections.len(),
                outcome.estimate_ms,
                outcome.refine_ms
            );
            for det in &outcome.detections {
                let t = det.world_from_object.translation.vector;
                println!(
                    "    false positive at ({:.3}, {:.3}, {:.3}), score {:.2}",
                    t.x, t.y, t.z, det.score
                );
            }
        }
    }
    let n = seeds.max(1) as f64;
    for (k, name) in ["full", "crop", "crop, no prior"].into_iter().enumerate() {
        let t = totals[k];
        println!(
            "{name}: found {} / {} visible, worst ADD/D {:.3}, worst rotation error {:.1} deg, {} false positives, mean wall {:.1} ms, mean cpu {:.1} ms",
            t.0,
            t.1,
            t.3,
            t.6,
            t.2,
            t.4 / n,
            t.5 / n
        );
    }
    println!(
        "crop speed-up: wall {:.1}x, cpu {:.1}x (without the prior: wall {:.1}x, cpu {:.1}x)",
        totals[0].4 / totals[1].4.max(1e-9),
        totals[0].5 / totals[1].5.max(1e-9),
        totals[0].4 / totals[2].4.max(1e-9),
        totals[0].5 / totals[2].5.max(1e-9)
    );
    Ok(())
}

/// A rendered cell as the estimator takes it.
struct View {
    sensor: Point3<f32>,
    /// World-frame points, f32.
    world: Vec<[f32; 3]>,
    /// The poses of the `parts` seen with at least [`VISIBLE_POINTS`] points.
    visible: Vec<Isometry3<f64>>,
}

fn view(
    scene: &sim_harness::scene::Scene,
    camera: &sim_harness::camera::Camera,
    seed: u64,
    parts: &[(sim_harness::scene::ObjectId, Isometry3<f64>)],
) -> View {
    let frame = render(
        scene,
        camera,
        &RenderOptions {
            seed,
            sensor: Sensor::from_env(),
            ..RenderOptions::default()
        },
    );
    let t = frame.world_from_sensor.translation.vector;
    let counts = frame.points_per_object();
    View {
        sensor: Point3::new(t.x as f32, t.y as f32, t.z as f32),
        world: frame
            .world_points()
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect(),
        visible: parts
            .iter()
            .filter(|(id, _)| counts.get(id).copied().unwrap_or(0) >= VISIBLE_POINTS)
            .map(|(_, p)| *p)
            .collect(),
    }
}

/// A `LOCATE_MODE_FULL_SCENE` Locate of `frame` as the service runs it
/// (16 instances, no constraints): its outcome, and the median wall and the
/// mean CPU time (ms) of `runs` calls after one.
fn full_scene_locate(
    model: &PreparedModel,
    prior: &Prior,
    frame: &sim_harness::camera::DepthFrame,
    runs: usize,
) -> anyhow::Result<(LocateOutcome, f64, f64)> {
    let sensor_cloud = frame.to_sensor_cloud();
    let cloud = sensor_cloud.view()?;
    let segmenter = Segmenter::new(&[]);
    let call = || {
        segment_and_locate(
            model,
            &[],
            &segmenter,
            &cloud,
            &frame.world_from_sensor,
            LocateAsk {
                mode: LocateMode::FullScene,
                max_instances: 16,
                purpose: LocatePurpose::Inspect,
                resting: false,
            },
            &|_| *prior,
            &|_, _| Verdict::Keep(None),
            None,
            &|| false,
        )
        .map_err(|e| anyhow::anyhow!("{e}"))
    };
    let mut outcome = call()?;
    let mut walls = Vec::with_capacity(runs);
    let c0 = process_cpu_ms();
    for _ in 0..runs {
        let t = Instant::now();
        outcome = call()?;
        walls.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let cpu = (process_cpu_ms() - c0) / runs.max(1) as f64;
    walls.sort_by(f64::total_cmp);
    let wall = walls.get(walls.len() / 2).copied().unwrap_or(0.0);
    Ok((outcome, wall, cpu))
}

/// The structured prior of a belt learned from `parts`: the line along the
/// belt through their mean origin, and their common stable pose (u = Rᵀ z).
fn belt_prior(
    model: &PreparedModel,
    parts: &[(sim_harness::scene::ObjectId, Isometry3<f64>)],
    belt: &Belt,
) -> anyhow::Result<Prior> {
    let (constraint, stable) = learned_belt(belt, parts, CROP_RADIUS, 0.0)?;
    Ok(structured_prior(model, &constraint, &stable))
}
