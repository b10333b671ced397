//! An episode in memory: flat, step-major arrays, the form every later stage consumes.
//!
//! Step `t` holds the observation `o_t` (image and true state), the reward of that state, and
//! the action applied after `o_t` (held for one control step, leading to `o_{t+1}`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::data::sim::Simulator;
use crate::data::task::Task;

#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Episode id, global over the dataset.
    pub id: u32,
    pub steps: usize,
    /// Image side in pixels (0 for an episode recorded without images).
    pub size: usize,
    pub nq: usize,
    pub nv: usize,
    pub action_dim: usize,
    pub n_targets: usize,
    /// `steps * size * size * 3` RGB bytes.
    pub images: Vec<u8>,
    /// Simulation time of each step, seconds from the episode start.
    pub time: Vec<f64>,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub targets: Vec<f64>,
    pub actions: Vec<f64>,
    pub rewards: Vec<f64>,
}

impl Episode {
    pub fn image(&self, t: usize) -> &[u8] {
        let n = self.size * self.size * 3;
        &self.images[t * n..(t + 1) * n]
    }
    pub fn qpos(&self, t: usize) -> &[f64] {
        &self.qpos[t * self.nq..(t + 1) * self.nq]
    }
    pub fn qvel(&self, t: usize) -> &[f64] {
        &self.qvel[t * self.nv..(t + 1) * self.nv]
    }
    pub fn target(&self, t: usize) -> &[f64] {
        &self.targets[t * self.n_targets..(t + 1) * self.n_targets]
    }
    pub fn action(&self, t: usize) -> &[f64] {
        &self.actions[t * self.action_dim..(t + 1) * self.action_dim]
    }
}

/// The random stream of one episode: a ChaCha8 stream selected by the episode id, so any
/// episode can be regenerated alone, in any order, on any machine.
pub fn episode_rng(seed: u64, episode: u32) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(episode as u64);
    rng
}

/// Records one episode: random start (positions and velocities), then uniform random actions,
/// each held for `action_hold` control steps (the last block may be shorter). Renders only if
/// the simulator has a camera.
pub fn record(
    sim: &mut Simulator,
    seed: u64,
    id: u32,
    steps: usize,
    size: usize,
    action_hold: usize,
) -> anyhow::Result<Episode> {
    anyhow::ensure!(action_hold >= 1, "action_hold = 0: expected at least 1 control step");
    let task = sim.task();
    let mut rng = episode_rng(seed, id);
    let (qpos0, qvel0) = task.random_start(&mut rng);
    sim.reset(&qpos0, &qvel0);
    let mut ep = empty(task, id, steps, size, sim.nq(), sim.nv());
    let (lo, hi) = task.action_bounds();
    let mut action = vec![0.0; task.action_dim()];
    for t in 0..steps {
        if size > 0 {
            sim.render_into(&mut ep.images)?;
        }
        push_state(&mut ep, task, sim);
        if t % action_hold == 0 {
            for a in action.iter_mut() {
                *a = rng.random_range(lo..=hi);
            }
        }
        ep.actions.extend_from_slice(&action);
        sim.step(&action);
    }
    Ok(ep)
}

/// Replays an episode's first state and actions without rendering and returns the states the
/// simulator goes through: a check that the stored true state is what the physics produces.
pub fn resimulate(task: Task, ep: &Episode) -> anyhow::Result<Episode> {
    let mut sim = Simulator::headless(task)?;
    sim.reset(ep.qpos(0), ep.qvel(0));
    let mut out = empty(task, ep.id, ep.steps, 0, sim.nq(), sim.nv());
    for t in 0..ep.steps {
        push_state(&mut out, task, &sim);
        out.actions.extend_from_slice(ep.action(t));
        sim.step(ep.action(t));
    }
    Ok(out)
}

fn empty(task: Task, id: u32, steps: usize, size: usize, nq: usize, nv: usize) -> Episode {
    let n_targets = task.target_names().len();
    Episode {
        id,
        steps,
        size,
        nq,
        nv,
        action_dim: task.action_dim(),
        n_targets,
        images: Vec::with_capacity(steps * size * size * 3),
        time: Vec::with_capacity(steps),
        qpos: Vec::with_capacity(steps * nq),
        qvel: Vec::with_capacity(steps * nv),
        targets: Vec::with_capacity(steps * n_targets),
        actions: Vec::with_capacity(steps * task.action_dim()),
        rewards: Vec::with_capacity(steps),
    }
}

fn push_state(ep: &mut Episode, task: Task, sim: &Simulator) {
    ep.time.push(sim.time());
    ep.qpos.extend_from_slice(sim.qpos());
    ep.qvel.extend_from_slice(sim.qvel());
    ep.targets.extend(task.targets(sim.qpos(), sim.qvel()));
    ep.rewards.push(task.reward(sim.qpos(), sim.qvel()));
}
