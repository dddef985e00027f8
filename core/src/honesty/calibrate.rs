//! Noise calibration: maximum likelihood over outage windows.
//!
//! Each kept window's end error `e_w` (dead-reckoned minus reference) is modelled as
//! `N(μ_w(θ), Σ_w(θ) + R_w)`: the exact model's mean and covariance over the window's measured
//! steps under the noise θ, plus the reference noise of both ends (from the file, or a fitted
//! reference sd where the file has none). The fit maximises `Σ_w ln N(e_w; μ_w, Σ_w + R_w)` over
//! the log of each fitted term (so every term stays positive and the scale of the steps does
//! not matter) with Nelder–Mead.
//!
//! **Intervals.** Windows of different lengths overlap, and all windows of one drive share its
//! systematic errors, so the windows are not independent and the inverse Hessian would be too
//! narrow. The intervals are cluster-robust (sandwich) Wald intervals in log-parameters:
//! `V = H⁻¹ (Σ_g s_g s_gᵀ) H⁻¹ · G/(G − 1)` with `s_g` the score of cluster g, H the Hessian of
//! the total log-likelihood, both by central differences. Clusters are the drives when there are
//! at least [`MIN_DRIVE_CLUSTERS`]; otherwise blocks of twice the longest window within a drive
//! (few clusters make a sandwich noisy), and no variance is taken below the inverse-information
//! one. The interval `exp(ln θ̂ ± 1.96 √V)` is reported.

use std::collections::BTreeMap;

use serde::Serialize;

use super::corrections::{corrected, estimate as estimate_corrections, Corrections};
use super::evaluate::window_moments_with;
use super::stats::Z95;
use super::windows::{cut_windows_with, model_pass_work_units, pass_work_units, Drive, WindowOptions, WindowSet};
use super::{HonestyError, RunError};
use crate::cancel::CancelToken;
use crate::model::{ModelKind, Moments};
use crate::predict::NoiseSpec;

/// Below this many drives the intervals cluster by time blocks instead of drives.
pub const MIN_DRIVE_CLUSTERS: usize = 10;

/// The reference sd term's name (not a field of the noise: it belongs to the reference).
pub const REFERENCE_SD: &str = "reference_sd";

/// Lower and upper bounds of every fitted term (in its own unit): a term driven to the lower
/// bound is not seen in the data.
const BOUNDS: (f64, f64) = (1e-9, 10.0);

/// The noise terms that can be fitted, with how to read and write them.
#[allow(clippy::type_complexity)] // a static table of (name, getter, setter)
pub fn fittable() -> &'static [(&'static str, fn(&NoiseSpec) -> f64, fn(&mut NoiseSpec, f64))] {
    &[
        ("sigma_v", |n| n.sigma_v, |n, v| n.sigma_v = v),
        ("sigma_theta", |n| n.sigma_theta, |n, v| n.sigma_theta = v),
        ("sigma_beta", |n| n.sigma_beta, |n, v| n.sigma_beta = v),
        ("speed_noise_density", |n| n.speed_noise_density, |n, v| n.speed_noise_density = v),
        ("yaw_rate_noise_density", |n| n.yaw_rate_noise_density, |n, v| n.yaw_rate_noise_density = v),
        ("sigma_v_per_m", |n| n.sigma_v_per_m, |n, v| n.sigma_v_per_m = v),
        ("speed_scale_sd", |n| n.speed_scale_sd, |n, v| n.speed_scale_sd = v),
        ("yaw_rate_bias_sd", |n| n.yaw_rate_bias_sd, |n, v| n.yaw_rate_bias_sd = v),
    ]
}

/// The default terms to fit: the per-step white noise. Adding the systematic terms
/// ([`systematic_fit`]) is what the issue asked for, but on the KITTI drives held out by
/// recording day it makes the model pessimistic (median NEES 0.49 at 30 s and 0.27 at 60 s,
/// below an honest model's band) while the systematic sds are mostly driven to zero: both
/// fits are in `docs/accuracy.md`, which is why white noise stays the default.
pub fn default_fit() -> Vec<String> {
    ["sigma_v", "sigma_theta", "sigma_beta"].map(String::from).to_vec()
}

/// White noise in sensor units (densities, so a fit at one rate holds at another), the slip,
/// and the two systematic terms (docs/math.md §7): `fit` for drives whose odometry has a scale
/// error or a gyro bias that varies from run to run.
pub fn systematic_fit() -> Vec<String> {
    ["speed_noise_density", "yaw_rate_noise_density", "sigma_beta", "speed_scale_sd", "yaw_rate_bias_sd"]
        .map(String::from)
        .to_vec()
}

/// What to fit and on which windows.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationOptions {
    /// Terms to fit; the reference sd is added automatically when a drive's file has none.
    pub fit: Vec<String>,
    pub windows: WindowOptions,
    /// Values of the terms not fitted, and the starting point of the fitted ones.
    pub start: NoiseSpec,
    /// Starting reference sd (m) for drives without one.
    pub start_reference_sd_m: f64,
    /// Estimate each drive's speed scale and yaw-rate bias from its reference first and fit the
    /// noise on the corrected steps (`corrections`, docs/math.md §7.7).
    pub estimate_corrections: bool,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            fit: default_fit(),
            windows: WindowOptions { lengths_s: vec![5.0, 10.0, 30.0, 60.0], ..Default::default() },
            start: NoiseSpec::default(),
            start_reference_sd_m: 0.05,
            estimate_corrections: false,
        }
    }
}

/// One fitted term.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Estimate {
    pub value: f64,
    /// 95 % interval (cluster-robust, see the module docs).
    pub ci95: [f64; 2],
}

/// The calibration's result; `noise` is accepted as it is by predictions, jobs and the stream.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationResult {
    pub noise: NoiseSpec,
    pub estimates: BTreeMap<String, Estimate>,
    /// Deterministic corrections estimated per trajectory (by drive name): `speed_scale` and
    /// `yaw_rate_bias`, to put in that trajectory's `noise` when predicting for it. Empty unless
    /// asked for.
    pub corrections: BTreeMap<String, BTreeMap<String, f64>>,
    /// Windows used.
    pub windows: usize,
    pub log_likelihood: f64,
    /// Clusters behind the intervals, and what they are (`drive` or `block`).
    pub clusters: usize,
    pub cluster_kind: &'static str,
    /// Likelihood evaluations spent.
    pub evaluations: usize,
}

/// The fit's problem: windows, which terms, how to set them.
struct Problem<'a> {
    drives: &'a [Drive],
    set: WindowSet,
    base: NoiseSpec,
    /// Indices into [`fittable`] of the fitted noise terms.
    terms: Vec<usize>,
    /// Whether the last parameter is the reference sd.
    fit_reference: bool,
    evaluations: std::cell::Cell<usize>,
    token: &'a CancelToken,
}

impl Problem<'_> {
    fn noise_at(&self, x: &[f64]) -> (NoiseSpec, f64) {
        let mut noise = self.base;
        for (k, &ti) in self.terms.iter().enumerate() {
            (fittable()[ti].2)(&mut noise, x[k].exp());
        }
        let reference_sd = if self.fit_reference { x[self.terms.len()].exp() } else { 0.0 };
        (noise, reference_sd)
    }

    /// Log-likelihood of every window at log-parameters `x`. Once the token is cancelled,
    /// every window is −∞ at once: the optimiser then runs out its few remaining (free)
    /// evaluations and the caller sees the token.
    fn window_ll(&self, x: &[f64]) -> Vec<f64> {
        self.evaluations.set(self.evaluations.get() + 1);
        let (noise, reference_sd) = self.noise_at(x);
        let Ok(moments) = window_moments_with(self.drives, &self.set, ModelKind::Exact, &noise, self.token) else {
            return vec![f64::NEG_INFINITY; self.set.windows.len()];
        };
        self.set
            .windows
            .iter()
            .zip(&moments)
            .map(|(w, m)| {
                let r = if w.reference_sd_known { w.reference_var } else { 2.0 * reference_sd * reference_sd };
                gaussian_ll(w.error, m, r)
            })
            .collect()
    }

    fn total(&self, x: &[f64]) -> f64 {
        let s: f64 = self.window_ll(x).iter().sum();
        if s.is_finite() {
            s
        } else {
            f64::NEG_INFINITY
        }
    }
}

/// `ln N(e; μ, Σ + r·I)` in two dimensions.
fn gaussian_ll(e: [f64; 2], m: &Moments, r: f64) -> f64 {
    let (dx, dy) = (e[0] - m.mean_x, e[1] - m.mean_y);
    let (a, c, b) = (m.var_x + r, m.var_y + r, m.cov_xy.unwrap_or(0.0));
    let det = a * c - b * b;
    if !(det > 0.0) {
        return f64::NEG_INFINITY;
    }
    let q = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det;
    -0.5 * q - 0.5 * det.ln() - std::f64::consts::LN_2 - 0.5 * std::f64::consts::PI.ln() * 2.0
}

/// Nelder–Mead minimisation of `f` from `x0` with initial steps `step` (standard coefficients
/// 1, 2, ½, ½), until the simplex's values agree within `ftol` or `max_evals` is spent.
pub fn nelder_mead(f: &dyn Fn(&[f64]) -> f64, x0: &[f64], step: f64, ftol: f64, max_evals: usize) -> (Vec<f64>, f64) {
    let p = x0.len();
    let mut simplex: Vec<(Vec<f64>, f64)> = Vec::with_capacity(p + 1);
    simplex.push((x0.to_vec(), f(x0)));
    for i in 0..p {
        let mut x = x0.to_vec();
        x[i] += step;
        let fx = f(&x);
        simplex.push((x, fx));
    }
    let mut evals = p + 1;
    while evals < max_evals {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (best, worst) = (simplex[0].1, simplex[p].1);
        if (worst - best).abs() <= ftol && worst.is_finite() {
            break;
        }
        let centroid: Vec<f64> = (0..p).map(|j| simplex[..p].iter().map(|s| s.0[j]).sum::<f64>() / p as f64).collect();
        let along =
            |t: f64| -> Vec<f64> { (0..p).map(|j| centroid[j] + t * (simplex[p].0[j] - centroid[j])).collect() };
        let xr = along(-1.0);
        let fr = f(&xr);
        evals += 1;
        if fr < simplex[0].1 {
            let xe = along(-2.0);
            let fe = f(&xe);
            evals += 1;
            simplex[p] = if fe < fr { (xe, fe) } else { (xr, fr) };
        } else if fr < simplex[p - 1].1 {
            simplex[p] = (xr, fr);
        } else {
            let (xc, fc) = if fr < simplex[p].1 {
                let x = along(-0.5);
                let fx = f(&x);
                (x, fx)
            } else {
                let x = along(0.5);
                let fx = f(&x);
                (x, fx)
            };
            evals += 1;
            if fc < simplex[p].1.min(fr) {
                simplex[p] = (xc, fc);
            } else {
                let x_best = simplex[0].0.clone();
                for s in simplex.iter_mut().skip(1) {
                    for (sj, &bj) in s.0.iter_mut().zip(&x_best) {
                        *sj = bj + 0.5 * (*sj - bj);
                    }
                    s.1 = f(&s.0);
                    evals += 1;
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    simplex.swap_remove(0)
}

/// Most likelihood evaluations of each Nelder–Mead run, per fitted term.
const EVALS_PER_TERM: usize = 300;

/// Most likelihood evaluations [`calibrate`] spends fitting `terms` terms (the reference sd
/// counted when the drives may need it): three Nelder–Mead runs (each may pass its budget by a
/// shrink, `terms + 1`, and starts with a simplex of `terms + 1`), then the covariance (two per
/// term for the scores, one at the optimum and four per pair for the Hessian).
pub fn max_evaluations(terms: usize) -> u64 {
    let p = terms as u64;
    3 * (EVALS_PER_TERM as u64 * p + 2 * (p + 1)) + 2 * p + 1 + 4 * p * p
}

/// Model steps [`calibrate`] may take on `drives`: the cut ([`pass_work_units`]) and one model
/// pass over the windows ([`model_pass_work_units`]) per likelihood evaluation, at most
/// [`max_evaluations`]. An upper estimate, made before any work: Nelder–Mead usually converges
/// well before its budget. The reference sd is counted as fitted (it is unless every drive
/// gives its own).
pub fn calibration_work_units(drives: &[Drive], options: &CalibrationOptions) -> u64 {
    let per_evaluation = model_pass_work_units(drives, &options.windows);
    per_evaluation
        .saturating_mul(max_evaluations(options.fit.len() + 1))
        .saturating_add(pass_work_units(drives, &options.windows))
}

/// Fit the noise on the drives' windows.
pub fn calibrate(drives: &[Drive], options: &CalibrationOptions) -> Result<CalibrationResult, HonestyError> {
    calibrate_with(drives, options, &CancelToken::never()).map_err(RunError::into_invalid)
}

/// [`calibrate`], stopping with [`RunError::Cancelled`] soon after `token` is cancelled (it is
/// looked at every few thousand model steps).
pub fn calibrate_with(
    drives: &[Drive],
    options: &CalibrationOptions,
    token: &CancelToken,
) -> Result<CalibrationResult, RunError> {
    options.start.validate().map_err(|e| HonestyError::new(format!("/noise{}", e.pointer), e.message))?;
    let mut terms = Vec::new();
    for (i, name) in options.fit.iter().enumerate() {
        let Some(ti) = fittable().iter().position(|(n, ..)| n == name) else {
            let names: Vec<_> = fittable().iter().map(|t| t.0).collect();
            return Err(HonestyError::new(
                format!("/fit/{i}"),
                format!("unknown term {name:?}; fittable: {}", names.join(", ")),
            )
            .into());
        };
        if terms.contains(&ti) {
            return Err(HonestyError::new(format!("/fit/{i}"), format!("{name} is listed twice")).into());
        }
        terms.push(ti);
    }
    // The corrected drives replace the given ones for the whole fit.
    let corrected_drives: Vec<Drive>;
    let mut corrections = BTreeMap::new();
    let drives = if options.estimate_corrections {
        let estimated: Vec<Corrections> = drives.iter().map(estimate_corrections).collect();
        for (d, c) in drives.iter().zip(&estimated) {
            let terms = BTreeMap::from([
                ("speed_scale".to_string(), c.speed_scale),
                ("yaw_rate_bias".to_string(), c.yaw_rate_bias),
            ]);
            corrections.insert(d.name.clone(), terms);
        }
        corrected_drives = drives.iter().zip(&estimated).map(|(d, c)| corrected(d, c)).collect();
        &corrected_drives[..]
    } else {
        drives
    };
    token.check()?;
    let set = cut_windows_with(drives, &options.windows, token)?;
    if set.windows.is_empty() {
        return Err(RunError::Invalid(HonestyError::new(
            "/trajectories",
            "no window was kept: the drives are too short for the window lengths, stand still, or their reference is too inaccurate",
        )));
    }
    let fit_reference = set.windows.iter().any(|w| !w.reference_sd_known);
    let problem = Problem { drives, set, base: options.start, terms, fit_reference, evaluations: 0.into(), token };

    let (lo, hi) = (BOUNDS.0.ln(), BOUNDS.1.ln());
    let mut x0: Vec<f64> = problem.terms.iter().map(|&ti| (fittable()[ti].1)(&options.start).max(1e-6).ln()).collect();
    if fit_reference {
        x0.push(options.start_reference_sd_m.max(1e-6).ln());
    }
    let p = x0.len();
    // Outside the bounds the objective is flat at the bound's value plus a penalty, so the
    // simplex comes back; the clamp keeps exp() finite.
    let objective = |x: &[f64]| -> f64 {
        let clamped: Vec<f64> = x.iter().map(|v| v.clamp(lo, hi)).collect();
        let penalty: f64 = x.iter().zip(&clamped).map(|(a, b)| (a - b).powi(2)).sum();
        -problem.total(&clamped) + 1e3 * penalty
    };
    let (x_hat, ll_neg) = if p == 0 {
        (Vec::new(), objective(&[]))
    } else {
        // Two restarts from the previous optimum: Nelder–Mead can stall on a ridge.
        let (mut x, mut fx) = nelder_mead(&objective, &x0, 1.0, 1e-7, EVALS_PER_TERM * p);
        for _ in 0..2 {
            token.check()?;
            let (x2, f2) = nelder_mead(&objective, &x, 0.3, 1e-9, EVALS_PER_TERM * p);
            let improved = fx - f2 > 1e-6;
            (x, fx) = (x2, f2);
            if !improved {
                break;
            }
        }
        (x.iter().map(|v| v.clamp(lo, hi)).collect(), fx)
    };

    token.check()?;
    let (clusters, cluster_kind) = cluster_ids(&problem);
    let covariance = if p > 0 { robust_covariance(&problem, &x_hat, &clusters) } else { Vec::new() };
    // A result computed from −∞ likelihoods is no result.
    token.check()?;
    // The reference's sd is reported with the estimates below (from `x_hat`), not from here.
    let (noise, _) = problem.noise_at(&x_hat);
    let mut estimates = BTreeMap::new();
    let names: Vec<String> = problem
        .terms
        .iter()
        .map(|&ti| fittable()[ti].0.to_string())
        .chain(fit_reference.then(|| REFERENCE_SD.to_string()))
        .collect();
    for (k, name) in names.into_iter().enumerate() {
        let value = x_hat[k].exp();
        let sd = covariance.get(k).map_or(f64::NAN, |row| row[k].max(0.0).sqrt());
        // An interval reaching past the fit's range is cut there (0 below): the windows do not
        // bound the term on that side. (JSON has no infinity either.)
        let ci95 = if sd.is_finite() {
            let lo = (x_hat[k] - Z95 * sd).exp();
            [if lo <= BOUNDS.0 { 0.0 } else { lo }, (x_hat[k] + Z95 * sd).exp().min(BOUNDS.1)]
        } else {
            [0.0, BOUNDS.1]
        };
        estimates.insert(name, Estimate { value, ci95 });
    }
    let n_clusters = clusters.iter().copied().max().map_or(0, |m| m + 1);
    Ok(CalibrationResult {
        noise,
        estimates,
        corrections,
        windows: problem.set.windows.len(),
        log_likelihood: -ll_neg,
        clusters: n_clusters,
        cluster_kind,
        evaluations: problem.evaluations.get(),
    })
}

/// The cluster of every window (module docs).
fn cluster_ids(problem: &Problem) -> (Vec<usize>, &'static str) {
    let windows = &problem.set.windows;
    let drives_used: std::collections::BTreeSet<usize> = windows.iter().map(|w| w.drive).collect();
    if drives_used.len() >= MIN_DRIVE_CLUSTERS {
        let index: BTreeMap<usize, usize> = drives_used.iter().enumerate().map(|(i, &d)| (d, i)).collect();
        return (windows.iter().map(|w| index[&w.drive]).collect(), "drive");
    }
    let block = 2.0 * problem.set.lengths_s.iter().cloned().fold(0.0, f64::max);
    let mut index = BTreeMap::new();
    let ids = windows
        .iter()
        .map(|w| {
            let key = (w.drive, (problem.drives[w.drive].t[w.start] / block).floor() as i64);
            let next = index.len();
            *index.entry(key).or_insert(next)
        })
        .collect();
    (ids, "block")
}

/// The sandwich covariance of the log-parameters (module docs).
fn robust_covariance(problem: &Problem, x: &[f64], clusters: &[usize]) -> Vec<Vec<f64>> {
    let p = x.len();
    let g = clusters.iter().copied().max().map_or(0, |m| m + 1);
    let h = 1e-3;
    let shifted = |k: usize, d: f64| -> Vec<f64> {
        let mut y = x.to_vec();
        y[k] += d;
        y
    };
    // Scores per cluster by central differences.
    let mut scores = vec![vec![0.0; p]; g];
    #[allow(clippy::needless_range_loop)] // k is the parameter, a column of `scores`
    for k in 0..p {
        let plus = problem.window_ll(&shifted(k, h));
        let minus = problem.window_ll(&shifted(k, -h));
        for (w, &c) in clusters.iter().enumerate() {
            scores[c][k] += (plus[w] - minus[w]) / (2.0 * h);
        }
    }
    // Hessian of the total, central differences with a larger step (curvature, not slope).
    let hh = 1e-2;
    let f = |y: &[f64]| problem.window_ll(y).iter().sum::<f64>();
    let f0 = f(x);
    let mut hess = vec![vec![0.0; p]; p];
    for i in 0..p {
        for j in i..p {
            let v = if i == j {
                (f(&shifted(i, hh)) - 2.0 * f0 + f(&shifted(i, -hh))) / (hh * hh)
            } else {
                let at = |a: f64, b: f64| {
                    let mut y = x.to_vec();
                    y[i] += a;
                    y[j] += b;
                    f(&y)
                };
                (at(hh, hh) - at(hh, -hh) - at(-hh, hh) + at(-hh, -hh)) / (4.0 * hh * hh)
            };
            hess[i][j] = v;
            hess[j][i] = v;
        }
    }
    let neg_h = nalgebra::DMatrix::from_fn(p, p, |i, j| -hess[i][j]);
    let Some(bread) = neg_h.clone().try_inverse() else {
        return vec![vec![f64::NAN; p]; p];
    };
    let mut meat = nalgebra::DMatrix::zeros(p, p);
    for s in &scores {
        let v = nalgebra::DVector::from_column_slice(s);
        meat += &v * v.transpose();
    }
    let correction = if g > 1 { g as f64 / (g as f64 - 1.0) } else { f64::NAN };
    let mut v = &bread * meat * &bread * correction;
    // A sandwich from few clusters can be far too narrow (its meat has rank ≤ G − 1), most of
    // all for a term the data hardly see. No interval is allowed narrower than the one that
    // treats the windows as independent (the inverse information).
    for i in 0..p {
        v[(i, i)] = v[(i, i)].max(bread[(i, i)]);
    }
    (0..p).map(|i| (0..p).map(|j| v[(i, j)]).collect()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nelder_mead_finds_a_quadratic_minimum() {
        let f = |x: &[f64]| (x[0] - 1.0).powi(2) + 10.0 * (x[1] + 2.0).powi(2) + 0.5 * x[0] * x[1];
        let (x, _) = nelder_mead(&f, &[0.0, 0.0], 1.0, 1e-14, 5000);
        // ∇ = 0: 2(x−1) + 0.5y = 0, 20(y+2) + 0.5x = 0.
        let det = 2.0 * 20.0 - 0.25;
        let (bx, by) = (2.0, -40.0);
        let (ex, ey) = ((bx * 20.0 - 0.5 * by) / det, (2.0 * by - 0.5 * bx) / det);
        assert!((x[0] - ex).abs() < 1e-4 && (x[1] - ey).abs() < 1e-4, "{x:?} vs {ex} {ey}");
    }
}
