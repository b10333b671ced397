//! File output shared by every stage: atomic writes, Parquet, safetensors, PNG images and
//! figures.

pub mod atomic;
pub mod parquet;
pub mod plot;
pub mod png;
pub mod safetensors;
