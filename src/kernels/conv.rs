//! The encoder on the CPU, fast, as candle custom ops in NHWC layout with their own backward:
//! [`conv_stack`] runs the whole network (three conv layers, three fully connected layers) as
//! one op (what the encoder uses: nothing between the layers passes through autograd, large
//! buffers are recycled), [`conv_relu`] one conv layer.
//!
//! Two sets of kernels compute a layer (conv k x k / stride s + bias + ReLU), [`Kernels`]:
//! - direct AVX-512 kernels ([`direct`]) where the CPU has AVX-512 and the channels come in
//!   multiples of 16 (every layer of the paper's network but the image's 3 input channels, whose
//!   gradient is never needed). The stack then runs depth first: each image goes through every
//!   layer before the next, forward and backward, so activations and the gradients passed down
//!   stay in cache.
//! - im2col + GEMM over L2-sized chunks elsewhere: im2col (rows = output pixels, columns =
//!   (ky, kx, c_in)) times the weights reordered to (ky, kx, c_in) x c_out; backward as GEMMs
//!   (weights: cols^T dz, im2col recomputed per chunk; input: dz W^T, then col2im).
//!
//! Both skip the image's gradient, mask by ReLU from the saved outputs, and split the batch into
//! a fixed set of groups summed in order, so results do not depend on the thread count. Stock
//! candle computes the same numbers through generic conv2d/conv_transpose2d kernels ~20x
//! slower; the plain candle path stays in [`crate::model::encoder`] as the reference the tests compare
//! against.

use std::cell::RefCell;
use std::ops::Range;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use crate::kernels::direct;
use crate::kernels::gemm::matmul;

#[cfg(target_arch = "x86_64")]

/// Which kernels the ops run on. Both compute the same numbers (summed in other orders).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Kernels {
    /// The direct AVX-512 kernels for every layer they apply to (an AVX-512 CPU, channels in
    /// multiples of 16), else im2col + GEMM.
    #[default]
    Best,
    /// im2col + GEMM for every layer: what CPUs without AVX-512 run (tests pin it).
    Gemm,
}

/// Whether a layer runs on the direct AVX-512 kernels (else im2col + GEMM).
fn use_direct(g: &Geometry, input_grad: bool, kernels: Kernels) -> bool {
    #[cfg(target_arch = "x86_64")]
    return kernels == Kernels::Best && direct::applies(g, input_grad);
    #[cfg(not(target_arch = "x86_64"))]
    return false;
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Geometry {
    pub(super) n: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) k: usize,
    pub(super) stride: usize,
    pub(super) pad: usize,
    pub(super) ho: usize,
    pub(super) wo: usize,
}

impl Geometry {
    /// Rows of the im2col matrix (output pixels of the batch) and its columns.
    pub(super) fn m(&self) -> usize {
        self.n * self.ho * self.wo
    }
    pub(super) fn kdim(&self) -> usize {
        self.k * self.k * self.cin
    }
}

pub struct ConvRelu {
    pub stride: usize,
    pub pad: usize,
    /// Whether the input needs a gradient (false for the image).
    pub input_grad: bool,
    pub kernels: Kernels,
}

/// The batch is split into this many contiguous groups of images, whatever the thread count,
/// and each group is processed in small chunks whose im2col fits in L2: the work and its
/// summation order are fixed, so results do not depend on the number of threads.
const GROUPS: usize = 16;
/// Target im2col chunk size in floats (~512 KiB).
const CHUNK_FLOATS: usize = 1 << 17;

/// `x`: N x H x W x C_in (NHWC), `w`: C_out x C_in x k x k (PyTorch layout), `b`: C_out.
/// Returns relu(conv(x, w) + b) as N x H_out x W_out x C_out.
pub fn conv_relu(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    (stride, pad): (usize, usize),
    input_grad: bool,
    kernels: Kernels,
) -> Result<Tensor> {
    let op = ConvRelu { stride, pad, input_grad, kernels };
    x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, op)
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    if !l.is_contiguous() {
        candle_core::bail!("conv_relu: non-contiguous input");
    }
    Ok(&s.as_slice::<f32>()?[l.start_offset()..l.start_offset() + l.shape().elem_count()])
}

/// Runs `f` on the CPU slice of an f32 tensor (made contiguous first), without copying it out.
pub fn with_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(slice(s, layout)?),
        _ => candle_core::bail!("expected a tensor on the CPU"),
    }
}

impl ConvRelu {
    fn geometry(&self, x: &Shape, w: &Shape) -> Result<Geometry> {
        let (n, h, wd, cin) = x.dims4()?;
        let (cout, cin2, k, k2) = w.dims4()?;
        if cin != cin2 || k != k2 {
            candle_core::bail!("conv_relu: input {x:?} and weights {w:?} do not match");
        }
        let ho = (h + 2 * self.pad - k) / self.stride + 1;
        let wo = (wd + 2 * self.pad - k) / self.stride + 1;
        Ok(Geometry { n, h, w: wd, cin, cout, k, stride: self.stride, pad: self.pad, ho, wo })
    }
}

/// Weights C_out x C_in x k x k -> matrix (ky, kx, c_in) x c_out.
fn weights_matrix(w: &[f32], g: &Geometry) -> Vec<f32> {
    let (k, cin, cout) = (g.k, g.cin, g.cout);
    let mut out = vec![0f32; g.kdim() * cout];
    for co in 0..cout {
        for ci in 0..cin {
            for ky in 0..k {
                for kx in 0..k {
                    out[((ky * k + kx) * cin + ci) * cout + co] = w[((co * cin + ci) * k + ky) * k + kx];
                }
            }
        }
    }
    out
}

/// The kernel's horizontal reach at output column `ox`: the first input column, and the
/// in-bounds kernel columns `kx0..kx1` (NHWC makes them one contiguous run of pixels).
fn reach(g: &Geometry, ox: usize) -> (isize, usize, usize) {
    let ix0 = (ox * g.stride) as isize - g.pad as isize;
    let kx0 = (-ix0).max(0) as usize;
    let kx1 = ((g.w as isize - ix0).max(0) as usize).min(g.k);
    (ix0, kx0, kx1.max(kx0))
}

/// im2col of images `imgs` into `cols` (rows: their output pixels; columns: (ky, kx, c_in)).
fn im2col(x: &[f32], g: &Geometry, imgs: Range<usize>, cols: &mut Vec<f32>) {
    let (kd, kc) = (g.kdim(), g.k * g.cin);
    let len = imgs.len() * g.ho * g.wo * kd;
    // Every entry is written below (copies or padding zeros): no need to clear.
    if cols.len() < len {
        cols.resize(len, 0.0);
    }
    for (i, n) in imgs.enumerate() {
        let img = &x[n * g.h * g.w * g.cin..(n + 1) * g.h * g.w * g.cin];
        let out = &mut cols[i * g.ho * g.wo * kd..(i + 1) * g.ho * g.wo * kd];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let (ix0, kx0, kx1) = reach(g, ox);
                let row = &mut out[(oy * g.wo + ox) * kd..(oy * g.wo + ox + 1) * kd];
                for ky in 0..g.k {
                    let seg = &mut row[ky * kc..(ky + 1) * kc];
                    let iy = (oy * g.stride + ky) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        seg.fill(0.0); // padding
                        continue;
                    }
                    seg[..kx0 * g.cin].fill(0.0);
                    seg[kx1 * g.cin..].fill(0.0);
                    let src = (iy as usize * g.w + (ix0 + kx0 as isize) as usize) * g.cin;
                    seg[kx0 * g.cin..kx1 * g.cin].copy_from_slice(&img[src..src + (kx1 - kx0) * g.cin]);
                }
            }
        }
    }
}

/// Adds each row of `dcols` (the output pixels of `nimg` images) back onto the input pixels
/// it was gathered from, in `dx` (those images' input gradient).
fn col2im(dcols: &[f32], g: &Geometry, nimg: usize, dx: &mut [f32]) {
    let (kd, kc) = (g.kdim(), g.k * g.cin);
    for i in 0..nimg {
        let rows = &dcols[i * g.ho * g.wo * kd..(i + 1) * g.ho * g.wo * kd];
        let img = &mut dx[i * g.h * g.w * g.cin..(i + 1) * g.h * g.w * g.cin];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let (ix0, kx0, kx1) = reach(g, ox);
                let row = &rows[(oy * g.wo + ox) * kd..(oy * g.wo + ox + 1) * kd];
                for ky in 0..g.k {
                    let iy = (oy * g.stride + ky) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize || kx1 == kx0 {
                        continue;
                    }
                    let dst = (iy as usize * g.w + (ix0 + kx0 as isize) as usize) * g.cin;
                    let src = &row[ky * kc + kx0 * g.cin..ky * kc + kx1 * g.cin];
                    for (d, s) in img[dst..dst + src.len()].iter_mut().zip(src) {
                        *d += s;
                    }
                }
            }
        }
    }
}

/// Contiguous image ranges: GROUPS groups, each cut into chunks of `chunk` images.
fn groups(n: usize, chunk: usize) -> Vec<Vec<Range<usize>>> {
    let g = GROUPS.min(n).max(1);
    (0..g)
        .map(|i| {
            let (a, b) = (i * n / g, (i + 1) * n / g);
            (a..b).step_by(chunk).map(|s| s..(s + chunk).min(b)).collect()
        })
        .collect()
}

/// Large activation and gradient buffers, recycled between steps: the allocator would hand
/// them back to the OS and the next step would pay for zeroed pages again.
static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

/// A zeroed buffer of `len` floats, recycled when one is free.
fn buffer(len: usize) -> Vec<f32> {
    let mut v = reused(len);
    v.fill(0.0);
    v
}

/// A buffer of `len` floats with arbitrary (initialised) contents, for outputs that are
/// written in full: the smallest free one that fits, without clearing it.
fn reused(len: usize) -> Vec<f32> {
    let mut pool = POOL.lock().unwrap();
    let fit = (0..pool.len()).filter(|&i| pool[i].capacity() >= len).min_by_key(|&i| pool[i].capacity());
    let mut v = match fit {
        Some(i) => pool.swap_remove(i),
        None => Vec::with_capacity(len),
    };
    drop(pool);
    if v.len() < len {
        v.resize(len, 0.0);
    }
    v.truncate(len);
    v
}

fn recycle(mut v: Vec<f32>) {
    let mut pool = POOL.lock().unwrap();
    if v.capacity() > 0 && pool.len() < 24 {
        // Keep the initialised length: `reused` need not clear what it hands out again.
        let cap = v.capacity();
        if v.len() < cap {
            v.resize(cap, 0.0);
        }
        pool.push(v);
    }
}

thread_local! {
    /// Per-thread scratch (im2col, dz, dcols chunks): allocated once, reused every step.
    static SCRATCH: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// relu(conv(x) + b) of a whole batch (NHWC in and out).
fn forward_layer(x: &[f32], g: &Geometry, w: &[f32], b: &[f32], kernels: Kernels) -> Vec<f32> {
    let wmat = weights_matrix(w, g);
    let (kd, cout, px) = (g.kdim(), g.cout, g.ho * g.wo);
    let chunk = (CHUNK_FLOATS / (px * kd)).max(1);
    let mut y = reused(g.m() * cout); // every entry is written by the GEMM
    // Split y into the groups' disjoint row ranges and fill them in parallel.
    let plan = groups(g.n, chunk);
    let mut parts: Vec<(&Vec<Range<usize>>, &mut [f32])> = Vec::new();
    let mut rest = y.as_mut_slice();
    for grp in &plan {
        let len = grp.iter().map(|r| r.len()).sum::<usize>() * px * cout;
        let (head, tail) = rest.split_at_mut(len);
        parts.push((grp, head));
        rest = tail;
    }
    let fast = use_direct(g, false, kernels);
    parts.into_par_iter().for_each(|(grp, mut out)| {
        SCRATCH.with_borrow_mut(|[cols, _, _]| {
            #[cfg(target_arch = "x86_64")]
            if fast {
                let imgs = grp[0].start..grp.last().map_or(0, |r| r.end);
                return direct::forward_images(x, g, (&wmat, b), imgs, cols, out);
            }
            for imgs in grp {
                let rows = imgs.len() * px;
                im2col(x, g, imgs.clone(), cols);
                let (ych, tail) = out.split_at_mut(rows * cout);
                matmul(rows, cout, kd, ych, false, cols, kd, 1, &wmat, cout, 1);
                for row in ych.chunks_mut(cout) {
                    for (v, bias) in row.iter_mut().zip(b) {
                        *v = (*v + bias).max(0.0);
                    }
                }
                out = tail;
            }
        })
    });
    y
}

/// How a layer's backward handles the ReLU masks between the layers of a stack: each layer
/// masks the input gradient it passes down with its input (the lower layer's ReLU output) > 0,
/// while that gradient is still in cache, so the lower layer reads the gradient once and not its
/// output too.
#[derive(Clone, Copy, Default)]
struct Masks {
    /// The output gradient is already zero wherever this layer's output is.
    upstream: bool,
    /// Zero the input gradient wherever the input is not positive.
    input: bool,
}

/// Gradients of one layer from its input `x`, output `y` and output gradient `gr`:
/// (input gradient if `input_grad`, weight gradient in PyTorch layout, bias gradient).
#[allow(clippy::too_many_arguments)]
fn backward_layer(
    x: &[f32],
    y: &[f32],
    gr: &[f32],
    g: &Geometry,
    w: &[f32],
    input_grad: bool,
    masks: Masks,
    kernels: Kernels,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let (kd, cout, px) = (g.kdim(), g.cout, g.ho * g.wo);
    let chunk = (CHUNK_FLOATS / (px * kd)).max(1);
    let plan = groups(g.n, chunk);
    let fast = use_direct(g, input_grad, kernels);
    // The GEMM path's input gradient needs the weights as a matrix, the direct kernels w^T.
    let wmat = if fast { Vec::new() } else { weights_matrix(w, g) };
    #[cfg(target_arch = "x86_64")]
    let wt = if fast && input_grad { direct::transposed_weights(w, g) } else { Vec::new() };
    let in_img = g.h * g.w * g.cin;
    let mut dx = match (input_grad, fast) {
        (false, _) => Vec::new(),
        (true, true) => reused(g.n * in_img), // the direct kernels write every entry
        (true, false) => buffer(g.n * in_img),
    };
    // Per group: partial dW and db (summed below in group order), its images' dx.
    let partials: Vec<(Vec<f32>, Vec<f32>)> = {
        let mut dx_parts: Vec<Option<&mut [f32]>> = Vec::new();
        let mut rest = dx.as_mut_slice();
        for grp in &plan {
            if input_grad {
                let len = grp.iter().map(|r| r.len()).sum::<usize>() * in_img;
                let (head, tail) = rest.split_at_mut(len);
                dx_parts.push(Some(head));
                rest = tail;
            } else {
                dx_parts.push(None);
            }
        }
        plan.par_iter()
            .zip(dx_parts)
            .map(|(grp, mut dxg)| {
                let mut dwmat = vec![0f32; kd * cout];
                let mut db = vec![0f32; cout];
                SCRATCH.with_borrow_mut(|[cols, dz, dcols]| {
                    for imgs in grp {
                        let rows = imgs.len() * px;
                        let r0 = imgs.start * px * cout;
                        // dz = grad * relu'(z), from the saved output (z > 0 exactly where y > 0).
                        let dz: &[f32] = if masks.upstream {
                            &gr[r0..r0 + rows * cout]
                        } else {
                            dz.resize(rows * cout, 0.0);
                            dz.truncate(rows * cout);
                            let (ys, gs) = (&y[r0..r0 + rows * cout], &gr[r0..r0 + rows * cout]);
                            for ((d, y), g) in dz.iter_mut().zip(ys).zip(gs) {
                                *d = if *y > 0.0 { *g } else { 0.0 };
                            }
                            dz
                        };
                        let below = |i: usize| &x[(imgs.start + i) * in_img..(imgs.start + i + 1) * in_img];
                        for row in dz.chunks_exact(cout) {
                            for (d, v) in db.iter_mut().zip(row) {
                                *d += v;
                            }
                        }
                        #[cfg(target_arch = "x86_64")]
                        if fast {
                            direct::weight_grad_images(x, g, dz, imgs.clone(), cols, &mut dwmat);
                            if let Some(d) = dxg.take() {
                                let (mine, tail) = d.split_at_mut(imgs.len() * in_img);
                                for (i, dxi) in mine.chunks_mut(in_img).enumerate() {
                                    let dzi = &dz[i * px * cout..(i + 1) * px * cout];
                                    direct::input_grad(g, dzi, &wt, dcols, dxi, masks.input.then(|| below(i)));
                                }
                                dxg = Some(tail);
                            }
                            continue;
                        }
                        // dW (kd x cout) += cols^T (kd x rows) dz (rows x cout).
                        im2col(x, g, imgs.clone(), cols);
                        matmul(kd, cout, rows, &mut dwmat, true, cols, 1, kd, dz, cout, 1);
                        if let Some(d) = dxg.take() {
                            // dcols (rows x kd) = dz W^T, scattered back onto the images.
                            if dcols.len() < rows * kd {
                                dcols.resize(rows * kd, 0.0); // overwritten by the GEMM below
                            }
                            matmul(rows, kd, cout, dcols, false, dz, cout, 1, &wmat, 1, cout);
                            let (mine, tail) = d.split_at_mut(imgs.len() * in_img);
                            col2im(dcols, g, imgs.len(), mine);
                            if masks.input {
                                for (i, dxi) in mine.chunks_mut(in_img).enumerate() {
                                    dxi.iter_mut()
                                        .zip(below(i))
                                        .for_each(|(d, x)| *d = if *x > 0.0 { *d } else { 0.0 });
                                }
                            }
                            dxg = Some(tail);
                        }
                    }
                });
                (dwmat, db)
            })
            .collect()
    };
    let (mut dwmat, mut db) = (vec![0f32; kd * cout], vec![0f32; cout]);
    for (pw, pb) in &partials {
        dwmat.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
        db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
    }
    (input_grad.then_some(dx), pytorch_weights(&dwmat, g), db)
}

impl CustomOp3 for ConvRelu {
    fn name(&self) -> &'static str {
        "conv-relu-nhwc"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.geometry(lx.shape(), lw.shape())?;
        let (x, w, b) = (slice(sx, lx)?, slice(sw, lw)?, slice(sb, lb)?);
        let y = forward_layer(x, &g, w, b, self.kernels);
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.ho, g.wo, g.cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.geometry(x.shape(), w.shape())?;
        let (dx, dw, db) = with_slice(x, |x| {
            with_slice(w, |w| {
                with_slice(res, |y| {
                    with_slice(grad, |gr| {
                        Ok(backward_layer(x, y, gr, &g, w, self.input_grad, Masks::default(), self.kernels))
                    })
                })
            })
        })?;
        let dx = match dx {
            Some(dx) => Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            None => None,
        };
        let dw = Tensor::from_vec(dw, w.shape(), w.device())?;
        let db = Tensor::from_vec(db, g.cout, w.device())?;
        Ok((dx, Some(dw), Some(db)))
    }
}

/// The whole encoder as one op: the conv layers, then the fully connected layers (ReLU after
/// all but the last). `x` is N x H x W x 3 (NHWC); the parameters come packed into one flat
/// tensor (conv w, b per layer, fc1.bias, then w, b of each later fully connected layer, PyTorch
/// layouts) and fc1.weight (D x F, over the features in (C, H, W) order; on its own, so the
/// largest parameter is not copied into the pack). Nothing inside passes through candle's
/// autograd: the large activations and their gradients (candle would build each gradient as
/// zeros + add) live in recycled buffers, and only the N x k output goes back to candle. (With
/// fc2 and fc3 as candle ops, their autograd cost more than the three conv layers' backward
/// at 32 x 32.)
pub struct ConvStack {
    /// (c_in, c_out) per conv layer.
    pub layers: Vec<(usize, usize)>,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
    /// Units of each fully connected layer (fc1 first).
    pub dense: Vec<usize>,
    pub kernels: Kernels,
    /// Each conv layer's output (NHWC), the features (NCHW) and each hidden fully connected
    /// layer's output; the last layer's output is the op's.
    saved: std::sync::Mutex<Vec<Vec<f32>>>,
}

/// `layers`: (c_in, c_out) per conv layer; `dense`: units per fully connected layer (a ReLU
/// after each but the last, so with a single one fc1 is linear).
pub fn conv_stack(
    x: &Tensor,
    packed: &Tensor,
    dense_weight: &Tensor,
    (layers, dense): (&[(usize, usize)], &[usize]),
    (kernel, stride, pad): (usize, usize, usize),
    kernels: Kernels,
) -> Result<Tensor> {
    if dense.first() != Some(&dense_weight.dim(0)?) {
        candle_core::bail!("conv_stack: fc1.weight {:?} does not match {dense:?} units", dense_weight.shape());
    }
    let saved = std::sync::Mutex::new(Vec::new());
    let op = ConvStack { layers: layers.to_vec(), kernel, stride, pad, dense: dense.to_vec(), kernels, saved };
    x.contiguous()?.apply_op3(&packed.contiguous()?, &dense_weight.contiguous()?, op)
}

/// Where a layer's weight and bias sit in the packed parameters.
type Spans = (Range<usize>, Range<usize>);

struct Offsets {
    conv: Vec<Spans>,
    /// fc1, fc2, ...; fc1's weight span is empty (its weight comes apart).
    dense: Vec<Spans>,
    len: usize,
}

impl ConvStack {
    fn geometries(&self, x: &Shape) -> Result<Vec<Geometry>> {
        let (n, mut h, mut w, c) = x.dims4()?;
        if c != self.layers[0].0 {
            candle_core::bail!("conv_stack: input has {c} channels, expected {}", self.layers[0].0);
        }
        let mut out = Vec::new();
        for &(cin, cout) in &self.layers {
            let ho = (h + 2 * self.pad - self.kernel) / self.stride + 1;
            let wo = (w + 2 * self.pad - self.kernel) / self.stride + 1;
            out.push(Geometry { n, h, w, cin, cout, k: self.kernel, stride: self.stride, pad: self.pad, ho, wo });
            (h, w) = (ho, wo);
        }
        Ok(out)
    }

    /// Where each parameter sits in the packed parameters: (weight, bias) of each conv layer,
    /// then of each fully connected layer (fc1's weight span empty); and the pack's length.
    fn offsets(&self) -> Offsets {
        let mut at = 0;
        let mut span = |w: usize, b: usize| {
            let w = at..at + w;
            at = w.end + b;
            (w.clone(), w.end..at)
        };
        let k2 = self.kernel * self.kernel;
        let conv = self.layers.iter().map(|&(cin, cout)| span(cout * cin * k2, cout)).collect();
        let fc1 = span(0, self.dense[0]);
        let dense = std::iter::once(fc1).chain(self.dense.windows(2).map(|d| span(d[1] * d[0], d[1]))).collect();
        Offsets { conv, dense, len: at }
    }
}

/// Per image, a rows x cols matrix -> cols x rows (NHWC <-> NCHW with rows = pixels, cols =
/// channels, or the reverse). Writes every element of `dst`.
fn transpose_images(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len());
    dst.par_chunks_mut(rows * cols).zip(src.par_chunks(rows * cols)).for_each(|(d, s)| {
        for (c, column) in d.chunks_exact_mut(rows).enumerate() {
            for (v, x) in column.iter_mut().zip(s[c..].iter().step_by(cols)) {
                *v = *x;
            }
        }
    });
}

/// The dense layer's GEMMs run as this many parallel parts (rows or columns): a fixed split, so
/// the bits do not depend on the thread count, and few parts, so each packs its operands once.
const DENSE_PARTS: usize = 4;

/// The smallest rayon split for a GEMM of `macs` multiply-adds: below ~8M (fc2 and fc3 at the
/// paper's batch: tens of microseconds) the parts run one after the other on the calling
/// thread, as handing them to the other worker costs about as much as it saves. The parts and
/// their order are the same either way.
fn min_len(macs: usize) -> usize {
    if macs < 1 << 23 { usize::MAX } else { 1 }
}

/// f w^T + b, then ReLU if `relu`: `f` is N x F, `w` D x F (PyTorch layout), out N x D.
fn dense_forward(f: &[f32], w: &[f32], b: &[f32], (nf, d): (usize, usize), relu: bool) -> Vec<f32> {
    let n = f.len() / nf;
    let rows = n.div_ceil(DENSE_PARTS);
    let mut y = reused(n * d); // written in full by the GEMM
    y.par_chunks_mut(rows * d).with_min_len(min_len(n * nf * d)).enumerate().for_each(|(i, out)| {
        matmul(out.len() / d, d, nf, out, false, &f[i * rows * nf..], nf, 1, w, 1, nf);
        for row in out.chunks_mut(d) {
            for (v, bias) in row.iter_mut().zip(b) {
                *v += bias;
                if relu {
                    *v = v.max(0.0);
                }
            }
        }
    });
    y
}

/// Gradients of a fully connected layer from its input `f`, its output `relu` where it has a
/// ReLU (to mask by), and the output gradient `gr`: (input gradient N x F, weight gradient
/// D x F, bias gradient D).
fn dense_backward(
    f: &[f32],
    relu: Option<&[f32]>,
    gr: &[f32],
    w: &[f32],
    (nf, d): (usize, usize),
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = f.len() / nf;
    let masked: Vec<f32>;
    let dz = match relu {
        Some(y) => {
            masked = y.iter().zip(gr).map(|(y, g)| if *y > 0.0 { *g } else { 0.0 }).collect();
            &masked
        }
        None => gr,
    };
    let mut db = vec![0f32; d];
    for row in dz.chunks(d) {
        db.iter_mut().zip(row).for_each(|(a, v)| *a += v);
    }
    // dW (D x F) = dz^T f, in column parts (each packs only its columns of f); then transposed
    // into place.
    let cols = nf.div_ceil(DENSE_PARTS);
    let parts: Vec<Vec<f32>> = (0..nf.div_ceil(cols))
        .into_par_iter()
        .with_min_len(min_len(n * nf * d))
        .map(|i| {
            let c = cols.min(nf - i * cols);
            let mut out = vec![0f32; d * c];
            matmul(d, c, n, &mut out, false, dz, 1, d, &f[i * cols..], nf, 1);
            out
        })
        .collect();
    let mut dw = vec![0f32; d * nf];
    for (i, part) in parts.iter().enumerate() {
        let c = part.len() / d;
        for (r, row) in part.chunks(c).enumerate() {
            dw[r * nf + i * cols..r * nf + i * cols + c].copy_from_slice(row);
        }
    }
    // df (N x F) = dz w, in row parts.
    let rows = n.div_ceil(DENSE_PARTS);
    let mut df = reused(n * nf);
    df.par_chunks_mut(rows * nf).with_min_len(min_len(n * nf * d)).enumerate().for_each(|(i, out)| {
        matmul(out.len() / nf, nf, d, out, false, &dz[i * rows * d..], d, 1, w, nf, 1);
    });
    (df, dw, db)
}

/// Splits each buffer into the groups' contiguous image ranges: per group, one mutable slice
/// per buffer (`per_image[i]` floats per image of buffer i).
fn group_slices<'a>(bufs: Vec<&'a mut [f32]>, per_image: &[usize], plan: &[Range<usize>]) -> Vec<Vec<&'a mut [f32]>> {
    let mut out: Vec<Vec<&mut [f32]>> = plan.iter().map(|_| Vec::new()).collect();
    for (buf, &len) in bufs.into_iter().zip(per_image) {
        let mut rest = buf;
        for (grp, imgs) in out.iter_mut().zip(plan) {
            let (head, tail) = rest.split_at_mut(imgs.len() * len);
            grp.push(head);
            rest = tail;
        }
    }
    out
}

/// The batch's groups as single image ranges (see [`GROUPS`]).
fn image_groups(n: usize) -> Vec<Range<usize>> {
    groups(n, n.max(1)).into_iter().map(|g| g[0].start..g.last().map_or(0, |r| r.end)).collect()
}

/// Every conv layer on the direct kernels, depth first: each image goes through all layers
/// before the next, so a layer reads its input from cache. Returns each layer's output.
/// (Keeping the padded inputs for the backward pass instead of padding again there was 10%
/// slower: more memory traffic.)
#[cfg(target_arch = "x86_64")]
fn stack_forward_direct(x: &[f32], gs: &[Geometry], params: &[(&[f32], &[f32])]) -> Vec<Vec<f32>> {
    let mats: Vec<Vec<f32>> = gs.iter().zip(params).map(|(g, (w, _))| weights_matrix(w, g)).collect();
    let outs: Vec<usize> = gs.iter().map(|g| g.ho * g.wo * g.cout).collect();
    let n = gs[0].n;
    let mut ys: Vec<Vec<f32>> = outs.iter().map(|len| reused(n * len)).collect(); // written in full
    let plan = image_groups(n);
    let in_img = gs[0].h * gs[0].w * gs[0].cin;
    let parts = group_slices(ys.iter_mut().map(|y| y.as_mut_slice()).collect(), &outs, &plan);
    parts.into_par_iter().zip(&plan).for_each(|(mut y, imgs)| {
        SCRATCH.with_borrow_mut(|[xp, _, _]| {
            for i in 0..imgs.len() {
                let n = imgs.start + i;
                for l in 0..gs.len() {
                    let (below, above) = y.split_at_mut(l);
                    let input: &[f32] = if l == 0 {
                        &x[n * in_img..(n + 1) * in_img]
                    } else {
                        &below[l - 1][i * outs[l - 1]..][..outs[l - 1]]
                    };
                    let padded = direct::sized(xp, direct::padded_len(&gs[l]));
                    direct::pad_into(input, &gs[l], padded);
                    direct::forward(
                        padded,
                        &gs[l],
                        &mats[l],
                        params[l].1,
                        &mut above[0][i * outs[l]..(i + 1) * outs[l]],
                    );
                }
            }
        })
    });
    ys
}

/// The backward pass of [`stack_forward_direct`], depth first per image: the gradient a layer
/// passes down never leaves the cache. `x` is the input, `ys` the layers' outputs from the
/// forward pass, `gr` the top output's gradient (NHWC). Returns each layer's (weight gradient
/// in PyTorch layout, bias gradient).
#[cfg(target_arch = "x86_64")]
fn stack_backward_direct(
    x: &[f32],
    ys: &[Vec<f32>],
    gr: &[f32],
    gs: &[Geometry],
    weights: &[&[f32]],
) -> Vec<(Vec<f32>, Vec<f32>)> {
    let wts: Vec<Vec<f32>> = gs.iter().zip(weights).map(|(g, w)| direct::transposed_weights(w, g)).collect();
    let top = gs.len() - 1;
    let plan = image_groups(gs[0].n);
    let in_img = |l: usize| gs[l].h * gs[l].w * gs[l].cin;
    let out_img = |l: usize| gs[l].ho * gs[l].wo * gs[l].cout;
    // Per group: every layer's partial dW ((ky, kx, c_in) x c_out) and db, summed in group order.
    type Grads = Vec<(Vec<f32>, Vec<f32>)>;
    let partials: Vec<Grads> = plan
        .par_iter()
        .map(|imgs| {
            let mut acc: Grads = gs.iter().map(|g| (vec![0f32; g.kdim() * g.cout], vec![0f32; g.cout])).collect();
            SCRATCH.with_borrow_mut(|[xp, _, dzp]| {
                // dz of each layer for the current image (the output gradient where the output is
                // positive), allocated once per group.
                let mut dz: Vec<Vec<f32>> = (0..gs.len()).map(|l| vec![0f32; out_img(l)]).collect();
                for n in imgs.clone() {
                    let (y, g) =
                        (&ys[top][n * out_img(top)..][..out_img(top)], &gr[n * out_img(top)..][..out_img(top)]);
                    for ((d, y), g) in dz[top].iter_mut().zip(y).zip(g) {
                        *d = if *y > 0.0 { *g } else { 0.0 };
                    }
                    for l in (0..gs.len()).rev() {
                        let input: &[f32] = if l == 0 {
                            &x[n * in_img(0)..(n + 1) * in_img(0)]
                        } else {
                            &ys[l - 1][n * in_img(l)..(n + 1) * in_img(l)]
                        };
                        let padded = direct::sized(xp, direct::padded_len(&gs[l]));
                        direct::pad_into(input, &gs[l], padded);
                        let (below, here) = dz.split_at_mut(l);
                        let (dw, db) = &mut acc[l];
                        for row in here[0].chunks_exact(gs[l].cout) {
                            db.iter_mut().zip(row).for_each(|(a, v)| *a += v);
                        }
                        direct::weight_grad(padded, &gs[l], &here[0], dw);
                        if l > 0 {
                            // The layer below's dz: this input gradient, masked by its ReLU.
                            direct::input_grad(&gs[l], &here[0], &wts[l], dzp, &mut below[l - 1], Some(input));
                        }
                    }
                }
            });
            acc
        })
        .collect();
    // The groups' sums, in group order for every element (in parallel chunks: on one thread
    // this was ~2% of a 32 x 32 step).
    gs.iter()
        .enumerate()
        .map(|(l, g)| {
            let (mut dwm, mut db) = (vec![0f32; g.kdim() * g.cout], vec![0f32; g.cout]);
            dwm.par_chunks_mut(1 << 13).enumerate().for_each(|(c, out)| {
                for part in &partials {
                    out.iter_mut().zip(&part[l].0[c << 13..]).for_each(|(a, b)| *a += b);
                }
            });
            for part in &partials {
                db.iter_mut().zip(&part[l].1).for_each(|(a, b)| *a += b);
            }
            (pytorch_weights(&dwm, g), db)
        })
        .collect()
}

/// Weight matrix (ky, kx, c_in) x c_out -> C_out x C_in x k x k (the inverse of
/// [`weights_matrix`]).
fn pytorch_weights(dwmat: &[f32], g: &Geometry) -> Vec<f32> {
    let mut dw = vec![0f32; g.cout * g.kdim()];
    for co in 0..g.cout {
        for ci in 0..g.cin {
            for ky in 0..g.k {
                for kx in 0..g.k {
                    dw[((co * g.cin + ci) * g.k + ky) * g.k + kx] = dwmat[((ky * g.k + kx) * g.cin + ci) * g.cout + co];
                }
            }
        }
    }
    dw
}

impl ConvStack {
    /// Whether every conv layer runs on the direct kernels (then depth first, one image at a time).
    fn direct(&self, gs: &[Geometry]) -> bool {
        gs.iter().enumerate().all(|(l, g)| use_direct(g, l > 0, self.kernels))
    }

    /// Each conv layer's output (NHWC).
    fn conv_forward(&self, x: &[f32], gs: &[Geometry], p: &[f32], offs: &[Spans]) -> Vec<Vec<f32>> {
        #[cfg(target_arch = "x86_64")]
        if self.direct(gs) {
            let params: Vec<(&[f32], &[f32])> = offs.iter().map(|(w, b)| (&p[w.clone()], &p[b.clone()])).collect();
            return stack_forward_direct(x, gs, &params);
        }
        let mut ys: Vec<Vec<f32>> = Vec::new();
        for (l, g) in gs.iter().enumerate() {
            let input: &[f32] = if l == 0 { x } else { &ys[l - 1] };
            let y = forward_layer(input, g, &p[offs[l].0.clone()], &p[offs[l].1.clone()], self.kernels);
            ys.push(y);
        }
        ys
    }
}

impl Drop for ConvStack {
    fn drop(&mut self) {
        for v in std::mem::take(&mut *self.saved.lock().unwrap()) {
            recycle(v);
        }
    }
}

impl candle_core::CustomOp3 for ConvStack {
    fn name(&self) -> &'static str {
        "conv-stack-nhwc"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sp: &CpuStorage,
        lp: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let gs = self.geometries(lx.shape())?;
        let last = *gs.last().unwrap();
        let nf = last.ho * last.wo * last.cout;
        let (x, p, dense_w) = (slice(sx, lx)?, slice(sp, lp)?, slice(sw, lw)?);
        let offs = self.offsets();
        if p.len() != offs.len || dense_w.len() != self.dense[0] * nf {
            candle_core::bail!(
                "conv_stack: {} packed parameters and {} fc1 weights, expected {} and {}",
                p.len(),
                dense_w.len(),
                offs.len,
                self.dense[0] * nf
            );
        }
        let mut saved = self.conv_forward(x, &gs, p, &offs.conv);
        let y = saved.pop().expect("at least one conv layer");
        // The features in PyTorch's (C, H, W) order, then the fully connected layers.
        let mut features = reused(y.len());
        transpose_images(&y, last.ho * last.wo, last.cout, &mut features);
        saved.push(y);
        let last_fc = self.dense.len() - 1;
        let mut h = features;
        for (j, (w, b)) in offs.dense.iter().enumerate() {
            let w = if j == 0 { dense_w } else { &p[w.clone()] };
            let units = (if j == 0 { nf } else { self.dense[j - 1] }, self.dense[j]);
            let next = dense_forward(&h, w, &p[b.clone()], units, j < last_fc);
            saved.push(std::mem::replace(&mut h, next));
        }
        *self.saved.lock().unwrap() = saved;
        Ok((CpuStorage::F32(h), Shape::from((last.n, self.dense[last_fc]))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        dense_weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gs = self.geometries(x.shape())?;
        let last = *gs.last().unwrap();
        let nf = last.ho * last.wo * last.cout;
        let offs = self.offsets();
        let saved = self.saved.lock().unwrap();
        let last_fc = self.dense.len() - 1;
        if saved.len() != gs.len() + 1 + last_fc {
            candle_core::bail!("conv_stack: backward without a forward");
        }
        let mut dp = vec![0f32; packed.elem_count()];
        let mut dense_dw = Vec::new();
        with_slice(x, |x| {
            with_slice(packed, |p| {
                with_slice(dense_weight, |dense_w| {
                    with_slice(grad, |gr| {
                        // The fully connected layers from the top: layer j (fc1 is 0) reads
                        // hidden[j] (the features for fc1); its output, the mask of its ReLU, is
                        // hidden[j + 1], but for the last layer (no ReLU, the op's output).
                        let hidden = &saved[gs.len()..];
                        let mut g = gr.to_vec();
                        for j in (0..=last_fc).rev() {
                            let (w, b) = offs.dense[j].clone();
                            let weight = if j == 0 { dense_w } else { &p[w.clone()] };
                            let relu = (j < last_fc).then(|| hidden[j + 1].as_slice());
                            let units = (if j == 0 { nf } else { self.dense[j - 1] }, self.dense[j]);
                            let (dh, dw, db) = dense_backward(&hidden[j], relu, &g, weight, units);
                            match j {
                                0 => dense_dw = dw,
                                _ => dp[w].copy_from_slice(&dw),
                            }
                            dp[b].copy_from_slice(&db);
                            recycle(std::mem::replace(&mut g, dh));
                        }
                        let df = g; // the features' gradient
                        // Back to NHWC for the conv layers.
                        let mut dy = reused(df.len());
                        transpose_images(&df, last.cout, last.ho * last.wo, &mut dy);
                        recycle(df);
                        #[cfg(target_arch = "x86_64")]
                        if self.direct(&gs) {
                            let weights: Vec<&[f32]> = offs.conv.iter().map(|(w, _)| &p[w.clone()]).collect();
                            let grads = stack_backward_direct(x, &saved[..gs.len()], &dy, &gs, &weights);
                            for ((w, b), (dw, db)) in offs.conv.iter().zip(grads) {
                                dp[w.clone()].copy_from_slice(&dw);
                                dp[b.clone()].copy_from_slice(&db);
                            }
                            recycle(dy);
                            return Ok(());
                        }
                        let mut dy = Some(dy);
                        for l in (0..gs.len()).rev() {
                            let input: &[f32] = if l == 0 { x } else { &saved[l - 1] };
                            let upstream = dy.as_deref().expect("conv layers above the first pass a gradient down");
                            let masks = Masks { upstream: l + 1 < gs.len(), input: l > 0 };
                            let (w, b) = offs.conv[l].clone();
                            let (dx, dw, db) = backward_layer(
                                input,
                                &saved[l],
                                upstream,
                                &gs[l],
                                &p[w.clone()],
                                l > 0,
                                masks,
                                self.kernels,
                            );
                            dp[w].copy_from_slice(&dw);
                            dp[b].copy_from_slice(&db);
                            if let Some(old) = std::mem::replace(&mut dy, dx) {
                                recycle(old);
                            }
                        }
                        Ok(())
                    })
                })
            })
        })?;
        let dp = Tensor::from_vec(dp, packed.shape(), packed.device())?;
        let dw = Tensor::from_vec(dense_dw, dense_weight.shape(), dense_weight.device())?;
        Ok((None, Some(dp), Some(dw)))
    }
}
