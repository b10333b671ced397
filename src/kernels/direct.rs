//! Direct convolution kernels in AVX-512, for layers whose output channels (and, where the
//! input needs a gradient, input channels) come in multiples of 16: one 16-float register
//! holds 16 channels, so a block of output pixels times all output channels stays in
//! registers while the kernel walks the taps. No im2col matrix is built or packed: the GEMM
//! path spends a third of its time on those copies and on the skinny shapes of the first layer
//! (3 input channels, 16 output channels).
//!
//! - forward: per block of P output pixels of one row (or of two rows, where rows are short),
//!   acc[P][V] += x (broadcast) * w[tap] over the taps (ky, kx, c_in); bias and ReLU on the way
//!   out; 64 output channels run as two halves of 32 (V = 2), so each FMA needs half the
//!   weights streamed from L2;
//! - weight gradient: per block of T taps of one kernel row, acc[T][V] += x * dz over the
//!   output pixels (dz = ReLU-masked output gradient);
//! - input gradient: gathered per input pixel (each written once, no scatter): for a stride s
//!   only the taps with (i + pad - kx) divisible by s reach it, and all pixels of a row with the
//!   same residue share them (so do rows iy and iy + s, which run as a pair where blocks are
//!   small); acc[P][V] += dz (broadcast) * w^T[tap][c_out] over those taps.
//!
//! The input is copied into a zero-padded image first and dz into a zero-bordered one, so the
//! inner loops need no bounds checks. Every sum runs in a fixed order (taps, then pixels, then
//! groups of images), so the bits do not depend on the thread count.

// The kernels index register arrays by lane group on purpose (they stay in registers).
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

use crate::kernels::conv::Geometry;

/// Whether the direct kernels apply to this layer on this CPU.
pub(super) fn applies(g: &Geometry, input_grad: bool) -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && g.cout.is_multiple_of(16)
        && g.cout <= 64
        && (!input_grad || (g.cin.is_multiple_of(16) && g.cin <= 64))
}

/// Side lengths of the zero-padded input of one image.
fn padded(g: &Geometry) -> (usize, usize) {
    (g.h + 2 * g.pad, g.w + 2 * g.pad)
}

/// Copies the `rows` x `cols` x `c` image `src` into `dst` ((rows + 2b) x (cols + 2b) x c)
/// with a zero border of `b` pixels (only the border is cleared: the interior is overwritten).
fn with_border(src: &[f32], rows: usize, cols: usize, c: usize, b: usize, dst: &mut [f32]) {
    let row = (cols + 2 * b) * c;
    assert_eq!(dst.len(), (rows + 2 * b) * row);
    dst[..b * row].fill(0.0);
    dst[(b + rows) * row..].fill(0.0);
    for y in 0..rows {
        let line = &mut dst[(b + y) * row..(b + y + 1) * row];
        line[..b * c].fill(0.0);
        line[(b + cols) * c..].fill(0.0);
        line[b * c..(b + cols) * c].copy_from_slice(&src[y * cols * c..(y + 1) * cols * c]);
    }
}

/// Floats of one zero-padded input image.
pub(super) fn padded_len(g: &Geometry) -> usize {
    let (hp, wp) = padded(g);
    hp * wp * g.cin
}

/// One input image (h x w x c_in) -> `xp` (padded_len floats), zero-padded by `pad`.
pub(super) fn pad_into(img: &[f32], g: &Geometry, xp: &mut [f32]) {
    with_border(img, g.h, g.w, g.cin, g.pad, xp);
}

/// Resizes a scratch buffer to `len` floats (contents arbitrary).
pub(super) fn sized(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    v.resize(len, 0.0);
    &mut v[..len]
}

/// Runs `f(i, padded image)` for the images `imgs` of `x` in order, padding each into `scratch`.
fn each_padded(
    x: &[f32],
    g: &Geometry,
    imgs: std::ops::Range<usize>,
    scratch: &mut Vec<f32>,
    mut f: impl FnMut(usize, &[f32]),
) {
    let inp = g.h * g.w * g.cin;
    for (i, n) in imgs.enumerate() {
        let xp = sized(scratch, padded_len(g));
        pad_into(&x[n * inp..(n + 1) * inp], g, xp);
        f(i, xp);
    }
}

/// [`forward`] for the images `imgs` of `x`, padding each into `scratch`; `out` holds their
/// outputs in order.
pub(super) fn forward_images(
    x: &[f32],
    g: &Geometry,
    (wm, b): (&[f32], &[f32]),
    imgs: std::ops::Range<usize>,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) {
    let outp = g.ho * g.wo * g.cout;
    each_padded(x, g, imgs, scratch, |i, xp| forward(xp, g, wm, b, &mut out[i * outp..(i + 1) * outp]));
}

/// [`weight_grad`] summed over the images `imgs` of `x` (`dz` holds their masked output
/// gradients in order), padding each into `scratch`.
pub(super) fn weight_grad_images(
    x: &[f32],
    g: &Geometry,
    dz: &[f32],
    imgs: std::ops::Range<usize>,
    scratch: &mut Vec<f32>,
    dwm: &mut [f32],
) {
    let outp = g.ho * g.wo * g.cout;
    each_padded(x, g, imgs, scratch, |i, xp| weight_grad(xp, g, &dz[i * outp..(i + 1) * outp], dwm));
}

/// Pixel blocks of a row of `len` pixels: full blocks of `p`, then tails of 8, 4, 2 and 1.
fn blocks(len: usize, p: usize) -> impl Iterator<Item = (usize, usize)> {
    let mut at = 0;
    std::iter::from_fn(move || {
        let left = len - at;
        let size = [p, 8, 4, 2, 1].into_iter().find(|&b| b <= left && b <= p)?;
        at += size;
        Some((at - size, size))
    })
}

/// Calls `$f::<V, B, S>` (or `$f::<V, B, S, R>` for `$f[R]`) for the runtime block size `$b`:
/// the main block `$p` or a tail of 8, 4, 2 or 1 (what [`blocks`] hands out).
macro_rules! by_block {
    ($f:ident $([$r:literal])?, $v:literal, $p:expr, $s:expr, $b:expr, $($arg:expr),*) => {
        match $b {
            b if b == $p => $f::<$v, { $p }, $s $(, $r)?>($($arg),*),
            8 if $p > 8 => $f::<$v, 8, $s $(, $r)?>($($arg),*),
            4 => $f::<$v, 4, $s $(, $r)?>($($arg),*),
            2 => $f::<$v, 2, $s $(, $r)?>($($arg),*),
            1 => $f::<$v, 1, $s $(, $r)?>($($arg),*),
            b => unreachable!("no kernel for a block of {b}"),
        }
    };
}

/// Calls `$f::<V, B, S>` (as [`by_block`]) for V = `$v` registers of 16 channels (1..=4), B
/// from `$b` with the main block `$table[V - 1]`, and S the stride (floats) between the pixels
/// whose values are broadcast: a constant when it is the one listed for that V (the network's
/// layers: addresses become constant offsets), else 0 (read at run time).
macro_rules! by_width {
    ($f:ident $([$r:literal])?, $v:expr, $b:expr, $table:ident, $stride:expr, [$s1:literal, $s2:literal, $s4:literal], $($arg:expr),*) => {
        match ($v, $stride) {
            (1, $s1) => by_block!($f $([$r])?, 1, $table[0], $s1, $b, $($arg),*),
            (1, _) => by_block!($f $([$r])?, 1, $table[0], 0, $b, $($arg),*),
            (2, $s2) => by_block!($f $([$r])?, 2, $table[1], $s2, $b, $($arg),*),
            (2, _) => by_block!($f $([$r])?, 2, $table[1], 0, $b, $($arg),*),
            (3, _) => by_block!($f $([$r])?, 3, $table[2], 0, $b, $($arg),*),
            (_, $s4) => by_block!($f $([$r])?, 4, $table[3], $s4, $b, $($arg),*),
            _ => by_block!($f $([$r])?, 4, $table[3], 0, $b, $($arg),*),
        }
    };
}

/// Main pixel block per register width V (accumulators P x V within the 32 registers).
const FWD_P: [usize; 4] = [16, 8, 6, 4];
/// Main tap block per V for the weight gradient.
const DW_T: [usize; 4] = [15, 10, 8, 6];

/// relu(conv(x) + b) of one image, from its zero-padded input `xp` ([`pad_into`]) into `out`
/// (its output pixels x c_out). `wm` is the weight matrix (ky, kx, c_in) x c_out.
///
/// 64 output channels run as two halves of 32: every block streams the layer's weights from L2
/// (200 KB for the third layer), and a half needs half of them per FMA (the whole-width block
/// reached 55% of the FMA peak). Where a row's blocks are small, pairs of output rows run
/// together (more accumulators for the same weight loads). Neither changes any output's sum.
pub(super) fn forward(xp: &[f32], g: &Geometry, wm: &[f32], b: &[f32], out: &mut [f32]) {
    let full = g.cout / 16;
    let (v, halves) = if full == 4 { (2, 2) } else { (full, 1) };
    let (_, wp) = padded(g);
    let kc = g.k * g.cin;
    assert!(xp.len() == padded_len(g) && out.len() == g.ho * g.wo * g.cout);
    assert!(wm.len() == g.k * kc * g.cout && b.len() == g.cout);
    let walk = Walk { rs: wp * g.cin, ps: g.stride * g.cin, kc, k: g.k, ld: g.cout };
    let step = (g.stride * walk.rs, g.wo * g.cout); // one output row further: input, output
    let pair = g.wo.min(FWD_P[v - 1]) * v <= 8;
    let mut oy = 0;
    while oy < g.ho {
        let rows = if pair && oy + 1 < g.ho { 2 } else { 1 };
        for (ox0, size) in blocks(g.wo, FWD_P[v - 1]) {
            let at = ((oy * g.stride) * wp + ox0 * g.stride) * g.cin;
            let dst = (oy * g.wo + ox0) * g.cout;
            assert!(at + (rows - 1) * step.0 + (g.k - 1) * walk.rs + (size - 1) * walk.ps + kc <= xp.len());
            assert!(dst + (rows - 1) * step.1 + size * g.cout <= out.len());
            for h in 0..halves {
                let c0 = 16 * v * h;
                // SAFETY: avx512f was detected (`applies`); the asserts bound every access of
                // every row (the block's size x c_out outputs end within the image's outputs).
                unsafe {
                    let (xr, o) = (xp.as_ptr().add(at), out.as_mut_ptr().add(dst + c0));
                    let (w, bias) = (wm.as_ptr().add(c0), b.as_ptr().add(c0));
                    match (v, walk.ps, rows) {
                        (1, 6, 1) => by_block!(fwd_rows[1], 1, FWD_P[0], 6, size, xr, walk, step, w, bias, o),
                        (2, 32, 1) => by_block!(fwd_rows[1], 2, FWD_P[1], 32, size, xr, walk, step, w, bias, o),
                        (2, 64, 1) => by_block!(fwd_rows[1], 2, FWD_P[1], 64, size, xr, walk, step, w, bias, o),
                        (2, 32, 2) => by_block!(fwd_rows[2], 2, FWD_P[1], 32, size, xr, walk, step, w, bias, o),
                        (2, 64, 2) => by_block!(fwd_rows[2], 2, FWD_P[1], 64, size, xr, walk, step, w, bias, o),
                        (_, _, 2) => by_width!(fwd_rows[2], v, size, FWD_P, 0, [0, 0, 0], xr, walk, step, w, bias, o),
                        _ => by_width!(fwd_rows[1], v, size, FWD_P, 0, [0, 0, 0], xr, walk, step, w, bias, o),
                    }
                }
            }
        }
        oy += rows;
    }
}

/// How a forward block walks the padded input (strides in floats): kernel rows `rs` apart,
/// consecutive output pixels' inputs `ps` apart, `kc` = k x c_in contiguous taps per kernel row;
/// `ld` = c_out, the floats between taps in the weight matrix and between pixels in the output.
#[derive(Clone, Copy)]
struct Walk {
    rs: usize,
    ps: usize,
    kc: usize,
    k: usize,
    ld: usize,
}

/// B output pixels of each of R rows, 16 V output channels: `xr` points at the padded input
/// under the first pixel's kernel origin, `step` = (input, output) floats one output row further;
/// acc[r][p][v] += x (broadcast) * w[tap] over the taps, then relu(sum + bias) goes to `out`.
/// PS, when not 0, is `walk.ps` known at compile time.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn fwd_rows<const V: usize, const B: usize, const PS: usize, const R: usize>(
    xr: *const f32,
    walk: Walk,
    step: (usize, usize),
    wm: *const f32,
    bias: *const f32,
    out: *mut f32,
) {
    let Walk { rs, kc, k, ld, .. } = walk;
    let ps = if PS == 0 { walk.ps } else { PS };
    unsafe {
        let mut bv = [_mm512_setzero_ps(); V];
        for (v, r) in bv.iter_mut().enumerate() {
            *r = _mm512_loadu_ps(bias.add(16 * v));
        }
        let mut acc = [[bv; B]; R];
        for ky in 0..k {
            let x = xr.add(ky * rs);
            let w = wm.add(ky * kc * ld);
            for j in 0..kc {
                let mut wv = [_mm512_setzero_ps(); V];
                for (v, r) in wv.iter_mut().enumerate() {
                    *r = _mm512_loadu_ps(w.add(j * ld + 16 * v));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    for (p, a) in row.iter_mut().enumerate() {
                        let xv = _mm512_set1_ps(*x.add(r * step.0 + j + p * ps));
                        for v in 0..V {
                            a[v] = _mm512_fmadd_ps(xv, wv[v], a[v]);
                        }
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (r, row) in acc.iter().enumerate() {
            for (p, a) in row.iter().enumerate() {
                for v in 0..V {
                    _mm512_storeu_ps(out.add(r * step.1 + p * ld + 16 * v), _mm512_max_ps(a[v], zero));
                }
            }
        }
    }
}

/// Adds the weight gradient of one image to `dwm` ((ky, kx, c_in) x c_out), given its
/// zero-padded input `xp` ([`pad_into`]) and masked output gradient `dz` (ho x wo x c_out).
pub(super) fn weight_grad(xp: &[f32], g: &Geometry, dz: &[f32], dwm: &mut [f32]) {
    let v = g.cout / 16;
    let (hp, wp) = padded(g);
    let (kc, px) = (g.k * g.cin, g.ho * g.wo);
    assert!(xp.len() == padded_len(g) && dwm.len() == g.k * kc * g.cout && dz.len() == px * g.cout);
    assert!(((g.ho - 1) * g.stride + g.k) <= hp && ((g.wo - 1) * g.stride + g.k) <= wp);
    for ky in 0..g.k {
        for (j0, size) in blocks(kc, DW_T[v - 1]) {
            let acc = (ky * kc + j0) * g.cout;
            // SAFETY: avx512f was detected; the last pixel's taps end inside the padded image
            // (asserted above), dz holds ho x wo x c_out floats, dwm the taps x c_out.
            unsafe {
                let xr = xp.as_ptr().add(ky * wp * g.cin + j0);
                let geo = (wp * g.cin * g.stride, g.stride * g.cin, g.ho, g.wo);
                let (d, acc) = (dz.as_ptr(), dwm.as_mut_ptr().add(acc));
                by_width!(dw_block, v, size, DW_T, 0, [1, 1, 1], xr, geo, d, acc);
            }
        }
    }
}

/// Taps j0..j0+B of one kernel row against all output pixels: `xr` points at the padded input
/// at the first pixel's tap j0; `geo` = (floats between output rows' inputs, between
/// consecutive pixels' inputs, ho, wo).
#[target_feature(enable = "avx512f")]
unsafe fn dw_block<const V: usize, const B: usize, const PS: usize>(
    xr: *const f32,
    geo: (usize, usize, usize, usize),
    dz: *const f32,
    acc_out: *mut f32,
) {
    let (rs, ps, ho, wo) = geo;
    let cout = 16 * V;
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); V]; B];
        for (t, a) in acc.iter_mut().enumerate() {
            for v in 0..V {
                a[v] = _mm512_loadu_ps(acc_out.add(t * cout + 16 * v));
            }
        }
        for oy in 0..ho {
            let x = xr.add(oy * rs);
            let d = dz.add(oy * wo * cout);
            for ox in 0..wo {
                let mut dv = [_mm512_setzero_ps(); V];
                for (v, r) in dv.iter_mut().enumerate() {
                    *r = _mm512_loadu_ps(d.add(ox * cout + 16 * v));
                }
                let xo = x.add(ox * ps);
                for (t, a) in acc.iter_mut().enumerate() {
                    let xv = _mm512_set1_ps(*xo.add(t));
                    for v in 0..V {
                        a[v] = _mm512_fmadd_ps(xv, dv[v], a[v]);
                    }
                }
            }
        }
        for (t, a) in acc.iter().enumerate() {
            for v in 0..V {
                _mm512_storeu_ps(acc_out.add(t * cout + 16 * v), a[v]);
            }
        }
    }
}

/// Weights C_out x C_in x k x k -> (ky, kx) x c_out x c_in, the input gradient's layout.
pub(super) fn transposed_weights(w: &[f32], g: &Geometry) -> Vec<f32> {
    let (k, cin, cout) = (g.k, g.cin, g.cout);
    let mut out = vec![0f32; k * k * cout * cin];
    for co in 0..cout {
        for ci in 0..cin {
            for t in 0..k * k {
                out[(t * cout + co) * cin + ci] = w[(co * cin + ci) * k * k + t];
            }
        }
    }
    out
}

/// Zero border (in output pixels) around dz, enough for every tap of every input pixel.
fn border(g: &Geometry) -> usize {
    g.k.div_ceil(g.stride) + 1
}

/// Writes the input gradient of one image into `dx` (h x w x c_in, every entry written) from
/// its masked output gradient `dz` (ho x wo x c_out); `wt` from [`transposed_weights`].
/// With `mask` (the layer's input), entries where it is not positive are zeroed.
pub(super) fn input_grad(
    g: &Geometry,
    dz: &[f32],
    wt: &[f32],
    dzp: &mut Vec<f32>,
    dx: &mut [f32],
    mask: Option<&[f32]>,
) {
    let v = g.cin / 16;
    let bd = border(g);
    let wz = g.wo + 2 * bd;
    let dzp = sized(dzp, (g.ho + 2 * bd) * wz * g.cout);
    with_border(dz, g.ho, g.wo, g.cout, bd, dzp);
    assert!(dx.len() == g.h * g.w * g.cin && wt.len() == g.k * g.k * g.cout * g.cin);
    assert!(mask.is_none_or(|m| m.len() == dx.len()));
    let (s, pad) = (g.stride as isize, g.pad as isize);
    // Output coordinate (in the bordered dz) that tap `kk` of input coordinate `i` reads, if the
    // stride lets it reach.
    let reach = |i: usize, kk: usize| -> Option<usize> {
        let d = i as isize + pad - kk as isize;
        (d.rem_euclid(s) == 0).then(|| (d.div_euclid(s) + bd as isize) as usize)
    };
    let mut taps: Vec<(usize, usize)> = Vec::with_capacity(g.k * g.k);
    // Rows iy and iy + s share their taps (one output row further down): where a row's blocks
    // are small they run in pairs, twice the accumulators for the same weight loads (a block of
    // 8 accumulators is bound by FMA latency). Each pixel still sums in the same order.
    let (zrow, xrow) = (wz * g.cout, g.stride * g.w * g.cin);
    for iy in 0..g.h {
        if (iy / g.stride) % 2 == 1 {
            continue; // the second row of the pair above
        }
        let partner = iy + g.stride < g.h;
        for rx in 0..g.stride.min(g.w) {
            // Input pixels rx, rx + s, ...: consecutive output pixels for every tap.
            let count = (g.w - rx).div_ceil(g.stride);
            taps.clear();
            for ky in 0..g.k {
                let Some(zy) = reach(iy, ky) else { continue };
                for kx in 0..g.k {
                    let Some(zx) = reach(rx, kx) else { continue };
                    taps.push(((ky * g.k + kx) * g.cout * g.cin, (zy * wz + zx) * g.cout));
                }
            }
            for (b0, size) in blocks(count, FWD_P[v - 1]) {
                let pair = size * v <= 8;
                let rows = if pair && partner { 2 } else { 1 };
                let dst = (iy * g.w + rx + b0 * g.stride) * g.cin;
                assert!(dst + (rows - 1) * xrow + (size - 1) * g.stride * g.cin + g.cin <= dx.len());
                for &(_, z) in &taps {
                    assert!(z + (rows - 1) * zrow + (b0 + size) * g.cout <= dzp.len());
                }
                // SAFETY: avx512f was detected; every tap's dz run and the dx pixels are in bounds
                // for each of the rows (asserted), w^T holds k*k x c_out x c_in floats.
                unsafe {
                    let ctx = (g.cout, g.stride * g.cin, b0 * g.cout, (zrow, xrow));
                    let (wt, dzp, out) = (wt.as_ptr(), dzp.as_ptr(), dx.as_mut_ptr().add(dst));
                    let mask = mask.map_or(std::ptr::null(), |m| m.as_ptr().add(dst));
                    if rows == 2 {
                        by_width!(dx_rows[2], v, size, FWD_P, g.cout, [32, 64, 64], &taps, ctx, wt, dzp, out, mask);
                    } else {
                        by_width!(dx_rows[1], v, size, FWD_P, g.cout, [32, 64, 64], &taps, ctx, wt, dzp, out, mask);
                    }
                }
                if !pair && partner {
                    // The partner row's same block, alone.
                    let dst = dst + xrow;
                    assert!(dst + (size - 1) * g.stride * g.cin + g.cin <= dx.len());
                    for &(_, z) in &taps {
                        assert!(z + zrow + (b0 + size) * g.cout <= dzp.len());
                    }
                    // SAFETY: as above, one row further down (asserted).
                    unsafe {
                        let ctx = (g.cout, g.stride * g.cin, zrow + b0 * g.cout, (zrow, xrow));
                        let (wt, dzp, out) = (wt.as_ptr(), dzp.as_ptr(), dx.as_mut_ptr().add(dst));
                        let mask = mask.map_or(std::ptr::null(), |m| m.as_ptr().add(dst));
                        by_width!(dx_rows[1], v, size, FWD_P, g.cout, [32, 64, 64], &taps, ctx, wt, dzp, out, mask);
                    }
                }
            }
        }
    }
}

/// Where a [`dx_rows`] block sits: (c_out, floats between its pixels in dx, offset of its first
/// pixel in dz, (floats between the rows in dz, in dx)).
type DxCtx = (usize, usize, usize, (usize, usize));

/// B input pixels (`ps` floats apart in dx) of each of R rows with the same stride residue:
/// their gradient is the sum over `taps` (w^T offset, bordered-dz offset of the first row's first
/// pixel) and c_out of dz (broadcast) * w^T; `ctx` from [`DxCtx`]. With a non-null `mask` (the
/// input at the same offsets as `out`), zero where it is not positive.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn dx_rows<const V: usize, const B: usize, const PS: usize, const R: usize>(
    taps: &[(usize, usize)],
    ctx: DxCtx,
    wt: *const f32,
    dzp: *const f32,
    out: *mut f32,
    mask: *const f32,
) {
    let (cout, ps, first, (zrow, xrow)) = ctx;
    let cout = if PS == 0 { cout } else { PS };
    let cin = 16 * V;
    unsafe {
        let mut acc = [[[_mm512_setzero_ps(); V]; B]; R];
        for &(wo, zo) in taps {
            let w = wt.add(wo);
            let d = dzp.add(zo + first);
            for co in 0..cout {
                let mut wv = [_mm512_setzero_ps(); V];
                for (v, r) in wv.iter_mut().enumerate() {
                    *r = _mm512_loadu_ps(w.add(co * cin + 16 * v));
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    for (p, a) in row.iter_mut().enumerate() {
                        let xv = _mm512_set1_ps(*d.add(r * zrow + p * cout + co));
                        for v in 0..V {
                            a[v] = _mm512_fmadd_ps(xv, wv[v], a[v]);
                        }
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (r, row) in acc.iter().enumerate() {
            for (p, a) in row.iter().enumerate() {
                for v in 0..V {
                    let at = r * xrow + p * ps + 16 * v;
                    let value = if mask.is_null() {
                        a[v]
                    } else {
                        let positive = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(_mm512_loadu_ps(mask.add(at)), zero);
                        _mm512_maskz_mov_ps(positive, a[v])
                    };
                    _mm512_storeu_ps(out.add(at), value);
                }
            }
        }
    }
}
