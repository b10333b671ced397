//! `pve collect`: random-start, random-policy episodes of a task, rendered and written as MCAP.
//!
//! Episode `e` depends only on (arguments, e), files hold fixed runs of episode ids, and a
//! shard is a run of whole files, so any shard, worker count or machine gives the same bytes.

use std::collections::BTreeMap;
use std::path::Path;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Deserialize;

use crate::data::dataset::{self, CollectArgs, DATASET_JSON, DatasetInfo, MANIFEST, ManifestRow, episode_file_name};
use crate::data::episode::Episode;
use crate::data::mcap_file::{self, FileInfo};
use crate::data::sim::{self, Simulator};
use crate::data::task::Task;
use crate::pipeline::data_stages::DataStages;
use crate::stage::{Ctx, PipelineFile, Stage, Summary};

/// `K/N`: the K-th (0-based) of N contiguous, near-equal runs of files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    pub fn files(&self, num_files: u32) -> std::ops::Range<u32> {
        let (k, n, f) = (self.index as u64, self.count as u64, num_files as u64);
        (k * f / n) as u32..((k + 1) * f / n) as u32
    }
    fn part_name(&self) -> String {
        format!("manifest-part-{:05}-of-{:05}.parquet", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Shard> {
        let bad = || anyhow::anyhow!("shard '{s}': expected K/N with 0 <= K < N, e.g. 0/4");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (u32, u32) = (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        ensure!(count >= 1 && index < count, bad());
        Ok(Shard { index, count })
    }
}

pub struct CollectOptions {
    pub workers: usize,
    pub shard: Option<Shard>,
    pub progress: bool,
}

impl Default for CollectOptions {
    fn default() -> Self {
        CollectOptions { workers: crate::stage::default_workers(), shard: None, progress: false }
    }
}

#[derive(Debug)]
pub struct CollectReport {
    pub files: usize,
    pub episodes: usize,
    pub frames: usize,
    pub seconds: f64,
    /// True when this run wrote `manifest.parquet` (the dataset is complete).
    pub complete: bool,
}

impl CollectReport {
    pub fn frames_per_second(&self) -> f64 {
        self.frames as f64 / self.seconds.max(1e-9)
    }
}

pub fn collect(args: &CollectArgs, out: &Path, opts: &CollectOptions) -> Result<CollectReport> {
    args.validate()?;
    ensure!(opts.workers >= 1, "workers must be at least 1");
    let start = Instant::now();
    let info = DatasetInfo::collected(args.clone(), sim::mujoco_version().into());
    let shard = opts.shard.unwrap_or(Shard { index: 0, count: 1 });
    prepare_out_dir(out, &info, opts.shard)?;
    // The physics timestep recorded in every file's metadata (one model compile per collect).
    let timestep = Simulator::headless(args.task)?.timestep();

    let files: Vec<u32> = shard.files(args.num_files()).collect();
    let work: Vec<u32> = files.iter().flat_map(|&f| args.file_episodes(f)).collect();
    let bar = progress_bar(opts.progress, work.len() as u64 * args.steps as u64);

    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let workers = opts.workers.min(work.len().max(1));
    let (tx, rx) = mpsc::sync_channel::<Result<Episode>>(4 * workers);
    let mut written = 0;
    std::thread::scope(|s| -> Result<()> {
        for _ in 0..workers {
            let tx = tx.clone();
            let (next, abort, work) = (&next, &abort, &work);
            s.spawn(move || {
                let run = || -> Result<()> {
                    let mut sim = args.simulator()?;
                    while !abort.load(Ordering::Relaxed) {
                        let Some(&id) = work.get(next.fetch_add(1, Ordering::Relaxed)) else {
                            break;
                        };
                        let ep = args.record(&mut sim, id)?;
                        if tx.send(Ok(ep)).is_err() {
                            break;
                        }
                    }
                    Ok(())
                };
                if let Err(e) = run() {
                    abort.store(true, Ordering::Relaxed);
                    let _ = tx.send(Err(e));
                }
            });
        }
        drop(tx);
        // Gather episodes per file; write a file as soon as all its episodes are in.
        let mut pending: BTreeMap<u32, Vec<Episode>> = BTreeMap::new();
        for ep in rx {
            let ep = match ep {
                Ok(ep) => ep,
                Err(e) => {
                    abort.store(true, Ordering::Relaxed);
                    return Err(e);
                }
            };
            bar.inc(args.steps as u64);
            let f = ep.id / args.episodes_per_file;
            let eps = pending.entry(f).or_default();
            eps.push(ep);
            if eps.len() == args.file_episodes(f).len() {
                let mut eps = pending.remove(&f).unwrap();
                eps.sort_by_key(|e| e.id);
                let res = write_file(out, args, f, &eps, &info, timestep);
                if res.is_err() {
                    abort.store(true, Ordering::Relaxed);
                }
                res?;
                written += 1;
            }
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    ensure!(written == files.len(), "internal error: wrote {written} of {} files", files.len());

    let rows: Vec<ManifestRow> = work
        .iter()
        .map(|&id| ManifestRow {
            episode: id,
            file: episode_file_name(id / args.episodes_per_file),
            steps: args.steps,
            seed: args.seed,
            task: args.task.name().into(),
            camera: args.camera.clone(),
            size: args.size,
        })
        .collect();
    let complete = match opts.shard {
        None => {
            dataset::write_manifest(&out.join(MANIFEST), &rows, &info)?;
            true
        }
        Some(shard) => {
            dataset::write_manifest(&out.join(shard.part_name()), &rows, &info)?;
            merge_parts(out, shard.count, &info)?
        }
    };
    Ok(CollectReport {
        files: files.len(),
        episodes: work.len(),
        frames: work.len() * args.steps as usize,
        seconds: start.elapsed().as_secs_f64(),
        complete,
    })
}

fn write_file(
    out: &Path,
    args: &CollectArgs,
    f: u32,
    eps: &[Episode],
    info: &DatasetInfo,
    timestep: f64,
) -> Result<()> {
    let range = args.file_episodes(f);
    let nq = eps.first().map_or(0, |e| e.nq);
    let nv = eps.first().map_or(0, |e| e.nv);
    let file_info = FileInfo {
        task: args.task.into(),
        camera: args.camera.clone(),
        size: args.size as usize,
        steps: args.steps as usize,
        collect: serde_json::to_string(args)?,
        seed: args.seed,
        file_index: f,
        first_episode: range.start,
        episodes_in_file: range.len() as u32,
        nq,
        nv,
        action_bounds: args.task.action_bounds(),
        physics_timestep: timestep,
        substeps: args.task.substeps(),
        pve_version: info.pve_version.clone(),
        mujoco_version: info.mujoco_version.clone(),
    };
    mcap_file::write(&out.join(episode_file_name(f)), &file_info, eps)
}

/// Creates `out` (or checks it), and records `dataset.json`. An unsharded collect wants an
/// empty directory; a shard may join a directory that holds other shards of the same dataset.
fn prepare_out_dir(out: &Path, info: &DatasetInfo, shard: Option<Shard>) -> Result<()> {
    if out.exists() && !out.is_dir() {
        bail!("output {} exists and is not a directory", out.display());
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create output directory {}", out.display()))?;
    let entries: Vec<String> = std::fs::read_dir(out)
        .with_context(|| format!("cannot list output directory {}", out.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    match shard {
        None => ensure!(
            entries.is_empty(),
            "output directory {} is not empty ({} entries, e.g. '{}'): remove it or choose another --out",
            out.display(),
            entries.len(),
            entries[0]
        ),
        Some(shard) => {
            if entries.iter().any(|e| e == DATASET_JSON) {
                let existing = dataset::read_dataset_info(out)?;
                ensure!(
                    existing == *info,
                    "output directory {} holds another dataset ({DATASET_JSON} differs): shards of one \
                     dataset need the same arguments and pve version",
                    out.display()
                );
            }
            ensure!(
                !entries.contains(&shard.part_name()),
                "shard {}/{} is already collected in {}",
                shard.index,
                shard.count,
                out.display()
            );
        }
    }
    let path = out.join(DATASET_JSON);
    let tmp = crate::io::atomic::temp_path(&path);
    std::fs::write(&tmp, serde_json::to_string_pretty(info)? + "\n")
        .with_context(|| format!("cannot write to output directory {}", out.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// When every shard's part manifest is present, writes the dataset's `manifest.parquet`.
/// Two shards finishing together both write the same bytes; the rename keeps it whole.
fn merge_parts(out: &Path, count: u32, info: &DatasetInfo) -> Result<bool> {
    let mut rows = Vec::new();
    for k in 0..count {
        let part = out.join(Shard { index: k, count }.part_name());
        if !part.exists() {
            return Ok(false);
        }
        rows.extend(dataset::read_manifest(&part)?);
    }
    rows.sort_by_key(|r| r.episode);
    dataset::write_manifest(&out.join(MANIFEST), &rows, info)?;
    Ok(true)
}

fn progress_bar(show: bool, frames: u64) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(frames);
    bar.set_style(
        ProgressStyle::with_template("{spinner} collect [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar
}

// ---------------------------------------------------------------------------------------
// The stage

/// The pipeline sections collect reads.
pub const SECTIONS: &[&str] = &["collect"];

/// `collect_train` / `collect_test` in a pipeline, `pve collect` on the command line: one
/// dataset (a split), or one shard of it.
pub struct Collect {
    name: &'static str,
    /// `train` or `test`: the `[collect.<split>]` section of its episodes and seed.
    split: &'static str,
    pub args: CollectArgs,
    pub shard: Option<Shard>,
}

impl Collect {
    pub fn new(args: CollectArgs, shard: Option<Shard>) -> Collect {
        Collect { name: "collect", split: "", args, shard }
    }
}

#[derive(Deserialize)]
struct Sections {
    collect: CollectSection,
}

/// The `[collect]` section: what both splits share, and `[collect.train]` / `[collect.test]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CollectSection {
    task: Task,
    camera: Option<String>,
    #[serde(default = "default_steps")]
    steps: u32,
    #[serde(default = "default_size")]
    size: u32,
    #[serde(default = "default_episodes_per_file")]
    episodes_per_file: u32,
    #[serde(default = "one")]
    action_hold: u32,
    #[serde(default = "one")]
    supersample: u32,
    train: SplitSection,
    test: SplitSection,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SplitSection {
    episodes: u32,
    seed: u64,
}

fn default_steps() -> u32 {
    20
}
fn default_size() -> u32 {
    64
}
fn default_episodes_per_file() -> u32 {
    100
}
/// `action_hold` and `supersample`: one control step, one sample per pixel.
fn one() -> u32 {
    1
}

/// The two splits of the pipeline's `[collect]` section.
pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    if DataStages::of(file)? != DataStages::Collect {
        return Ok(vec![]);
    }
    let c = file.sections::<Sections>()?.collect;
    let split = |s: &SplitSection, name: &'static str, split: &'static str| -> Result<Box<dyn Stage>> {
        let args = CollectArgs {
            task: c.task,
            camera: c.camera.clone().unwrap_or_else(|| c.task.default_camera().into()),
            episodes: s.episodes,
            steps: c.steps,
            size: c.size,
            seed: s.seed,
            episodes_per_file: c.episodes_per_file,
            action_hold: c.action_hold,
            supersample: c.supersample,
        };
        args.validate().with_context(|| format!("invalid [collect] / [collect.{split}] settings"))?;
        Ok(Box::new(Collect { name, split, args, shard: None }))
    };
    let stages = vec![split(&c.train, "collect_train", "train")?, split(&c.test, "collect_test", "test")?];
    ensure!(
        c.train.seed != c.test.seed,
        "collect.train.seed and collect.test.seed are both {}: the test split must be collected with its own seed",
        c.train.seed
    );
    Ok(stages)
}

impl Stage for Collect {
    fn name(&self) -> &str {
        self.name
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn config(&self) -> serde_json::Value {
        serde_json::to_value(&self.args).expect("collect args serialise")
    }
    fn key_path(&self, field: &str) -> String {
        match field {
            "episodes" | "seed" => format!("collect.{}.{field}", self.split),
            _ => format!("collect.{field}"),
        }
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    fn writes_in_place(&self) -> bool {
        self.shard.is_some()
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        let opts = CollectOptions { workers: ctx.workers, shard: self.shard, progress: ctx.progress };
        let r = collect(&self.args, &ctx.out, &opts)?;
        let a = &self.args;
        Ok(Summary::line(format!(
            "{} ({}): {} episodes, {} frames in {} files, {:.0} frames/s{}",
            a.task,
            a.camera,
            r.episodes,
            r.frames,
            r.files,
            r.frames_per_second(),
            if r.complete { "" } else { " (shard done; manifest waits for the other shards)" }
        )))
    }
}
