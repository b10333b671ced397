//! What a pipeline stage is: the [`Stage`] trait, what it runs with ([`Ctx`]), what it reports
//! ([`Summary`]), and how its output directory comes into being ([`commit`]). `pve <stage>` runs
//! a stage on the directories named on the command line, `pve run` on those of the pipeline
//! file; both go through [`commit`]. The stages themselves are in [`crate::stages`].
//!
//! This module names no stage and no other part of pve: every stage's code hash includes it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, ensure};

/// One stage of a pipeline.
pub trait Stage: Send + Sync {
    /// Its name in pipeline files, stamps and output directories (`collect_train`, `train`).
    fn name(&self) -> &str;
    /// The stages whose outputs it reads, by name (the keys of [`Ctx::inputs`]).
    fn inputs(&self) -> &'static [&'static str];
    /// Its resolved settings, as its stamp records them.
    fn config(&self) -> serde_json::Value;
    /// The pipeline-file key of a field of [`Stage::config`], for messages.
    fn key_path(&self, field: &str) -> String {
        format!("{}.{field}", self.name())
    }
    /// Hash of the source files its results depend on, derived by build.rs from the module
    /// graph: each implementation returns `crate::pipeline::code_hash::of(module_path!())`.
    fn code_hash(&self) -> &'static str;
    /// Output files left out of the fingerprint dependants record: they carry wall times, so
    /// a rerun that reproduces the results does not rerun what follows.
    fn fingerprint_skips(&self) -> &'static [&'static str] {
        &[]
    }
    /// Whether an interrupted run's work directory (`ctx.out`) can be continued: it holds a
    /// training checkpoint written with the same config, data and code.
    fn can_resume(&self, _ctx: &Ctx) -> bool {
        false
    }
    /// Whether it writes into a shared, existing output directory itself (a collect shard)
    /// instead of a work directory that is renamed into place.
    fn writes_in_place(&self) -> bool {
        false
    }
    /// Runs the stage, writing into `ctx.out`.
    fn run(&self, ctx: &Ctx) -> Result<Summary>;
}

/// What a stage runs with.
pub struct Ctx {
    /// The output directory of each input stage, by stage name.
    pub inputs: BTreeMap<String, PathBuf>,
    /// The output fingerprint of each input stage (in a pipeline; empty on the command line),
    /// recorded in checkpoints so that only a run on the same inputs resumes from them.
    pub fingerprints: BTreeMap<String, String>,
    /// Where it writes (a work directory that [`commit`] renames into place).
    pub out: PathBuf,
    /// The experiment's name (the recording's name in viz).
    pub experiment: String,
    /// Continue from the work directory's checkpoint (set by [`commit`]).
    pub resume: bool,
    pub progress: bool,
    /// Worker threads for stages that render (collect, nfq).
    pub workers: usize,
}

impl Ctx {
    /// The output directory of input stage `name`.
    pub fn input(&self, name: &str) -> Result<&Path> {
        self.inputs.get(name).map(PathBuf::as_path).with_context(|| format!("input '{name}' is not given"))
    }
}

/// What a stage reports when it is done.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    /// One line: `pve run`'s table, the stamp, the command line.
    pub line: String,
    /// A longer report printed after the line (the probe's and NFQ's tables).
    pub report: Option<String>,
}

/// Worker threads when none are asked for: one per core.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// What to do when the output directory already exists.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Existing {
    /// Stop with an error (the command line: nothing is overwritten).
    Refuse,
    /// Replace it once the new output is complete (`pve run`: the stamp says it is stale).
    Replace,
}

/// Whether a stage continues an interrupted run's work directory.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Resume {
    /// When the stage can (`pve run`, and `pve train` without `--resume`).
    Auto,
    /// It must (`pve train --resume`): an error when it cannot.
    Required,
    /// Never (`pve run --force`): start afresh.
    Never,
}

/// Where a stage writing `out` works until it is done: a hidden name beside it, fixed so that
/// an interrupted run's work is found again (and continued where the stage can).
pub fn work_dir(out: &Path) -> PathBuf {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    out.with_file_name(format!(".{name}.partial"))
}

/// Runs `stage` into `ctx.out`: it writes into [`work_dir`], which is renamed to `ctx.out` only
/// when the stage succeeded, so an interrupted or failed run leaves nothing that looks
/// finished. A work directory left by an interrupted run is continued when the stage can
/// resume from it (and `resume` allows), otherwise removed first.
pub fn commit(stage: &dyn Stage, mut ctx: Ctx, existing: Existing, resume: Resume) -> Result<Summary> {
    if stage.writes_in_place() {
        return stage.run(&ctx);
    }
    let out = std::mem::take(&mut ctx.out);
    ensure!(
        existing == Existing::Replace || !out.exists(),
        "output {} exists: remove it or choose another --out",
        out.display()
    );
    let work = work_dir(&out);
    ctx.out = work.clone();
    ctx.resume = resume != Resume::Never && work.exists() && stage.can_resume(&ctx);
    ensure!(
        ctx.resume || resume != Resume::Required,
        "--resume: no checkpoint of this configuration, data and code in {}",
        work.display()
    );
    if work.exists() && !ctx.resume {
        std::fs::remove_dir_all(&work).with_context(|| format!("cannot remove {}", work.display()))?;
    }
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create output directory {}", work.display()))?;
    let summary = stage.run(&ctx).inspect_err(|_| {
        // A checkpoint outlives a failure (a rerun continues from it); nothing else does.
        if !stage.can_resume(&ctx) {
            let _ = std::fs::remove_dir_all(&work);
        }
    })?;
    if out.exists() {
        let old = out.with_file_name(format!(".{}.old", out.file_name().unwrap_or_default().to_string_lossy()));
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        std::fs::rename(&out, &old)?;
        std::fs::rename(&work, &out)?;
        std::fs::remove_dir_all(&old)?;
    } else {
        std::fs::rename(&work, &out)
            .with_context(|| format!("cannot rename {} to {}", work.display(), out.display()))?;
    }
    Ok(summary)
}

impl Summary {
    /// A summary of one line and no report.
    pub fn line(line: String) -> Summary {
        Summary { line, report: None }
    }
}
