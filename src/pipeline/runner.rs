//! `pve run` / `pve status`: make-style execution of a pipeline.
//!
//! A stage is up to date when its stamp records the same resolved config, the same
//! fingerprints of its inputs' outputs, the same code hash and pve version, and its output
//! files are still there with their sizes. A stage runs through [`stage::commit`] (a work
//! directory renamed into place) and its stamp is written last, so an interrupted run leaves
//! the stage without a valid stamp: it reruns next time.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use super::Pipeline;
use super::stamps::{Freshness, Stamp, changed_keys, fingerprint};
use crate::PVE_VERSION;
use crate::stage::{self, Ctx, Existing, Resume, Stage, Summary};

/// Where outputs go unless `--root` says otherwise.
pub const ROOT_ENV: &str = "PVE_ROOT";
pub const DEFAULT_ROOT: &str = "datasets";

pub struct Runner {
    pub pipeline: Pipeline,
    /// `<root>/<experiment>`.
    pub dir: PathBuf,
}

#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    pub force: Vec<String>,
    pub until: Option<String>,
    pub only: Option<String>,
    pub dry_run: bool,
    pub quiet: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    pub stage: String,
    /// "ran", "skipped", "would run", "not selected".
    pub action: String,
    pub reason: String,
    pub seconds: f64,
    pub summary: String,
}

impl Runner {
    pub fn new(pipeline_file: &Path, root: &Path) -> Result<Runner> {
        let pipeline = Pipeline::load(pipeline_file)?;
        let dir = root.join(&pipeline.experiment);
        Ok(Runner { pipeline, dir })
    }

    pub fn output_dir(&self, stage: &str) -> PathBuf {
        self.dir.join(stage)
    }

    fn stamp_path(&self, stage: &str) -> PathBuf {
        self.dir.join(".stamps").join(format!("{stage}.json"))
    }

    pub fn read_stamp(&self, stage: &str) -> Result<Option<Stamp>> {
        Stamp::read(&self.stamp_path(stage))
    }

    /// Checks one stage against its stamp, given its inputs' current fingerprints.
    pub fn freshness(&self, stage: &dyn Stage) -> Freshness {
        let stamp = match self.read_stamp(stage.name()) {
            Ok(Some(s)) => s,
            Ok(None) if self.output_dir(stage.name()).exists() => {
                return Freshness::Stale("no stamp: an earlier run did not finish".into());
            }
            Ok(None) => return Freshness::Missing,
            Err(_) => return Freshness::Stale("stamp is corrupt".into()),
        };
        let config = stage.config();
        if stamp.config != config {
            let keys = changed_keys(&|k| stage.key_path(k), &stamp.config, &config);
            return Freshness::Stale(format!("config changed: {keys}"));
        }
        for input in stage.inputs() {
            let now = self.read_stamp(input).ok().flatten().map(|s| s.fingerprint);
            if now.as_ref() != stamp.inputs.get(*input) {
                return Freshness::Stale(format!("input {input} changed"));
            }
        }
        if stamp.code_hash != stage.code_hash() || stamp.pve_version != PVE_VERSION {
            return Freshness::Stale("code changed".into());
        }
        let out = self.output_dir(stage.name());
        for (file, size) in &stamp.files {
            match std::fs::metadata(out.join(file)) {
                Ok(m) if m.len() == *size => {}
                Ok(_) => return Freshness::Stale(format!("output {file} changed")),
                Err(_) => return Freshness::Stale(format!("output {file} is missing")),
            }
        }
        Freshness::UpToDate
    }

    /// Status of every stage, in order; a stage whose input will rerun is stale too.
    pub fn status(&self) -> Vec<(&str, Freshness)> {
        let mut out: Vec<(&str, Freshness)> = Vec::new();
        for stage in &self.pipeline.stages {
            let mut f = self.freshness(stage.as_ref());
            if f == Freshness::UpToDate {
                let rerun = out.iter().find(|(s, f)| stage.inputs().contains(s) && *f != Freshness::UpToDate);
                if let Some((up, _)) = rerun {
                    f = Freshness::Stale(format!("input {up} will rerun"));
                }
            }
            out.push((stage.name(), f));
        }
        out
    }

    /// The stages `until` needs (itself included).
    fn needed(&self, until: &str) -> Result<Vec<&str>> {
        let mut out = vec![self.pipeline.stage(until)?.name()];
        let mut i = 0;
        while i < out.len() {
            out.extend(self.pipeline.stage(out[i])?.inputs().iter().copied());
            i += 1;
        }
        Ok(out)
    }

    pub fn run(&self, opts: &RunOptions) -> Result<Vec<StageReport>> {
        for name in opts.force.iter().chain(&opts.until).chain(&opts.only) {
            self.pipeline.stage(name)?;
        }
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let _lock = self.lock()?;
        let needed = opts.until.as_deref().map(|u| self.needed(u)).transpose()?;
        let selected = |s: &str| match (&opts.only, &needed) {
            (Some(only), _) => s == only,
            (None, Some(needed)) => needed.contains(&s),
            (None, None) => true,
        };
        let mut reports = Vec::new();
        let mut reran: Vec<&str> = Vec::new();
        for stage in &self.pipeline.stages {
            let stage = stage.as_ref();
            let report = |action: &str, reason: String, seconds: f64, summary: String| StageReport {
                stage: stage.name().into(),
                action: action.into(),
                reason,
                seconds,
                summary,
            };
            if !selected(stage.name()) {
                reports.push(report("not selected", String::new(), 0.0, String::new()));
                continue;
            }
            // With --only nothing upstream runs: its inputs must be up to date, staleness
            // propagated from further up included (what `pve status` reports).
            let status = if opts.only.is_some() { self.status() } else { Vec::new() };
            for input in stage.inputs() {
                let fresh = match status.iter().find(|(s, _)| s == input) {
                    Some((_, f)) => f.clone(),
                    None => self.freshness(self.pipeline.stage(input)?),
                };
                if (!opts.dry_run || opts.only.is_some()) && fresh != Freshness::UpToDate {
                    bail!(
                        "stage {} needs {input}, which is not up to date: run it first (or drop --only)",
                        stage.name()
                    );
                }
            }
            let mut fresh = self.freshness(stage);
            if opts.dry_run && fresh == Freshness::UpToDate {
                if let Some(up) = stage.inputs().iter().find(|s| reran.contains(s)) {
                    fresh = Freshness::Stale(format!("input {up} will rerun"));
                }
            }
            let forced = opts.force.iter().any(|f| f == stage.name());
            let reason = match (&fresh, forced) {
                (_, true) => "forced".to_string(),
                (Freshness::UpToDate, false) => {
                    let s = self.read_stamp(stage.name())?.map(|s| s.summary).unwrap_or_default();
                    let r = report("skipped", "up-to-date".into(), 0.0, s);
                    self.print(opts, &r);
                    reports.push(r);
                    continue;
                }
                (other, false) => other.label(),
            };
            if opts.dry_run {
                let r = report("would run", reason, 0.0, String::new());
                self.print(opts, &r);
                reports.push(r);
                reran.push(stage.name());
                continue;
            }
            let t = Instant::now();
            let summary =
                self.execute(stage, forced, opts).with_context(|| format!("stage {} failed", stage.name()))?;
            if let (false, Some(detail)) = (opts.quiet, &summary.report) {
                println!("{detail}");
            }
            let r = report("ran", reason, t.elapsed().as_secs_f64(), summary.line);
            self.print(opts, &r);
            reports.push(r);
            reran.push(stage.name());
        }
        Ok(reports)
    }

    fn print(&self, opts: &RunOptions, r: &StageReport) {
        if opts.quiet {
            return;
        }
        let time = if r.action == "ran" { format!("{:.1} s", r.seconds) } else { String::new() };
        let why = if r.action == "skipped" { String::new() } else { format!("[{}] ", r.reason) };
        println!("{:<14} {:<9} {:>8}  {why}{}", r.stage, r.action, time, r.summary);
    }

    /// Runs one stage through [`stage::commit`], then writes its stamp.
    fn execute(&self, stage: &dyn Stage, forced: bool, opts: &RunOptions) -> Result<Summary> {
        let start = Instant::now();
        let stamp_path = self.stamp_path(stage.name());
        if stamp_path.exists() {
            std::fs::remove_file(&stamp_path)?;
        }
        let mut inputs = BTreeMap::new();
        let mut fingerprints = BTreeMap::new();
        for input in stage.inputs() {
            let stamp = self.read_stamp(input)?.context("input stamp vanished")?;
            inputs.insert(input.to_string(), self.output_dir(input));
            fingerprints.insert(input.to_string(), stamp.fingerprint);
        }
        let out = self.output_dir(stage.name());
        // An interrupted training resumes from its checkpoint when config, code and inputs are
        // the same (and the stage is not forced).
        let resume = if forced { Resume::Never } else { Resume::Auto };
        let ctx = Ctx {
            inputs,
            fingerprints: fingerprints.clone(),
            out: out.clone(),
            experiment: self.pipeline.experiment.clone(),
            resume: false,
            progress: !opts.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
            workers: stage::default_workers(),
        };
        let summary = stage::commit(stage, ctx, Existing::Replace, resume)?;
        let (files, fingerprint) = fingerprint(&out, stage.fingerprint_skips())?;
        let stamp = Stamp {
            stage: stage.name().into(),
            config: stage.config(),
            inputs: fingerprints,
            code_hash: stage.code_hash().into(),
            pve_version: PVE_VERSION.into(),
            files,
            fingerprint,
            seconds: start.elapsed().as_secs_f64(),
            summary: summary.line.clone(),
        };
        stamp.write(&stamp_path)?;
        Ok(summary)
    }

    /// One `pve run` per experiment at a time: a second one refuses instead of racing.
    fn lock(&self) -> Result<File> {
        let path = self.dir.join(".lock");
        let file = File::options().create(true).truncate(false).write(true).open(&path)?;
        match file.try_lock() {
            Ok(()) => Ok(file),
            Err(std::fs::TryLockError::WouldBlock) => bail!(
                "another pve run is working on experiment '{}' ({} is locked): wait for it to finish",
                self.pipeline.experiment,
                path.display()
            ),
            Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("cannot lock {}", path.display())),
        }
    }
}
