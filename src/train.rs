//! `pve train`: learn the encoder from unlabelled episodes by making its position-velocity
//! states consistent with the robotic priors (paper, "Training Procedure"). Read top to
//! bottom: config, data and mini-batches, one training step, the curriculum loop, outputs.

use std::collections::{BTreeMap, HashMap};
use std::mem::MaybeUninit;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::dataset::Dataset;
use crate::encoder::{Encoder, EncoderShape, save_safetensors};
use crate::episode::Episode;
use crate::priors::{self, Prior};
use crate::task::Task;

// ---------------------------------------------------------------------------------------
// Configuration

/// Loss weights, one per prior (the paper's Table 2), or "auto".
#[derive(Clone, Debug, PartialEq)]
pub enum Weights {
    Manual(BTreeMap<Prior, f64>),
    /// Balance the priors' gradient norms in the encoder parameters (see [`Trainer::auto_weights`]).
    Auto,
    /// The paper's Table 2 weights for the task; replaced by them in [`TrainConfig::resolve`].
    Paper,
}

impl Weights {
    /// Table 2: pendulum and cart-pole share weights; ball in cup adds controllability.
    pub fn paper(task: Task) -> Weights {
        let w = match task {
            Task::Pendulum | Task::Cartpole => [1.0, 1.0, 0.1, 0.1, 0.2, 0.0],
            Task::BallInCup => [1.0, 1.0, 0.001, 0.02, 0.005, 0.5],
        };
        Weights::Manual(Prior::ALL.into_iter().zip(w).collect())
    }
}

/// When a phase has converged: the validation loss (the training objective, on held-out
/// episodes) has not improved by `min_improvement` (relative) over its best for `patience`
/// evaluations, after at least `min_steps`; a phase never runs more than `max_steps`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Convergence {
    pub min_steps: usize,
    pub max_steps: usize,
    pub patience: usize,
    pub min_improvement: f64,
}

impl Default for Convergence {
    fn default() -> Self {
        Convergence { min_steps: 500, max_steps: 10000, patience: 5, min_improvement: 0.01 }
    }
}

/// The `[train]` section; every key is optional (defaults: [`TrainConfig::default`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub seed: u64,
    /// k, the dimension of the position state.
    pub state_dim: usize,
    pub batch_sequences: usize,
    pub sequence_length: usize,
    pub learning_rate: f64,
    /// Final velocity scaling, reached at the end of the phase-2 ramp.
    pub alpha: f64,
    /// Phase-2 steps over which alpha rises linearly from 0 to `alpha`.
    pub ramp_steps: usize,
    /// Std of the Gaussian noise added to encoded positions during training, so that norms
    /// are never exactly zero (their gradient is undefined there).
    pub noise_std: f64,
    pub weights: Weights,
    /// Fraction of training episodes held out for the convergence test.
    pub validation_fraction: f64,
    pub validation_batches: usize,
    pub eval_every: usize,
    pub log_every: usize,
    pub checkpoint_every: usize,
    /// auto weights: gradient-norm measurements (one per step) averaged into each weight
    /// before it is held fixed.
    pub auto_calibration: usize,
    /// auto weights: phase-1 steps at unit weights before slowness is calibrated.
    pub auto_warmup: usize,
    pub phase1: Convergence,
    pub phase2: Convergence,
    /// Learning-process snapshots: every `snapshot_every` steps (0 = never) the encoder
    /// encodes the same `snapshot_frames` held-out frames (`snapshots.parquet`, replayed by viz).
    pub snapshot_every: usize,
    pub snapshot_frames: usize,
}

/// The paper's hyperparameters (batch 32 x 10, k = 5, alpha 10); step counts sized for
/// 1000 x 20 episodes.
impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 0,
            state_dim: 5,
            batch_sequences: 32,
            sequence_length: 10,
            learning_rate: 1e-3,
            alpha: 10.0,
            ramp_steps: 2000,
            noise_std: 1e-3,
            weights: Weights::Paper,
            validation_fraction: 0.1,
            validation_batches: 4,
            eval_every: 100,
            log_every: 10,
            checkpoint_every: 500,
            auto_calibration: 20,
            auto_warmup: 500,
            phase1: Convergence { min_steps: 1000, ..Convergence::default() },
            phase2: Convergence::default(),
            snapshot_every: 100,
            snapshot_frames: 200,
        }
    }
}

impl TrainConfig {
    /// The paper's hyperparameters and Table 2 weights for `task`.
    pub fn paper(task: Task) -> TrainConfig {
        TrainConfig::default().resolve(task)
    }

    /// Fills in what depends on the task (the paper's weights).
    pub fn resolve(mut self, task: Task) -> TrainConfig {
        if self.weights == Weights::Paper {
            self.weights = Weights::paper(task);
        }
        self
    }

    pub fn validate(&self, task: Task) -> Result<()> {
        ensure!(self.state_dim >= 1, "train.state_dim must be at least 1");
        ensure!(self.batch_sequences >= 2, "train.batch_sequences must be at least 2 (variation compares sequences)");
        ensure!(self.sequence_length >= 3, "train.sequence_length must be at least 3 (accelerations need 3 steps)");
        ensure!(self.learning_rate > 0.0 && self.learning_rate.is_finite(), "train.learning_rate must be positive");
        ensure!(self.alpha >= 0.0 && self.alpha.is_finite(), "train.alpha must be >= 0");
        ensure!(
            self.noise_std > 0.0 && self.noise_std.is_finite(),
            "train.noise_std must be > 0 (norms at exactly zero have no gradient)"
        );
        ensure!(self.validation_batches >= 1, "train.validation_batches must be at least 1");
        ensure!(self.auto_calibration >= 1, "train.auto_calibration must be at least 1");
        ensure!(
            self.phase2.max_steps > self.ramp_steps,
            "train.phase2.max_steps ({}) must exceed train.ramp_steps ({}) so alpha reaches its final value",
            self.phase2.max_steps,
            self.ramp_steps
        );
        ensure!((0.0..1.0).contains(&self.validation_fraction), "train.validation_fraction must be in [0, 1)");
        ensure!(
            self.log_every >= 1 && self.eval_every >= 1 && self.checkpoint_every >= 1,
            "train.*_every must be >= 1"
        );
        ensure!(self.eval_every % self.log_every == 0, "train.eval_every must be a multiple of train.log_every");
        ensure!(
            self.snapshot_every == 0 || self.snapshot_frames >= 2,
            "train.snapshot_frames must be at least 2 (a PCA of the snapshot), or set train.snapshot_every = 0"
        );
        for (name, c) in [("phase1", &self.phase1), ("phase2", &self.phase2)] {
            ensure!(
                c.min_steps <= c.max_steps && c.max_steps >= 1,
                "train.{name}: need 1 <= max_steps and min_steps <= max_steps"
            );
        }
        if let Weights::Manual(w) = &self.weights {
            for (p, v) in w {
                ensure!(*v >= 0.0 && v.is_finite(), "train.weights.{} = {v}: weights must be >= 0", p.name());
            }
        }
        ensure!(
            !self.active(task).contains(&Prior::Controllability) || task.action_dim() <= self.state_dim,
            "controllability pairs action dimension i with state dimension i: needs state_dim >= {}",
            task.action_dim()
        );
        Ok(())
    }

    /// The priors that take part: weight > 0 in manual mode; in auto mode those the task's
    /// paper weights use.
    pub fn active(&self, task: Task) -> Vec<Prior> {
        let table = match &self.weights {
            Weights::Manual(w) => w.clone(),
            Weights::Auto | Weights::Paper => match Weights::paper(task) {
                Weights::Manual(w) => w,
                _ => unreachable!("paper weights are a table"),
            },
        };
        Prior::ALL.into_iter().filter(|p| table.get(p).copied().unwrap_or(0.0) > 0.0).collect()
    }
}

// `weights = "auto"` or `weights = { variation = 1.0, ... }` (all six keys).
impl Serialize for Weights {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Weights::Auto => s.serialize_str("auto"),
            Weights::Paper => s.serialize_str("paper"),
            Weights::Manual(w) => w.iter().map(|(p, v)| (p.name(), v)).collect::<BTreeMap<_, _>>().serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for Weights {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Weights, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Table {
            variation: f64,
            slowness: f64,
            inertia: f64,
            inertia_abs: f64,
            conservation: f64,
            controllability: f64,
        }
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Weights;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("\"paper\", \"auto\" or a table of the six prior weights")
            }
            fn visit_str<E: serde::de::Error>(self, s: &str) -> std::result::Result<Weights, E> {
                match s {
                    "auto" => Ok(Weights::Auto),
                    "paper" => Ok(Weights::Paper),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(s), &self)),
                }
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, m: A) -> std::result::Result<Weights, A::Error> {
                let t = Table::deserialize(serde::de::value::MapAccessDeserializer::new(m))?;
                let w = [t.variation, t.slowness, t.inertia, t.inertia_abs, t.conservation, t.controllability];
                Ok(Weights::Manual(Prior::ALL.into_iter().zip(w).collect()))
            }
        }
        d.deserialize_any(V)
    }
}

// ---------------------------------------------------------------------------------------
// Data and mini-batches

/// Episodes in memory, split into training and validation sets.
pub struct TrainData {
    pub task: Task,
    pub size: usize,
    pub train: Vec<Episode>,
    pub validation: Vec<Episode>,
}

impl TrainData {
    pub fn load(dir: &Path, cfg: &TrainConfig) -> Result<TrainData> {
        let ds = Dataset::open(dir)?;
        let episodes = ds.read_all()?;
        TrainData::new(ds.info.collect.task, episodes, cfg).with_context(|| format!("training data {}", dir.display()))
    }

    pub fn new(task: Task, mut episodes: Vec<Episode>, cfg: &TrainConfig) -> Result<TrainData> {
        ensure!(!episodes.is_empty(), "no episodes");
        let size = episodes[0].size;
        for e in &episodes {
            ensure!(
                e.steps >= cfg.sequence_length,
                "episode {} has {} steps, shorter than train.sequence_length = {}",
                e.id,
                e.steps,
                cfg.sequence_length
            );
            ensure!(e.size == size && e.size > 0, "episode {} has images of {} px, others {} px", e.id, e.size, size);
        }
        // A seeded shuffle picks the held-out episodes.
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x76616c);
        for i in (1..episodes.len()).rev() {
            episodes.swap(i, rng.random_range(0..=i));
        }
        let n_val = if episodes.len() >= 2 {
            ((episodes.len() as f64 * cfg.validation_fraction).round() as usize).min(episodes.len() - 1)
        } else {
            0
        };
        let validation = episodes.split_off(episodes.len() - n_val);
        Ok(TrainData { task, size, train: episodes, validation })
    }
}

/// B sequences of T consecutive steps: images (B*T) x H x W x 3 in [0, 1], actions B x T x A.
pub struct Batch {
    pub images: Tensor,
    pub actions: Tensor,
    pub noise: Tensor,
}

/// The mini-batch of step `step` is a pure function of (seed, step, stream), so a resumed
/// run sees exactly the batches the uninterrupted run would have.
pub fn sample_batch(episodes: &[Episode], cfg: &TrainConfig, stream: u64, step: u64, device: &Device) -> Result<Batch> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(stream.wrapping_mul(1 << 40).wrapping_add(step));
    let (b, t) = (cfg.batch_sequences, cfg.sequence_length);
    let (size, adim) = (episodes[0].size, episodes[0].action_dim);
    let frame = size * size;
    let mut images = vec![0f32; b * t * 3 * frame];
    let mut actions = Vec::with_capacity(b * t * adim);
    for s in 0..b {
        let ep = &episodes[rng.random_range(0..episodes.len())];
        let start = rng.random_range(0..=ep.steps - t);
        for k in 0..t {
            // HWC u8 -> HWC f32 in [0, 1].
            let dst = &mut images[(s * t + k) * 3 * frame..(s * t + k + 1) * 3 * frame];
            for (d, &p) in dst.iter_mut().zip(ep.image(start + k)) {
                *d = p as f32 * (1.0 / 255.0);
            }
            actions.extend(ep.action(start + k).iter().map(|&a| a as f32));
        }
    }
    let noise: Vec<f32> = (0..b * t * cfg.state_dim).map(|_| StandardNormal.sample(&mut rng)).collect::<Vec<f32>>();
    Ok(Batch {
        images: Tensor::from_vec(images, (b * t, size, size, 3), device)?,
        actions: Tensor::from_vec(actions, (b, t, adim), device)?,
        noise: (Tensor::from_vec(noise, (b, t, cfg.state_dim), device)? * cfg.noise_std)?,
    })
}

const TRAIN_STREAM: u64 = 1;
const VALIDATION_STREAM: u64 = 2;

// ---------------------------------------------------------------------------------------
// One training step

/// Adam (Kingma & Ba), written out so its state can be checkpointed.
pub struct Adam {
    pub lr: f64,
    pub t: u64,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl Adam {
    pub(crate) const B1: f64 = 0.9;
    pub(crate) const B2: f64 = 0.999;
    pub(crate) const EPS: f64 = 1e-8;

    pub fn new(params: &[(String, Var)], lr: f64) -> Result<Adam> {
        let zeros = || params.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>();
        Ok(Adam { lr, t: 0, m: zeros()?, v: zeros()? })
    }

    pub fn step(&mut self, params: &[(String, Var)], grads: &GradStore) -> Result<()> {
        self.t += 1;
        let (c1, c2) = (1.0 - Self::B1.powi(self.t as i32), 1.0 - Self::B2.powi(self.t as i32));
        for (i, (_, var)) in params.iter().enumerate() {
            // Gradients can carry an op history (they are built from the variables); detached,
            // the moments do not chain every step's graph into the next one.
            let Some(g) = grads.get(var).map(|g| g.detach()) else { continue };
            if g.device().is_cpu() && g.dtype() == DType::F32 {
                self.fused_step(i, var, &g, (c1, c2))?;
                continue;
            }
            self.m[i] = ((&self.m[i] * Self::B1)? + (&g * (1.0 - Self::B1))?)?.detach();
            self.v[i] = ((&self.v[i] * Self::B2)? + (g.sqr()? * (1.0 - Self::B2))?)?.detach();
            let update = ((&self.m[i] / c1)? / ((&self.v[i] / c2)?.sqrt()? + Self::EPS)?)?;
            var.set(&(var.as_tensor().detach() - (update * self.lr)?)?)?;
        }
        Ok(())
    }

    /// The same update as the tensor ops above, in one pass over f32 slices on the CPU (the
    /// ops above allocate and sweep each parameter-sized tensor ten times), large parameters
    /// in parallel chunks: every element is updated alone, so the bits do not depend on the
    /// split. (On one thread this was ~8% of a 32 x 32 step.)
    fn fused_step(&mut self, i: usize, var: &Var, g: &Tensor, (c1, c2): (f64, f64)) -> Result<()> {
        use crate::conv::with_slice;
        use rayon::prelude::*;
        const CHUNK: usize = 1 << 14;
        let (b1, b2, eps, lr) = (Self::B1 as f32, Self::B2 as f32, Self::EPS as f32, self.lr as f32);
        let (c1, c2) = (c1 as f32, c2 as f32);
        let n = g.elem_count();
        let (mut m, mut v, mut p) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        // Elements o.. of the inputs into the output chunks (zipped: no index checks).
        let update = |o: usize, (g, m0, v0, p0): (&[f32], &[f32], &[f32], &[f32]), (m, v, p): Out| {
            let ins = g[o..].iter().zip(&m0[o..]).zip(&v0[o..]).zip(&p0[o..]);
            let outs = m.iter_mut().zip(v.iter_mut()).zip(p.iter_mut());
            for ((((g, m0), v0), p0), ((m, v), p)) in ins.zip(outs) {
                let mk = b1 * m0 + (1.0 - b1) * g;
                let vk = b2 * v0 + (1.0 - b2) * g * g;
                m.write(mk);
                v.write(vk);
                p.write(p0 - lr * ((mk / c1) / ((vk / c2).sqrt() + eps)));
            }
        };
        type Out<'a> = (&'a mut [MaybeUninit<f32>], &'a mut [MaybeUninit<f32>], &'a mut [MaybeUninit<f32>]);
        with_slice(g, |g| {
            with_slice(&self.m[i], |m0| {
                with_slice(&self.v[i], |v0| {
                    with_slice(var.as_tensor(), |p0| {
                        let ins = (g, m0, v0, p0);
                        let (ms, vs, ps) = (
                            &mut m.spare_capacity_mut()[..n],
                            &mut v.spare_capacity_mut()[..n],
                            &mut p.spare_capacity_mut()[..n],
                        );
                        if n < 2 * CHUNK {
                            update(0, ins, (ms, vs, ps));
                        } else {
                            let chunks =
                                ms.par_chunks_mut(CHUNK).zip(vs.par_chunks_mut(CHUNK)).zip(ps.par_chunks_mut(CHUNK));
                            chunks.enumerate().for_each(|(c, ((m, v), p))| update(c * CHUNK, ins, (m, v, p)));
                        }
                        Ok(())
                    })
                })
            })
        })?;
        // SAFETY: `update` wrote each of the first n elements of all three (the chunks cover 0..n).
        unsafe {
            m.set_len(n);
            v.set_len(n);
            p.set_len(n);
        }
        let (shape, device) = (var.shape().clone(), var.device().clone());
        self.m[i] = Tensor::from_vec(m, shape.clone(), &device)?;
        self.v[i] = Tensor::from_vec(v, shape.clone(), &device)?;
        var.set(&Tensor::from_vec(p, shape, &device)?)?;
        Ok(())
    }
}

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

pub(crate) fn weighted_sum(losses: &[(Prior, Tensor)], weights: &BTreeMap<Prior, f64>) -> Result<Tensor> {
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
    /// inactive.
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
    pub task: Task,
    pub enc: Encoder,
    pub adam: Adam,
    pub progress: Progress,
    pub device: Device,
}

impl Trainer {
    pub fn new(cfg: TrainConfig, task: Task, image_size: usize, device: Device) -> Result<Trainer> {
        let cfg = cfg.resolve(task);
        cfg.validate(task)?;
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
    /// the states have formed: after `auto_warmup` steps of phase 1 for slowness, after the
    /// alpha ramp for the velocity priors.
    fn auto_weights(&mut self, norms: &BTreeMap<Prior, f64>) {
        let Some(&variation) = norms.get(&Prior::Variation) else { return };
        let m = self.cfg.active(self.task).iter().filter(|p| **p != Prior::Variation).count().max(1);
        let reference = variation / m as f64;
        let warming = self.progress.phase == 1 && self.progress.step < self.cfg.auto_warmup as u64;
        let ramping = self.alpha() < self.cfg.alpha;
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
        self.cfg.weights == Weights::Auto
            && losses.iter().any(|(p, _)| {
                let waiting = warming || (p.needs_velocity() && self.alpha() < self.cfg.alpha);
                let unset = !self.progress.weights.contains_key(p);
                *p != Prior::Variation
                    && (unset || !waiting)
                    && self.progress.calibration.get(p).is_none_or(|c| c.1 < self.cfg.auto_calibration)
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
        let active = self.cfg.active(self.task);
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
            let ls = losses(&self.enc, &batch, self.alpha(), &self.cfg.active(self.task))?;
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

/// The fixed frames snapshots encode: the first `n` frames of the held-out episodes (of the
/// training episodes when none are held out), in episode order.
pub fn snapshot_episodes(data: &TrainData, n: usize) -> Vec<(&Episode, usize)> {
    let eps = if data.validation.is_empty() { &data.train } else { &data.validation };
    eps.iter().flat_map(|e| (0..e.steps).map(move |t| (e, t))).take(n).collect()
}

fn snapshot_frames(data: &TrainData, n: usize, device: &Device) -> Result<Option<Tensor>> {
    let frames = snapshot_episodes(data, n);
    if frames.is_empty() {
        return Ok(None);
    }
    let px: Vec<f32> = frames.iter().flat_map(|(e, t)| e.image(*t).iter().map(|&v| v as f32 / 255.0)).collect();
    Ok(Some(Tensor::from_vec(px, (frames.len(), data.size, data.size, 3), device)?))
}

/// Snapshots as Parquet: one row per (snapshot, frame): train_step, alpha, episode, step,
/// reward, p_0..p_{k-1}.
pub fn write_snapshots(path: &Path, data: &TrainData, cfg: &TrainConfig, snaps: &[Snapshot]) -> Result<()> {
    use arrow_array::{ArrayRef, Float32Array, Float64Array, RecordBatch, UInt32Array, UInt64Array};
    use std::sync::Arc;
    let frames = snapshot_episodes(data, cfg.snapshot_frames);
    let k = cfg.state_dim;
    let rows = || snaps.iter().flat_map(|s| frames.iter().enumerate().map(move |(i, f)| (s, i, f)));
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("train_step".into(), Arc::new(UInt64Array::from_iter_values(rows().map(|(s, _, _)| s.step)))),
        ("alpha".into(), Arc::new(Float64Array::from_iter_values(rows().map(|(s, _, _)| s.alpha)))),
        ("episode".into(), Arc::new(UInt32Array::from_iter_values(rows().map(|(_, _, (e, _))| e.id)))),
        ("step".into(), Arc::new(UInt32Array::from_iter_values(rows().map(|(_, _, (_, t))| *t as u32)))),
        ("reward".into(), Arc::new(Float64Array::from_iter_values(rows().map(|(_, _, (e, t))| e.rewards[*t])))),
    ];
    for d in 0..k {
        cols.push((format!("p_{d}"), Arc::new(Float32Array::from_iter_values(rows().map(|(s, i, _)| s.p[i * k + d])))));
    }
    crate::dataset::write_parquet(path, &RecordBatch::try_from_iter(cols)?, &[])
}

// ---------------------------------------------------------------------------------------
// Outputs: model.safetensors, config.json, log.parquet, snapshots.parquet, checkpoint.safetensors

pub const MODEL: &str = "model.safetensors";
pub const CONFIG: &str = "config.json";
pub const LOG: &str = "log.parquet";
pub const SNAPSHOTS: &str = "snapshots.parquet";
pub const CHECKPOINT: &str = "checkpoint.safetensors";

/// What `config.json` (and the model's metadata) records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainRecord {
    pub format: String,
    pub task: Task,
    pub image_size: usize,
    pub data_collect: serde_json::Value,
    /// Fingerprints of the pipeline stages trained on (empty outside a pipeline).
    pub inputs: BTreeMap<String, String>,
    pub config: TrainConfig,
    pub versions: BTreeMap<String, String>,
}

impl Trainer {
    pub fn record(&self, data_dir: &Path) -> Result<TrainRecord> {
        let collect = crate::dataset::read_dataset_info(data_dir)
            .map(|i| serde_json::to_value(i.collect))
            .unwrap_or(Ok(serde_json::Value::Null))?;
        Ok(TrainRecord {
            format: "pve-train/1".into(),
            task: self.task,
            image_size: self.enc.shape.image_size,
            data_collect: collect,
            inputs: BTreeMap::new(),
            config: self.cfg.clone(),
            versions: crate::versions(),
        })
    }

    fn metadata(&self, record: &TrainRecord) -> Result<HashMap<String, String>> {
        let mut m = HashMap::new();
        m.insert("format".into(), "pve-encoder/1".into());
        m.insert("image_size".into(), self.enc.shape.image_size.to_string());
        m.insert("state_dim".into(), self.enc.shape.state_dim.to_string());
        m.insert("alpha".into(), self.cfg.alpha.to_string());
        m.insert("task".into(), self.task.name().into());
        m.insert("seed".into(), self.cfg.seed.to_string());
        m.insert(
            "input".into(),
            "N x H x W x 3 float32 RGB in [0, 1] (NHWC); features flatten in (C, H, W) order".into(),
        );
        m.insert("record".into(), serde_json::to_string(record)?);
        Ok(m)
    }

    pub fn save_checkpoint(&self, path: &Path, record: &TrainRecord) -> Result<()> {
        let mut tensors = HashMap::new();
        for (i, (name, var)) in self.enc.params.iter().enumerate() {
            tensors.insert(format!("param/{name}"), var.as_tensor().clone());
            tensors.insert(format!("adam_m/{name}"), self.adam.m[i].clone());
            tensors.insert(format!("adam_v/{name}"), self.adam.v[i].clone());
        }
        let mut meta = self.metadata(record)?;
        meta.insert("progress".into(), serde_json::to_string(&self.progress)?);
        meta.insert("adam_t".into(), self.adam.t.to_string());
        // The training code's hash, in the checkpoint only: a checkpoint from other code is not
        // resumed, while the finished model records what it computed, not the text that did.
        meta.insert("code".into(), crate::code_hash::TRAIN.into());
        save_safetensors(path, &tensors, meta)
    }

    /// Restores a checkpoint written by the same config (anything else is an error).
    pub fn load_checkpoint(&mut self, path: &Path, record: &TrainRecord) -> Result<()> {
        let ctx = || format!("checkpoint {} is missing or corrupt", path.display());
        let bytes = std::fs::read(path).with_context(ctx)?;
        let (_, st) = safetensors::SafeTensors::read_metadata(&bytes).with_context(ctx)?;
        let meta = st.metadata().clone().with_context(ctx)?;
        let saved: TrainRecord = serde_json::from_str(meta.get("record").with_context(ctx)?).with_context(ctx)?;
        ensure!(
            serde_json::to_value(&saved.config)? == serde_json::to_value(&record.config)?
                && saved.image_size == record.image_size
                && saved.task == record.task
                && saved.data_collect == record.data_collect
                && meta.get("code").map(String::as_str) == Some(crate::code_hash::TRAIN)
                && saved.inputs == record.inputs,
            "checkpoint {} was written with another configuration, dataset or code: remove it or train without --resume",
            path.display()
        );
        let tensors = candle_core::safetensors::load_buffer(&bytes, &self.device).with_context(ctx)?;
        for (i, (name, var)) in self.enc.params.iter().enumerate() {
            let get = |k: String| tensors.get(&k).cloned().with_context(|| format!("{}: tensor {k} missing", ctx()));
            var.set(&get(format!("param/{name}"))?)?;
            self.adam.m[i] = get(format!("adam_m/{name}"))?;
            self.adam.v[i] = get(format!("adam_v/{name}"))?;
        }
        self.adam.t = meta.get("adam_t").and_then(|t| t.parse().ok()).with_context(ctx)?;
        self.progress = serde_json::from_str(meta.get("progress").with_context(ctx)?).with_context(ctx)?;
        Ok(())
    }
}

/// Whether `path` is a readable checkpoint written with `cfg`, on the dataset in `data_dir`,
/// by this training code (used to resume interrupted pipeline runs).
pub fn checkpoint_matches(path: &Path, cfg: &TrainConfig, data_dir: &Path, inputs: &BTreeMap<String, String>) -> bool {
    let read = || -> Option<bool> {
        let bytes = std::fs::read(path).ok()?;
        let (_, st) = safetensors::SafeTensors::read_metadata(&bytes).ok()?;
        let saved: TrainRecord = serde_json::from_str(st.metadata().as_ref()?.get("record")?).ok()?;
        let data = serde_json::to_value(crate::dataset::read_dataset_info(data_dir).ok()?.collect).ok()?;
        let same_cfg =
            serde_json::to_value(&saved.config).ok()? == serde_json::to_value(cfg.clone().resolve(saved.task)).ok()?;
        let same_code = st.metadata().as_ref()?.get("code").map(String::as_str) == Some(crate::code_hash::TRAIN);
        Some(same_cfg && saved.data_collect == data && same_code && &saved.inputs == inputs)
    };
    read().unwrap_or(false)
}

pub struct TrainOptions {
    pub resume: bool,
    pub progress: bool,
    /// Recorded in checkpoints so that only a run on the same inputs resumes from them.
    pub inputs: BTreeMap<String, String>,
}

pub struct TrainReport {
    pub steps: u64,
    pub phase1_steps: u64,
    pub seconds: f64,
    /// The last validation loss (at the weights then trained).
    pub final_val: Option<f64>,
}

/// `pve train`: data directory in, model directory out (model, config, log).
pub fn train(data_dir: &Path, out: &Path, cfg: &TrainConfig, opts: &TrainOptions) -> Result<TrainReport> {
    let info = Dataset::open(data_dir)?.info;
    let task = info.collect.task;
    let cfg = &cfg.clone().resolve(task);
    cfg.validate(task)?;
    prepare_out(out, opts.resume)?;
    let data = TrainData::load(data_dir, cfg)?;
    let mut trainer = Trainer::new(cfg.clone(), task, data.size, default_device()?)?;
    let mut record = trainer.record(data_dir)?;
    record.inputs = opts.inputs.clone();
    let ckpt = out.join(CHECKPOINT);
    if opts.resume && ckpt.exists() {
        trainer.load_checkpoint(&ckpt, &record)?;
    } else if opts.resume {
        bail!("--resume: no checkpoint in {}", out.display());
    }
    let bar = progress_bar(opts.progress, cfg);
    trainer.run(
        &data,
        |row| {
            bar.set_position(row.step);
            bar.set_message(format!("phase {} alpha {:.2} loss {:.4}", row.phase, row.alpha, row.total));
        },
        |t| t.save_checkpoint(&ckpt, &record),
    )?;
    bar.finish_and_clear();

    write_log(&out.join(LOG), &trainer.progress.log)?;
    if cfg.snapshot_every > 0 {
        write_snapshots(&out.join(SNAPSHOTS), &data, cfg, &trainer.progress.snapshots)?;
    }
    crate::mcap_file::write_bytes(&out.join(CONFIG), serde_json::to_string_pretty(&record)? + "\n")?;
    // The model is written last: its presence marks a finished training.
    save_safetensors(&out.join(MODEL), &trainer.enc.tensors(), trainer.metadata(&record)?)?;
    if ckpt.exists() {
        std::fs::remove_file(&ckpt)?;
    }
    let p = &trainer.progress;
    Ok(TrainReport {
        steps: p.step,
        phase1_steps: if p.phase == 2 { p.phase_start } else { p.step },
        seconds: p.wall_s,
        final_val: p.log.iter().rev().find_map(|r| r.val_total),
    })
}

fn prepare_out(out: &Path, resume: bool) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create output directory {}", out.display()))?;
    if !resume {
        let n = std::fs::read_dir(out)?.count();
        ensure!(
            n == 0,
            "output directory {} is not empty: remove it, choose another --out, or pass --resume",
            out.display()
        );
    }
    Ok(())
}

pub fn default_device() -> Result<Device> {
    #[cfg(feature = "cuda")]
    {
        return Ok(Device::new_cuda(0)?);
    }
    #[allow(unreachable_code)]
    Ok(Device::Cpu)
}

fn progress_bar(show: bool, cfg: &TrainConfig) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new((cfg.phase1.max_steps + cfg.phase2.max_steps) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} train step {pos} (max {len}) {msg} [{elapsed}]")
            .expect("valid template"),
    );
    bar
}

/// The training log as Parquet: one row per logged step, wide (one column per prior and
/// quantity), nulls where a prior was inactive or a quantity not measured.
pub fn write_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch, UInt8Array, UInt64Array};
    use std::sync::Arc;
    let f64s =
        |f: &dyn Fn(&LogRow) -> Option<f64>| -> ArrayRef { Arc::new(rows.iter().map(f).collect::<Float64Array>()) };
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("step".into(), Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.step)))),
        ("phase".into(), Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.phase)))),
        ("alpha".into(), f64s(&|r| Some(r.alpha))),
        ("lr".into(), f64s(&|r| Some(r.lr))),
        ("wall_s".into(), f64s(&|r| Some(r.wall_s))),
        ("total".into(), f64s(&|r| Some(r.total))),
        ("val_total".into(), f64s(&|r| r.val_total)),
    ];
    for (i, p) in Prior::ALL.iter().enumerate() {
        cols.push((p.name().into(), f64s(&|r| r.value[i])));
        cols.push((format!("{}_weight", p.name()), f64s(&|r| Some(r.weight[i]))));
        cols.push((format!("{}_grad_norm", p.name()), f64s(&|r| r.grad_norm[i])));
    }
    let batch = RecordBatch::try_from_iter(cols)?;
    crate::dataset::write_parquet(path, &batch, &[])
}

/// Reads `log.parquet` back into rows (tests, viz).
pub fn read_log(path: &Path) -> Result<Vec<BTreeMap<String, Option<f64>>>> {
    use arrow_array::Array;
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)?.build()?;
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch?;
        let schema = batch.schema();
        for i in 0..batch.num_rows() {
            let mut row = BTreeMap::new();
            for (c, field) in schema.fields().iter().enumerate() {
                let col = arrow_cast(batch.column(c))?;
                row.insert(field.name().clone(), if col.is_null(i) { None } else { Some(col.value(i)) });
            }
            rows.push(row);
        }
    }
    Ok(rows)
}

fn arrow_cast(a: &arrow_array::ArrayRef) -> Result<arrow_array::Float64Array> {
    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, UInt8Type, UInt64Type};
    Ok(match a.data_type() {
        arrow_schema::DataType::Float64 => a.as_primitive::<Float64Type>().clone(),
        arrow_schema::DataType::UInt64 => a.as_primitive::<UInt64Type>().iter().map(|v| v.map(|x| x as f64)).collect(),
        arrow_schema::DataType::UInt8 => a.as_primitive::<UInt8Type>().iter().map(|v| v.map(|x| x as f64)).collect(),
        t => bail!("unexpected column type {t}"),
    })
}
