//! The dense MLP: fully connected layers on plain f32 slices on the calling thread. It is the
//! probe's regressor (ReLU, Adam on mean squared error) and NFQ's Q-network (sigmoid, Rprop on
//! the taken actions' squared error, its full-batch gradient fused in
//! [`crate::model::full_batch`]).
//!
//! Why not candle: at these sizes (256 units, batches of 256) its per-op dispatch and the
//! barrier its thread pool spins on cost several times the arithmetic (78% of a probe's time
//! was spent waiting there), and a network that needs no pool can train beside others, one
//! per core.

use rand::Rng;
use rayon::prelude::*;

use crate::kernels::gemm::matmul;
use crate::kernels::sigmoid::TINY;

/// Rows per chunk of a gradient (see [`Mlp::gradient`]); the probe's batches (256) are one
/// chunk.
pub const CHUNK: usize = 512;

/// The nonlinearity after every layer but the last (which is linear).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Sigmoid,
}

impl Activation {
    fn apply(self, z: &mut [f32]) {
        match self {
            Activation::Relu => z.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::Sigmoid => crate::kernels::sigmoid::sigmoid(z),
        }
    }

    /// Turns the gradient at a layer's output `a` into the gradient at its pre-activation.
    /// Inlined, so that the fused gradient's AVX-512 build of it vectorises.
    #[inline(always)]
    pub(crate) fn backward(self, g: &mut [f32], a: &[f32]) {
        match self {
            Activation::Relu => g.iter_mut().zip(a).for_each(|(g, a)| {
                if *a <= 0.0 {
                    *g = 0.0
                }
            }),
            // Flushed like the sigmoid's outputs (see [`crate::kernels::sigmoid::TINY`]).
            Activation::Sigmoid => g.iter_mut().zip(a).for_each(|(g, a)| {
                let d = *g * (a * (1.0 - a));
                *g = if d.abs() < TINY { 0.0 } else { d };
            }),
        }
    }
}

/// Layer sizes `sizes[0] -> sizes[1] -> ... -> sizes[L]`, `activation` after every layer but
/// the last. Weights are row-major `fan_in x fan_out` (x W + b).
#[derive(Clone, Debug)]
pub struct Mlp {
    pub sizes: Vec<usize>,
    pub activation: Activation,
    pub weights: Vec<Vec<f32>>,
    pub biases: Vec<Vec<f32>>,
}

/// Gradients of the loss, shaped like the network's parameters.
#[derive(Clone, Default)]
pub struct Gradients {
    pub weights: Vec<Vec<f32>>,
    pub biases: Vec<Vec<f32>>,
}

/// The buffers [`Mlp::gradient`] keeps from one call to the next, so a fit allocates nothing
/// per epoch: a fresh set of multi-megabyte buffers each epoch cost page faults and zeroing
/// (9-16% of an NFQ fit's time).
#[derive(Default)]
pub struct Scratch {
    chunks: Vec<ChunkScratch>,
    total: Gradients,
}

/// One chunk's activations, backward buffers, gradient and loss.
#[derive(Default)]
struct ChunkScratch {
    outs: Vec<Vec<f32>>,
    /// The gradient at the current layer's pre-activation, and at the layer below.
    delta: Vec<f32>,
    below: Vec<f32>,
    grads: Gradients,
    loss: f32,
}

impl Mlp {
    /// Weights and biases uniform in ±1/sqrt(fan_in) (PyTorch's default for linear layers).
    pub fn new(sizes: &[usize], activation: Activation, rng: &mut impl Rng) -> Mlp {
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for pair in sizes.windows(2) {
            let bound = 1.0 / (pair[0] as f64).sqrt();
            weights.push((0..pair[0] * pair[1]).map(|_| rng.random_range(-bound..bound) as f32).collect());
            biases.push((0..pair[1]).map(|_| rng.random_range(-bound..bound) as f32).collect());
        }
        Mlp { sizes: sizes.to_vec(), activation, weights, biases }
    }

    fn layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Every layer's output for `n` rows of `x` (the last one is the prediction), into `outs`.
    fn activations(&self, x: &[f32], n: usize, outs: &mut Vec<Vec<f32>>) {
        assert_eq!(x.len(), n * self.sizes[0]);
        outs.resize_with(self.layers(), Vec::new);
        for l in 0..self.layers() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let (below, here) = outs.split_at_mut(l);
            let input = if l == 0 { x } else { &below[l - 1] };
            let z = &mut here[0];
            z.clear();
            for _ in 0..n {
                z.extend_from_slice(&self.biases[l]);
            }
            matmul(n, fan_out, fan_in, z, true, input, fan_in, 1, &self.weights[l], fan_out, 1);
            if l + 1 < self.layers() {
                self.activation.apply(z);
            }
        }
    }

    /// Predictions for `n` rows of `x` (n x sizes[L]).
    pub fn forward(&self, x: &[f32], n: usize) -> Vec<f32> {
        let mut outs = Vec::new();
        self.activations(x, n, &mut outs);
        outs.pop().unwrap_or_default()
    }

    /// The mean squared error over all n x d_out entries and its gradient.
    pub fn mse_gradient<'s>(&self, scratch: &'s mut Scratch, x: &[f32], y: &[f32], n: usize) -> (f32, &'s Gradients) {
        assert_eq!(y.len(), n * self.sizes[self.layers()]);
        let count = y.len() as f32;
        self.gradient(scratch, x, n, |first, pred| {
            let y = &y[first * self.sizes[self.layers()]..][..pred.len()];
            let loss = pred.iter().zip(y).map(|(p, t)| (p - t) * (p - t)).sum::<f32>() / count;
            (loss, pred.iter().zip(y).map(|(p, t)| 2.0 * (p - t) / count).collect())
        })
    }

    /// A loss of the predictions and its gradient in the parameters. The loss is a sum over
    /// rows: `loss(first, pred)` gets the predictions of rows `first..` and returns their
    /// part of the loss and its gradient in them.
    ///
    /// Rows run in chunks of [`CHUNK`], in parallel, each chunk forward and backward while its
    /// activations are in the core's cache; the chunks' losses and gradients are summed in
    /// chunk order. The chunks are fixed by `n`, so the bits do not depend on the thread count.
    pub fn gradient<'s>(
        &self,
        scratch: &'s mut Scratch,
        x: &[f32],
        n: usize,
        loss: impl Fn(usize, &[f32]) -> (f32, Vec<f32>) + Sync,
    ) -> (f32, &'s Gradients) {
        assert!(n >= 1, "a gradient needs at least one row");
        let d_in = self.sizes[0];
        let chunk = |(c, &(a, b)): (&mut ChunkScratch, &(usize, usize))| {
            let x = &x[a * d_in..b * d_in];
            self.activations(x, b - a, &mut c.outs);
            let (value, dz) = loss(a, &c.outs[self.layers() - 1]);
            c.loss = value;
            // Copied into the kept buffer: assigning `dz` would drop the chunk-sized one.
            c.delta.clear();
            c.delta.extend_from_slice(&dz);
            self.backward(x, b - a, c);
        };
        let ranges: Vec<(usize, usize)> = (0..n).step_by(CHUNK).map(|a| (a, (a + CHUNK).min(n))).collect();
        scratch.chunks.resize_with(ranges.len(), ChunkScratch::default);
        let chunks = &mut scratch.chunks[..ranges.len()];
        // One chunk (the probe's batches) runs on the calling thread: handing
        // it to the pool would only add a round trip.
        if ranges.len() > 1 {
            chunks.par_iter_mut().zip(&ranges).for_each(chunk);
        } else {
            chunks.iter_mut().zip(&ranges).for_each(chunk);
        }
        let total = &mut scratch.total;
        total.clone_from(&chunks[0].grads);
        let mut value = chunks[0].loss;
        for c in &chunks[1..] {
            value += c.loss;
            for (t, p) in
                total.weights.iter_mut().chain(&mut total.biases).zip(c.grads.weights.iter().chain(&c.grads.biases))
            {
                t.iter_mut().zip(p).for_each(|(t, p)| *t += p);
            }
        }
        (value, &scratch.total)
    }

    /// One chunk's gradient, from its activations `c.outs` and the loss's gradient `c.delta` at
    /// its predictions, into `c.grads`.
    fn backward(&self, x: &[f32], n: usize, c: &mut ChunkScratch) {
        let ChunkScratch { outs, delta, below, grads, .. } = c;
        grads.weights.resize_with(self.layers(), Vec::new);
        grads.biases.resize_with(self.layers(), Vec::new);
        // delta: the gradient at the current layer's pre-activation, walked from the top down.
        for l in (0..self.layers()).rev() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let input = if l == 0 { x } else { &outs[l - 1] };
            // dW = input^T delta (fan_in x fan_out); db = column sums of delta.
            let dw = &mut grads.weights[l];
            dw.resize(fan_in * fan_out, 0.0);
            matmul(fan_in, fan_out, n, dw, false, input, 1, fan_in, delta, fan_out, 1);
            let db = &mut grads.biases[l];
            db.clear();
            db.resize(fan_out, 0.0);
            for row in delta.chunks(fan_out) {
                db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
            }
            if l > 0 {
                // d input = delta W^T, through the activation that produced the input.
                below.resize(n * fan_in, 0.0);
                matmul(n, fan_in, fan_out, below, false, delta, fan_out, 1, &self.weights[l], 1, fan_out);
                self.activation.backward(&mut below[..n * fan_in], input);
                std::mem::swap(delta, below);
            }
        }
    }

    /// Every parameter slice (weights and bias of each layer), in the order of
    /// [`Gradients::slices`].
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        self.weights.iter_mut().zip(self.biases.iter_mut()).flat_map(|(w, b)| [&mut w[..], &mut b[..]]).collect()
    }
}

impl Gradients {
    /// Every gradient slice, in the order of [`Mlp::params_mut`].
    pub fn slices(&self) -> Vec<&[f32]> {
        self.weights.iter().zip(&self.biases).flat_map(|(w, b)| [&w[..], &b[..]]).collect()
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};
    use rand::SeedableRng;

    use super::*;

    /// A saturated sigmoid network keeps its activations and gradients normal numbers.
    #[test]
    fn saturated_sigmoid_units_give_no_subnormals() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut net = Mlp::new(&[2, 16, 16, 3], Activation::Sigmoid, &mut rng);
        net.weights.iter_mut().flatten().for_each(|w| *w *= 400.0);
        let x: Vec<f32> = (0..40).map(|i| (i as f32 - 20.0) * 0.3).collect();
        let mut scratch = Scratch::default();
        let (_, g) = net.gradient(&mut scratch, &x, 20, |_, p| (0.0, p.iter().map(|v| v * 1e-3).collect()));
        let mut outs = Vec::new();
        net.activations(&x, 20, &mut outs);
        assert!(outs.iter().flatten().any(|&a| a == 0.0), "the test should saturate some units");
        assert!(outs.iter().flatten().chain(g.slices().into_iter().flatten()).all(|v| !v.is_subnormal()));
    }

    /// Loss and gradients of a small sigmoid network against candle's autograd, on a loss that
    /// only sees some outputs (as NFQ's does).
    #[test]
    fn sigmoid_gradients_match_autograd() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let net = Mlp::new(&[3, 5, 4, 2], Activation::Sigmoid, &mut rng);
        let n = 7;
        let x: Vec<f32> = (0..n * 3).map(|i| ((i * 37 % 11) as f32 - 5.0) / 4.0).collect();
        let mask: Vec<f32> = (0..n * 2).map(|i| (i % 3 == 0) as u8 as f32).collect();
        let mut scratch = Scratch::default();
        let (loss, g) = net.gradient(&mut scratch, &x, n, |first, p| {
            let mask = &mask[first * 2..][..p.len()];
            let loss = p.iter().zip(mask).map(|(p, m)| m * (p - 0.5) * (p - 0.5)).sum::<f32>() / n as f32;
            (loss, p.iter().zip(mask).map(|(p, m)| 2.0 * m * (p - 0.5) / n as f32).collect())
        });

        let dev = Device::Cpu;
        let vars: Vec<(Var, Var)> = net
            .weights
            .iter()
            .zip(&net.biases)
            .zip(net.sizes.windows(2))
            .map(|((w, b), s)| {
                let w = Var::from_tensor(&Tensor::from_slice(w, (s[0], s[1]), &dev).unwrap()).unwrap();
                (w, Var::from_tensor(&Tensor::from_slice(b, s[1], &dev).unwrap()).unwrap())
            })
            .collect();
        let mut h = Tensor::from_slice(&x, (n, 3), &dev).unwrap();
        for (l, (w, b)) in vars.iter().enumerate() {
            h = h.matmul(w.as_tensor()).unwrap().broadcast_add(b.as_tensor()).unwrap();
            if l + 1 < vars.len() {
                h = candle_core::Tensor::ones_like(&h)
                    .unwrap()
                    .broadcast_div(&(h.neg().unwrap().exp().unwrap() + 1.0).unwrap())
                    .unwrap();
            }
        }
        let m = Tensor::from_slice(&mask, (n, 2), &dev).unwrap();
        let l = ((((h - 0.5).unwrap().sqr().unwrap() * m).unwrap().sum_all().unwrap()) / n as f64).unwrap();
        assert!((l.to_scalar::<f32>().unwrap() - loss).abs() < 1e-6);
        let grads = l.backward().unwrap();
        for (i, (w, b)) in vars.iter().enumerate() {
            for (var, ours) in [(w, &g.weights[i]), (b, &g.biases[i])] {
                let theirs = grads.get(var).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let worst = theirs.iter().zip(ours).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                assert!(worst < 1e-6, "layer {i}: gradient differs by {worst}");
            }
        }
    }
}
