//! The logistic sigmoid over a slice, vectorised: NFQ's Q-network evaluates it for every
//! hidden unit of every transition, 30 times per fit, and libm's scalar `expf` was most of its
//! forward pass.
//!
//! Outputs below [`TINY`] are 0: a saturated unit's output (and, in the dense MLP's backward
//! pass, its gradient) would otherwise be a subnormal number, and every multiply-add on
//! subnormals costs about a hundred cycles; NFQ's fits ran 6x slower on them.
//!
//! e^x as 2^n * e^r (n = round(x log2 e), |r| <= ln 2 / 2) with Cephes' degree-6 polynomial for
//! e^r: about 1 ulp. Written without fused multiply-adds and with the same operations on every
//! path, so the AVX-512 build of the loop gives the same bits as the SSE2 one.

/// What the sigmoid and the dense MLP's gradients flush to zero: 2^-50, so that any product
/// of two of them (or of one with a weight) stays a normal f32.
pub const TINY: f32 = 8.881_784e-16;

/// z <- 1 / (1 + e^-z), element by element, 0 below [`TINY`].
pub fn sigmoid(z: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { sigmoid_avx512(z) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { sigmoid_avx2(z) };
    }
    sigmoid_loop(z)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sigmoid_avx2(z: &mut [f32]) {
    sigmoid_loop(z)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sigmoid_avx512(z: &mut [f32]) {
    sigmoid_loop(z)
}

#[inline(always)]
fn sigmoid_loop(z: &mut [f32]) {
    for v in z.iter_mut() {
        let s = 1.0 / (1.0 + exp(-*v));
        *v = if s < TINY { 0.0 } else { s };
    }
}

/// e^x for finite x (clamped to e^±87.3, beyond which f32 over- or underflows anyway).
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 in two parts, so r = x - n ln 2 keeps its low bits.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer (no rounding instruction
    // needed, so plain SSE2 vectorises it too).
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.3).min(87.3);
    let t = x * LOG2E + ROUND;
    // t's low mantissa bits now hold n itself: the integer read without a (saturating, so
    // scalar) float-to-int conversion.
    let k = t.to_bits().wrapping_sub(ROUND.to_bits());
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1;
    let e_r = p * r * r + r + 1.0;
    e_r * f32::from_bits(k.wrapping_add(127) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_libm_to_a_few_ulp_and_saturates() {
        let xs: Vec<f32> = (-17400..=17400).map(|i| i as f32 * 0.005).collect();
        let mut worst = 0.0f32;
        for &x in &xs {
            let (ours, libm) = (exp(x), x.exp());
            worst = worst.max(((ours - libm) / libm).abs());
        }
        assert!(worst < 3e-7, "relative error {worst}");
        let mut z = vec![-200.0, -30.0, 0.0, 30.0, 200.0, f32::MAX, f32::MIN];
        sigmoid(&mut z);
        assert_eq!(z[2], 0.5);
        assert!(z[0] == 0.0 && z[1] < 1e-12 && z[3] == 1.0 && z[4] == 1.0, "{z:?}");
        assert!(z[5] == 1.0 && z[6] == 0.0);
        assert!(z.iter().all(|v| !v.is_subnormal()));
    }

    #[test]
    fn the_vector_paths_agree_bit_for_bit() {
        let mut a: Vec<f32> = (0..1001).map(|i| (i as f32 - 500.0) * 0.037).collect();
        let mut b = a.clone();
        sigmoid(&mut a);
        sigmoid_loop(&mut b);
        assert_eq!(a, b);
    }
}
