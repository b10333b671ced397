//! Build script: compile `schemas/*.proto` (pure-Rust protox, no protoc needed) into Rust types
//! and a FileDescriptorSet that we embed in every MCAP file; hash each pipeline stage's code;
//! record key crate versions; and give binaries an rpath to the project-local MuJoCo library
//! that `./setup.sh` installs.
use std::path::PathBuf;

use sha2::{Digest, Sha256};

#[path = "src/pipeline/code_identity.rs"]
mod code_identity;

/// The protobuf schemas, compiled into `pve.rs`, `foxglove.rs` and `descriptors.bin`.
const PROTOS: [&str; 3] =
    ["schemas/pve/episode.proto", "schemas/foxglove/RawImage.proto", "schemas/foxglove/CompressedImage.proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let mj = manifest.join("third_party/mujoco-3.17.0/lib");
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", mj.display());

    for p in &PROTOS {
        println!("cargo::rerun-if-changed={p}");
    }
    let fds = protox::compile(PROTOS, ["schemas"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("descriptors.bin"), prost::Message::encode_to_vec(&fds))?;
    prost_build::Config::new().compile_fds(fds)?;

    // Per-stage code hashes: a stage reruns when a file reachable from its module changes.
    // Every module in src/stages/ is hashed over its closure in the module graph.
    println!("cargo::rerun-if-changed=src");
    println!("cargo::rerun-if-changed=Cargo.lock");
    let generated: code_identity::Generated = &[
        ("pve.rs", &PROTOS),
        ("foxglove.rs", &PROTOS),
        ("descriptors.bin", &PROTOS),
        ("versions.rs", &["Cargo.lock"]),
        ("code_hash.rs", &[]),
    ];
    let mut consts = String::from("pub const HASHES: &[(&str, &str)] = &[\n");
    for module in code_identity::modules_in(&manifest, "stages")? {
        let files = code_identity::closure(&manifest, &module, generated)?;
        let mut h = Sha256::new();
        code_identity::digest(&manifest, &files, &mut |b| h.update(b))?;
        consts += &format!("    (\"{module}\", \"{:x}\"),\n", h.finalize());
    }
    consts += "];\n";
    std::fs::write(out.join("code_hash.rs"), consts)?;

    // Versions of the crates whose behaviour shapes our artifacts, from Cargo.lock.
    let lock = std::fs::read_to_string(manifest.join("Cargo.lock"))?;
    let wanted = ["candle-core", "mujoco-rs", "mcap", "parquet", "prost", "safetensors"];
    let mut crates = String::from("pub const CRATES: &[(&str, &str)] = &[\n");
    let mut name = "";
    for line in lock.lines() {
        if let Some(n) = line.strip_prefix("name = ") {
            name = n.trim_matches('"');
        } else if let Some(v) = line.strip_prefix("version = ") {
            if wanted.contains(&name) {
                crates += &format!("    (\"{name}\", {v}),\n");
            }
        }
    }
    crates += "];\n";
    std::fs::write(out.join("versions.rs"), crates)?;
    Ok(())
}
