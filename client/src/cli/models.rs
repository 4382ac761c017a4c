//! `locus models`: upload a CAD model, list the registered ones.

use anyhow::Context as _;
use clap::Subcommand;
use locus_client::{LocusClient, pb};

use super::{UnitsArg, table};

#[derive(Subcommand)]
pub enum ModelsCommand {
    /// Upload an STL or PLY mesh for an object type.
    Register(RegisterArgs),
    /// List registered models.
    List,
}

#[derive(clap::Args)]
pub struct RegisterArgs {
    #[arg(long = "type")]
    object_type: String,
    #[arg(long)]
    file: std::path::PathBuf,
    /// Units of the file's coordinates.
    #[arg(long, value_enum, default_value = "m")]
    units: UnitsArg,
}

pub async fn run(
    client: &mut LocusClient,
    command: ModelsCommand,
    json: bool,
) -> anyhow::Result<()> {
    match command {
        ModelsCommand::Register(args) => register(client, args, json).await,
        ModelsCommand::List => {
            let models = client.list_models().await?;
            print_models(&models, json)
        }
    }
}

async fn register(client: &mut LocusClient, args: RegisterArgs, json: bool) -> anyhow::Result<()> {
    let RegisterArgs {
        object_type,
        file,
        units,
    } = args;
    let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
    let units = match units {
        UnitsArg::M => pb::LengthUnit::Metres,
        UnitsArg::Mm => pb::LengthUnit::Millimetres,
    };
    let model = client
        .register_model(&object_type, bytes, pb::MeshFormat::Unspecified, units)
        .await?;
    print_models(&[model], json)
}

fn print_models(models: &[pb::ModelInfo], json: bool) -> anyhow::Result<()> {
    if json {
        let rows: Vec<_> = models
            .iter()
            .map(|m| {
                serde_json::json!({
                    "object_type": m.object_type, "diameter": m.diameter, "triangles": m.triangles,
                    "surface_points": m.surface_points, "voting_points": m.voting_points,
                    "preparation_ms": m.preparation_ms,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        let rows: Vec<Vec<String>> = models
            .iter()
            .map(|m| {
                vec![
                    m.object_type.clone(),
                    format!("{:.1}", m.diameter * 1e3),
                    m.triangles.to_string(),
                    m.surface_points.to_string(),
                    m.voting_points.to_string(),
                    format!("{:.0}", m.preparation_ms),
                ]
            })
            .collect();
        table(
            &[
                "TYPE",
                "DIAMETER (mm)",
                "TRIANGLES",
                "SURFACE PTS",
                "VOTING PTS",
                "PREP (ms)",
            ],
            &rows,
        );
    }
    Ok(())
}
