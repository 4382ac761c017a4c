//! Renders the paper's cell from the default camera, writes a depth PNG, a
//! label PNG, the cloud as PLY and the rotorcap as STL, and prints point
//! counts and render times.
//!
//! `cargo run --release -p sim-harness --example render_scene -- [seed] [out_dir]`

use std::path::PathBuf;
use std::time::Instant;

use sim_harness::camera::{RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};
use sim_harness::output::{write_depth_png, write_label_png, write_ply};
use sim_harness::rotorcap::rotorcap_mesh;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let out = PathBuf::from(args.next().unwrap_or_else(|| "target/render_scene".into()));
    std::fs::create_dir_all(&out)?;

    let (scene, truth) = paper_cell_scene(seed);
    let camera = CellLayout::paper().camera();
    let options = RenderOptions {
        seed,
        ..RenderOptions::default()
    };
    let k = camera.intrinsics;
    println!(
        "cell seed {seed}: {} objects, {} rotorcaps; camera {}x{}, fx {:.1} px",
        scene.objects().len(),
        truth.parts.len(),
        k.width,
        k.height,
        k.fx
    );

    // Warm up (builds the rotorcap BVH once), then time a few renders on the
    // global rayon pool and on one thread.
    let frame = render(&scene, &camera, &options);
    // The machine may be shared: report the best and the median of 10.
    let runs = 10;
    let time = |f: &dyn Fn()| {
        let mut ms: Vec<f64> = (0..runs)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        (ms[0], ms[runs / 2])
    };
    let (best, median) = time(&|| drop(render(&scene, &camera, &options)));
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (best1, median1) = one.install(|| time(&|| drop(render(&scene, &camera, &options))));
    println!(
        "render {}x{}: {} threads best {best:.1} ms, median {median:.1} ms; \
         1 thread best {best1:.1} ms, median {median1:.1} ms ({runs} runs)",
        k.width,
        k.height,
        rayon::current_num_threads()
    );

    println!(
        "finite points: {} of {}",
        frame.finite_count(),
        frame.points.len()
    );
    for (id, pose) in &truth.parts {
        let t = pose.translation.vector;
        println!(
            "  {id:?} at ({:.3}, {:.3}, {:.3}) yaw {:6.1}°: {} points",
            t.x,
            t.y,
            t.z,
            pose.rotation.euler_angles().2.to_degrees(),
            frame.points_on(*id)
        );
    }
    for o in scene
        .objects()
        .iter()
        .filter(|o| truth.parts.iter().all(|(id, _)| *id != o.id))
    {
        println!(
            "  {:?} {:<18} {:?}: {} points",
            o.id,
            o.name,
            o.kind,
            frame.points_on(o.id)
        );
    }

    write_depth_png(&frame, &out.join("depth.png"))?;
    write_label_png(&frame, &scene, &out.join("labels.png"))?;
    write_ply(&frame, &out.join("cloud.ply"))?;
    std::fs::write(out.join("rotorcap.stl"), rotorcap_mesh().to_stl_bytes())?;
    println!(
        "wrote depth.png, labels.png, cloud.ply, rotorcap.stl to {}",
        out.display()
    );
    Ok(())
}
