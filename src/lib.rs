//! pve: Position-Velocity Encoders — learning position/velocity states from pixels with
//! robotic priors (see `../shared/paper/pve.tex` and the README).
//!
//! The layout: [`data`] (tasks, simulator, episodes, MCAP, datasets), [`model`] (encoder,
//! priors, Adam, dense MLP), [`kernels`] (the train step's CPU kernels), [`stages`] (one module
//! per pipeline stage, each a [`stage::Stage`]), [`pipeline`] (pipeline files, stamps, the
//! make-style runner), [`io`] (atomic writes, Parquet, safetensors, PNG), [`stats`].
//! `main.rs` is only the command line.

pub mod bench;
pub mod data;
pub mod io;
pub mod kernels;
pub mod model;
pub mod pipeline;
pub mod stage;
pub mod stages;
pub mod stats;

/// Versions of key dependencies (from Cargo.lock, by build.rs).
mod crate_versions {
    include!(concat!(env!("OUT_DIR"), "/versions.rs"));
}

/// pve's version, recorded in every artifact.
pub const PVE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// pve, MuJoCo and key crate versions, recorded in every artifact's metadata.
pub fn versions() -> std::collections::BTreeMap<String, String> {
    let mut v: std::collections::BTreeMap<String, String> =
        crate_versions::CRATES.iter().map(|(n, v)| (n.to_string(), v.to_string())).collect();
    v.insert("pve".into(), PVE_VERSION.into());
    v.insert("mujoco".into(), crate::data::sim::mujoco_version().into());
    v
}
