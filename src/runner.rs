//! `pve run` / `pve status`: make-style execution of a pipeline.
//!
//! A stage is up to date when its stamp (`<root>/<experiment>/.stamps/<stage>.json`, written
//! last) records the same resolved config, the same fingerprints of its inputs' outputs, the
//! same code hash and pve version, and its output files are still there with their sizes.
//! A stage runs in a temporary directory that is renamed into place before the stamp is
//! written, so an interrupted run leaves a stage without a valid stamp: it reruns next time.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::collect::{self, CollectOptions, PVE_VERSION};
use crate::pipeline::{Pipeline, Stage, StageConfig};
use crate::train;

/// Where outputs go unless `--root` says otherwise.
pub const ROOT_ENV: &str = "PVE_ROOT";
pub const DEFAULT_ROOT: &str = "datasets";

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

pub struct Runner {
    pub pipeline: Pipeline,
    /// `<root>/<experiment>`.
    pub dir: PathBuf,
}

#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    pub force: Vec<Stage>,
    pub until: Option<Stage>,
    pub only: Option<Stage>,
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

    pub fn output_dir(&self, stage: Stage) -> PathBuf {
        self.dir.join(stage.name())
    }

    fn stamp_path(&self, stage: Stage) -> PathBuf {
        self.dir.join(".stamps").join(format!("{}.json", stage.name()))
    }

    pub fn read_stamp(&self, stage: Stage) -> Result<Option<Stamp>> {
        let path = self.stamp_path(stage);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)?;
        serde_json::from_str(&text).map(Some).with_context(|| format!("stamp {} is unreadable", path.display()))
    }

    /// Checks one stage against its stamp, given its inputs' current fingerprints.
    pub fn freshness(&self, stage: Stage) -> Freshness {
        let stamp = match self.read_stamp(stage) {
            Ok(Some(s)) => s,
            Ok(None) if self.output_dir(stage).exists() => {
                return Freshness::Stale("no stamp: an earlier run did not finish".into());
            }
            Ok(None) => return Freshness::Missing,
            Err(_) => return Freshness::Stale("stamp is corrupt".into()),
        };
        let config = serde_json::to_value(self.pipeline.config(stage)).expect("configs serialise");
        if stamp.config != config {
            return Freshness::Stale(format!("config changed: {}", changed_keys(stage, &stamp.config, &config)));
        }
        for input in stage.inputs() {
            let now = self.read_stamp(*input).ok().flatten().map(|s| s.fingerprint);
            if now.as_ref() != stamp.inputs.get(input.name()) {
                return Freshness::Stale(format!("input {} changed", input.name()));
            }
        }
        if stamp.code_hash != stage.code_hash() || stamp.pve_version != PVE_VERSION {
            return Freshness::Stale("code changed".into());
        }
        let out = self.output_dir(stage);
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
    pub fn status(&self) -> Vec<(Stage, Freshness)> {
        let mut out: Vec<(Stage, Freshness)> = Vec::new();
        for stage in Stage::ALL {
            let mut f = self.freshness(stage);
            if f == Freshness::UpToDate {
                if let Some((up, _)) = out.iter().find(|(s, f)| stage.inputs().contains(s) && *f != Freshness::UpToDate)
                {
                    f = Freshness::Stale(format!("input {} will rerun", up.name()));
                }
            }
            out.push((stage, f));
        }
        out
    }

    pub fn run(&self, opts: &RunOptions) -> Result<Vec<StageReport>> {
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let _lock = self.lock()?;
        let selected = |s: Stage| match (opts.only, opts.until) {
            (Some(only), _) => s == only,
            (None, Some(until)) => s == until || ancestors(until).contains(&s),
            (None, None) => true,
        };
        let mut reports = Vec::new();
        let mut reran: Vec<Stage> = Vec::new();
        for stage in Stage::ALL {
            let report = |action: &str, reason: String, seconds: f64, summary: String| StageReport {
                stage: stage.name().into(),
                action: action.into(),
                reason,
                seconds,
                summary,
            };
            if !selected(stage) {
                reports.push(report("not selected", String::new(), 0.0, String::new()));
                continue;
            }
            // With --only nothing upstream runs: its inputs must be up to date, staleness
            // propagated from further up included (what `pve status` reports).
            let status = if opts.only.is_some() { self.status() } else { Vec::new() };
            for input in stage.inputs() {
                let fresh = match status.iter().find(|(s, _)| s == input) {
                    Some((_, f)) => f.clone(),
                    None => self.freshness(*input),
                };
                if (!opts.dry_run || opts.only.is_some()) && fresh != Freshness::UpToDate {
                    bail!(
                        "stage {} needs {}, which is not up to date: run it first (or drop --only)",
                        stage.name(),
                        input.name()
                    );
                }
            }
            let mut fresh = self.freshness(stage);
            if opts.dry_run && fresh == Freshness::UpToDate {
                if let Some(up) = stage.inputs().iter().find(|s| reran.contains(s)) {
                    fresh = Freshness::Stale(format!("input {} will rerun", up.name()));
                }
            }
            let forced = opts.force.contains(&stage);
            let reason = match (&fresh, forced) {
                (_, true) => "forced".to_string(),
                (Freshness::UpToDate, false) => {
                    let s = self.read_stamp(stage)?.map(|s| s.summary).unwrap_or_default();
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
                reran.push(stage);
                continue;
            }
            let t = Instant::now();
            let summary = self.execute(stage, opts).with_context(|| format!("stage {} failed", stage.name()))?;
            let r = report("ran", reason, t.elapsed().as_secs_f64(), summary);
            self.print(opts, &r);
            reports.push(r);
            reran.push(stage);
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

    /// Runs one stage into a temporary directory, moves it into place, then writes the stamp.
    fn execute(&self, stage: Stage, opts: &RunOptions) -> Result<String> {
        let start = Instant::now();
        let stamp_path = self.stamp_path(stage);
        if stamp_path.exists() {
            std::fs::remove_file(&stamp_path)?;
        }
        let tmp = self.dir.join(format!(".tmp-{}-{}", stage.name(), std::process::id()));
        // An interrupted training resumes from its last checkpoint when the config is the same.
        let inputs: BTreeMap<String, String> = stage
            .inputs()
            .iter()
            .map(|s| Ok((s.name().to_string(), self.read_stamp(*s)?.context("input stamp vanished")?.fingerprint)))
            .collect::<Result<_>>()?;
        // An interrupted training resumes from its last checkpoint when config, code and
        // inputs are the same (and the stage is not forced).
        let forced = opts.force.contains(&stage);
        let resumed = stage == Stage::Train && !forced && self.adopt_checkpoint(&tmp, &inputs)?;
        self.clean_leftovers(stage, &tmp)?;
        if !resumed && tmp.exists() {
            // A leftover of an earlier process that happened to have our pid.
            std::fs::remove_dir_all(&tmp)?;
        }
        let progress = !opts.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr());
        let summary = match self.pipeline.config(stage) {
            StageConfig::Collect(args) => {
                let r = collect::collect(&args, &tmp, &CollectOptions { progress, ..Default::default() })?;
                format!("{} episodes, {} frames, {:.0} frames/s", r.episodes, r.frames, r.frames_per_second())
            }
            StageConfig::Encode {} => {
                let r = crate::encode::encode(
                    &self.output_dir(Stage::Train),
                    &self.output_dir(Stage::CollectTrain),
                    &self.output_dir(Stage::CollectTest),
                    &tmp,
                )?;
                format!("{} frames, {:.0} frames/s", r.frames, r.frames as f64 / r.seconds.max(1e-9))
            }
            StageConfig::Probe(cfg) => {
                let r = crate::probe::probe(&self.output_dir(Stage::Encode), &tmp, &cfg)?;
                if !opts.quiet {
                    println!("{}", r.markdown);
                }
                let mean = |name: &str| {
                    r.results
                        .iter()
                        .find(|x| x.encoder == name)
                        .map_or(f64::NAN, |x| x.mse.iter().sum::<f64>() / x.mse.len() as f64)
                };
                format!(
                    "mean test MSE: trained {:.4}, random {:.4}, true state {:.4}",
                    mean("trained"),
                    mean("random"),
                    mean("true_state")
                )
            }
            StageConfig::Nfq(cfg) => {
                let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
                let r = crate::control::nfq(
                    &self.output_dir(Stage::Train),
                    &self.output_dir(Stage::Encode),
                    &tmp,
                    &cfg,
                    workers,
                    progress,
                )?;
                if !opts.quiet {
                    println!("{}", r.markdown);
                }
                r.summary.iter().map(|s| format!("{} {:.1}", s.source, s.final_mean)).collect::<Vec<_>>().join(", ")
                    + " (final greedy return)"
            }
            StageConfig::Viz(cfg) => {
                let inp = crate::viz::VizInputs {
                    experiment: &self.pipeline.experiment,
                    train: &self.output_dir(Stage::Train),
                    encoded: &self.output_dir(Stage::Encode),
                    test_data: &self.output_dir(Stage::CollectTest),
                    nfq: Some(&self.output_dir(Stage::Nfq)),
                    episode: cfg.episode,
                };
                let r = crate::viz::viz(&inp, &tmp)?;
                let ev: Vec<String> = r.explained.iter().map(|e| format!("{e:.2}")).collect();
                format!(
                    "{} points, {} training snapshots; PCA explained variance {}",
                    r.points,
                    r.snapshots,
                    ev.join(" / ")
                )
            }
            StageConfig::Train(cfg) => {
                let data = self.output_dir(Stage::CollectTrain);
                let opts = train::TrainOptions { resume: resumed, progress, inputs: inputs.clone() };
                let r = train::train(&data, &tmp, &cfg, &opts)?;
                format!(
                    "{} steps ({} in phase 1), validation loss {:.4}, {:.0} s{}",
                    r.steps,
                    r.phase1_steps,
                    r.final_val.unwrap_or(f64::NAN),
                    r.seconds,
                    if resumed { " (resumed)" } else { "" }
                )
            }
        };
        let (files, fingerprint) = fingerprint(&tmp, stage.fingerprint_skips())?;
        let out = self.output_dir(stage);
        if out.exists() {
            let old = self.dir.join(format!(".old-{}-{}", stage.name(), std::process::id()));
            std::fs::rename(&out, &old)?;
            std::fs::rename(&tmp, &out)?;
            std::fs::remove_dir_all(&old)?;
        } else {
            std::fs::rename(&tmp, &out)?;
        }
        let stamp = Stamp {
            stage: stage.name().into(),
            config: serde_json::to_value(self.pipeline.config(stage))?,
            inputs,
            code_hash: stage.code_hash().into(),
            pve_version: PVE_VERSION.into(),
            files,
            fingerprint,
            seconds: start.elapsed().as_secs_f64(),
            summary: summary.clone(),
        };
        std::fs::create_dir_all(stamp_path.parent().unwrap())?;
        let tmp_stamp = stamp_path.with_extension("json.tmp");
        std::fs::write(&tmp_stamp, serde_json::to_string_pretty(&stamp)? + "\n")?;
        File::open(&tmp_stamp)?.sync_all()?;
        std::fs::rename(&tmp_stamp, &stamp_path)?;
        Ok(summary)
    }

    /// Moves a leftover training directory whose checkpoint matches the current config to
    /// `tmp`; returns whether there is one to resume from.
    fn adopt_checkpoint(&self, tmp: &Path, inputs: &BTreeMap<String, String>) -> Result<bool> {
        let StageConfig::Train(cfg) = self.pipeline.config(Stage::Train) else { return Ok(false) };
        for entry in std::fs::read_dir(&self.dir)? {
            let path = entry?.path();
            let name = path.file_name().unwrap_or_default().to_string_lossy().into_owned();
            if name.starts_with(".tmp-train-")
                && train::checkpoint_matches(
                    &path.join(train::CHECKPOINT),
                    &cfg,
                    &self.output_dir(Stage::CollectTrain),
                    inputs,
                )
            {
                std::fs::rename(&path, tmp)?;
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Temporary and half-swapped directories left by an interrupted run of `stage`.
    fn clean_leftovers(&self, stage: Stage, keep: &Path) -> Result<()> {
        for entry in std::fs::read_dir(&self.dir)? {
            let entry = entry?;
            if entry.path() == keep {
                continue;
            }
            let name = entry.file_name().to_string_lossy().into_owned();
            for prefix in [".tmp-", ".old-"] {
                if let Some(rest) = name.strip_prefix(prefix) {
                    if rest.rsplit_once('-').map(|(s, _)| s) == Some(stage.name()) {
                        std::fs::remove_dir_all(entry.path())?;
                    }
                }
            }
        }
        Ok(())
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

fn ancestors(stage: Stage) -> Vec<Stage> {
    let mut out = Vec::new();
    for s in stage.inputs() {
        out.push(*s);
        out.extend(ancestors(*s));
    }
    out
}

/// Keys (dotted paths) whose values differ between two configs, with old -> new values.
fn changed_keys(stage: Stage, old: &serde_json::Value, new: &serde_json::Value) -> String {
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
            format!("{} {} -> {}", stage.key_path(k), show(a.get(k)), show(b.get(k)))
        })
        .collect();
    diffs.join(", ")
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
