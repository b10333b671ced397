//! safetensors files with a canonical header, so the same tensors give the same bytes.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Result, ensure};
use candle_core::Tensor;

/// Writes tensors with string metadata as safetensors, atomically (temp name, then rename).
/// The header is rewritten with sorted keys: safetensors emits its metadata map in hash order,
/// and the same model must give the same bytes.
pub fn save_safetensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let mut sorted: Vec<(&String, &Tensor)> = tensors.iter().collect();
    sorted.sort_by_key(|(n, _)| *n);
    let mut bytes = safetensors::serialize(sorted, Some(metadata)).map_err(|e| anyhow::anyhow!("{e}"))?;
    let n = u64::from_le_bytes(bytes[..8].try_into()?) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n])?; // maps sort their keys
    let canonical = serde_json::to_vec(&header)?;
    ensure!(canonical.len() <= n, "safetensors header grew when sorted");
    bytes[8..8 + n].fill(b' ');
    bytes[8..8 + canonical.len()].copy_from_slice(&canonical);
    crate::io::atomic::write_bytes(path, &bytes)
}
