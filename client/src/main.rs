//! `locus`: the command line for people at the cell.

use std::process::ExitCode;

use anyhow::{Context as _, bail};
use clap::{Parser, Subcommand, ValueEnum};
use locus_client::{ClientOptions, Event, LocusClient, pb};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

#[derive(Parser)]
#[command(
    name = "locus",
    version,
    about = "Talk to a Locus server from the cell"
)]
struct Cli {
    /// The server's URL.
    #[arg(
        long,
        global = true,
        env = "LOCUS_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    server: String,
    /// Bearer token sent with every call (a server with auth tokens needs
    /// one for writes).
    #[arg(long, global = true, env = "LOCUS_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM of the CA that signed the server's certificate (an https:// --server).
    #[arg(long, global = true, env = "LOCUS_CA")]
    ca: Option<std::path::PathBuf>,
    /// Client certificate (PEM) for a server that requires one (mutual TLS).
    #[arg(long, global = true, env = "LOCUS_CERT")]
    cert: Option<std::path::PathBuf>,
    /// The private key of --cert (PEM).
    #[arg(long, global = true, env = "LOCUS_KEY")]
    key: Option<std::path::PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Is the server serving? Exit 0 when it is (a container HEALTHCHECK).
    Health,
    /// Round-trip time of a no-op RPC.
    Ping,
    /// Pose events.
    #[command(subcommand)]
    Events(EventsCommand),
    /// Learned and declared constraints.
    #[command(subcommand)]
    Constraints(ConstraintsCommand),
    /// Learned stable poses of an object type.
    StablePoses {
        #[arg(long = "type")]
        object_type: String,
    },
    /// Where to place the next part of a type: the next free slot of its
    /// target fixture, from the events (SuggestPlace without a cloud).
    SuggestPlace {
        #[arg(long = "type")]
        object_type: String,
    },
    /// CAD models.
    #[command(subcommand)]
    Models(ModelsCommand),
    /// Locate an object type in a recorded point cloud (PCD: ascii, binary
    /// or binary_compressed, any fields; or PLY), e.g. one saved from the
    /// cell's camera.
    Locate {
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
    },
    /// Crop a recorded point cloud (PCD or PLY) to the object type's
    /// constraints and count the points of each region.
    Segment {
        #[arg(long = "type")]
        object_type: String,
        #[command(flatten)]
        cloud: CloudArgs,
    },
    /// Back the running server up into a file: object configs, models,
    /// every event with its time, declared constraints. The server keeps
    /// serving.
    Backup {
        /// The backup file (written as FILE.partial, renamed when complete).
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Restore a backup into the running server. The file is checked whole
    /// before anything is imported; learned constraints are learned again
    /// from the events.
    Restore {
        /// The backup file.
        #[arg(long = "in")]
        input: std::path::PathBuf,
        /// Restore even though the server already holds events, models,
        /// constraints or configs (the backup is added to them).
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
enum EventsCommand {
    /// Record one pose event.
    Record {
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
    },
    /// List stored events, oldest first.
    List {
        #[arg(long = "type")]
        object_type: Option<String>,
        /// At most this many (all pages are followed up to it).
        #[arg(long, default_value_t = 50)]
        limit: usize,
    },
}

#[derive(Subcommand)]
enum ConstraintsCommand {
    /// List constraints.
    List {
        #[arg(long = "type")]
        object_type: Option<String>,
        #[arg(long, value_enum)]
        kind: Option<KindArg>,
        /// Only this role: source (learned from picks), target (from
        /// places) or observed.
        #[arg(long, value_enum)]
        role: Option<RoleArg>,
        /// Also show retired constraints.
        #[arg(long)]
        retired: bool,
    },
}

#[derive(Subcommand)]
enum ModelsCommand {
    /// Upload an STL or PLY mesh for an object type.
    Register {
        #[arg(long = "type")]
        object_type: String,
        #[arg(long)]
        file: std::path::PathBuf,
        /// Units of the file's coordinates.
        #[arg(long, value_enum, default_value = "m")]
        units: UnitsArg,
    },
    /// List registered models.
    List,
}

/// A recorded cloud (or depth image) and where the sensor was.
#[derive(clap::Args)]
struct CloudArgs {
    /// The cloud file, sensor frame: .pcd or .ply (told apart by content).
    #[arg(long, required_unless_present = "depth", conflicts_with = "depth")]
    cloud: Option<std::path::PathBuf>,
    /// Instead of --cloud: a depth image, a 16-bit greyscale PNG in
    /// millimetres (0 = no return), sent as is (2 bytes a pixel) for the
    /// server to unproject. Needs --intrinsics.
    #[arg(long, requires = "intrinsics")]
    depth: Option<std::path::PathBuf>,
    /// The depth image's pinhole intrinsics: fx,fy,cx,cy in pixels
    /// (CameraInfo.k[0], k[4], k[2], k[5]; rectified, no distortion).
    #[arg(long, value_parser = parse_floats::<4>, requires = "depth")]
    intrinsics: Option<[f64; 4]>,
    /// world_from_sensor: x,y,z (metres) and quaternion qx,qy,qz,qw.
    #[arg(long, value_parser = parse_floats::<7>, allow_hyphen_values = true)]
    sensor_pose: [f64; 7],
    /// Units of the file's coordinates.
    #[arg(long, value_enum, default_value = "m")]
    cloud_units: UnitsArg,
}

/// A 16-bit greyscale PNG as a `16UC1` depth image (millimetres).
fn read_depth_png(
    path: &std::path::Path,
    [fx, fy, cx, cy]: [f64; 4],
) -> anyhow::Result<pb::DepthImage> {
    let file = std::fs::File::open(path)?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    // Keep 16-bit samples as they are (no stripping to 8 bits).
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info()?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        anyhow::bail!(
            "{}: a depth image must be 16-bit greyscale (millimetres); this one is {:?} at {:?}",
            path.display(),
            info.color_type,
            info.bit_depth
        );
    }
    let mut data = vec![0; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut data)?;
    data.truncate(frame.buffer_size());
    Ok(pb::DepthImage {
        height,
        width,
        encoding: "16UC1".into(),
        // PNG stores 16-bit samples big-endian.
        is_bigendian: true,
        step: u32::try_from(frame.line_size)?,
        data,
        intrinsics: Some(pb::CameraIntrinsics {
            fx,
            fy,
            cx,
            cy,
            distortion_model: String::new(),
            d: Vec::new(),
        }),
        frame_id: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    })
}

impl CloudArgs {
    /// The file's points as a wire cloud (organisation kept), or its depth
    /// image, and the pose.
    fn load(&self) -> anyhow::Result<(Option<pb::PointCloud>, Option<pb::DepthImage>, pb::Pose)> {
        let [x, y, z, qx, qy, qz, qw] = self.sensor_pose;
        // Sent as given: the server checks |q| ≈ 1 and names the field.
        let pose = pb::Pose {
            position: Some(pb::Vec3 { x, y, z }),
            orientation: Some(pb::Quaternion {
                x: qx,
                y: qy,
                z: qz,
                w: qw,
            }),
        };
        if let (Some(depth), Some(k)) = (&self.depth, self.intrinsics) {
            let image =
                read_depth_png(depth, k).with_context(|| format!("reading {}", depth.display()))?;
            return Ok((None, Some(image), pose));
        }
        let path = self
            .cloud
            .as_ref()
            .context("--cloud or --depth is required")?;
        let mut file = locus_client::cloud_file::read_cloud_file(path)
            .with_context(|| format!("reading {}", path.display()))?;
        if matches!(self.cloud_units, UnitsArg::Mm) {
            for p in &mut file.points {
                for c in p.iter_mut() {
                    *c *= 1e-3;
                }
            }
        }
        let frame = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let cloud = locus_client::point_cloud(&file.points, file.width, file.height, &frame);
        Ok((Some(cloud), None, pose))
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Auto,
    FullScene,
    ConstraintsOnly,
}

/// What the parts are looked for: `pick` searches the source regions only
/// and drops parts already placed in a target region.
#[derive(Clone, Copy, ValueEnum)]
enum PurposeArg {
    Inspect,
    Pick,
}

#[derive(Clone, Copy, ValueEnum)]
enum ActionArg {
    Pick,
    Place,
    Observe,
    Teleop,
}

#[derive(Clone, Copy, ValueEnum)]
enum KindArg {
    Point,
    Belt,
    Table,
    Fixture,
}

#[derive(Clone, Copy, ValueEnum)]
enum RoleArg {
    Source,
    Target,
    Observed,
}

fn role_name(role: i32) -> &'static str {
    match pb::ConstraintRole::try_from(role) {
        Ok(pb::ConstraintRole::Source) => "source",
        Ok(pb::ConstraintRole::Target) => "target",
        Ok(pb::ConstraintRole::Observed) => "observed",
        _ => "-",
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum UnitsArg {
    M,
    Mm,
}

fn parse_floats<const N: usize>(s: &str) -> Result<[f64; N], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(format!(
            "expected {N} comma-separated numbers, got {}",
            parts.len()
        ));
    }
    let mut out = [0.0; N];
    for (slot, p) in out.iter_mut().zip(parts) {
        *slot = p.parse().map_err(|e| format!("{p:?}: {e}"))?;
    }
    Ok(out)
}

fn kind_name(kind: i32) -> &'static str {
    match pb::ConstraintKind::try_from(kind) {
        Ok(pb::ConstraintKind::Point) => "point",
        Ok(pb::ConstraintKind::Belt) => "belt",
        Ok(pb::ConstraintKind::Table) => "table",
        Ok(pb::ConstraintKind::Fixture) => "fixture",
        _ => "?",
    }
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

fn path_name(path: i32) -> &'static str {
    match pb::LocatePath::try_from(path) {
        Ok(pb::LocatePath::Constraint) => "constraint",
        Ok(pb::LocatePath::Fallback) => "fallback",
        Ok(pb::LocatePath::FullScene) => "full_scene",
        _ => "?",
    }
}

fn v3(v: &Option<pb::Vec3>) -> String {
    v.as_ref().map_or_else(
        || "-".into(),
        |v| format!("({:.3}, {:.3}, {:.3})", v.x, v.y, v.z),
    )
}

fn time(t: &Option<prost_types::Timestamp>) -> String {
    t.as_ref().map_or_else(
        || "-".into(),
        |t| format!("{}.{:03}", t.seconds, t.nanos / 1_000_000),
    )
}

/// Prints rows as aligned columns.
fn table(header: &[&str], rows: &[Vec<String>]) {
    let mut widths: Vec<usize> = header.iter().map(|h| h.len()).collect();
    for row in rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let line = |cells: Vec<String>| {
        let parts: Vec<String> = cells
            .iter()
            .zip(&widths)
            .map(|(c, w)| format!("{c:<w$}"))
            .collect();
        println!("{}", parts.join("  ").trim_end());
    };
    line(header.iter().map(|h| h.to_string()).collect());
    for row in rows {
        line(row.clone());
    }
}

fn geometry(c: &pb::Constraint) -> String {
    use pb::constraint::Geometry;
    match &c.geometry {
        Some(Geometry::Point(p)) => format!("centre {}", v3(&p.center)),
        Some(Geometry::Belt(b)) => format!(
            "through {} along {}, t in [{:.3}, {:.3}] m",
            v3(&b.point),
            v3(&b.direction),
            b.t_min,
            b.t_max
        ),
        Some(Geometry::Table(t)) => format!(
            "through {} normal {}, {:.2} x {:.2} m",
            v3(&t.point),
            v3(&t.normal),
            t.u_max - t.u_min,
            t.w_max - t.w_min
        ),
        Some(Geometry::Fixture(f)) => {
            let occupied = f.slots.iter().filter(|s| s.occupied).count();
            format!(
                "origin {} spans {} {}, {}x{} slots, {occupied} occupied",
                v3(&f.origin),
                v3(&f.span1),
                v3(&f.span2),
                f.n_max - f.n_min + 1,
                f.m_max - f.m_min + 1
            )
        }
        None => "-".into(),
    }
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let options = ClientOptions::from_files(
        cli.token.clone(),
        cli.ca.as_deref(),
        cli.cert.as_deref(),
        cli.key.as_deref(),
    )?;
    let mut client = LocusClient::connect_with(cli.server.clone(), &options).await?;
    match cli.command {
        Command::Health => {
            let status = client.health().await?;
            let serving = status == tonic_health::pb::health_check_response::ServingStatus::Serving;
            if cli.json {
                println!("{}", serde_json::json!({ "status": status.as_str_name() }));
            } else {
                println!("{}", status.as_str_name());
            }
            return Ok(if serving {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            });
        }
        Command::Ping => {
            let start = std::time::Instant::now();
            let version = client.ping().await?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            if cli.json {
                println!(
                    "{}",
                    serde_json::json!({ "version": version, "rtt_ms": ms })
                );
            } else {
                println!("locus-server {version}: {ms:.2} ms");
            }
        }
        Command::Events(EventsCommand::Record {
            object_type,
            position,
            orientation,
            action,
            source,
        }) => {
            let [x, y, z, w] = orientation;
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
            if cli.json {
                println!("{}", serde_json::json!({ "event_id": id }));
            } else {
                println!("recorded event {id}");
            }
        }
        Command::Events(EventsCommand::List { object_type, limit }) => {
            let mut events = Vec::new();
            let mut token = String::new();
            while events.len() < limit {
                let page_size = u32::try_from((limit - events.len()).min(1000)).unwrap_or(1000);
                let page = client
                    .list_events(object_type.as_deref(), page_size, &token)
                    .await?;
                events.extend(page.events);
                if page.next_page_token.is_empty() {
                    break;
                }
                token = page.next_page_token;
            }
            if cli.json {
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
            } else {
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
            }
        }
        Command::Constraints(ConstraintsCommand::List {
            object_type,
            kind,
            role,
            retired,
        }) => {
            let kind = match kind {
                None => pb::ConstraintKind::Unspecified,
                Some(KindArg::Point) => pb::ConstraintKind::Point,
                Some(KindArg::Belt) => pb::ConstraintKind::Belt,
                Some(KindArg::Table) => pb::ConstraintKind::Table,
                Some(KindArg::Fixture) => pb::ConstraintKind::Fixture,
            };
            let role = match role {
                None => pb::ConstraintRole::Unspecified,
                Some(RoleArg::Source) => pb::ConstraintRole::Source,
                Some(RoleArg::Target) => pb::ConstraintRole::Target,
                Some(RoleArg::Observed) => pb::ConstraintRole::Observed,
            };
            let constraints = client
                .list_constraints_with(pb::ListConstraintsRequest {
                    object_type: object_type.unwrap_or_default(),
                    kind: kind.into(),
                    include_retired: retired,
                    role: role.into(),
                })
                .await?;
            if cli.json {
                let rows: Vec<_> = constraints
                    .iter()
                    .map(|c| {
                        serde_json::json!({
                            "id": c.id, "object_type": c.object_type, "kind": kind_name(c.kind), "role": role_name(c.role),
                            "structured": c.structured, "stable_pose_id": c.structured.then_some(c.stable_pose_id),
                            "epsilon": c.epsilon, "crop_epsilon": c.crop_epsilon, "provisional": c.provisional,
                            "support": c.support, "rms_residual": c.rms_residual,
                            "origin": if c.origin == pb::ConstraintOrigin::Declared as i32 { "declared" } else { "learned" },
                            "geometry": geometry(c),
                        })
                    })
                    .collect();
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                let rows: Vec<Vec<String>> = constraints
                    .iter()
                    .map(|c| {
                        vec![
                            c.id.clone(),
                            kind_name(c.kind).into(),
                            role_name(c.role).into(),
                            if c.structured {
                                format!("pose {}", c.stable_pose_id)
                            } else {
                                "any".into()
                            },
                            format!("{:.3}", c.epsilon),
                            format!("{:.3}", c.crop_epsilon),
                            c.support.to_string(),
                            format!("{:.1}", c.rms_residual * 1e3),
                            if c.origin == pb::ConstraintOrigin::Declared as i32 {
                                "declared"
                            } else if c.provisional {
                                "provisional"
                            } else {
                                "learned"
                            }
                            .into(),
                            geometry(c),
                        ]
                    })
                    .collect();
                table(
                    &[
                        "ID",
                        "KIND",
                        "ROLE",
                        "STABLE POSE",
                        "EPS (m)",
                        "CROP EPS (m)",
                        "SUPPORT",
                        "RMS (mm)",
                        "ORIGIN",
                        "GEOMETRY",
                    ],
                    &rows,
                );
            }
        }
        Command::SuggestPlace { object_type } => {
            let s = client
                .suggest_place(pb::SuggestPlaceRequest {
                    object_type,
                    ..Default::default()
                })
                .await?;
            let p = s.pose.and_then(|p| p.position).unwrap_or_default();
            if cli.json {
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
        }
        Command::StablePoses { object_type } => {
            let poses = client.stable_poses(&object_type).await?;
            if cli.json {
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
        }
        Command::Models(ModelsCommand::Register {
            object_type,
            file,
            units,
        }) => {
            let bytes =
                std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
            let units = match units {
                UnitsArg::M => pb::LengthUnit::Metres,
                UnitsArg::Mm => pb::LengthUnit::Millimetres,
            };
            let model = client
                .register_model(&object_type, bytes, pb::MeshFormat::Unspecified, units)
                .await?;
            print_models(&[model], cli.json)?;
        }
        Command::Models(ModelsCommand::List) => {
            let models = client.list_models().await?;
            print_models(&models, cli.json)?;
        }
        Command::Locate {
            object_type,
            cloud,
            mode,
            max_instances,
            purpose,
        } => {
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
            print_locate(&r, start.elapsed().as_secs_f64() * 1e3, cli.json)?;
        }
        Command::Segment { object_type, cloud } => {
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
            print_segment(&r, cli.json)?;
        }
        Command::Backup { out } => {
            let s = locus_client::backup::backup(&mut client, &cli.server, &out).await?;
            for (object_type, reason) in &s.skipped_models {
                eprintln!("locus: warning: model {object_type:?} skipped: {reason}");
            }
            if cli.json {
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
                    "backed up {} events, {} models, {} declared constraints, {} configs to {} ({} bytes) in {:.2} s",
                    s.events,
                    s.models,
                    s.declared_constraints,
                    s.configs,
                    s.path.display(),
                    s.bytes,
                    s.seconds
                );
            }
        }
        Command::Restore { input, force } => {
            let s = locus_client::backup::restore(&mut client, &input, force).await?;
            if cli.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "events": s.events, "models": s.models,
                        "declared_constraints": s.declared_constraints, "configs": s.configs,
                        "seconds": s.seconds,
                    })
                );
            } else {
                println!(
                    "restored {} events, {} models, {} declared constraints, {} configs in {:.2} s",
                    s.events, s.models, s.declared_constraints, s.configs, s.seconds
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_locate(r: &pb::LocateResponse, rtt_ms: f64, json: bool) -> anyhow::Result<()> {
    let t = r.timings.unwrap_or_default();
    if json {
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
        let out = serde_json::json!({
            "detections": detections, "path": path_name(r.path),
            "points_in": r.points_in, "points_searched": r.points_searched,
            "dropped_stable_pose": r.dropped_stable_pose, "dropped_blacklist": r.dropped_blacklist,
            "timings": { "segment_ms": t.segment_ms, "estimate_ms": t.estimate_ms,
                         "refine_ms": t.refine_ms, "total_ms": t.total_ms },
            "rtt_ms": rtt_ms,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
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
    Ok(())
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

fn print_models(models: &[pb::ModelInfo], json: bool) -> anyhow::Result<()> {
    if json {
        let rows: Vec<_> = models
            .iter()
            .map(|m| {
                serde_json::json!({
                    "object_type": m.object_type, "diameter": m.diameter, "triangles": m.triangles,
                    "surface_points": m.surface_points, "voting_points": m.voting_points,
                    "preparation_ms": m.preparation_ms,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        let rows: Vec<Vec<String>> = models
            .iter()
            .map(|m| {
                vec![
                    m.object_type.clone(),
                    format!("{:.1}", m.diameter * 1e3),
                    m.triangles.to_string(),
                    m.surface_points.to_string(),
                    m.voting_points.to_string(),
                    format!("{:.0}", m.preparation_ms),
                ]
            })
            .collect();
        table(
            &[
                "TYPE",
                "DIAMETER (mm)",
                "TRIANGLES",
                "SURFACE PTS",
                "VOTING PTS",
                "PREP (ms)",
            ],
            &rows,
        );
    }
    Ok(())
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli).await {
        Ok(code) => code,
        Err(e) => {
            eprintln!("locus: {e:#}");
            ExitCode::FAILURE
        }
    }
}
