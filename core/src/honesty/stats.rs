//! Small statistics for the honesty report: binomial (Wilson, and exact Clopper–Pearson) intervals, χ² quantiles with an
//! even number of degrees of freedom, medians, a drive-cluster bootstrap, effective counts and
//! the Kolmogorov–Smirnov test of the NEES against χ²₂.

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

/// Resamples of [`cluster_bootstrap_ratio`] in the reports.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// The fixed seed of the reports' bootstrap: the same windows give the same intervals.
pub const BOOTSTRAP_SEED: u64 = 23;

/// A drive-cluster bootstrap of a ratio of sums `Σ num / Σ den` (a coverage: windows inside over
/// windows; a mean NEES: NEES sum over windows), one `(num, den)` per cluster.
///
/// Windows of one drive share its errors (and overlapping windows share steps), so they are
/// not independent: resampling windows would make the interval too narrow. Each resample draws
/// as many clusters as there are, with replacement, and computes the ratio over the drawn ones.
/// Returns the 2.5 % and 97.5 % percentiles of the resampled ratios and their sd. Fixed `seed`:
/// the same input gives the same interval. No clusters (or none with windows): `[NaN, NaN]`.
pub fn cluster_bootstrap_ratio(clusters: &[(f64, f64)], resamples: usize, seed: u64) -> BootstrapInterval {
    use rand::{Rng, SeedableRng};
    let g = clusters.len();
    if g == 0 || resamples == 0 || !clusters.iter().any(|c| c.1 > 0.0) {
        return BootstrapInterval { ci95: [f64::NAN; 2], sd: f64::NAN };
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut ratios = Vec::with_capacity(resamples);
    while ratios.len() < resamples {
        let (mut num, mut den) = (0.0, 0.0);
        for _ in 0..g {
            let c = clusters[rng.random_range(0..g)];
            num += c.0;
            den += c.1;
        }
        // A resample of empty clusters only has no ratio: draw again (it changes no estimate
        // whose clusters all have windows, the reports' case).
        if den > 0.0 {
            ratios.push(num / den);
        }
    }
    ratios.sort_by(|a, b| a.total_cmp(b));
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    let var = ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (ratios.len().max(2) - 1) as f64;
    BootstrapInterval { ci95: [percentile(&ratios, 0.025), percentile(&ratios, 0.975)], sd: var.sqrt() }
}

/// A bootstrap's percentile interval and the sd of its resamples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BootstrapInterval {
    pub ci95: [f64; 2],
    pub sd: f64,
}

/// The `q` quantile of sorted values, linear between order statistics (R's type 7).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let (lo, frac) = (h.floor() as usize, h - h.floor());
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + frac * (sorted[hi] - sorted[lo])
}

/// Kish's effective number of clusters for clusters of `sizes` windows: `(Σ n)² / Σ n²`, the
/// number of equal clusters that weigh as much (149 drives of which one has all the windows
/// count as about one).
pub fn effective_clusters(sizes: &[usize]) -> f64 {
    let total: f64 = sizes.iter().map(|&n| n as f64).sum();
    let squares: f64 = sizes.iter().map(|&n| (n as f64).powi(2)).sum();
    if squares > 0.0 {
        total * total / squares
    } else {
        0.0
    }
}

/// The survival function of the Kolmogorov distribution, `Q(λ) = 2 Σ_{k≥1} (−1)^{k−1} e^{−2k²λ²}`:
/// the asymptotic P(√n D > λ) of the one-sample Kolmogorov–Smirnov statistic D.
pub fn kolmogorov_survival(lambda: f64) -> f64 {
    if !(lambda > 0.0) {
        return 1.0;
    }
    if lambda < 0.2 {
        // The alternating series converges slowly here; Q is 1 to double precision.
        return 1.0;
    }
    let mut sum = 0.0;
    for k in 1..=100 {
        let term = (-2.0 * (k * k) as f64 * lambda * lambda).exp();
        sum += if k % 2 == 1 { term } else { -term };
        if term < 1e-16 {
            break;
        }
    }
    (2.0 * sum).clamp(0.0, 1.0)
}

/// The CDF of χ²₂, `1 − e^{−x/2}`: the law of an honest model's 2-D NEES.
pub fn chi2_2_cdf(x: f64) -> f64 {
    if x <= 0.0 {
        0.0
    } else {
        -(-0.5 * x).exp_m1()
    }
}

/// The Kolmogorov–Smirnov statistic of `values` against the CDF `cdf`: the largest distance
/// between their empirical CDF and it. NaN when empty.
pub fn ks_statistic(values: &[f64], cdf: impl Fn(f64) -> f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len() as f64;
    v.iter()
        .enumerate()
        .map(|(i, &x)| {
            let f = cdf(x);
            (f - i as f64 / n).max((i + 1) as f64 / n - f)
        })
        .fold(0.0, f64::max)
}

/// The p-value of a KS statistic `d` for `n` independent values, by the asymptotic Kolmogorov
/// distribution with Stephens' small-sample correction, `Q((√n + 0.12 + 0.11/√n) d)`
/// (Stephens 1970; within about 1 % of the exact p for n ≥ 5). `n` may be an effective count
/// (overlapping windows are not independent: the reports pass their effective window count).
pub fn ks_p_value(d: f64, n: f64) -> f64 {
    if !(n > 0.0) || d.is_nan() {
        return f64::NAN;
    }
    let r = n.sqrt();
    kolmogorov_survival((r + 0.12 + 0.11 / r) * d)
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
    /// With one window per cluster the cluster bootstrap of a mean is the ordinary bootstrap,
    /// whose sd is the plug-in standard error `s·√((n−1)/n)/√n`: the resampled sd must match it
    /// within its Monte Carlo error (sd of an sd over B resamples ≈ sd/√(2B), 5 of them), and
    /// the percentile interval must sit at ±1.96 of those sds (a mean of 400 is near normal).
    #[test]
    fn cluster_bootstrap_matches_the_plug_in_standard_error() {
        let values: Vec<f64> = (0..400).map(|i| ((i * 37) % 101) as f64 / 10.0).collect();
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let plug_in = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n / n).sqrt();
        let clusters: Vec<(f64, f64)> = values.iter().map(|&v| (v, 1.0)).collect();
        let b = cluster_bootstrap_ratio(&clusters, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED);
        let mc = plug_in / (2.0 * BOOTSTRAP_RESAMPLES as f64).sqrt();
        assert!((b.sd - plug_in).abs() < 5.0 * mc, "{} vs {plug_in}", b.sd);
        for (bound, sign) in [(b.ci95[0], -1.0), (b.ci95[1], 1.0)] {
            let expected = mean + sign * Z95 * plug_in;
            assert!((bound - expected).abs() < 0.15 * plug_in * Z95, "{bound} vs {expected}");
        }
        // Clusters that all have the same ratio: every resample gives it.
        let same = [(3.0, 4.0), (6.0, 8.0), (0.75, 1.0)];
        let b = cluster_bootstrap_ratio(&same, 200, 1);
        assert!((b.ci95[0] - 0.75).abs() < 1e-12 && (b.ci95[1] - 0.75).abs() < 1e-12 && b.sd < 1e-12);
        // The same seed, the same interval.
        assert_eq!(cluster_bootstrap_ratio(&clusters, 100, 5), cluster_bootstrap_ratio(&clusters, 100, 5));
        assert!(cluster_bootstrap_ratio(&[], 100, 5).ci95[0].is_nan());
    }

    #[test]
    fn effective_clusters_weigh_cluster_sizes() {
        assert!((effective_clusters(&[5, 5, 5, 5]) - 4.0).abs() < 1e-12);
        assert!((effective_clusters(&[100, 1, 1]) - 102.0 * 102.0 / 10002.0).abs() < 1e-12);
        assert_eq!(effective_clusters(&[]), 0.0);
    }

    /// A sample drawn from χ²₂ (as 2·Exp(1)) with a fixed seed passes the KS test; the same
    /// sample scaled by 1.5 (a model 1.5× too optimistic in variance) fails it by far.
    #[test]
    fn ks_accepts_chi2_2_and_rejects_a_scaled_sample() {
        use rand::{Rng, SeedableRng};
        // Tabled critical values: Q(1.3581) = 0.05, Q(1.6276) = 0.01.
        assert!((kolmogorov_survival(1.358_1) - 0.05).abs() < 1e-4);
        assert!((kolmogorov_survival(1.627_6) - 0.01).abs() < 1e-4);
        assert_eq!(kolmogorov_survival(0.0), 1.0);
        let mut rng = rand::rngs::StdRng::seed_from_u64(2323);
        let sample: Vec<f64> = (0..1000).map(|_| -2.0 * (1.0 - rng.random::<f64>()).ln()).collect();
        let d = ks_statistic(&sample, chi2_2_cdf);
        let p = ks_p_value(d, sample.len() as f64);
        assert!(p > 0.01, "honest sample: D {d}, p {p}");
        let scaled: Vec<f64> = sample.iter().map(|x| 1.5 * x).collect();
        let d = ks_statistic(&scaled, chi2_2_cdf);
        let p = ks_p_value(d, scaled.len() as f64);
        assert!(p < 1e-6, "scaled sample: D {d}, p {p}");
        // One value at the median: D = 1/2.
        assert!((ks_statistic(&[2.0 * std::f64::consts::LN_2], chi2_2_cdf) - 0.5).abs() < 1e-12);
    }
}
