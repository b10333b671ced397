//! The dense MLP's register-tiled product for full-batch fits: C (+)= A B on one tile of C,
//! `MR` rows by 16 or 32 columns, in blocks whose accumulators stay in registers over the
//! whole inner dimension (the whole tile on AVX-512, 6 rows by 16 columns on AVX2).
//!
//! Why our own and not the `gemm` crate's: a full-batch NFQ fit multiplies the same weights by
//! hundreds of small row blocks per epoch, and a general GEMM repacks both operands on every
//! call (a quarter of the fit's time). Here the weights are laid out once per gradient, the
//! row blocks are read where they lie, and each tile runs start to end without leaving
//! registers.
//!
//! The AVX-512 path, the AVX2 one and the portable one do the same fused multiply-adds in the
//! same order, so they give the same bits (tested).

/// Columns per vector; a tile is one or two vectors wide.
pub const LANES: usize = 16;
/// The most rows one tile covers (2 x 12 accumulators, 2 vectors of B and a broadcast fit in
/// the 32 vector registers).
pub const MR: usize = 12;

/// What a tile's accumulators start from.
#[derive(Clone, Copy)]
pub enum Init<'a> {
    /// Zero (C = A B).
    Zero,
    /// C itself (C += A B).
    Accumulate,
    /// The same row for every row of the tile (C = bias + A B); the tile's columns of it.
    Row(&'a [f32]),
}

/// The left operand, read in place: element (i, p) at `data[i * rs + p * cs]`.
#[derive(Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

/// C[0..rows, 0..16 nv] (+)= A[0..rows, 0..k] B[0..k, 0..16 nv], with B's row p at
/// `b[p * ldb..]` and C's row i at `c[i * ldc..]`; rows <= [`MR`], nv 1 or 2.
#[allow(clippy::too_many_arguments)]
pub fn tile(
    rows: usize,
    nv: usize,
    k: usize,
    a: Strided,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init,
) {
    assert!((1..=MR).contains(&rows) && (1..=2).contains(&nv) && k >= 1);
    let width = nv * LANES;
    assert!(a.data.len() > (rows - 1) * a.rs + (k - 1) * a.cs);
    assert!(b.len() >= (k - 1) * ldb + width && c.len() >= (rows - 1) * ldc + width);
    if let Init::Row(r) = init {
        assert!(r.len() >= width);
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // One function per tile shape (rows, vectors), so each keeps its accumulators in
        // registers.
        macro_rules! shapes {
            ($($r:literal)*) => {
                match (rows, nv) {
                    $(($r, 1) => avx512::tile::<$r, 1>(k, a, b, ldb, c, ldc, init),
                      ($r, 2) => avx512::tile::<$r, 2>(k, a, b, ldb, c, ldc, init),)*
                    _ => unreachable!("tile shapes are checked above"),
                }
            };
        }
        // SAFETY: the CPU has AVX-512F and every index the tile reaches is inside the slices
        // (asserted above).
        unsafe { shapes!(1 2 3 4 5 6 7 8 9 10 11 12) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked just above) and every index the tile
        // reaches is inside the slices (asserted above).
        unsafe { avx2::tile(rows, nv, k, a, b, ldb, c, ldc, init) };
        return;
    }
    portable(rows, nv, k, a, b, ldb, c, ldc, init);
}

/// The tile on CPUs without AVX2 and FMA (and the reference the vector paths are tested
/// against): rows in blocks of accumulators, the same fused multiply-adds in the same order as
/// the vector paths. The operands go one by one down to [`block`]: bundled in a struct, this
/// loop's AVX2 build ran the fit 10x slower.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn portable(
    rows: usize,
    nv: usize,
    k: usize,
    a: Strided,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init,
) {
    match nv {
        1 => blocks::<6, 16>(rows, k, a, b, ldb, c, ldc, init),
        _ => blocks::<3, 32>(rows, k, a, b, ldb, c, ldc, init),
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn blocks<const R: usize, const W: usize>(
    rows: usize,
    k: usize,
    a: Strided,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init,
) {
    let mut i = 0;
    while i + R <= rows {
        block::<R, W>(i, k, a, b, ldb, c, ldc, init);
        i += R;
    }
    for i in i..rows {
        block::<1, W>(i, k, a, b, ldb, c, ldc, init);
    }
}

/// Rows `first..first + R` of the tile.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn block<const R: usize, const W: usize>(
    first: usize,
    k: usize,
    a: Strided,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init,
) {
    let mut acc = [[0.0f32; W]; R];
    for (r, row) in acc.iter_mut().enumerate() {
        match init {
            Init::Zero => {}
            Init::Accumulate => row.copy_from_slice(&c[(first + r) * ldc..][..W]),
            Init::Row(x) => row.copy_from_slice(&x[..W]),
        }
    }
    for p in 0..k {
        let bp: &[f32; W] = b[p * ldb..][..W].try_into().expect("W columns");
        for (r, row) in acc.iter_mut().enumerate() {
            let av = a.data[(first + r) * a.rs + p * a.cs];
            for j in 0..W {
                row[j] = av.mul_add(bp[j], row[j]);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        c[(first + r) * ldc..][..W].copy_from_slice(row);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{Init, LANES, Strided};

    /// The tile of R rows by V vectors.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn tile<const R: usize, const V: usize>(
        k: usize,
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        // SAFETY (the whole body): the caller checked that every offset below is in bounds.
        unsafe {
            let (ap, bp, cp) = (a.data.as_ptr(), b.as_ptr(), c.as_mut_ptr());
            let mut acc = [[_mm512_setzero_ps(); V]; R];
            for (i, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = match init {
                        Init::Zero => _mm512_setzero_ps(),
                        Init::Accumulate => _mm512_loadu_ps(cp.add(i * ldc + v * LANES)),
                        Init::Row(r) => _mm512_loadu_ps(r.as_ptr().add(v * LANES)),
                    };
                }
            }
            for p in 0..k {
                let mut bv = [_mm512_setzero_ps(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(bp.add(p * ldb + v * LANES));
                }
                for (i, row) in acc.iter_mut().enumerate() {
                    let s = _mm512_set1_ps(*ap.add(i * a.rs + p * a.cs));
                    for (x, b) in row.iter_mut().zip(&bv) {
                        *x = _mm512_fmadd_ps(s, *b, *x);
                    }
                }
            }
            for (i, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    _mm512_storeu_ps(cp.add(i * ldc + v * LANES), *x);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Init, Strided};

    /// Rows per block: 6 x 2 accumulators, 2 vectors of B and a broadcast take 15 of the 16
    /// registers. (3 rows by 32 columns, the other shape whose accumulators fit, leaves no
    /// register for B: compiled, it reloaded B for every row, 15 loads per 12 multiply-adds,
    /// and ran the fit 1.15-1.5x slower.)
    const R: usize = 6;

    /// The tile in 16-column halves, each in blocks of [`R`] rows.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA, and the slices hold every element [`super::tile`] asserts.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn tile(
        rows: usize,
        nv: usize,
        k: usize,
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        // SAFETY (the whole body): the caller checked that the tile is inside the slices.
        unsafe {
            for col in (0..nv).map(|h| 16 * h) {
                let mut i = 0;
                while i + R <= rows {
                    block::<R>(i, col, k, a, b, ldb, c, ldc, init);
                    i += R;
                }
                match rows - i {
                    0 => {}
                    1 => block::<1>(i, col, k, a, b, ldb, c, ldc, init),
                    2 => block::<2>(i, col, k, a, b, ldb, c, ldc, init),
                    3 => block::<3>(i, col, k, a, b, ldb, c, ldc, init),
                    4 => block::<4>(i, col, k, a, b, ldb, c, ldc, init),
                    _ => block::<5>(i, col, k, a, b, ldb, c, ldc, init),
                }
            }
        }
    }

    /// Rows `first..first + N`, columns `col..col + 16` of the tile.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const N: usize>(
        first: usize,
        col: usize,
        k: usize,
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        // SAFETY (the whole body): inside the tile, which the caller checked.
        unsafe {
            let ap = a.data.as_ptr().add(first * a.rs);
            let bp = b.as_ptr().add(col);
            let cp = c.as_mut_ptr().add(first * ldc + col);
            let mut acc = [[_mm256_setzero_ps(); 2]; N];
            for (i, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = match init {
                        Init::Zero => _mm256_setzero_ps(),
                        Init::Accumulate => _mm256_loadu_ps(cp.add(i * ldc + 8 * v)),
                        Init::Row(r) => _mm256_loadu_ps(r.as_ptr().add(col + 8 * v)),
                    };
                }
            }
            for p in 0..k {
                let b0 = _mm256_loadu_ps(bp.add(p * ldb));
                let b1 = _mm256_loadu_ps(bp.add(p * ldb + 8));
                for (i, row) in acc.iter_mut().enumerate() {
                    let s = _mm256_broadcast_ss(&*ap.add(i * a.rs + p * a.cs));
                    row[0] = _mm256_fmadd_ps(s, b0, row[0]);
                    row[1] = _mm256_fmadd_ps(s, b1, row[1]);
                }
            }
            for (i, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    _mm256_storeu_ps(cp.add(i * ldc + 8 * v), *x);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| (((i * 7919 + seed * 104_729) % 2001) as f32 - 1000.0) / 997.0).collect()
    }

    /// Every tile shape and start, against a plain f64 product and against the portable path
    /// bit for bit.
    #[test]
    fn tiles_match_the_product_and_the_portable_path() {
        let k = 37;
        let (ldb, ldc) = (2 * LANES + 5, 2 * LANES + 1);
        let b = values(k * ldb, 2);
        let bias = values(2 * LANES, 3);
        let start = values(MR * ldc, 4);
        for rows in 1..=MR {
            for nv in 1..=2 {
                for (which, init) in [Init::Zero, Init::Accumulate, Init::Row(&bias)].into_iter().enumerate() {
                    // A read in rows (the products) and in columns (the weight gradients).
                    let (rs, cs) = if rows % 2 == 1 { (1, rows + 3) } else { (k + 3, 1) };
                    let data = values(MR * (k + 3) + k * (MR + 3), 5);
                    let a = Strided { data: &data, rs, cs };
                    let mut c = start.clone();
                    tile(rows, nv, k, a, &b, ldb, &mut c, ldc, init);
                    let mut p = start.clone();
                    portable(rows, nv, k, a, &b, ldb, &mut p, ldc, init);
                    assert_eq!(c, p, "rows {rows}, vectors {nv}, init {which}");
                    // The AVX2 tile too where the dispatch above took AVX-512.
                    #[cfg(target_arch = "x86_64")]
                    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                        let mut v = start.clone();
                        // SAFETY: the CPU has AVX2 and FMA; `tile` above checked the bounds.
                        unsafe { avx2::tile(rows, nv, k, a, &b, ldb, &mut v, ldc, init) };
                        assert_eq!(v, p, "AVX2: rows {rows}, vectors {nv}, init {which}");
                    }
                    for i in 0..MR {
                        for j in 0..ldc {
                            let got = c[i * ldc + j] as f64;
                            if i >= rows || j >= nv * LANES {
                                assert_eq!(got, start[i * ldc + j] as f64, "outside the tile");
                                continue;
                            }
                            let mut want = match which {
                                0 => 0.0,
                                1 => start[i * ldc + j] as f64,
                                _ => bias[j] as f64,
                            };
                            for q in 0..k {
                                want += data[i * rs + q * cs] as f64 * b[q * ldb + j] as f64;
                            }
                            assert!((got - want).abs() < 1e-4, "({i}, {j}): {got} against {want}");
                        }
                    }
                }
            }
        }
    }
}
