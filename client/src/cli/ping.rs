//! `locus ping`: the round-trip time of a no-op RPC.

use locus_client::LocusClient;

pub async fn run(client: &mut LocusClient, json: bool) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let version = client.ping().await?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    if json {
        println!(
            "{}",
            serde_json::json!({ "version": version, "rtt_ms": ms })
        );
    } else {
        println!("locus-server {version}: {ms:.2} ms");
    }
    Ok(())
}
