//! Segment a VGA-size organised cloud of a plausible cell against 16 mixed
//! constraints (ε = 0.12 m). Target: < 3 ms on 2 cores, aim < 1 ms.
//!
//! `cargo bench -p locus-server --bench segment`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use locus_server::cloud::{CloudView, encode, to_world};
use locus_server::constraints::{
    BeltConstraint, Constraint, ConstraintId, FixtureConstraint, Geometry, PointConstraint,
    Provenance, TableConstraint,
};
use locus_server::events::{ObjectType, Timestamp};
use locus_server::segment::{Segmenter, segment};
use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

const WIDTH: usize = 640;
const HEIGHT: usize = 480;
const EPSILON: f64 = 0.12;

fn constraint(i: usize, geometry: Geometry) -> Constraint {
    Constraint {
        id: ConstraintId(format!("rotorcap/{}-{i}", geometry.kind().as_str())),
        object_type: ObjectType::try_new("rotorcap").expect("valid label"),
        geometry,
        stable_pose: None,
        epsilon: EPSILON,
        support: 10,
        first_seen: Timestamp(0),
        last_seen: Timestamp(0),
        origin: Provenance::Learned,
        rms_residual: 0.002,
        retired: false,
        role: locus_server::constraints::Role::Source,
    }
}

/// 4 belts, 3 tables, 4 fixtures (3 × 4), 5 points over a 2 m × 1.5 m cell
/// whose bench top is z = 0.
fn constraints() -> Vec<Constraint> {
    let mut g = Vec::new();
    for (k, y) in [-0.55, -0.2, 0.15, 0.5].into_iter().enumerate() {
        let yaw = 0.05 * k as f64;
        g.push(Geometry::Belt(BeltConstraint {
            point: Point3::new(0.0, y, 0.1),
            direction: Unit::new_normalize(Vector3::new(yaw.cos(), yaw.sin(), 0.0)),
            t_min: -0.9,
            t_max: 0.9,
        }));
    }
    for (z, half_u, half_w) in [(0.0, 1.0, 0.75), (0.35, 0.3, 0.2), (0.05, 0.5, 0.2)] {
        g.push(Geometry::Table(TableConstraint {
            point: Point3::new(0.2, -0.1, z),
            normal: Vector3::z_axis(),
            axis_u: Vector3::x_axis(),
            axis_w: Vector3::y_axis(),
            u_min: -half_u,
            u_max: half_u,
            w_min: -half_w,
            w_max: half_w,
        }));
    }
    for (x, y) in [(-0.8, -0.6), (-0.8, 0.3), (0.6, -0.6), (0.6, 0.3)] {
        g.push(Geometry::Fixture(FixtureConstraint {
            origin: Point3::new(x, y, 0.02),
            span1: Vector3::new(0.08, 0.0, 0.0),
            span2: Vector3::new(0.0, 0.08, 0.0),
            n_min: 0,
            n_max: 2,
            m_min: 0,
            m_max: 3,
            slots: Vec::new(),
        }));
    }
    for (x, y) in [
        (-0.3, -0.4),
        (0.0, 0.0),
        (0.3, 0.4),
        (0.9, -0.1),
        (-0.9, 0.1),
    ] {
        g.push(Geometry::Point(PointConstraint {
            center: Point3::new(x, y, 0.05),
        }));
    }
    g.into_iter()
        .enumerate()
        .map(|(i, g)| constraint(i, g))
        .collect()
}

/// The sensor 1.2 m above the bench looking down, and an organised cloud of
/// the bench, belts, parts and clutter with 1 mm noise and 2 % holes (NaN),
/// in the sensor frame, 16-byte records.
fn scene() -> (Isometry3<f64>, Vec<u8>) {
    let world_from_sensor = Isometry3::from_parts(
        Translation3::new(0.05, -0.02, 1.2),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.02, 0.01),
    );
    let sensor_from_world = world_from_sensor.inverse();
    let mut rng = Pcg64::seed_from_u64(4);
    let noise = Normal::new(0.0, 0.001).expect("valid σ");
    let mut points = Vec::with_capacity(WIDTH * HEIGHT);
    for j in 0..HEIGHT {
        for i in 0..WIDTH {
            if rng.random::<f64>() < 0.02 {
                points.push([f32::NAN; 3]);
                continue;
            }
            let x = -1.0 + 2.0 * (i as f64 + 0.5) / WIDTH as f64;
            let y = -0.75 + 1.5 * (j as f64 + 0.5) / HEIGHT as f64;
            let on_belt = [-0.55, -0.2, 0.15, 0.5]
                .iter()
                .any(|b: &f64| (y - b).abs() < 0.06 && x.abs() < 0.9);
            let bump = (0.04 - ((x * 11.0).sin() * (y * 13.0).cos()).abs() * 0.06).max(0.0);
            let clutter = if (x - 0.1).abs() < 0.15 && (y + 0.4).abs() < 0.1 {
                0.3
            } else {
                0.0
            };
            let z = if on_belt { 0.08 } else { 0.0 } + bump + clutter + noise.sample(&mut rng);
            let p = sensor_from_world * Point3::new(x, y, z);
            points.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    (world_from_sensor, encode(&points, 16))
}

/// CPU seconds used by this process so far (user + system, 10 ms ticks), from
/// `/proc/self/stat`; `None` off Linux.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields of the line.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// CPU time and wall time per call, the least over 5 rounds of `calls`
/// calls: on a shared machine wall time measures the neighbours, CPU time
/// (summed over threads) much less so, and the least round the least.
fn cpu_per_call<T>(label: &str, calls: u32, mut f: impl FnMut() -> T) {
    let (mut best_cpu, mut best_wall) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..5 {
        let (Some(cpu0), wall0) = (cpu_seconds(), std::time::Instant::now()) else {
            return;
        };
        for _ in 0..calls {
            black_box(f());
        }
        let wall = wall0.elapsed().as_secs_f64();
        let Some(cpu1) = cpu_seconds() else { return };
        best_cpu = best_cpu.min((cpu1 - cpu0) / f64::from(calls));
        best_wall = best_wall.min(wall / f64::from(calls));
    }
    eprintln!(
        "{label}: {:.3} ms CPU per call, {:.3} ms wall per call (least of 5 rounds)",
        best_cpu * 1e3,
        best_wall * 1e3
    );
}

fn bench(c: &mut Criterion) {
    let constraints = constraints();
    let (world_from_sensor, data) = scene();
    let cloud =
        CloudView::try_new(&data, 16, WIDTH as u32, HEIGHT as u32, 1 << 22).expect("valid cloud");
    let seg = segment(cloud, &world_from_sensor, &constraints);
    eprintln!(
        "scene: {} points, {} non-finite, {} kept; {} region points in all",
        seg.points_in,
        seg.non_finite,
        seg.points_kept,
        seg.regions.iter().map(|r| r.count()).sum::<usize>()
    );

    if std::env::var_os("LOCUS_BENCH_CPU").is_some() {
        let segmenter = Segmenter::new(&constraints);
        cpu_per_call("segment", 100, || {
            segment(cloud, &world_from_sensor, &constraints)
        });
        cpu_per_call("prepared", 100, || {
            segmenter.segment(&cloud, &world_from_sensor)
        });
        cpu_per_call("prepare_only", 100, || Segmenter::new(&constraints));
        cpu_per_call("to_world", 200, || to_world(&cloud, &world_from_sensor));
        cpu_per_call("memcpy", 1000, || data.to_vec());
    }

    let mut group = c.benchmark_group("segment_300k_16");
    group.bench_function("segment", |b| {
        b.iter(|| segment(black_box(cloud), &world_from_sensor, &constraints));
    });
    let segmenter = Segmenter::new(&constraints);
    group.bench_function("prepared", |b| {
        b.iter(|| segmenter.segment(black_box(&cloud), &world_from_sensor));
    });
    group.bench_function("prepare_only", |b| {
        b.iter(|| Segmenter::new(black_box(&constraints)));
    });
    group.bench_function("to_world (full-scene copy)", |b| {
        b.iter(|| to_world(black_box(&cloud), &world_from_sensor));
    });
    group.bench_function("memcpy", |b| b.iter(|| black_box(&data).to_vec()));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
