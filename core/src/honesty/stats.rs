//! Small statistics for the honesty report: binomial (Wilson, and exact Clopper–Pearson) intervals, χ² quantiles with an
//! even number of degrees of freedom, medians.

/// Median of the values (the mean of the two middle ones for an even count); NaN when empty.
pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Standard normal quantile at 0.975, the 95 % two-sided z.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score interval at 95 % for `k` successes out of `n` (Wilson 1927): unlike the Wald
/// interval it stays inside [0, 1] and keeps its coverage near 0 and 1, where honest 95 % and
/// 99 % ellipses put the observed fraction.
pub fn wilson_interval(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The exact (Clopper–Pearson 1934) two-sided interval at `level` for `k` successes out of `n`:
/// the `p` at which `P(X ≥ k) = α/2` and `P(X ≤ k) = α/2`, `α = 1 − level`, found by
/// bisection on the binomial distribution (no normal or beta approximation: outages are few).
/// `[0, 1]` for `n = 0`.
pub fn clopper_pearson(k: usize, n: usize, level: f64) -> [f64; 2] {
    if n == 0 || k > n {
        return [0.0, 1.0];
    }
    let alpha = 1.0 - level;
    // P(X ≤ k) for X ~ Bin(n, p), summed in log space (terms underflow for large n).
    let cdf = |k: usize, p: f64| -> f64 {
        if p <= 0.0 {
            return 1.0;
        }
        if p >= 1.0 {
            return if k >= n { 1.0 } else { 0.0 };
        }
        let (lp, lq) = (p.ln(), (-p).ln_1p());
        let mut log_choose = 0.0; // ln C(n, 0)
        let mut sum = 0.0;
        for j in 0..=k {
            if j > 0 {
                log_choose += ((n - j + 1) as f64).ln() - (j as f64).ln();
            }
            sum += (log_choose + j as f64 * lp + (n - j) as f64 * lq).exp();
        }
        sum.min(1.0)
    };
    // A root of a function that decreases in p (each CDF does).
    let solve = |f: &dyn Fn(f64) -> f64| {
        let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if f(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi - lo < 1e-15 {
                break;
            }
        }
        0.5 * (lo + hi)
    };
    // Lower: P(X ≥ k) = 1 − P(X ≤ k − 1) rises with p; upper: P(X ≤ k) falls with p.
    let lower = if k == 0 { 0.0 } else { solve(&|p| alpha / 2.0 - (1.0 - cdf(k - 1, p))) };
    let upper = if k == n { 1.0 } else { solve(&|p| cdf(k, p) - alpha / 2.0) };
    [lower, upper]
}

/// The range of observed coverage fractions that an honest model (true probability `p`) gives
/// in 95 % of samples of `n` windows: the Wilson interval around `p` itself, used as the
/// acceptance band of a coverage (the window count is often small, so no normal approximation
/// of the fraction alone).
pub fn binomial_band(p: f64, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let nf = n as f64;
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * nf)) / (1.0 + z2 / nf);
    let half = Z95 / (1.0 + z2 / nf) * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// CDF of χ² with `2m` degrees of freedom: `1 − e^{−x/2} Σ_{j<m} (x/2)^j / j!` (a Gamma(m, 2)
/// is a sum of m exponentials). The sum is done in logs so m in the thousands is fine.
pub fn chi2_even_cdf(x: f64, m: usize) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let h = 0.5 * x;
    // Σ_{j<m} exp(j ln h − ln j! − h), summed from the largest term for accuracy.
    let ln_h = h.ln();
    let mut terms = Vec::with_capacity(m);
    let mut ln_fact = 0.0;
    for j in 0..m {
        if j > 0 {
            ln_fact += (j as f64).ln();
        }
        terms.push(j as f64 * ln_h - ln_fact - h);
    }
    let top = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let sum: f64 = terms.iter().map(|t| (t - top).exp()).sum();
    (1.0 - (top + sum.ln()).exp()).clamp(0.0, 1.0)
}

/// Quantile of χ² with `2m` degrees of freedom, by bisection on [`chi2_even_cdf`].
pub fn chi2_even_quantile(p: f64, m: usize) -> f64 {
    let (mut lo, mut hi) = (0.0, 2.0 * m as f64 + 10.0);
    while chi2_even_cdf(hi, m) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_even_cdf(mid, m) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// 95 % bounds of the mean NEES of `n` independent windows under an honest 2-D Gaussian model:
/// the sum is χ² with 2n degrees of freedom.
pub fn mean_nees_bounds(n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, f64::INFINITY];
    }
    [chi2_even_quantile(0.025, n) / n as f64, chi2_even_quantile(0.975, n) / n as f64]
}

/// 95 % bounds of the median NEES of `n` windows under an honest model: the sample median is
/// the χ²₂ quantile at a fraction that is itself within `½ ± z·½/√n` (normal approximation of
/// the binomial count below the true median).
pub fn median_nees_bounds(n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, f64::INFINITY];
    }
    let half = Z95 * 0.5 / (n as f64).sqrt();
    let q = |p: f64| -2.0 * (-(p.clamp(0.0, 1.0 - 1e-12))).ln_1p();
    [q(0.5 - half), q(0.5 + half)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clopper_pearson_matches_its_closed_forms_and_tables() {
        // k = 0 and k = n have closed forms: 1 − (α/2)^(1/n) and (α/2)^(1/n).
        let edge = 0.025_f64.powf(0.1);
        let [lo, hi] = clopper_pearson(0, 10, 0.95);
        assert!(lo == 0.0 && (hi - (1.0 - edge)).abs() < 1e-12, "{hi}");
        let [lo, hi] = clopper_pearson(10, 10, 0.95);
        assert!((lo - edge).abs() < 1e-12 && hi == 1.0, "{lo}");
        // R's binom.test(5, 10): 0.1870860 0.8129140; binom.test(19, 20): 0.7512672 0.9987349.
        let [lo, hi] = clopper_pearson(5, 10, 0.95);
        assert!((lo - 0.187_086_0).abs() < 1e-7 && (hi - 0.812_914_0).abs() < 1e-7, "{lo} {hi}");
        let [lo, hi] = clopper_pearson(19, 20, 0.95);
        assert!((lo - 0.751_267_2).abs() < 1e-7 && (hi - 0.998_734_9).abs() < 1e-7, "{lo} {hi}");
        assert_eq!(clopper_pearson(0, 0, 0.95), [0.0, 1.0]);
    }

    #[test]
    fn chi2_quantiles_match_tables() {
        // χ²₂: −2 ln(1 − p); χ²₁₀ at 0.95 is 18.307, at 0.025 is 3.247 (standard tables).
        assert!((chi2_even_quantile(0.95, 1) - 5.991_464_547).abs() < 1e-6);
        assert!((chi2_even_quantile(0.95, 5) - 18.307_038).abs() < 1e-4);
        assert!((chi2_even_quantile(0.025, 5) - 3.246_973).abs() < 1e-4);
        // Large m: the mean of χ²_{2m}/(2m) concentrates at 1.
        let [lo, hi] = mean_nees_bounds(2000);
        assert!(lo > 1.9 && lo < 2.0 && hi > 2.0 && hi < 2.1, "{lo} {hi}");
    }

    #[test]
    fn wilson_interval_is_known_values() {
        // 95 of 100: Wilson gives [0.8883, 0.9785].
        let [lo, hi] = wilson_interval(95, 100);
        assert!((lo - 0.8883).abs() < 1e-3 && (hi - 0.9785).abs() < 1e-3, "{lo} {hi}");
        assert_eq!(wilson_interval(0, 0), [0.0, 1.0]);
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
    }
}
