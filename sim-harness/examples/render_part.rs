//! Renders one rotorcap and the plain-cylinder look-alike close up on a
//! plane (depth and label PNG), to check the CAD model by eye.
//!
//! `cargo run --release -p sim-harness --example render_part -- [out_dir]`

use std::path::PathBuf;

use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::shape::SharedShape;
use sim_harness::camera::{Camera, Intrinsics, RenderOptions, look_at, render};
use sim_harness::cell::upright;
use sim_harness::output::{write_depth_png, write_label_png};
use sim_harness::rotorcap::plain_cylinder_mesh;
use sim_harness::scene::{ObjectKind, Scene, mesh_shape};

fn main() -> anyhow::Result<()> {
    let out = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "target/render_part".into()),
    );
    std::fs::create_dir_all(&out)?;
    let mut scene = Scene::new();
    scene.add(
        ObjectKind::Table,
        "plane",
        SharedShape::cuboid(1.0, 1.0, 0.01),
        Isometry3::translation(0.0, 0.0, -0.01),
    );
    let part = scene.add_part(upright(Point3::new(0.0, 0.0, 0.0), 0.5));
    let look_alike = scene.add(
        ObjectKind::Distractor,
        "plain cylinder",
        mesh_shape(&plain_cylinder_mesh()),
        upright(Point3::new(0.0, 0.12, 0.0), 0.0),
    );
    let camera = Camera {
        intrinsics: Intrinsics::from_hfov(640, 480, 45_f64.to_radians()),
        world_from_camera: look_at(
            Point3::new(0.0, -0.25, 0.3),
            Point3::new(0.0, 0.05, 0.0),
            Vector3::z(),
        ),
    };
    let options = RenderOptions {
        noise_sigma: 0.0002,
        ..RenderOptions::default()
    };
    let frame = render(&scene, &camera, &options);
    println!(
        "rotorcap {} points, plain cylinder {} points",
        frame.points_on(part),
        frame.points_on(look_alike)
    );
    write_depth_png(&frame, &out.join("depth.png"))?;
    write_label_png(&frame, &scene, &out.join("labels.png"))?;
    println!("wrote depth.png, labels.png to {}", out.display());
    Ok(())
}
