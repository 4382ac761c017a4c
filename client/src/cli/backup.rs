//! `locus backup`: back the running server up into a file.

use locus_client::LocusClient;

use super::counted;

#[derive(clap::Args)]
pub struct BackupArgs {
    /// The backup file (written as FILE.partial, renamed when complete).
    #[arg(long)]
    out: std::path::PathBuf,
}

/// `server` is the URL the backup records it was taken from.
pub async fn run(
    client: &mut LocusClient,
    server: &str,
    args: BackupArgs,
    json: bool,
) -> anyhow::Result<()> {
    let BackupArgs { out } = args;
    let s = locus_client::backup::backup(client, server, &out).await?;
    for (object_type, reason) in &s.skipped_models {
        eprintln!("locus: warning: model {object_type:?} skipped: {reason}");
    }
    if json {
        println!(
            "{}",
            serde_json::json!({
                "path": s.path, "events": s.events, "models": s.models,
                "skipped_models": s.skipped_models.iter().map(|(t, _)| t).collect::<Vec<_>>(),
                "declared_constraints": s.declared_constraints, "configs": s.configs,
                "bytes": s.bytes, "seconds": s.seconds,
            })
        );
    } else {
        println!(
            "backed up {}, {}, {}, {} to {} ({} bytes) in {:.2} s",
            counted(s.events, "event"),
            counted(s.models, "model"),
            counted(s.declared_constraints, "declared constraint"),
            counted(s.configs, "config"),
            s.path.display(),
            s.bytes,
            s.seconds
        );
    }
    Ok(())
}
