//! Debug output of rendered frames: depth and label images (PNG) and the
//! cloud as a binary PLY; and the process CPU time the benches report.

use std::io::Write;
use std::path::Path;

use plotters::backend::{BitMapBackend, DrawingBackend};
use plotters::style::{Color, RGBColor};

use crate::camera::DepthFrame;
use crate::scene::{ObjectKind, Scene};

/// Why a debug file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// Writing the file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Encoding the image failed.
    #[error("cannot write image {path}: {message}")]
    Image {
        /// The file.
        path: String,
        /// The encoder's message.
        message: String,
    },
}

/// Writes the finite points (sensor frame, m) as a binary little-endian PLY
/// with float x y z.
///
/// # Errors
/// When the file cannot be written.
pub fn write_ply(frame: &DepthFrame, path: &Path) -> Result<(), OutputError> {
    let io = |source| OutputError::Io {
        path: path.display().to_string(),
        source,
    };
    let points = frame.finite_points();
    let mut out = Vec::with_capacity(200 + 12 * points.len());
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment sensor frame, metres\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    )
    .map_err(io)?;
    for p in &points {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    std::fs::write(path, out).map_err(io)
}

/// Writes the depth (sensor z) as a grey PNG, near bright and far dark,
/// black where there is no return.
///
/// # Errors
/// When the image cannot be written.
pub fn write_depth_png(frame: &DepthFrame, path: &Path) -> Result<(), OutputError> {
    let (lo, hi) = frame
        .points
        .iter()
        .map(|p| p[2])
        .filter(|z| z.is_finite())
        .fold((f32::MAX, f32::MIN), |(lo, hi), z| (lo.min(z), hi.max(z)));
    let span = (hi - lo).max(1e-6);
    write_png(frame, path, |i| {
        let z = frame.points[i][2];
        if z.is_finite() {
            let g = (40.0 + 215.0 * (hi - z) / span) as u8;
            (g, g, g)
        } else {
            (0, 0, 0)
        }
    })
}

/// Writes the per-pixel ground truth as a PNG: parts red, distractors
/// yellow, belt blue, fixture green, table grey, each object a shade of its
/// own, black where there is no return.
///
/// # Errors
/// When the image cannot be written.
pub fn write_label_png(frame: &DepthFrame, scene: &Scene, path: &Path) -> Result<(), OutputError> {
    write_png(frame, path, |i| {
        let Some(obj) = frame.labels[i].and_then(|id| scene.get(id)) else {
            return (0, 0, 0);
        };
        let shade = (obj.id.0 * 37 % 80) as u8;
        match obj.kind {
            ObjectKind::Part => (175 + shade, 30, 30),
            ObjectKind::Distractor => (175 + shade, 175 + shade, 20),
            ObjectKind::Belt => (30, 60 + shade, 200),
            ObjectKind::Fixture => (30, 150 + shade, 60),
            ObjectKind::Table => (120, 120, 120),
        }
    })
}

fn write_png(
    frame: &DepthFrame,
    path: &Path,
    colour: impl Fn(usize) -> (u8, u8, u8),
) -> Result<(), OutputError> {
    let image = |e: &dyn std::fmt::Display| OutputError::Image {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let mut backend = BitMapBackend::new(path, (frame.width, frame.height));
    for v in 0..frame.height {
        for u in 0..frame.width {
            let i = (v * frame.width + u) as usize;
            let (r, g, b) = colour(i);
            backend
                .draw_pixel((u as i32, v as i32), RGBColor(r, g, b).to_backend_color())
                .map_err(|e| image(&e))?;
        }
    }
    backend.present().map_err(|e| image(&e))
}

/// This process's user + system CPU time so far, milliseconds (Linux
/// `/proc/self/stat`, 10 ms ticks; 0 where it cannot be read). Benches
/// report it beside wall time, which a loaded machine inflates more.
#[must_use]
pub fn process_cpu_ms() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let f: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks = |i: usize| f.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) * 10.0
}
