//! `locus restore`: restore a backup into the running server.

use locus_client::LocusClient;

use super::counted;

#[derive(clap::Args)]
pub struct RestoreArgs {
    /// The backup file.
    #[arg(long = "in")]
    input: std::path::PathBuf,
    /// Restore even though the server already holds events, models,
    /// constraints or configs (the backup is added to them).
    #[arg(long)]
    force: bool,
}

pub async fn run(client: &mut LocusClient, args: RestoreArgs, json: bool) -> anyhow::Result<()> {
    let RestoreArgs { input, force } = args;
    let s = locus_client::backup::restore(client, &input, force).await?;
    if json {
        println!(
            "{}",
            serde_json::json!({
                "events": s.events, "models": s.models,
                "declared_constraints": s.declared_constraints, "configs": s.configs,
                "seconds": s.seconds,
            })
        );
    } else {
        println!(
            "restored {}, {}, {}, {} in {:.2} s",
            counted(s.events, "event"),
            counted(s.models, "model"),
            counted(s.declared_constraints, "declared constraint"),
            counted(s.configs, "config"),
            s.seconds
        );
    }
    Ok(())
}
