//! `locus events`: record a pose event, list the stored ones.

use anyhow::bail;
use clap::{Subcommand, ValueEnum};
use locus_client::{Event, LocusClient, pb};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::{parse_floats, table, v3};

#[derive(Subcommand)]
pub enum EventsCommand {
    /// Record one pose event.
    Record(RecordArgs),
    /// List stored events, oldest first.
    List(ListArgs),
}

#[derive(clap::Args)]
pub struct RecordArgs {
    #[arg(long = "type")]
    object_type: String,
    /// x,y,z in metres, world frame.
    #[arg(long, value_parser = parse_floats::<3>, allow_hyphen_values = true)]
    position: [f64; 3],
    /// Quaternion x,y,z,w.
    #[arg(long, value_parser = parse_floats::<4>, allow_hyphen_values = true, default_value = "0,0,0,1")]
    orientation: [f64; 4],
    #[arg(long, value_enum)]
    action: ActionArg,
    #[arg(long, default_value = "locus-cli")]
    source: String,
}

#[derive(clap::Args)]
pub struct ListArgs {
    #[arg(long = "type")]
    object_type: Option<String>,
    /// At most this many (all pages are followed up to it).
    #[arg(long, default_value_t = 50)]
    limit: usize,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ActionArg {
    Pick,
    Place,
    Observe,
    Teleop,
}

pub async fn run(
    client: &mut LocusClient,
    command: EventsCommand,
    json: bool,
) -> anyhow::Result<()> {
    match command {
        EventsCommand::Record(args) => record(client, args, json).await,
        EventsCommand::List(ListArgs { object_type, limit }) => {
            let events = list(client, object_type.as_deref(), limit).await?;
            print_events(&events, json)
        }
    }
}

async fn record(client: &mut LocusClient, args: RecordArgs, json: bool) -> anyhow::Result<()> {
    let RecordArgs {
        object_type,
        position,
        orientation: [x, y, z, w],
        action,
        source,
    } = args;
    let q = Quaternion::new(w, x, y, z);
    if q.norm().is_nan() || q.norm() <= 0.0 {
        bail!("--orientation must not be zero");
    }
    // The server checks |q| ≈ 1; send what was given so it can.
    let pose = Isometry3::from_parts(
        Translation3::new(position[0], position[1], position[2]),
        UnitQuaternion::new_unchecked(q),
    );
    let action = match action {
        ActionArg::Pick => pb::Action::Pick,
        ActionArg::Place => pb::Action::Place,
        ActionArg::Observe => pb::Action::Observe,
        ActionArg::Teleop => pb::Action::Teleop,
    };
    let mut event = Event::new(object_type, pose, action);
    event.source = source;
    let id = client.record_event(&event).await?;
    if json {
        println!("{}", serde_json::json!({ "event_id": id }));
    } else {
        println!("recorded event {id}");
    }
    Ok(())
}

/// Up to `limit` events, following the pages.
async fn list(
    client: &mut LocusClient,
    object_type: Option<&str>,
    limit: usize,
) -> anyhow::Result<Vec<pb::StoredEvent>> {
    let mut events = Vec::new();
    let mut token = String::new();
    while events.len() < limit {
        let page_size = u32::try_from((limit - events.len()).min(1000)).unwrap_or(1000);
        let page = client.list_events(object_type, page_size, &token).await?;
        events.extend(page.events);
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    Ok(events)
}

fn print_events(events: &[pb::StoredEvent], json: bool) -> anyhow::Result<()> {
    if json {
        let rows: Vec<_> = events
            .iter()
            .map(|e| {
                let ev = e.event.clone().unwrap_or_default();
                let pose = ev.pose.unwrap_or_default();
                let p = pose.position.unwrap_or_default();
                let q = pose.orientation.unwrap_or_default();
                serde_json::json!({
                    "event_id": e.event_id, "object_type": ev.object_type,
                    "action": action_name(ev.action), "position": [p.x, p.y, p.z],
                    "orientation": [q.x, q.y, q.z, q.w],
                    "time": ev.time.map(|t| t.seconds as f64 + f64::from(t.nanos) * 1e-9),
                    "source": ev.source,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let rows: Vec<Vec<String>> = events
        .iter()
        .map(|e| {
            let ev = e.event.clone().unwrap_or_default();
            let pose = ev.pose.unwrap_or_default();
            let q = pose.orientation.unwrap_or_default();
            vec![
                e.event_id.to_string(),
                ev.object_type,
                action_name(ev.action).into(),
                v3(&pose.position),
                format!("({:.3}, {:.3}, {:.3}, {:.3})", q.x, q.y, q.z, q.w),
                time(&ev.time),
                ev.source,
            ]
        })
        .collect();
    table(
        &[
            "ID",
            "TYPE",
            "ACTION",
            "POSITION (m)",
            "ORIENTATION (xyzw)",
            "TIME (s)",
            "SOURCE",
        ],
        &rows,
    );
    Ok(())
}

fn action_name(action: i32) -> &'static str {
    match pb::Action::try_from(action) {
        Ok(pb::Action::Pick) => "pick",
        Ok(pb::Action::Place) => "place",
        Ok(pb::Action::Observe) => "observe",
        Ok(pb::Action::Teleop) => "teleop",
        _ => "?",
    }
}

fn time(t: &Option<prost_types::Timestamp>) -> String {
    t.as_ref().map_or_else(
        || "-".into(),
        |t| format!("{}.{:03}", t.seconds, t.nanos / 1_000_000),
    )
}
