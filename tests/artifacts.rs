//! The smoke pipeline's artifacts, byte for byte: a recorded sha256 list that a change which
//! means to keep behaviour (a refactor, a speed-up) must leave as it is. A change that means to
//! alter results updates the list in its own commit, saying why:
//!
//!     PVE_UPDATE_ARTIFACTS=1 cargo test --release --test artifacts
//!
//! The bytes depend on the CPU: the dense and convolution kernels (and candle's matrix
//! products) take an AVX-512 path where the CPU has it, which sums in another order than the
//! other path. Each path has its own list, `tests/smoke-artifacts.sha256` (AVX-512) and
//! `tests/smoke-artifacts-no-avx512.sha256`; the test reads the one for the CPU it runs on.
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

/// The recorded list for this CPU's kernel path.
fn recorded_list() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        return "tests/smoke-artifacts.sha256";
    }
    "tests/smoke-artifacts-no-avx512.sha256"
}

#[test]
fn smoke_pipeline_artifacts_are_the_recorded_bytes() {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = smoke_artifacts(&[]);
    let recorded_path = manifest.join(recorded_list());
    if std::env::var_os("PVE_UPDATE_ARTIFACTS").is_some() {
        std::fs::write(&recorded_path, &text).unwrap();
        return;
    }
    let recorded = std::fs::read_to_string(&recorded_path)
        .unwrap_or_else(|e| panic!("{}: {e} (record it with PVE_UPDATE_ARTIFACTS=1)", recorded_path.display()));
    let differ: Vec<&str> = recorded
        .lines()
        .filter(|l| !text.lines().any(|n| n == *l))
        .chain(text.lines().filter(|n| !recorded.lines().any(|l| l == *n)))
        .collect();
    assert!(
        differ.is_empty(),
        "smoke artifacts differ from {} (recorded and new lines):\n{}",
        recorded_list(),
        differ.join("\n")
    );
}
