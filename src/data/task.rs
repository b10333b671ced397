//! The paper's three control tasks: each is our own MJCF model plus what the rest of pve needs
//! to know about it (timing, actions, reward, probe targets, cameras, random starts).
//! The README's task table documents the same facts; keep them in step.

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

use rand::Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    Pendulum,
    Cartpole,
    BallInCup,
}

/// Half-width of the cup's inside and the height band in which a ball centre counts as "in".
const CUP_INNER_HALF_WIDTH: f64 = 0.10;
const CUP_IN_Z: (f64, f64) = (-0.04, 0.08);
/// The string tying the ball to the cup's anchor, which sits this far below the cup origin.
const STRING_LENGTH: f64 = 0.25;
const ANCHOR_DZ: f64 = -0.08;

impl Task {
    pub const ALL: [Task; 3] = [Task::Pendulum, Task::Cartpole, Task::BallInCup];

    pub fn name(self) -> &'static str {
        match self {
            Task::Pendulum => "pendulum",
            Task::Cartpole => "cartpole",
            Task::BallInCup => "ball_in_cup",
        }
    }

    /// The MJCF model, compiled into the binary so a dataset never depends on a file path.
    pub fn mjcf(self) -> &'static str {
        match self {
            Task::Pendulum => include_str!("tasks/pendulum.xml"),
            Task::Cartpole => include_str!("tasks/cartpole.xml"),
            Task::BallInCup => include_str!("tasks/ball_in_cup.xml"),
        }
    }

    /// Camera names in the MJCF; the first is the default.
    pub fn cameras(self) -> &'static [&'static str] {
        match self {
            Task::Pendulum => &["front"],
            Task::Cartpole => &["moving", "static"],
            Task::BallInCup => &["front"],
        }
    }

    pub fn default_camera(self) -> &'static str {
        self.cameras()[0]
    }

    /// Checks a camera name, with an error that lists the task's cameras.
    pub fn camera(self, name: &str) -> anyhow::Result<&'static str> {
        self.cameras().iter().copied().find(|c| *c == name).ok_or_else(|| {
            anyhow::anyhow!("unknown camera '{name}' for task '{self}': expected one of {}", self.cameras().join(", "))
        })
    }

    /// Physics steps per observation (the control step); the physics timestep is in the MJCF.
    pub fn substeps(self) -> usize {
        match self {
            Task::Pendulum | Task::Cartpole => 5, // 0.01 s x 5 = 0.05 s
            Task::BallInCup => 10,                // 0.005 s x 10 = 0.05 s
        }
    }

    pub fn action_dim(self) -> usize {
        match self {
            Task::Pendulum | Task::Cartpole => 1,
            Task::BallInCup => 2,
        }
    }

    /// Bounds of every action dimension (the actuators' ctrlrange).
    pub fn action_bounds(self) -> (f64, f64) {
        (-1.0, 1.0)
    }

    /// Names of the probe targets, in the order `targets` writes them.
    pub fn target_names(self) -> &'static [&'static str] {
        match self {
            Task::Pendulum => &["cos_theta", "sin_theta", "theta_dot"],
            Task::Cartpole => &["x", "cos_theta", "sin_theta", "x_dot", "theta_dot"],
            Task::BallInCup => {
                &["cup_x", "cup_z", "ball_x", "ball_z", "cup_x_dot", "cup_z_dot", "ball_x_dot", "ball_z_dot"]
            }
        }
    }

    /// How many of `target_names` (the leading ones) are positions; the rest are velocities.
    pub fn position_targets(self) -> usize {
        match self {
            Task::Pendulum => 2,
            Task::Cartpole => 3,
            Task::BallInCup => 4,
        }
    }

    /// Probe targets from the true state. Angles are 0 when the pole points up.
    pub fn targets(self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        match self {
            Task::Pendulum => vec![qpos[0].cos(), qpos[0].sin(), qvel[0]],
            Task::Cartpole => vec![qpos[0], qpos[1].cos(), qpos[1].sin(), qvel[0], qvel[1]],
            Task::BallInCup => {
                let mut t = qpos[..4].to_vec();
                t.extend_from_slice(&qvel[..4]);
                t
            }
        }
    }

    /// Reward in [0, 1] of a state.
    pub fn reward(self, qpos: &[f64], _qvel: &[f64]) -> f64 {
        match self {
            // 1 upright, 0 hanging down.
            Task::Pendulum => 0.5 * (1.0 + qpos[0].cos()),
            // Upright pole, scaled from 1 (cart centred) down to ~0.5 at the rail's ends.
            Task::Cartpole => {
                let upright = 0.5 * (1.0 + qpos[1].cos());
                let centred = 0.5 + 0.5 * (-qpos[0] * qpos[0]).exp();
                upright * centred
            }
            Task::BallInCup => {
                let (dx, dz) = (qpos[2] - qpos[0], qpos[3] - qpos[1]);
                let inside = dx.abs() < CUP_INNER_HALF_WIDTH && dz > CUP_IN_Z.0 && dz < CUP_IN_Z.1;
                if inside { 1.0 } else { 0.0 }
            }
        }
    }

    /// Whether a state is in the task's goal region (NFQ's `cost = "goal"`): the pole within
    /// `angle` of upright (the cart-pole's cart also within 0.5 of the centre); the ball in
    /// the cup.
    pub fn in_goal(self, qpos: &[f64], angle: f64) -> bool {
        match self {
            Task::Pendulum => qpos[0].cos() >= angle.cos(),
            Task::Cartpole => qpos[1].cos() >= angle.cos() && qpos[0].abs() < 0.5,
            Task::BallInCup => self.reward(qpos, &[]) > 0.0,
        }
    }

    /// How far a state is from the rewarded region, for planners that need a direction where
    /// the reward is flat: ball in cup's reward is 0 until the catch, so this is the ball's
    /// distance to the middle of the cup's inside; the pendulum's and cart-pole's rewards are
    /// shaped already (0).
    pub fn goal_distance(self, qpos: &[f64]) -> f64 {
        match self {
            Task::Pendulum | Task::Cartpole => 0.0,
            Task::BallInCup => {
                let (dx, dz) = (qpos[2] - qpos[0], qpos[3] - qpos[1]);
                (dx * dx + (dz - 0.5 * (CUP_IN_Z.0 + CUP_IN_Z.1)).powi(2)).sqrt()
            }
        }
    }

    /// The start of a control episode (NFQ): pendulum and pole hanging down at rest, cart
    /// centred; cup centred with the ball hanging at rest on its string. Returns (qpos, qvel).
    pub fn control_start(self) -> (Vec<f64>, Vec<f64>) {
        match self {
            Task::Pendulum => (vec![PI], vec![0.0]),
            Task::Cartpole => (vec![0.0, PI], vec![0.0, 0.0]),
            Task::BallInCup => (vec![0.0, 0.0, 0.0, ANCHOR_DZ - STRING_LENGTH], vec![0.0; 4]),
        }
    }

    /// Control steps each NFQ action is held for (the paper: 4 for pendulum and cart-pole, 6
    /// for ball-in-cup).
    pub fn action_repeat(self) -> usize {
        match self {
            Task::Pendulum | Task::Cartpole => 4,
            Task::BallInCup => 6,
        }
    }

    /// Beam width of NFQ's optimal reference: wide enough that doubling it finds no better
    /// sequence (pendulum, cart-pole) or that finds a catch (ball in cup), 4-13 s on one core.
    pub fn optimal_width(self) -> usize {
        match self {
            Task::Pendulum | Task::Cartpole => 1000,
            Task::BallInCup => 300,
        }
    }

    /// Control steps of an NFQ episode: long enough to swing up and hold (pendulum 5 s,
    /// cart-pole 10 s) or to catch (ball-in-cup 6 s).
    pub fn control_horizon(self) -> usize {
        match self {
            Task::Pendulum => 100,
            Task::Cartpole => 200,
            Task::BallInCup => 120,
        }
    }

    /// NFQ's discrete actions: every combination of {low, 0, high} over the action dimensions
    /// (3 for pendulum and cart-pole, 9 for ball-in-cup), in lexicographic order.
    pub fn discrete_actions(self) -> Vec<Vec<f64>> {
        let (lo, hi) = self.action_bounds();
        let mut out = vec![vec![]];
        for _ in 0..self.action_dim() {
            out =
                out.into_iter().flat_map(|a: Vec<f64>| [lo, 0.0, hi].map(|v| [a.clone(), vec![v]].concat())).collect();
        }
        out
    }

    /// A state in the goal region of [`Task::in_goal`] with `angle`, nearly at rest, for NFQ's
    /// hint-to-goal transitions: the pole within `angle` of upright and moving slower than
    /// `angle` rad/s (cart within 0.5 of the centre, slower than 0.5); the ball resting in
    /// the cup. Returns (qpos, qvel).
    pub fn goal_state(self, angle: f64, rng: &mut impl Rng) -> (Vec<f64>, Vec<f64>) {
        let mut u = |lo: f64, hi: f64| rng.random_range(lo..hi);
        match self {
            Task::Pendulum => (vec![u(-angle, angle)], vec![u(-angle, angle)]),
            Task::Cartpole => (vec![u(-0.5, 0.5), u(-angle, angle)], vec![u(-0.5, 0.5), u(-angle, angle)]),
            Task::BallInCup => {
                let (cx, cz) = (u(-0.18, 0.18), u(-0.18, 0.18));
                let (dx, dz) = (u(-0.06, 0.06), u(0.0, 0.05));
                let (vx, vz) = (u(-0.2, 0.2), u(-0.2, 0.2));
                (vec![cx, cz, cx + dx, cz + dz], vec![vx, vz, vx, vz])
            }
        }
    }

    /// A random start for data collection: positions and velocities drawn uniformly from the
    /// ranges documented in the README. Returns (qpos, qvel).
    pub fn random_start(self, rng: &mut impl Rng) -> (Vec<f64>, Vec<f64>) {
        let mut u = |lo: f64, hi: f64| rng.random_range(lo..hi);
        match self {
            Task::Pendulum => (vec![u(-PI, PI)], vec![u(-6.0, 6.0)]),
            Task::Cartpole => (vec![u(-1.6, 1.6), u(-PI, PI)], vec![u(-1.5, 1.5), u(-6.0, 6.0)]),
            Task::BallInCup => {
                let (cx, cz) = (u(-0.18, 0.18), u(-0.18, 0.18));
                // One start in five has the ball resting inside the cup; the others hang it on
                // a slack or taut string anywhere around the anchor, clear of the cup.
                let (dx, dz) = if u(0.0, 1.0) < 0.2 {
                    (u(-0.06, 0.06), u(0.0, 0.05))
                } else {
                    loop {
                        let (r, phi) = (u(0.12, STRING_LENGTH * 0.95), u(-PI, PI));
                        let (dx, dz) = (r * phi.cos(), ANCHOR_DZ + r * phi.sin());
                        if !(dx.abs() < 0.19 && dz > -0.13 && dz < 0.14) {
                            break (dx, dz);
                        }
                    }
                };
                let qpos = vec![cx, cz, cx + dx, cz + dz];
                let qvel = vec![u(-0.5, 0.5), u(-0.5, 0.5), u(-1.5, 1.5), u(-1.5, 1.5)];
                (qpos, qvel)
            }
        }
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Task> {
        Task::ALL.into_iter().find(|t| t.name() == s).ok_or_else(|| {
            let names: Vec<_> = Task::ALL.iter().map(|t| t.name()).collect();
            anyhow::anyhow!("unknown task '{s}': expected one of {}", names.join(", "))
        })
    }
}

/// The task alone, from a pipeline file's `[collect]` section: the stages whose defaults
/// follow the task (train, nfq) read it with their own section.
#[derive(Clone, Copy, Debug, Deserialize)]
pub struct TaskOnly {
    pub task: Task,
}

/// What the stages after a dataset need to know of its task: a built-in task (`pve collect`)
/// or a recorded one (`pve import`), which has no simulator, so no paper weights and no NFQ.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskInfo {
    /// The task's name: a built-in task's, or the one an import config gives.
    pub name: String,
    pub builtin: Option<Task>,
    pub action_dim: usize,
    /// The probe's targets (true-state values recorded with every step).
    pub targets: Vec<String>,
}

impl From<Task> for TaskInfo {
    fn from(t: Task) -> TaskInfo {
        TaskInfo {
            name: t.name().to_string(),
            builtin: Some(t),
            action_dim: t.action_dim(),
            targets: t.target_names().iter().map(|s| s.to_string()).collect(),
        }
    }
}

impl fmt::Display for TaskInfo {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(&self.name)
    }
}
