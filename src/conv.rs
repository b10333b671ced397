//! The encoder's convolution layer on the CPU, fast: conv k x k / stride s + bias + ReLU as
//! one candle custom op in NHWC layout, with its own backward.
//!
//! Forward is one GEMM over the whole batch: im2col (rows = output pixels, columns =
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

/// im2col of images `imgs` into `cols` (rows: their output pixels; columns: (ky, kx, c_in)).
fn im2col(x: &[f32], g: &Geometry, imgs: Range<usize>, cols: &mut Vec<f32>) {
    let kd = g.kdim();
    cols.clear();
    cols.resize(imgs.len() * g.ho * g.wo * kd, 0.0);
    for (i, n) in imgs.enumerate() {
        let img = &x[n * g.h * g.w * g.cin..(n + 1) * g.h * g.w * g.cin];
        let out = &mut cols[i * g.ho * g.wo * kd..(i + 1) * g.ho * g.wo * kd];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = &mut out[(oy * g.wo + ox) * kd..(oy * g.wo + ox + 1) * kd];
                for ky in 0..g.k {
                    let iy = (oy * g.stride + ky) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue; // stays zero (padding)
                    }
                    for kx in 0..g.k {
                        let ix = (ox * g.stride + kx) as isize - g.pad as isize;
                        if ix < 0 || ix >= g.w as isize {
                            continue;
                        }
                        let src = (iy as usize * g.w + ix as usize) * g.cin;
                        let dst = (ky * g.k + kx) * g.cin;
                        row[dst..dst + g.cin].copy_from_slice(&img[src..src + g.cin]);
                    }
                }
            }
        }
    }
}

/// Adds each row of `dcols` (the output pixels of `imgs.len()` images) back onto the input
/// pixels it was gathered from, in `dx` (those images' input gradient).
fn col2im(dcols: &[f32], g: &Geometry, nimg: usize, dx: &mut [f32]) {
    let kd = g.kdim();
    for i in 0..nimg {
        let rows = &dcols[i * g.ho * g.wo * kd..(i + 1) * g.ho * g.wo * kd];
        let img = &mut dx[i * g.h * g.w * g.cin..(i + 1) * g.h * g.w * g.cin];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = &rows[(oy * g.wo + ox) * kd..(oy * g.wo + ox + 1) * kd];
                for ky in 0..g.k {
                    let iy = (oy * g.stride + ky) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    for kx in 0..g.k {
                        let ix = (ox * g.stride + kx) as isize - g.pad as isize;
                        if ix < 0 || ix >= g.w as isize {
                            continue;
                        }
                        let dst = (iy as usize * g.w + ix as usize) * g.cin;
                        let src = (ky * g.k + kx) * g.cin;
                        for (d, s) in img[dst..dst + g.cin].iter_mut().zip(&row[src..src + g.cin]) {
                            *d += s;
                        }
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
        let wmat = weights_matrix(w, &g);
        let (kd, cout, px) = (g.kdim(), g.cout, g.ho * g.wo);
        let chunk = (CHUNK_FLOATS / (px * kd)).max(1);
        let mut y = vec![0f32; g.m() * cout];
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
                    im2col(x, &g, imgs.clone(), cols);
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
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.ho, g.wo, cout))))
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
        let (kd, cout, px) = (g.kdim(), g.cout, g.ho * g.wo);
        let chunk = (CHUNK_FLOATS / (px * kd)).max(1);
        let plan = groups(g.n, chunk);
        let wmat = with_slice(w, |w| Ok(weights_matrix(w, &g)))?;
        let in_img = g.h * g.w * g.cin;
        let mut dx = if self.input_grad { vec![0f32; g.n * in_img] } else { Vec::new() };
        // Per group: partial dW and db (summed below in group order), its images' dx.
        let partials: Vec<(Vec<f32>, Vec<f32>)> = with_slice(x, |x| {
            with_slice(res, |y| {
                with_slice(grad, |gr| {
                    let mut dx_parts: Vec<Option<&mut [f32]>> = Vec::new();
                    let mut rest = dx.as_mut_slice();
                    for grp in &plan {
                        if self.input_grad {
                            let len = grp.iter().map(|r| r.len()).sum::<usize>() * in_img;
                            let (head, tail) = rest.split_at_mut(len);
                            dx_parts.push(Some(head));
                            rest = tail;
                        } else {
                            dx_parts.push(None);
                        }
                    }
                    Ok(plan
                        .par_iter()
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
                                    im2col(x, &g, imgs.clone(), cols);
                                    matmul(kd, cout, rows, &mut dwmat, true, cols, 1, kd, dz, cout, 1);
                                    if let Some(d) = dxg.take() {
                                        // dcols (rows x kd) = dz W^T, scattered back onto the images.
                                        dcols.clear();
                                        dcols.resize(rows * kd, 0.0);
                                        matmul(rows, kd, cout, dcols, false, dz, cout, 1, &wmat, 1, cout);
                                        let (mine, tail) = d.split_at_mut(imgs.len() * in_img);
                                        col2im(dcols, &g, imgs.len(), mine);
                                        dxg = Some(tail);
                                    }
                                }
                            });
                            (dwmat, db)
                        })
                        .collect())
                })
            })
        })?;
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
                        dw[((co * g.cin + ci) * g.k + ky) * g.k + kx] =
                            dwmat[((ky * g.k + kx) * g.cin + ci) * cout + co];
                    }
                }
            }
        }
        let dx = if self.input_grad { Some(Tensor::from_vec(dx, x.shape(), x.device())?) } else { None };
        let dw = Tensor::from_vec(dw, w.shape(), w.device())?;
        let db = Tensor::from_vec(db, cout, w.device())?;
        Ok((dx, Some(dw), Some(db)))
    }
}
