//! Compiles `proto/` with a vendored protoc, so no system install is assumed.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Read when the script runs, not baked in when it is compiled: two checkouts that
    // share a target directory can share one compiled script.
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?).join("../../proto");
    let files = [
        "sagenav/sim/v1/simulator.proto",
        "sagenav/scenegraph/v1/scene_graph.proto",
        "sagenav/planner/v1/planner.proto",
        "sagenav/policy/v1/policy.proto",
        "sagenav/orchestrator/v1/orchestrator.proto",
    ];
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    let include = protoc_bin_vendored::include_path()?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let paths: Vec<PathBuf> = files.iter().map(|f| root.join(f)).collect();
    for p in &paths {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    tonic_prost_build::configure()
        // Decodes from one contiguous slice: packed floats read fast (src/codec.rs).
        .codec_path("crate::codec::SliceCodec")
        .file_descriptor_set_path(out.join("sagenav_descriptor.bin"))
        .include_file("sagenav.rs")
        .compile_with_config(config, &paths, &[root, include])?;
    Ok(())
}

