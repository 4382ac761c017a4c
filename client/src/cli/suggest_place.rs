//! `locus suggest-place`: where to place the next part of a type, from the
//! events (SuggestPlace without a cloud).

use locus_client::{LocusClient, pb};

use super::table;

#[derive(clap::Args)]
pub struct SuggestPlaceArgs {
    #[arg(long = "type")]
    object_type: String,
}

pub async fn run(
    client: &mut LocusClient,
    args: SuggestPlaceArgs,
    json: bool,
) -> anyhow::Result<()> {
    let SuggestPlaceArgs { object_type } = args;
    let s = client
        .suggest_place(pb::SuggestPlaceRequest {
            object_type,
            ..Default::default()
        })
        .await?;
    let p = s.pose.and_then(|p| p.position).unwrap_or_default();
    if json {
        let slots: Vec<_> = s
            .slots
            .iter()
            .map(|x| serde_json::json!({"index": x.index, "n": x.n, "m": x.m, "occupied": x.occupied}))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "constraint_id": s.constraint_id, "slot_index": s.slot_index,
                "position": [p.x, p.y, p.z], "slots_in_fill_order": slots,
            }))?
        );
    } else {
        println!(
            "place into {} slot {} at {:.3},{:.3},{:.3}",
            s.constraint_id, s.slot_index, p.x, p.y, p.z
        );
        let rows: Vec<Vec<String>> = s
            .slots
            .iter()
            .map(|x| {
                vec![
                    x.index.to_string(),
                    format!("({}, {})", x.n, x.m),
                    if x.occupied { "occupied" } else { "free" }.into(),
                ]
            })
            .collect();
        table(&["SLOT", "(N, M)", "STATE"], &rows);
    }
    Ok(())
}
