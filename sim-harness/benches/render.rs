//! Render time of the paper's cell at 640 × 480 (seeded scene and noise).
//!
//! `cargo bench -p sim-harness --bench render`

use criterion::{Criterion, criterion_group, criterion_main};
use sim_harness::camera::{RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};

fn bench_render(c: &mut Criterion) {
    let (scene, _) = paper_cell_scene(1);
    let camera = CellLayout::paper().camera();
    let options = RenderOptions::default();
    c.bench_function("render paper cell 640x480", |b| {
        b.iter(|| render(&scene, &camera, &options));
    });
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a thread pool");
    c.bench_function("render paper cell 640x480, 1 thread", |b| {
        b.iter(|| one.install(|| render(&scene, &camera, &options)));
    });
    c.bench_function("pointcloud2 bytes 640x480", |b| {
        let frame = render(&scene, &camera, &options);
        b.iter(|| frame.to_pointcloud2_bytes());
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench_render
}
criterion_main!(benches);
