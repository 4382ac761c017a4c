//! `locus restore`: restore a backup into the running server.

use locus_client::LocusClient;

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
            "restored {} events, {} models, {} declared constraints, {} configs in {:.2} s",
            s.events, s.models, s.declared_constraints, s.configs, s.seconds
        );
    }
    Ok(())
}
