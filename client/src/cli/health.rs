//! `locus health`: is the server serving?

use std::process::ExitCode;

use locus_client::LocusClient;

/// Exit 0 when the server is serving (a container HEALTHCHECK).
pub async fn run(client: &mut LocusClient, json: bool) -> anyhow::Result<ExitCode> {
    let status = client.health().await?;
    let serving = status == tonic_health::pb::health_check_response::ServingStatus::Serving;
    if json {
        println!("{}", serde_json::json!({ "status": status.as_str_name() }));
    } else {
        println!("{}", status.as_str_name());
    }
    Ok(if serving {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
