//! The experiment's figures, as PNG and SVG (plotters): paper Fig. 8 (time of
//! each pick-and-place attempt) and Fig. 9 (accumulated locate time by
//! category).
//!
//! Text is drawn with DejaVu Sans, bundled (`assets/DejaVuSans.ttf`, Bitstream
//! Vera licence, `assets/DejaVuSans-LICENSE.txt`) and registered with
//! plotters' ab_glyph backend, so no system fonts are needed.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::sim::{Category, Mode, RunRecord};

/// DejaVu Sans, from Debian's fonts-dejavu-core.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    /// The file.
    pub path: String,
    /// The backend's message.
    pub message: String,
}

/// Registers the bundled font as `sans-serif` (once per process).
pub fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TTF, checked by a test.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

fn colour(mode: Mode) -> RGBColor {
    match mode {
        Mode::WithoutConstraints => RGBColor(200, 30, 30),
        Mode::WithConstraints => RGBColor(30, 70, 200),
    }
}

fn category_colour(c: Category) -> RGBColor {
    match c {
        Category::SceneSuccess => RGBColor(200, 60, 60),
        Category::SceneFailure => RGBColor(245, 170, 150),
        Category::ConstraintSuccess => RGBColor(40, 90, 200),
        Category::ConstraintFailure => RGBColor(150, 185, 240),
    }
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Fig. 8: time of each pick-and-place attempt (s) against the attempt's
/// number, one thin line per repetition and a thick mean per mode.
fn draw_fig8<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, runs: &[RunRecord]) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let max_len = runs.iter().map(|r| r.iterations.len()).max().unwrap_or(1);
    let max_s = runs
        .iter()
        .flat_map(|r| r.iterations.iter().map(|i| i.pick_place_s))
        .fold(1.0_f64, f64::max);
    // The robot's 4 s of pick and place are in every attempt: start the axis
    // just below the fastest so the locate's share shows.
    let min_s = runs
        .iter()
        .flat_map(|r| r.iterations.iter().map(|i| i.pick_place_s))
        .fold(max_s, f64::min);
    let min_s = (min_s - 0.25 * (max_s - min_s).max(0.4)).max(0.0);
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Time of each pick-and-place (cf. paper Fig. 8)",
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(
            0.5_f64..max_len as f64 + 0.5,
            min_s..max_s + 0.1 * (max_s - min_s),
        )?;
    chart
        .configure_mesh()
        .x_label_formatter(&|x| format!("{x:.0}"))
        .x_desc("iteration (pick-and-place attempt)")
        .y_desc("time (s)")
        .label_style(("sans-serif", 14))
        .draw()?;
    for mode in Mode::BOTH {
        let c = colour(mode);
        let mine: Vec<&RunRecord> = runs.iter().filter(|r| r.mode == mode).collect();
        for run in &mine {
            chart.draw_series(LineSeries::new(
                run.iterations
                    .iter()
                    .map(|i| (i.iteration as f64 + 1.0, i.pick_place_s)),
                c.mix(0.25).stroke_width(1),
            ))?;
        }
        let mean: Vec<(f64, f64)> = (0..max_len)
            .filter_map(|k| {
                let v: Vec<f64> = mine
                    .iter()
                    .filter_map(|r| r.iterations.get(k).map(|i| i.pick_place_s))
                    .collect();
                (!v.is_empty()).then(|| (k as f64 + 1.0, v.iter().sum::<f64>() / v.len() as f64))
            })
            .collect();
        chart
            .draw_series(LineSeries::new(mean.clone(), c.stroke_width(3)))?
            .label(format!("{mode} (mean of {})", mine.len()))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
        chart.draw_series(
            mean.iter()
                .map(|&(x, y)| Circle::new((x, y), 3, c.filled())),
        )?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Per mode, the mean over repetitions of the locate time (s) spent in each
/// category (paper Fig. 9).
#[must_use]
pub fn locate_time_by_category(runs: &[RunRecord]) -> Vec<(Mode, Vec<(Category, f64)>)> {
    Mode::BOTH
        .iter()
        .map(|&mode| {
            let mine: Vec<&RunRecord> = runs.iter().filter(|r| r.mode == mode).collect();
            let n = mine.len().max(1) as f64;
            let sums = Category::ALL
                .iter()
                .map(|&c| {
                    let s: f64 = mine
                        .iter()
                        .flat_map(|r| &r.locates)
                        .filter(|l| l.category == c)
                        .map(|l| l.locate_ms / 1e3)
                        .sum();
                    (c, s / n)
                })
                .collect();
            (mode, sums)
        })
        .collect()
}

/// Fig. 9: stacked bars of accumulated locate time per fill, by category.
fn draw_fig9<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, runs: &[RunRecord]) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let data = locate_time_by_category(runs);
    let top = data
        .iter()
        .map(|(_, v)| v.iter().map(|(_, s)| s).sum::<f64>())
        .fold(0.01_f64, f64::max);
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Accumulated locate time per fill (cf. paper Fig. 9)",
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0_f64..2.0, 0.0_f64..top * 1.35)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_desc("locate time (s, mean per fill)")
        .label_style(("sans-serif", 14))
        .draw()?;
    let label = TextStyle::from(("sans-serif", 16).into_font()).pos(
        plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Top,
        ),
    );
    for (k, (mode, _)) in data.iter().enumerate() {
        let (x, y) = chart.backend_coord(&(k as f64 + 0.5, 0.0));
        root.draw(&Text::new(mode.to_string(), (x, y + 10), label.clone()))?;
    }
    for category in Category::ALL {
        let c = category_colour(category);
        let bars: Vec<Rectangle<(f64, f64)>> = data
            .iter()
            .enumerate()
            .filter_map(|(k, (_, sums))| {
                let below: f64 = sums
                    .iter()
                    .take_while(|(cat, _)| *cat != category)
                    .map(|(_, s)| s)
                    .sum();
                let s = sums.iter().find(|(cat, _)| *cat == category)?.1;
                let x = k as f64 + 0.5;
                (s > 0.0)
                    .then(|| Rectangle::new([(x - 0.25, below), (x + 0.25, below + s)], c.filled()))
            })
            .collect();
        chart
            .draw_series(bars)?
            .label(category.name())
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Writes `fig8_pick_place.{png,svg}` and `fig9_locate_time.{png,svg}` into
/// `dir`; returns the files.
///
/// # Errors
/// When a file cannot be drawn or written.
pub fn write_plots(dir: &Path, runs: &[RunRecord]) -> Result<Vec<PathBuf>, PlotError> {
    let mut files = write_one(
        dir,
        "fig8_pick_place",
        (900, 520),
        |a| draw_fig8(a, runs),
        |a| draw_fig8(a, runs),
    )?;
    files.extend(write_one(
        dir,
        "fig9_locate_time",
        (760, 560),
        |a| draw_fig9(a, runs),
        |a| draw_fig9(a, runs),
    )?);
    Ok(files)
}

fn write_one(
    dir: &Path,
    stem: &str,
    size: (u32, u32),
    png_draw: impl Fn(&DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult,
    svg_draw: impl Fn(&DrawingArea<SVGBackend<'_>, Shift>) -> DrawResult,
) -> Result<Vec<PathBuf>, PlotError> {
    register_fonts();
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    let err = |path: &Path, e: Box<dyn std::error::Error>| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    png_draw(&BitMapBackend::new(&png, size).into_drawing_area()).map_err(|e| err(&png, e))?;
    svg_draw(&SVGBackend::new(&svg, size).into_drawing_area()).map_err(|e| err(&svg, e))?;
    Ok(vec![png, svg])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{IterationRecord, LocateRecord};
    use locus_client::pb;

    fn run(mode: Mode, repetition: usize) -> RunRecord {
        let path = match mode {
            Mode::WithoutConstraints => pb::LocatePath::FullScene,
            Mode::WithConstraints => pb::LocatePath::Constraint,
        };
        let iterations = (0..12)
            .map(|k| IterationRecord {
                repetition,
                mode,
                iteration: k,
                locate_ms: 100.0 + k as f64,
                rtt_ms: 110.0,
                segment_ms: 1.0,
                estimate_ms: 90.0,
                points_in: 1000,
                points_searched: 200,
                path,
                found: 3,
                success: k != 4,
                pick_place_s: 4.1 + if k == 4 { 6.0 } else { 0.0 },
                category: Category::of_path(path, k != 4),
                add_mm: Some(1.0),
                place: None,
                locates: 1,
                refills: 0,
            })
            .collect::<Vec<_>>();
        let locates = iterations
            .iter()
            .map(|i| LocateRecord {
                repetition,
                mode,
                iteration: i.iteration,
                path,
                locate_ms: i.locate_ms,
                rtt_ms: i.rtt_ms,
                segment_ms: 1.0,
                estimate_ms: 80.0,
                refine_ms: 10.0,
                points_in: 1000,
                points_searched: 200,
                detections: 3,
                pickable: 3,
                dropped_stable_pose: 0,
                dropped_blacklist: 0,
                category: i.category,
            })
            .collect();
        RunRecord {
            repetition,
            mode,
            object_type: "rotorcap".into(),
            iterations,
            locates,
            fixture_full: true,
            constraints: Vec::new(),
            stable_poses: Vec::new(),
        }
    }

    #[test]
    fn the_figures_are_written_with_the_bundled_font() {
        let runs: Vec<RunRecord> = (0..2).flat_map(|r| Mode::BOTH.map(|m| run(m, r))).collect();
        let dir = tempfile::tempdir().unwrap();
        let files = write_plots(dir.path(), &runs).unwrap();
        assert_eq!(files.len(), 4);
        for f in &files {
            assert!(
                std::fs::metadata(f).unwrap().len() > 1000,
                "{}",
                f.display()
            );
        }
        let svg = std::fs::read_to_string(dir.path().join("fig9_locate_time.svg")).unwrap();
        assert!(svg.contains("constraint success"));
        let by = locate_time_by_category(&runs);
        let with = &by[1].1;
        let success: f64 = with
            .iter()
            .filter(|(c, _)| *c == Category::ConstraintSuccess)
            .map(|(_, s)| s)
            .sum();
        assert!((success - (1.266 - 0.104)).abs() < 1e-9, "{success}");
    }
}
