//! `locus`: the command line for people at the cell. Each subcommand is a
//! module of [`cli`].

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use locus_client::{ClientOptions, LocusClient};

#[derive(Parser)]
#[command(
    name = "locus",
    version,
    about = "Talk to a Locus server from the cell"
)]
struct Cli {
    /// The server's URL.
    #[arg(
        long,
        global = true,
        env = "LOCUS_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    server: String,
    /// Bearer token sent with every call (a server with auth tokens needs
    /// one for writes).
    #[arg(long, global = true, env = "LOCUS_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM of the CA that signed the server's certificate (an https:// --server).
    #[arg(long, global = true, env = "LOCUS_CA")]
    ca: Option<std::path::PathBuf>,
    /// Client certificate (PEM) for a server that requires one (mutual TLS).
    #[arg(long, global = true, env = "LOCUS_CERT")]
    cert: Option<std::path::PathBuf>,
    /// The private key of --cert (PEM).
    #[arg(long, global = true, env = "LOCUS_KEY")]
    key: Option<std::path::PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Is the server serving? Exit 0 when it is (a container HEALTHCHECK).
    Health,
    /// Round-trip time of a no-op RPC.
    Ping,
    /// Pose events.
    #[command(subcommand)]
    Events(cli::events::EventsCommand),
    /// Learned and declared constraints.
    #[command(subcommand)]
    Constraints(cli::constraints::ConstraintsCommand),
    /// Learned stable poses of an object type.
    StablePoses(cli::stable_poses::StablePosesArgs),
    /// Where to place the next part of a type: the next free slot of its
    /// target fixture, from the events (SuggestPlace without a cloud).
    SuggestPlace(cli::suggest_place::SuggestPlaceArgs),
    /// CAD models.
    #[command(subcommand)]
    Models(cli::models::ModelsCommand),
    /// Locate an object type in a recorded point cloud (PCD: ascii, binary
    /// or binary_compressed, any fields; or PLY), e.g. one saved from the
    /// cell's camera.
    Locate(cli::locate::LocateArgs),
    /// Crop a recorded point cloud (PCD or PLY) to the object type's
    /// constraints and count the points of each region.
    Segment(cli::segment::SegmentArgs),
    /// Back the running server up into a file: object configs, models,
    /// every event with its time, declared constraints. The server keeps
    /// serving.
    Backup(cli::backup::BackupArgs),
    /// Restore a backup into the running server. The file is checked whole
    /// before anything is imported; learned constraints are learned again
    /// from the events.
    Restore(cli::restore::RestoreArgs),
}

/// Connects, then hands the subcommand to its module.
async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let options = ClientOptions::from_files(
        cli.token.clone(),
        cli.ca.as_deref(),
        cli.cert.as_deref(),
        cli.key.as_deref(),
    )?;
    let mut client = LocusClient::connect_with(cli.server.clone(), &options).await?;
    let c = &mut client;
    let json = cli.json;
    match cli.command {
        Command::Health => return cli::health::run(c, json).await,
        Command::Ping => cli::ping::run(c, json).await?,
        Command::Events(command) => cli::events::run(c, command, json).await?,
        Command::Constraints(command) => cli::constraints::run(c, command, json).await?,
        Command::StablePoses(args) => cli::stable_poses::run(c, args, json).await?,
        Command::SuggestPlace(args) => cli::suggest_place::run(c, args, json).await?,
        Command::Models(command) => cli::models::run(c, command, json).await?,
        Command::Locate(args) => cli::locate::run(c, args, json).await?,
        Command::Segment(args) => cli::segment::run(c, args, json).await?,
        Command::Backup(args) => cli::backup::run(c, &cli.server, args, json).await?,
        Command::Restore(args) => cli::restore::run(c, args, json).await?,
    }
    Ok(ExitCode::SUCCESS)
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli).await {
        Ok(code) => code,
        Err(e) => {
            eprintln!("locus: {e:#}");
            ExitCode::FAILURE
        }
    }
}
