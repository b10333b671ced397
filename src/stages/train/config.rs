//! The `[train]` section: hyperparameters, loss weights (Table 2 or "auto"), convergence.

use std::collections::BTreeMap;

use anyhow::{Result, ensure};

use serde::{Deserialize, Serialize};

use crate::data::task::{Task, TaskInfo};
use crate::model::priors::Prior;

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
    /// Table 2: pendulum and cart-pole share weights; ball in cup adds controllability. A
    /// recorded task (`None`, an imported dataset) gets the pendulum and cart-pole row, the
    /// one without controllability; config.json records the weights used.
    pub fn paper(task: Option<Task>) -> Weights {
        let w = match task {
            Some(Task::Pendulum | Task::Cartpole) | None => [1.0, 1.0, 0.1, 0.1, 0.2, 0.0],
            Some(Task::BallInCup) => [1.0, 1.0, 0.001, 0.02, 0.005, 0.5],
        };
        Weights::Manual(Prior::ALL.into_iter().zip(w).collect())
    }
}

/// auto weights: when the velocity priors (inertia, inertia_abs, conservation, controllability)
/// get their weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AutoVelocity {
    /// At weight 1 through the alpha ramp, calibrated once alpha is at its final value.
    #[default]
    AfterRamp,
    /// Calibrated at the start of phase 2 on their losses at the final alpha (the scale they
    /// will train at), then held: during the ramp they pull with the weights they will keep,
    /// scaled down by the smaller alpha, instead of at weight 1.
    RampStart,
}

impl AutoVelocity {
    fn is_default(&self) -> bool {
        *self == AutoVelocity::default()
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
    /// auto weights: when the velocity priors are calibrated (left out of config.json at its
    /// default, so configs written before the key existed keep their bytes).
    #[serde(skip_serializing_if = "AutoVelocity::is_default")]
    pub auto_velocity: AutoVelocity,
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
            auto_velocity: AutoVelocity::AfterRamp,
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
    pub fn resolve(mut self, task: impl Into<Option<Task>>) -> TrainConfig {
        if self.weights == Weights::Paper {
            self.weights = Weights::paper(task.into());
        }
        self
    }

    pub fn validate(&self, task: impl Into<TaskInfo>) -> Result<()> {
        let task = task.into();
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
            self.auto_velocity.is_default() || self.weights == Weights::Auto,
            "train.auto_velocity applies to weights = \"auto\" only; these weights are set by hand"
        );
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
            !self.active(task.builtin).contains(&Prior::Controllability) || task.action_dim <= self.state_dim,
            "controllability pairs action dimension i with state dimension i: needs state_dim >= {}",
            task.action_dim
        );
        Ok(())
    }

    /// The priors that take part: weight > 0 in manual mode; in auto mode those the task's
    /// paper weights use.
    pub fn active(&self, task: impl Into<Option<Task>>) -> Vec<Prior> {
        let table = match &self.weights {
            Weights::Manual(w) => w.clone(),
            Weights::Auto | Weights::Paper => match Weights::paper(task.into()) {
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
