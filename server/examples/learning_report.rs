//! The learning benchmark: seeded pose events on each kind of constraint with
//! 2 mm position noise, 1° orientation noise and 10 % outliers, fed to the
//! learner one at a time; prints how many events each kind needs, the fit
//! errors and the per-event update time.
//!
//! `cargo run --release -p locus-server --example learning_report`

use std::time::Instant;

use locus_server::constraints::{Constraint, ConstraintKind, Geometry};
use locus_server::events::{Action, EventId, ObjectType, PoseEvent, StoredEvent, Timestamp};
use locus_server::learner::{ConstraintChange, Learner, LearnerConfig};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

const TRIALS: u64 = 200;
const EVENTS: usize = 40;
const OUTLIER_RATE: f64 = 0.10;

struct Gen {
    rng: Pcg64,
    id: u64,
    position: Normal<f64>,
    angle: Normal<f64>,
}

impl Gen {
    fn new(seed: u64) -> Self {
        Self {
            rng: Pcg64::seed_from_u64(seed),
            id: 1,
            position: Normal::new(0.0, 0.002).expect("σ > 0"),
            angle: Normal::new(0.0, 1f64.to_radians()).expect("σ > 0"),
        }
    }

    fn u(&mut self, lo: f64, hi: f64) -> f64 {
        self.rng.random_range(lo..hi)
    }

    fn event(&mut self, action: Action, at: Point3<f64>, base: UnitQuaternion<f64>) -> StoredEvent {
        let noise = Vector3::new(
            self.position.sample(&mut self.rng),
            self.position.sample(&mut self.rng),
            self.position.sample(&mut self.rng),
        );
        let yaw = UnitQuaternion::from_axis_angle(
            &Vector3::z_axis(),
            self.rng.random_range(0.0..std::f64::consts::TAU),
        );
        let wobble = UnitQuaternion::from_euler_angles(
            self.angle.sample(&mut self.rng),
            self.angle.sample(&mut self.rng),
            self.angle.sample(&mut self.rng),
        );
        let id = self.id;
        self.id += 1;
        StoredEvent {
            id: EventId(id),
            event: PoseEvent {
                object_type: ObjectType::try_new("part").expect("valid label"),
                world_from_object: Isometry3::from_parts(
                    Translation3::from((at + noise).coords),
                    wobble * yaw * base,
                ),
                action,
                time: Timestamp(i64::try_from(id).unwrap_or(0) * 1_000_000_000),
                source: String::new(),
            },
        }
    }
}

/// One random instance of a kind: where its k-th on-structure event is, and
/// the truth to compare the fit with.
struct Truth {
    kind: ConstraintKind,
    origin: Point3<f64>,
    /// Belt direction, table normal, or fixture span 1.
    axis: Vector3<f64>,
    /// Fixture span 2.
    axis2: Vector3<f64>,
}

fn instance(kind: ConstraintKind, g: &mut Gen) -> Truth {
    let origin = Point3::new(g.u(-0.5, 0.5), g.u(-0.5, 0.5), g.u(0.5, 1.0));
    let azimuth = g.u(0.0, std::f64::consts::TAU);
    let (axis, axis2) = match kind {
        ConstraintKind::Belt => (
            Vector3::new(azimuth.cos(), azimuth.sin(), g.u(-0.05, 0.05)).normalize(),
            Vector3::zeros(),
        ),
        ConstraintKind::Table => (
            Vector3::new(g.u(-0.05, 0.05), g.u(-0.05, 0.05), 1.0).normalize(),
            Vector3::zeros(),
        ),
        ConstraintKind::Fixture => {
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), azimuth);
            (
                r * Vector3::new(0.1, 0.0, 0.0),
                r * Vector3::new(0.0, 0.1, 0.0),
            )
        }
        ConstraintKind::Point => (Vector3::zeros(), Vector3::zeros()),
    };
    Truth {
        kind,
        origin,
        axis,
        axis2,
    }
}

impl Truth {
    fn sample(&self, k: usize, g: &mut Gen) -> Point3<f64> {
        match self.kind {
            ConstraintKind::Point => self.origin,
            ConstraintKind::Belt => self.origin + self.axis * g.u(0.0, 0.5),
            ConstraintKind::Table => {
                let u = self.axis.cross(&Vector3::y()).normalize();
                let w = self.axis.cross(&u);
                self.origin + u * g.u(0.0, 0.5) + w * g.u(0.0, 0.4)
            }
            ConstraintKind::Fixture => {
                // Row-major fill of a 3 × 4 fixture, then round again.
                let k = i32::try_from(k % 12).unwrap_or(0);
                self.origin + self.axis * f64::from(k % 3) + self.axis2 * f64::from(k / 3)
            }
        }
    }

    /// The fit errors: (direction or normal error °, offset mm, span mm).
    fn errors(&self, c: &Constraint) -> (f64, f64, f64) {
        let angle = |a: &Vector3<f64>, b: &Vector3<f64>| {
            a.normalize()
                .dot(&b.normalize())
                .abs()
                .min(1.0)
                .acos()
                .to_degrees()
        };
        match &c.geometry {
            Geometry::Point(p) => (0.0, (p.center - self.origin).norm() * 1e3, 0.0),
            Geometry::Belt(b) => {
                let d = self.origin - b.point;
                let off = (d - b.direction.into_inner() * d.dot(&b.direction)).norm();
                (angle(&b.direction, &self.axis), off * 1e3, 0.0)
            }
            Geometry::Table(t) => {
                let off = (self.origin - t.point).dot(&t.normal).abs();
                (angle(&t.normal, &self.axis), off * 1e3, 0.0)
            }
            Geometry::Fixture(f) => {
                let pair = |a: &Vector3<f64>, b: &Vector3<f64>| (a - b).norm().min((a + b).norm());
                let straight = pair(&f.span1, &self.axis).max(pair(&f.span2, &self.axis2));
                let crossed = pair(&f.span1, &self.axis2).max(pair(&f.span2, &self.axis));
                // The nearest node to the true origin.
                let node = (f.n_min..=f.n_max)
                    .flat_map(|n| (f.m_min..=f.m_max).map(move |m| (n, m)))
                    .map(|(n, m)| (f.node(n, m) - self.origin).norm())
                    .fold(f64::INFINITY, f64::min);
                (0.0, node * 1e3, straight.min(crossed) * 1e3)
            }
        }
    }
}

fn outlier(truth: &Truth, g: &mut Gen) -> (Point3<f64>, UnitQuaternion<f64>) {
    if g.u(0.0, 1.0) < 0.5 {
        // A dropped part: anywhere in a 3 m × 3 m × 1 m cell.
        (
            Point3::new(g.u(-1.5, 1.5), g.u(-1.5, 1.5), g.u(0.0, 1.0)),
            lying(),
        )
    } else {
        // A mislabelled pose: on the structure, upside down.
        let k = g.rng.random_range(0..12);
        let at = truth.sample(k, g);
        (
            at,
            UnitQuaternion::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, 0.0),
        )
    }
}

fn lying() -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0)
}

/// The learner's active constraint nearest `at` (the last on-structure
/// position, noise-free) if it holds `at` and is of the truth's kind.
fn found<'a>(learner: &'a Learner, truth: &Truth, at: &Point3<f64>) -> Option<&'a Constraint> {
    let ty = ObjectType::try_new("part").ok()?;
    learner
        .constraints_of(&ty)
        .min_by(|a, b| a.geometry.distance(at).total_cmp(&b.geometry.distance(at)))
        .filter(|c| c.contains(at) && c.kind() == truth.kind)
}

/// Active constraints other than the one found.
fn spurious(learner: &Learner) -> usize {
    ObjectType::try_new("part")
        .map(|ty| learner.constraints_of(&ty).count().saturating_sub(1))
        .unwrap_or(0)
}

struct Row {
    until: Vec<usize>,
    until_clean: Vec<usize>,
    stays: usize,
    spurious: usize,
    angle: Vec<f64>,
    offset: Vec<f64>,
    span: Vec<f64>,
    times_ns: Vec<f64>,
}

fn run(kind: ConstraintKind, outliers: bool, seed: u64, row: &mut Row) {
    let mut g = Gen::new(seed);
    let truth = instance(kind, &mut g);
    let mut learner = Learner::new(LearnerConfig::default());
    let mut on_structure = 0;
    let mut first_right = None;
    let mut right_at_end = false;
    let mut last_at = truth.origin;
    for _ in 0..EVENTS {
        let is_outlier = outliers && g.u(0.0, 1.0) < OUTLIER_RATE;
        let event = if is_outlier {
            let (at, base) = outlier(&truth, &mut g);
            g.event(Action::Pick, at, base)
        } else {
            let at = truth.sample(on_structure, &mut g);
            on_structure += 1;
            last_at = at;
            g.event(Action::Pick, at, lying())
        };
        let start = Instant::now();
        let changes = learner.observe(&event);
        let elapsed = start.elapsed();
        std::hint::black_box(changes);
        if outliers {
            row.times_ns.push(elapsed.as_nanos() as f64);
        }
        right_at_end = on_structure > 0 && found(&learner, &truth, &last_at).is_some();
        if right_at_end && first_right.is_none() {
            first_right = Some(on_structure);
        }
    }
    let until = first_right.unwrap_or(usize::MAX);
    if outliers {
        row.until.push(until);
        if right_at_end {
            row.stays += 1;
        }
        row.spurious += spurious(&learner);
        if let Some(c) = found(&learner, &truth, &last_at) {
            let (a, o, s) = truth.errors(c);
            row.angle.push(a);
            row.offset.push(o);
            row.span.push(s);
        }
    } else {
        row.until_clean.push(until);
    }
}

fn percentile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i]
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

fn at_target(until: &[usize], target: usize) -> f64 {
    100.0 * until.iter().filter(|u| **u <= target).count() as f64 / until.len().max(1) as f64
}

fn median(until: &[usize]) -> String {
    let mut v = until.to_vec();
    v.sort_unstable();
    match v.get(v.len() / 2) {
        Some(&usize::MAX) | None => "never".into(),
        Some(m) => m.to_string(),
    }
}

/// Steady state: the rotorcap cell (picks on a belt, places into a 3 × 4
/// fixture, the fixture emptied by picks elsewhere) for many events.
fn steady_state(events: u64) -> (f64, f64) {
    let mut g = Gen::new(12345);
    let mut learner = Learner::new(LearnerConfig::default());
    let origin = Point3::new(1.0, 0.3, 0.75);
    let mut times = Vec::with_capacity(usize::try_from(events).unwrap_or(0));
    let mut created = [0u32; 4];
    let mut retired = 0u32;
    let (mut covered, mut on_structure) = (0u64, 0u64);
    let ty = ObjectType::try_new("part").ok();
    let start_all = Instant::now();
    for k in 0..events {
        let (event, at) = if g.u(0.0, 1.0) < OUTLIER_RATE {
            let at = Point3::new(g.u(-1.5, 1.5), g.u(-1.5, 1.5), g.u(0.0, 1.0));
            (g.event(Action::Pick, at, lying()), None)
        } else if k % 2 == 0 {
            let at = Point3::new(0.2 + g.u(0.0, 0.6), -0.5, 0.8);
            (g.event(Action::Pick, at, lying()), Some(at))
        } else {
            let slot = i32::try_from((k / 2) % 12).unwrap_or(0);
            let at =
                origin + Vector3::new(0.1 * f64::from(slot % 3), 0.1 * f64::from(slot / 3), 0.0);
            (g.event(Action::Place, at, lying()), Some(at))
        };
        // Would the constraints before this event have cropped to it?
        if let (Some(at), Some(t), true) = (at, &ty, k >= 100) {
            on_structure += 1;
            if learner.constraints_of(t).any(|c| c.contains(&at)) {
                covered += 1;
            }
        }
        let start = Instant::now();
        let changes = learner.observe(&event);
        times.push(start.elapsed().as_nanos() as f64);
        for change in &changes {
            match change {
                ConstraintChange::Created(c) => {
                    created[match c.kind() {
                        ConstraintKind::Point => 0,
                        ConstraintKind::Belt => 1,
                        ConstraintKind::Table => 2,
                        ConstraintKind::Fixture => 3,
                    }] += 1;
                }
                ConstraintChange::Retired(_) => retired += 1,
                ConstraintChange::Updated(_) => {}
            }
        }
    }
    let total = start_all.elapsed().as_secs_f64() * 1e6 / events as f64;
    let kinds: Vec<_> = ty
        .iter()
        .flat_map(|t| {
            learner
                .constraints_of(t)
                .map(|c| (c.id.0.clone(), c.support))
        })
        .collect();
    println!(
        "steady state, {events} events (rotorcap-like cell, 10 % outliers anywhere): active at the end {kinds:?}"
    );
    println!(
        "  created point {} / belt {} / table {} / fixture {}, retired {retired}; on-structure events inside an active constraint (after the first 100 events): {:.2} %",
        created[0],
        created[1],
        created[2],
        created[3],
        100.0 * covered as f64 / on_structure.max(1) as f64
    );
    (total, percentile(&times, 0.99) / 1e3)
}

fn main() {
    println!(
        "learning benchmark: {TRIALS} seeded trials per kind, {EVENTS} events each, σ = 2 mm, 1° orientation noise, {:.0} % outliers (half dropped anywhere in a 3 m × 3 m × 1 m cell, half on the structure but upside down); events until right count on-structure events\n",
        OUTLIER_RATE * 100.0
    );
    println!(
        "| kind | target | median events until right (clean / 10 % outliers) | right by target (clean / outliers) | right at end | other active at end | direction/normal error ° (mean / p95) | offset mm (mean / p95) | lattice span error mm (mean / p95) | update µs (mean / p99) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut all_times = Vec::new();
    for (kind, target) in [
        (ConstraintKind::Point, 2),
        (ConstraintKind::Belt, 3),
        (ConstraintKind::Table, 4),
        (ConstraintKind::Fixture, 5),
    ] {
        let mut row = Row {
            until: Vec::new(),
            until_clean: Vec::new(),
            stays: 0,
            spurious: 0,
            angle: Vec::new(),
            offset: Vec::new(),
            span: Vec::new(),
            times_ns: Vec::new(),
        };
        for seed in 0..TRIALS {
            run(kind, false, seed, &mut row);
            run(kind, true, seed, &mut row);
        }
        let angle = if matches!(kind, ConstraintKind::Belt | ConstraintKind::Table) {
            format!(
                "{:.2} / {:.2}",
                mean(&row.angle),
                percentile(&row.angle, 0.95)
            )
        } else {
            "–".into()
        };
        let span = if kind == ConstraintKind::Fixture {
            format!(
                "{:.2} / {:.2}",
                mean(&row.span),
                percentile(&row.span, 0.95)
            )
        } else {
            "–".into()
        };
        println!(
            "| {} | {target} | {} / {} | {:.0} % / {:.0} % | {:.0} % | {:.2} | {angle} | {:.2} / {:.2} | {span} | {:.2} / {:.2} |",
            kind.as_str(),
            median(&row.until_clean),
            median(&row.until),
            at_target(&row.until_clean, target),
            at_target(&row.until, target),
            100.0 * row.stays as f64 / TRIALS as f64,
            row.spurious as f64 / TRIALS as f64,
            mean(&row.offset),
            percentile(&row.offset, 0.95),
            mean(&row.times_ns) / 1e3,
            percentile(&row.times_ns, 0.99) / 1e3,
        );
        all_times.extend(row.times_ns);
    }
    println!(
        "\nall trials: update mean {:.2} µs, p99 {:.2} µs, max {:.2} µs",
        mean(&all_times) / 1e3,
        percentile(&all_times, 0.99) / 1e3,
        percentile(&all_times, 1.0) / 1e3
    );
    let (mean_us, p99_us) = steady_state(200_000);
    println!("steady state: update mean {mean_us:.2} µs, p99 {p99_us:.2} µs");
}
