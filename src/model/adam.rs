//! Adam (Kingma & Ba), written out so its state can be checkpointed: one set of constants,
//! the encoder's update (candle variables, with a fused pass over f32 slices on the CPU) and
//! the dense MLP's (plain slices).
//!
//! The two per-element formulas are the same Adam step in two float orders:
//! `(m / c1) / (sqrt(v / c2) + eps)` (the encoder) and `(lr / c1) m / (sqrt(v) / sqrt(c2) + eps)`
//! (the MLP, two divisions fewer per element). Each stage's results depend on its own order
//! bit for bit, so both stay; they differ by rounding only (a test compares them).

use std::mem::MaybeUninit;

use anyhow::Result;
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::model::mlp::{Gradients, Mlp};

pub const B1: f64 = 0.9;
pub const B2: f64 = 0.999;
pub const EPS: f64 = 1e-8;

/// Adam (Kingma & Ba), written out so its state can be checkpointed.
pub struct Adam {
    pub lr: f64,
    pub t: u64,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: &[(String, Var)], lr: f64) -> Result<Adam> {
        let zeros = || params.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>();
        Ok(Adam { lr, t: 0, m: zeros()?, v: zeros()? })
    }

    pub fn step(&mut self, params: &[(String, Var)], grads: &GradStore) -> Result<()> {
        self.t += 1;
        let (c1, c2) = (1.0 - B1.powi(self.t as i32), 1.0 - B2.powi(self.t as i32));
        for (i, (_, var)) in params.iter().enumerate() {
            // Gradients can carry an op history (they are built from the variables); detached,
            // the moments do not chain every step's graph into the next one.
            let Some(g) = grads.get(var).map(|g| g.detach()) else { continue };
            if g.device().is_cpu() && g.dtype() == DType::F32 {
                self.fused_step(i, var, &g, (c1, c2))?;
                continue;
            }
            self.m[i] = ((&self.m[i] * B1)? + (&g * (1.0 - B1))?)?.detach();
            self.v[i] = ((&self.v[i] * B2)? + (g.sqr()? * (1.0 - B2))?)?.detach();
            let update = ((&self.m[i] / c1)? / ((&self.v[i] / c2)?.sqrt()? + EPS)?)?;
            var.set(&(var.as_tensor().detach() - (update * self.lr)?)?)?;
        }
        Ok(())
    }

    /// The same update as the tensor ops above, in one pass over f32 slices on the CPU (the
    /// ops above allocate and sweep each parameter-sized tensor ten times), large parameters
    /// in parallel chunks: every element is updated alone, so the bits do not depend on the
    /// split. (On one thread this was ~8% of a 32 x 32 step.)
    fn fused_step(&mut self, i: usize, var: &Var, g: &Tensor, (c1, c2): (f64, f64)) -> Result<()> {
        use crate::kernels::conv::with_slice;
        use rayon::prelude::*;
        const CHUNK: usize = 1 << 14;
        let (b1, b2, eps, lr) = (B1 as f32, B2 as f32, EPS as f32, self.lr as f32);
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

/// Adam over the dense MLP's parameters (the moments are laid out like them).
pub struct MlpAdam {
    lr: f32,
    t: i32,
    m: Gradients,
    v: Gradients,
}

impl MlpAdam {
    pub fn new(net: &Mlp, lr: f64) -> MlpAdam {
        let zeros = || Gradients {
            weights: net.weights.iter().map(|w| vec![0.0; w.len()]).collect(),
            biases: net.biases.iter().map(|b| vec![0.0; b.len()]).collect(),
        };
        MlpAdam { lr: lr as f32, t: 0, m: zeros(), v: zeros() }
    }

    pub fn step(&mut self, net: &mut Mlp, g: &Gradients) {
        self.t += 1;
        let (b1, b2, eps) = (B1 as f32, B2 as f32, EPS as f32);
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        let lr = self.lr;
        let (step, root_c2) = (lr / c1, 1.0 / c2.sqrt());
        let update = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            // Zipped (no index checks) so it vectorises. m/c1 / (sqrt(v/c2) + eps) rewritten as
            // (lr/c1) m / (sqrt(v)/sqrt(c2) + eps): the same value, two divisions fewer.
            for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step * *m / (v.sqrt() * root_c2 + eps);
            }
        };
        for l in 0..net.weights.len() {
            update(&mut net.weights[l], &g.weights[l], &mut self.m.weights[l], &mut self.v.weights[l]);
            update(&mut net.biases[l], &g.biases[l], &mut self.m.biases[l], &mut self.v.biases[l]);
        }
    }
}
