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

use anyhow::{Context, Result, bail, ensure};
use serde::Serialize;

use super::stamps::{Freshness, Stamp, changed_keys, fingerprint};
use super::{Pipeline, StageRun, slurm};
use crate::PVE_VERSION;
use crate::data::dataset::CollectArgs;
use crate::stage::{self, Ctx, Existing, Resume, Stage, Summary, VariantInfo};
use crate::stages::collect::Shard;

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
    /// Only the variants with these settings (`key=value`, as in their labels).
    pub variants: Vec<String>,
    pub dry_run: bool,
    pub quiet: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    pub stage: String,
    /// The run's id (its directory under the experiment's): the stage's name without a sweep.
    pub run: String,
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

    /// The output directory of a run (by id).
    pub fn output_dir(&self, id: &str) -> PathBuf {
        self.dir.join(id)
    }

    fn stamp_path(&self, id: &str) -> PathBuf {
        self.dir.join(".stamps").join(format!("{id}.json"))
    }

    pub fn read_stamp(&self, id: &str) -> Result<Option<Stamp>> {
        Stamp::read(&self.stamp_path(id))
    }

    /// The run of `stage` in the first variant (the only one without a sweep).
    pub fn run_of(&self, stage: &str) -> Result<&StageRun> {
        self.pipeline.stage(stage)?;
        let v = &self.pipeline.variants[0];
        Ok(v.runs.iter().map(|&r| &self.pipeline.runs[r]).find(|r| r.stage.name() == stage).expect("checked"))
    }

    /// Checks one run against its stamp, given its inputs' current fingerprints.
    pub fn freshness(&self, run: &StageRun) -> Freshness {
        let stage = run.stage.as_ref();
        let stamp = match self.read_stamp(&run.id) {
            Ok(Some(s)) => s,
            Ok(None) if self.output_dir(&run.id).exists() => {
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
        // A gathering run's inputs are the runs of its variants: another set is another run.
        if !stamp.inputs.keys().eq(run.inputs.keys()) {
            return Freshness::Stale("its set of input runs changed".into());
        }
        for (input, &r) in &run.inputs {
            let now = self.read_stamp(&self.pipeline.runs[r].id).ok().flatten().map(|s| s.fingerprint);
            if now.as_ref() != stamp.inputs.get(input) {
                return Freshness::Stale(format!("input {input} changed"));
            }
        }
        if stamp.code_hash != stage.code_hash() || stamp.pve_version != PVE_VERSION {
            return Freshness::Stale("code changed".into());
        }
        let out = self.output_dir(&run.id);
        for (file, size) in &stamp.files {
            match std::fs::metadata(out.join(file)) {
                Ok(m) if m.len() == *size => {}
                Ok(_) => return Freshness::Stale(format!("output {file} changed")),
                Err(_) => return Freshness::Stale(format!("output {file} is missing")),
            }
        }
        Freshness::UpToDate
    }

    /// Status of every run, in order; a run whose input will rerun is stale too.
    pub fn status(&self) -> Vec<Freshness> {
        let mut out: Vec<Freshness> = Vec::new();
        for run in &self.pipeline.runs {
            let mut f = self.freshness(run);
            if f == Freshness::UpToDate {
                if let Some((input, _)) = run.inputs.iter().find(|(_, r)| out[**r] != Freshness::UpToDate) {
                    f = Freshness::Stale(format!("input {input} will rerun"));
                }
            }
            out.push(f);
        }
        out
    }

    /// Which runs the options select: those of the chosen variants, then of `--only`'s stage,
    /// or of `--until`'s stage and what it needs.
    fn selection(&self, opts: &RunOptions) -> Result<Vec<bool>> {
        for name in opts.force.iter().chain(&opts.until).chain(&opts.only) {
            self.pipeline.stage(name)?;
        }
        let p = &self.pipeline;
        let mut chosen = vec![false; p.runs.len()];
        let variants = self.variants_matching(&opts.variants)?;
        for v in variants {
            let roots: Vec<usize> = match (&opts.only, &opts.until) {
                (Some(s), _) | (None, Some(s)) => {
                    p.variants[v].runs.iter().copied().filter(|&r| p.runs[r].stage.name() == s).collect()
                }
                (None, None) => p.variants[v].runs.clone(),
            };
            let mut stack = roots;
            while let Some(r) = stack.pop() {
                // The report reads every variant: with --variant it is left out (`pve report
                // --variant` reports on those variants).
                if !opts.variants.is_empty() && !p.runs[r].stage.gathers().is_empty() {
                    continue;
                }
                if !chosen[r] {
                    chosen[r] = true;
                    if opts.only.is_none() {
                        stack.extend(p.runs[r].inputs.values().copied());
                    }
                }
            }
        }
        Ok(chosen)
    }

    /// The variants (indices) whose settings include every `key=value` of `filters`.
    pub fn variants_matching(&self, filters: &[String]) -> Result<Vec<usize>> {
        let p = &self.pipeline;
        let mut keep: Vec<usize> = (0..p.variants.len()).collect();
        for f in filters {
            let (key, value) = f.split_once('=').with_context(|| format!("--variant {f}: expected key=value"))?;
            let known = p.variants.iter().any(|v| v.settings.iter().any(|(k, _)| k == key));
            anyhow::ensure!(known, "--variant {f}: `{key}` is not swept in this pipeline");
            keep.retain(|&v| p.variants[v].settings.iter().any(|(k, x)| k == key && super::sweep::show(x) == value));
        }
        anyhow::ensure!(!keep.is_empty(), "--variant {}: no variant has these settings", filters.join(" "));
        Ok(keep)
    }

    pub fn run(&self, opts: &RunOptions) -> Result<Vec<StageReport>> {
        let selected = self.selection(opts)?;
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let _lock = self.lock()?;
        // With --only nothing upstream runs: its inputs must be up to date, staleness
        // propagated from further up included (what `pve status` reports).
        let status = if opts.only.is_some() { self.status() } else { Vec::new() };
        let mut reports = Vec::new();
        let mut reran = vec![false; self.pipeline.runs.len()];
        for (i, run) in self.pipeline.runs.iter().enumerate() {
            let stage = run.stage.as_ref();
            let report = |action: &str, reason: String, seconds: f64, summary: String| StageReport {
                stage: stage.name().into(),
                run: run.id.clone(),
                action: action.into(),
                reason,
                seconds,
                summary,
            };
            if !selected[i] {
                reports.push(report("not selected", String::new(), 0.0, String::new()));
                continue;
            }
            if opts.only.is_some() {
                for (input, &r) in &run.inputs {
                    if status[r] != Freshness::UpToDate {
                        let id = &self.pipeline.runs[r].id;
                        let which = if id == input { String::new() } else { format!(" ({id})") };
                        bail!(
                            "stage {} needs {input}{which}, which is not up to date: run it first (or drop --only)",
                            run.id
                        );
                    }
                }
            }
            let mut fresh = self.freshness(run);
            if opts.dry_run && fresh == Freshness::UpToDate {
                if let Some((up, _)) = run.inputs.iter().find(|(_, r)| reran[**r]) {
                    fresh = Freshness::Stale(format!("input {up} will rerun"));
                }
            }
            let forced = opts.force.iter().any(|f| f == stage.name());
            let reason = match (&fresh, forced) {
                (_, true) => "forced".to_string(),
                (Freshness::UpToDate, false) => {
                    let s = self.read_stamp(&run.id)?.map(|s| s.summary).unwrap_or_default();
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
                reran[i] = true;
                continue;
            }
            let t = Instant::now();
            let summary = self.execute(run, forced, opts).with_context(|| format!("stage {} failed", run.id))?;
            if let (false, Some(detail)) = (opts.quiet, &summary.report) {
                println!("{detail}");
            }
            let r = report("ran", reason, t.elapsed().as_secs_f64(), summary.line);
            self.print(opts, &r);
            reports.push(r);
            reran[i] = true;
        }
        Ok(reports)
    }

    fn print(&self, opts: &RunOptions, r: &StageReport) {
        if opts.quiet {
            return;
        }
        let time = if r.action == "ran" { format!("{:.1} s", r.seconds) } else { String::new() };
        let why = if r.action == "skipped" { String::new() } else { format!("[{}] ", r.reason) };
        let width = self.pipeline.runs.iter().map(|r| r.id.len()).max().unwrap_or(0).max(14);
        println!("{:<width$} {:<9} {:>8}  {why}{}", r.run, r.action, time, r.summary);
    }

    /// The context a run executes in: its inputs' directories and fingerprints.
    fn ctx(&self, run: &StageRun, out: PathBuf, opts: &RunOptions) -> Result<Ctx> {
        let stage = run.stage.as_ref();
        let mut inputs = BTreeMap::new();
        let mut fingerprints = BTreeMap::new();
        for (input, &r) in &run.inputs {
            let id = &self.pipeline.runs[r].id;
            let stamp = self.read_stamp(id)?.with_context(|| format!("the stamp of input {id} vanished"))?;
            inputs.insert(input.clone(), self.output_dir(id));
            fingerprints.insert(input.clone(), stamp.fingerprint);
        }
        // A Slurm job uses the cores it was given.
        let workers = std::env::var("SLURM_CPUS_PER_TASK").ok().and_then(|c| c.parse().ok());
        Ok(Ctx {
            inputs,
            fingerprints,
            out,
            experiment: self.pipeline.experiment.clone(),
            resume: false,
            progress: !opts.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
            workers: workers.unwrap_or_else(stage::default_workers),
            variants: if stage.gathers().is_empty() { Vec::new() } else { self.variant_infos() },
        })
    }

    /// Runs one stage run through [`stage::commit`], then writes its stamp.
    fn execute(&self, run: &StageRun, forced: bool, opts: &RunOptions) -> Result<Summary> {
        let start = Instant::now();
        let _lock = self.run_lock(&run.id)?;
        let stamp_path = self.stamp_path(&run.id);
        if stamp_path.exists() {
            std::fs::remove_file(&stamp_path)?;
        }
        let out = self.output_dir(&run.id);
        let ctx = self.ctx(run, out, opts)?;
        // An interrupted training resumes from its checkpoint when config, code and inputs are
        // the same, an interrupted nfq from its finished trials (unless the stage is forced).
        let resume = if forced { Resume::Never } else { Resume::Auto };
        let fingerprints = ctx.fingerprints.clone();
        let summary = stage::commit(run.stage.as_ref(), ctx, Existing::Replace, resume)?;
        self.write_stamp(run, fingerprints, start, &summary)?;
        Ok(summary)
    }

    /// The stamp of a run whose output is complete, written last.
    /// `fingerprints`: the inputs' output fingerprints the run was given (its [`Ctx`]'s).
    fn write_stamp(
        &self,
        run: &StageRun,
        fingerprints: BTreeMap<String, String>,
        start: Instant,
        summary: &Summary,
    ) -> Result<()> {
        let stage = run.stage.as_ref();
        let out = self.output_dir(&run.id);
        let (files, fingerprint) = fingerprint(&out, stage.fingerprint_skips())?;
        let stamp = Stamp {
            stage: run.id.clone(),
            config: stage.config(),
            inputs: fingerprints,
            code_hash: stage.code_hash().into(),
            pve_version: PVE_VERSION.into(),
            files,
            fingerprint,
            seconds: start.elapsed().as_secs_f64(),
            summary: summary.line.clone(),
        };
        stamp.write(&self.stamp_path(&run.id))
    }

    /// One process per run at a time (a local run and a Slurm job, or two jobs).
    fn run_lock(&self, id: &str) -> Result<File> {
        let dir = self.dir.join(".locks");
        std::fs::create_dir_all(&dir)?;
        let path = dir.join(format!("{id}.lock"));
        let file = File::options().create(true).truncate(false).write(true).open(&path)?;
        match file.try_lock() {
            Ok(()) => Ok(file),
            Err(std::fs::TryLockError::WouldBlock) => {
                bail!("stage {id} is being run by another process ({} is locked)", path.display())
            }
            Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("cannot lock {}", path.display())),
        }
    }

    /// The run with this id.
    fn find_run(&self, id: &str) -> Result<(usize, &StageRun)> {
        self.pipeline.runs.iter().enumerate().find(|(_, r)| r.id == id).with_context(|| {
            let ids: Vec<&str> = self.pipeline.runs.iter().map(|r| r.id.as_str()).collect();
            format!("no stage run '{id}' in this pipeline: expected one of {}", ids.join(", "))
        })
    }

    /// `pve run FILE --run ID`, what a Slurm job runs: that one run, whose inputs must be up
    /// to date. With `shard`, one shard of a collect into its work directory (no stamp); with
    /// `finish_shards`, moves the collected shards into place and stamps the run.
    pub fn run_one(
        &self,
        id: &str,
        shard: Option<Shard>,
        finish_shards: bool,
        forced: bool,
        opts: &RunOptions,
    ) -> Result<StageReport> {
        let (i, run) = self.find_run(id)?;
        let status = self.status();
        for (input, &r) in &run.inputs {
            ensure!(
                status[r] == Freshness::UpToDate,
                "stage {id} needs {input} ({}), which is {}",
                self.pipeline.runs[r].id,
                status[r].label()
            );
        }
        let report = |action: &str, seconds: f64, summary: String| StageReport {
            stage: run.stage.name().into(),
            run: run.id.clone(),
            action: action.into(),
            reason: status[i].label(),
            seconds,
            summary,
        };
        if status[i] == Freshness::UpToDate && !forced {
            return Ok(report("skipped", 0.0, String::new()));
        }
        let t = Instant::now();
        let out = self.output_dir(id);
        let work = stage::work_dir(&out);
        if let Some(shard) = shard {
            let args: CollectArgs = serde_json::from_value(run.stage.config())
                .with_context(|| format!("--shard: stage {id} is not a collect"))?;
            let collect = crate::stages::collect::Collect::new(args, Some(shard));
            let _lock = self.run_lock(&format!("{id}.shard{}", shard.index))?;
            std::fs::create_dir_all(&work)?;
            let summary = stage::commit(&collect, self.ctx(run, work, opts)?, Existing::Replace, Resume::Never)?;
            return Ok(report("ran", t.elapsed().as_secs_f64(), summary.line));
        }
        if finish_shards {
            let _lock = self.run_lock(id)?;
            let manifest = work.join(crate::data::dataset::MANIFEST);
            ensure!(manifest.exists(), "the shards of {id} are not all collected: {} is missing", manifest.display());
            // The shards' part manifests were bookkeeping: without them the dataset is the
            // one an unsharded collect writes, byte for byte.
            for entry in std::fs::read_dir(&work)? {
                let path = entry?.path();
                if path.file_name().is_some_and(|n| n.to_string_lossy().starts_with("manifest-part-")) {
                    std::fs::remove_file(&path)?;
                }
            }
            if out.exists() {
                std::fs::remove_dir_all(&out)?;
            }
            std::fs::rename(&work, &out)
                .with_context(|| format!("cannot rename {} to {}", work.display(), out.display()))?;
            let summary = Summary::line(format!("collected in shards into {}", out.display()));
            let fingerprints = self.ctx(run, out.clone(), opts)?.fingerprints;
            self.write_stamp(run, fingerprints, t, &summary)?;
            return Ok(report("ran", t.elapsed().as_secs_f64(), summary.line));
        }
        let summary = self.execute(run, forced, opts).with_context(|| format!("stage {id} failed"))?;
        Ok(report("ran", t.elapsed().as_secs_f64(), summary.line))
    }

    /// `pve run FILE --executor slurm`: submits every run that `pve run` would run as an
    /// sbatch job depending (afterok) on the jobs of its inputs. A run whose recorded job is
    /// still queued or running is waited for, not submitted again. `file` and `root` are
    /// passed to the jobs.
    pub fn submit(&self, opts: &RunOptions, file: &Path, root: &Path) -> Result<Vec<StageReport>> {
        let selected = self.selection(opts)?;
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let _lock = self.lock()?;
        let p = &self.pipeline;
        let status = self.status();
        let known = slurm::recorded_jobs(&self.dir)?;
        let exe = std::env::current_exe().context("cannot find the pve executable")?;
        let file = file.canonicalize().with_context(|| format!("cannot resolve {}", file.display()))?;
        let root = root.canonicalize().with_context(|| format!("cannot resolve {}", root.display()))?;
        let mut job_of: Vec<Option<String>> = vec![None; p.runs.len()];
        let mut reports = Vec::new();
        for (i, run) in p.runs.iter().enumerate() {
            let report = |action: &str, reason: String, summary: String| StageReport {
                stage: run.stage.name().into(),
                run: run.id.clone(),
                action: action.into(),
                reason,
                seconds: 0.0,
                summary,
            };
            if !selected[i] {
                reports.push(report("not selected", String::new(), String::new()));
                continue;
            }
            if let Some((id, Some(job))) = known.get(&run.id) {
                if job.active() {
                    job_of[i] = Some(id.clone());
                    let r = report("queued", format!("job {id} {}", job.state), format!("job {id}"));
                    self.print(opts, &r);
                    reports.push(r);
                    continue;
                }
            }
            let forced = opts.force.iter().any(|f| f == run.stage.name());
            let after: Vec<String> = run.inputs.values().filter_map(|&r| job_of[r].clone()).collect();
            if status[i] == Freshness::UpToDate && !forced && after.is_empty() {
                let r = report("skipped", "up-to-date".into(), String::new());
                self.print(opts, &r);
                reports.push(r);
                continue;
            }
            for (input, &r) in &run.inputs {
                ensure!(
                    job_of[r].is_some() || status[r] == Freshness::UpToDate,
                    "stage {} needs {input} ({}), which is not up to date and not submitted: drop --only",
                    run.id,
                    p.runs[r].id
                );
            }
            let reason = if forced { "forced".to_string() } else { status[i].label() };
            if opts.dry_run {
                job_of[i] = Some("new".into());
                let r = report("would submit", reason, String::new());
                self.print(opts, &r);
                reports.push(r);
                continue;
            }
            let resources = p.slurm.of(run.stage.name());
            let mut args: Vec<String> = vec![exe.to_string_lossy().into_owned(), "run".into()];
            args.extend([file.to_string_lossy().into_owned(), "--root".into(), root.to_string_lossy().into_owned()]);
            args.extend(["--quiet".into(), "--run".into(), run.id.clone()]);
            if forced {
                args.push("--force-run".into());
            }
            let name = slurm::job_name(&p.experiment, &run.id);
            let id = match resources.shards.filter(|&n| n > 1) {
                Some(n) => {
                    let mut shards = Vec::new();
                    for k in 0..n {
                        let a = [args.clone(), vec!["--shard".into(), format!("{k}/{n}")]].concat();
                        let file = format!("{}.shard{k}", run.id);
                        shards.push(slurm::submit(&self.dir, &name, &file, &slurm::script(&a), &after, &resources)?);
                    }
                    let a = [args.clone(), vec!["--finish-shards".into()]].concat();
                    slurm::submit(&self.dir, &name, &run.id, &slurm::script(&a), &shards, &Default::default())?
                }
                None => slurm::submit(&self.dir, &name, &run.id, &slurm::script(&args), &after, &resources)?,
            };
            slurm::record(&self.dir, &run.id, &id)?;
            job_of[i] = Some(id.clone());
            let r = report("submitted", reason, format!("job {id}"));
            self.print(opts, &r);
            reports.push(r);
        }
        Ok(reports)
    }

    /// Per run with a recorded Slurm job that squeue still lists: "slurm job N STATE (reason)".
    pub fn jobs(&self) -> Result<BTreeMap<String, String>> {
        Ok(slurm::recorded_jobs(&self.dir)?
            .into_iter()
            .filter_map(|(run, (id, job))| {
                let job = job?;
                let reason = if job.reason == "None" { String::new() } else { format!(" ({})", job.reason) };
                Some((run, format!("slurm job {id} {}{reason}", job.state)))
            })
            .collect())
    }

    /// What a gathering stage is told of each variant.
    fn variant_infos(&self) -> Vec<VariantInfo> {
        let p = &self.pipeline;
        p.variants
            .iter()
            .map(|v| VariantInfo {
                label: v.label.clone(),
                settings: v.settings.iter().map(|(k, x)| (k.clone(), super::sweep::show(x))).collect(),
                runs: v.runs.iter().map(|&r| (p.runs[r].stage.name().to_string(), p.runs[r].id.clone())).collect(),
            })
            .collect()
    }

    /// Adds a report run over the stages it can read (`pve report` on a pipeline without a
    /// `[report]` section); a pipeline with one keeps its own.
    pub fn with_report(mut self) -> Result<Runner> {
        if self.pipeline.runs.iter().any(|r| r.stage.name() == "report") {
            return Ok(self);
        }
        let names = self.pipeline.stage_names();
        let stages: Vec<String> =
            ["train", "probe", "nfq"].iter().filter(|s| names.contains(s)).map(|s| s.to_string()).collect();
        anyhow::ensure!(!stages.is_empty(), "nothing to report: the pipeline has no train, probe or nfq stage");
        let stage = crate::stages::report::Report::new(crate::stages::report::ReportConfig { stages })?;
        let p = &mut self.pipeline;
        let inputs = super::gathered(&p.runs, &stage.gathers());
        let index = p.runs.len();
        p.runs.push(StageRun {
            id: "report".into(),
            stage: Box::new(stage),
            inputs,
            variants: (0..p.variants.len()).collect(),
        });
        for v in &mut p.variants {
            v.runs.push(index);
        }
        Ok(self)
    }

    /// The status table: every run, then (for a sweep) the matrix of variants against the
    /// stages that differ between them.
    pub fn status_text(&self) -> String {
        let p = &self.pipeline;
        let status = self.status();
        let mut out = format!("experiment {} ({})", p.experiment, self.dir.display());
        if p.is_sweep() {
            out += &format!(": {} variants, {} stage runs", p.variants.len(), p.runs.len());
        }
        out.push('\n');
        let width = p.runs.iter().map(|r| r.id.len()).max().unwrap_or(0).max(14);
        let jobs = self.jobs();
        for (run, f) in p.runs.iter().zip(&status) {
            let job = match &jobs {
                Ok(j) => j.get(&run.id).map_or(String::new(), |j| format!("  [{j}]")),
                Err(_) => String::new(),
            };
            out += &format!("  {:<width$} {}{job}\n", run.id, f.label());
        }
        if let Err(e) = &jobs {
            out += &format!("  (slurm jobs unknown: {e:#})\n");
        }
        out + &self.matrix_text(&status)
    }

    /// For a sweep: the variants against the stages that differ between them, with each run's
    /// status; empty otherwise.
    pub fn matrix_text(&self, status: &[Freshness]) -> String {
        let p = &self.pipeline;
        let mut out = String::new();
        if p.is_sweep() {
            let swept: Vec<&str> = p
                .stage_names()
                .into_iter()
                .filter(|s| p.runs.iter().filter(|r| r.stage.name() == *s).count() > 1)
                .collect();
            let lw = p.variants.iter().map(|v| v.label.len()).max().unwrap_or(0).max(7);
            out += &format!("\n  {:<lw$}", "variant");
            for s in &swept {
                out += &format!("  {s:<10}");
            }
            out = out.trim_end().to_string() + "\n";
            for v in &p.variants {
                out += &format!("  {:<lw$}", v.label);
                for s in &swept {
                    let r = v.runs.iter().copied().find(|&r| p.runs[r].stage.name() == *s).expect("every stage");
                    let word = match &status[r] {
                        Freshness::UpToDate => "done",
                        Freshness::Missing => "missing",
                        Freshness::Stale(_) => "stale",
                    };
                    out += &format!("  {word:<10}");
                }
                out = out.trim_end().to_string() + "\n";
            }
        }
        out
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
