//! Finished trials of an unfinished nfq run, one safetensors file each (the Q-network's
//! tensors and the trial's epoch results), so that a run stopped after hours continues where
//! it stopped: a trial is a pure function of its settings, state source, seed, model and code,
//! and a file is used again only when the hash of all of them, which it records, matches.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};

use crate::stages::nfq::algorithm::EpochResult;

/// The directory of finished trials inside the run's work directory; removed once the run's
/// outputs are written.
pub const TRIALS: &str = "trials";

/// A finished trial: the Q-network as named tensors and one result per epoch.
pub type Trial = (Vec<(String, Tensor)>, Vec<EpochResult>);

/// Where the trial of `source` with `seed` is kept.
pub fn path(dir: &Path, source: &str, seed: u64) -> PathBuf {
    dir.join(TRIALS).join(format!("{source}-seed{seed}.safetensors"))
}

/// The hash that names what a trial's result depends on; `identity` is everything else than
/// the source, its standardisation (mean, divisor) and the seed (settings, model, code,
/// versions), so adding a source to a stopped run keeps the other sources' trials. The kernels'
/// instruction set is in it too: the fit's sums differ in their last bits between them, so
/// a run resumed on another kind of CPU runs its trials again.
pub fn key(identity: &serde_json::Value, source: &str, standardisation: &(Vec<f32>, Vec<f32>), seed: u64) -> String {
    let id = serde_json::json!({
        "identity": identity,
        "source": source,
        "standardisation": standardisation,
        "seed": seed,
        "isa": isa()
    });
    format!("{:x}", Sha256::digest(id.to_string()))
}

/// The widest vector instructions the dense kernels dispatch to on this CPU.
fn isa() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "avx512f";
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return "avx2+fma";
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            return "avx2";
        }
    }
    "scalar"
}

/// The epoch results as an f64 table, a row per epoch: exact, unlike decimal text.
const COLUMNS: usize = 7;

pub fn save(path: &Path, key: &str, trial: &Trial) -> Result<()> {
    let (tensors, results) = trial;
    let rows: Vec<f64> = results
        .iter()
        .flat_map(|r| [r.epoch as f64, r.ret, r.steps as f64, r.transitions as f64, r.loss, r.seconds, r.fit_seconds])
        .collect();
    let mut all: HashMap<String, Tensor> = tensors.iter().cloned().collect();
    all.insert("epochs".into(), Tensor::from_vec(rows, (results.len(), COLUMNS), &Device::Cpu)?);
    let dir = path.parent().expect("a trial file has a directory");
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    crate::io::safetensors::save_safetensors(path, &all, HashMap::from([("key".to_string(), key.to_string())]))
}

/// The trial kept at `path` if there is one written under `key` with `epochs` epochs; None
/// when there is none, or it was written for other settings, inputs or code, or it cannot be
/// read (it is run again, which gives the same result).
pub fn load(path: &Path, key: &str, epochs: usize) -> Option<Trial> {
    let bytes = std::fs::read(path).ok()?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).ok()?;
    if header.metadata().as_ref()?.get("key")? != key {
        return None;
    }
    let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).ok()?;
    let table = tensors.remove("epochs")?.to_vec2::<f64>().ok()?;
    if table.len() != epochs || table.iter().any(|r| r.len() != COLUMNS) {
        return None;
    }
    let results = table
        .iter()
        .map(|r| EpochResult {
            epoch: r[0] as usize,
            ret: r[1],
            steps: r[2] as usize,
            transitions: r[3] as usize,
            loss: r[4],
            seconds: r[5],
            fit_seconds: r[6],
        })
        .collect();
    Some((tensors.into_iter().collect(), results))
}
