//! Stamps: what a stage's last completed run in a pipeline used and wrote
//! (`<root>/<experiment>/.stamps/<stage>.json`, written after its output is in place), and
//! whether the stage is up to date against them.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stamp {
    pub stage: String,
    /// The resolved config section (so `status` can say which key changed).
    pub config: serde_json::Value,
    /// Output fingerprint of each input stage when this stage ran.
    pub inputs: BTreeMap<String, String>,
    pub code_hash: String,
    pub pve_version: String,
    /// Every output file (path relative to the stage directory) with its size in bytes.
    pub files: BTreeMap<String, u64>,
    /// sha256 over the output files' paths and contents: what dependants record.
    pub fingerprint: String,
    pub seconds: f64,
    pub summary: String,
}

impl Stamp {
    /// The stamp at `path`, if there is one.
    pub fn read(path: &Path) -> Result<Option<Stamp>> {
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(path)?;
        serde_json::from_str(&text).map(Some).with_context(|| format!("stamp {} is unreadable", path.display()))
    }

    /// Writes the stamp under a temporary name, synced, then renamed: it is whole or absent.
    pub fn write(&self, path: &Path) -> Result<()> {
        std::fs::create_dir_all(path.parent().context("stamp path has no directory")?)?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(self)? + "\n")?;
        File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }
}

/// Why a stage must run, or that it need not.
#[derive(Clone, Debug, PartialEq)]
pub enum Freshness {
    UpToDate,
    Missing,
    Stale(String),
}

impl Freshness {
    pub fn label(&self) -> String {
        match self {
            Freshness::UpToDate => "up-to-date".into(),
            Freshness::Missing => "missing".into(),
            Freshness::Stale(why) => format!("stale ({why})"),
        }
    }
}

/// Every file under `dir` (relative path -> size) and a sha256 over the paths and contents
/// of those not in `skip` (files no dependant reads, like a log with wall times).
pub fn fingerprint(dir: &Path, skip: &[&str]) -> Result<(BTreeMap<String, u64>, String)> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d)? {
            let path = entry?.path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(dir)?.to_string_lossy().into_owned();
                files.insert(rel, std::fs::metadata(&path)?.len());
            }
        }
    }
    let mut h = Sha256::new();
    for rel in files.keys().filter(|f| !skip.contains(&f.as_str())) {
        h.update(rel.as_bytes());
        h.update([0]);
        let mut f = File::open(dir.join(rel))?;
        std::io::copy(&mut f, &mut h)?;
        h.update([0]);
    }
    Ok((files, format!("{:x}", h.finalize())))
}

/// Keys (dotted paths, by `key_path`) whose values differ between two configs, with
/// old -> new values.
pub fn changed_keys(key_path: &dyn Fn(&str) -> String, old: &serde_json::Value, new: &serde_json::Value) -> String {
    let (Some(a), Some(b)) = (old.as_object(), new.as_object()) else {
        return "config".into();
    };
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    let diffs: Vec<String> = keys
        .into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            let show = |v: Option<&serde_json::Value>| v.map_or("(none)".to_string(), |v| v.to_string());
            format!("{} {} -> {}", key_path(k), show(a.get(k)), show(b.get(k)))
        })
        .collect();
    diffs.join(", ")
}
