//! The honesty report: how often each model's ellipse holds the real end error of the outage
//! windows, and how large the normalised error (NEES) is against what an honest model gives.
//!
//! For window w with end error `e` (dead-reckoned minus reference), model mean `μ` and
//! covariance `Σ` over the window's steps (measured input: the steps are the sensors' output),
//! and reference noise `R = (sd_start² + sd_end²)·I`, the NEES is
//! `(e − μ)ᵀ (Σ + R)⁻¹ (e − μ)`. An honest Gaussian model makes it χ²₂: mean 2, median
//! 2 ln 2 = 1.386, and the p-ellipse holds the error with probability p.

use std::collections::BTreeMap;

use serde::Serialize;

use super::stats::{binomial_band, mean_nees_bounds, median, median_nees_bounds, wilson_interval};
use super::windows::{Drive, SkipReason, WindowSet};
use crate::cancel::{CancelToken, Cancelled, CHECK_EVERY_STEPS};
use crate::model::noise::{NoiseModel, Systematic};
use crate::model::{chi2_2dof_quantile, InputKind, ModelConfig, ModelKind, MomentModel, Moments, Origin, Propagator};
use crate::predict::{resolve_noise, resolved_step, NoiseSpec};

/// Ellipse levels the report counts.
pub const LEVELS: [f64; 3] = [0.5, 0.95, 0.99];

/// Each window's model moments (without the reference noise), in the order of `set.windows`.
/// Windows that share a start share one run of the model: it is pushed once to the farthest end
/// and read at every end on the way (the recursion is O(1) per step).
pub fn window_moments(drives: &[Drive], set: &WindowSet, kind: ModelKind, noise: &NoiseSpec) -> Vec<Moments> {
    window_moments_with(drives, set, kind, noise, &CancelToken::never()).unwrap_or_default()
}

/// [`window_moments`], looking at `token` every [`CHECK_EVERY_STEPS`] model steps.
pub fn window_moments_with(
    drives: &[Drive],
    set: &WindowSet,
    kind: ModelKind,
    noise: &NoiseSpec,
    token: &CancelToken,
) -> Result<Vec<Moments>, Cancelled> {
    let mut until_check = CHECK_EVERY_STEPS;
    let longest = set.lengths_s.iter().cloned().fold(0.0, f64::max);
    let mut out = Vec::with_capacity(set.windows.len());
    let mut i = 0;
    while i < set.windows.len() {
        let first = set.windows[i];
        let trajectory = &drives[first.drive].trajectory;
        // Terms needing time fall back to white noise only where a trajectory has no time,
        // which `Drive` does not allow; the fallback keeps this function total.
        let noise_model = resolve_noise(noise, trajectory).unwrap_or_else(|_| NoiseModel::white(noise.step_noise()));
        let heading = trajectory.reference.as_ref().and_then(|r| r.heading.as_ref()).map_or(0.0, |h| h[first.start]);
        let config = ModelConfig {
            distribution: noise.distribution,
            input: InputKind::Measured,
            origin: Origin { heading, ..Default::default() },
            // Each window restarts at its origin; its longest window sets the quadrature.
            systematic: Systematic { horizon_s: 1.5 * longest, ..noise.systematic() },
        };
        let mut model = Propagator::new(kind, &config);
        let mut step = first.start;
        while i < set.windows.len() && set.windows[i].drive == first.drive && set.windows[i].start == first.start {
            let end = set.windows[i].end;
            while step < end {
                until_check -= 1;
                if until_check == 0 {
                    token.check()?;
                    until_check = CHECK_EVERY_STEPS;
                }
                let (s, n) = resolved_step(trajectory, step, &noise_model);
                model.push(&s, &n);
                step += 1;
            }
            out.push(model.moments());
            i += 1;
        }
    }
    Ok(out)
}

/// NEES of `error` against the moments plus `reference_var` on each axis; infinite when the
/// covariance is singular and the error is not at its mean.
pub fn nees(error: [f64; 2], m: &Moments, reference_var: f64) -> f64 {
    nees_with_covariance(error, m, &[[reference_var, 0.0], [0.0, reference_var]])
}

/// NEES of `error` against the moments plus an independent covariance `extra` (a reference's
/// or a fix's own error); infinite when the sum is singular and the error is not at its mean,
/// or when the NEES itself exceeds `f64::MAX`. Never NaN: magnitudes whose products overflow
/// (variances or errors past ~1e154) are scaled first, which leaves the NEES unchanged; the
/// direct formula, and its bits, are kept for everything else.
pub fn nees_with_covariance(error: [f64; 2], m: &Moments, extra: &[[f64; 2]; 2]) -> f64 {
    let (dx, dy) = (error[0] - m.mean_x, error[1] - m.mean_y);
    let (a, c) = (m.var_x + extra[0][0], m.var_y + extra[1][1]);
    let b = m.cov_xy.unwrap_or(0.0) + extra[0][1];
    let det = a * c - b * b;
    if det.is_finite() {
        if !(det > 0.0) {
            return if dx == 0.0 && dy == 0.0 { 0.0 } else { f64::INFINITY };
        }
        let nees = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det;
        if nees.is_finite() {
            return nees;
        }
    }
    scaled_nees(dx, dy, a, b, c)
}

/// The NEES `dᵀ Σ⁻¹ d` of `Σ = [[a, b], [b, c]]` computed as `(d/√s)ᵀ (Σ/s)⁻¹ (d/√s)` with `s`
/// the largest entry, for inputs whose direct products overflow (an infinite determinant, or
/// an infinite sum of infinite terms: NaN).
fn scaled_nees(dx: f64, dy: f64, a: f64, b: f64, c: f64) -> f64 {
    if !(dx.is_finite() && dy.is_finite()) {
        return f64::INFINITY; // the error itself overflowed: as far off as an f64 can say
    }
    let s = a.abs().max(b.abs()).max(c.abs());
    if !(s.is_finite() && s > 0.0) {
        // An infinite variance explains any finite error; no variance at all, none but zero.
        return if s.is_infinite() || (dx == 0.0 && dy == 0.0) { 0.0 } else { f64::INFINITY };
    }
    let (a, b, c) = (a / s, b / s, c / s);
    let r = s.sqrt();
    let (dx, dy) = (dx / r, dy / r);
    let det = a * c - b * b;
    if !(det > 0.0) {
        return if dx == 0.0 && dy == 0.0 { 0.0 } else { f64::INFINITY };
    }
    // Each term is finite now; their sum may still exceed f64::MAX (then +∞, the NEES's size).
    let nees = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det;
    if nees.is_nan() {
        f64::INFINITY
    } else {
        nees
    }
}

/// The coverage of one ellipse level.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Coverage {
    /// The ellipse's confidence.
    pub level: f64,
    /// Windows whose error is inside it.
    pub inside: usize,
    /// `inside / count`.
    pub fraction: f64,
    /// 95 % Wilson interval of the true coverage given the count.
    pub ci95: [f64; 2],
    /// The fractions an honest model gives in 95 % of samples of this many windows.
    pub honest_band: [f64; 2],
}

/// One model at one window length.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LengthReport {
    pub length_s: f64,
    /// Windows used.
    pub count: usize,
    pub coverage: Vec<Coverage>,
    pub mean_nees: f64,
    /// 95 % bounds of the mean NEES of an honest model (χ² with 2·count dof; windows of one
    /// length do not overlap at the default stride).
    pub mean_nees_bounds: [f64; 2],
    pub median_nees: f64,
    /// 95 % bounds of the median NEES of an honest model (2 ln 2 = 1.386 expected).
    pub median_nees_bounds: [f64; 2],
    /// Median length of the end error (m).
    pub median_error_m: f64,
    /// Median semi-major axis of the predicted 95 % ellipse, reference noise included (m).
    pub median_radius95_m: f64,
}

/// Skipped windows of one length.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Skipped {
    pub length_s: f64,
    pub reasons: BTreeMap<SkipReason, usize>,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvaluationReport {
    /// Windows used, all lengths.
    pub windows: usize,
    pub models: BTreeMap<ModelKind, Vec<LengthReport>>,
    pub skipped: Vec<Skipped>,
    /// Per drive, its reference's points without a fix and where they are: windows whose end
    /// has no fix are not scored (`skipped`, `no_fix`).
    pub references: Vec<super::windows::FixGaps>,
}

/// Per window: (length index, NEES, |error|, 95 % semi-major axis).
pub fn window_scores(
    drives: &[Drive],
    set: &WindowSet,
    kind: ModelKind,
    noise: &NoiseSpec,
) -> Vec<(usize, f64, f64, f64)> {
    window_scores_with(drives, set, kind, noise, &CancelToken::never()).unwrap_or_default()
}

/// [`window_scores`], stopping soon after `token` is cancelled.
pub fn window_scores_with(
    drives: &[Drive],
    set: &WindowSet,
    kind: ModelKind,
    noise: &NoiseSpec,
    token: &CancelToken,
) -> Result<Vec<(usize, f64, f64, f64)>, Cancelled> {
    let moments = window_moments_with(drives, set, kind, noise, token)?;
    Ok(set
        .windows
        .iter()
        .zip(&moments)
        .map(|(w, m)| {
            let radius = Moments { var_x: m.var_x + w.reference_var, var_y: m.var_y + w.reference_var, ..*m }
                .ellipse(0.95)
                .semi_major;
            (w.length, nees(w.error, m, w.reference_var), w.error[0].hypot(w.error[1]), radius)
        })
        .collect())
}

/// Summarise the windows of one length.
pub fn length_report(length_s: f64, scores: &[(f64, f64, f64)]) -> LengthReport {
    let n = scores.len();
    let nees: Vec<f64> = scores.iter().map(|s| s.0).collect();
    let coverage = LEVELS
        .iter()
        .map(|&level| {
            let limit = chi2_2dof_quantile(level);
            let inside = nees.iter().filter(|&&x| x <= limit).count();
            Coverage {
                level,
                inside,
                fraction: if n == 0 { f64::NAN } else { inside as f64 / n as f64 },
                ci95: wilson_interval(inside, n),
                honest_band: binomial_band(level, n),
            }
        })
        .collect();
    LengthReport {
        length_s,
        count: n,
        coverage,
        mean_nees: if n == 0 { f64::NAN } else { nees.iter().sum::<f64>() / n as f64 },
        mean_nees_bounds: mean_nees_bounds(n),
        median_nees: median(&nees),
        median_nees_bounds: median_nees_bounds(n),
        median_error_m: median(&scores.iter().map(|s| s.1).collect::<Vec<_>>()),
        median_radius95_m: median(&scores.iter().map(|s| s.2).collect::<Vec<_>>()),
    }
}

/// The report of every model over the windows.
pub fn evaluate(drives: &[Drive], set: &WindowSet, models: &[ModelKind], noise: &NoiseSpec) -> EvaluationReport {
    match evaluate_with(drives, set, models, noise, &CancelToken::never()) {
        Ok(report) => report,
        // A token nobody cancels: unreachable, but an empty report rather than a panic.
        Err(Cancelled) => {
            EvaluationReport { windows: 0, models: BTreeMap::new(), skipped: Vec::new(), references: Vec::new() }
        }
    }
}

/// Model steps [`evaluate`] takes, with the cut before it: one model pass over the windows per
/// model ([`super::windows::model_pass_work_units`]) and the cut's
/// ([`super::windows::pass_work_units`]).
pub fn evaluation_work_units(drives: &[Drive], options: &super::WindowOptions, models: usize) -> u64 {
    super::windows::model_pass_work_units(drives, options)
        .saturating_mul(models as u64)
        .saturating_add(super::windows::pass_work_units(drives, options))
}

/// [`evaluate`], stopping with [`Cancelled`] soon after `token` is cancelled.
pub fn evaluate_with(
    drives: &[Drive],
    set: &WindowSet,
    models: &[ModelKind],
    noise: &NoiseSpec,
    token: &CancelToken,
) -> Result<EvaluationReport, Cancelled> {
    let mut out = BTreeMap::new();
    for &kind in models {
        let scores = window_scores_with(drives, set, kind, noise, token)?;
        let per_length = set
            .lengths_s
            .iter()
            .enumerate()
            .map(|(li, &l)| {
                let s: Vec<_> = scores.iter().filter(|s| s.0 == li).map(|s| (s.1, s.2, s.3)).collect();
                length_report(l, &s)
            })
            .collect();
        out.insert(kind, per_length);
    }
    Ok(EvaluationReport {
        windows: set.windows.len(),
        models: out,
        skipped: set
            .lengths_s
            .iter()
            .zip(&set.skipped)
            .map(|(&length_s, reasons)| Skipped { length_s, reasons: reasons.clone() })
            .collect(),
        references: drives
            .iter()
            .filter_map(|d| d.trajectory.reference.as_ref().map(|r| super::windows::FixGaps::of(r, &d.t)))
            .collect(),
    })
}

/// The report as a Markdown table: one row per model and window length.
pub fn markdown_table(report: &EvaluationReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::from(
        "| model | window s | windows | in 50 % | in 95 % (95 % CI) | in 99 % | mean NEES (honest 95 %) | median NEES (honest 95 %) | median error m | median 95 % radius m |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (kind, rows) in &report.models {
        for r in rows {
            if r.count == 0 {
                // No window of this length: there is no fraction or NEES to show (not NaN %).
                let _ = writeln!(out, "| {} | {} | 0 |{}", kind.name(), r.length_s, " – |".repeat(7));
                continue;
            }
            let pct = |c: &Coverage| format!("{:.0} %", 100.0 * c.fraction);
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} ({:.0}–{:.0}) | {} | {:.2} ({:.2}–{:.2}) | {:.2} ({:.2}–{:.2}) | {:.2} | {:.2} |",
                kind.name(),
                r.length_s,
                r.count,
                pct(&r.coverage[0]),
                pct(&r.coverage[1]),
                100.0 * r.coverage[1].ci95[0],
                100.0 * r.coverage[1].ci95[1],
                pct(&r.coverage[2]),
                r.mean_nees,
                r.mean_nees_bounds[0],
                r.mean_nees_bounds[1],
                r.median_nees,
                r.median_nees_bounds[0],
                r.median_nees_bounds[1],
                r.median_error_m,
                r.median_radius95_m
            );
        }
    }
    let skipped: Vec<String> = report
        .skipped
        .iter()
        .filter(|s| !s.reasons.is_empty())
        .map(|s| {
            let reasons: Vec<String> = s.reasons.iter().map(|(r, n)| format!("{n} {}", skip_name(*r))).collect();
            format!("{} s: {}", s.length_s, reasons.join(", "))
        })
        .collect();
    if !skipped.is_empty() {
        let _ = writeln!(out, "\nSkipped windows — {}.", skipped.join("; "));
    }
    out
}

pub fn skip_name(r: SkipReason) -> &'static str {
    match r {
        SkipReason::ReferenceAccuracy => "reference accuracy above the threshold",
        SkipReason::NoFix => "no GPS fix",
        SkipReason::StandingStill => "standing still",
    }
}
