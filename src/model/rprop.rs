//! iRprop- (Igel & Hüsken 2000), full batch, over the dense MLP's parameters: each weight has
//! its own step size, grown while its gradient keeps its sign and shrunk when the sign flips
//! (and then that weight is left alone for one step). NFQ fits its Q-network with it, as
//! Riedmiller's NFQ does.

use rayon::prelude::*;

use crate::model::mlp::{Gradients, Mlp};

/// Step-size factors.
const UP: f32 = 1.2;
const DOWN: f32 = 0.5;

/// Rprop's usual smallest step size (Riedmiller & Braun's Δmin).
pub const STEP_MIN: f32 = 1e-6;

pub struct Rprop {
    step: Vec<Vec<f32>>,
    prev: Vec<Vec<f32>>,
    step_min: f32,
    step_max: f32,
}

impl Rprop {
    /// Every step size starts at `step0` and stays within [`step_min`, `step_max`].
    pub fn new(net: &Mlp, step0: f32, step_min: f32, step_max: f32) -> Rprop {
        let lens: Vec<usize> = net.weights.iter().zip(&net.biases).flat_map(|(w, b)| [w.len(), b.len()]).collect();
        Rprop {
            step: lens.iter().map(|&n| vec![step0; n]).collect(),
            prev: lens.iter().map(|&n| vec![0.0; n]).collect(),
            step_min,
            step_max,
        }
    }

    pub fn step(&mut self, net: &mut Mlp, g: &Gradients) {
        let (step_min, step_max) = (self.step_min, self.step_max);
        for (((w, g), s), p) in net.params_mut().into_iter().zip(g.slices()).zip(&mut self.step).zip(&mut self.prev) {
            // In chunks on every core: NFQ's fits take a step after every full-batch gradient,
            // whose own work runs on every core.
            let chunks = w.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)).zip(s.par_chunks_mut(CHUNK));
            chunks.zip(p.par_chunks_mut(CHUNK)).for_each(|(((w, g), s), p)| update(w, g, s, p, step_min, step_max));
        }
    }
}

/// Parameters per parallel chunk of a step.
const CHUNK: usize = 4096;

/// One chunk of parameters: weights, gradients, step sizes, last gradients.
fn update(w: &mut [f32], g: &[f32], s: &mut [f32], p: &mut [f32], step_min: f32, step_max: f32) {
    for (((w, &g), s), p) in w.iter_mut().zip(g).zip(s.iter_mut()).zip(p.iter_mut()) {
        let mut g = g;
        let sign = g * *p;
        if sign > 0.0 {
            *s = (*s * UP).min(step_max);
        } else if sign < 0.0 {
            *s = (*s * DOWN).max(step_min);
            g = 0.0;
        }
        if g > 0.0 {
            *w -= *s;
        } else if g < 0.0 {
            *w += *s;
        }
        *p = g;
    }
}
