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
pub mod dataset;
pub mod episode;
pub mod inspect;
pub mod mcap_file;
pub mod pipeline;
pub mod proto;
pub mod runner;
pub mod sim;
pub mod task;
