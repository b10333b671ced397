//! One training step (forward, the priors' losses, backward, Adam) and the curriculum loop
//! around it: phase 1 at alpha = 0, phase 2 with alpha ramped up, each until convergence.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::batches::{Batch, TRAIN_STREAM, TrainData, VALIDATION_STREAM, sample_batch};
use super::config::{AutoVelocity, TrainConfig, Weights};
use super::outputs::snapshot_frames;
use crate::data::episode::Episode;
use crate::data::task::TaskInfo;
use crate::model::adam::Adam;
use crate::model::encoder::{Encoder, EncoderShape};
use crate::model::priors::{self, Prior};

/// Each active prior's loss on a batch, given alpha. Priors on velocity are skipped while
/// alpha = 0 (they are identically zero then).
pub fn losses(enc: &Encoder, batch: &Batch, alpha: f64, active: &[Prior]) -> Result<Vec<(Prior, Tensor)>> {
    let (b, t, _) = batch.actions.dims3()?;
    let sp = enc.forward(&batch.images)?.reshape((b, t, enc.shape.state_dim))?;
    let sp = (sp + &batch.noise)?;
    let sv = priors::velocity(&sp, alpha)?;
    let sa = priors::acceleration(&sv)?;
    let mut out = Vec::new();
    for &p in active {
        if p.needs_velocity() && alpha == 0.0 {
            continue;
        }
        let l = match p {
            Prior::Variation => priors::variation(&sp)?,
            Prior::Slowness => priors::slowness(&sp)?,
            Prior::Inertia => priors::inertia(&sa)?,
            Prior::InertiaAbs => priors::inertia_abs(&sa)?,
            Prior::Conservation => priors::conservation(&sv)?,
            Prior::Controllability => priors::controllability(&batch.actions, &sa)?.sum_all()?,
        };
        out.push((p, l));
    }
    Ok(out)
}

pub fn weighted_sum(losses: &[(Prior, Tensor)], weights: &BTreeMap<Prior, f64>) -> Result<Tensor> {
    let mut total: Option<Tensor> = None;
    for (p, l) in losses {
        let w = (l * weights.get(p).copied().unwrap_or(0.0))?;
        total = Some(match total {
            None => w,
            Some(t) => (t + w)?,
        });
    }
    total.context("no active prior")
}

fn grad_norm(enc: &Encoder, grads: &GradStore) -> Result<f64> {
    let mut sq = 0.0;
    for (_, v) in &enc.params {
        if let Some(g) = grads.get(v) {
            sq += g.sqr()?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt())
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// One logged row of the training log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogRow {
    pub step: u64,
    pub phase: u8,
    pub alpha: f64,
    pub lr: f64,
    pub wall_s: f64,
    pub total: f64,
    pub val_total: Option<f64>,
    /// Per prior (in `Prior::ALL` order): loss value, weight and gradient norm; None while
    /// inactive. While `auto_velocity = "ramp_start"` calibrates them, the velocity priors'
    /// gradient norms are those at the final alpha.
    pub value: Vec<Option<f64>>,
    pub weight: Vec<f64>,
    pub grad_norm: Vec<Option<f64>>,
}

/// Everything a checkpoint must restore besides tensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub step: u64,
    pub phase: u8,
    pub phase_start: u64,
    /// Best validation loss of the current phase (None before the first counted evaluation).
    pub best_val: Option<f64>,
    pub evals_since_best: usize,
    /// The weights `best_val` was measured with: when auto weights change the objective, the
    /// plateau test starts again.
    #[serde(default)]
    pub best_val_weights: BTreeMap<Prior, f64>,
    pub weights: BTreeMap<Prior, f64>,
    /// auto weights: per prior, the sum of ln(balancing weight) and the number of measurements
    /// so far; a prior whose count reached `auto_calibration` keeps its weight.
    pub calibration: BTreeMap<Prior, (f64, usize)>,
    pub wall_s: f64,
    pub done: bool,
    pub log: Vec<LogRow>,
    pub snapshots: Vec<Snapshot>,
}

/// The position states of the snapshot frames after `step` training steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub step: u64,
    pub alpha: f64,
    /// snapshot_frames x k, row-major.
    pub p: Vec<f32>,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub task: TaskInfo,
    pub enc: Encoder,
    pub adam: Adam,
    pub progress: Progress,
    pub device: Device,
}

impl Trainer {
    pub fn new(cfg: TrainConfig, task: impl Into<TaskInfo>, image_size: usize, device: Device) -> Result<Trainer> {
        let task = task.into();
        let cfg = cfg.resolve(task.builtin);
        cfg.validate(task.clone())?;
        let shape = EncoderShape { image_size, state_dim: cfg.state_dim };
        let enc = Encoder::new(shape, cfg.seed, DType::F32, &device)?;
        let adam = Adam::new(&enc.params, cfg.learning_rate)?;
        let weights = match &cfg.weights {
            Weights::Manual(w) => w.clone(),
            // Auto: variation is the reference (weight 1); the others are set when first measured.
            Weights::Auto | Weights::Paper => [(Prior::Variation, 1.0)].into_iter().collect(),
        };
        let progress = Progress {
            step: 0,
            phase: 1,
            phase_start: 0,
            best_val: None,
            evals_since_best: 0,
            best_val_weights: BTreeMap::new(),
            weights,
            calibration: BTreeMap::new(),
            wall_s: 0.0,
            done: false,
            log: Vec::new(),
            snapshots: Vec::new(),
        };
        Ok(Trainer { cfg, task, enc, adam, progress, device })
    }

    /// alpha at the current step: 0 in phase 1, then a linear ramp to `cfg.alpha`.
    pub fn alpha(&self) -> f64 {
        if self.progress.phase == 1 {
            return 0.0;
        }
        let into = (self.progress.step - self.progress.phase_start) as f64;
        self.cfg.alpha * (into / self.cfg.ramp_steps.max(1) as f64).min(1.0)
    }

    /// Auto weights, the paper's hand-tuning heuristic automated: the m other priors (slowness,
    /// the velocity priors, controllability where used) share the balance against the one
    /// that pushes them apart (variation, weight 1): each prior's weight is set so that its
    /// weighted gradient norm in the encoder parameters is 1/m of the variation prior's,
    /// averaged (geometrically) over `auto_calibration` measurements and then held. (Equal
    /// norms each, our first rule, let the m priors together outweigh variation m to 1: the
    /// pendulum's states shrank until variation saturated. The paper's Table 2 weights give
    /// the pendulum weighted norms of 0.7, 0.5, 0.3, 0.3 against variation's 1.7: about 1/m.)
    /// Measured at the untrained network the balance is meaningless (its states are nearly
    /// constant, so slowness has almost no gradient and got weights of ~300 that collapsed the
    /// states), and weights that keep adapting have no fixed point (balancing magnitudes alone
    /// lets the state scale drift). So every prior starts at weight 1 and is calibrated once
    /// the states have formed: after `auto_warmup` steps of phase 1 for slowness; for the
    /// velocity priors after the alpha ramp, or with `auto_velocity = "ramp_start"` at the
    /// ramp's start from their gradient norms at the final alpha (`norms` then holds those).
    fn auto_weights(&mut self, norms: &BTreeMap<Prior, f64>) {
        let Some(&variation) = norms.get(&Prior::Variation) else { return };
        let m = self.cfg.active(self.task.builtin).iter().filter(|p| **p != Prior::Variation).count().max(1);
        let reference = variation / m as f64;
        let warming = self.progress.phase == 1 && self.progress.step < self.cfg.auto_warmup as u64;
        let ramping = self.alpha() < self.cfg.alpha && self.cfg.auto_velocity == AutoVelocity::AfterRamp;
        for (&p, &g) in norms {
            if p == Prior::Variation || g <= 0.0 || !g.is_finite() {
                continue;
            }
            let target = (reference / g).clamp(1e-6, 1e6);
            let (sum, n) = self.progress.calibration.entry(p).or_insert((0.0, 0));
            if *n >= self.cfg.auto_calibration {
                continue; // calibrated: held
            }
            if warming || (ramping && p.needs_velocity()) {
                self.progress.weights.insert(p, 1.0);
                continue;
            }
            *sum += target.ln();
            *n += 1;
            self.progress.weights.insert(p, (*sum / *n as f64).exp());
        }
    }

    /// Whether auto weights still need gradient-norm measurements at this step.
    fn calibrating(&self, losses: &[(Prior, Tensor)]) -> bool {
        let warming = self.progress.phase == 1 && self.progress.step < self.cfg.auto_warmup as u64;
        let ramping = self.alpha() < self.cfg.alpha && self.cfg.auto_velocity == AutoVelocity::AfterRamp;
        self.calibrating_at_ramp_start()
            || self.cfg.weights == Weights::Auto
                && losses.iter().any(|(p, _)| {
                    let waiting = warming || (p.needs_velocity() && ramping);
                    let unset = !self.progress.weights.contains_key(p);
                    *p != Prior::Variation
                        && (unset || !waiting)
                        && self.progress.calibration.get(p).is_none_or(|c| c.1 < self.cfg.auto_calibration)
                })
    }

    /// With `auto_velocity = "ramp_start"`: phase 2 has begun and a velocity prior is not yet
    /// calibrated (it is measured at the final alpha, also while the ramp's alpha is still 0).
    fn calibrating_at_ramp_start(&self) -> bool {
        self.cfg.weights == Weights::Auto
            && self.cfg.auto_velocity == AutoVelocity::RampStart
            && self.progress.phase == 2
            && self.cfg.active(self.task.builtin).iter().any(|p| {
                p.needs_velocity() && self.progress.calibration.get(p).is_none_or(|c| c.1 < self.cfg.auto_calibration)
            })
    }

    /// One step: losses, optional per-prior gradient norms, backward of the weighted sum, Adam.
    /// It runs on a rayon worker: the kernels' parallel loops then split work with the other
    /// workers directly, where from an outside thread each loop is queued to the pool and the
    /// caller sleeps until it is done (~20 loops a step; at 32 x 32 the wake-ups showed).
    pub fn step(&mut self, batch: &Batch, measure: bool) -> Result<LogRow> {
        rayon::scope(|_| self.step_here(batch, measure))
    }

    fn step_here(&mut self, batch: &Batch, measure: bool) -> Result<LogRow> {
        let alpha = self.alpha();
        let active = self.cfg.active(self.task.builtin);
        let ls = losses(&self.enc, batch, alpha, &active)?;
        for (p, l) in &ls {
            let v = scalar(l)?;
            if !v.is_finite() {
                bail!(
                    "step {}: loss '{}' is {v} (alpha {alpha}); lower train.learning_rate or check the data",
                    self.progress.step,
                    p.name()
                );
            }
        }
        let auto = self.cfg.weights == Weights::Auto;
        let mut norms = BTreeMap::new();
        let mut per_prior = Vec::new();
        if measure || self.calibrating(&ls) {
            for (p, l) in &ls {
                let g = l.backward()?;
                norms.insert(*p, grad_norm(&self.enc, &g)?);
                per_prior.push((*p, g));
            }
            if self.calibrating_at_ramp_start() {
                // Their norms at the alpha they will train at, which the weights are for.
                let velocity: Vec<Prior> = active.iter().copied().filter(|p| p.needs_velocity()).collect();
                for (p, l) in losses(&self.enc, batch, self.cfg.alpha, &velocity)? {
                    norms.insert(p, grad_norm(&self.enc, &l.backward()?)?);
                }
            }
            if auto {
                self.auto_weights(&norms);
            }
        }
        let total = weighted_sum(&ls, &self.progress.weights)?;
        let total_v = scalar(&total)?;
        if !total_v.is_finite() {
            bail!("step {}: total loss is {total_v}", self.progress.step);
        }
        let grads = match per_prior.is_empty() {
            true => total.backward()?,
            // Backprop is linear: the total's gradient is the weighted sum of the priors' gradients
            // just computed, no sixth pass through the encoder needed.
            false => self.combine(per_prior)?,
        };
        self.adam.step(&self.enc.params, &grads)?;

        let value = |p: Prior| ls.iter().find(|(q, _)| *q == p).map(|(_, l)| scalar(l)).transpose();
        Ok(LogRow {
            step: self.progress.step,
            phase: self.progress.phase,
            alpha,
            lr: self.adam.lr,
            wall_s: 0.0,
            total: total_v,
            val_total: None,
            value: Prior::ALL.into_iter().map(value).collect::<Result<_>>()?,
            weight: Prior::ALL.iter().map(|p| self.progress.weights.get(p).copied().unwrap_or(0.0)).collect(),
            grad_norm: Prior::ALL.iter().map(|p| norms.get(p).copied()).collect(),
        })
    }

    /// sum_p weight_p grad_p for every encoder parameter, in a gradient store (the first
    /// prior's, reused).
    fn combine(&self, per_prior: Vec<(Prior, GradStore)>) -> Result<GradStore> {
        let weight = |p: &Prior| self.progress.weights.get(p).copied().unwrap_or(0.0);
        let mut stores = per_prior.into_iter();
        let (first, mut out) = stores.next().context("no active prior")?;
        let rest: Vec<(Prior, GradStore)> = stores.collect();
        for (_, var) in &self.enc.params {
            let mut sum = match out.get(var) {
                Some(g) => (g * weight(&first))?,
                None => var.zeros_like()?,
            };
            for (p, store) in &rest {
                if let Some(g) = store.get(var) {
                    sum = (sum + (g * weight(p))?)?;
                }
            }
            out.insert(var, sum);
        }
        Ok(out)
    }

    /// Validation loss for the convergence test: the objective being trained (the current
    /// weights) on held-out episodes. (Auto weights were once validated at unit weights: once
    /// slowness was calibrated down to ~0.01 the states spread, that loss rose, and every phase
    /// stopped at its earliest step.)
    pub fn validation_loss(&self, data: &TrainData) -> Result<f64> {
        rayon::scope(|_| self.validation_loss_here(data)) // on a worker, as `step`
    }

    fn validation_loss_here(&self, data: &TrainData) -> Result<f64> {
        let episodes = if data.validation.is_empty() { &data.train } else { &data.validation };
        let reference = &self.progress.weights;
        let mut sum = 0.0;
        for i in 0..self.cfg.validation_batches {
            let batch = sample_batch(episodes, &self.cfg, VALIDATION_STREAM, i as u64, &self.device)?;
            let ls = losses(&self.enc, &batch, self.alpha(), &self.cfg.active(self.task.builtin))?;
            sum += scalar(&weighted_sum(&ls, reference)?)?;
        }
        Ok(sum / self.cfg.validation_batches.max(1) as f64)
    }

    /// Advances the curriculum after an evaluation; returns true when training is complete.
    fn converged(&mut self, val: f64) -> bool {
        let p = &mut self.progress;
        let c = if p.phase == 1 { &self.cfg.phase1 } else { &self.cfg.phase2 };
        // In phase 2 the plateau test starts once alpha has reached its final value.
        let ramp = if p.phase == 2 { self.cfg.ramp_steps as u64 } else { 0 };
        let into = p.step + 1 - p.phase_start;
        if p.best_val_weights != p.weights {
            // A new objective (auto weights were calibrated): its own best, its own patience.
            p.best_val = None;
            p.evals_since_best = 0;
            p.best_val_weights = p.weights.clone();
        }
        if into > ramp {
            // Improvement: below the best by at least min_improvement of its magnitude.
            let improved = p.best_val.is_none_or(|best| val < best - c.min_improvement * best.abs());
            if improved {
                p.best_val = Some(val);
                p.evals_since_best = 0;
            } else {
                p.evals_since_best += 1;
            }
        }
        let plateau = into >= ramp + c.min_steps as u64 && into > ramp && p.evals_since_best >= c.patience;
        if plateau || into >= c.max_steps as u64 {
            if p.phase == 1 {
                p.phase = 2;
                p.phase_start = p.step + 1;
                p.best_val = None;
                p.evals_since_best = 0;
                return false;
            }
            return true;
        }
        false
    }

    /// The phase-wise loop. `on_step` sees each logged row (progress display);
    /// `checkpoint` is called every `checkpoint_every` steps.
    pub fn run(
        &mut self,
        data: &TrainData,
        mut on_row: impl FnMut(&LogRow),
        mut checkpoint: impl FnMut(&Trainer) -> Result<()>,
    ) -> Result<()> {
        ensure!(
            data.size == self.enc.shape.image_size,
            "dataset images are {} px, the model expects {} px",
            data.size,
            self.enc.shape.image_size
        );
        let start = Instant::now() - std::time::Duration::from_secs_f64(self.progress.wall_s);
        let frames = match self.cfg.snapshot_every {
            0 => None,
            _ => snapshot_frames(data, self.cfg.snapshot_frames, &self.device)?,
        };
        if self.cfg.snapshot_every > 0 && self.progress.step == 0 && self.progress.snapshots.is_empty() {
            self.snapshot(&frames)?;
        }
        // Batches are a pure function of (seed, step): a loader thread cuts and converts the
        // next one while this one trains.
        let (cfg, device, first) = (self.cfg.clone(), self.device.clone(), self.progress.step);
        std::thread::scope(|scope| {
            self.train_loop(
                data,
                &frames,
                start,
                loader(scope, &data.train, cfg, device, first),
                &mut on_row,
                &mut checkpoint,
            )
        })
    }

    fn train_loop(
        &mut self,
        data: &TrainData,
        frames: &Option<Tensor>,
        start: Instant,
        batches: std::sync::mpsc::Receiver<Result<Batch>>,
        on_row: &mut impl FnMut(&LogRow),
        checkpoint: &mut impl FnMut(&Trainer) -> Result<()>,
    ) -> Result<()> {
        while !self.progress.done {
            let step = self.progress.step;
            let batch = batches.recv().context("the batch loader stopped")??;
            // Log (and measure gradient norms) at the first step and every log_every steps;
            // evaluations fall on logged steps because eval_every is a multiple of log_every.
            let log_now = step == 0 || (step + 1) % self.cfg.log_every as u64 == 0;
            let mut row = self.step(&batch, log_now)?;
            let eval_now = (step + 1) % self.cfg.eval_every as u64 == 0;
            if eval_now {
                let val = self.validation_loss(data)?;
                row.val_total = Some(val);
                self.progress.done = self.converged(val);
            } else {
                // max_steps also ends a phase between evaluations.
                let c = if self.progress.phase == 1 { &self.cfg.phase1 } else { &self.cfg.phase2 };
                if step + 1 - self.progress.phase_start >= c.max_steps as u64 {
                    self.progress.done = self.converged(f64::INFINITY);
                }
            }
            self.progress.step += 1;
            self.progress.wall_s = start.elapsed().as_secs_f64();
            if log_now || eval_now {
                row.wall_s = self.progress.wall_s;
                on_row(&row);
                self.progress.log.push(row);
            }
            let every = self.cfg.snapshot_every as u64;
            if every > 0 && (self.progress.step % every == 0 || self.progress.done) {
                self.snapshot(frames)?;
            }
            if self.progress.step % self.cfg.checkpoint_every as u64 == 0 && !self.progress.done {
                checkpoint(self)?;
            }
        }
        Ok(())
    }
}

/// Training batches for steps `first`, `first + 1`, ... from a thread of their own, one ahead;
/// it stops when the receiver is dropped.
fn loader<'s>(
    scope: &'s std::thread::Scope<'s, '_>,
    episodes: &'s [Episode],
    cfg: TrainConfig,
    device: Device,
    first: u64,
) -> std::sync::mpsc::Receiver<Result<Batch>> {
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    scope.spawn(move || {
        for step in first.. {
            if tx.send(sample_batch(episodes, &cfg, TRAIN_STREAM, step, &device)).is_err() {
                break;
            }
        }
    });
    rx
}

impl Trainer {
    fn snapshot(&mut self, frames: &Option<Tensor>) -> Result<()> {
        let Some(x) = frames else { return Ok(()) };
        let p = self.enc.forward(x)?.detach().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let alpha = self.alpha();
        self.progress.snapshots.push(Snapshot { step: self.progress.step, alpha, p });
        Ok(())
    }
}
