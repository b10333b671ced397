//! Helpers shared by the integration tests.

use std::path::{Path, PathBuf};

/// The Python with the interop readers (mcap, polars, safetensors): `$PVE_PYTHON`, else the
/// project's `.venv` that `./setup.sh test` creates. Missing is a failure, not a skip.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("PVE_PYTHON") {
        return p.into();
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(venv.exists(), "no Python with the interop readers: run ./setup.sh test (or set PVE_PYTHON)");
    venv
}
