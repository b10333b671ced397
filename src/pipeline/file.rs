//! A pipeline file as read: each stage deserialises the sections it uses from it.
//!
//! It names no stage and no other part of pve: every stage's code hash includes it.

use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::de::DeserializeOwned;

/// A pipeline file as read: each stage deserialises the sections it uses from it.
pub struct PipelineFile {
    pub path: PathBuf,
    pub text: String,
    pub(super) table: toml::Table,
}

impl PipelineFile {
    pub fn parse(path: &Path, text: String) -> Result<PipelineFile> {
        // toml's errors carry the line, column and key ("unknown field", "missing field",
        // "invalid type"), with the offending line quoted.
        let table: toml::Table = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(PipelineFile { path: path.to_path_buf(), text, table })
    }

    /// The sections a stage reads, as a struct with one field per section (the others are
    /// ignored): deserialised from the whole text, so errors keep their line numbers.
    pub fn sections<T: DeserializeOwned>(&self) -> Result<T> {
        toml::from_str(&self.text).map_err(|e| anyhow::anyhow!("{e}"))
    }

    /// Whether the file has a top-level section (or key) `name`.
    pub fn has(&self, name: &str) -> bool {
        self.table.contains_key(name)
    }

    /// The line (1-based) where a top-level key or section starts, for messages.
    pub(super) fn line_of(&self, key: &str) -> Option<usize> {
        self.text
            .lines()
            .position(|l| {
                let l = l.trim_start();
                l.strip_prefix('[').unwrap_or(l).trim_start().starts_with(key)
            })
            .map(|i| i + 1)
    }
}
