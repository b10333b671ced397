//! File input and output shared by the stages: atomic writes, Parquet (arrow-rs and polars), safetensors, PNG images and
//! figures.

pub mod atomic;
pub mod frame;
pub mod parquet;
pub mod plot;
pub mod png;
pub mod safetensors;
