//! How well does a model's prediction fit the Monte Carlo truth? (docs/math.md §6)
//!
//! Per reported step: the z-score of the predicted mean against the MC mean (difference over
//! the MC standard error `sqrt(var/R)`), and the ratio of predicted to MC variance and
//! covariance. Per model: the largest |z|, the RMS of the log variance ratio, the share of steps
//! whose prediction lies inside the MC 95 % intervals, and a plain-words verdict.
//!
//! The variance interval uses the Gaussian sampling sd of a variance, `var·sqrt(2/(R−1))`: the
//! dead-reckoning error is a sum of many small terms, so it is close to Gaussian.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::formats::Trajectory;
use crate::model::{ModelKind, Moments, MomentsSeries};
use crate::predict::{predict, ModelSeries, PredictionOptions};
use crate::sim::{McResult, MeasuredEvaluation};

/// Moments estimated by Monte Carlo, columnar, one entry per reported step: unbiased (R − 1)
/// sample variances, always the cross term, and the heading terms (null only for a job resumed
/// from a checkpoint written before they existed).
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct McSeries {
    #[serde(flatten)]
    #[cfg_attr(
        feature = "openapi",
        schema(schema_with = crate::model::schema_with_cross_term::<MomentsSeries, Vec<f64>>)
    )]
    pub moments: MomentsSeries,
}

/// One model against Monte Carlo, step by step and in summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Comparison {
    /// (predicted − MC mean) / standard error, x; null where the MC variance is 0.
    pub z_mean_x: Vec<Option<f64>>,
    pub z_mean_y: Vec<Option<f64>>,
    /// Predicted / MC variance; null where the MC variance is 0.
    pub ratio_var_x: Vec<Option<f64>>,
    pub ratio_var_y: Vec<Option<f64>>,
    /// Predicted / MC covariance; null for a model without covariance or a zero MC covariance.
    pub ratio_cov_xy: Vec<Option<f64>>,
    /// Predicted / MC variance of the heading error; null for a model without heading terms
    /// (the paper's) or a zero MC variance. Not part of the summary, which stays the position's.
    pub ratio_var_heading: Vec<Option<f64>>,
    /// (predicted − MC) / standard error of the covariance of the x (y) error with the heading
    /// error, the standard error `sqrt((var_x var_ψ + cov_xψ²)/(R − 1))` (Gaussian errors); null
    /// for a model without heading terms or a zero MC variance.
    pub z_cov_x_heading: Vec<Option<f64>>,
    pub z_cov_y_heading: Vec<Option<f64>>,
    pub summary: ComparisonSummary,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ComparisonSummary {
    /// Largest |z| of the mean over both axes and all steps.
    pub max_abs_z_mean: f64,
    /// RMS over steps and both axes of ln(predicted / MC variance).
    pub rms_log_var_ratio: f64,
    /// Geometric mean of the variance ratios (1 = right on average).
    pub mean_var_ratio: f64,
    /// Share of the checks (mean x, mean y, var x, var y at every step) whose prediction lies
    /// inside the MC 95 % interval: about 0.95 for a model that is right.
    pub share_inside_95: f64,
    /// e.g. "consistent with Monte Carlo", "overestimates variance by 120×".
    pub verdict: String,
}

/// 97.5 % quantile of the standard normal.
const Z95: f64 = 1.959_963_984_540_054;
/// A model is consistent when every |z| and every log variance ratio stays within this many
/// standard errors (5 SE: a false alarm over 10⁴ steps × 4 quantities has odds under 1 %).
const CONSISTENT_SE: f64 = 5.0;

fn ratio(a: f64, b: f64) -> Option<f64> {
    let r = a / b;
    (b != 0.0 && r.is_finite()).then_some(r)
}

/// Compare `model` with `mc` (both at the same reported steps) from `runs` Monte Carlo runs.
pub fn compare(model: &MomentsSeries, mc: &MomentsSeries, runs: u64) -> Comparison {
    let r = runs as f64;
    let n = mc.mean_x.len();
    let var_rel_se = (2.0 / (r - 1.0).max(1.0)).sqrt();
    let mut out = Comparison::default();
    let (mut max_z, mut sum_log2, mut log_count, mut sum_log, mut inside) = (0.0f64, 0.0, 0usize, 0.0, 0usize);
    let mut worst_log = 0.0f64;
    for j in 0..n {
        let z = |pred: f64, mean: f64, var: f64| ratio(pred - mean, (var / r).sqrt()).or((pred == mean).then_some(0.0));
        let zx = z(model.mean_x[j], mc.mean_x[j], mc.var_x[j]);
        let zy = z(model.mean_y[j], mc.mean_y[j], mc.var_y[j]);
        let rx = ratio(model.var_x[j], mc.var_x[j]);
        let ry = ratio(model.var_y[j], mc.var_y[j]);
        let rc = model.cov_xy.as_ref().zip(mc.cov_xy.as_ref()).and_then(|(c, mc_c)| ratio(c[j], mc_c[j]));
        let mut checks_inside = 0usize;
        for zv in [zx, zy].into_iter().flatten() {
            max_z = max_z.max(zv.abs());
            checks_inside += usize::from(zv.abs() <= Z95);
        }
        for (rv, pred, mcv) in [(rx, model.var_x[j], mc.var_x[j]), (ry, model.var_y[j], mc.var_y[j])] {
            match rv.filter(|v| *v > 0.0) {
                Some(v) => {
                    let l = v.ln();
                    sum_log2 += l * l;
                    sum_log += l;
                    log_count += 1;
                    worst_log = worst_log.max(l.abs() / var_rel_se);
                    checks_inside += usize::from((pred - mcv).abs() <= Z95 * var_rel_se * mcv);
                }
                // Both zero (e.g. no noise on that axis yet) is a perfect fit.
                None => checks_inside += usize::from(pred == mcv),
            }
        }
        inside += checks_inside;
        out.z_mean_x.push(zx);
        out.z_mean_y.push(zy);
        out.ratio_var_x.push(rx);
        out.ratio_var_y.push(ry);
        out.ratio_cov_xy.push(rc);
        let heading =
            |c: &Option<Vec<f64>>, m: &Option<Vec<f64>>| c.as_ref().zip(m.as_ref()).map(|(c, m)| (c[j], m[j]));
        let var_h = heading(&model.var_heading, &mc.var_heading);
        out.ratio_var_heading.push(var_h.and_then(|(p, m)| ratio(p, m)));
        let z_cov = |pred: &Option<Vec<f64>>, mc_cov: &Option<Vec<f64>>, var: f64| {
            let (p, m) = heading(pred, mc_cov)?;
            let (_, mc_var_h) = var_h?;
            let se = ((var * mc_var_h + m * m) / (r - 1.0).max(1.0)).sqrt();
            ratio(p - m, se).or((p == m).then_some(0.0))
        };
        out.z_cov_x_heading.push(z_cov(&model.cov_x_heading, &mc.cov_x_heading, mc.var_x[j]));
        out.z_cov_y_heading.push(z_cov(&model.cov_y_heading, &mc.cov_y_heading, mc.var_y[j]));
    }
    let rms = if log_count > 0 { (sum_log2 / log_count as f64).sqrt() } else { 0.0 };
    let geo = if log_count > 0 { (sum_log / log_count as f64).exp() } else { 1.0 };
    let verdict = if max_z <= CONSISTENT_SE && worst_log <= CONSISTENT_SE {
        "consistent with Monte Carlo".to_owned()
    } else if geo >= 1.05 {
        format!("overestimates variance by {}", times(geo))
    } else if geo <= 1.0 / 1.05 {
        format!("underestimates variance by {}", times(1.0 / geo))
    } else if max_z > CONSISTENT_SE {
        format!("mean error off by up to {max_z:.1} standard errors")
    } else {
        format!("variance off by up to {worst_log:.1} standard errors at some steps")
    };
    out.summary = ComparisonSummary {
        max_abs_z_mean: max_z,
        rms_log_var_ratio: rms,
        mean_var_ratio: geo,
        share_inside_95: if n > 0 { inside as f64 / (4 * n) as f64 } else { 0.0 },
        verdict,
    };
    out
}

/// "120×", "1.8×", "+12 %".
fn times(x: f64) -> String {
    if x >= 10.0 {
        format!("{x:.0}×")
    } else if x >= 1.5 {
        format!("{x:.1}×")
    } else {
        format!("{:.0} %", (x - 1.0) * 100.0)
    }
}

/// The result of a finished job, columnar like `/v1/predictions`.
#[derive(Debug, Clone, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobResult {
    /// Reported 1-based steps.
    pub step: Vec<usize>,
    pub runs: u64,
    pub seed: u64,
    /// Simulated moments of the error at each reported step.
    pub monte_carlo: McSeries,
    /// The models' predictions, as `/v1/predictions` gives them.
    pub models: BTreeMap<ModelKind, ModelSeries>,
    /// Each model against the simulation.
    pub comparison: BTreeMap<ModelKind, Comparison>,
    /// With `evaluate_measured`: the mean over runs of each model fed that run's measurements.
    pub measured: Option<BTreeMap<ModelKind, MeasuredEvaluationSeries>>,
    /// Runs × steps simulated.
    pub sample_steps: u64,
}

/// A model's predictions averaged over runs of measured input, and how they compare.
#[derive(Debug, Clone, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct MeasuredEvaluationSeries {
    #[serde(flatten)]
    pub moments: MomentsSeries,
    pub comparison: Comparison,
}

/// A simulation's answer: the models' predictions at the same steps, each compared with the
/// Monte Carlo moments (and, when evaluated, with measured input).
pub fn assemble_result(
    trajectory: &Trajectory,
    options: &PredictionOptions,
    seed: u64,
    mc: &McResult,
    measured: Option<&MeasuredEvaluation>,
) -> JobResult {
    let mc_series = McSeries { moments: mc.moments.iter().copied().collect() };
    let prediction = predict(trajectory, options);
    let comparison =
        prediction.models.iter().map(|(k, s)| (*k, compare(&s.moments, &mc_series.moments, mc.runs))).collect();
    let measured = measured.map(|eval| {
        let series = |per_step: &[Moments]| {
            let moments: MomentsSeries = per_step.iter().copied().collect();
            MeasuredEvaluationSeries { comparison: compare(&moments, &mc_series.moments, mc.runs), moments }
        };
        eval.models.iter().zip(&eval.mean).map(|(kind, per_step)| (*kind, series(per_step))).collect()
    });
    JobResult {
        step: mc.steps.clone(),
        runs: mc.runs,
        seed,
        monte_carlo: mc_series,
        models: prediction.models,
        comparison,
        measured,
        sample_steps: mc.sample_steps,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(mean: f64, var: f64, n: usize) -> MomentsSeries {
        let m = Moments {
            mean_x: mean,
            mean_y: mean,
            var_x: var,
            var_y: var,
            cov_xy: Some(0.1 * var),
            ..Default::default()
        };
        std::iter::repeat_n(m, n).collect()
    }
    // The Monte Carlo's moments are the same type as a model's.
    use series as mc;

    #[test]
    fn a_perfect_prediction_is_consistent() {
        let c = compare(&series(0.5, 2.0, 10), &mc(0.5, 2.0, 10), 10_000);
        assert_eq!(c.summary.verdict, "consistent with Monte Carlo");
        assert_eq!(c.summary.share_inside_95, 1.0);
        assert_eq!(c.ratio_cov_xy[0], Some(1.0));
        // Neither side has heading terms here.
        assert_eq!(c.ratio_var_heading[0], None);
    }

    #[test]
    fn heading_terms_are_compared_when_both_sides_have_them() {
        let with_heading = |var_h: f64, cov: f64| -> MomentsSeries {
            let m =
                Moments { mean_x: 0.0, mean_y: 0.0, var_x: 4.0, var_y: 1.0, cov_xy: Some(0.0), ..Default::default() };
            std::iter::repeat_n(m.with_heading(Some([0.0, var_h, cov, -cov])), 2).collect()
        };
        let c = compare(&with_heading(0.02, 0.1), &with_heading(0.01, 0.1), 10_001);
        assert_eq!(c.ratio_var_heading, [Some(2.0); 2]);
        assert_eq!(c.z_cov_x_heading, [Some(0.0); 2]);
        // se = sqrt((4·0.01 + 0.1²)/10⁴) = sqrt(5e-6); off by 0.01 → z ≈ 4.47.
        let c = compare(&with_heading(0.01, 0.11), &with_heading(0.01, 0.1), 10_001);
        let want = 0.01 / 5e-6f64.sqrt();
        assert!((c.z_cov_x_heading[0].unwrap() - want).abs() < 1e-9 * want, "{:?}", c.z_cov_x_heading);
        let paper: MomentsSeries = series(0.0, 4.0, 2);
        assert_eq!(compare(&paper, &with_heading(0.01, 0.1), 10_001).z_cov_y_heading, [None; 2]);
    }

    #[test]
    fn z_scores_and_verdicts() {
        // SE of the mean = sqrt(4 / 10000) = 0.02; off by 0.1 → z = 5... then 0.2 → z = 10.
        let c = compare(&series(0.7, 4.0, 3), &mc(0.5, 4.0, 3), 10_000);
        assert!((c.z_mean_x[0].unwrap() - 10.0).abs() < 1e-9);
        assert!(c.summary.verdict.starts_with("mean error off by up to 10.0"), "{}", c.summary.verdict);
        let c = compare(&series(0.5, 240.0, 3), &mc(0.5, 2.0, 3), 10_000);
        assert_eq!(c.summary.verdict, "overestimates variance by 120×");
        assert!((c.summary.rms_log_var_ratio - 120f64.ln()).abs() < 1e-9);
        let c = compare(&series(0.5, 1.0, 3), &mc(0.5, 2.0, 3), 10_000);
        assert_eq!(c.summary.verdict, "underestimates variance by 2.0×");
        assert_eq!(c.summary.share_inside_95, 0.5, "means inside, variances outside");
    }
}
