//! The smoke pipeline's artifacts, byte for byte: a recorded sha256 list that a change which
//! means to keep behaviour (a refactor, a speed-up) must leave as it is. A change that means to
//! alter results updates the list in its own commit, saying why:
//!
//!     PVE_UPDATE_ARTIFACTS=1 cargo test --release --test artifacts
//!
//! Left out: the files that carry wall times (train/log.parquet, nfq/curves.parquet,
//! nfq/summary.md) and viz/recording.rrd, whose rerun row and chunk ids are time-based.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use sha2::{Digest, Sha256};

const WALL_TIMES: [&str; 4] = ["train/log.parquet", "nfq/curves.parquet", "nfq/summary.md", "viz/recording.rrd"];

fn list(dir: &Path, rel: &str, out: &mut BTreeMap<String, String>) {
    for e in std::fs::read_dir(dir.join(rel)).unwrap().flatten() {
        let name = format!("{rel}{}{}", if rel.is_empty() { "" } else { "/" }, e.file_name().to_string_lossy());
        if e.path().is_dir() {
            list(dir, &name, out);
        } else if !name.starts_with('.') && !WALL_TIMES.contains(&name.as_str()) {
            out.insert(name, format!("{:x}", Sha256::digest(std::fs::read(e.path()).unwrap())));
        }
    }
}

/// The smoke pipeline's artifacts as `sha256  file` lines, run with extra environment variables.
fn smoke_artifacts(env: &[(&str, &str)]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_pve"))
        .args(["run", "pipelines/smoke.toml", "--quiet", "--root"])
        .arg(tmp.path())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .envs(env.iter().copied())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut now = BTreeMap::new();
    list(&tmp.path().join("smoke"), "", &mut now);
    now.iter().map(|(f, h)| format!("{h}  {f}\n")).collect()
}

/// Polars reads a table in morsels whose size and count depend on its settings and the thread
/// count; the statistics pve takes from those tables must not.
#[test]
fn smoke_artifacts_do_not_depend_on_how_polars_chunks_a_scan() {
    let default = smoke_artifacts(&[]);
    let chunked = smoke_artifacts(&[("POLARS_IDEAL_MORSEL_SIZE", "7"), ("POLARS_MAX_THREADS", "1")]);
    assert_eq!(default, chunked);
}

#[test]
fn smoke_pipeline_artifacts_are_the_recorded_bytes() {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = smoke_artifacts(&[]);
    let recorded_path = manifest.join("tests/smoke-artifacts.sha256");
    if std::env::var_os("PVE_UPDATE_ARTIFACTS").is_some() {
        std::fs::write(&recorded_path, &text).unwrap();
        return;
    }
    let recorded = std::fs::read_to_string(&recorded_path).unwrap();
    let differ: Vec<&str> = recorded
        .lines()
        .filter(|l| !text.lines().any(|n| n == *l))
        .chain(text.lines().filter(|n| !recorded.lines().any(|l| l == *n)))
        .collect();
    assert!(
        differ.is_empty(),
        "smoke artifacts differ from tests/smoke-artifacts.sha256 (recorded and new lines):\n{}",
        differ.join("\n")
    );
}
