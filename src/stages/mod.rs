//! The pipeline's stages, one module each, every one a [`Stage`]. A new stage is a new module
//! here plus one line in [`REGISTRY`]; its code hash is derived from its module (build.rs).

use anyhow::Result;

use crate::stage::{PipelineFile, Stage};

pub mod collect;
pub mod encode;
pub mod import;
pub mod nfq;
pub mod probe;
pub mod report;
pub mod train;
pub mod viz;

/// Builds the stages of one kind from a pipeline file (none if it has no section for them).
pub type Build = fn(&PipelineFile) -> Result<Vec<Box<dyn Stage>>>;

/// Every kind of stage, in dependency order, with the pipeline-file sections it reads.
pub const REGISTRY: &[(&[&str], Build)] = &[
    (collect::SECTIONS, collect::from_pipeline),
    (import::SECTIONS, import::from_pipeline),
    (train::SECTIONS, train::from_pipeline),
    (encode::SECTIONS, encode::from_pipeline),
    (probe::SECTIONS, probe::from_pipeline),
    (nfq::SECTIONS, nfq::from_pipeline),
    (viz::SECTIONS, viz::from_pipeline),
    (report::SECTIONS, report::from_pipeline),
];
