//! The optimal reference: the best return we can find from the control start with NFQ's own
//! discrete actions, decision interval and horizon, by beam search over action sequences on
//! the true simulator (states copied by their qpos and qvel). Every NFQ result is also reported
//! as a fraction of it.
//!
//! Each decision expands every kept state by every action (the action held for the decision's
//! control steps, rewards summed as NFQ's greedy return sums them), keeps the best return per
//! cell of the true state (targets quantised to `cell`, so a beam does not fill with copies of
//! one trajectory), then the `width` best. What it finds is a return some action sequence
//! reaches: a lower bound on the true optimum, and so an upper reference for NFQ.

use std::collections::HashMap;

use anyhow::Result;

use crate::data::sim::Simulator;
use crate::data::task::Task;

/// The best action sequence found and what it cost to find.
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    /// The sequence's return: the task's reward summed over every control step.
    pub ret: f64,
    /// Action indices (into `Task::discrete_actions`), one per decision.
    pub actions: Vec<usize>,
    pub width: usize,
    pub cell: f64,
    /// Control steps simulated.
    pub steps: u64,
}

impl Reference {
    pub fn method(&self) -> &'static str {
        "beam search"
    }

    pub fn budget(&self) -> String {
        format!("width {}, state cells {}, {} control steps simulated", self.width, self.cell, self.steps)
    }
}

struct Node {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    ret: f64,
    /// [`Task::goal_distance`] at the end: the order among equal returns (a sparse reward).
    distance: f64,
    actions: Vec<usize>,
}

/// Best first: higher return, then closer to the goal, then the smaller action sequence (so
/// the search does not depend on hashing).
fn order(a: &Node, b: &Node) -> std::cmp::Ordering {
    b.ret.total_cmp(&a.ret).then(a.distance.total_cmp(&b.distance)).then_with(|| a.actions.cmp(&b.actions))
}

/// Beam search over `decisions` decisions of `repeat` control steps each from the control start.
pub fn beam_search(task: Task, decisions: usize, repeat: usize, width: usize, cell: f64) -> Result<Reference> {
    let mut sim = Simulator::headless(task)?;
    let actions = task.discrete_actions();
    let (qpos, qvel) = task.control_start();
    let mut beam = vec![Node { distance: task.goal_distance(&qpos), qpos, qvel, ret: 0.0, actions: Vec::new() }];
    let mut steps = 0;
    for _ in 0..decisions {
        let mut best: HashMap<Vec<i64>, Node> = HashMap::new();
        for node in &beam {
            for (a, action) in actions.iter().enumerate() {
                sim.reset(&node.qpos, &node.qvel);
                let mut ret = node.ret;
                for _ in 0..repeat {
                    sim.step(action);
                    ret += task.reward(sim.qpos(), sim.qvel());
                }
                steps += repeat as u64;
                let key: Vec<i64> =
                    task.targets(sim.qpos(), sim.qvel()).iter().map(|v| (v / cell).round() as i64).collect();
                let child = Node {
                    qpos: sim.qpos().to_vec(),
                    qvel: sim.qvel().to_vec(),
                    ret,
                    distance: task.goal_distance(sim.qpos()),
                    actions: [&node.actions[..], &[a]].concat(),
                };
                match best.get(&key) {
                    Some(b) if order(&child, b) != std::cmp::Ordering::Less => {}
                    _ => {
                        best.insert(key, child);
                    }
                }
            }
        }
        beam = best.into_values().collect();
        beam.sort_by(order);
        beam.truncate(width);
    }
    let top = beam.into_iter().next().expect("a beam keeps at least one node");
    Ok(Reference { ret: top.ret, actions: top.actions, width, cell, steps })
}

/// The return of an action sequence replayed from the control start (checks a reference).
pub fn replay(task: Task, repeat: usize, sequence: &[usize]) -> Result<f64> {
    let mut sim = Simulator::headless(task)?;
    let actions = task.discrete_actions();
    let (qpos, qvel) = task.control_start();
    sim.reset(&qpos, &qvel);
    let mut ret = 0.0;
    for &a in sequence {
        for _ in 0..repeat {
            sim.step(&actions[a]);
            ret += task.reward(sim.qpos(), sim.qvel());
        }
    }
    Ok(ret)
}
