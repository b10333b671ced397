//! The encoder's convolutions on the CPU, fast, as candle custom ops in NHWC layout with their
//! own backward: [`conv_stack`] runs all three layers as one op (what the encoder uses: no
//! autograd bookkeeping between layers, recycled buffers), [`conv_relu`] one layer.
//!
//! A layer (conv k x k / stride s + bias + ReLU) is GEMMs over L2-sized chunks: im2col (rows = output pixels, columns =
//! (ky, kx, c_in)) times the weights reordered to (ky, kx, c_in) x c_out, then bias and ReLU
//! in place. Backward masks the output gradient by ReLU, gets the weight gradient as GEMMs
//! (cols^T dz, with im2col recomputed per L2-sized chunk) and the input gradient as GEMMs plus
//! col2im, skipped for the first layer (the image needs no gradient). Stock candle computes the same
//! numbers through generic conv2d/conv_transpose2d kernels several times slower; the plain
//! candle path stays in [`crate::encoder`] as the reference the tests compare against.

use std::cell::RefCell;
use std::ops::Range;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

#[derive(Clone, Copy, Debug)]
struct Geometry {
    n: usize,
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    ho: usize,
    wo: usize,
}

impl Geometry {
    /// Rows of the im2col matrix (output pixels of the batch) and its columns.
    fn m(&self) -> usize {
        self.n * self.ho * self.wo
    }
    fn kdim(&self) -> usize {
        self.k * self.k * self.cin
    }
}

pub struct ConvRelu {
    pub stride: usize,
    pub pad: usize,
    /// Whether the input needs a gradient (false for the image).
    pub input_grad: bool,
}

/// The batch is split into this many contiguous groups of images, whatever the thread count,
/// and each group is processed in small chunks whose im2col fits in L2: the work and its
/// summation order are fixed, so results do not depend on the number of threads.
const GROUPS: usize = 16;
/// Target im2col chunk size in floats (~512 KiB).
const CHUNK_FLOATS: usize = 1 << 17;

/// `x`: N x H x W x C_in (NHWC), `w`: C_out x C_in x k x k (PyTorch layout), `b`: C_out.
/// Returns relu(conv(x, w) + b) as N x H_out x W_out x C_out.
pub fn conv_relu(x: &Tensor, w: &Tensor, b: &Tensor, stride: usize, pad: usize, input_grad: bool) -> Result<Tensor> {
    let op = ConvRelu { stride, pad, input_grad };
    x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, op)
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    if !l.is_contiguous() {
        candle_core::bail!("conv_relu: non-contiguous input");
    }
    Ok(&s.as_slice::<f32>()?[l.start_offset()..l.start_offset() + l.shape().elem_count()])
}

/// Runs `f` on the CPU slice of a contiguous f32 tensor.
fn with_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(slice(s, layout)?),
        _ => candle_core::bail!("conv_relu runs on the CPU only"),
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
/// written in full.
fn reused(len: usize) -> Vec<f32> {
    let mut pool = POOL.lock().unwrap();
    let mut v = match pool.iter().position(|v| v.capacity() >= len) {
        Some(i) => pool.swap_remove(i),
        None => Vec::with_capacity(len),
    };
    drop(pool);
    v.resize(len, 0.0);
    v.truncate(len);
    v
}

fn recycle(v: Vec<f32>) {
    let mut pool = POOL.lock().unwrap();
    if v.capacity() > 0 && pool.len() < 16 {
        pool.push(v);
    }
}

thread_local! {
    /// Per-thread scratch (im2col, dz, dcols chunks): allocated once, reused every step.
    static SCRATCH: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// dst (m x n, row-major) = a (m x k) b (k x n) (+ dst if `accumulate`), with a and b given
/// by element strides (row stride, column stride), on the calling thread.
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    b_rs: usize,
    b_cs: usize,
) {
    assert!(
        dst.len() >= m * n
            && a.len() >= (m - 1) * a_rs + (k - 1) * a_cs + 1
            && b.len() >= (k - 1) * b_rs + (n - 1) * b_cs + 1
    );
    let par = gemm::Parallelism::None;
    // SAFETY: the slices cover every index the strides reach (checked by the callers' shapes).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// relu(conv(x) + b) of a whole batch (NHWC in and out).
fn forward_layer(x: &[f32], g: &Geometry, w: &[f32], b: &[f32]) -> Vec<f32> {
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
    parts.into_par_iter().for_each(|(grp, mut out)| {
        SCRATCH.with_borrow_mut(|[cols, _, _]| {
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

/// Gradients of one layer from its input `x`, output `y` and output gradient `gr`:
/// (input gradient if `input_grad`, weight gradient in PyTorch layout, bias gradient).
fn backward_layer(
    x: &[f32],
    y: &[f32],
    gr: &[f32],
    g: &Geometry,
    w: &[f32],
    input_grad: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let (kd, cout, px) = (g.kdim(), g.cout, g.ho * g.wo);
    let chunk = (CHUNK_FLOATS / (px * kd)).max(1);
    let plan = groups(g.n, chunk);
    let wmat = weights_matrix(w, g);
    let in_img = g.h * g.w * g.cin;
    let mut dx = if input_grad { buffer(g.n * in_img) } else { Vec::new() };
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
                        dz.clear();
                        dz.extend(
                            y[r0..r0 + rows * cout]
                                .iter()
                                .zip(&gr[r0..r0 + rows * cout])
                                .map(|(y, g)| if *y > 0.0 { *g } else { 0.0 }),
                        );
                        for row in dz.chunks(cout) {
                            for (d, v) in db.iter_mut().zip(row) {
                                *d += v;
                            }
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
    let mut dw = vec![0f32; cout * kd];
    for co in 0..cout {
        for ci in 0..g.cin {
            for ky in 0..g.k {
                for kx in 0..g.k {
                    dw[((co * g.cin + ci) * g.k + ky) * g.k + kx] = dwmat[((ky * g.k + kx) * g.cin + ci) * cout + co];
                }
            }
        }
    }
    (input_grad.then_some(dx), dw, db)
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
        let y = forward_layer(x, &g, w, b);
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
                with_slice(res, |y| with_slice(grad, |gr| Ok(backward_layer(x, y, gr, &g, w, self.input_grad))))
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

/// The encoder's three conv layers as one op: `x` (N x H x W x 3, NHWC) and all six
/// parameters packed into one flat tensor (w1, b1, w2, b2, w3, b3, PyTorch layouts). Between
/// the layers nothing passes through candle's autograd: intermediate outputs and gradients
/// live in recycled buffers.
pub struct ConvStack {
    /// (c_in, c_out) per layer.
    pub layers: Vec<(usize, usize)>,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
    /// The inner layers' outputs, kept for the backward pass.
    saved: std::sync::Mutex<Vec<Vec<f32>>>,
}

pub fn conv_stack(
    x: &Tensor,
    packed: &Tensor,
    layers: &[(usize, usize)],
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    let op = ConvStack { layers: layers.to_vec(), kernel, stride, pad, saved: std::sync::Mutex::new(Vec::new()) };
    x.contiguous()?.apply_op2(&packed.contiguous()?, op)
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

    /// Offsets of (weight, bias) of each layer in the packed parameters.
    fn offsets(&self) -> Vec<(Range<usize>, Range<usize>)> {
        let mut at = 0;
        self.layers
            .iter()
            .map(|&(cin, cout)| {
                let w = at..at + cout * cin * self.kernel * self.kernel;
                let b = w.end..w.end + cout;
                at = b.end;
                (w, b)
            })
            .collect()
    }
}

impl Drop for ConvStack {
    fn drop(&mut self) {
        for v in std::mem::take(&mut *self.saved.lock().unwrap()) {
            recycle(v);
        }
    }
}

impl candle_core::CustomOp2 for ConvStack {
    fn name(&self) -> &'static str {
        "conv-stack-nhwc"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sp: &CpuStorage, lp: &Layout) -> Result<(CpuStorage, Shape)> {
        let gs = self.geometries(lx.shape())?;
        let (x, p) = (slice(sx, lx)?, slice(sp, lp)?);
        let offs = self.offsets();
        if p.len() != offs.last().map_or(0, |o| o.1.end) {
            candle_core::bail!(
                "conv_stack: {} packed parameters, expected {}",
                p.len(),
                offs.last().map_or(0, |o| o.1.end)
            );
        }
        let mut saved = Vec::new();
        let mut y = forward_layer(x, &gs[0], &p[offs[0].0.clone()], &p[offs[0].1.clone()]);
        for l in 1..gs.len() {
            let next = forward_layer(&y, &gs[l], &p[offs[l].0.clone()], &p[offs[l].1.clone()]);
            saved.push(std::mem::replace(&mut y, next));
        }
        *self.saved.lock().unwrap() = saved;
        let last = gs.last().unwrap();
        Ok((CpuStorage::F32(y), Shape::from((last.n, last.ho, last.wo, last.cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gs = self.geometries(x.shape())?;
        let offs = self.offsets();
        let saved = self.saved.lock().unwrap();
        if saved.len() + 1 != gs.len() {
            candle_core::bail!("conv_stack: backward without a forward");
        }
        let mut dp = vec![0f32; packed.elem_count()];
        with_slice(x, |x| {
            with_slice(packed, |p| {
                with_slice(res, |y_last| {
                    with_slice(grad, |gr| {
                        let mut dy: Option<Vec<f32>> = None;
                        for l in (0..gs.len()).rev() {
                            let input: &[f32] = if l == 0 { x } else { &saved[l - 1] };
                            let output: &[f32] = if l + 1 == gs.len() { y_last } else { &saved[l] };
                            let upstream: &[f32] = dy.as_deref().unwrap_or(gr);
                            let (dx, dw, db) =
                                backward_layer(input, output, upstream, &gs[l], &p[offs[l].0.clone()], l > 0);
                            dp[offs[l].0.clone()].copy_from_slice(&dw);
                            dp[offs[l].1.clone()].copy_from_slice(&db);
                            if let Some(old) = std::mem::replace(&mut dy, dx) {
                                recycle(old);
                            }
                        }
                        Ok(())
                    })
                })
            })
        })?;
        Ok((None, Some(Tensor::from_vec(dp, packed.shape(), packed.device())?)))
    }
}
