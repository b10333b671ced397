//! The one GEMM wrapper every dense product goes through (the conv layers' im2col path, the
//! fully connected layers, the dense MLP): the `gemm` crate's AVX-512 kernels on plain f32
//! slices, on the calling thread.

/// dst (m x n, row-major) = a (m x k) b (k x n) (+ dst if `accumulate`), with a and b given
/// by element strides (row stride, column stride), on the calling thread.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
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
