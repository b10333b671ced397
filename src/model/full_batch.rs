//! The dense MLP's gradient over a whole batch, fused: NFQ's Rprop fit takes a gradient over
//! every transition of its growing batch 30 times per Q-iteration, which is most of a trial's
//! time.
//!
//! The batch runs in blocks of [`BLOCK`] rows, each forward and then backward while its
//! activations are still in the core's cache, through the register-tiled product of
//! [`crate::kernels::dense`]. Layer widths are padded to whole vectors with zero weights, but
//! every product's inner dimension is the real width, so a padded unit is never read and its
//! gradient is dropped. The weights are laid out once per gradient: in column strips for the
//! forward pass and transposed for the backward one.
//!
//! The rows fall into at most [`PARTS`] partitions of whole [`GRAIN`]s, fixed by the row count;
//! each partition is summed into its own gradient in row order, and the partitions are summed
//! in order. The loss is summed grain by grain. So the bits depend neither on the thread count
//! nor on the block size.

use rayon::prelude::*;

use crate::kernels::dense::{Init, LANES, MR, Strided, tile};
use crate::kernels::sigmoid::sigmoid;
use crate::model::mlp::{Activation, Gradients, Mlp};

/// Rows per unit of a partition and of the loss's sums.
pub const GRAIN: usize = 48;
/// Rows per block (whole grains). Each block makes one pass over the weights (laid out twice)
/// and their gradient, 256 KB each at 250 units and together more than a core's L2 cache
/// holds, so the more rows a block has, the fewer such passes per row; but its activations
/// (four buffers of 96 rows x 272 floats here) must stay in L2 too.
pub const BLOCK: usize = 2 * GRAIN;
/// The most partitions of a batch (a few per core, so that cores finish together).
pub const PARTS: usize = 8;
/// Columns per strip of a laid-out weight matrix (the widest tile).
const STRIP: usize = 2 * LANES;

/// A weight matrix, zero-padded to `k x n` and stored in column strips of [`STRIP`] (the last
/// may be one vector wide), each strip's rows contiguous: what a tile reads as its B.
#[derive(Default)]
struct Strips {
    k: usize,
    n: usize,
    data: Vec<f32>,
}

impl Strips {
    /// From `rows x cols` row-major `m` read as element (p, j) = m[p * rs + j * cs].
    fn lay_out(&mut self, m: &[f32], (rows, cols): (usize, usize), (rs, cs): (usize, usize), (k, n): (usize, usize)) {
        self.k = k;
        self.n = n;
        self.data.clear();
        self.data.resize(k * n, 0.0);
        // Strip by strip on every core: done once per gradient, it is otherwise serial time.
        self.data.par_chunks_mut(k * STRIP).enumerate().for_each(|(i, strip)| {
            let (s, w) = (i * STRIP, strip.len() / k);
            for p in 0..rows {
                for j in s..(s + w).min(cols) {
                    strip[p * w + j - s] = m[p * rs + j * cs];
                }
            }
        });
    }

    /// Strip `s`'s first column, width and rows.
    fn strip(&self, s: usize) -> (usize, usize, &[f32]) {
        let j = s * STRIP;
        let w = STRIP.min(self.n - j);
        (j, w, &self.data[j * self.k..][..self.k * w])
    }
}

/// C (rows x n, row stride ldc) (+)= A B for A (rows x b.k, row stride lda), tile by tile.
fn product(rows: usize, a: &[f32], lda: usize, b: &Strips, c: &mut [f32], ldc: usize, init: Init) {
    for s in 0..b.n.div_ceil(STRIP) {
        let (j, w, strip) = b.strip(s);
        let init = match init {
            Init::Row(r) => Init::Row(&r[j..]),
            other => other,
        };
        for i in (0..rows).step_by(MR) {
            let a = Strided { data: &a[i * lda..], rs: lda, cs: 1 };
            tile(MR.min(rows - i), w / LANES, b.k, a, strip, w, &mut c[i * ldc + j..], ldc, init);
        }
    }
}

/// dW (k x n) (+)= A^T D over a block's `rows` rows, with A (rows x k, row stride lda) and D
/// (rows x n, row stride ldd) read in place.
#[allow(clippy::too_many_arguments)]
fn weight_gradient(
    rows: usize,
    a: &[f32],
    lda: usize,
    (d, ldd): (&[f32], usize),
    k: usize,
    n: usize,
    dw: &mut [f32],
    init: Init,
) {
    for j in (0..n).step_by(STRIP) {
        let w = STRIP.min(n - j);
        for i in (0..k).step_by(MR) {
            // The next tile's rows of dW, which the block before has mostly pushed out to L3:
            // asked for while this tile runs, they are in L1 when the next one starts.
            let (ni, nj) = if i + MR < k { (i + MR, j) } else { (0, j + STRIP) };
            if nj < n {
                let nw = STRIP.min(n - nj);
                for r in ni..(ni + MR).min(k) {
                    // Every line the row's nw columns touch, aligned or not.
                    for c in (0..nw).step_by(LANES).chain([nw - 1]) {
                        prefetch(&dw[r * n + nj + c..]);
                    }
                }
            }
            let a = Strided { data: &a[i..], rs: 1, cs: lda };
            tile(MR.min(k - i), w / LANES, rows, a, &d[j..], ldd, &mut dw[i * n + j..], n, init);
        }
    }
}

/// Asks for the cache line that holds `p[0]` (a hint: it changes no value).
#[inline(always)]
fn prefetch(p: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch reads nothing into the program and cannot fault; the pointer is in
    // bounds anyway.
    unsafe {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        _mm_prefetch::<_MM_HINT_T0>(p.as_ptr().cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// One partition's buffers and its part of the gradient (padded shapes).
#[derive(Default)]
struct Part {
    /// Every layer's output for the current block (the last one is the prediction).
    outs: Vec<Vec<f32>>,
    /// The gradient at the current layer's pre-activation, and at the layer below.
    delta: Vec<f32>,
    below: Vec<f32>,
    /// The prediction's real columns and the loss's gradient in them, as the loss sees them.
    pred: Vec<f32>,
    dpred: Vec<f32>,
    dw: Vec<Vec<f32>>,
    db: Vec<Vec<f32>>,
    loss: f32,
}

/// A network's weights as the tiles read them.
#[derive(Default)]
struct Layout {
    /// Layer widths: the input's as it is, every other rounded up to whole vectors.
    widths: Vec<usize>,
    forward: Vec<Strips>,
    /// Each layer's weights transposed, for the gradient at its input (unused for the first
    /// layer: the input's gradient is not needed).
    backward: Vec<Strips>,
    bias: Vec<Vec<f32>>,
}

impl Layout {
    fn lay_out(&mut self, net: &Mlp) {
        let layers = net.sizes.len() - 1;
        self.widths.clear();
        self.widths.push(net.sizes[0]);
        self.widths.extend(net.sizes[1..].iter().map(|s| s.div_ceil(LANES) * LANES));
        self.forward.resize_with(layers, Strips::default);
        self.backward.resize_with(layers, Strips::default);
        self.bias.resize_with(layers, Vec::new);
        for l in 0..layers {
            let (fan_in, fan_out) = (net.sizes[l], net.sizes[l + 1]);
            let (k, n) = (self.widths[l], self.widths[l + 1]);
            // The inner dimension stays unpadded: the padded units' outputs are never read.
            self.forward[l].lay_out(&net.weights[l], (fan_in, fan_out), (fan_out, 1), (fan_in, n));
            if l > 0 {
                self.backward[l].lay_out(&net.weights[l], (fan_out, fan_in), (1, fan_out), (fan_out, k));
            }
            self.bias[l].clear();
            self.bias[l].extend_from_slice(&net.biases[l]);
            self.bias[l].resize(n, 0.0);
        }
    }

    /// Forward and backward over one block of `rows` rows starting at row `first`, its
    /// gradient summed into the part's (or starting it, with `Init::Zero`).
    #[allow(clippy::too_many_arguments)]
    fn block(
        &self,
        part: &mut Part,
        x: &[f32],
        first: usize,
        rows: usize,
        out_width: usize,
        init: Init,
        loss: &impl Fn(usize, &[f32], &mut [f32]) -> f32,
    ) {
        let layers = self.forward.len();
        let Part { outs, delta, below, pred, dpred, dw, db, loss: total } = part;
        outs.resize_with(layers, Vec::new);
        dw.resize_with(layers, Vec::new);
        db.resize_with(layers, Vec::new);
        // Row strides: the input's rows as they lie, every other buffer's `stride(width)`.
        let ld = |l: usize| if l == 0 { self.widths[0] } else { stride(self.widths[l]) };
        for l in 0..layers {
            let (n, lda, ldc) = (self.widths[l + 1], ld(l), ld(l + 1));
            let (done, here) = outs.split_at_mut(l);
            let input = if l == 0 { x } else { &done[l - 1][..rows * lda] };
            let z = &mut here[0];
            z.resize(rows * ldc, 0.0);
            product(rows, input, lda, &self.forward[l], z, ldc, Init::Row(&self.bias[l]));
            if l + 1 < layers {
                z.chunks_mut(ldc).take(rows).for_each(|row| sigmoid(&mut row[..n]));
            }
        }

        // The loss sees the real outputs only; its gradient goes back into the padded width.
        let (n_out, ld_out) = (self.widths[layers], ld(layers));
        pred.clear();
        dpred.clear();
        for r in 0..rows {
            pred.extend_from_slice(&outs[layers - 1][r * ld_out..][..out_width]);
        }
        dpred.resize(rows * out_width, 0.0);
        for g in (0..rows).step_by(GRAIN) {
            let span = g * out_width..(g + GRAIN).min(rows) * out_width;
            *total += loss(first + g, &pred[span.clone()], &mut dpred[span]);
        }
        delta.resize(rows * ld_out, 0.0);
        for (d, g) in delta.chunks_mut(ld_out).zip(dpred.chunks(out_width)) {
            d[..out_width].copy_from_slice(g);
            d[out_width..n_out].fill(0.0);
        }

        for l in (0..layers).rev() {
            let (k, n, lda, ldd) = (self.widths[l], self.widths[l + 1], ld(l), ld(l + 1));
            let input = if l == 0 { x } else { &outs[l - 1][..rows * lda] };
            let fan_in = self.forward[l].k;
            dw[l].resize(fan_in * n, 0.0);
            weight_gradient(rows, input, lda, (delta, ldd), fan_in, n, &mut dw[l], init);
            bias_gradient(&delta[..rows * ldd], ldd, n, &mut db[l], init);
            if l > 0 {
                // Every element of the padded width is written (the product starts from zero).
                below.resize(rows * lda, 0.0);
                product(rows, delta, ldd, &self.backward[l], below, lda, Init::Zero);
                for (g, a) in below.chunks_mut(lda).zip(input.chunks(lda)).take(rows) {
                    sigmoid_backward(&mut g[..k], &a[..k]);
                }
                std::mem::swap(delta, below);
            }
        }
    }
}

/// The row stride of a block's buffers for a layer `width` floats wide (whole vectors): an odd
/// number of vectors, each one 64-byte cache line. The weight gradient reads a block's rows
/// down each column; at 256 floats (1 KB) apart they fall into 4 of the L1 cache's 64 sets and
/// evict each other, at an odd number of lines apart (272 floats for 250 units) they spread
/// over every set.
fn stride(width: usize) -> usize {
    ((width / LANES) | 1) * LANES
}

/// db (+)= the column sums of `delta`'s first n columns (rows `ld` apart), row by row.
fn bias_gradient(delta: &[f32], ld: usize, n: usize, db: &mut Vec<f32>, init: Init) {
    db.resize(n, 0.0);
    if let Init::Zero = init {
        db.fill(0.0);
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { column_sums_avx512(delta, ld, db) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { column_sums_avx2(delta, ld, db) };
    }
    column_sums(delta, ld, db)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn column_sums_avx2(delta: &[f32], ld: usize, db: &mut [f32]) {
    column_sums(delta, ld, db)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn column_sums_avx512(delta: &[f32], ld: usize, db: &mut [f32]) {
    column_sums(delta, ld, db)
}

#[inline(always)]
fn column_sums(delta: &[f32], ld: usize, db: &mut [f32]) {
    for row in delta.chunks(ld) {
        db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
    }
}

/// The gradient through the sigmoid whose output is `a` ([`Activation::backward`], vectorised).
fn sigmoid_backward(g: &mut [f32], a: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { sigmoid_backward_avx512(g, a) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { sigmoid_backward_avx2(g, a) };
    }
    Activation::Sigmoid.backward(g, a)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sigmoid_backward_avx2(g: &mut [f32], a: &[f32]) {
    Activation::Sigmoid.backward(g, a)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sigmoid_backward_avx512(g: &mut [f32], a: &[f32]) {
    Activation::Sigmoid.backward(g, a)
}

/// The buffers and laid-out weights of [`FullBatch::gradient`], kept from one call to the
/// next so a fit allocates nothing per epoch.
#[derive(Default)]
pub struct FullBatch {
    layout: Layout,
    parts: Vec<Part>,
    total: Gradients,
}

impl FullBatch {
    /// The loss of `n` rows of `x` and its gradient in the parameters of a sigmoid network.
    /// `loss(first, pred, grad)` gets the predictions of rows `first..` (row-major, the
    /// network's output width), writes the loss's gradient in them into `grad` (zeroed) and
    /// returns their part of the loss, which is a sum over rows.
    pub fn gradient<'s>(
        &'s mut self,
        net: &Mlp,
        x: &[f32],
        n: usize,
        loss: impl Fn(usize, &[f32], &mut [f32]) -> f32 + Sync,
    ) -> (f32, &'s Gradients) {
        self.gradient_in_blocks(BLOCK, net, x, n, loss)
    }

    /// [`FullBatch::gradient`] in blocks of `block` rows (whole grains).
    fn gradient_in_blocks<'s>(
        &'s mut self,
        block: usize,
        net: &Mlp,
        x: &[f32],
        n: usize,
        loss: impl Fn(usize, &[f32], &mut [f32]) -> f32 + Sync,
    ) -> (f32, &'s Gradients) {
        assert!(n >= 1, "a gradient needs at least one row");
        assert!(block >= GRAIN && block % GRAIN == 0, "a block is whole grains: {block}");
        assert!(net.sizes.iter().all(|&s| s >= 1), "every layer needs a unit: {:?}", net.sizes);
        assert_eq!(net.activation, Activation::Sigmoid, "the fused gradient is the sigmoid network's");
        let d_in = net.sizes[0];
        assert_eq!(x.len(), n * d_in);
        let FullBatch { layout, parts, total } = self;
        layout.lay_out(net);
        let grains = n.div_ceil(GRAIN);
        let count = PARTS.min(grains);
        parts.resize_with(count, Part::default);
        let out_width = *net.sizes.last().unwrap();
        let layout = &*layout;
        parts[..count].par_iter_mut().enumerate().for_each(|(p, part)| {
            let (from, to) = (p * grains / count * GRAIN, ((p + 1) * grains / count * GRAIN).min(n));
            part.loss = 0.0;
            for first in (from..to).step_by(block) {
                let rows = block.min(to - first);
                let init = if first == from { Init::Zero } else { Init::Accumulate };
                layout.block(part, &x[first * d_in..][..rows * d_in], first, rows, out_width, init, &loss);
            }
        });

        // Partitions summed in order, into the network's own (unpadded) shapes.
        let parts = &parts[..count];
        let layers = net.sizes.len() - 1;
        total.weights.resize_with(layers, Vec::new);
        total.biases.resize_with(layers, Vec::new);
        for l in 0..layers {
            let (fan_in, fan_out, n_pad) = (net.sizes[l], net.sizes[l + 1], layout.widths[l + 1]);
            let w = &mut total.weights[l];
            w.resize(fan_in * fan_out, 0.0);
            // Row by row on every core (each row's sum still in partition order).
            w.par_chunks_mut(fan_out).with_min_len(8).enumerate().for_each(|(i, row)| {
                row.copy_from_slice(&parts[0].dw[l][i * n_pad..][..fan_out]);
                for part in &parts[1..] {
                    row.iter_mut().zip(&part.dw[l][i * n_pad..][..fan_out]).for_each(|(s, v)| *s += v);
                }
            });
            let b = &mut total.biases[l];
            b.clear();
            b.extend_from_slice(&parts[0].db[l][..fan_out]);
            for part in &parts[1..] {
                b.iter_mut().zip(&part.db[l]).for_each(|(s, v)| *s += v);
            }
        }
        let value = parts.iter().map(|p| p.loss).fold(0.0, |s, v| s + v);
        (value, &*total)
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::model::mlp::Scratch;

    /// A loss on some outputs of some rows (as NFQ's sees one action per transition).
    fn masked(first: usize, pred: &[f32], grad: &mut [f32], d_out: usize, n: usize) -> f32 {
        let mut loss = 0.0;
        for (i, (p, g)) in pred.chunks(d_out).zip(grad.chunks_mut(d_out)).enumerate() {
            let j = (first + i) % d_out;
            let err = p[j] - 0.3;
            loss += err * err / n as f32;
            g[j] = 2.0 * err / n as f32;
        }
        loss
    }

    fn network(sizes: &[usize], seed: u64) -> Mlp {
        Mlp::new(sizes, Activation::Sigmoid, &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed))
    }

    fn inputs(n: usize, d: usize) -> Vec<f32> {
        (0..n * d).map(|i| ((i * 37 % 23) as f32 - 11.0) / 5.0).collect()
    }

    /// Against the chunked gradient of the dense MLP (itself checked against autograd), for
    /// widths that are not whole vectors and row counts that leave part blocks and partitions.
    #[test]
    fn matches_the_dense_mlps_gradient() {
        for (sizes, n) in [(vec![3, 20, 37, 2], 5), (vec![10, 250, 250, 3], 2000), (vec![4, 16, 1], 97)] {
            let net = network(&sizes, 7);
            let d_out = *sizes.last().unwrap();
            let x = inputs(n, sizes[0]);
            let mut fused = FullBatch::default();
            let (loss, g) = fused.gradient(&net, &x, n, |first, p, g| masked(first, p, g, d_out, n));
            let mut scratch = Scratch::default();
            let (want, w) = net.gradient(&mut scratch, &x, n, |first, p| {
                let mut g = vec![0.0; p.len()];
                (masked(first, p, &mut g, d_out, n), g)
            });
            assert!((loss - want).abs() <= 1e-5 * want.abs(), "{sizes:?}: loss {loss} against {want}");
            for (i, (ours, theirs)) in g.slices().into_iter().zip(w.slices()).enumerate() {
                assert_eq!(ours.len(), theirs.len());
                let scale = theirs.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let worst = ours.iter().zip(theirs).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                assert!(scale > 0.0 && worst <= 1e-4 * scale, "{sizes:?}, slice {i}: off by {worst} of {scale}");
            }
        }
    }

    /// The same bits in blocks of one grain as in blocks of two or three.
    #[test]
    fn bits_do_not_depend_on_the_block_size() {
        let net = network(&[6, 40, 40, 3], 5);
        let n = 1000;
        let x = inputs(n, 6);
        let bits = |block: usize| {
            let mut fused = FullBatch::default();
            let (loss, g) = fused.gradient_in_blocks(block, &net, &x, n, |first, p, g| masked(first, p, g, 3, n));
            (loss.to_bits(), g.slices().into_iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>())
        };
        let one = bits(GRAIN);
        assert_eq!(bits(2 * GRAIN), one);
        assert_eq!(bits(3 * GRAIN), one);
    }

    /// The same bits on 1 thread and on 3, and from a reused set of buffers.
    #[test]
    fn bits_do_not_depend_on_the_thread_count() {
        let net = network(&[6, 40, 40, 3], 11);
        let n = 1000;
        let x = inputs(n, 6);
        let run = |threads: usize, fused: &mut FullBatch| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let (loss, g) = fused.gradient(&net, &x, n, |first, p, g| masked(first, p, g, 3, n));
                (loss.to_bits(), g.slices().into_iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>())
            })
        };
        let mut fused = FullBatch::default();
        let one = run(1, &mut fused);
        assert_eq!(run(3, &mut FullBatch::default()), one);
        assert_eq!(run(2, &mut fused), one);
    }
}
