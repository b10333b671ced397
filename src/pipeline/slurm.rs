//! `pve run FILE --executor slurm`: each stage run that would run becomes one `sbatch` job,
//! with `--dependency=afterok` on the jobs of its inputs. The job runs `pve run FILE --run ID`,
//! which executes that one run and writes its stamp last, so a failed or cancelled job leaves
//! nothing marked done (and `--kill-on-invalid-dep=yes` cancels what depended on it).
//!
//! Submissions are recorded in `<experiment>/.slurm/`: `<run>.job` (the job id), `<run>.sh`
//! (the script) and `<run>.<job>.out` (its output). `pve status` asks `squeue` about the
//! recorded jobs.
//!
//! Resources come from the pipeline's `[slurm]` section, per stage in `[slurm.<stage>]`:
//!
//! ```toml
//! [slurm]
//! cpus = 2                 # --cpus-per-task
//! mem = "8G"               # --mem
//! time = "01:00:00"        # --time
//! partition = "cpu"        # --partition
//! extra = ["--qos=low"]    # more sbatch arguments, as given
//! [slurm.train]
//! cpus = 8
//! time = "12:00:00"
//! [slurm.collect_train]
//! shards = 4               # collect in 4 jobs of whole episode files, then one that completes it
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail, ensure};
use serde::Deserialize;

/// sbatch settings of one stage (or the defaults of all).
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    pub cpus: Option<u32>,
    pub mem: Option<String>,
    pub time: Option<String>,
    pub partition: Option<String>,
    pub extra: Option<Vec<String>>,
    /// Collect stages only: the number of shard jobs.
    pub shards: Option<u32>,
}

impl Resources {
    /// `self` with `over`'s keys taking precedence.
    fn with(&self, over: &Resources) -> Resources {
        Resources {
            cpus: over.cpus.or(self.cpus),
            mem: over.mem.clone().or(self.mem.clone()),
            time: over.time.clone().or(self.time.clone()),
            partition: over.partition.clone().or(self.partition.clone()),
            extra: over.extra.clone().or(self.extra.clone()),
            shards: over.shards.or(self.shards),
        }
    }

    fn args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(c) = self.cpus {
            a.push(format!("--cpus-per-task={c}"));
        }
        if let Some(m) = &self.mem {
            a.push(format!("--mem={m}"));
        }
        if let Some(t) = &self.time {
            a.push(format!("--time={t}"));
        }
        if let Some(p) = &self.partition {
            a.push(format!("--partition={p}"));
        }
        a.extend(self.extra.clone().unwrap_or_default());
        a
    }
}

/// The `[slurm]` section: defaults, and per stage (by name) what differs.
#[derive(Clone, Debug, Default)]
pub struct SlurmSection {
    pub defaults: Resources,
    pub stages: BTreeMap<String, Resources>,
}

impl SlurmSection {
    /// Reads `[slurm]` from a pipeline's table (absent: no settings); `stages` are the
    /// pipeline's stage names, which per-stage tables must be.
    pub fn parse(table: &toml::Table, stages: &[&str]) -> Result<SlurmSection> {
        let Some(section) = table.get("slurm") else {
            return Ok(SlurmSection::default());
        };
        let section = section.as_table().context("`slurm`: expected a table")?;
        let mut defaults = toml::Table::new();
        let mut per_stage = BTreeMap::new();
        for (k, v) in section {
            match v {
                toml::Value::Table(t) => {
                    ensure!(
                        stages.contains(&k.as_str()),
                        "[slurm.{k}]: no stage '{k}' in this pipeline; expected one of {}",
                        stages.join(", ")
                    );
                    let r: Resources = t.clone().try_into().with_context(|| format!("in [slurm.{k}]"))?;
                    ensure!(
                        r.shards.is_none() || k.starts_with("collect_"),
                        "slurm.{k}.shards: only collect stages shard"
                    );
                    per_stage.insert(k.clone(), r);
                }
                other => {
                    defaults.insert(k.clone(), other.clone());
                }
            }
        }
        let defaults: Resources = defaults.try_into().context("in [slurm]")?;
        ensure!(defaults.shards.is_none(), "slurm.shards: set it per collect stage, e.g. [slurm.collect_train]");
        for (k, r) in
            std::iter::once(("slurm".to_string(), &defaults)).chain(per_stage.iter().map(|(k, r)| (k.clone(), r)))
        {
            ensure!(r.cpus != Some(0), "{k}.cpus = 0: expected 1 or more");
            ensure!(r.shards != Some(0), "{k}.shards = 0: expected 1 or more");
        }
        Ok(SlurmSection { defaults, stages: per_stage })
    }

    pub fn of(&self, stage: &str) -> Resources {
        self.defaults.with(self.stages.get(stage).unwrap_or(&Resources::default()))
    }
}

/// A job's name: the experiment and the run, so that `squeue` tells them apart.
pub fn job_name(experiment: &str, run: &str) -> String {
    format!("pve:{experiment}:{run}")
}

/// Where submissions are recorded.
pub fn records(experiment_dir: &Path) -> PathBuf {
    experiment_dir.join(".slurm")
}

/// Submits `script` (written to `<records>/<file>.sh`) and returns the job id. `after` are the
/// jobs it waits for (afterok).
pub fn submit(
    experiment_dir: &Path,
    name: &str,
    file: &str,
    script: &str,
    after: &[String],
    resources: &Resources,
) -> Result<String> {
    let dir = records(experiment_dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join(format!("{file}.sh"));
    std::fs::write(&path, script).with_context(|| format!("cannot write {}", path.display()))?;
    let mut cmd = Command::new("sbatch");
    cmd.arg("--parsable")
        .arg(format!("--job-name={name}"))
        .arg(format!("--output={}", dir.join(format!("{file}.%j.out")).display()))
        .arg("--kill-on-invalid-dep=yes");
    if !after.is_empty() {
        cmd.arg(format!("--dependency=afterok:{}", after.join(":")));
    }
    cmd.args(resources.args()).arg(&path);
    let out = cmd.output().context("cannot run sbatch (is Slurm installed and on PATH?)")?;
    if !out.status.success() {
        bail!("sbatch failed for {name} ({}): {}", out.status, String::from_utf8_lossy(&out.stderr).trim());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.trim().split(';').next().unwrap_or_default().to_string();
    ensure!(!id.is_empty() && id.chars().all(|c| c.is_ascii_digit()), "sbatch printed no job id: '{}'", text.trim());
    Ok(id)
}

/// The shell script of a job: the pve binary on the pipeline file and run.
pub fn script(args: &[String]) -> String {
    let quoted: Vec<String> = args.iter().map(|a| format!("'{}'", a.replace('\'', "'\\''"))).collect();
    format!("#!/bin/sh\n# Written by pve run --executor slurm.\nexec {}\n", quoted.join(" "))
}

/// A job as `squeue` shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: String,
    /// PENDING, RUNNING, COMPLETED, FAILED, CANCELLED, ...
    pub state: String,
    pub reason: String,
}

impl Job {
    /// Still to finish: queued or running.
    pub fn active(&self) -> bool {
        matches!(self.state.as_str(), "PENDING" | "RUNNING" | "CONFIGURING" | "COMPLETING" | "SUSPENDED" | "REQUEUED")
    }
}

/// The job recorded for each run (by run id), with what `squeue` knows of it (None when it
/// no longer lists the job). Empty when nothing was ever submitted.
pub fn recorded_jobs(experiment_dir: &Path) -> Result<BTreeMap<String, (String, Option<Job>)>> {
    let dir = records(experiment_dir);
    let mut ids: BTreeMap<String, String> = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(BTreeMap::new());
    };
    for e in entries {
        let path = e?.path();
        if path.extension().is_some_and(|x| x == "job") {
            let run = path.file_stem().unwrap_or_default().to_string_lossy().into_owned();
            ids.insert(run, std::fs::read_to_string(&path)?.trim().to_string());
        }
    }
    if ids.is_empty() {
        return Ok(BTreeMap::new());
    }
    let jobs = squeue()?;
    Ok(ids.into_iter().map(|(run, id)| (run, (id.clone(), jobs.get(&id).cloned()))).collect())
}

/// Every job of this user that `squeue` still lists (finished ones for a few minutes).
fn squeue() -> Result<BTreeMap<String, Job>> {
    let out = Command::new("squeue")
        .args(["--me", "-h", "-t", "all", "-o", "%i|%T|%r"])
        .output()
        .context("cannot run squeue (is Slurm installed and on PATH?)")?;
    ensure!(out.status.success(), "squeue failed ({}): {}", out.status, String::from_utf8_lossy(&out.stderr).trim());
    let mut jobs = BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let f: Vec<&str> = line.split('|').collect();
        if let [id, state, reason] = f[..] {
            jobs.insert(id.to_string(), Job { id: id.into(), state: state.into(), reason: reason.into() });
        }
    }
    Ok(jobs)
}

/// Records the job submitted for a run.
pub fn record(experiment_dir: &Path, run: &str, id: &str) -> Result<()> {
    let path = records(experiment_dir).join(format!("{run}.job"));
    crate::io::atomic::write_atomically(&path, |tmp| Ok(std::fs::write(tmp, format!("{id}\n"))?))
}
