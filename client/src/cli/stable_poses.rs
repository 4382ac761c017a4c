//! `locus stable-poses`: the learned stable poses of an object type.

use locus_client::LocusClient;

use super::{table, v3};

#[derive(clap::Args)]
pub struct StablePosesArgs {
    #[arg(long = "type")]
    object_type: String,
}

pub async fn run(
    client: &mut LocusClient,
    args: StablePosesArgs,
    json: bool,
) -> anyhow::Result<()> {
    let StablePosesArgs { object_type } = args;
    let poses = client.stable_poses(&object_type).await?;
    if json {
        let rows: Vec<_> = poses
            .iter()
            .map(|p| {
                let u = p.axis_in_object.unwrap_or_default();
                let n = p.support_normal.unwrap_or_default();
                serde_json::json!({
                    "id": p.id, "axis_in_object": [u.x, u.y, u.z], "support_normal": [n.x, n.y, n.z],
                    "normal_estimated": p.normal_estimated, "count": p.count, "spread_rad": p.spread,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        let rows: Vec<Vec<String>> = poses
            .iter()
            .map(|p| {
                vec![
                    p.id.to_string(),
                    v3(&p.axis_in_object),
                    format!(
                        "{}{}",
                        v3(&p.support_normal),
                        if p.normal_estimated { "" } else { " (assumed)" }
                    ),
                    p.count.to_string(),
                    format!("{:.2}", p.spread.to_degrees()),
                ]
            })
            .collect();
        table(
            &[
                "ID",
                "AXIS IN OBJECT (u)",
                "SUPPORT NORMAL (n)",
                "COUNT",
                "SPREAD (deg)",
            ],
            &rows,
        );
    }
    Ok(())
}
