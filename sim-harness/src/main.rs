//! `locus-sim`: the simulated robot cell. Runs the paper's experiment and
//! its variations against a Locus server (embedded on a temp dir, or
//! `--server`), and load-tests a server with many simulated cells.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context as _, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use sim_harness::camera::Sensor;
use sim_harness::experiment::{ExperimentConfig, run_experiment};
use sim_harness::load::{LoadConfig, run_load};
use sim_harness::scenario::Scenario;

#[derive(Parser, Debug)]
#[command(name = "locus-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Fill the fixture N times without and N times with constraints (paper
    /// V-C); write CSV and plots, print the summary beside the paper's.
    Experiment(ExperimentArgs),
    /// A short experiment (2 fills each way, 640x480) with plots in ./out.
    Demo(DemoArgs),
    /// N concurrent simulated cells against one loopback server: events and
    /// locates, throughput and latency percentiles per RPC.
    Load(LoadArgs),
}

#[derive(Args, Debug, Clone)]
struct ServerArgs {
    /// A running server, e.g. http://127.0.0.1:50051. Without it an
    /// embedded server runs on a temp dir.
    #[arg(long, env = "LOCUS_SIM_SERVER")]
    server: Option<String>,
}

#[derive(Args, Debug)]
struct ExperimentArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Where parts come from.
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    scenario: Scenario,
    /// Fills of the fixture per mode.
    #[arg(long, short = 'n', default_value_t = 10)]
    repetitions: usize,
    /// Camera resolution, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x480", value_parser = parse_size)]
    camera: (u32, u32),
    /// Seed of repetition 0 (repetition r uses seed + r, in both modes).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory of CSV, summary and plots.
    #[arg(long, default_value = "out/experiment")]
    out: PathBuf,
    /// Attempts before a fill gives up.
    #[arg(long, default_value_t = 40)]
    max_iterations: usize,
    /// `max_instances` of every Locate: 1 asks for the first part only
    /// (issue 14.3); 0 is the server's 16.
    #[arg(long, default_value_t = 0)]
    max_instances: u32,
    #[command(flatten)]
    sensor: SensorArgs,
}

#[derive(Args, Debug, Clone)]
struct SensorArgs {
    /// The depth-sensor model: `realistic` (structured light: depth-squared
    /// noise, dropouts, flying pixels, quantisation) or `ideal` (1 mm
    /// Gaussian noise only).
    #[arg(long, env = "LOCUS_SENSOR", default_value = "realistic", value_parser = parse_sensor)]
    sensor: Sensor,
    /// How frames go to the server: `cloud` (16-byte points) or `depth`
    /// (a 16UC1 depth image in mm with the camera's intrinsics).
    #[arg(long, env = "LOCUS_WIRE", value_enum, default_value = "cloud")]
    wire: sim_harness::sim::Wire,
}

fn parse_sensor(s: &str) -> Result<Sensor, String> {
    Sensor::from_name(s).ok_or_else(|| format!("{s:?} is not a sensor: ideal or realistic"))
}

#[derive(Args, Debug)]
struct DemoArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Where parts come from.
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    scenario: Scenario,
    /// Output directory.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    #[command(flatten)]
    sensor: SensorArgs,
}

#[derive(Args, Debug)]
struct LoadArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Concurrent simulated cells (each its own connection).
    #[arg(long, default_value_t = 16)]
    cells: usize,
    /// Stop after this many requests in all.
    #[arg(long, default_value_t = 20_000)]
    requests: u64,
    /// Stop after this many seconds.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// RecordEvent calls per Locate call in each cell (0: events only).
    #[arg(long, default_value_t = 20)]
    events_per_locate: u32,
    /// Camera resolution of the pre-rendered frames.
    #[arg(long, default_value = "640x480", value_parser = parse_size)]
    camera: (u32, u32),
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WIDTHxHEIGHT, got {s:?}"))?;
    let w: u32 = w.parse().map_err(|e| format!("width {w:?}: {e}"))?;
    let h: u32 = h.parse().map_err(|e| format!("height {h:?}: {e}"))?;
    if !(16..=4096).contains(&w) || !(16..=4096).contains(&h) {
        return Err(format!("{w}x{h}: each side must be 16..=4096"));
    }
    Ok((w, h))
}

/// The server to talk to: `--server`, or an embedded one on a temp dir.
struct Target {
    url: String,
    embedded: Option<(RunningServer, tempfile::TempDir)>,
}

impl Target {
    async fn new(args: &ServerArgs) -> anyhow::Result<Self> {
        if let Some(url) = &args.server {
            return Ok(Self {
                url: url.clone(),
                embedded: None,
            });
        }
        let dir = tempfile::tempdir().context("temp dir for the embedded server")?;
        let server = RunningServer::start(Config::for_data_dir(dir.path().join("store")))
            .await
            .context("starting the embedded server")?;
        eprintln!(
            "embedded Locus server at {} on {}",
            server.url(),
            dir.path().display()
        );
        Ok(Self {
            url: server.url(),
            embedded: Some((server, dir)),
        })
    }

    async fn stop(self) -> anyhow::Result<()> {
        if let Some((server, dir)) = self.embedded {
            server
                .stop()
                .await
                .context("stopping the embedded server")?;
            drop(dir);
        }
        Ok(())
    }
}

async fn experiment(
    server: &ServerArgs,
    config: ExperimentConfig,
    out: PathBuf,
) -> anyhow::Result<()> {
    let target = Target::new(server).await?;
    let bar = ProgressBar::new(config.expected_iterations());
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} attempts  {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let result = run_experiment(&target.url, &config, |i| {
        if bar.position() + 1 >= bar.length().unwrap_or(0) {
            bar.inc_length(1);
        }
        bar.inc(1);
        bar.set_message(format!(
            "fill {} {}: attempt {} {:.1} s",
            i.repetition + 1,
            i.mode,
            i.iteration + 1,
            i.pick_place_s
        ));
    })
    .await;
    bar.finish_and_clear();
    let experiment = match result {
        Ok(e) => e,
        Err(e) => {
            target.stop().await?;
            return Err(e).context("the experiment stopped");
        }
    };
    let files = experiment
        .write(&out)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", out.display()))?;
    print!("{}", experiment.report());
    println!(
        "wall time {:.1} s; wrote {}",
        start.elapsed().as_secs_f64(),
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    target.stop().await
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Experiment(a) => {
            if a.repetitions == 0 {
                bail!("--repetitions must be at least 1");
            }
            let config = ExperimentConfig {
                scenario: a.scenario,
                repetitions: a.repetitions,
                width: a.camera.0,
                height: a.camera.1,
                seed: a.seed,
                max_iterations: a.max_iterations,
                sensor: a.sensor.sensor,
                wire: a.sensor.wire,
                max_instances: a.max_instances,
            };
            experiment(&a.server, config, a.out).await
        }
        Command::Demo(a) => {
            let config = ExperimentConfig {
                scenario: a.scenario,
                repetitions: 2,
                width: 640,
                height: 480,
                seed: 1,
                max_iterations: 40,
                sensor: a.sensor.sensor,
                wire: a.sensor.wire,
                max_instances: 0,
            };
            experiment(&a.server, config, a.out).await
        }
        Command::Load(a) => {
            let target = Target::new(&a.server).await?;
            let config = LoadConfig {
                cells: a.cells,
                requests: a.requests,
                seconds: a.seconds,
                events_per_locate: a.events_per_locate,
                width: a.camera.0,
                height: a.camera.1,
                object_type: None,
                keep: false,
            };
            let result = run_load(&target.url, &config).await;
            let stopped = target.stop().await;
            print!("{}", result?.report());
            stopped
        }
    }
}
