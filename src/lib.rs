//! pve: Position-Velocity Encoders — learning position/velocity states from pixels with
//! robotic priors (see `../shared/paper/pve.tex` and the README).
//!
//! Stages live in their own modules; `main.rs` is only the command line.

pub mod bench;
/// Per-stage source hashes, computed by build.rs.
pub mod code_hash {
    include!(concat!(env!("OUT_DIR"), "/code_hash.rs"));
}
pub mod collect;
/// Versions of key dependencies (from Cargo.lock, by build.rs).
mod crate_versions {
    include!(concat!(env!("OUT_DIR"), "/versions.rs"));
}
pub mod control;
pub mod conv;
pub mod dataset;
pub mod encode;
pub mod encoder;
pub mod episode;
pub mod inspect;
pub mod mcap_file;
pub mod mlp;
pub mod nfq;
pub mod pipeline;
pub mod plot;
pub mod priors;
pub mod probe;
pub mod proto;
pub mod runner;
pub mod sim;
pub mod task;
pub mod train;
pub mod viz;

/// pve, MuJoCo and key crate versions, recorded in every artifact's metadata.
pub fn versions() -> std::collections::BTreeMap<String, String> {
    let mut v: std::collections::BTreeMap<String, String> =
        crate_versions::CRATES.iter().map(|(n, v)| (n.to_string(), v.to_string())).collect();
    v.insert("pve".into(), collect::PVE_VERSION.into());
    v.insert("mujoco".into(), sim::mujoco_version().into());
    v
}
