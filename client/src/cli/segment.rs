//! `locus segment`: crop a recorded cloud to an object type's constraints.

use locus_client::{LocusClient, pb};

use super::cloud_args::CloudArgs;
use super::{counted, kind_name, table};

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
        println!("{}", serde_json::to_string_pretty(&segment_json(r))?);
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
        "{} in ({} not finite), {} kept in {}, {:.1} ms",
        counted(r.points_in, "point"),
        r.points_nonfinite,
        r.points_kept,
        counted(r.regions.len(), "region"),
        r.segment_ms
    );
    Ok(())
}

/// Every field of the response, by name (a new proto field breaks the
/// build here). A region's points are never asked for (`return_points`
/// false), so they are not printed.
fn segment_json(r: &pb::SegmentResponse) -> serde_json::Value {
    let pb::SegmentResponse {
        regions,
        points_in,
        points_kept,
        points_nonfinite,
        segment_ms,
    } = r;
    let regions: Vec<_> = regions
        .iter()
        .map(|g| {
            let pb::Region {
                constraint_id,
                kind,
                point_count,
                points: _,
            } = g;
            serde_json::json!({
                "constraint_id": constraint_id, "kind": kind_name(*kind), "point_count": point_count,
            })
        })
        .collect();
    serde_json::json!({
        "regions": regions, "points_in": points_in, "points_kept": points_kept,
        "points_nonfinite": points_nonfinite, "segment_ms": segment_ms,
    })
}
