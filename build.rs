//! Build script: compile `schemas/*.proto` (pure-Rust protox, no protoc needed) into Rust types
//! and a FileDescriptorSet that we embed in every MCAP file, and give binaries an rpath to the
//! project-local MuJoCo library that `./setup.sh` installs.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let mj = manifest.join("third_party/mujoco-3.17.0/lib");
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", mj.display());

    let protos = [
        "schemas/pve/episode.proto",
        "schemas/foxglove/RawImage.proto",
    ];
    for p in &protos {
        println!("cargo::rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["schemas"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("descriptors.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
