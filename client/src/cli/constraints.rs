//! `locus constraints`: the learned and declared constraints.

use clap::{Subcommand, ValueEnum};
use locus_client::{LocusClient, pb};

use super::{kind_name, table, v3};

#[derive(Subcommand)]
pub enum ConstraintsCommand {
    /// List constraints.
    List(ListArgs),
}

#[derive(clap::Args)]
pub struct ListArgs {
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
}

#[derive(Clone, Copy, ValueEnum)]
pub enum KindArg {
    Point,
    Belt,
    Table,
    Fixture,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum RoleArg {
    Source,
    Target,
    Observed,
}

pub async fn run(
    client: &mut LocusClient,
    command: ConstraintsCommand,
    json: bool,
) -> anyhow::Result<()> {
    let ConstraintsCommand::List(ListArgs {
        object_type,
        kind,
        role,
        retired,
    }) = command;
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
    print_constraints(&constraints, json)
}

fn print_constraints(constraints: &[pb::Constraint], json: bool) -> anyhow::Result<()> {
    if json {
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
    Ok(())
}

fn role_name(role: i32) -> &'static str {
    match pb::ConstraintRole::try_from(role) {
        Ok(pb::ConstraintRole::Source) => "source",
        Ok(pb::ConstraintRole::Target) => "target",
        Ok(pb::ConstraintRole::Observed) => "observed",
        _ => "-",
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
