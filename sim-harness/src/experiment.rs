//! The paper's experiment (Section V-C): fill the fixture N times without and
//! N times with constraints, from the same seeds; CSV of every attempt and
//! every locate, the figures, and a summary beside the paper's numbers.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use locus_client::{LocusClient, pb};

use crate::scenario::Scenario;
use crate::sim::{
    CellConfig, CellSim, IterationRecord, Mode, ModelTruth, PlaceMethod, RunRecord, SimError,
    path_name, register_rotorcap,
};

/// Settings of an experiment.
#[derive(Clone, Debug)]
pub struct ExperimentConfig {
    /// Where parts come from.
    pub scenario: Scenario,
    /// Fills of the fixture per mode.
    pub repetitions: usize,
    /// Camera width (pixels).
    pub width: u32,
    /// Camera height (pixels).
    pub height: u32,
    /// Repetition `r` uses seed `seed + r` in both modes.
    pub seed: u64,
    /// Attempts before a fill gives up.
    pub max_iterations: usize,
    /// The depth-sensor model (the structured-light one by default).
    pub sensor: crate::camera::Sensor,
    /// How frames go to the server: clouds or depth images.
    pub wire: crate::sim::Wire,
    /// `LocateRequest.max_instances` of every locate (0: the server's 16).
    pub max_instances: u32,
}

impl ExperimentConfig {
    /// Attempts of a fill when every pick succeeds: one per slot.
    #[must_use]
    pub fn expected_iterations(&self) -> u64 {
        (2 * self.repetitions * 12) as u64
    }
}

/// Every fill of an experiment.
#[derive(Clone, Debug)]
pub struct Experiment {
    /// The settings.
    pub config: ExperimentConfig,
    /// One per repetition and mode.
    pub runs: Vec<RunRecord>,
}

/// Runs the experiment against the server at `url`. Each fill uses its own
/// object type (`rotorcap-<stamp>-r<rep>-<mode>`, the rotorcap's STL
/// registered for it), so fills learn from scratch on a shared server.
/// `on_iteration` sees every attempt (for a progress bar).
///
/// # Errors
/// When the server cannot be reached or an RPC fails.
pub async fn run_experiment(
    url: &str,
    config: &ExperimentConfig,
    mut on_iteration: impl FnMut(&IterationRecord),
) -> Result<Experiment, SimError> {
    let client = LocusClient::connect(url)
        .await
        .map_err(|source| SimError::Rpc {
            rpc: "connect",
            source,
        })?;
    let stamp = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let mut runs = Vec::new();
    for repetition in 0..config.repetitions {
        for mode in Mode::BOTH {
            let mut client = client.clone();
            let object_type = format!("rotorcap-{stamp}-r{repetition}-{}", mode.name());
            let info = register_rotorcap(&mut client, &object_type).await?;
            let model = ModelTruth::rotorcap(Some(&info));
            let cell = CellConfig {
                scenario: config.scenario,
                width: config.width,
                height: config.height,
                seed: config.seed + repetition as u64,
                max_iterations: config.max_iterations,
                sensor: config.sensor,
                wire: config.wire,
                max_instances: config.max_instances,
            };
            let sim = CellSim::new(client, &cell, mode, repetition, object_type, model);
            runs.push(sim.run(&mut on_iteration).await?);
        }
    }
    Ok(Experiment {
        config: config.clone(),
        runs,
    })
}

fn place_name(p: Option<PlaceMethod>) -> &'static str {
    match p {
        None => "",
        Some(PlaceMethod::Vision) => "vision",
        Some(PlaceMethod::Learned) => "learned",
    }
}

/// The header of `iterations.csv`.
pub const ITERATIONS_HEADER: &str = "repetition,mode,iteration,locate_ms,segment_ms,estimate_ms,\
points_in,points_searched,path,found,success,pick_place_s,category,rtt_ms,add_mm,place,locates,refills";

/// The header of `locates.csv`.
pub const LOCATES_HEADER: &str = "repetition,mode,iteration,path,locate_ms,rtt_ms,segment_ms,\
estimate_ms,refine_ms,points_in,points_searched,detections,pickable,category,\
dropped_stable_pose,dropped_blacklist";

impl Experiment {
    /// Every attempt as CSV (`estimate_ms` is estimate + refine).
    #[must_use]
    pub fn iterations_csv(&self) -> String {
        let mut out = format!("{ITERATIONS_HEADER}\n");
        for i in self.runs.iter().flat_map(|r| &r.iterations) {
            let _ = writeln!(
                out,
                "{},{},{},{:.3},{:.3},{:.3},{},{},{},{},{},{:.3},{},{:.3},{},{},{},{}",
                i.repetition,
                i.mode.name(),
                i.iteration,
                i.locate_ms,
                i.segment_ms,
                i.estimate_ms,
                i.points_in,
                i.points_searched,
                path_name(i.path),
                i.found,
                i.success,
                i.pick_place_s,
                i.category.name(),
                i.rtt_ms,
                i.add_mm.map_or(String::new(), |a| format!("{a:.2}")),
                place_name(i.place),
                i.locates,
                i.refills,
            );
        }
        out
    }

    /// Every locate as CSV.
    #[must_use]
    pub fn locates_csv(&self) -> String {
        let mut out = format!("{LOCATES_HEADER}\n");
        for l in self.runs.iter().flat_map(|r| &r.locates) {
            let _ = writeln!(
                out,
                "{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{},{},{},{},{}",
                l.repetition,
                l.mode.name(),
                l.iteration,
                path_name(l.path),
                l.locate_ms,
                l.rtt_ms,
                l.segment_ms,
                l.estimate_ms,
                l.refine_ms,
                l.points_in,
                l.points_searched,
                l.detections,
                l.pickable,
                l.category.name(),
                l.dropped_stable_pose,
                l.dropped_blacklist,
            );
        }
        out
    }

    /// The figures the summary compares with the paper's.
    #[must_use]
    pub fn summary(&self) -> Summary {
        let runs = |m: Mode| self.runs.iter().filter(move |r| r.mode == m);
        let per_fill = |m: Mode, f: &dyn Fn(&RunRecord) -> f64| {
            let v: Vec<f64> = runs(m).map(f).collect();
            mean(&v)
        };
        let estimate = |l: &crate::sim::LocateRecord| l.estimate_ms + l.refine_ms;
        let full: Vec<f64> = runs(Mode::WithoutConstraints)
            .flat_map(|r| &r.locates)
            .map(estimate)
            .collect();
        let crop: Vec<&crate::sim::LocateRecord> = runs(Mode::WithConstraints)
            .flat_map(|r| &r.locates)
            .filter(|l| l.path == pb::LocatePath::Constraint)
            .collect();
        let side = |m: Mode| SideSummary {
            fills: runs(m).count(),
            full_fills: runs(m).filter(|r| r.fixture_full).count(),
            attempts: per_fill(m, &|r| r.iterations.len() as f64),
            failed_picks: per_fill(m, &|r| {
                r.iterations
                    .iter()
                    .filter(|i| !i.success && i.add_mm.is_some())
                    .count() as f64
            }),
            locates: per_fill(m, &|r| r.locates.len() as f64),
            locate_s: per_fill(m, &|r| {
                r.locates.iter().map(|l| l.locate_ms).sum::<f64>() / 1e3
            }),
            cycle_s: per_fill(m, &|r| r.iterations.iter().map(|i| i.pick_place_s).sum()),
            learned_places: per_fill(m, &|r| {
                r.iterations
                    .iter()
                    .filter(|i| i.place == Some(PlaceMethod::Learned))
                    .count() as f64
            }),
        };
        Summary {
            without: side(Mode::WithoutConstraints),
            with: side(Mode::WithConstraints),
            estimate_full_ms: mean(&full),
            estimate_crop_ms: mean(&crop.iter().map(|l| estimate(l)).collect::<Vec<_>>()),
            crop_locates: crop.len(),
            points_in: mean(&crop.iter().map(|l| l.points_in as f64).collect::<Vec<_>>()),
            points_searched: mean(
                &crop
                    .iter()
                    .map(|l| l.points_searched as f64)
                    .collect::<Vec<_>>(),
            ),
        }
    }

    /// Writes `iterations.csv`, `locates.csv`, `summary.txt` and the plots
    /// into `dir` (created when missing); returns the files.
    ///
    /// # Errors
    /// When a file cannot be written.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, Box<dyn std::error::Error>> {
        std::fs::create_dir_all(dir)?;
        let mut files = Vec::new();
        for (name, text) in [
            ("iterations.csv", self.iterations_csv()),
            ("locates.csv", self.locates_csv()),
            ("summary.txt", self.report()),
        ] {
            let path = dir.join(name);
            std::fs::write(&path, text)?;
            files.push(path);
        }
        files.extend(crate::plots::write_plots(dir, &self.runs)?);
        Ok(files)
    }

    /// The summary table and what was learned, as printed.
    #[must_use]
    pub fn report(&self) -> String {
        let c = &self.config;
        let s = self.summary();
        let mut out = String::new();
        let _ = writeln!(
            out,
            "scenario {}: {} fill(s) each way, camera {}x{}, seeds {}..{}",
            c.scenario,
            c.repetitions,
            c.width,
            c.height,
            c.seed,
            c.seed + c.repetitions.max(1) as u64 - 1
        );
        out.push_str(&s.table());
        let _ = writeln!(out, "learned (last fill with constraints):");
        if let Some(run) = self
            .runs
            .iter()
            .rev()
            .find(|r| r.mode == Mode::WithConstraints)
        {
            for k in &run.constraints {
                let _ = writeln!(
                    out,
                    "  {:<32} {:<8} support {:>3}  rms {:.1} mm{}",
                    k.id,
                    kind_name(k.kind()),
                    k.support,
                    k.rms_residual * 1e3,
                    if k.structured {
                        "  structured"
                    } else {
                        "  unstructured"
                    }
                );
            }
            let _ = writeln!(out, "  stable poses: {}", run.stable_poses.len());
        }
        out
    }
}

/// The name of a constraint kind.
#[must_use]
pub fn kind_name(kind: pb::ConstraintKind) -> &'static str {
    match kind {
        pb::ConstraintKind::Unspecified => "?",
        pb::ConstraintKind::Point => "point",
        pb::ConstraintKind::Belt => "belt",
        pb::ConstraintKind::Table => "table",
        pb::ConstraintKind::Fixture => "fixture",
    }
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Per-mode means over fills.
#[derive(Clone, Debug)]
pub struct SideSummary {
    /// Fills run.
    pub fills: usize,
    /// Fills that ended with the fixture full.
    pub full_fills: usize,
    /// Pick-and-place attempts per fill.
    pub attempts: f64,
    /// Failed picks per fill.
    pub failed_picks: f64,
    /// Locate calls per fill.
    pub locates: f64,
    /// Locate time per fill (s).
    pub locate_s: f64,
    /// Simulated time per fill (s).
    pub cycle_s: f64,
    /// Places that used the learned fixture, per fill.
    pub learned_places: f64,
}

/// The experiment's figures.
#[derive(Clone, Debug)]
pub struct Summary {
    /// Without constraints.
    pub without: SideSummary,
    /// With constraints.
    pub with: SideSummary,
    /// Pose estimation (estimate + refine) per full-scene locate, ms.
    pub estimate_full_ms: f64,
    /// Pose estimation per locate on the constraint path, ms.
    pub estimate_crop_ms: f64,
    /// Locates that took the constraint path.
    pub crop_locates: usize,
    /// Mean points in the cloud of constraint-path locates.
    pub points_in: f64,
    /// Mean points those searched.
    pub points_searched: f64,
}

impl Summary {
    /// Full-scene over crop pose-estimation time (the paper's ~5×).
    #[must_use]
    pub fn estimate_speedup(&self) -> f64 {
        self.estimate_full_ms / self.estimate_crop_ms
    }

    /// Locate time per fill, without over with (the paper's ~2×).
    #[must_use]
    pub fn locate_speedup(&self) -> f64 {
        self.without.locate_s / self.with.locate_s
    }

    /// How much shorter a fill is with constraints (the paper's ~25 %).
    #[must_use]
    pub fn cycle_gain(&self) -> f64 {
        1.0 - self.with.cycle_s / self.without.cycle_s
    }

    /// The table, ours beside the paper's.
    #[must_use]
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "{:<36} {:>14} {:>12}   detail", "", "paper", "ours");
        let _ = writeln!(
            out,
            "{:<36} {:>14} {:>11.1}x   {:.1} ms full scene vs {:.1} ms on the crop ({} crop locates, {:.0} of {:.0} points)",
            "pose estimation, crop vs full",
            "~5x faster",
            self.estimate_speedup(),
            self.estimate_full_ms,
            self.estimate_crop_ms,
            self.crop_locates,
            self.points_searched,
            self.points_in
        );
        let _ = writeln!(
            out,
            "{:<36} {:>14} {:>11.1}x   {:.2} s vs {:.2} s per fill",
            "locate time, without vs with",
            "~2x faster",
            self.locate_speedup(),
            self.without.locate_s,
            self.with.locate_s
        );
        let _ = writeln!(
            out,
            "{:<36} {:>14} {:>11.1}%   {:.1} s vs {:.1} s per fill (pick 2 s, place 2 s, failed pick +6 s)",
            "pick-and-place cycle, with vs without",
            "~25% faster",
            100.0 * self.cycle_gain(),
            self.without.cycle_s,
            self.with.cycle_s
        );
        for (name, s) in [
            ("without constraints", &self.without),
            ("with constraints", &self.with),
        ] {
            let _ = writeln!(
                out,
                "{name:<20} fills {} (full {}), per fill: {:.1} attempts, {:.1} failed picks, {:.1} locates, {:.1} learned-fixture places",
                s.fills, s.full_fills, s.attempts, s.failed_picks, s.locates, s.learned_places
            );
        }
        out
    }
}
