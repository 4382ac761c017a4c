//! Compiles `proto/locus/v1/*.proto` with protox (pure Rust, no system protoc)
//! and keeps the descriptor set, with comments, for server reflection.

use std::path::PathBuf;

use prost::Message;

const PROTOS: &[&str] = &[
    "proto/locus/v1/types.proto",
    "proto/locus/v1/context.proto",
    "proto/locus/v1/perception.proto",
    "proto/locus/v1/backup.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for proto in PROTOS {
        println!("cargo:rerun-if-changed={proto}");
    }
    let fds = protox::compile(PROTOS, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("locus_descriptor.bin"), fds.encode_to_vec())?;
    // Type names (`prost::Name`), so the server builds the field paths of its
    // errors (`locus.v1.Type.field`) from the types, not from literals.
    let mut config = tonic_prost_build::Config::new();
    config.enable_type_names();
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds_with_config(fds, config)?;
    // The service is named `Context` (part of the public API), which the
    // generated server's `use tonic::codegen::*` makes ambiguous with
    // `std::task::Context`. Spell the task context out in full.
    let generated = out.join("locus.v1.rs");
    let code = std::fs::read_to_string(&generated)?;
    std::fs::write(
        &generated,
        code.replace("_cx: &mut Context<'_>", "_cx: &mut std::task::Context<'_>"),
    )?;
    Ok(())
}
