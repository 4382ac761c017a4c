//! Does Locate find any part a user registers? For each part of the corpus
//! × scene category × seed: register the part's file through the server's
//! own path (`locus_server::mesh::parse` in the file's units, then
//! `PreparedModel::prepare` with `ModelParams::default()`, as RegisterModel
//! does), render the scene through the sensor model (structured light
//! unless `--sensor ideal`), and run the service's `LOCATE_MODE_FULL_SCENE`
//! path (`segment_and_locate::segment_and_locate`, no constraints, the default 16
//! instances) on the organised `point_step` 16 cloud, in process.
//!
//! Detections are matched to the truth greedily, best score first, by ADD
//! (ADD-S for a symmetric part) < 0.1 D. Recall is over the instances at
//! least 25 % visible (50 % in the bin); a detection matching no instance
//! is a false positive (on the trap scenes every detection is); one that
//! matches an instance below the visibility bar counts neither way.
//!
//! ```text
//! cargo run --release -p sim-harness --example generality_bench -- \
//!     [--seeds N] [--category NAME] [--part NAME] [--sensor ideal|realistic] \
//!     [--held-out-seeds M] [--csv PATH] [--resting] [--diagnose PATH]
//! ```
//!
//! Tuning seeds are 1..=N (N = 10 by default), held-out seeds
//! 1001..=1000+M (M = 5 by default, 0 for none); the held-out part is
//! reported in its own tables. `--resting` applies the resting rule (the
//! request field `resting`) outside the bin. The CSV has one row per instance and one
//! per unmatched detection. `--diagnose` also traces every counted instance
//! through the estimator's stages (`locate::diagnose`) into a second CSV.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, bail};
use locus_server::locate::{ModelParams, PreparedModel, Prior};
use locus_server::model_registry::predict;
use locus_server::segment::Segmenter;
use locus_server::segment_and_locate::{
    LocateAsk, LocateMode, LocateOutcome, LocatePurpose, Verdict, segment_and_locate,
};
use locus_server::segment_and_locate::{RESTING_TOLERANCE_DEG, RestingRule, resting_axes};
use locus_server::stable_pose::predicted::PredictedStablePoses;
use nalgebra::{Isometry3, Point3};
use sim_harness::camera::{RenderOptions, Sensor};
use sim_harness::output::process_cpu_ms;
use sim_harness::parts::{Part, corpus};
use sim_harness::scenes::{Category, SceneCase, generate};

/// The service's default `max_instances`.
const MAX_INSTANCES: usize = 16;
/// A detection matches an instance below this ADD (or ADD-S) ÷ D.
const MATCH: f64 = 0.1;

struct Args {
    seeds: u64,
    category: Option<Category>,
    part: Option<String>,
    sensor: Sensor,
    csv: String,
    held_out_seeds: u64,
    resting: bool,
    diagnose: Option<String>,
}

fn args() -> anyhow::Result<Args> {
    let mut a = Args {
        seeds: 10,
        category: None,
        part: None,
        sensor: Sensor::from_env(),
        csv: "generality_bench.csv".into(),
        held_out_seeds: 5,
        resting: false,
        diagnose: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--seeds" => a.seeds = value()?.parse()?,
            "--category" => {
                let v = value()?;
                a.category = Some(Category::from_name(&v).with_context(|| {
                    format!(
                        "unknown category {v}; one of {:?}",
                        Category::ALL.map(Category::name)
                    )
                })?);
            }
            "--part" => a.part = Some(value()?),
            "--sensor" => {
                let v = value()?;
                a.sensor = Sensor::from_name(&v).with_context(|| format!("unknown sensor {v}"))?;
            }
            "--csv" => a.csv = value()?,
            "--held-out-seeds" => a.held_out_seeds = value()?.parse()?,
            "--resting" => a.resting = true,
            "--diagnose" => a.diagnose = Some(value()?),
            other => bail!("unknown argument {other}"),
        }
    }
    Ok(a)
}

/// The part registered as RegisterModel registers it, with the stable poses
/// it predicts from the mesh.
fn register(part: &Part) -> anyhow::Result<(PreparedModel, PredictedStablePoses)> {
    let mesh = part.parse_file()?;
    let model = PreparedModel::prepare(&mesh.vertices, &mesh.triangles, &ModelParams::default())?;
    let (predicted, _) = predict(&mesh, &model);
    Ok((model, predicted))
}

/// About 600 area-uniform surface samples of the part (object frame, m),
/// from a fixed stream: the points ADD and ADD-S average over.
fn samples(part: &Part) -> Vec<Point3<f64>> {
    use rand::Rng;
    let m = &part.mesh;
    let areas: Vec<f64> = m
        .indices
        .iter()
        .map(|&[a, b, c]| {
            let [a, b, c] = [a, b, c].map(|i| m.vertices[i as usize].coords.cast::<f64>());
            0.5 * (b - a).cross(&(c - a)).norm()
        })
        .collect();
    let total: f64 = areas.iter().sum();
    let mut cumulative = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for a in &areas {
        acc += a / total;
        cumulative.push(acc);
    }
    let mut rng = rand_pcg::Pcg32::new(7, 7);
    (0..600)
        .map(|_| {
            let r: f64 = rng.random();
            let t = cumulative.partition_point(|&c| c < r).min(areas.len() - 1);
            let [a, b, c] = m.indices[t].map(|i| m.vertices[i as usize].coords.cast::<f64>());
            let (mut u, mut v): (f64, f64) = (rng.random(), rng.random());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            Point3::from(a + (b - a) * u + (c - a) * v)
        })
        .collect()
}

/// ADD (mean distance of corresponding points) or, for a symmetric part,
/// ADD-S (mean distance to the nearest point of the other pose), m.
fn pose_error(pts: &[Point3<f64>], symmetric: bool, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let n = pts.len().max(1) as f64;
    if !symmetric {
        return pts.iter().map(|p| (a * p - b * p).norm()).sum::<f64>() / n;
    }
    let other: Vec<Point3<f64>> = pts.iter().map(|p| b * p).collect();
    pts.iter()
        .map(|p| {
            let q = a * p;
            other
                .iter()
                .map(|o| (o - q).norm_squared())
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        })
        .sum::<f64>()
        / n
}

/// Counts of one table cell.
#[derive(Default, Clone)]
struct Tally {
    scenes: usize,
    found: usize,
    counted: usize,
    false_pos: usize,
    walls: Vec<f64>,
    cpu: f64,
}

impl Tally {
    fn add(&mut self, o: &Tally) {
        self.scenes += o.scenes;
        self.found += o.found;
        self.counted += o.counted;
        self.false_pos += o.false_pos;
        self.walls.extend(&o.walls);
        self.cpu += o.cpu;
    }

    fn row(&self, name: &str) -> String {
        let mut w = self.walls.clone();
        w.sort_by(f64::total_cmp);
        let p = |q: f64| {
            if w.is_empty() {
                0.0
            } else {
                w[((w.len() - 1) as f64 * q).round() as usize]
            }
        };
        let recall = if self.counted == 0 {
            "–".to_owned()
        } else {
            format!("{:.1} %", 100.0 * self.found as f64 / self.counted as f64)
        };
        format!(
            "| {name} | {} | {} / {} | {recall} | {} | {:.0} | {:.0} | {:.0} |",
            self.scenes,
            self.found,
            self.counted,
            self.false_pos,
            p(0.5),
            p(0.9),
            self.cpu / self.scenes.max(1) as f64
        )
    }
}

const HEADER: &str = "| | scenes | found / counted | recall | false pos. | wall p50 ms | wall p90 ms | cpu ms / scene |\n|---|---|---|---|---|---|---|---|";

/// Locates the part in the case's cloud as a full-scene Locate does, and
/// scores it; appends its CSV rows.
fn run_case(
    part: &Part,
    model: &PreparedModel,
    predicted: &PredictedStablePoses,
    resting: bool,
    pts: &[Point3<f64>],
    case: &SceneCase,
    csv: &mut String,
) -> anyhow::Result<Tally> {
    let d = part.diameter();
    let centre = Point3::from(
        pts.iter().map(|p| p.coords).sum::<nalgebra::Vector3<f64>>() / pts.len().max(1) as f64,
    );
    let sensor_cloud = case.frame.to_sensor_cloud();
    let cloud = sensor_cloud.view()?;
    let segmenter = Segmenter::new(&[]);
    let c0 = process_cpu_ms();
    let t0 = Instant::now();
    let outcome: LocateOutcome = segment_and_locate(
        model,
        &[],
        &segmenter,
        &cloud,
        &case.frame.world_from_sensor,
        LocateAsk {
            mode: LocateMode::FullScene,
            max_instances: MAX_INSTANCES,
            purpose: LocatePurpose::Inspect,
            resting,
        },
        &|_| Prior {
            resting: resting_axes(predicted),
            ..Prior::NONE
        },
        &|_, _| Verdict::Keep(None),
        // `--resting`: as a Locate with `resting` set, except in the bin.
        (resting && case.category != Category::Bin).then_some(RestingRule {
            poses: predicted,
            up: nalgebra::Vector3::z_axis(),
            tolerance: RESTING_TOLERANCE_DEG.to_radians(),
        }),
        &|| false,
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let cpu = process_cpu_ms() - c0;
    let symmetric = part.symmetry.is_symmetric();
    // ADD (ADD-S for a symmetric part) between two poses, ÷ D.
    let error = |a: &Isometry3<f64>, b: &Isometry3<f64>| pose_error(pts, symmetric, a, b) / d;
    let min_visible = case.category.min_visible();
    let mut taken = vec![false; case.instances.len()];
    let mut det_match: Vec<Option<(usize, f64)>> = vec![None; outcome.detections.len()];
    // Best score first (the outcome is sorted so): each takes the unmatched
    // instance it is nearest to, if within 0.1 D.
    for (k, det) in outcome.detections.iter().enumerate() {
        let mut best: Option<(usize, f64)> = None;
        for (i, inst) in case.instances.iter().enumerate() {
            if taken[i] {
                continue;
            }
            // Centres, not mesh origins: a pin's origin at one end is a
            // diameter away from its flipped twin, which ADD-S counts right.
            let apart = (det.world_from_object * centre - inst.world_from_object * centre).norm();
            if apart > 0.6 * d {
                continue;
            }
            let e = error(&det.world_from_object, &inst.world_from_object);
            if e < MATCH && best.is_none_or(|(_, b)| e < b) {
                best = Some((i, e));
            }
        }
        if let Some((i, e)) = best {
            taken[i] = true;
            det_match[k] = Some((i, e));
        }
    }
    let mut t = Tally {
        scenes: 1,
        walls: vec![wall],
        cpu,
        ..Tally::default()
    };
    for (i, inst) in case.instances.iter().enumerate() {
        let hit = det_match
            .iter()
            .enumerate()
            .find_map(|(k, m)| m.filter(|(j, _)| *j == i).map(|(_, e)| (k, e)));
        let counted = inst.visible_fraction >= min_visible;
        if counted {
            t.counted += 1;
            t.found += usize::from(hit.is_some());
        }
        // Nearest detection's error, for the misses too.
        let nearest = outcome
            .detections
            .iter()
            .map(|det| error(&det.world_from_object, &inst.world_from_object))
            .fold(f64::INFINITY, f64::min);
        let score = hit.map_or(f64::NAN, |(k, _)| outcome.detections[k].score);
        let _ = writeln!(
            csv,
            "{},{},{},instance,{:.3},{},{},{},{:.4},{:.3},{:.1}",
            part.name,
            case.category.name(),
            case.seed,
            inst.visible_fraction,
            inst.points,
            counted,
            hit.is_some(),
            hit.map_or(nearest, |(_, e)| e),
            score,
            wall
        );
    }
    for (k, m) in det_match.iter().enumerate() {
        if m.is_none() {
            t.false_pos += 1;
            let det = &outcome.detections[k];
            let nearest = case
                .instances
                .iter()
                .map(|inst| error(&det.world_from_object, &inst.world_from_object))
                .fold(f64::INFINITY, f64::min);
            let p = det.world_from_object.translation.vector;
            let _ = writeln!(
                csv,
                "{},{},{},false_positive,,,,false,{:.4},{:.3},{:.1},{:.3},{:.3},{:.3}",
                part.name,
                case.category.name(),
                case.seed,
                nearest,
                det.score,
                wall,
                p.x,
                p.y,
                p.z
            );
        }
    }
    // A detection that matched an instance below the bar counts neither way.
    Ok(t)
}

/// One `--diagnose` row per counted instance of the case.
fn trace_case(
    part: &Part,
    model: &PreparedModel,
    predicted: &PredictedStablePoses,
    pts: &[Point3<f64>],
    case: &SceneCase,
    out: &mut String,
) {
    let sensor_cloud = case.frame.to_sensor_cloud();
    let Ok(cloud) = sensor_cloud.view() else {
        return;
    };
    let world = locus_server::cloud::to_world(&cloud, &case.frame.world_from_sensor);
    let d = part.diameter();
    let o = case
        .frame
        .world_from_sensor
        .translation
        .vector
        .cast::<f32>();
    let symmetric = part.symmetry.is_symmetric();
    let min_visible = case.category.min_visible();
    let counted: Vec<_> = case
        .instances
        .iter()
        .filter(|i| i.visible_fraction >= min_visible)
        .collect();
    let truths: Vec<Isometry3<f64>> = counted.iter().map(|i| i.world_from_object).collect();
    let (traces, detections) = locus_server::locate::diagnose::diagnose(
        model,
        &world.points,
        Point3::from(o),
        &Prior {
            resting: resting_axes(predicted),
            ..Prior::NONE
        },
        &locus_server::locate::LocateParams::default(),
        &truths,
        &|a, b| pose_error(pts, symmetric, a, b),
    );
    for (inst, t) in counted.iter().zip(&traces) {
        let _ = writeln!(
            out,
            "{},{},{},{:.3},{},{},{},{:.4},{},{:.3},{},{:.4},{},{:.4},{},{}",
            part.name,
            case.category.name(),
            case.seed,
            inst.visible_fraction,
            inst.points,
            t.on_part,
            t.in_blob,
            t.cluster_err,
            t.cluster_rank,
            t.cluster_share,
            t.clusters_in_blob,
            t.refined_err,
            t.refined,
            t.truth_err,
            t.truth,
            judged_cols(&t.truth_judged),
        );
    }
    // Each detection, as "tp" (within the match bound of an instance) or "fp".
    for det in &detections {
        let e = case
            .instances
            .iter()
            .map(|i| pose_error(pts, symmetric, &det.world_from_object, &i.world_from_object) / d)
            .fold(f64::INFINITY, f64::min);
        let kind = if e < MATCH { "det_tp" } else { "det_fp" };
        let _ = writeln!(
            out,
            "{},{},{},{kind},,,,{e:.4},,{:.3},,,{},,,{}",
            part.name,
            case.category.name(),
            case.seed,
            det.score,
            det.judged.verdict,
            judged_cols(&det.judged),
        );
    }
}

fn judged_cols(j: &locus_server::locate::diagnose::Judged) -> String {
    let (a, b) = j.outline.unwrap_or((0, 0));
    let t = j.tally;
    let f = j.face.unwrap_or_default();
    format!(
        "{},{},{},{},{},{},{},{a},{b},{:.2},{:.4},{:.4},{:.4}",
        t[0],
        t[1],
        t[2],
        t[3],
        t[4],
        t[5],
        t[6],
        f.share,
        f.offset,
        f.reach,
        f.hole_step.unwrap_or(f32::NAN)
    )
}

fn main() -> anyhow::Result<()> {
    let a = args()?;
    let parts = corpus();
    let chosen: Vec<&Part> = parts
        .iter()
        .filter(|p| a.part.as_deref().is_none_or(|n| n == p.name))
        .collect();
    if chosen.is_empty() {
        bail!(
            "unknown part; one of {:?}",
            parts.iter().map(|p| p.name).collect::<Vec<_>>()
        );
    }
    let categories: Vec<Category> = Category::ALL
        .into_iter()
        .filter(|c| a.category.is_none_or(|x| x == *c))
        .collect();
    let options = RenderOptions {
        sensor: a.sensor,
        ..RenderOptions::default()
    };
    println!(
        "generality bench: {} parts × {} categories × ({} tuning + {} held-out seeds), sensor {:?}, {} threads",
        chosen.len(),
        categories.len(),
        a.seeds,
        a.held_out_seeds,
        a.sensor,
        rayon::current_num_threads()
    );
    let mut csv = String::from(
        "part,category,seed,row,visible_fraction,points,counted,matched,add_over_d,score,wall_ms,x,y,z\n",
    );
    // (held-out part, held-out seeds) → category → part → tally
    type Cells = BTreeMap<(bool, bool), BTreeMap<(usize, &'static str), Tally>>;
    let mut by_category: Cells = BTreeMap::new();
    let mut by_part: Cells = BTreeMap::new();
    let started = Instant::now();
    let mut diag = String::from(
        "part,category,seed,visible_fraction,points,on_part,in_blob,cluster_err,cluster_rank,cluster_share,clusters_in_blob,refined_err,refined,truth_err,truth,visible,inliers,violations,occluded,unknown,edge,near,judged,flush,share,offset,reach,hole_step\n",
    );
    for part in &chosen {
        let t = Instant::now();
        let (model, predicted) =
            register(part).with_context(|| format!("registering {}", part.name))?;
        println!(
            "{}: D {:.1} mm (server {:.1} mm), {:?}, {} stable poses ({} predicted), prepared in {:.0} ms, server symmetry axis {:?}",
            part.name,
            part.diameter() * 1e3,
            model.diameter() * 1e3,
            part.symmetry,
            part.stable_poses.len(),
            predicted.poses().len(),
            t.elapsed().as_secs_f64() * 1e3,
            model.symmetry_axis().map(|v| [v.x, v.y, v.z])
        );
        let pts = samples(part);
        let seed_sets: Vec<(bool, Vec<u64>)> = vec![
            (false, (1..=a.seeds).collect()),
            (true, (1001..=1000 + a.held_out_seeds).collect()),
        ];
        for (held_seeds, seeds) in &seed_sets {
            for (ci, category) in categories.iter().enumerate() {
                for &seed in seeds {
                    let case = generate(*category, part, &parts, seed, &options);
                    let tally =
                        run_case(part, &model, &predicted, a.resting, &pts, &case, &mut csv)?;
                    if a.diagnose.is_some() {
                        trace_case(part, &model, &predicted, &pts, &case, &mut diag);
                    }
                    let key = (part.held_out, *held_seeds);
                    by_category
                        .entry(key)
                        .or_default()
                        .entry((ci, category.name()))
                        .or_default()
                        .add(&tally);
                    let pi = parts.iter().position(|p| p.name == part.name).unwrap_or(0);
                    by_part
                        .entry(key)
                        .or_default()
                        .entry((pi, part.name))
                        .or_default()
                        .add(&tally);
                }
            }
        }
    }
    std::fs::write(&a.csv, &csv).with_context(|| format!("writing {}", a.csv))?;
    if let Some(path) = &a.diagnose {
        std::fs::write(path, &diag).with_context(|| format!("writing {path}"))?;
    }
    for ((held_part, held_seeds), cells) in &by_category {
        let title = match (held_part, held_seeds) {
            (false, false) => "tuning parts, tuning seeds",
            (false, true) => "tuning parts, held-out seeds",
            (true, false) => "held-out part, tuning seeds",
            (true, true) => "held-out part, held-out seeds",
        };
        println!("\n### per category — {title}\n");
        println!("{}", HEADER.replacen("| |", "| category |", 1));
        let mut all = Tally::default();
        for ((_, name), t) in cells {
            println!("{}", t.row(name));
            all.add(t);
        }
        println!("{}", all.row("**all**"));
        if let Some(parts_cells) = by_part.get(&(*held_part, *held_seeds)) {
            println!("\n### per part — {title}\n");
            println!("{}", HEADER.replacen("| |", "| part |", 1));
            for ((_, name), t) in parts_cells {
                println!("{}", t.row(name));
            }
        }
    }
    println!(
        "\n{} written; total {:.0} s",
        a.csv,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
