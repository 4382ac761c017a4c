//! The `locus` subcommands, one module each, and what they share: the
//! table printer and the names of the wire enums.

pub mod backup;
pub mod cloud_args;
pub mod constraints;
pub mod events;
pub mod health;
pub mod locate;
pub mod models;
pub mod ping;
pub mod restore;
pub mod segment;
pub mod stable_poses;
pub mod suggest_place;

use clap::ValueEnum;
use locus_client::pb;

#[derive(Clone, Copy, ValueEnum)]
pub enum UnitsArg {
    M,
    Mm,
}

pub fn parse_floats<const N: usize>(s: &str) -> Result<[f64; N], String> {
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

pub fn kind_name(kind: i32) -> &'static str {
    match pb::ConstraintKind::try_from(kind) {
        Ok(pb::ConstraintKind::Point) => "point",
        Ok(pb::ConstraintKind::Belt) => "belt",
        Ok(pb::ConstraintKind::Table) => "table",
        Ok(pb::ConstraintKind::Fixture) => "fixture",
        _ => "?",
    }
}

/// `n` and the noun, plural unless `n` is 1: "1 detection", "0 detections".
pub fn counted<T: std::fmt::Display + PartialEq + From<u8>>(n: T, noun: &str) -> String {
    let s = if n == T::from(1) { "" } else { "s" };
    format!("{n} {noun}{s}")
}

pub fn v3(v: &Option<pb::Vec3>) -> String {
    v.as_ref().map_or_else(
        || "-".into(),
        |v| format!("({:.3}, {:.3}, {:.3})", v.x, v.y, v.z),
    )
}

/// Prints rows as aligned columns.
pub fn table(header: &[&str], rows: &[Vec<String>]) {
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
