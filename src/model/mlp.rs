//! The probe's regressor: a fully connected ReLU network trained with Adam on mean squared
//! error, on plain f32 slices on the calling thread.
//!
//! Why not candle: at these sizes (256 units, batches of 256) its per-op dispatch and the
//! barrier its thread pool spins on cost several times the arithmetic (78% of a probe's time
//! was spent waiting there), and a network that needs no pool can train beside others, one
//! per core.

use rand::Rng;

/// Layer sizes `sizes[0] -> sizes[1] -> ... -> sizes[L]`, ReLU after every layer but the last.
/// Weights are row-major `fan_in x fan_out` (x W + b).
#[derive(Clone, Debug)]
pub struct Mlp {
    pub sizes: Vec<usize>,
    pub weights: Vec<Vec<f32>>,
    pub biases: Vec<Vec<f32>>,
}

/// Gradients of the loss, shaped like the network's parameters.
pub struct Gradients {
    pub weights: Vec<Vec<f32>>,
    pub biases: Vec<Vec<f32>>,
}

impl Mlp {
    /// Weights and biases uniform in ±1/sqrt(fan_in) (PyTorch's default for linear layers).
    pub fn new(sizes: &[usize], rng: &mut impl Rng) -> Mlp {
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for pair in sizes.windows(2) {
            let bound = 1.0 / (pair[0] as f64).sqrt();
            weights.push((0..pair[0] * pair[1]).map(|_| rng.random_range(-bound..bound) as f32).collect());
            biases.push((0..pair[1]).map(|_| rng.random_range(-bound..bound) as f32).collect());
        }
        Mlp { sizes: sizes.to_vec(), weights, biases }
    }

    fn layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Every layer's output for `n` rows of `x` (the last one is the prediction).
    fn activations(&self, x: &[f32], n: usize) -> Vec<Vec<f32>> {
        assert_eq!(x.len(), n * self.sizes[0]);
        let mut outs: Vec<Vec<f32>> = Vec::with_capacity(self.layers());
        for l in 0..self.layers() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let input = if l == 0 { x } else { &outs[l - 1] };
            let mut z: Vec<f32> = (0..n).flat_map(|_| self.biases[l].iter().copied()).collect();
            crate::kernels::gemm::matmul(
                n,
                fan_out,
                fan_in,
                &mut z,
                true,
                input,
                fan_in,
                1,
                &self.weights[l],
                fan_out,
                1,
            );
            if l + 1 < self.layers() {
                z.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            outs.push(z);
        }
        outs
    }

    /// Predictions for `n` rows of `x` (n x sizes[L]).
    pub fn forward(&self, x: &[f32], n: usize) -> Vec<f32> {
        self.activations(x, n).pop().unwrap_or_default()
    }

    /// The mean squared error over all n x d_out entries and its gradient.
    pub fn mse_gradient(&self, x: &[f32], y: &[f32], n: usize) -> (f32, Gradients) {
        let outs = self.activations(x, n);
        let pred = &outs[self.layers() - 1];
        assert_eq!(y.len(), pred.len());
        let count = pred.len() as f32;
        let loss = pred.iter().zip(y).map(|(p, t)| (p - t) * (p - t)).sum::<f32>() / count;
        // dz: the gradient at the current layer's pre-activation, walked from the top down.
        let mut dz: Vec<f32> = pred.iter().zip(y).map(|(p, t)| 2.0 * (p - t) / count).collect();
        let mut grads = Gradients { weights: vec![Vec::new(); self.layers()], biases: vec![Vec::new(); self.layers()] };
        for l in (0..self.layers()).rev() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let input = if l == 0 { x } else { &outs[l - 1] };
            // dW = input^T dz (fan_in x fan_out); db = column sums of dz.
            let mut dw = vec![0.0; fan_in * fan_out];
            crate::kernels::gemm::matmul(fan_in, fan_out, n, &mut dw, false, input, 1, fan_in, &dz, fan_out, 1);
            let mut db = vec![0.0; fan_out];
            for row in dz.chunks(fan_out) {
                db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
            }
            grads.weights[l] = dw;
            grads.biases[l] = db;
            if l > 0 {
                // d input = dz W^T, masked by the ReLU that produced the input.
                let mut dh = vec![0.0; n * fan_in];
                crate::kernels::gemm::matmul(
                    n,
                    fan_in,
                    fan_out,
                    &mut dh,
                    false,
                    &dz,
                    fan_out,
                    1,
                    &self.weights[l],
                    1,
                    fan_out,
                );
                dh.iter_mut().zip(input).for_each(|(g, a)| {
                    if *a <= 0.0 {
                        *g = 0.0
                    }
                });
                dz = dh;
            }
        }
        (loss, grads)
    }
}
