//! Neural fitted Q-iteration (Riedmiller 2005), as the paper uses it ("Enabling Reinforcement
//! Learning"), readable top to bottom:
//!
//! - the Q-network is fully connected, 2 hidden layers of 250 sigmoid units, with one linear
//!   output per discrete action (one forward pass scores every action);
//! - rewards are rescaled to be non-positive (`reward - 1` per control step, so 0 is the best a
//!   step can do): Q(s, a) estimates the rescaled rewards still to come, discounted by
//!   `discount` per decision. The paper omits discounting and ends each episode with a
//!   terminal transition (preset "paper"); the state holds no time, so an undiscounted Q on a
//!   fixed horizon is an approximation, and the default preset ("tuned") discounts by 0.95
//!   and leaves the horizon out;
//! - growing batch: every epoch collects episodes with the greedy policy plus epsilon-random
//!   exploration (from the control start, or from random states of the task), adds their
//!   transitions to one batch (optionally with hint-to-goal transitions), then runs
//!   `iterations` Q-iterations (targets from the current network, then `fit_epochs`
//!   full-batch Rprop epochs, warm-started from the current weights and, with
//!   `rprop_warm_start`, from the last fit's Rprop step sizes), then evaluates the
//!   greedy policy from the control start; with `learn_from_evaluation` that episode joins
//!   the batch too, so the control start is always in the data. The paper's "We trained it
//!   two times for 30 episodes after each training epoch" is read as 2 Q-iterations of 30
//!   Rprop epochs each (both configurable).
//!
//! Targets are clamped to [-H, 0], with H the largest undiscounted return magnitude of an
//! episode (the rescaled rewards are in [-1, 0] per control step), and the network fits Q / H,
//! so its outputs stay in a sigmoid network's comfortable range.

use anyhow::{Result, ensure};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::model::full_batch::FullBatch;
use crate::model::mlp::{Activation, Mlp};
use crate::model::rprop::{Rprop, STEP_MIN};

/// A control problem with discrete actions, seen through some state representation.
pub trait Env {
    fn state_dim(&self) -> usize;
    fn n_actions(&self) -> usize;
    /// Decisions per episode.
    fn horizon(&self) -> usize;
    /// Largest magnitude of an episode's rescaled return (the clamp and scale H).
    fn max_cost(&self) -> f64;
    /// Whether an episode's last transition is terminal.
    fn horizon_terminal(&self) -> bool {
        true
    }
    /// Starts an episode from the task's control start; returns the first state.
    fn reset(&mut self) -> Result<Vec<f32>>;
    /// Starts an exploration episode from a state drawn from the task's start distribution
    /// (`NfqConfig::random_starts`); returns the first state.
    fn reset_random(&mut self, rng: &mut ChaCha8Rng) -> Result<Vec<f32>>;
    /// A state drawn from the task's goal region, nearly at rest (hint-to-goal,
    /// `NfqConfig::hints`).
    fn goal_state(&mut self, rng: &mut ChaCha8Rng) -> Result<Vec<f32>>;
    /// Applies a discrete action for one decision.
    fn step(&mut self, action: usize) -> Result<Outcome>;
}

/// What one decision led to.
#[derive(Clone, Debug)]
pub struct Outcome {
    pub state: Vec<f32>,
    /// The task's own reward summed over the decision's control steps (what curves report).
    pub reward: f64,
    /// The rescaled, non-positive reward the Q-function learns (sum of `reward - 1`).
    pub rescaled: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub state: Vec<f32>,
    pub action: usize,
    pub rescaled: f64,
    pub next: Vec<f32>,
    pub terminal: bool,
}

/// The `[nfq]` pipeline section: the experiment and NFQ's own settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NfqConfig {
    /// The defaults of `episodes_per_epoch`, `random_starts`, `discount`, `horizon_terminal`,
    /// `learn_from_evaluation` and `rprop_warm_start` (see [`PRESETS`]); keys set beside it
    /// win.
    pub preset: String,
    /// Base seed; trial i uses seed + i for every state source (same seeds across sources).
    pub seed: u64,
    /// Independent trials per state source (the paper: 50).
    pub trials: usize,
    pub epochs: usize,
    /// State sources: "trained" (the PVE), "random" (the untrained PVE), "true_state",
    /// "two_frames" (true positions and their change over the PVE's two frames),
    /// "two_frames_angle" (the same with each angle's change as the angle turned).
    pub sources: Vec<String>,
    /// Control steps per episode (default: the task's control horizon).
    pub horizon: Option<usize>,
    /// Control steps an action is held (default: the task's, 4 or 6 as in the paper).
    pub action_repeat: Option<usize>,
    pub hidden: usize,
    pub layers: usize,
    /// Q-iterations after each epoch's episodes (the paper: "two times").
    pub iterations: usize,
    /// Full-batch Rprop epochs per Q-iteration (the paper: "30").
    pub fit_epochs: usize,
    /// Exploration episodes collected per epoch (default: the preset's).
    pub episodes_per_epoch: Option<usize>,
    /// Probability of a uniformly random action in exploration episodes.
    pub epsilon: f64,
    /// Fraction of exploration episodes that start from a random state of the task (the
    /// collect stage's start distribution) instead of the control start; evaluations always
    /// start from the control start (default: the preset's; the paper: 0).
    pub random_starts: Option<f64>,
    /// Per decision; 1 = no discounting (the paper). Default: the preset's.
    pub discount: Option<f64>,
    /// Advantage learning's alpha (Baird 1999; Bellemare et al. 2016, "Increasing the Action
    /// Gap"): each target also loses alpha (max_b Q(s, b) - Q(s, a)), which leaves the greedy
    /// action's value where it is and widens the gap to the others by about 1 / (1 - alpha).
    /// Where the gap between two actions is smaller than the fit's error, the error picks the
    /// greedy action; this widens the gap instead. 0 = NFQ's own targets.
    #[serde(skip_serializing_if = "is_zero")]
    pub advantage_learning: f64,
    /// What the Q-function learns to minimise: "reward" (the paper's reading: `1 - reward` per
    /// control step) or "goal" (Riedmiller's NFQ: `goal_cost` per control step outside the
    /// task's goal region, 0 inside).
    pub cost: String,
    /// The goal region's half-width: the pole's angle from upright, in radians (ball in cup:
    /// the ball in the cup, whatever this is).
    pub goal_angle: f64,
    /// Cost per control step outside the goal region (`cost = "goal"`).
    pub goal_cost: f64,
    /// Riedmiller's hint-to-goal: per epoch, this many states drawn from the goal region
    /// (`goal_angle`) join the batch as terminal transitions with target 0 for every action,
    /// so the fit has an anchor where the cost is zero before any episode gets there.
    pub hints: usize,
    /// Whether an episode's last transition is terminal (its target is its own cost). The
    /// state holds no time, so with `discount` < 1 the horizon is better left out (false).
    /// Default: the preset's.
    pub horizon_terminal: Option<bool>,
    /// Whether each epoch's greedy evaluation episode (from the control start) joins the batch.
    /// With random starts for exploration the control start is otherwise never in the data, and
    /// a Q-function extrapolated there can prefer the action that leaves the pendulum hanging
    /// (return 0). Default: the preset's.
    pub learn_from_evaluation: Option<bool>,
    /// How each state dimension is scaled after its mean is taken off: "per_dimension" (by its
    /// own std over the training split) or "shared" (one std for all of a source's dimensions).
    pub input_scaling: String,
    /// Rprop's initial and largest step size (Riedmiller's usual: 0.1 and 50).
    pub rprop_step0: f64,
    pub rprop_step_max: f64,
    /// Rprop's smallest step size (the usual 1e-6). Rprop moves every weight by its step size
    /// whatever its gradient's magnitude, and the 250 weights into a sigmoid unit move
    /// together, so on this network most step sizes shrink to this bound within the first
    /// fit and stay there: with `rprop_warm_start` it is the fit's learning rate.
    #[serde(skip_serializing_if = "is_usual_step_min")]
    pub rprop_step_min: f64,
    /// Whether each fit goes on from the previous fit's Rprop state (every weight's step size
    /// and last gradient sign) instead of starting every step size at `rprop_step0`. A
    /// restarted Rprop's first step moves every weight by `rprop_step0` at once, which can
    /// throw a good greedy policy away after each epoch; the weights themselves are
    /// warm-started either way. Default: the preset's.
    pub rprop_warm_start: Option<bool>,
    /// Beam width of the optimal reference's search (`optimal.rs`; default: the task's, 0 =
    /// no reference).
    pub optimal_width: Option<usize>,
    /// Its state cells: the true state's targets quantised to this step.
    pub optimal_cell: f64,
    /// Whether every source's state also holds the values of the action held over the decision
    /// before (0 at a start). A velocity from two frames is the mean over the last control
    /// step, which does not show what that step's push did to the velocity at its end; this
    /// adds the push, to test whether that is what a two-frame state lacks.
    #[serde(skip_serializing_if = "is_false")]
    pub previous_action: bool,
    /// Whether the state of each source made of positions and their velocities, one velocity
    /// per position (trained, random, two_frames), also holds s_p,i s_v,j - s_p,j s_v,i for
    /// every pair i < j of its standardised positions s_p and velocities s_v. An angle held on
    /// a closed curve (cos θ and sin θ, or the PVE's positions) turns at a rate that is linear
    /// in these and s_v (on a circle: the cross product of the position from the centre with
    /// the velocity, over the squared radius), a product the Q-network's sigmoids would
    /// otherwise have to approximate. The other sources already hold the angle's own rate.
    #[serde(skip_serializing_if = "is_false")]
    pub cross_products: bool,
}

fn is_false(b: &bool) -> bool {
    !b
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_usual_step_min(m: &f64) -> bool {
    *m == STEP_MIN as f64
}

impl Default for NfqConfig {
    fn default() -> Self {
        NfqConfig {
            preset: "tuned".into(),
            seed: 0,
            trials: 5,
            epochs: 50,
            sources: SOURCES[..3].iter().map(|s| s.to_string()).collect(),
            horizon: None,
            action_repeat: None,
            hidden: 250,
            layers: 2,
            iterations: 2,
            fit_epochs: 30,
            episodes_per_epoch: None,
            epsilon: 0.1,
            random_starts: None,
            discount: None,
            advantage_learning: 0.0,
            optimal_width: None,
            optimal_cell: 0.05,
            cost: "reward".into(),
            goal_angle: 0.3,
            goal_cost: 0.01,
            hints: 0,
            horizon_terminal: None,
            learn_from_evaluation: None,
            rprop_warm_start: None,
            rprop_step0: 0.01,
            rprop_step_max: 1.0,
            rprop_step_min: STEP_MIN as f64,
            input_scaling: "per_dimension".into(),
            previous_action: false,
            cross_products: false,
        }
    }
}

/// NFQ's presets: the values of the keys a preset sets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Preset {
    pub episodes_per_epoch: usize,
    pub random_starts: f64,
    pub discount: f64,
    pub horizon_terminal: bool,
    pub learn_from_evaluation: bool,
    pub rprop_warm_start: bool,
}

/// "tuned" (the default): what comes within a few percent of the optimal reference on the
/// pendulum from the true state (`docs/nfq-experiments.md`): three exploration episodes per epoch, each from a
/// random state of the task, a discount of 0.95 per decision, no terminal horizon, the
/// greedy evaluation episode in the batch, and Rprop's step sizes carried from fit to fit.
/// "paper": the paper's literal reading: one episode per epoch from the control start, no
/// discounting, the episode's last transition terminal, Rprop restarted at every fit.
pub const PRESETS: [(&str, Preset); 2] = [
    (
        "tuned",
        Preset {
            episodes_per_epoch: 3,
            random_starts: 1.0,
            discount: 0.95,
            horizon_terminal: false,
            learn_from_evaluation: true,
            rprop_warm_start: true,
        },
    ),
    (
        "paper",
        Preset {
            episodes_per_epoch: 1,
            random_starts: 0.0,
            discount: 1.0,
            horizon_terminal: true,
            learn_from_evaluation: false,
            rprop_warm_start: false,
        },
    ),
];

/// The cost formulations NFQ knows (`NfqConfig::cost`).
pub const COSTS: [&str; 2] = ["reward", "goal"];

/// The input scalings NFQ knows (`NfqConfig::input_scaling`).
pub const SCALINGS: [&str; 2] = ["per_dimension", "shared"];

/// The state sources the nfq stage knows; all but the last two (`two_frames` and
/// `two_frames_angle`, diagnostics) by default.
pub const SOURCES: [&str; 5] = ["trained", "random", "true_state", "two_frames", "two_frames_angle"];

impl NfqConfig {
    /// The preset's values; None for an unknown preset (`validate` names it).
    pub fn preset_values(&self) -> Option<Preset> {
        PRESETS.iter().find(|(name, _)| *name == self.preset).map(|(_, p)| *p)
    }

    fn preset_or_tuned(&self) -> Preset {
        self.preset_values().unwrap_or(PRESETS[0].1)
    }

    pub fn episodes_per_epoch(&self) -> usize {
        self.episodes_per_epoch.unwrap_or(self.preset_or_tuned().episodes_per_epoch)
    }
    pub fn random_starts(&self) -> f64 {
        self.random_starts.unwrap_or(self.preset_or_tuned().random_starts)
    }
    pub fn discount(&self) -> f64 {
        self.discount.unwrap_or(self.preset_or_tuned().discount)
    }
    pub fn horizon_terminal(&self) -> bool {
        self.horizon_terminal.unwrap_or(self.preset_or_tuned().horizon_terminal)
    }
    pub fn learn_from_evaluation(&self) -> bool {
        self.learn_from_evaluation.unwrap_or(self.preset_or_tuned().learn_from_evaluation)
    }
    pub fn rprop_warm_start(&self) -> bool {
        self.rprop_warm_start.unwrap_or(self.preset_or_tuned().rprop_warm_start)
    }

    /// Fills task and preset defaults, so stamps and artifacts record the values used.
    pub fn resolve(mut self, task: crate::data::task::Task) -> NfqConfig {
        self.episodes_per_epoch = Some(self.episodes_per_epoch());
        self.random_starts = Some(self.random_starts());
        self.discount = Some(self.discount());
        self.horizon_terminal = Some(self.horizon_terminal());
        self.learn_from_evaluation = Some(self.learn_from_evaluation());
        self.rprop_warm_start = Some(self.rprop_warm_start());
        self.horizon.get_or_insert(task.control_horizon());
        self.action_repeat.get_or_insert(task.action_repeat());
        self.optimal_width.get_or_insert(task.optimal_width());
        self
    }

    /// Decisions per episode and control steps per decision (task defaults where unset).
    pub fn decisions(&self, task: crate::data::task::Task) -> (usize, usize) {
        let repeat = self.action_repeat.unwrap_or(task.action_repeat());
        (self.horizon.unwrap_or(task.control_horizon()) / repeat, repeat)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.preset_values().is_some(),
            "nfq.preset: unknown preset '{}', expected one of {}",
            self.preset,
            PRESETS.map(|(n, _)| n).join(", ")
        );
        ensure!(self.trials >= 1 && self.epochs >= 1, "nfq.trials and nfq.epochs must be at least 1");
        ensure!(!self.sources.is_empty(), "nfq.sources is empty: expected some of {}", SOURCES.join(", "));
        for (i, s) in self.sources.iter().enumerate() {
            ensure!(
                SOURCES.contains(&s.as_str()),
                "nfq.sources: unknown source '{s}', expected one of {}",
                SOURCES.join(", ")
            );
            ensure!(!self.sources[..i].contains(s), "nfq.sources: '{s}' is listed twice");
        }
        ensure!(self.action_repeat != Some(0), "nfq.action_repeat must be at least 1");
        if let (Some(h), Some(r)) = (self.horizon, self.action_repeat) {
            ensure!(h >= r, "nfq.horizon ({h}) must be at least nfq.action_repeat ({r})");
        }
        ensure!(self.hidden >= 1 && self.layers >= 1, "nfq.hidden and nfq.layers must be at least 1");
        ensure!(self.iterations >= 1 && self.fit_epochs >= 1, "nfq.iterations and nfq.fit_epochs must be at least 1");
        ensure!(self.episodes_per_epoch() >= 1, "nfq.episodes_per_epoch must be at least 1");
        ensure!((0.0..=1.0).contains(&self.epsilon), "nfq.epsilon = {}: expected 0 to 1", self.epsilon);
        ensure!(
            (0.0..=1.0).contains(&self.random_starts()),
            "nfq.random_starts = {}: expected a fraction from 0 to 1",
            self.random_starts()
        );
        let discount = self.discount();
        ensure!(discount > 0.0 && discount <= 1.0, "nfq.discount = {discount}: expected (0, 1]");
        ensure!(
            (0.0..1.0).contains(&self.advantage_learning),
            "nfq.advantage_learning = {}: expected 0 <= alpha < 1",
            self.advantage_learning
        );
        ensure!(self.optimal_cell > 0.0, "nfq.optimal_cell = {}: expected > 0", self.optimal_cell);
        ensure!(
            COSTS.contains(&self.cost.as_str()),
            "nfq.cost: unknown cost '{}', expected one of {}",
            self.cost,
            COSTS.join(", ")
        );
        ensure!(
            self.goal_angle > 0.0 && self.goal_angle < std::f64::consts::PI,
            "nfq.goal_angle = {}: the goal region must lie inside the state space, expected 0 < angle < pi",
            self.goal_angle
        );
        ensure!(
            SCALINGS.contains(&self.input_scaling.as_str()),
            "nfq.input_scaling: unknown scaling '{}', expected one of {}",
            self.input_scaling,
            SCALINGS.join(", ")
        );
        ensure!(self.goal_cost > 0.0 && self.goal_cost <= 1.0, "nfq.goal_cost = {}: expected (0, 1]", self.goal_cost);
        ensure!(
            self.rprop_step_min > 0.0
                && self.rprop_step0 >= self.rprop_step_min
                && self.rprop_step_max >= self.rprop_step0,
            "nfq.rprop_step_min = {}, nfq.rprop_step0 = {} and nfq.rprop_step_max = {}: expected 0 < step_min <= step0 <= step_max",
            self.rprop_step_min,
            self.rprop_step0,
            self.rprop_step_max
        );
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// The Q-network

/// The dense MLP with sigmoid hidden layers and one linear output per action; its outputs
/// are Q / scale.
pub struct QNet {
    pub net: Mlp,
    pub scale: f64,
    /// The fit's buffers, kept across a trial's fits.
    scratch: FullBatch,
}

impl QNet {
    /// PyTorch-style uniform initialisation from a seeded stream.
    pub fn new(d_in: usize, hidden: usize, layers: usize, n_actions: usize, scale: f64, seed: u64) -> Result<QNet> {
        let sizes: Vec<usize> = std::iter::once(d_in).chain((0..layers).map(|_| hidden)).chain([n_actions]).collect();
        let net = Mlp::new(&sizes, Activation::Sigmoid, &mut ChaCha8Rng::seed_from_u64(seed));
        Ok(QNet { net, scale, scratch: FullBatch::default() })
    }

    /// Q-values (in rescaled-return units) of `n` states, row-major n x actions.
    pub fn q_values(&self, states: &[f32], d: usize) -> Result<Vec<f32>> {
        let n = states.len() / d;
        Ok(self.net.forward(states, n).into_iter().map(|q| q * self.scale as f32).collect())
    }

    pub fn greedy(&self, state: &[f32]) -> Result<usize> {
        Ok(argmax(&self.q_values(state, state.len())?))
    }

    /// The parameters as tensors named `l<layer>.weight` (in x out) and `l<layer>.bias`.
    pub fn tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (l, ((w, b), s)) in self.net.weights.iter().zip(&self.net.biases).zip(self.net.sizes.windows(2)).enumerate()
        {
            out.push((format!("l{l}.weight"), Tensor::from_slice(w, (s[0], s[1]), &Device::Cpu)?));
            out.push((format!("l{l}.bias"), Tensor::from_slice(b, s[1], &Device::Cpu)?));
        }
        Ok(out)
    }
}

pub fn argmax(q: &[f32]) -> usize {
    // Ties go to the first action, so a policy is a pure function of the weights.
    q.iter().enumerate().fold(0, |best, (i, &v)| if v > q[best] { i } else { best })
}

/// NFQ's targets: rescaled reward plus the discounted best next Q-value (none after a terminal
/// transition), less `advantage` times the taken action's gap to the best action in its own
/// state (advantage learning; 0 = none), clamped to [-max_cost, 0], where every return lies.
pub fn targets(q: &QNet, batch: &[Transition], discount: f64, advantage: f64, max_cost: f64) -> Result<Vec<f64>> {
    if batch.is_empty() {
        return Ok(Vec::new());
    }
    let d = batch[0].next.len();
    let values = |states: Vec<f32>| q.q_values(&states, d);
    let qn = values(batch.iter().flat_map(|t| t.next.iter().copied()).collect())?;
    let a = qn.len() / batch.len();
    let best = |row: &[f32]| row.iter().copied().fold(f32::MIN, f32::max) as f64;
    // The gap is only needed, and only computed, with advantage learning.
    let qs =
        if advantage > 0.0 { values(batch.iter().flat_map(|t| t.state.iter().copied()).collect())? } else { vec![] };
    Ok(batch
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let future = if t.terminal { 0.0 } else { best(&qn[i * a..(i + 1) * a]) };
            let gap = if advantage > 0.0 {
                let here = &qs[i * a..(i + 1) * a];
                best(here) - here[t.action] as f64
            } else {
                0.0
            };
            (t.rescaled + discount * future - advantage * gap).clamp(-max_cost, 0.0)
        })
        .collect())
}

/// Full-batch iRprop- on the squared error of Q(s, a) / scale against target / scale (the
/// taken action's output only), from the network's current weights and `rprop`'s current
/// step sizes.
pub fn fit(q: &mut QNet, batch: &[Transition], targets: &[f64], epochs: usize, rprop: &mut Rprop) -> Result<f64> {
    let n = batch.len();
    let x: Vec<f32> = batch.iter().flat_map(|t| t.state.iter().copied()).collect();
    let n_actions = *q.net.sizes.last().unwrap();
    // Per transition, the action taken and its target.
    let y: Vec<(usize, f32)> = batch.iter().zip(targets).map(|(t, y)| (t.action, (y / q.scale) as f32)).collect();
    let mut loss_value = 0.0;
    for _ in 0..epochs {
        let (loss, grads) = q.scratch.gradient(&q.net, &x, n, |first, pred, grad| {
            let mut loss = 0.0;
            for (i, (p, g)) in pred.chunks(n_actions).zip(grad.chunks_mut(n_actions)).enumerate() {
                let (a, y) = y[first + i];
                let err = p[a] - y;
                loss += err * err;
                g[a] = 2.0 * err / n as f32;
            }
            loss / n as f32
        });
        loss_value = loss as f64;
        rprop.step(&mut q.net, grads);
    }
    Ok(loss_value)
}

// ---------------------------------------------------------------------------------------
// One trial: growing-batch NFQ with an evaluation per epoch

#[derive(Clone, Debug, PartialEq)]
pub struct EpochResult {
    pub epoch: usize,
    /// The greedy policy's return (the task's own reward, summed over control steps).
    pub ret: f64,
    /// Decisions the evaluation episode took.
    pub steps: usize,
    /// Transitions in the batch this epoch fitted.
    pub transitions: usize,
    /// Fit loss of the last Q-iteration (normalised units).
    pub loss: f64,
    /// Wall time since the trial began, and the part of it spent fitting (targets + Rprop);
    /// the rest is running episodes (simulation, rendering, encoding, greedy actions).
    pub seconds: f64,
    pub fit_seconds: f64,
}

/// Runs one episode, from a random start if `random_start`; with `epsilon` > 0 some actions
/// are random. Returns the transitions and the episode's return.
pub fn episode(
    env: &mut dyn Env,
    q: &QNet,
    epsilon: f64,
    random_start: bool,
    rng: &mut ChaCha8Rng,
) -> Result<(Vec<Transition>, f64)> {
    let mut s = if random_start { env.reset_random(rng)? } else { env.reset()? };
    let mut out = Vec::with_capacity(env.horizon());
    let mut ret = 0.0;
    for t in 0..env.horizon() {
        let a = if epsilon > 0.0 && rng.random::<f64>() < epsilon {
            rng.random_range(0..env.n_actions())
        } else {
            q.greedy(&s)?
        };
        let o = env.step(a)?;
        ret += o.reward;
        let terminal = t + 1 == env.horizon() && env.horizon_terminal();
        out.push(Transition { state: s, action: a, rescaled: o.rescaled, next: o.state.clone(), terminal });
        s = o.state;
    }
    Ok((out, ret))
}

/// One NFQ trial of `epochs` epochs; `on_epoch` sees each result as it is made (progress).
pub fn run_trial(
    env: &mut dyn Env,
    cfg: &NfqConfig,
    seed: u64,
    on_epoch: &mut dyn FnMut(&EpochResult),
) -> Result<(QNet, Vec<EpochResult>)> {
    let mut q = QNet::new(env.state_dim(), cfg.hidden, cfg.layers, env.n_actions(), env.max_cost(), seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1); // exploration draws, apart from the initialisation stream
    let mut batch: Vec<Transition> = Vec::new();
    let mut results = Vec::with_capacity(cfg.epochs);
    let start = std::time::Instant::now();
    let mut fit_seconds = 0.0;
    let new_rprop =
        |q: &QNet| Rprop::new(&q.net, cfg.rprop_step0 as f32, cfg.rprop_step_min as f32, cfg.rprop_step_max as f32);
    let mut rprop = new_rprop(&q);
    for epoch in 0..cfg.epochs {
        let fraction = cfg.random_starts();
        for _ in 0..cfg.episodes_per_epoch() {
            let random_start = fraction > 0.0 && rng.random::<f64>() < fraction;
            batch.extend(episode(env, &q, cfg.epsilon, random_start, &mut rng)?.0);
        }
        for _ in 0..cfg.hints {
            let g = env.goal_state(&mut rng)?;
            batch.extend((0..env.n_actions()).map(|action| Transition {
                state: g.clone(),
                action,
                rescaled: 0.0,
                next: g.clone(),
                terminal: true,
            }));
        }
        let mut loss = 0.0;
        let fit_start = std::time::Instant::now();
        for _ in 0..cfg.iterations {
            let t = targets(&q, &batch, cfg.discount(), cfg.advantage_learning, env.max_cost())?;
            if !cfg.rprop_warm_start() {
                rprop = new_rprop(&q);
            }
            loss = fit(&mut q, &batch, &t, cfg.fit_epochs, &mut rprop)?;
        }
        fit_seconds += fit_start.elapsed().as_secs_f64();
        let (eval, ret) = episode(env, &q, 0.0, false, &mut rng)?;
        let r = EpochResult {
            epoch,
            ret,
            steps: eval.len(),
            transitions: batch.len(),
            loss,
            seconds: start.elapsed().as_secs_f64(),
            fit_seconds,
        };
        on_epoch(&r);
        results.push(r);
        if cfg.learn_from_evaluation() {
            batch.extend(eval);
        }
    }
    Ok((q, results))
}
