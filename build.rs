//! Build script: compile `schemas/*.proto` (pure-Rust protox, no protoc needed) into Rust types
//! and a FileDescriptorSet that we embed in every MCAP file, and give binaries an rpath to the
//! project-local MuJoCo library that `./setup.sh` installs.
use std::path::PathBuf;

use sha2::{Digest, Sha256};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let mj = manifest.join("third_party/mujoco-3.17.0/lib");
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", mj.display());

    let protos = ["schemas/pve/episode.proto", "schemas/foxglove/RawImage.proto"];
    for p in &protos {
        println!("cargo::rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["schemas"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("descriptors.bin"), prost::Message::encode_to_vec(&fds))?;
    prost_build::Config::new().compile_fds(fds)?;

    // Per-stage code hashes: a pipeline stage reruns when a file it depends on changes.
    let collect_files = [
        "src/task.rs",
        "src/sim.rs",
        "src/episode.rs",
        "src/collect.rs",
        "src/mcap_file.rs",
        "src/dataset.rs",
        "src/proto.rs",
        "src/tasks/pendulum.xml",
        "src/tasks/cartpole.xml",
        "src/tasks/ball_in_cup.xml",
        "schemas/pve/episode.proto",
        "schemas/foxglove/RawImage.proto",
        "Cargo.lock",
    ];
    let train_files = [
        "src/encoder.rs",
        "src/priors.rs",
        "src/train.rs",
        "src/conv.rs",
        "src/dataset.rs",
        "src/mcap_file.rs",
        "src/episode.rs",
        "src/proto.rs",
        "Cargo.lock",
    ];
    let encode_files =
        ["src/encode.rs", "src/encoder.rs", "src/conv.rs", "src/dataset.rs", "src/mcap_file.rs", "Cargo.lock"];
    let probe_files = ["src/probe.rs", "src/mlp.rs", "src/conv.rs", "src/encode.rs", "Cargo.lock"];
    let nfq_files = [
        "src/nfq.rs",
        "src/control.rs",
        "src/plot.rs",
        "src/encode.rs",
        "src/encoder.rs",
        "src/conv.rs",
        "src/sim.rs",
        "src/task.rs",
        "src/tasks/pendulum.xml",
        "src/tasks/cartpole.xml",
        "src/tasks/ball_in_cup.xml",
        "Cargo.lock",
    ];
    // nfq.rs and control.rs: viz shows the curves, whose fingerprint leaves them out.
    let viz_files = [
        "src/viz.rs",
        "src/nfq.rs",
        "src/plot.rs",
        "src/encode.rs",
        "src/train.rs",
        "src/control.rs",
        "src/dataset.rs",
        "src/mcap_file.rs",
        "Cargo.lock",
    ];
    let mut consts = String::new();
    for (name, files) in [
        ("COLLECT", &collect_files[..]),
        ("TRAIN", &train_files[..]),
        ("ENCODE", &encode_files[..]),
        ("PROBE", &probe_files[..]),
        ("NFQ", &nfq_files[..]),
        ("VIZ", &viz_files[..]),
    ] {
        let mut h = Sha256::new();
        for f in files {
            println!("cargo::rerun-if-changed={f}");
            h.update(f.as_bytes());
            h.update(std::fs::read(manifest.join(f))?);
        }
        consts += &format!("pub const {name}: &str = \"{:x}\";\n", h.finalize());
    }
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
