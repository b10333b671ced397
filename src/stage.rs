//! What a pipeline stage is: the [`Stage`] trait, what it runs with ([`Ctx`]), what it reports
//! ([`Summary`]), how its output directory comes into being ([`commit`]), and the pipeline file
//! it reads its settings from ([`PipelineFile`]). `pve <stage>` runs
//! a stage on the directories named on the command line, `pve run` on those of the pipeline
//! file; both go through [`commit`]. The stages themselves are in [`crate::stages`].
//!
//! This module names no stage and no other part of pve: every stage's code hash includes it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, ensure};
use serde::de::DeserializeOwned;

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
    /// For a stage that reads the runs of every variant of a sweep (the report): the stages
    /// whose runs it reads. It runs once per pipeline, its [`Ctx::inputs`] keyed by run id and
    /// its [`Ctx::variants`] saying which run is whose.
    fn gathers(&self) -> Vec<&str> {
        Vec::new()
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
    /// The pipeline's variants (for a stage that [gathers](Stage::gathers); empty otherwise).
    pub variants: Vec<VariantInfo>,
}

/// What a gathering stage knows of one variant of a sweep.
#[derive(Clone, Debug, Default)]
pub struct VariantInfo {
    /// `train.seed=1,probe.seed=0` (empty without a sweep).
    pub label: String,
    /// Its settings: dotted key and value, as a label shows it.
    pub settings: Vec<(String, String)>,
    /// Its runs' ids by stage name (keys of [`Ctx::inputs`] for the gathered stages).
    pub runs: BTreeMap<String, String>,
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

impl Summary {
    /// A summary of one line and no report.
    pub fn line(line: String) -> Summary {
        Summary { line, report: None }
    }
}

/// Worker threads when none are asked for: one per core.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// What to do when the output directory already exists.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Existing {
    /// Stop with an error unless it is empty (the command line: nothing is overwritten).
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
    let empty = || std::fs::read_dir(&out).is_ok_and(|mut d| d.next().is_none());
    ensure!(
        existing == Existing::Replace || !out.exists() || empty(),
        "output {} exists and is not empty: remove it or choose another --out",
        out.display()
    );
    let work = work_dir(&out);
    ctx.out = work.clone();
    ctx.resume = resume != Resume::Never && work.exists() && stage.can_resume(&ctx);
    ensure!(
        ctx.resume || resume != Resume::Required,
        "--resume: no checkpoint to continue in {} (there is none, or it is corrupt or was written with \
         another configuration, dataset or code)",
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

/// A pipeline file as read: each stage deserialises the sections it uses from it.
pub struct PipelineFile {
    pub path: PathBuf,
    pub text: String,
    pub(crate) table: toml::Table,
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
    pub(crate) fn line_of(&self, key: &str) -> Option<usize> {
        self.text
            .lines()
            .position(|l| {
                let l = l.trim_start();
                l.strip_prefix('[').unwrap_or(l).trim_start().starts_with(key)
            })
            .map(|i| i + 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes `a.txt`, or fails after writing it; resumable when its work directory holds a
    /// `checkpoint` file.
    struct Toy {
        fail: bool,
    }

    impl Stage for Toy {
        fn name(&self) -> &str {
            "toy"
        }
        fn inputs(&self) -> &'static [&'static str] {
            &[]
        }
        fn config(&self) -> serde_json::Value {
            serde_json::json!({})
        }
        fn code_hash(&self) -> &'static str {
            "toy"
        }
        fn can_resume(&self, ctx: &Ctx) -> bool {
            ctx.out.join("checkpoint").exists()
        }
        fn run(&self, ctx: &Ctx) -> Result<Summary> {
            std::fs::write(ctx.out.join("a.txt"), if ctx.resume { "resumed" } else { "fresh" })?;
            ensure!(!self.fail, "toy failed");
            Ok(Summary::line("done".into()))
        }
    }

    fn ctx(out: &Path) -> Ctx {
        Ctx {
            inputs: BTreeMap::new(),
            fingerprints: BTreeMap::new(),
            out: out.to_path_buf(),
            experiment: "x".into(),
            resume: false,
            progress: false,
            workers: 1,
            variants: Vec::new(),
        }
    }

    #[test]
    fn output_appears_only_when_complete() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("out");
        let err = commit(&Toy { fail: true }, ctx(&out), Existing::Refuse, Resume::Auto).unwrap_err();
        assert_eq!(err.to_string(), "toy failed");
        assert!(!out.exists() && !work_dir(&out).exists(), "a failed run leaves nothing behind");

        commit(&Toy { fail: false }, ctx(&out), Existing::Refuse, Resume::Auto).unwrap();
        assert_eq!(std::fs::read_to_string(out.join("a.txt")).unwrap(), "fresh");
        assert!(!work_dir(&out).exists());

        let err = commit(&Toy { fail: false }, ctx(&out), Existing::Refuse, Resume::Auto).unwrap_err();
        assert!(err.to_string().contains("exists"), "{err}");
        // Replacing keeps the old output until the new one is complete.
        std::fs::write(out.join("old.txt"), "old").unwrap();
        commit(&Toy { fail: true }, ctx(&out), Existing::Replace, Resume::Auto).unwrap_err();
        assert!(out.join("old.txt").exists(), "a failed rerun must not touch the last output");
        commit(&Toy { fail: false }, ctx(&out), Existing::Replace, Resume::Auto).unwrap();
        assert!(!out.join("old.txt").exists() && out.join("a.txt").exists());
    }

    #[test]
    fn an_interrupted_run_is_resumed_where_the_stage_can() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("out");
        let err = commit(&Toy { fail: false }, ctx(&out), Existing::Refuse, Resume::Required).unwrap_err();
        assert!(err.to_string().contains("--resume"), "{err}");

        // What an interrupted run leaves: a work directory with a checkpoint.
        std::fs::create_dir_all(work_dir(&out)).unwrap();
        std::fs::write(work_dir(&out).join("checkpoint"), "").unwrap();
        // A failure keeps a resumable work directory.
        commit(&Toy { fail: true }, ctx(&out), Existing::Refuse, Resume::Auto).unwrap_err();
        assert!(work_dir(&out).join("checkpoint").exists());
        commit(&Toy { fail: false }, ctx(&out), Existing::Refuse, Resume::Required).unwrap();
        assert_eq!(std::fs::read_to_string(out.join("a.txt")).unwrap(), "resumed");

        // Never: the leftover is removed and the run starts afresh.
        let out2 = tmp.path().join("out2");
        std::fs::create_dir_all(work_dir(&out2)).unwrap();
        std::fs::write(work_dir(&out2).join("checkpoint"), "").unwrap();
        commit(&Toy { fail: false }, ctx(&out2), Existing::Refuse, Resume::Never).unwrap();
        assert_eq!(std::fs::read_to_string(out2.join("a.txt")).unwrap(), "fresh");
        assert!(!out2.join("checkpoint").exists());
    }
}
