//! Atomic writes: every output file is written under a temporary name beside its final one
//! and renamed when complete, so an interrupted write never looks like a finished file.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// Where a file is written before it is complete: a hidden name in the same directory, so the
/// final rename is atomic and an interrupted write never looks like an episode file.
pub fn temp_path(path: &Path) -> PathBuf {
    use std::hash::{BuildHasher, Hasher};
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // pid plus a random tag: shards on other hosts may write into the same shared directory.
    let tag = std::collections::hash_map::RandomState::new().build_hasher().finish() as u32;
    path.with_file_name(format!(".{name}.tmp-{}-{tag:08x}", std::process::id()))
}

/// Writes a file atomically: `write` fills a temporary name beside `path`, which is renamed
/// to `path` only if it succeeds (and removed if it does not).
pub fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = temp_path(path);
    let result = write(&tmp)
        .and_then(|()| std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display())));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("writing {}", path.display()))
}

/// Writes bytes to `path` atomically.
pub fn write_bytes(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    write_atomically(path, |tmp| Ok(std::fs::write(tmp, bytes)?))
}
