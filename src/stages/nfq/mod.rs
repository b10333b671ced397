//! `pve nfq`: the paper's reinforcement-learning test of a representation. The MuJoCo task runs
//! online; each observation is rendered and encoded by the PVE (state = [s_p; s_v], with
//! s_v = alpha (s_p(t) - s_p(t-1)) from the current and the previous control step's frames),
//! and NFQ ([`crate::stages::nfq::algorithm`]) learns to control the task from those states. The same code and
//! seeds run three state sources: the trained PVE, the untrained PVE (the paper's baseline,
//! the initialisation training started from) and the true simulator state (an upper bound),
//! and two more on request: `two_frames`, the true positions at the two frames a PVE state
//! is made of, the best any two-frame encoder can see (the probe's two-frame floor), and
//! `two_frames_angle`, the same with each angle's change as the angle turned (one value)
//! instead of the change of its cos and sin.
//!
//! Every state dimension is standardised with the mean and std of that source's states over
//! the training split (the encode stage's tables), so the Q-network sees comparable scales
//! whatever the encoder's. An episode's first velocity state is 0: it starts at rest.
//! With `cross_products`, a state of positions and velocities also holds their pairwise cross
//! products; with `previous_action`, each state also ends with the action held over the
//! decision before.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device};
use sha2::{Digest, Sha256};

use crate::data::sim::Simulator;
use crate::data::task::Task;
use crate::model::encoder::{Encoder, EncoderShape};
use crate::stage::{Ctx, PipelineFile, Stage, Summary};
use crate::stages::encode;
use algorithm::NfqConfig;
use curves::{plot_curves, report_markdown, summarise, write_curves, write_epochs, write_optimal};
use optimal::Reference;
use polars::prelude::{Column, DataFrame, PolarsResult, col, lit};
use serde::Deserialize;

pub mod algorithm;
pub mod curves;
pub mod env;
pub mod optimal;
pub mod trials;

pub use curves::{CURVES, CURVES_PNG, CurveRow, EPOCHS, OPTIMAL, QNETS, SUMMARY, SourceSummary, read_curves};
pub use env::{TaskEnv, View};

/// The divisors of NFQ's inputs: each dimension's own std ("per_dimension"), or one for all
/// ("shared": the root mean square of the dimensions' stds), which keeps the metric the
/// encoder's alpha gives positions and velocities and does not blow up its near-constant
/// features.
fn scale(std: Vec<f32>, scaling: &str) -> Vec<f32> {
    if scaling != "shared" {
        return std;
    }
    let rms = (std.iter().map(|s| (*s as f64).powi(2)).sum::<f64>() / std.len().max(1) as f64).sqrt();
    vec![rms as f32; std.len()]
}

/// The states of a source over the training split, from the encode stage's tables.
/// Checks that the table was encoded from this model (by its sha256) with k-dimensional states.
fn source_stats(
    encode_dir: &Path,
    source: &str,
    task: Task,
    model_sha256: &str,
    k: usize,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let table = if source == "random" { "random_train.parquet" } else { "trained_train.parquet" };
    let path = encode_dir.join(table);
    let meta = encode::read_metadata(&path)?;
    ensure!(
        meta["model_sha256"].as_str() == Some(model_sha256),
        "{} was encoded from another model (model_sha256 {}), not this one ({model_sha256}): rerun pve encode",
        path.display(),
        meta["model_sha256"]
    );
    // The states over every frame with a velocity (an episode's first has none; `two_frames`
    // too); the true state over every frame.
    let targets: Vec<String> = task.target_names().iter().map(|n| n.to_string()).collect();
    let selected = if source == "two_frames" {
        let (df, states) = crate::data::two_frames::table(&path, &targets, task.position_targets())?;
        df.select(states)?
    } else if source == "two_frames_angle" {
        two_frames_angle_table(&path, task)?
    } else {
        let mut lf = crate::io::frame::scan(&path)?;
        let names = crate::io::frame::column_names(&mut lf)?;
        let columns: Vec<String> = if source == "true_state" {
            for n in &targets {
                ensure!(names.contains(n), "{}: column '{n}' missing (a target of {task})", path.display());
            }
            targets
        } else {
            let dim = encode::state_dim(&path, &names)?;
            ensure!(dim == k, "{}: states have {dim} dimensions, the model {k}", path.display());
            lf = lf.filter(col("step").gt(lit(0u32)));
            ["p", "v"].iter().flat_map(|x| (0..k).map(move |d| format!("{x}_{d}"))).collect()
        };
        lf.select(columns.iter().map(|c| col(c.as_str())).collect::<Vec<_>>())
            .collect()
            .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?
    };
    let (mean, std) = crate::stats::column_mean_std(&selected).with_context(|| format!("{}", path.display()))?;
    Ok((mean.iter().map(|&m| m as f32).collect(), std.iter().map(|&s| s.max(1e-6) as f32).collect()))
}

/// The `two_frames_angle` states over the training split: the two-frame table's positions
/// and, from them and their change, [`env::angle_changes`].
fn two_frames_angle_table(path: &Path, task: Task) -> Result<DataFrame> {
    let targets: Vec<String> = task.target_names().iter().map(|n| n.to_string()).collect();
    let positions = &task.target_names()[..task.position_targets()];
    let (df, _) = crate::data::two_frames::table(path, &targets, positions.len())?;
    let read = |suffix: &str| -> Result<Vec<Vec<f64>>> {
        positions.iter().map(|p| crate::io::frame::floats(&df, &format!("{p}{suffix}"))).collect()
    };
    let (now, change) = (read("")?, read("_change")?);
    let mut columns: Vec<Vec<f32>> = vec![Vec::with_capacity(df.height()); env::changes(positions).len()];
    for r in 0..df.height() {
        let p: Vec<f32> = now.iter().map(|c| c[r] as f32).collect();
        let before: Vec<f32> = now.iter().zip(&change).map(|(c, d)| (c[r] - d[r]) as f32).collect();
        for (column, v) in columns.iter_mut().zip(env::angle_changes(positions, &p, &before)) {
            column.push(v);
        }
    }
    let mut out: Vec<Column> = positions.iter().map(|p| df.column(p).cloned()).collect::<PolarsResult<_>>()?;
    for ((name, ..), values) in env::changes(positions).into_iter().zip(columns) {
        out.push(Column::new(name.into(), values));
    }
    Ok(DataFrame::new_infer_height(out)?)
}

pub struct NfqReport {
    pub rows: Vec<CurveRow>,
    pub summary: Vec<SourceSummary>,
    pub markdown: String,
    pub seconds: f64,
    /// Trials taken from an interrupted run's work directory instead of run again.
    pub resumed: usize,
}

/// The samples per pixel of the collect a training read (`collect.supersample`; absent: 1),
/// so that NFQ renders the frames its encoder was trained on.
pub fn collect_supersample(record: &serde_json::Value) -> Result<usize> {
    match &record["data_collect"]["supersample"] {
        serde_json::Value::Null => Ok(1),
        v => {
            let k = v.as_u64().with_context(|| format!("expected a whole number of samples, found {v}"))?;
            crate::data::sim::check_supersample(1, k as usize)?;
            Ok(k as usize)
        }
    }
}

/// `pve nfq`: runs every (source, trial) on `workers` threads, each with its own renderer,
/// and writes curves.parquet, curves.png, summary.md and q_networks.safetensors into `out`.
/// Each finished trial is kept in `out`/trials until then ([`trials`]), and a trial found
/// there from an interrupted run on the same settings, inputs and code is not run again.
/// `after_trial(source, trial)` is called once each trial that ran is kept; an error from it
/// stops the run as a failing trial does (the kept trials stay).
pub fn nfq(
    model_dir: &Path,
    encode_dir: &Path,
    out: &Path,
    cfg: &NfqConfig,
    workers: usize,
    progress: bool,
    after_trial: &(dyn Fn(&str, usize) -> Result<()> + Sync),
) -> Result<NfqReport> {
    let start = Instant::now();
    let model_path = model_dir.join(crate::stages::train::outputs::MODEL);
    let (trained, meta) = Encoder::load(&model_path, &Device::Cpu)?;
    let bad = |k: &str| format!("{}: metadata '{k}' missing or malformed", model_path.display());
    let get = |k: &str| meta.get(k).with_context(|| bad(k));
    let alpha: f64 = get("alpha")?.parse().with_context(|| bad("alpha"))?;
    let seed: u64 = get("seed")?.parse().with_context(|| bad("seed"))?;
    let task: Task = get("task")?.parse().with_context(|| bad("task"))?;
    let record: serde_json::Value = serde_json::from_str(get("record")?).with_context(|| bad("record"))?;
    let camera = record["data_collect"]["camera"].as_str().with_context(|| bad("record.data_collect.camera"))?;
    let camera = task.camera(camera).with_context(|| bad("record.data_collect.camera"))?.to_string();
    let supersample = collect_supersample(&record).with_context(|| bad("record.data_collect.supersample"))?;
    let random = Encoder::new(EncoderShape { ..trained.shape }, seed, DType::F32, &Device::Cpu)?;
    let cfg = cfg.clone().resolve(task);
    cfg.validate()?;
    let model_hash = format!("{:x}", Sha256::digest(std::fs::read(&model_path)?));
    let mut stats = HashMap::new();
    for s in &cfg.sources {
        let (mean, std) = source_stats(encode_dir, s, task, &model_hash, trained.shape.state_dim)?;
        stats.insert(s.clone(), (mean, scale(std, &cfg.input_scaling)));
    }
    // What a trial's result depends on besides its source, that source's standardisation and
    // its seed: the trial count, the other sources, the base seed and the optimal reference's
    // search do not change it.
    let mut settings = serde_json::to_value(&cfg)?;
    for k in ["seed", "trials", "sources", "optimal_width", "optimal_cell"] {
        settings.as_object_mut().expect("a config is a table").remove(k);
    }
    let identity = serde_json::json!({
        "settings": settings,
        "model_sha256": model_hash,
        "camera": camera,
        "supersample": supersample,
        "code": crate::pipeline::code_hash::of(module_path!()),
        "versions": crate::versions(),
    });
    let resumed = AtomicUsize::new(0);
    let jobs: Vec<(String, usize)> =
        cfg.sources.iter().flat_map(|s| (0..cfg.trials).map(move |t| (s.clone(), t))).collect();
    let bar = if progress {
        let b = indicatif::ProgressBar::new((jobs.len() * cfg.epochs) as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{spinner} nfq [{bar:30}] {pos}/{len} epochs eta {eta}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let next = AtomicUsize::new(0);
    let (decisions, repeat) = cfg.decisions(task);
    let width = cfg.optimal_width.unwrap_or(task.optimal_width());
    type Trials = Vec<(usize, trials::Trial)>;
    let (reference, results): (Result<Option<Reference>>, Vec<Result<Trials>>) = std::thread::scope(|scope| {
        // The optimal reference searches beside the trials (one core's work for seconds).
        let reference = scope.spawn(|| -> Result<Option<Reference>> {
            if width == 0 {
                return Ok(None);
            }
            let mut r = optimal::beam_search(task, decisions, repeat, width, cfg.optimal_cell)?;
            // The return NFQ's own episode would see: the sequence replayed without restarts.
            r.ret = optimal::replay(task, repeat, &r.actions)?;
            Ok(Some(r))
        });
        let handles: Vec<_> = (0..workers.clamp(1, jobs.len()))
            .map(|_| {
                scope.spawn(|| -> Result<Trials> {
                    let mut sim = Simulator::with_camera(task, &camera, trained.shape.image_size, supersample)?;
                    let mut done = Vec::new();
                    loop {
                        let j = next.fetch_add(1, Ordering::Relaxed);
                        let Some((source, trial)) = jobs.get(j) else { return Ok(done) };
                        let seed = cfg.seed + *trial as u64;
                        let (file, key) =
                            (trials::path(out, source, seed), trials::key(&identity, source, &stats[source], seed));
                        if let Some(kept) = trials::load(&file, &key, cfg.epochs) {
                            bar.inc(cfg.epochs as u64);
                            resumed.fetch_add(1, Ordering::Relaxed);
                            done.push((j, kept));
                            continue;
                        }
                        let view = match source.as_str() {
                            "trained" => View::Encoder { enc: &trained, alpha },
                            "random" => View::Encoder { enc: &random, alpha },
                            "two_frames" => View::TwoFrames { angles: false },
                            "two_frames_angle" => View::TwoFrames { angles: true },
                            _ => View::TrueState,
                        };
                        let mut env = TaskEnv::new(&mut sim, view, &cfg, stats[source].clone());
                        let finished = algorithm::run_trial(&mut env, &cfg, seed, &mut |_| bar.inc(1))
                            .and_then(|(q, r)| Ok((q.tensors()?, r)))
                            .and_then(|t| trials::save(&file, &key, &t).map(|_| t))
                            .and_then(|t| after_trial(source, *trial).map(|_| t));
                        match finished {
                            Ok(t) => done.push((j, t)),
                            Err(e) => {
                                next.store(jobs.len(), Ordering::Relaxed); // the other workers stop too
                                return Err(e.context(format!("nfq trial {trial} on {source} states")));
                            }
                        }
                    }
                })
            })
            .collect();
        let results = handles.into_iter().map(|h| h.join().expect("nfq worker panicked")).collect();
        (reference.join().expect("optimal reference search panicked"), results)
    });
    let reference = reference?;
    bar.finish_and_clear();
    let mut by_job: Vec<Option<trials::Trial>> = (0..jobs.len()).map(|_| None).collect();
    for r in results {
        for (j, t) in r? {
            by_job[j] = Some(t);
        }
    }
    let mut rows = Vec::new();
    let mut qnets = HashMap::new();
    for ((source, trial), done) in jobs.iter().zip(by_job) {
        let (tensors, res) = done.context("an nfq job did not run")?;
        for (name, t) in tensors {
            qnets.insert(format!("{source}/trial{trial}/{name}"), t);
        }
        rows.extend(res.into_iter().map(|result| CurveRow { source: source.clone(), trial: *trial, result }));
    }
    let summary = summarise(&rows, &cfg, reference.as_ref().map(|r| r.ret));
    let markdown = report_markdown(task, &camera, &cfg, &summary, reference.as_ref());
    let metadata = serde_json::json!({
        "format": "pve-nfq/1",
        "task": task,
        "camera": camera,
        "model_sha256": model_hash,
        "alpha": alpha,
        "config": cfg,
        "q_network": "x W + b per layer, sigmoid hidden layers, one output per action; Q = output x scale",
        "actions": task.discrete_actions(),
        "versions": crate::versions(),
    })
    .to_string();
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    write_curves(&out.join(CURVES), &rows, &[("pve".into(), metadata.clone())])?;
    write_epochs(&out.join(EPOCHS), &rows, &cfg, &[("pve".into(), metadata.clone())])?;
    if let Some(r) = &reference {
        write_optimal(&out.join(OPTIMAL), task, &camera, r, repeat, &[("pve".into(), metadata.clone())])?;
    }
    let mut qmeta = HashMap::from([("pve".to_string(), metadata)]);
    qmeta.insert("scale".into(), (decisions * repeat).to_string());
    crate::io::safetensors::save_safetensors(&out.join(QNETS), &qnets, qmeta)?;
    let title = format!("NFQ on {task} ({camera} camera)");
    plot_curves(&out.join(CURVES_PNG), &title, &rows, &cfg, reference.as_ref().map(|r| r.ret))?;
    crate::io::atomic::write_bytes(&out.join(SUMMARY), &markdown)?;
    let kept = out.join(trials::TRIALS);
    if kept.exists() {
        std::fs::remove_dir_all(&kept).with_context(|| format!("cannot remove {}", kept.display()))?;
    }
    let resumed = resumed.into_inner();
    Ok(NfqReport { rows, summary, markdown, seconds: start.elapsed().as_secs_f64(), resumed })
}

// ---------------------------------------------------------------------------------------
// The stage

/// The pipeline sections nfq reads (`[collect]` for the task its defaults follow).
pub const SECTIONS: &[&str] = &["nfq"];

/// `nfq`: the model (`train`) and the state tables (`encode`, for the standardisation) in,
/// learning curves and Q-networks out.
pub struct Nfq {
    pub cfg: NfqConfig,
}

#[derive(Deserialize)]
struct Sections {
    #[serde(default)]
    nfq: NfqConfig,
    collect: Option<crate::data::task::TaskOnly>,
}

/// No stage for an imported dataset: NFQ controls a simulated task.
pub fn from_pipeline(file: &PipelineFile) -> Result<Vec<Box<dyn Stage>>> {
    let s = file.sections::<Sections>()?;
    let Some(collect) = s.collect else {
        anyhow::ensure!(
            !file.has("nfq"),
            "[nfq] needs a simulated task ([collect]): an imported dataset has no simulator to control"
        );
        return Ok(vec![]);
    };
    let cfg = s.nfq.resolve(collect.task);
    cfg.validate().context("invalid [nfq] settings")?;
    Ok(vec![Box::new(Nfq { cfg })])
}

impl Stage for Nfq {
    fn name(&self) -> &str {
        "nfq"
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["train", "encode"]
    }
    fn config(&self) -> serde_json::Value {
        serde_json::to_value(&self.cfg).expect("nfq config serialises")
    }
    fn code_hash(&self) -> &'static str {
        crate::pipeline::code_hash::of(module_path!())
    }
    /// Curves and summary carry wall times; the Q-networks determine every return in them.
    fn fingerprint_skips(&self) -> &'static [&'static str] {
        &[CURVES, SUMMARY, CURVES_PNG]
    }
    /// An interrupted run's finished trials are kept in its work directory.
    fn can_resume(&self, ctx: &Ctx) -> bool {
        ctx.out.join(trials::TRIALS).is_dir()
    }
    fn run(&self, ctx: &Ctx) -> Result<Summary> {
        // A continued work directory keeps only its trials: whatever else an interrupted run
        // left (an output written before it stopped, a temporary file) must not reach `out`.
        for entry in std::fs::read_dir(&ctx.out).with_context(|| format!("cannot read {}", ctx.out.display()))? {
            let path = entry?.path();
            if path.file_name() != Some(std::ffi::OsStr::new(trials::TRIALS)) {
                let removed = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
                removed.with_context(|| format!("cannot remove {}", path.display()))?;
            }
        }
        let (train, encode) = (ctx.input("train")?, ctx.input("encode")?);
        let r = nfq(train, encode, &ctx.out, &self.cfg, ctx.workers, ctx.progress, &|_, _| Ok(()))?;
        let resumed = match r.resumed {
            0 => String::new(),
            1 => ", 1 trial resumed".into(),
            n => format!(", {n} trials resumed"),
        };
        let line = r.summary.iter().map(|s| format!("{} {:.1}", s.source, s.final_mean)).collect::<Vec<_>>().join(", ")
            + " (final greedy return"
            + &resumed
            + ")";
        Ok(Summary { line, report: Some(r.markdown) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_scaling_keeps_the_ratios_of_the_dimensions() {
        assert_eq!(scale(vec![1.0, 3.0], "per_dimension"), [1.0, 3.0]);
        let s = scale(vec![1.0, 7.0], "shared");
        assert_eq!(s, [5.0, 5.0], "the RMS of 1 and 7 is 5");
    }
}
