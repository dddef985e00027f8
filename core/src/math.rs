//! Branch-free trigonometry and logarithms that vectorise, shared by the models and the Monte
//! Carlo kernel.
//!
//! `f64::sin_cos` and `f32::ln` are calls into libm, which stop the compiler from vectorising the
//! lane loops (and cost a call per step in the models). These versions are straight-line code
//! (range reduction by bit tricks, minimax polynomials from fdlibm and cephes, selects instead of
//! branches), so a loop over the lanes of a block becomes 4-wide (f64) or 8-wide (f32) AVX2 code.
//!
//! They use plain `a * b + c`, never `mul_add`: Rust does not contract that into an FMA, so the
//! portable and the AVX2 build of the kernel compute the *same bits*. A checkpoint written on one
//! machine therefore resumes bit-identically on another (see `sim::accumulate`).
//!
//! * [`sin_cos`]: within 2.3e-16 absolute of libm for |x| ≤ 2π and within 1e-15 up to
//!   |x| ≤ [`FAST_TRIG_LIMIT`] — the three-part Cody–Waite reduction is exact for |x| < 2²⁰·π/2.
//!   [`sin_cos_checked`] falls back to libm beyond that (headings in the models accumulate).
//! * [`sin_cosm1`] / [`sin_cosm1_small`]: `(sin x, cos x − 1)` for the Monte Carlo kernel, whose
//!   per-run angle errors are small: `cos x − 1` is computed directly, without cancellation.
//! * f32 samplers' helpers [`ln_f32`], [`sin_cos_turn_f32`]: within a few f32 ulp.

// The fdlibm coefficients are quoted with their published digits, so they can be checked
// against the source; the extra digits round to the same doubles.
#![allow(clippy::excessive_precision)]

/// 1.5·2⁵²: adding it rounds a |t| < 2⁵¹ to an integer and leaves that integer in the low bits.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;
// π/2 in three parts (fdlibm's pio2_1, pio2_2, pio2_3): the first two have 33 significant bits,
// so k·part is exact for |k| < 2²⁰.
const PIO2_1: f64 = 1.570_796_326_734_125_614_17e+00;
const PIO2_2: f64 = 6.077_100_506_303_965_976_60e-11;
const PIO2_3: f64 = 2.022_266_248_711_166_455_80e-21;
// fdlibm __kernel_sin / __kernel_cos minimax coefficients on [-π/4, π/4].
const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;
const C1: f64 = 4.166_666_666_666_660_190_37e-02;
const C2: f64 = -1.388_888_888_887_410_957_49e-03;
const C3: f64 = 2.480_158_728_947_672_941_78e-05;
const C4: f64 = -2.755_731_435_139_066_330_35e-07;
const C5: f64 = 2.087_572_321_298_174_827_90e-09;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// Above this |x| [`sin_cos_checked`] uses libm (the reduction is exact far beyond it).
pub(crate) const FAST_TRIG_LIMIT: f64 = 5e5;

/// `x` reduced to `r` in [−π/4, π/4] and the quadrant bits (low two bits of the second value).
#[inline(always)]
fn reduce(x: f64) -> (f64, u64) {
    // k = round(x·2/π); its low two bits are the quadrant.
    let shifted = x * TWO_OVER_PI + ROUND_MAGIC;
    let quadrant = shifted.to_bits();
    let k = shifted - ROUND_MAGIC;
    (((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3, quadrant)
}

/// sin r − r and cos r − 1 + r²/2 on [−π/4, π/4]: the fdlibm kernels' coefficients in
/// Estrin's form, a dependency chain about half as long as Horner's (the models' step and the
/// Monte Carlo lane loops are latency-bound).
#[inline(always)]
fn sin_poly(r: f64, z: f64) -> f64 {
    let z2 = z * z;
    let z4 = z2 * z2;
    (r * z) * ((S1 + S2 * z) + z2 * (S3 + S4 * z) + z4 * (S5 + S6 * z))
}

#[inline(always)]
fn cos_poly(z: f64) -> f64 {
    let z2 = z * z;
    let z4 = z2 * z2;
    z2 * ((C1 + C2 * z) + z2 * (C3 + C4 * z) + z4 * (C5 + C6 * z))
}

/// `(sin x, cos x)` with the fast reduction for |x| ≤ [`FAST_TRIG_LIMIT`] and libm beyond (and
/// for NaN): for the models, whose unwrapped headings may grow without bound.
#[inline(always)]
pub(crate) fn sin_cos_checked(x: f64) -> (f64, f64) {
    if x.abs() <= FAST_TRIG_LIMIT {
        sin_cos(x)
    } else {
        x.sin_cos()
    }
}

/// `(sin x, cos x)` without branches.
#[inline(always)]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    let (r, quadrant) = reduce(x);
    let z = r * r;
    let sin_r = r + sin_poly(r, z);
    let cos_r = (1.0 - 0.5 * z) + cos_poly(z);

    // Quadrant q: (sin, cos) = (s, c), (c, −s), (−s, −c), (−c, s).
    let swap = 0u64.wrapping_sub(quadrant & 1);
    let (sb, cb) = (sin_r.to_bits(), cos_r.to_bits());
    let sin_bits = (cb & swap) | (sb & !swap);
    let cos_bits = (sb & swap) | (cb & !swap);
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = (quadrant.wrapping_add(1) & 2) << 62;
    (f64::from_bits(sin_bits ^ sin_sign), f64::from_bits(cos_bits ^ cos_sign))
}

/// Up to this |x| (a little under π/4, so that x·2/π rounds to 0 for certain) [`sin_cosm1`]
/// and [`sin_cosm1_small`] agree bit for bit.
pub(crate) const SMALL_ANGLE: f64 = 0.78;

/// `(sin x, cos x − 1)` for |x| ≤ π/4 (no reduction; beyond π/4 it loses accuracy).
#[inline(always)]
pub(crate) fn sin_cosm1_small(x: f64) -> (f64, f64) {
    let z = x * x;
    (x + sin_poly(x, z), cos_poly(z) - 0.5 * z)
}

/// `(sin x, cos x − 1)` for any |x| < 2²⁰·π/2, without branches. Where |x| ≤ π/4 it gives the
/// same bits as [`sin_cosm1_small`] for |x| ≤ [`SMALL_ANGLE`] (the reduction is then exact:
/// k = 0, r = x).
#[inline(always)]
pub(crate) fn sin_cosm1(x: f64) -> (f64, f64) {
    let (r, quadrant) = reduce(x);
    let (sin_r, cosm1_r) = sin_cosm1_small(r);
    let cos_r = 1.0 + cosm1_r;
    // Quadrant 0: (s, c − 1); 1: (c, −s − 1); 2: (−s, −c − 1); 3: (−c, s − 1).
    let q = quadrant & 3;
    let sin = [sin_r, cos_r, -sin_r, -cos_r];
    let cosm1 = [cosm1_r, -sin_r - 1.0, -cos_r - 1.0, sin_r - 1.0];
    let pick = |v: [f64; 4]| {
        let m = |j: u64| 0u64.wrapping_sub((q == j) as u64);
        f64::from_bits(
            (v[0].to_bits() & m(0)) | (v[1].to_bits() & m(1)) | (v[2].to_bits() & m(2)) | (v[3].to_bits() & m(3)),
        )
    };
    (pick(sin), pick(cosm1))
}

const SQRT_HALF_F32: f32 = std::f32::consts::FRAC_1_SQRT_2;

/// Natural log of a positive normal f32, without branches (cephes `logf`: ≤ 2 f32 ulp).
#[inline(always)]
pub(crate) fn ln_f32(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) as i32 - 126) as f32;
    let m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F00_0000); // in [0.5, 1)
    let low = m < SQRT_HALF_F32;
    let e = if low { e - 1.0 } else { e };
    let f = if low { m + m - 1.0 } else { m - 1.0 };
    let z = f * f;
    // Estrin-style grouping of the degree-8 polynomial: a short dependency chain.
    let z2 = z * z;
    let p01 = 3.333_333_1e-1 - 2.499_999_4e-1 * f;
    let p23 = 2.000_071_5e-1 - 1.666_805_8e-1 * f;
    let p45 = 1.424_932_3e-1 - 1.242_014_1e-1 * f;
    let p67 = 1.167_699_9e-1 - 1.151_461_0e-1 * f;
    let p8 = 7.037_683_6e-2;
    let p = (p01 + z * p23) + z2 * ((p45 + z * p67) + z2 * p8);
    let y = f * z * p - 2.121_944_4e-4 * e - 0.5 * z;
    (f + y) + 0.693_359_4 * e
}

/// `(sin, cos)` of a uniformly random angle given by a 32-bit word: quadrant from bits 30–31,
/// offset in (−π/4, π/4) from bits 8–29 (cephes `sinf`/`cosf` polynomials, ≤ 1e-7 absolute).
#[inline(always)]
pub(crate) fn sin_cos_turn_f32(word: u32) -> (f32, f32) {
    const STEP: f32 = std::f32::consts::FRAC_PI_2 / (1u32 << 22) as f32;
    let t = ((word >> 8) & 0x3F_FFFF) as i32 - (1 << 21);
    let r = (t as f32 + 0.5) * STEP;
    let z = r * r;
    let sin_r = r + r * z * (-1.666_665_5e-1 + z * (8.332_161e-3 - 1.951_529_6e-4 * z));
    let cos_r = (1.0 - 0.5 * z) + z * z * (4.166_664_6e-2 + z * (-1.388_731_6e-3 + 2.443_315_7e-5 * z));
    let quadrant = word >> 30;
    let swap = 0u32.wrapping_sub(quadrant & 1);
    let (sb, cb) = (sin_r.to_bits(), cos_r.to_bits());
    let sin_bits = (cb & swap) | (sb & !swap);
    let cos_bits = (sb & swap) | (cb & !swap);
    let sin_sign = (quadrant & 2) << 30;
    let cos_sign = (quadrant.wrapping_add(1) & 2) << 30;
    (f32::from_bits(sin_bits ^ sin_sign), f32::from_bits(cos_bits ^ cos_sign))
}

/// Gauss–Hermite rule for the standard normal: `n` nodes z_j and weights w_j (Σ w_j = 1) with
/// `E[f(Z)] ≈ Σ w_j f(z_j)`, exact for polynomials of degree ≤ 2n − 1 (docs/math.md §7.4).
///
/// Golub–Welsch: the nodes are the eigenvalues of the Jacobi matrix of the probabilists'
/// Hermite polynomials (zero diagonal, off-diagonal √k), the weights the squared first
/// components of the unit eigenvectors. Symmetric to rounding; we symmetrise it exactly so that
/// odd functions of the bias integrate to exactly zero.
pub fn gauss_hermite(n: usize) -> (Vec<f64>, Vec<f64>) {
    assert!(n >= 1, "a quadrature rule needs a node");
    if n == 1 {
        return (vec![0.0], vec![1.0]);
    }
    let mut j = nalgebra::DMatrix::<f64>::zeros(n, n);
    for k in 1..n {
        let off = (k as f64).sqrt();
        j[(k - 1, k)] = off;
        j[(k, k - 1)] = off;
    }
    let eig = j.symmetric_eigen();
    let mut pairs: Vec<(f64, f64)> =
        (0..n).map(|i| (eig.eigenvalues[i], eig.eigenvectors[(0, i)] * eig.eigenvectors[(0, i)])).collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Symmetrise: z_j = −z_{n−1−j}, w_j = w_{n−1−j}, middle node exactly 0.
    let mut z = vec![0.0; n];
    let mut w = vec![0.0; n];
    for i in 0..n {
        let m = n - 1 - i;
        z[i] = 0.5 * (pairs[i].0 - pairs[m].0);
        w[i] = 0.5 * (pairs[i].1 + pairs[m].1);
    }
    let total: f64 = w.iter().sum();
    w.iter_mut().for_each(|x| *x /= total);
    (z, w)
}

/// ln Γ(n + 1) = ln n! for the node-count bound (exact sum; n is at most a few hundred).
fn ln_factorial(n: usize) -> f64 {
    (2..=n).map(|k| (k as f64).ln()).sum()
}

/// The Gauss–Hermite error bound of docs/math.md eq. (7.9), relative to the effect of the bias:
/// `n!·ω^{2n} / ((2n)!·(1 − e^{−ω²/2}))`, for `E[cos(ωZ)]`, Z ~ N(0, 1). Increasing in ω.
pub fn gauss_hermite_relative_bound(n: usize, omega: f64) -> f64 {
    if omega == 0.0 {
        return 0.0;
    }
    let effect = -(-0.5 * omega * omega).exp_m1();
    (ln_factorial(n) - ln_factorial(2 * n) + 2.0 * n as f64 * omega.ln() - effect.ln()).exp()
}

/// The fewest nodes whose bound at `omega_max` is ≤ `tol` (capped at `max_nodes`).
pub fn gauss_hermite_nodes_for(omega_max: f64, tol: f64, max_nodes: usize) -> usize {
    (1..=max_nodes).find(|&n| gauss_hermite_relative_bound(n, omega_max) <= tol).unwrap_or(max_nodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sin_cos_matches_libm_over_accumulated_headings() {
        let mut worst_small = 0.0f64;
        let mut worst_large = 0.0f64;
        for i in 0..200_000 {
            // A deterministic spread of arguments, including exact multiples of π/4.
            let t = (i as f64 * 0.618_033_988_749_894_9).fract();
            let small = (t - 0.5) * 4.0 * std::f64::consts::PI;
            let large = (t - 0.5) * 2e5;
            for (x, worst) in [(small, &mut worst_small), (large, &mut worst_large)] {
                let (s, c) = sin_cos(x);
                let (s0, c0) = x.sin_cos();
                *worst = worst.max((s - s0).abs()).max((c - c0).abs());
            }
        }
        for k in -8..=8 {
            let x = f64::from(k) * std::f64::consts::FRAC_PI_4;
            let (s, c) = sin_cos(x);
            worst_small = worst_small.max((s - x.sin()).abs()).max((c - x.cos()).abs());
        }
        assert!(worst_small <= f64::EPSILON, "{worst_small:e}");
        assert!(worst_large < 1e-15, "{worst_large:e}");
        assert_eq!(sin_cos(0.0), (0.0, 1.0));
    }

    #[test]
    fn checked_sin_cos_is_accurate_everywhere() {
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let t = (i as f64 * 0.618_033_988_749_894_9).fract();
            for x in [(t - 0.5) * 2.0 * FAST_TRIG_LIMIT, (t - 0.5) * 1e9] {
                let (s, c) = sin_cos_checked(x);
                let (s0, c0) = x.sin_cos();
                worst = worst.max((s - s0).abs()).max((c - c0).abs());
            }
        }
        assert!(worst < 1e-15, "{worst:e}");
        assert!(sin_cos_checked(f64::NAN).0.is_nan() && sin_cos_checked(f64::INFINITY).1.is_nan());
    }

    #[test]
    fn sin_cosm1_matches_libm_and_the_small_version() {
        let mut worst = 0.0f64;
        let mut worst_rel_small = 0.0f64;
        for i in 0..200_000 {
            let t = (i as f64 * 0.618_033_988_749_894_9).fract();
            for x in [(t - 0.5) * 40.0, (t - 0.5) * std::f64::consts::FRAC_PI_2, (t - 0.5) * 1e-3] {
                let (s, cm1) = sin_cosm1(x);
                let (s0, c0) = x.sin_cos();
                worst = worst.max((s - s0).abs()).max((cm1 - (c0 - 1.0)).abs());
                if x.abs() <= SMALL_ANGLE {
                    assert_eq!(sin_cosm1_small(x), (s, cm1), "{x}");
                    // cos x − 1 = −2 sin²(x/2), to relative precision.
                    let h = (0.5 * x).sin();
                    let want = -2.0 * h * h;
                    if want != 0.0 {
                        worst_rel_small = worst_rel_small.max((cm1 - want).abs() / want.abs());
                    }
                }
            }
        }
        assert!(worst <= 2.0 * f64::EPSILON, "{worst:e}");
        assert!(worst_rel_small < 1e-15, "{worst_rel_small:e}");
        assert_eq!(sin_cosm1(0.0), (0.0, 0.0));
    }

    #[test]
    fn f32_helpers_match_libm() {
        let mut worst_ln = 0.0f64;
        for k in 0..(1u32 << 20) {
            let x = ((k << 3) as f32 + 0.5) * 2f32.powi(-23);
            let want = f64::from(x).ln();
            worst_ln = worst_ln.max((f64::from(ln_f32(x)) - want).abs() / want.abs().max(1e-30));
        }
        assert!(worst_ln < 3.0 * f64::from(f32::EPSILON), "{worst_ln:e}");
        let mut worst_trig = 0.0f64;
        for k in 0..(1u32 << 20) {
            let word = k.wrapping_mul(0x9E37_79B9) ^ (k << 12);
            let (s, c) = sin_cos_turn_f32(word);
            let t = ((word >> 8) & 0x3F_FFFF) as f64 - f64::from(1u32 << 21) + 0.5;
            let angle = f64::from(word >> 30) * std::f64::consts::FRAC_PI_2
                + t * std::f64::consts::FRAC_PI_2 / f64::from(1u32 << 22);
            let (s0, c0) = angle.sin_cos();
            worst_trig = worst_trig.max((f64::from(s) - s0).abs()).max((f64::from(c) - c0).abs());
        }
        assert!(worst_trig < 2e-7, "{worst_trig:e}");
    }
}
