//! The honesty report: how often each model's ellipse holds the real end error of the outage
//! windows, and how large the normalised error (NEES) is against what an honest model gives.
//!
//! For window w with end error `e` (dead-reckoned minus reference), model mean `μ` and
//! covariance `Σ` over the window's steps (measured input: the steps are the sensors' output),
//! and reference noise `R = (sd_start² + sd_end²)·I`, the NEES is
//! `(e − μ)ᵀ (Σ + R)⁻¹ (e − μ)`. An honest Gaussian model makes it χ²₂: mean 2, median
//! 2 ln 2 = 1.386, and the p-ellipse holds the error with probability p.
//!
//! **Statistics that cannot flatter** (issue 23). The windows of one drive are not independent
//! (they share its systematic errors, and with a stride shorter than the window they share
//! steps), so next to the binomial figures each length reports: intervals of every coverage and
//! of the mean NEES from a drive-cluster bootstrap ([`super::stats::cluster_bootstrap_ratio`]); the
//! effective number of windows (per drive, its windows times the time they cover over the sum of
//! their durations: non-overlapping windows count one each, windows overlapping by half count
//! half) and of drives (Kish's `(Σ n)²/Σ n²`); and a Kolmogorov–Smirnov test of the NEES against
//! χ²₂ whose p-value uses the effective window count. The honest bands use the effective count
//! too.

use std::collections::BTreeMap;

use serde::Serialize;

use super::stats::{
    binomial_band, chi2_2_cdf, cluster_bootstrap_ratio, effective_clusters, ks_p_value, ks_statistic, mean_nees_bounds,
    median, median_nees_bounds, wilson_interval, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED,
};
use super::windows::{Drive, SkipReason, WindowSet};
use crate::cancel::{CancelToken, Cancelled, CHECK_EVERY_STEPS};
use crate::model::noise::{NoiseModel, Systematic};
use crate::model::{chi2_2dof_quantile, InputKind, ModelConfig, ModelKind, MomentModel, Moments, Origin, Propagator};
use crate::predict::{resolve_noise, resolved_step, NoiseSpec};

/// Ellipse levels the report counts.
pub const LEVELS: [f64; 3] = [0.5, 0.95, 0.99];

/// The most levels one report counts (each costs a bootstrap per length and model).
pub const MAX_LEVELS: usize = 16;

/// Check requested ellipse levels: one to [`MAX_LEVELS`], each strictly between 0 and 1.
pub fn validate_levels(levels: &[f64]) -> Result<(), super::HonestyError> {
    if levels.is_empty() || levels.len() > MAX_LEVELS {
        return Err(super::HonestyError::new("/levels", format!("name 1 to {MAX_LEVELS} levels")));
    }
    for (i, &l) in levels.iter().enumerate() {
        if !(l > 0.0 && l < 1.0) {
            return Err(super::HonestyError::new(format!("/levels/{i}"), "must be a number strictly between 0 and 1"));
        }
    }
    Ok(())
}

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
    /// The fractions an honest model gives in 95 % of samples of this many (effective) windows.
    pub honest_band: [f64; 2],
    /// 95 % interval of the coverage from a drive-cluster bootstrap (drives resampled with
    /// replacement, fixed seed): what the windows say once their drives' correlation is counted.
    pub cluster_ci95: [f64; 2],
}

/// One model at one window length.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LengthReport {
    pub length_s: f64,
    /// Windows used.
    pub count: usize,
    /// Drives with at least one window.
    pub drives: usize,
    /// The windows' effective number: per drive, its windows times the time they cover over the
    /// sum of their durations (equal to `count` when windows do not overlap; see the module docs).
    pub effective_windows: f64,
    /// The drives' effective number, `(Σ n_d)² / Σ n_d²` over the windows per drive.
    pub effective_drives: f64,
    pub coverage: Vec<Coverage>,
    pub mean_nees: f64,
    /// 95 % interval of the mean NEES from the drive-cluster bootstrap.
    pub mean_nees_cluster_ci95: [f64; 2],
    /// 95 % bounds of the mean NEES of an honest model (χ² with 2·n dof, n the effective
    /// windows rounded).
    pub mean_nees_bounds: [f64; 2],
    pub median_nees: f64,
    /// 95 % bounds of the median NEES of an honest model (2 ln 2 = 1.386 expected).
    pub median_nees_bounds: [f64; 2],
    /// Median length of the end error (m).
    pub median_error_m: f64,
    /// Median semi-major axis of the predicted 95 % ellipse, reference noise included (m).
    pub median_radius95_m: f64,
    /// The Kolmogorov–Smirnov distance between the NEES's empirical CDF and χ²₂'s, `1 − e^{−x/2}`.
    pub ks_statistic: f64,
    /// Its p-value (asymptotic Kolmogorov distribution, Stephens' correction, at the effective
    /// window count): small when the NEES are not χ²₂ (too large: optimistic; too small:
    /// pessimistic; the median NEES says which).
    pub ks_p: f64,
}

/// Skipped windows of one length.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Skipped {
    pub length_s: f64,
    /// Windows skipped, by reason (`reference_accuracy` only when the reference filter is on).
    pub reasons: BTreeMap<SkipReason, usize>,
    /// Drives with at least one window skipped, by reason.
    pub drives: BTreeMap<SkipReason, usize>,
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

/// One scored window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowScore {
    /// Index of its drive (a cluster of the bootstrap).
    pub drive: usize,
    /// Index of its nominal length.
    pub length: usize,
    /// Its start and end time on the drive (s).
    pub start_s: f64,
    pub end_s: f64,
    pub nees: f64,
    /// |error| (m).
    pub error_m: f64,
    /// Semi-major axis of the 95 % ellipse, reference noise included (m).
    pub radius95_m: f64,
}

/// Every window's score, in the order of `set.windows`.
pub fn window_scores(drives: &[Drive], set: &WindowSet, kind: ModelKind, noise: &NoiseSpec) -> Vec<WindowScore> {
    window_scores_with(drives, set, kind, noise, &CancelToken::never()).unwrap_or_default()
}

/// [`window_scores`], stopping soon after `token` is cancelled.
pub fn window_scores_with(
    drives: &[Drive],
    set: &WindowSet,
    kind: ModelKind,
    noise: &NoiseSpec,
    token: &CancelToken,
) -> Result<Vec<WindowScore>, Cancelled> {
    let moments = window_moments_with(drives, set, kind, noise, token)?;
    Ok(set
        .windows
        .iter()
        .zip(&moments)
        .map(|(w, m)| {
            let radius = Moments { var_x: m.var_x + w.reference_var, var_y: m.var_y + w.reference_var, ..*m }
                .ellipse(0.95)
                .semi_major;
            let t = &drives[w.drive].t;
            WindowScore {
                drive: w.drive,
                length: w.length,
                start_s: t[w.start],
                end_s: t[w.end],
                nees: nees(w.error, m, w.reference_var),
                error_m: w.error[0].hypot(w.error[1]),
                radius95_m: radius,
            }
        })
        .collect())
}

/// Summarise the windows of one length at the default [`LEVELS`].
pub fn length_report(length_s: f64, scores: &[WindowScore]) -> LengthReport {
    length_report_at(length_s, scores, &LEVELS)
}

/// The effective number of windows (module docs): per drive, its count times the time its
/// windows cover over the sum of their durations.
pub fn effective_windows(scores: &[WindowScore]) -> f64 {
    let mut by_drive: BTreeMap<usize, Vec<(f64, f64)>> = BTreeMap::new();
    for s in scores {
        by_drive.entry(s.drive).or_default().push((s.start_s, s.end_s));
    }
    by_drive
        .into_values()
        .map(|mut spans| {
            let total: f64 = spans.iter().map(|(a, b)| b - a).sum();
            spans.sort_by(|a, b| a.0.total_cmp(&b.0));
            let (mut covered, mut reach) = (0.0, f64::NEG_INFINITY);
            for (a, b) in &spans {
                let from = a.max(reach);
                if *b > from {
                    covered += b - from;
                }
                reach = reach.max(*b);
            }
            let n = spans.len() as f64;
            if total > 0.0 {
                n * covered / total
            } else {
                n
            }
        })
        .sum()
}

/// Summarise the windows of one length: coverage at each of `levels`, with binomial and
/// drive-cluster intervals, NEES statistics and the KS test (module docs).
pub fn length_report_at(length_s: f64, scores: &[WindowScore], levels: &[f64]) -> LengthReport {
    let n = scores.len();
    let nees: Vec<f64> = scores.iter().map(|s| s.nees).collect();
    // Per drive, in drive order: (windows, their NEES).
    let mut by_drive: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
    for s in scores {
        by_drive.entry(s.drive).or_default().push(s.nees);
    }
    let sizes: Vec<usize> = by_drive.values().map(Vec::len).collect();
    let effective = effective_windows(scores);
    // The honest bands and bounds at the effective count (at least one window when any).
    let n_eff = if n == 0 { 0 } else { (effective.round() as usize).clamp(1, n) };
    let coverage = levels
        .iter()
        .map(|&level| {
            let limit = chi2_2dof_quantile(level);
            let inside = nees.iter().filter(|&&x| x <= limit).count();
            let clusters: Vec<(f64, f64)> =
                by_drive.values().map(|v| (v.iter().filter(|&&x| x <= limit).count() as f64, v.len() as f64)).collect();
            Coverage {
                level,
                inside,
                fraction: if n == 0 { f64::NAN } else { inside as f64 / n as f64 },
                ci95: wilson_interval(inside, n),
                honest_band: binomial_band(level, n_eff),
                cluster_ci95: cluster_bootstrap_ratio(&clusters, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED).ci95,
            }
        })
        .collect();
    let nees_clusters: Vec<(f64, f64)> = by_drive.values().map(|v| (v.iter().sum(), v.len() as f64)).collect();
    let ks = ks_statistic(&nees, chi2_2_cdf);
    LengthReport {
        length_s,
        count: n,
        drives: by_drive.len(),
        effective_windows: effective,
        effective_drives: effective_clusters(&sizes),
        coverage,
        mean_nees: if n == 0 { f64::NAN } else { nees.iter().sum::<f64>() / n as f64 },
        mean_nees_cluster_ci95: cluster_bootstrap_ratio(&nees_clusters, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED).ci95,
        mean_nees_bounds: mean_nees_bounds(n_eff),
        median_nees: median(&nees),
        median_nees_bounds: median_nees_bounds(n_eff),
        median_error_m: median(&scores.iter().map(|s| s.error_m).collect::<Vec<_>>()),
        median_radius95_m: median(&scores.iter().map(|s| s.radius95_m).collect::<Vec<_>>()),
        ks_statistic: ks,
        ks_p: ks_p_value(ks, effective),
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
    evaluate_at_levels_with(drives, set, models, noise, &LEVELS, token)
}

/// [`evaluate_with`] counting the coverage at `levels` (each in (0, 1)) instead of [`LEVELS`].
pub fn evaluate_at_levels_with(
    drives: &[Drive],
    set: &WindowSet,
    models: &[ModelKind],
    noise: &NoiseSpec,
    levels: &[f64],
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
                let s: Vec<_> = scores.iter().filter(|s| s.length == li).copied().collect();
                length_report_at(l, &s, levels)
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
            .zip(set.skipped.iter().zip(&set.skipped_drives))
            .map(|(&length_s, (reasons, drives))| Skipped {
                length_s,
                reasons: reasons.clone(),
                drives: drives.clone(),
            })
            .collect(),
        references: drives
            .iter()
            .filter_map(|d| d.trajectory.reference.as_ref().map(|r| super::windows::FixGaps::of(r, &d.t)))
            .collect(),
    })
}

/// A percentage with its interval, `93.0 % (89–96)`; a dash for no windows.
pub fn percent_with_interval(fraction: f64, ci: [f64; 2]) -> String {
    if fraction.is_nan() {
        return "–".into();
    }
    format!("{:.1} % ({:.0}–{:.0})", 100.0 * fraction, 100.0 * ci[0], 100.0 * ci[1])
}

/// A p-value in a table: two significant digits, in exponent form when small.
pub fn p_value(p: f64) -> String {
    if p.is_nan() {
        "–".into()
    } else if p < 1e-3 {
        format!("{p:.1e}")
    } else {
        format!("{p:.3}")
    }
}

/// The report as a Markdown table: one row per model and window length, the coverage at each
/// level with its drive-cluster bootstrap interval.
pub fn markdown_table(report: &EvaluationReport) -> String {
    use std::fmt::Write as _;
    let levels: Vec<f64> = report
        .models
        .values()
        .flatten()
        .next()
        .map_or_else(|| LEVELS.to_vec(), |r| r.coverage.iter().map(|c| c.level).collect());
    let mut out = String::from("| model | window s | windows (effective) | drives (effective) |");
    for l in &levels {
        let _ = write!(out, " in {} % (cluster 95 % CI) |", 100.0 * l);
    }
    out.push_str(
        " mean NEES (cluster 95 % CI) | median NEES (honest 95 %) | KS p vs χ²₂ | median error m | median 95 % radius m |\n|---|---:|---:|---:|",
    );
    out.push_str(&"---:|".repeat(levels.len() + 5));
    out.push('\n');
    for (kind, rows) in &report.models {
        for r in rows {
            if r.count == 0 {
                // No window of this length: there is no fraction or NEES to show (not NaN %).
                let _ =
                    writeln!(out, "| {} | {} | 0 | 0 |{}", kind.name(), r.length_s, " – |".repeat(levels.len() + 5));
                continue;
            }
            let _ = write!(
                out,
                "| {} | {} | {} ({:.1}) | {} ({:.1}) |",
                kind.name(),
                r.length_s,
                r.count,
                r.effective_windows,
                r.drives,
                r.effective_drives
            );
            for c in &r.coverage {
                let _ = write!(out, " {} |", percent_with_interval(c.fraction, c.cluster_ci95));
            }
            let _ = writeln!(
                out,
                " {:.2} ({:.2}–{:.2}) | {:.2} ({:.2}–{:.2}) | {} | {:.2} | {:.2} |",
                r.mean_nees,
                r.mean_nees_cluster_ci95[0],
                r.mean_nees_cluster_ci95[1],
                r.median_nees,
                r.median_nees_bounds[0],
                r.median_nees_bounds[1],
                p_value(r.ks_p),
                r.median_error_m,
                r.median_radius95_m
            );
        }
    }
    let _ = writeln!(out, "\n{}", skipped_sentence(&report.skipped));
    out
}

/// "Skipped windows — 10 s: 3 no GPS fix (from 2 drives); …", or that none was skipped.
pub fn skipped_sentence(skipped: &[Skipped]) -> String {
    let parts: Vec<String> = skipped
        .iter()
        .filter(|s| !s.reasons.is_empty())
        .map(|s| {
            let reasons: Vec<String> = s
                .reasons
                .iter()
                .map(|(r, n)| {
                    let drives = s.drives.get(r).copied().unwrap_or(0);
                    format!("{n} {} (from {drives} drive{})", skip_name(*r), if drives == 1 { "" } else { "s" })
                })
                .collect();
            format!("{} s: {}", s.length_s, reasons.join(", "))
        })
        .collect();
    if parts.is_empty() {
        "Skipped windows: none.".into()
    } else {
        format!("Skipped windows — {}.", parts.join("; "))
    }
}

pub fn skip_name(r: SkipReason) -> &'static str {
    match r {
        SkipReason::ReferenceAccuracy => "reference accuracy above the threshold",
        SkipReason::NoFix => "no GPS fix",
        SkipReason::StandingStill => "standing still",
    }
}
