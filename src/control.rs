//! `pve nfq`: the paper's reinforcement-learning test of a representation. The MuJoCo task runs
//! online; each observation is rendered and encoded by the PVE (state = [s_p; s_v], with
//! s_v = alpha (s_p(t) - s_p(t-1)) from the current and the previous control step's frames),
//! and NFQ ([`crate::nfq`]) learns to control the task from those states. The same code and
//! seeds run three state sources: the trained PVE, the untrained PVE (the paper's baseline,
//! the initialisation training started from) and the true simulator state (an upper bound).
//!
//! Every state dimension is standardised with the mean and std of that source's states over
//! the training split (the encode stage's tables), so the Q-network sees comparable scales
//! whatever the encoder's. An episode's first velocity state is 0: it starts at rest.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use arrow_array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array};
use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};

use crate::encode;
use crate::encoder::{Encoder, EncoderShape};
use crate::nfq::{self, Env, EpochResult, NfqConfig, Outcome};
use crate::sim::Simulator;
use crate::task::Task;

pub const CURVES: &str = "curves.parquet";
pub const CURVES_PNG: &str = "curves.png";
pub const SUMMARY: &str = "summary.md";
pub const EPOCHS: &str = "epochs.parquet";
pub const QNETS: &str = "q_networks.safetensors";

/// How an environment turns the simulator's state into NFQ's input.
pub enum View<'a> {
    Encoder { enc: &'a Encoder, alpha: f64 },
    TrueState,
}

/// A task under control from one state source.
pub struct TaskEnv<'a> {
    pub sim: &'a mut Simulator,
    pub view: View<'a>,
    task: Task,
    actions: Vec<Vec<f64>>,
    repeat: usize,
    decisions: usize,
    mean: Vec<f32>,
    std: Vec<f32>,
    prev_sp: Vec<f32>,
    frames: Vec<u8>,
}

impl<'a> TaskEnv<'a> {
    /// `stats`: per-dimension mean and std of the source's states (standardisation).
    pub fn new(sim: &'a mut Simulator, view: View<'a>, cfg: &NfqConfig, stats: (Vec<f32>, Vec<f32>)) -> TaskEnv<'a> {
        let task = sim.task();
        let (decisions, repeat) = cfg.decisions(task);
        TaskEnv {
            sim,
            view,
            task,
            actions: task.discrete_actions(),
            repeat,
            decisions,
            mean: stats.0,
            std: stats.1,
            prev_sp: Vec::new(),
            frames: Vec::new(),
        }
    }

    /// Encodes the frames in `self.frames` (one or two) to position states.
    fn encode(&mut self) -> Result<Vec<f32>> {
        let View::Encoder { enc, .. } = self.view else { bail!("not an encoder view") };
        let s = enc.shape.image_size;
        let n = self.frames.len() / (s * s * 3);
        let px: Vec<f32> = self.frames.iter().map(|&p| p as f32 * (1.0 / 255.0)).collect();
        self.frames.clear();
        let x = Tensor::from_vec(px, (n, s, s, 3), &Device::Cpu)?;
        Ok(enc.forward(&x)?.detach().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
    }

    fn standardise(&self, mut s: Vec<f32>) -> Vec<f32> {
        for (i, v) in s.iter_mut().enumerate() {
            *v = (*v - self.mean[i]) / self.std[i];
        }
        s
    }
}

impl Env for TaskEnv<'_> {
    fn state_dim(&self) -> usize {
        self.mean.len()
    }
    fn n_actions(&self) -> usize {
        self.actions.len()
    }
    fn horizon(&self) -> usize {
        self.decisions
    }
    fn max_cost(&self) -> f64 {
        (self.decisions * self.repeat) as f64
    }

    fn reset(&mut self) -> Result<Vec<f32>> {
        let (qpos, qvel) = self.task.control_start();
        self.sim.reset(&qpos, &qvel);
        let state = match self.view {
            View::TrueState => self.task.targets(self.sim.qpos(), self.sim.qvel()).iter().map(|&v| v as f32).collect(),
            View::Encoder { .. } => {
                self.sim.render_into(&mut self.frames)?;
                let sp = self.encode()?;
                let k = sp.len();
                self.prev_sp = sp.clone();
                [sp, vec![0.0; k]].concat()
            }
        };
        Ok(self.standardise(state))
    }

    fn step(&mut self, action: usize) -> Result<Outcome> {
        let mut reward = 0.0;
        let render = matches!(self.view, View::Encoder { .. });
        for i in 0..self.repeat {
            self.sim.step(&self.actions[action]);
            reward += self.task.reward(self.sim.qpos(), self.sim.qvel());
            // Only the last two frames of the decision make its state.
            if render && i + 2 >= self.repeat {
                self.sim.render_into(&mut self.frames)?;
            }
        }
        let state = match self.view {
            View::TrueState => self.task.targets(self.sim.qpos(), self.sim.qvel()).iter().map(|&v| v as f32).collect(),
            View::Encoder { alpha, .. } => {
                let sp = self.encode()?;
                let k = sp.len() / if self.repeat >= 2 { 2 } else { 1 };
                let (prev, now) = if self.repeat >= 2 { sp.split_at(k) } else { (&self.prev_sp[..], &sp[..]) };
                let sv: Vec<f32> = now.iter().zip(prev).map(|(a, b)| (alpha * (a - b) as f64) as f32).collect();
                let now = now.to_vec();
                self.prev_sp = now.clone();
                [now, sv].concat()
            }
        };
        Ok(Outcome { state: self.standardise(state), reward, rescaled: reward - self.repeat as f64 })
    }
}

/// Mean and std (floored) of each column of row-major `rows` with `d` columns, skipping rows
/// with a NaN (the first velocity of every episode).
pub fn column_stats(rows: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let valid: Vec<&[f32]> = rows.chunks(d).filter(|r| r.iter().all(|v| v.is_finite())).collect();
    let n = valid.len().max(1) as f64;
    let mean: Vec<f64> = (0..d).map(|c| valid.iter().map(|r| r[c] as f64).sum::<f64>() / n).collect();
    let std: Vec<f64> =
        (0..d).map(|c| (valid.iter().map(|r| (r[c] as f64 - mean[c]).powi(2)).sum::<f64>() / n).sqrt()).collect();
    (mean.iter().map(|&m| m as f32).collect(), std.iter().map(|&s| s.max(1e-6) as f32).collect())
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
    let e = encode::read(&path)?;
    ensure!(e.k == k, "{}: states have {} dimensions, the model {k}", path.display(), e.k);
    if source == "true_state" {
        let names = task.target_names();
        let cols: Vec<&[f64]> = names
            .iter()
            .map(|n| e.column(n).with_context(|| format!("{}: column '{n}' missing", encode_dir.join(table).display())))
            .collect::<Result<_>>()?;
        let rows: Vec<f32> = (0..e.len()).flat_map(|i| cols.iter().map(move |c| c[i] as f32)).collect();
        return Ok(column_stats(&rows, names.len()));
    }
    let rows: Vec<f32> =
        (0..e.len()).flat_map(|i| [&e.p[i * e.k..(i + 1) * e.k], &e.v[i * e.k..(i + 1) * e.k]].concat()).collect();
    Ok(column_stats(&rows, 2 * e.k))
}

/// One row of `curves.parquet`.
#[derive(Clone, Debug)]
pub struct CurveRow {
    pub source: String,
    pub trial: usize,
    pub result: EpochResult,
}

pub struct NfqReport {
    pub rows: Vec<CurveRow>,
    pub summary: Vec<SourceSummary>,
    pub markdown: String,
    pub seconds: f64,
}

/// Per source: the mean curve's final level and when it got within 90% of the true state's.
#[derive(Clone, Debug)]
pub struct SourceSummary {
    pub source: String,
    /// Mean over trials of the return averaged over the last `FINAL_EPOCHS` epochs.
    pub final_mean: f64,
    pub final_stderr: f64,
    pub best_mean: f64,
    /// First epoch whose mean return reached 90% of the true-state final level.
    pub reaches_90: Option<usize>,
    pub seconds_per_epoch: f64,
    /// Share of the wall time spent fitting the Q-network.
    pub fit_share: f64,
}

/// Epochs averaged for a curve's final level.
pub const FINAL_EPOCHS: usize = 5;

/// `pve nfq`: runs every (source, trial) on `workers` threads, each with its own renderer,
/// and writes curves.parquet, curves.png, summary.md and q_networks.safetensors into `out`.
pub fn nfq(
    model_dir: &Path,
    encode_dir: &Path,
    out: &Path,
    cfg: &NfqConfig,
    workers: usize,
    progress: bool,
) -> Result<NfqReport> {
    let start = Instant::now();
    let model_path = model_dir.join(crate::train::MODEL);
    let (trained, meta) = Encoder::load(&model_path, &Device::Cpu)?;
    let bad = |k: &str| format!("{}: metadata '{k}' missing or malformed", model_path.display());
    let get = |k: &str| meta.get(k).with_context(|| bad(k));
    let alpha: f64 = get("alpha")?.parse().with_context(|| bad("alpha"))?;
    let seed: u64 = get("seed")?.parse().with_context(|| bad("seed"))?;
    let task: Task = get("task")?.parse().with_context(|| bad("task"))?;
    let record: serde_json::Value = serde_json::from_str(get("record")?).with_context(|| bad("record"))?;
    let camera = record["data_collect"]["camera"].as_str().with_context(|| bad("record.data_collect.camera"))?;
    let camera = task.camera(camera).with_context(|| bad("record.data_collect.camera"))?.to_string();
    let random = Encoder::new(EncoderShape { ..trained.shape }, seed, DType::F32, &Device::Cpu)?;
    let cfg = cfg.clone().resolve(task);
    cfg.validate()?;
    let model_hash = format!("{:x}", Sha256::digest(std::fs::read(&model_path)?));
    let mut stats = HashMap::new();
    for s in &cfg.sources {
        stats.insert(s.clone(), source_stats(encode_dir, s, task, &model_hash, trained.shape.state_dim)?);
    }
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
    let results: Vec<Result<Vec<(usize, nfq::QNet, Vec<EpochResult>)>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers.clamp(1, jobs.len()))
            .map(|_| {
                scope.spawn(|| -> Result<Vec<(usize, nfq::QNet, Vec<EpochResult>)>> {
                    let mut sim = Simulator::with_camera(task, &camera, trained.shape.image_size)?;
                    let mut done = Vec::new();
                    loop {
                        let j = next.fetch_add(1, Ordering::Relaxed);
                        let Some((source, trial)) = jobs.get(j) else { return Ok(done) };
                        let view = match source.as_str() {
                            "trained" => View::Encoder { enc: &trained, alpha },
                            "random" => View::Encoder { enc: &random, alpha },
                            _ => View::TrueState,
                        };
                        let mut env = TaskEnv::new(&mut sim, view, &cfg, stats[source].clone());
                        let r = nfq::run_trial(&mut env, &cfg, cfg.seed + *trial as u64, &mut |_| bar.inc(1));
                        let (q, r) = match r {
                            Ok(x) => x,
                            Err(e) => {
                                next.store(jobs.len(), Ordering::Relaxed); // the other workers stop too
                                return Err(e.context(format!("nfq trial {trial} on {source} states")));
                            }
                        };
                        done.push((j, q, r));
                    }
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("nfq worker panicked")).collect()
    });
    bar.finish_and_clear();
    let mut by_job: Vec<Option<(nfq::QNet, Vec<EpochResult>)>> = (0..jobs.len()).map(|_| None).collect();
    for r in results {
        for (j, q, res) in r? {
            by_job[j] = Some((q, res));
        }
    }
    let mut rows = Vec::new();
    let mut qnets = HashMap::new();
    for ((source, trial), done) in jobs.iter().zip(by_job) {
        let (q, res) = done.context("an nfq job did not run")?;
        for (name, var) in &q.params {
            qnets.insert(format!("{source}/trial{trial}/{name}"), var.as_tensor().clone());
        }
        rows.extend(res.into_iter().map(|result| CurveRow { source: source.clone(), trial: *trial, result }));
    }
    let summary = summarise(&rows, &cfg);
    let markdown = report_markdown(task, &camera, &cfg, &summary);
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
    let mut qmeta = HashMap::from([("pve".to_string(), metadata)]);
    let (decisions, repeat) = cfg.decisions(task);
    qmeta.insert("scale".into(), (decisions * repeat).to_string());
    crate::encoder::save_safetensors(&out.join(QNETS), &qnets, qmeta)?;
    plot_curves(&out.join(CURVES_PNG), &format!("NFQ on {task} ({camera} camera)"), &rows, &cfg)?;
    crate::mcap_file::write_bytes(&out.join(SUMMARY), &markdown)?;
    Ok(NfqReport { rows, summary, markdown, seconds: start.elapsed().as_secs_f64() })
}

/// Per source and epoch: the returns of every trial.
pub fn per_epoch(rows: &[CurveRow], source: &str, epochs: usize) -> Vec<Vec<f64>> {
    let mut out = vec![Vec::new(); epochs];
    for r in rows.iter().filter(|r| r.source == source) {
        out[r.result.epoch].push(r.result.ret);
    }
    out
}

/// A curve's summary over trials at one epoch.
pub struct EpochStats {
    pub trials: usize,
    pub mean: f64,
    pub stderr: f64,
    pub min: f64,
    pub max: f64,
}

/// Per source (in `cfg.sources` order) and epoch: mean, standard error, min and max over trials.
pub fn epoch_stats(rows: &[CurveRow], cfg: &NfqConfig) -> Vec<(String, Vec<EpochStats>)> {
    let stats = |v: Vec<f64>| EpochStats {
        trials: v.len(),
        mean: mean(&v),
        stderr: stderr(&v),
        min: v.iter().copied().fold(f64::INFINITY, f64::min),
        max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    };
    cfg.sources.iter().map(|s| (s.clone(), per_epoch(rows, s, cfg.epochs).into_iter().map(stats).collect())).collect()
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn stderr(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt() / (v.len() as f64).sqrt()
}

pub fn summarise(rows: &[CurveRow], cfg: &NfqConfig) -> Vec<SourceSummary> {
    let last = FINAL_EPOCHS.min(cfg.epochs);
    let finals = |source: &str| -> Vec<f64> {
        (0..cfg.trials)
            .map(|t| {
                let r: Vec<f64> = rows
                    .iter()
                    .filter(|r| r.source == source && r.trial == t && r.result.epoch + last >= cfg.epochs)
                    .map(|r| r.result.ret)
                    .collect();
                mean(&r)
            })
            .collect()
    };
    let true_final = cfg.sources.iter().any(|s| s == "true_state").then(|| mean(&finals("true_state")));
    cfg.sources
        .iter()
        .map(|s| {
            let curve: Vec<f64> = per_epoch(rows, s, cfg.epochs).iter().map(|v| mean(v)).collect();
            let f = finals(s);
            let last: Vec<&EpochResult> =
                rows.iter().filter(|r| &r.source == s && r.result.epoch + 1 == cfg.epochs).map(|r| &r.result).collect();
            let secs: Vec<f64> = last.iter().map(|r| r.seconds).collect();
            let fit: f64 = last.iter().map(|r| r.fit_seconds).sum();
            SourceSummary {
                source: s.clone(),
                final_mean: mean(&f),
                final_stderr: stderr(&f),
                best_mean: curve.iter().copied().fold(f64::MIN, f64::max),
                reaches_90: true_final.filter(|t| *t > 0.0).and_then(|t| curve.iter().position(|&m| m >= 0.9 * t)),
                seconds_per_epoch: mean(&secs) / cfg.epochs as f64,
                fit_share: fit / secs.iter().sum::<f64>().max(1e-12),
            }
        })
        .collect()
}

fn report_markdown(task: Task, camera: &str, cfg: &NfqConfig, summary: &[SourceSummary]) -> String {
    let (decisions, repeat) = cfg.decisions(task);
    let h = decisions * repeat;
    let mut s = format!(
        "# NFQ on {task} ({camera} camera)\n\n{} trials x {} epochs per source; greedy return = sum of the task's \
         reward over {h} control steps (best possible {h}); final = mean of the last {} epochs.\n\n\
         | source | final return (mean ± s.e.) | best epoch mean | first epoch >= 90% of true-state final | s/epoch | s/trial | fitting |\n\
         |---|---|---|---|---|---|---|\n",
        cfg.trials,
        cfg.epochs,
        FINAL_EPOCHS.min(cfg.epochs)
    );
    for r in summary {
        let reach = r.reaches_90.map_or("never".to_string(), |e| e.to_string());
        s += &format!(
            "| {} | {:.2} ± {:.2} | {:.2} | {} | {:.2} | {:.1} | {:.0}% |\n",
            r.source,
            r.final_mean,
            r.final_stderr,
            r.best_mean,
            reach,
            r.seconds_per_epoch,
            r.seconds_per_epoch * cfg.epochs as f64,
            100.0 * r.fit_share
        );
    }
    s
}

pub fn write_curves(path: &Path, rows: &[CurveRow], metadata: &[(String, String)]) -> Result<()> {
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("source", Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source.as_str())))),
        ("trial", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.trial as u32)))),
        ("epoch", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.result.epoch as u32)))),
        ("return", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.ret)))),
        ("steps", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.result.steps as u32)))),
        ("transitions", Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.result.transitions as u32)))),
        ("fit_loss", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.loss)))),
        ("seconds", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.seconds)))),
        ("fit_seconds", Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.result.fit_seconds)))),
    ];
    crate::dataset::write_parquet(path, &RecordBatch::try_from_iter(cols)?, metadata)
}

/// `epochs.parquet`: [`epoch_stats`] as a table.
pub fn write_epochs(path: &Path, rows: &[CurveRow], cfg: &NfqConfig, metadata: &[(String, String)]) -> Result<()> {
    let stats = epoch_stats(rows, cfg);
    let flat: Vec<(&str, usize, &EpochStats)> =
        stats.iter().flat_map(|(s, v)| v.iter().enumerate().map(move |(e, x)| (s.as_str(), e, x))).collect();
    let f64s = |f: &dyn Fn(&EpochStats) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(flat.iter().map(|o| f(o.2))))
    };
    let cols: Vec<(&str, ArrayRef)> = vec![
        ("source", Arc::new(StringArray::from_iter_values(flat.iter().map(|o| o.0)))),
        ("epoch", Arc::new(UInt32Array::from_iter_values(flat.iter().map(|o| o.1 as u32)))),
        ("trials", Arc::new(UInt32Array::from_iter_values(flat.iter().map(|o| o.2.trials as u32)))),
        ("mean", f64s(&|x| x.mean)),
        ("stderr", f64s(&|x| x.stderr)),
        ("min", f64s(&|x| x.min)),
        ("max", f64s(&|x| x.max)),
    ];
    crate::dataset::write_parquet(path, &RecordBatch::try_from_iter(cols)?, metadata)
}

/// Reads `curves.parquet` back (viz logs it; tests check it).
pub fn read_curves(path: &Path) -> Result<Vec<CurveRow>> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, UInt32Type};
    let ctx = || format!("{}: not a pve nfq curve table", path.display());
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).with_context(ctx)?.build()?;
    let mut rows = Vec::new();
    for b in reader {
        let b = b.with_context(ctx)?;
        let col = |n: &str| b.column_by_name(n).with_context(|| format!("{}: column '{n}' missing", ctx()));
        let u = |n: &str| -> Result<Vec<u32>> {
            Ok(col(n)?
                .as_primitive_opt::<UInt32Type>()
                .with_context(|| format!("{}: '{n}' is not uint32", ctx()))?
                .values()
                .to_vec())
        };
        let f = |n: &str| -> Result<Vec<f64>> {
            Ok(col(n)?
                .as_primitive_opt::<Float64Type>()
                .with_context(|| format!("{}: '{n}' is not float64", ctx()))?
                .values()
                .to_vec())
        };
        let source =
            col("source")?.as_string_opt::<i32>().with_context(|| format!("{}: 'source' is not a string", ctx()))?;
        let (trial, epoch, steps, transitions) = (u("trial")?, u("epoch")?, u("steps")?, u("transitions")?);
        let (ret, loss, seconds, fit_seconds) = (f("return")?, f("fit_loss")?, f("seconds")?, f("fit_seconds")?);
        for i in 0..b.num_rows() {
            rows.push(CurveRow {
                source: source.value(i).to_string(),
                trial: trial[i] as usize,
                result: EpochResult {
                    epoch: epoch[i] as usize,
                    ret: ret[i],
                    steps: steps[i] as usize,
                    transitions: transitions[i] as usize,
                    loss: loss[i],
                    seconds: seconds[i],
                    fit_seconds: fit_seconds[i],
                },
            });
        }
    }
    ensure!(!rows.is_empty(), "{}: no rows", path.display());
    Ok(rows)
}

/// The paper's learning-curve figure: mean, standard-error band and min-max band per source.
pub fn plot_curves(path: &Path, title: &str, rows: &[CurveRow], cfg: &NfqConfig) -> Result<()> {
    let bands: Vec<crate::plot::Band> = epoch_stats(rows, cfg)
        .into_iter()
        .map(|(s, v)| crate::plot::Band {
            name: s.replace('_', " "),
            x: (0..v.len()).map(|e| e as f64).collect(),
            mean: v.iter().map(|x| x.mean).collect(),
            inner: v.iter().map(|x| (x.mean - x.stderr, x.mean + x.stderr)).collect(),
            outer: v.iter().map(|x| (x.min, x.max)).collect(),
        })
        .collect();
    crate::plot::bands(path, title, "epoch", "greedy return", &bands)
}
