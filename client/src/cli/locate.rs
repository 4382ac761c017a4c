//! `locus locate`: locate an object type in a recorded cloud or depth image.

use clap::ValueEnum;
use locus_client::{LocusClient, pb};

use super::cloud_args::CloudArgs;
use super::{table, v3};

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

fn locate_json(r: &pb::LocateResponse, rtt_ms: f64) -> serde_json::Value {
    let t = r.timings.unwrap_or_default();
    let detections: Vec<_> = r
        .detections
        .iter()
        .map(|d| {
            let pose = d.pose.unwrap_or_default();
            let p = pose.position.unwrap_or_default();
            let q = pose.orientation.unwrap_or_default();
            serde_json::json!({
                "position": [p.x, p.y, p.z], "orientation": [q.x, q.y, q.z, q.w],
                "score": d.score, "stable_pose_id": d.has_stable_pose.then_some(d.stable_pose_id),
                "constraint_id": d.constraint_id, "yaw_observable": d.yaw_observable,
            })
        })
        .collect();
    serde_json::json!({
        "detections": detections, "path": path_name(r.path),
        "points_in": r.points_in, "points_searched": r.points_searched,
        "dropped_stable_pose": r.dropped_stable_pose, "dropped_blacklist": r.dropped_blacklist,
        "timings": { "segment_ms": t.segment_ms, "estimate_ms": t.estimate_ms,
                     "refine_ms": t.refine_ms, "total_ms": t.total_ms },
        "rtt_ms": rtt_ms,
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
        "{} detections, path {}, {} of {} points searched, dropped {} (stable pose) {} (blacklist); \
         server {:.1} ms (segment {:.1}, estimate {:.1}, refine {:.1}), round trip {rtt_ms:.1} ms",
        r.detections.len(),
        path_name(r.path),
        r.points_searched,
        r.points_in,
        r.dropped_stable_pose,
        r.dropped_blacklist,
        t.total_ms,
        t.segment_ms,
        t.estimate_ms,
        t.refine_ms
    );
}

fn path_name(path: i32) -> &'static str {
    match pb::LocatePath::try_from(path) {
        Ok(pb::LocatePath::Constraint) => "constraint",
        Ok(pb::LocatePath::Fallback) => "fallback",
        Ok(pb::LocatePath::FullScene) => "full_scene",
        _ => "?",
    }
}
