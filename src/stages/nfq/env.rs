//! The task under control from one state source: the simulator stepped with NFQ's discrete
//! actions, each observation rendered and encoded (or read from the simulator), standardised.

use anyhow::{Result, bail};
use candle_core::{DType, Device, Tensor};
use rand_chacha::ChaCha8Rng;

use crate::data::sim::Simulator;
use crate::data::task::Task;
use crate::model::encoder::Encoder;
use crate::stages::nfq::algorithm::{Env, NfqConfig, Outcome};

/// How an environment turns the simulator's state into NFQ's input.
pub enum View<'a> {
    Encoder {
        enc: &'a Encoder,
        alpha: f64,
    },
    TrueState,
    /// The probe's two-frame floor as a state: the true positions at the decision's last
    /// frame and their change since the frame before, taken where an encoder's two frames are.
    /// `angles` (the `two_frames_angle` source): each angle's change is the angle turned
    /// between the two frames, one value, instead of the change of its cos and sin.
    TwoFrames {
        angles: bool,
    },
}

/// How the `two_frames_angle` state measures the change of each position target over two
/// frames: a `cos_n`, `sin_n` pair is the angle n, changed by the angle turned (radians);
/// any other target by its difference. One (name, index of its first target, is an angle)
/// per change.
pub fn changes(positions: &[&str]) -> Vec<(String, usize, bool)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < positions.len() {
        let angle = positions[i].strip_prefix("cos_").filter(|n| positions.get(i + 1) == Some(&&*format!("sin_{n}")));
        match angle {
            Some(n) => {
                out.push((format!("{n}_change"), i, true));
                i += 2;
            }
            None => {
                out.push((format!("{}_change", positions[i]), i, false));
                i += 1;
            }
        }
    }
    out
}

/// The changes of [`changes`] from the positions at a frame (`now`) and the frame before.
pub fn angle_changes(positions: &[&str], now: &[f32], before: &[f32]) -> Vec<f32> {
    let f = |v: &[f32], i: usize| v[i] as f64;
    changes(positions)
        .iter()
        .map(|&(_, i, angle)| match angle {
            // The signed angle from (cos, sin) before to (cos, sin) now.
            true => (f(before, i) * f(now, i + 1) - f(before, i + 1) * f(now, i))
                .atan2(f(before, i) * f(now, i) + f(before, i + 1) * f(now, i + 1)) as f32,
            false => now[i] - before[i],
        })
        .collect()
}

/// `NfqConfig::cross_products` of a state [s_p; s_v] with one velocity per position:
/// s_p,i s_v,j - s_p,j s_v,i for every pair i < j, in the order (0, 1), (0, 2), .., (1, 2), ..
pub fn cross_products(state: &[f32]) -> Vec<f32> {
    let (p, v) = state.split_at(state.len() / 2);
    let mut out = Vec::with_capacity(p.len() * p.len().saturating_sub(1) / 2);
    for i in 0..p.len() {
        for j in i + 1..p.len() {
            out.push(p[i] * v[j] - p[j] * v[i]);
        }
    }
    out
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
    /// `cost = "goal"`: (goal_angle, goal_cost); None: the paper's `1 - reward`.
    goal: Option<(f64, f64)>,
    horizon_terminal: bool,
    /// The goal region's half-width (hint-to-goal states).
    goal_angle: f64,
    /// `NfqConfig::previous_action`: each state ends with the values of the action held over
    /// the decision it ends.
    previous_action: bool,
    /// `NfqConfig::cross_products`, where the view's state is [s_p; s_v] with one velocity per
    /// position (the encoders', `two_frames`).
    cross_products: bool,
}

impl<'a> TaskEnv<'a> {
    /// `stats`: per-dimension mean and std of the source's states (standardisation).
    pub fn new(sim: &'a mut Simulator, view: View<'a>, cfg: &NfqConfig, stats: (Vec<f32>, Vec<f32>)) -> TaskEnv<'a> {
        let task = sim.task();
        let (decisions, repeat) = cfg.decisions(task);
        let positions_and_velocities = matches!(view, View::Encoder { .. } | View::TwoFrames { angles: false });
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
            goal: (cfg.cost == "goal").then_some((cfg.goal_angle, cfg.goal_cost)),
            horizon_terminal: cfg.horizon_terminal(),
            goal_angle: cfg.goal_angle,
            previous_action: cfg.previous_action,
            cross_products: cfg.cross_products && positions_and_velocities,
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

    /// The state observed from (qpos, qvel): an encoder sees it over two frames one control
    /// step apart (the action 0 held between them), so its first velocity state is measured,
    /// not assumed 0 as at the control start.
    fn observe_from(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f32>> {
        self.sim.reset(qpos, qvel);
        let state = match self.view {
            View::TrueState => self.true_state(),
            View::TwoFrames { .. } => {
                let prev = self.true_positions();
                self.sim.step(&vec![0.0; self.task.action_dim()]);
                self.two_frames(&prev)
            }
            View::Encoder { alpha, .. } => {
                self.sim.render_into(&mut self.frames)?;
                self.sim.step(&vec![0.0; self.task.action_dim()]);
                self.sim.render_into(&mut self.frames)?;
                let sp = self.encode()?;
                let (prev, now) = sp.split_at(sp.len() / 2);
                let sv = crate::model::priors::velocity_of(now, prev, alpha);
                self.prev_sp = now.to_vec();
                [now.to_vec(), sv].concat()
            }
        };
        Ok(self.observation(state, None))
    }

    /// The simulator's state as the task's probe targets (the `true_state` source).
    fn true_state(&self) -> Vec<f32> {
        self.task.targets(self.sim.qpos(), self.sim.qvel()).iter().map(|&v| v as f32).collect()
    }

    /// The task's position targets now (the `two_frames` source's s_p).
    fn true_positions(&self) -> Vec<f32> {
        let mut p = self.true_state();
        p.truncate(self.task.position_targets());
        p
    }

    /// [p; p - prev] from the positions now and at the frame before (`two_frames`; with
    /// `angles`, [p; angle_changes]).
    fn two_frames(&mut self, prev: &[f32]) -> Vec<f32> {
        let now = self.true_positions();
        let change = match self.view {
            View::TwoFrames { angles: true } => {
                angle_changes(&self.task.target_names()[..self.task.position_targets()], &now, prev)
            }
            _ => now.iter().zip(prev).map(|(a, b)| a - b).collect::<Vec<_>>(),
        };
        self.prev_sp = now.clone();
        [now, change].concat()
    }

    /// NFQ's input: the state standardised, then its `cross_products`, then with
    /// `previous_action` the values of the action held over the decision that led to it
    /// (`None`, at a start: zeros, for nothing or the zero action was held before its frames).
    fn observation(&self, mut s: Vec<f32>, action: Option<usize>) -> Vec<f32> {
        for (i, v) in s.iter_mut().enumerate() {
            *v = (*v - self.mean[i]) / self.std[i];
        }
        if self.cross_products {
            let c = cross_products(&s);
            s.extend(c);
        }
        if self.previous_action {
            let held = action.map_or(vec![0.0; self.task.action_dim()], |a| self.actions[a].clone());
            s.extend(held.iter().map(|&v| v as f32));
        }
        s
    }
}

impl Env for TaskEnv<'_> {
    fn state_dim(&self) -> usize {
        let k = self.mean.len() / 2;
        let crossed = if self.cross_products { k * k.saturating_sub(1) / 2 } else { 0 };
        self.mean.len() + crossed + if self.previous_action { self.task.action_dim() } else { 0 }
    }
    fn n_actions(&self) -> usize {
        self.actions.len()
    }
    fn horizon(&self) -> usize {
        self.decisions
    }
    fn max_cost(&self) -> f64 {
        (self.decisions * self.repeat) as f64 * self.goal.map_or(1.0, |(_, c)| c)
    }
    fn horizon_terminal(&self) -> bool {
        self.horizon_terminal
    }

    fn reset(&mut self) -> Result<Vec<f32>> {
        let (qpos, qvel) = self.task.control_start();
        self.sim.reset(&qpos, &qvel);
        let state = match self.view {
            View::TrueState => self.true_state(),
            View::TwoFrames { .. } => {
                let now = self.true_positions();
                self.two_frames(&now)
            }
            View::Encoder { .. } => {
                self.sim.render_into(&mut self.frames)?;
                let sp = self.encode()?;
                let k = sp.len();
                self.prev_sp = sp.clone();
                [sp, vec![0.0; k]].concat()
            }
        };
        Ok(self.observation(state, None))
    }

    /// From a random state (see `observe_from`).
    fn reset_random(&mut self, rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let (qpos, qvel) = self.task.random_start(rng);
        self.observe_from(&qpos, &qvel)
    }

    fn goal_state(&mut self, rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let (qpos, qvel) = self.task.goal_state(self.goal_angle, rng);
        self.observe_from(&qpos, &qvel)
    }

    fn step(&mut self, action: usize) -> Result<Outcome> {
        let (mut reward, mut cost) = (0.0, 0.0);
        let (render, two_frames) =
            (matches!(self.view, View::Encoder { .. }), matches!(self.view, View::TwoFrames { .. }));
        let mut before_last = None; // `two_frames`: the positions at the decision's last frame but one
        for i in 0..self.repeat {
            self.sim.step(&self.actions[action]);
            let r = self.task.reward(self.sim.qpos(), self.sim.qvel());
            reward += r;
            if let Some((angle, c)) = self.goal {
                cost += if self.task.in_goal(self.sim.qpos(), angle) { 0.0 } else { c };
            }
            // Only the last two frames of the decision make its state.
            if render && i + 2 >= self.repeat {
                self.sim.render_into(&mut self.frames)?;
            }
            if two_frames && i + 2 == self.repeat {
                before_last = Some(self.true_positions());
            }
        }
        let state = match self.view {
            View::TrueState => self.true_state(),
            View::TwoFrames { .. } => {
                let prev = before_last.unwrap_or_else(|| self.prev_sp.clone());
                self.two_frames(&prev)
            }
            View::Encoder { alpha, .. } => {
                let sp = self.encode()?;
                let k = sp.len() / if self.repeat >= 2 { 2 } else { 1 };
                let (prev, now) = if self.repeat >= 2 { sp.split_at(k) } else { (&self.prev_sp[..], &sp[..]) };
                let sv = crate::model::priors::velocity_of(now, prev, alpha);
                let now = now.to_vec();
                self.prev_sp = now.clone();
                [now, sv].concat()
            }
        };
        // The paper's reading: the reward shifted to be non-positive, `reward - 1` per step.
        let rescaled = if self.goal.is_some() { -cost } else { reward - self.repeat as f64 };
        Ok(Outcome { state: self.observation(state, Some(action)), reward, rescaled })
    }
}
