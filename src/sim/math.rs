//! Branch-free `sin_cos` and `ln` that vectorise, for the Monte Carlo kernel.
//!
//! `f64::sin_cos` and `f64::ln` are calls into libm, which stop the compiler from vectorising the
//! lane loops. These versions are straight-line code (range reduction by bit tricks, minimax
//! polynomials from fdlibm, selects instead of branches), so a loop over the lanes of a block
//! becomes 4-wide AVX2 code.
//!
//! They use plain `a * b + c`, never `mul_add`: Rust does not contract that into an FMA, so the
//! portable and the AVX2 build of the kernel compute the *same bits*. A checkpoint written on one
//! machine therefore resumes bit-identically on another (see `super::accumulate`).
//!
//! Accuracy (tested against libm): `sin_cos` within 2.3e-16 absolute for |x| ≤ 2π and within
//! 1e-15 up to |x| ≤ 1e5 rad — headings accumulate, so the argument is not reduced beforehand;
//! the three-part Cody–Waite reduction is exact for |x| < 2²⁰·π/2. `ln` within 2 ulp for
//! positive normal numbers.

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

/// `(sin x, cos x)` without branches.
#[inline(always)]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    // k = round(x·2/π); its low two bits are the quadrant.
    let shifted = x * TWO_OVER_PI + ROUND_MAGIC;
    let quadrant = shifted.to_bits();
    let k = shifted - ROUND_MAGIC;
    let r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3;

    let z = r * r;
    let sin_r = r + r * z * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))));
    let cos_r = (1.0 - 0.5 * z) + z * z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6)))));

    // Quadrant q: (sin, cos) = (s, c), (c, −s), (−s, −c), (−c, s).
    let swap = 0u64.wrapping_sub(quadrant & 1);
    let (sb, cb) = (sin_r.to_bits(), cos_r.to_bits());
    let sin_bits = (cb & swap) | (sb & !swap);
    let cos_bits = (sb & swap) | (cb & !swap);
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = (quadrant.wrapping_add(1) & 2) << 62;
    (f64::from_bits(sin_bits ^ sin_sign), f64::from_bits(cos_bits ^ cos_sign))
}

const MANTISSA: u64 = (1 << 52) - 1;
const ONE_BITS: u64 = 0x3FF0_0000_0000_0000;
const TWO_POW_52: f64 = 4_503_599_627_370_496.0;
const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-01;
const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
// fdlibm __ieee754_log minimax coefficients for log(1+f) on [√2/2 − 1, √2 − 1].
const LG1: f64 = 6.666_666_666_666_735_130e-01;
const LG2: f64 = 3.999_999_999_940_941_908e-01;
const LG3: f64 = 2.857_142_874_366_239_149e-01;
const LG4: f64 = 2.222_219_843_214_978_396e-01;
const LG5: f64 = 1.818_357_216_161_805_012e-01;
const LG6: f64 = 1.531_383_769_920_937_332e-01;
const LG7: f64 = 1.479_819_860_511_658_591e-01;

/// Natural log of a positive normal number, without branches.
#[inline(always)]
pub(crate) fn ln(x: f64) -> f64 {
    let bits = x.to_bits();
    // Biased exponent as an f64 without an integer→float conversion (AVX2 has none for i64).
    let biased_exp = f64::from_bits((bits >> 52) | 0x4330_0000_0000_0000) - TWO_POW_52;
    let m = f64::from_bits((bits & MANTISSA) | ONE_BITS); // in [1, 2)
                                                          // Move m into [√2/2, √2) so that f = m − 1 is small on both sides.
    let high = m > std::f64::consts::SQRT_2;
    let m = if high { 0.5 * m } else { m };
    let e = biased_exp - 1023.0 + if high { 1.0 } else { 0.0 };

    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG2 + w * (LG4 + w * LG6));
    let t2 = z * (LG1 + w * (LG3 + w * (LG5 + w * LG7)));
    let hfsq = 0.5 * f * f;
    e * LN2_HI - ((hfsq - (s * (hfsq + t1 + t2) + e * LN2_LO)) - f)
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
    fn ln_matches_libm() {
        let mut worst_ulps = 0.0f64;
        for i in 1..200_000 {
            let t = (i as f64 * 0.618_033_988_749_894_9).fract();
            for x in [t, t * 1e-15, 1.0 - t * 1e-9, 1.0 + t, 2f64.powi(-52) * (1.0 + t)] {
                if x <= 0.0 {
                    continue;
                }
                let (a, b) = (ln(x), x.ln());
                let ulp = f64::EPSILON * b.abs().max(f64::MIN_POSITIVE);
                worst_ulps = worst_ulps.max((a - b).abs() / ulp);
            }
        }
        assert!(worst_ulps <= 2.0, "{worst_ulps}");
        assert_eq!(ln(1.0), 0.0);
    }
}
