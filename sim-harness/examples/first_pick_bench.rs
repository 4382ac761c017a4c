//! The first part to pick (issue 14.3) as the service searches it, without
//! the transport: `segment_and_locate` on the paper cell's organised
//! 640 × 480 cloud (16-byte points, sensor frame) with one belt source
//! constraint (ε learned from the part's radius), its structured prior, and
//! `Locate(PICK, max_instances N)` (1 by default).
//!
//! `cargo run --release -p sim-harness --example first_pick_bench -- [seeds] [runs] [max_instances]`
//!
//! Prints per seed the path, the detections (pose and score, for checking
//! that a performance-only change leaves them identical), the points
//! searched and the median segment / estimate / refine / total times of
//! `runs` calls after one warm-up. For profiling, `perf record` it.

use std::time::Instant;

use locus_server::segment::Segmenter;
use locus_server::segment_and_locate::{
    LocateAsk, LocateMode, LocatePurpose, Verdict, learned_epsilon, part_radius,
    segment_and_locate, structured_prior,
};
use nalgebra::Point3;
use sim_harness::camera::{RenderOptions, Sensor, render};
use sim_harness::cell::{CellLayout, learned_belt, paper_cell_scene};
use sim_harness::rotorcap::{RegisteredRotorcap, registered_rotorcap};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let seeds: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(5);
    let runs: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);
    let max_instances: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);

    let RegisteredRotorcap {
        model, full_prior, ..
    } = registered_rotorcap()?;
    let layout = CellLayout::paper();
    let belt = layout.belt;
    let camera = layout.camera();
    let mut all = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    let (mut cpu, mut min_totals) = (Vec::new(), Vec::new());
    println!(
        "| seed | path | points searched | regions | detections | segment ms | estimate ms | refine ms | total ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for seed in 1..=seeds {
        let (scene, truth) = paper_cell_scene(seed);
        let frame = render(
            &scene,
            &camera,
            &RenderOptions {
                seed,
                sensor: Sensor::from_env(),
                ..RenderOptions::default()
            },
        );
        let sensor_cloud = frame.to_sensor_cloud();
        let cloud = sensor_cloud.view()?;
        let (mut constraint, stable) = learned_belt(&belt, &truth.parts, 0.12, 0.002)?;
        constraint.epsilon = learned_epsilon(&constraint, part_radius(&model));
        let crop_prior = structured_prior(&model, &constraint, &stable);
        let constraints = vec![constraint];
        let segmenter = Segmenter::new(&constraints);
        let call = || {
            segment_and_locate(
                &model,
                &constraints,
                &segmenter,
                &cloud,
                &frame.world_from_sensor,
                LocateAsk {
                    mode: LocateMode::Auto,
                    max_instances,
                    purpose: LocatePurpose::Pick,
                    resting: true,
                },
                &|c| if c.is_some() { crop_prior } else { full_prior },
                &|_, c| Verdict::Keep(c.and_then(|c| c.stable_pose)),
                None,
                &|| false,
            )
            .map_err(|e| anyhow::anyhow!("{e}"))
        };
        if std::env::var_os("FIRST_PICK_STATS").is_some() {
            let seg = segmenter.segment(&cloud, &frame.world_from_sensor);
            let t = frame.world_from_sensor.translation.vector;
            let mut est = Default::default();
            for _ in 0..5 {
                est = locus_server::locate::locate(
                    &model,
                    &seg.regions[0].points,
                    Point3::new(t.x as f32, t.y as f32, t.z as f32),
                    &crop_prior,
                    &locus_server::locate::LocateParams {
                        max_instances: 2 * max_instances,
                        ..Default::default()
                    },
                );
            }
            let est: locus_server::locate::Estimate = est;
            println!(
                "    stats {:?} estimate {:.2} refine {:.2}",
                est.stats, est.estimate_ms, est.refine_ms
            );
        }
        let mut out = call()?;
        let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
        let c0 = sim_harness::output::process_cpu_ms();
        for _ in 0..runs {
            let t0 = Instant::now();
            out = call()?;
            t[3].push(t0.elapsed().as_secs_f64() * 1e3);
            t[0].push(out.segment_ms);
            t[1].push(out.estimate_ms);
            t[2].push(out.refine_ms);
        }
        cpu.push((sim_harness::output::process_cpu_ms() - c0) / runs.max(1) as f64);
        let m: Vec<f64> = t.iter().map(|v| median(v.clone())).collect();
        let min_total = t[3].iter().copied().fold(f64::INFINITY, f64::min);
        min_totals.push(min_total);
        for (a, v) in all.iter_mut().zip(t) {
            a.extend(v);
        }
        println!(
            "| {seed} | {:?} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} |",
            out.path,
            out.points_searched,
            out.regions_searched,
            out.detections.len(),
            m[0],
            m[1],
            m[2],
            m[3]
        );
        for d in &out.detections {
            let p = d.world_from_object.translation.vector;
            let q = d.world_from_object.rotation.coords;
            println!(
                "    det t ({:.6}, {:.6}, {:.6}) q ({:.6}, {:.6}, {:.6}, {:.6}) score {:.6} yaw_obs {}",
                p.x, p.y, p.z, q.x, q.y, q.z, q.w, d.score, d.yaw_observable
            );
        }
    }
    let m: Vec<f64> = all.into_iter().map(median).collect();
    println!(
        "all seeds, median: segment {:.2} ms, estimate {:.2} ms, refine {:.2} ms, total {:.2} ms; min total {:.2} ms; cpu {:.2} ms per call; {} threads",
        m[0],
        m[1],
        m[2],
        m[3],
        median(min_totals),
        median(cpu),
        rayon::current_num_threads()
    );
    Ok(())
}
