//! `locus segment`: crop a recorded cloud to an object type's constraints.

use locus_client::{LocusClient, pb};

use super::cloud_args::CloudArgs;
use super::{kind_name, table};

#[derive(clap::Args)]
pub struct SegmentArgs {
    #[arg(long = "type")]
    object_type: String,
    #[command(flatten)]
    cloud: CloudArgs,
}

pub async fn run(client: &mut LocusClient, args: SegmentArgs, json: bool) -> anyhow::Result<()> {
    let SegmentArgs { object_type, cloud } = args;
    let (cloud, depth, sensor_pose) = cloud.load()?;
    let r = client
        .segment(pb::SegmentRequest {
            object_type,
            cloud,
            sensor_pose: Some(sensor_pose),
            return_points: false,
            depth,
        })
        .await?;
    print_segment(&r, json)
}

fn print_segment(r: &pb::SegmentResponse, json: bool) -> anyhow::Result<()> {
    if json {
        let regions: Vec<_> = r
            .regions
            .iter()
            .map(|g| {
                serde_json::json!({
                    "constraint_id": g.constraint_id, "kind": kind_name(g.kind), "point_count": g.point_count,
                })
            })
            .collect();
        let out = serde_json::json!({
            "regions": regions, "points_in": r.points_in, "points_kept": r.points_kept,
            "points_nonfinite": r.points_nonfinite, "segment_ms": r.segment_ms,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let rows: Vec<Vec<String>> = r
        .regions
        .iter()
        .map(|g| {
            vec![
                g.constraint_id.clone(),
                kind_name(g.kind).into(),
                g.point_count.to_string(),
            ]
        })
        .collect();
    table(&["CONSTRAINT", "KIND", "POINTS"], &rows);
    println!(
        "{} points in ({} not finite), {} kept, {:.1} ms",
        r.points_in, r.points_nonfinite, r.points_kept, r.segment_ms
    );
    Ok(())
}
