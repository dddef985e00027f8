//! Live honesty: each position fix of a streaming vehicle measures the truth, so the
//! dead-reckoned error it reveals scores the prediction made just before it (docs/math.md §8).
//!
//! [`FixCoverage`] keeps one model's running count; [`binomial_acceptance`] says which counts an
//! honest model produces. Pure: the stream session feeds it and reports what it returns.

use serde::Serialize;

use crate::model::Moments;

/// Two-sided level of the miscalibration test: a count outside the central 95 % of the
/// binomial an honest model gives is flagged.
pub const MISCALIBRATION_ALPHA: f64 = 0.05;

/// The score of one fix against one model's moments.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FixScore {
    /// NEES of the revealed error against the predicted covariance plus the fix's own; null when
    /// it is infinite (a singular covariance with an error off its mean).
    pub nees: Option<f64>,
    /// Whether the error is inside the session's confidence ellipse (NEES ≤ χ²₂ quantile).
    pub inside: bool,
}

/// A model's running coverage over a vehicle's scored fixes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CoverageSummary {
    /// The ellipse confidence the fixes are scored at.
    pub confidence: f64,
    /// Fixes scored so far.
    pub fixes: u64,
    /// Of those, inside the ellipse.
    pub inside: u64,
    /// `inside / fixes` (null before the first scored fix).
    pub fraction: Option<f64>,
    /// The fractions an honest model gives with probability ≥ 95 % at this many fixes (exact
    /// binomial, [`binomial_acceptance`]).
    pub honest_band: [f64; 2],
    /// Mean NEES over the scored fixes with a finite NEES (an honest model gives 2).
    pub mean_nees: Option<f64>,
    /// Whether the count of fixes inside is outside the honest band.
    pub miscalibrated: bool,
}

/// One model's running coverage of a vehicle's fixes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(from = "StoredCoverage")]
pub struct FixCoverage {
    confidence: f64,
    /// The χ²₂ quantile at `confidence`: the NEES of the ellipse's boundary.
    limit: f64,
    fixes: u64,
    inside: u64,
    finite: u64,
    /// The running mean of the finite NEES values: a sum of finite values can overflow (two
    /// NEES of 1e308 made `mean_nees` null, issue 28); their mean never does.
    nees_mean: f64,
}

/// [`FixCoverage`] as stored in a session checkpoint, by this version (`nees_mean`) or by one
/// that kept the sum (`nees_sum`), so that a vehicle checkpointed before resumes after.
#[derive(serde::Deserialize)]
struct StoredCoverage {
    confidence: f64,
    limit: f64,
    fixes: u64,
    inside: u64,
    finite: u64,
    #[serde(default)]
    nees_mean: Option<f64>,
    #[serde(default)]
    nees_sum: Option<f64>,
}

impl From<StoredCoverage> for FixCoverage {
    fn from(s: StoredCoverage) -> Self {
        let nees_mean = s
            .nees_mean
            .or(s.nees_sum.map(|sum| if s.finite == 0 { 0.0 } else { sum / s.finite as f64 }))
            .unwrap_or(0.0);
        Self { confidence: s.confidence, limit: s.limit, fixes: s.fixes, inside: s.inside, finite: s.finite, nees_mean }
    }
}

impl FixCoverage {
    /// A count for ellipses of `confidence`, which the caller has validated to lie in (0, 1).
    pub fn new(confidence: f64) -> Self {
        // χ²₂ has CDF 1 − e^{−x/2}, so its quantile is closed-form.
        let limit = -2.0 * (-confidence).ln_1p();
        Self { confidence, limit, fixes: 0, inside: 0, finite: 0, nees_mean: 0.0 }
    }

    /// Score the `error` (dead-reckoned minus fixed position) against `moments`, the fix's own
    /// position covariance added (both are independent sources of the difference).
    pub fn record(&mut self, error: [f64; 2], moments: &Moments, fix_cov: &[[f64; 2]; 2]) -> FixScore {
        let nees = super::evaluate::nees_with_covariance(error, moments, fix_cov);
        let inside = nees <= self.limit;
        self.fixes += 1;
        self.inside += u64::from(inside);
        let nees = nees.is_finite().then_some(nees);
        if let Some(x) = nees {
            self.finite += 1;
            // Both terms are at most the larger of the mean and x (NEES ≥ 0), so no overflow.
            self.nees_mean += (x - self.nees_mean) / self.finite as f64;
        }
        FixScore { nees, inside }
    }

    pub fn summary(&self) -> CoverageSummary {
        let (lo, hi) = binomial_acceptance(self.fixes, self.confidence, MISCALIBRATION_ALPHA);
        let n = self.fixes as f64;
        CoverageSummary {
            confidence: self.confidence,
            fixes: self.fixes,
            inside: self.inside,
            fraction: (self.fixes > 0).then(|| self.inside as f64 / n),
            honest_band: if self.fixes == 0 { [0.0, 1.0] } else { [lo as f64 / n, hi as f64 / n] },
            mean_nees: (self.finite > 0).then_some(self.nees_mean),
            miscalibrated: self.inside < lo || self.inside > hi,
        }
    }
}

/// The counts `[lo, hi]` of successes out of `n` Bernoulli(`p`) trials that are not rejected by
/// an exact two-sided test at level `alpha`: `lo` is the least k with P(K ≤ k) > α/2, `hi` the
/// largest with P(K ≥ k) > α/2. Exact rather than a normal band because fixes are few: with
/// five fixes all inside a 95 % ellipse (probability 0.77) no band may flag it.
pub fn binomial_acceptance(n: u64, p: f64, alpha: f64) -> (u64, u64) {
    if n == 0 {
        return (0, 0);
    }
    let pmf = binomial_pmf(n, p);
    let half = alpha / 2.0;
    let mut lo = 0;
    let mut below = 0.0;
    for (k, q) in pmf.iter().enumerate() {
        below += q;
        if below > half {
            lo = k as u64;
            break;
        }
    }
    let mut hi = n;
    let mut above = 0.0;
    for (k, q) in pmf.iter().enumerate().rev() {
        above += q;
        if above > half {
            hi = k as u64;
            break;
        }
    }
    (lo, hi)
}

/// P(K = k) for k = 0..=n, computed in logs (n may be in the thousands).
fn binomial_pmf(n: u64, p: f64) -> Vec<f64> {
    let (lp, lq) = (p.ln(), (-p).ln_1p());
    let mut ln_choose = 0.0;
    (0..=n)
        .map(|k| {
            if k > 0 {
                ln_choose += ((n - k + 1) as f64).ln() - (k as f64).ln();
            }
            let ln_p = ln_choose + mul_ln(k, lp) + mul_ln(n - k, lq);
            ln_p.exp()
        })
        .collect()
}

/// `count · ln_p`, with 0 · ln 0 = 0 (p of exactly 0 or 1).
fn mul_ln(count: u64, ln_p: f64) -> f64 {
    if count == 0 {
        0.0
    } else {
        count as f64 * ln_p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn acceptance_matches_hand_computed_tails() {
        // n = 5, p = 0.95: P(K ≤ 3) = 0.0226 ≤ 0.025 < P(K ≤ 4) = 0.2262, and all five inside
        // (P = 0.774) must never be flagged.
        assert_eq!(binomial_acceptance(5, 0.95, 0.05), (4, 5));
        // n = 1: nothing can be rejected at 5 % (P(K = 0) = 0.05 > 0.025).
        assert_eq!(binomial_acceptance(1, 0.95, 0.05), (0, 1));
        // n = 100, p = 0.95: P(K ≤ 90) = 0.0282, P(K ≤ 89) = 0.0115 (binomial tables).
        assert_eq!(binomial_acceptance(100, 0.95, 0.05).0, 90);
        // Symmetric case: n = 20, p = 0.5 gives the textbook 6..=14.
        assert_eq!(binomial_acceptance(20, 0.5, 0.05), (6, 14));
    }

    #[test]
    fn pmf_sums_to_one_at_large_n() {
        let total: f64 = binomial_pmf(5000, 0.95).iter().sum();
        assert!((total - 1.0).abs() < 1e-9, "{total}");
    }

    #[test]
    fn coverage_scores_against_model_plus_fix_covariance() {
        let m = Moments { mean_x: 0.0, mean_y: 0.0, var_x: 1.0, var_y: 1.0, cov_xy: Some(0.0), ..Default::default() };
        let mut c = FixCoverage::new(0.95);
        // Error (2, 0) against variance 1 + 1 on x: NEES 2, inside (limit 5.99).
        let s = c.record([2.0, 0.0], &m, &[[1.0, 0.0], [0.0, 1.0]]);
        assert_eq!(s, FixScore { nees: Some(2.0), inside: true });
        // Error (4, 0) against the model alone: NEES 16, outside.
        let s = c.record([4.0, 0.0], &m, &[[0.0; 2]; 2]);
        assert_eq!(s, FixScore { nees: Some(16.0), inside: false });
        let sum = c.summary();
        assert_eq!((sum.fixes, sum.inside, sum.fraction, sum.mean_nees), (2, 1, Some(0.5), Some(9.0)));
        // 1 of 2 inside a 95 % ellipse: P(K ≤ 1) = 0.0975, not rejected.
        assert!(!sum.miscalibrated);
        // A singular covariance with an error: infinite NEES, reported as null and outside.
        let zero = Moments { var_x: 0.0, var_y: 0.0, ..m };
        assert_eq!(c.record([1.0, 0.0], &zero, &[[0.0; 2]; 2]), FixScore { nees: None, inside: false });
        // 1 of 3: P(K ≤ 1) = 0.0073 < 0.025: flagged.
        assert!(c.summary().miscalibrated);
    }

    /// Issue 28, finding 9: two fixes far off (NEES 1e308 each) summed to +∞ and `mean_nees`
    /// was null; a covariance of 1e308 made the NEES NaN. Now the mean is the mean, and every
    /// NEES a number or explicitly infinite (null, "not finite", and outside).
    #[test]
    fn huge_nees_values_keep_a_finite_mean() {
        let m = Moments { mean_x: 0.0, mean_y: 0.0, var_x: 1.0, var_y: 1.0, cov_xy: Some(0.0), ..Default::default() };
        let mut c = FixCoverage::new(0.95);
        let e = 1e308f64.sqrt(); // NEES e² / 1 = 1e308 on one axis
        for _ in 0..3 {
            let s = c.record([e, 0.0], &m, &[[0.0; 2]; 2]);
            assert!(s.nees.is_some_and(|x| (x / 1e308 - 1.0).abs() < 1e-12) && !s.inside, "{s:?}");
        }
        let mean = c.summary().mean_nees.expect("a mean");
        assert!((mean / 1e308 - 1.0).abs() < 1e-12, "{mean}");
        // A fix covariance of 5e307 on a model of 5e307 (the determinant overflows): the error
        // 1e154 against a variance of 1e308 has NEES 1, inside.
        let big = Moments { var_x: 5e307, var_y: 5e307, ..m };
        let s = c.record([1e154, 0.0], &big, &[[5e307, 0.0], [0.0, 5e307]]);
        assert!(s.nees.is_some_and(|x| (x - 1.0).abs() < 1e-12) && s.inside, "{s:?}");
        // An error beyond f64 is explicitly infinite.
        let s = c.record([f64::MAX, f64::MAX], &m, &[[0.0; 2]; 2]);
        assert_eq!(s, FixScore { nees: None, inside: false });
        assert!(c.summary().mean_nees.is_some_and(f64::is_finite));
    }

    /// A checkpoint written before the running mean (with `nees_sum`) restores to the same mean.
    #[test]
    fn a_coverage_stored_with_its_sum_restores() {
        let json = r#"{"confidence":0.95,"limit":5.99,"fixes":3,"inside":2,"finite":2,"nees_sum":9.0}"#;
        let c: FixCoverage = serde_json::from_str(json).unwrap();
        assert_eq!(c.summary().mean_nees, Some(4.5));
        let again: FixCoverage = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(again, c);
    }
}
