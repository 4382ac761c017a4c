//! `locus locate`: locate an object type in a recorded cloud or depth image.

use clap::ValueEnum;
use locus_client::{LocusClient, pb};

use super::cloud_args::CloudArgs;
use super::{counted, table, v3};

#[derive(clap::Args)]
pub struct LocateArgs {
    #[arg(long = "type")]
    object_type: String,
    #[command(flatten)]
    cloud: CloudArgs,
    #[arg(long, value_enum, default_value = "auto")]
    mode: ModeArg,
    /// At most this many detections, best first; 0 means the server's 16.
    #[arg(long, default_value_t = 0)]
    max_instances: u32,
    #[arg(long, value_enum, default_value = "inspect")]
    purpose: PurposeArg,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ModeArg {
    Auto,
    FullScene,
    ConstraintsOnly,
}

/// What the parts are looked for: `pick` searches the source regions only
/// and drops parts already placed in a target region.
#[derive(Clone, Copy, ValueEnum)]
pub enum PurposeArg {
    Inspect,
    Pick,
}

pub async fn run(client: &mut LocusClient, args: LocateArgs, json: bool) -> anyhow::Result<()> {
    let LocateArgs {
        object_type,
        cloud,
        mode,
        max_instances,
        purpose,
    } = args;
    let (cloud, depth, sensor_pose) = cloud.load()?;
    let purpose = match purpose {
        PurposeArg::Inspect => pb::LocatePurpose::Inspect,
        PurposeArg::Pick => pb::LocatePurpose::Pick,
    };
    let mode = match mode {
        ModeArg::Auto => pb::LocateMode::Auto,
        ModeArg::FullScene => pb::LocateMode::FullScene,
        ModeArg::ConstraintsOnly => pb::LocateMode::ConstraintsOnly,
    };
    let start = std::time::Instant::now();
    let r = client
        .locate(pb::LocateRequest {
            object_type,
            cloud,
            sensor_pose: Some(sensor_pose),
            mode: mode.into(),
            max_instances,
            purpose: purpose.into(),
            depth,
            resting: false,
        })
        .await?;
    print_locate(&r, start.elapsed().as_secs_f64() * 1e3, json)
}

fn print_locate(r: &pb::LocateResponse, rtt_ms: f64, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(&locate_json(r, rtt_ms))?);
    } else {
        print_locate_table(r, rtt_ms);
    }
    Ok(())
}

/// Every field of the response, by name: a field added to the proto breaks
/// the build here until it is printed. `points_searched` counts every point
/// each search looked at (each region's crop, then the whole cloud on the
/// fallback path), so it can exceed `points_in`.
fn locate_json(r: &pb::LocateResponse, rtt_ms: f64) -> serde_json::Value {
    let pb::LocateResponse {
        detections,
        path,
        timings,
        points_in,
        points_searched,
        dropped_stable_pose,
        dropped_blacklist,
        dropped_target,
        regions_searched,
    } = r;
    let pb::Timings {
        segment_ms,
        estimate_ms,
        refine_ms,
        total_ms,
    } = timings.unwrap_or_default();
    let detections: Vec<_> = detections.iter().map(detection_json).collect();
    serde_json::json!({
        "detections": detections, "path": path_name(*path),
        "points_in": points_in, "points_searched": points_searched,
        "regions_searched": regions_searched,
        "dropped_stable_pose": dropped_stable_pose, "dropped_blacklist": dropped_blacklist,
        "dropped_target": dropped_target,
        "timings": { "segment_ms": segment_ms, "estimate_ms": estimate_ms,
                     "refine_ms": refine_ms, "total_ms": total_ms },
        "rtt_ms": rtt_ms,
    })
}

fn detection_json(d: &pb::Detection) -> serde_json::Value {
    let pb::Detection {
        pose,
        score,
        has_stable_pose,
        stable_pose_id,
        constraint_id,
        yaw_observable,
    } = d;
    let pose = pose.unwrap_or_default();
    let p = pose.position.unwrap_or_default();
    let q = pose.orientation.unwrap_or_default();
    serde_json::json!({
        "position": [p.x, p.y, p.z], "orientation": [q.x, q.y, q.z, q.w],
        "score": score, "stable_pose_id": has_stable_pose.then_some(*stable_pose_id),
        "constraint_id": constraint_id, "yaw_observable": yaw_observable,
    })
}

fn print_locate_table(r: &pb::LocateResponse, rtt_ms: f64) {
    let t = r.timings.unwrap_or_default();
    let rows: Vec<Vec<String>> = r
        .detections
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let pose = d.pose.unwrap_or_default();
            let q = pose.orientation.unwrap_or_default();
            vec![
                i.to_string(),
                format!("{:.3}", d.score),
                v3(&pose.position),
                format!("({:.3}, {:.3}, {:.3}, {:.3})", q.x, q.y, q.z, q.w),
                if d.has_stable_pose {
                    d.stable_pose_id.to_string()
                } else {
                    "-".into()
                },
                if d.constraint_id.is_empty() {
                    "-".into()
                } else {
                    d.constraint_id.clone()
                },
                if d.yaw_observable { "yes" } else { "no" }.into(),
            ]
        })
        .collect();
    table(
        &[
            "#",
            "SCORE",
            "POSITION (m)",
            "ORIENTATION (xyzw)",
            "STABLE POSE",
            "CONSTRAINT",
            "YAW SEEN",
        ],
        &rows,
    );
    println!(
        "{}, path {}, {} in; {}; dropped {} (stable pose), {} (blacklist), {} (target); \
         server {:.1} ms (segment {:.1}, estimate {:.1}, refine {:.1}), round trip {rtt_ms:.1} ms",
        counted(r.detections.len(), "detection"),
        path_name(r.path),
        counted(r.points_in, "point"),
        searched(r),
        r.dropped_stable_pose,
        r.dropped_blacklist,
        r.dropped_target,
        t.total_ms,
        t.segment_ms,
        t.estimate_ms,
        t.refine_ms
    );
}

/// What was searched: points summed over the searches, so a fallback
/// (the crops, then the whole cloud) reads as two steps, not "x of y".
fn searched(r: &pb::LocateResponse) -> String {
    let points = counted(r.points_searched, "point");
    let regions = counted(r.regions_searched, "region");
    match pb::LocatePath::try_from(r.path) {
        Ok(pb::LocatePath::Constraint) => format!("{points} searched in {regions}"),
        Ok(pb::LocatePath::Fallback) => {
            format!("{points} searched: {regions}, then the full scene")
        }
        Ok(pb::LocatePath::FullScene) => format!("{points} searched (the full scene)"),
        _ => format!("{points} searched"),
    }
}

fn path_name(path: i32) -> &'static str {
    match pb::LocatePath::try_from(path) {
        Ok(pb::LocatePath::Constraint) => "constraint",
        Ok(pb::LocatePath::Fallback) => "fallback",
        Ok(pb::LocatePath::FullScene) => "full_scene",
        _ => "?",
    }
}
