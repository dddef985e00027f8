//! GPS outages in a recording: found, dead-reckoned across, and scored at re-acquisition.
//!
//! An outage is a run of reference points without a usable fix ([`ReferenceTrack::has_fix`]),
//! bounded by the last fix before it (point `b`) and the first fix after it (point `a`); a run
//! whose `t_a − t_b` is shorter than `min_s` is a short gap, counted, not reported. A request
//! may add synthetic outages to a recording that has none: every point strictly inside a masked
//! span is taken as no fix, and an outage that contains a masked point is marked `synthetic`
//! (and reported whatever its length: it was asked for).
//!
//! Across each outage the drive's own steps `b..a` are dead-reckoned from the reference pose at
//! `b` (as an outage window is, [`super::windows`]), and each model's error moments over the
//! same steps are computed by the code that scores the windows ([`super::evaluate`]). At `a`
//! the actual error `e = dead-reckoned − fix` is scored by its NEES against the model's
//! covariance plus the two fixes' own (`(sd_b² + sd_a²)·I`), and is inside the `confidence`
//! ellipse when the NEES is at most the χ²₂ quantile. The summary counts, per model, the scored
//! outages inside, with the exact (Clopper–Pearson) 95 % interval of the true coverage: outages
//! are few, so no normal approximation.
//!
//! An outage without a fix before it (the recording starts in it) cannot be dead-reckoned, and
//! one without a fix after it (the recording ends in it) cannot be scored: both are reported,
//! unscored, with the reason.

use std::collections::BTreeMap;

use serde::Serialize;

use super::evaluate::{nees_with_covariance, window_moments_with};
use super::stats::clopper_pearson;
pub use super::windows::FixGaps;
use super::windows::{dead_reckon_window, Drive, Window, WindowSet};
use super::{HonestyError, RunError};
use crate::cancel::CancelToken;
use crate::model::{chi2_2dof_quantile, ModelKind, Moments};
use crate::predict::NoiseSpec;

/// Default shortest real outage reported (s).
pub const DEFAULT_MIN_S: f64 = 5.0;

/// Points this close (s) to a mask's boundary count as on it, outside the mask: times made by
/// summing steps (`0.1·i`) miss a round boundary by an ulp or so.
const BOUNDARY_S: f64 = 1e-9;

/// One synthetic outage: no fix strictly between `start_s` and `start_s + duration_s` (s from the
/// recording's first point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskSpan {
    pub start_s: f64,
    pub duration_s: f64,
}

/// The synthetic outages of a request.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum SyntheticOutages {
    /// Only the recording's own outages.
    #[default]
    None,
    /// The spans listed.
    Mask(Vec<MaskSpan>),
    /// One of `duration_s` starting every `every_s`, from the first point, while it fits.
    Every { every_s: f64, duration_s: f64 },
}

/// How outages are found and scored.
#[derive(Debug, Clone, PartialEq)]
pub struct OutageOptions {
    /// The shortest real outage reported (s).
    pub min_s: f64,
    /// The ellipse level an error is checked against.
    pub confidence: f64,
    /// sd of each reference coordinate (m) for drives whose file gives none.
    pub reference_sd_m: f64,
    pub synthetic: SyntheticOutages,
}

impl Default for OutageOptions {
    fn default() -> Self {
        Self { min_s: DEFAULT_MIN_S, confidence: 0.95, reference_sd_m: 0.0, synthetic: SyntheticOutages::None }
    }
}

impl OutageOptions {
    /// Check the numbers, and the synthetic outages against each drive's duration; errors name
    /// the field (a pointer relative to the request).
    pub fn validate(&self, drives: &[Drive]) -> Result<(), HonestyError> {
        if !(self.min_s.is_finite() && self.min_s >= 0.0) {
            return Err(HonestyError::new("/min_s", "must be a finite, non-negative number of seconds"));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(HonestyError::new("/confidence", "must be inside (0, 1)"));
        }
        if !(self.reference_sd_m.is_finite() && self.reference_sd_m >= 0.0) {
            return Err(HonestyError::new("/reference_sd_m", "must be a finite, non-negative number"));
        }
        let shortest = drives.iter().map(duration).fold(f64::INFINITY, f64::min);
        let positive = |v: f64| v.is_finite() && v > 0.0;
        match &self.synthetic {
            SyntheticOutages::None => {}
            SyntheticOutages::Mask(spans) => {
                for (i, span) in spans.iter().enumerate() {
                    if !(span.start_s.is_finite() && span.start_s >= 0.0) {
                        return Err(HonestyError::new(
                            format!("/mask/{i}/start_s"),
                            "must be a finite, non-negative number of seconds from the recording's start",
                        ));
                    }
                    if !positive(span.duration_s) {
                        return Err(HonestyError::new(
                            format!("/mask/{i}/duration_s"),
                            "must be a positive number of seconds",
                        ));
                    }
                    if span.start_s + span.duration_s > shortest + BOUNDARY_S {
                        return Err(HonestyError::new(
                            format!("/mask/{i}"),
                            format!(
                                "ends at {} s, outside the recording ({} s long): an outage needs a fix after it",
                                span.start_s + span.duration_s,
                                shortest
                            ),
                        ));
                    }
                }
            }
            SyntheticOutages::Every { every_s, duration_s } => {
                if !positive(*every_s) {
                    return Err(HonestyError::new("/every_s", "must be a positive number of seconds"));
                }
                if !positive(*duration_s) {
                    return Err(HonestyError::new("/duration_s", "must be a positive number of seconds"));
                }
                if duration_s > every_s {
                    return Err(HonestyError::new("/duration_s", "must be at most every_s: outages would overlap"));
                }
                if *duration_s > shortest + BOUNDARY_S {
                    return Err(HonestyError::new(
                        "/duration_s",
                        format!("is longer than the recording ({shortest} s): an outage needs a fix after it"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The masked spans on a drive of `duration_s`, as (start, end) in seconds from its start.
    fn spans(&self, duration_s: f64) -> Vec<(f64, f64)> {
        match &self.synthetic {
            SyntheticOutages::None => Vec::new(),
            SyntheticOutages::Mask(spans) => spans.iter().map(|s| (s.start_s, s.start_s + s.duration_s)).collect(),
            SyntheticOutages::Every { every_s, duration_s: d } => (0..)
                .map(|k| k as f64 * every_s)
                .take_while(|start| start + d <= duration_s + BOUNDARY_S)
                .map(|start| (start, start + d))
                .collect(),
        }
    }
}

fn duration(drive: &Drive) -> f64 {
    drive.t.last().copied().unwrap_or(0.0) - drive.t.first().copied().unwrap_or(0.0)
}

/// Why an outage has no score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Unscored {
    /// The recording starts in the outage: no fix to dead-reckon from.
    NoFixBefore,
    /// The recording ends in the outage: no fix to score against.
    NotReacquired,
}

/// A position (m, in the reference's local frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Position {
    pub x_m: f64,
    pub y_m: f64,
}

/// One model's prediction at re-acquisition and its score.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct OutageScore {
    /// The predicted position: the dead-reckoned one minus the model's mean error.
    pub predicted: Position,
    /// The error moments (dead-reckoned minus true) over the outage's steps, without the fixes'
    /// own noise.
    pub moments: Moments,
    /// `(e − μ)ᵀ (Σ + R)⁻¹ (e − μ)`, `R` the two fixes' covariance.
    pub nees: f64,
    /// Whether the error is inside the `confidence` ellipse (NEES at most its χ²₂ quantile).
    pub inside: bool,
    /// Semi-major axis of that ellipse, fixes' noise included (m).
    pub radius_m: f64,
}

/// One outage.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Outage {
    /// Index of the trajectory in the request.
    pub trajectory: usize,
    /// Whether the request's mask made (part of) it.
    pub synthetic: bool,
    /// Time of the last fix before it (s from the recording's start); of its first point when
    /// there is none.
    pub start_s: f64,
    /// Time of the first fix after it; of the recording's last point when there is none.
    pub end_s: f64,
    pub duration_s: f64,
    /// The reference points of `start_s` and `end_s` (the outage runs steps `start_step..end_step`).
    pub start_step: usize,
    pub end_step: usize,
    /// Points without a fix inside it.
    pub no_fix_points: usize,
    /// Path length Σ|v| of its steps (m).
    pub distance_m: f64,
    /// Why it has no score, when it has none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unscored: Option<Unscored>,
    /// The dead-reckoned position at re-acquisition, from the fix before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dead_reckoned: Option<Position>,
    /// The first fix after it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fix: Option<Position>,
    /// Dead-reckoned minus fix (m).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<Position>,
    /// Its length (m).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_m: Option<f64>,
    /// sd of each coordinate of the fixes at both ends, `sqrt(sd_b² + sd_a²)` (m).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fix_sd_m: Option<f64>,
    /// Per model: its prediction and score (scored outages only).
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub models: BTreeMap<ModelKind, OutageScore>,
}

/// One model over the scored outages.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelCoverage {
    /// Scored outages.
    pub count: usize,
    /// Those inside the `confidence` ellipse.
    pub inside: usize,
    /// `inside / count` (null without outages).
    pub coverage: Option<f64>,
    /// Exact (Clopper–Pearson) 95 % interval of the true coverage.
    pub coverage_ci95: [f64; 2],
    /// Whether `confidence` is inside that interval (null without outages).
    pub consistent: Option<bool>,
    /// Mean NEES (2 for an honest model; null without outages).
    pub mean_nees: Option<f64>,
}

/// The summary over all outages.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct OutageSummary {
    /// Outages reported.
    pub outages: usize,
    /// Of which synthetic.
    pub synthetic: usize,
    /// Of which scored (a fix before and after).
    pub scored: usize,
    /// Real gaps shorter than `min_s`, not reported.
    pub short_gaps: usize,
    /// The ellipse level checked.
    pub confidence: f64,
    /// Per model.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub models: BTreeMap<ModelKind, ModelCoverage>,
}

/// The whole answer.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct OutageReport {
    /// Per trajectory, its reference's own gaps.
    pub references: Vec<FixGaps>,
    pub outages: Vec<Outage>,
    pub summary: OutageSummary,
}

/// An outage found, before scoring: points `before..=after` (the fixes around it; `before` is
/// the first point when the recording starts in it, `after` the last when it ends in it).
struct Found {
    drive: usize,
    before: usize,
    after: usize,
    fix_before: bool,
    fix_after: bool,
    synthetic: bool,
    no_fix_points: usize,
}

/// The outages of each drive, and the count of short real gaps.
fn find(drives: &[Drive], options: &OutageOptions) -> (Vec<Found>, usize) {
    let (mut found, mut short) = (Vec::new(), 0);
    for (d, drive) in drives.iter().enumerate() {
        let Some(reference) = drive.trajectory.reference.as_ref() else { continue };
        let t = &drive.t;
        let t0 = t[0];
        let spans = options.spans(duration(drive));
        let masked = |i: usize| {
            let s = t[i] - t0;
            spans.iter().any(|&(a, b)| s > a + BOUNDARY_S && s < b - BOUNDARY_S)
        };
        let n = t.len();
        let mut i = 0;
        while i < n {
            let usable = |i: usize| reference.has_fix(i) && !masked(i);
            if usable(i) {
                i += 1;
                continue;
            }
            let first = i;
            let mut synthetic = false;
            while i < n && !usable(i) {
                synthetic |= masked(i);
                i += 1;
            }
            let last = i - 1;
            let (fix_before, fix_after) = (first > 0, last + 1 < n);
            let before = if fix_before { first - 1 } else { first };
            let after = if fix_after { last + 1 } else { last };
            if !synthetic && t[after] - t[before] < options.min_s {
                short += 1;
                continue;
            }
            found.push(Found {
                drive: d,
                before,
                after,
                fix_before,
                fix_after,
                synthetic,
                no_fix_points: last + 1 - first,
            });
        }
    }
    (found, short)
}

/// Model steps [`outages_with`] takes: each outage's steps, once for the dead reckoning and once
/// per model (an upper bound: found outages are at most the drive).
pub fn outage_work_units(drives: &[Drive], models: usize) -> u64 {
    drives.iter().map(|d| d.trajectory.len() as u64).fold(0, u64::saturating_add).saturating_mul(models as u64 + 1)
}

/// Find, dead-reckon and score the outages of `drives` (module docs).
pub fn outages(
    drives: &[Drive],
    options: &OutageOptions,
    models: &[ModelKind],
    noise: &NoiseSpec,
) -> Result<OutageReport, HonestyError> {
    outages_with(drives, options, models, noise, &CancelToken::never()).map_err(RunError::into_invalid)
}

/// [`outages`], stopping with [`RunError::Cancelled`] soon after `token` is cancelled.
pub fn outages_with(
    drives: &[Drive],
    options: &OutageOptions,
    models: &[ModelKind],
    noise: &NoiseSpec,
    token: &CancelToken,
) -> Result<OutageReport, RunError> {
    options.validate(drives)?;
    let (found, short_gaps) = find(drives, options);
    // The scored outages as windows, so the windows' own code gives their moments.
    let scored: Vec<&Found> = found.iter().filter(|f| f.fix_before && f.fix_after).collect();
    let longest = scored.iter().map(|f| drives[f.drive].t[f.after] - drives[f.drive].t[f.before]).fold(0.0, f64::max);
    let mut windows = Vec::with_capacity(scored.len());
    for f in &scored {
        let drive = &drives[f.drive];
        let reference = drive.trajectory.reference.as_ref().expect("found on a reference");
        let dr = dead_reckon_window(&drive.trajectory, f.before, f.after);
        let var = |i: usize| reference.sd.as_ref().map_or(options.reference_sd_m, |s| s[i]).powi(2);
        windows.push(Window {
            drive: f.drive,
            length: 0,
            start: f.before,
            end: f.after,
            duration_s: drive.t[f.after] - drive.t[f.before],
            error: [dr[0] - reference.x[f.after], dr[1] - reference.y[f.after]],
            reference_var: var(f.before) + var(f.after),
            reference_sd_known: reference.sd.is_some(),
            distance_m: drive.trajectory.v[f.before..f.after].iter().map(|v| v.abs()).sum(),
        });
    }
    let set = WindowSet {
        lengths_s: vec![longest],
        windows,
        skipped: vec![BTreeMap::new()],
        skipped_drives: vec![BTreeMap::new()],
    };
    let mut moments: BTreeMap<ModelKind, Vec<Moments>> = BTreeMap::new();
    for &kind in models {
        moments.insert(kind, window_moments_with(drives, &set, kind, noise, token)?);
    }
    let limit = chi2_2dof_quantile(options.confidence);
    let mut report_outages = Vec::with_capacity(found.len());
    let mut next_scored = 0;
    for f in &found {
        let drive = &drives[f.drive];
        let reference = drive.trajectory.reference.as_ref().expect("found on a reference");
        let t0 = drive.t[0];
        let mut outage = Outage {
            trajectory: f.drive,
            synthetic: f.synthetic,
            start_s: drive.t[f.before] - t0,
            end_s: drive.t[f.after] - t0,
            duration_s: drive.t[f.after] - drive.t[f.before],
            start_step: f.before,
            end_step: f.after,
            no_fix_points: f.no_fix_points,
            distance_m: drive.trajectory.v[f.before..f.after].iter().map(|v| v.abs()).sum(),
            unscored: None,
            dead_reckoned: None,
            fix: None,
            error: None,
            error_m: None,
            fix_sd_m: None,
            models: BTreeMap::new(),
        };
        if !f.fix_before {
            outage.unscored = Some(Unscored::NoFixBefore);
        } else if !f.fix_after {
            outage.unscored = Some(Unscored::NotReacquired);
            let dr = dead_reckon_window(&drive.trajectory, f.before, f.after);
            outage.dead_reckoned = Some(Position { x_m: dr[0], y_m: dr[1] });
        } else {
            let w = &set.windows[next_scored];
            let (fx, fy) = (reference.x[f.after], reference.y[f.after]);
            let dr = [w.error[0] + fx, w.error[1] + fy];
            outage.dead_reckoned = Some(Position { x_m: dr[0], y_m: dr[1] });
            outage.fix = Some(Position { x_m: fx, y_m: fy });
            outage.error = Some(Position { x_m: w.error[0], y_m: w.error[1] });
            outage.error_m = Some(w.error[0].hypot(w.error[1]));
            outage.fix_sd_m = Some(w.reference_var.sqrt());
            let extra = [[w.reference_var, 0.0], [0.0, w.reference_var]];
            for (&kind, all) in &moments {
                let m = all[next_scored];
                let nees = nees_with_covariance(w.error, &m, &extra);
                let radius_m = Moments { var_x: m.var_x + w.reference_var, var_y: m.var_y + w.reference_var, ..m }
                    .ellipse(options.confidence)
                    .semi_major;
                outage.models.insert(
                    kind,
                    OutageScore {
                        predicted: Position { x_m: dr[0] - m.mean_x, y_m: dr[1] - m.mean_y },
                        moments: m,
                        nees,
                        inside: nees <= limit,
                        radius_m,
                    },
                );
            }
            next_scored += 1;
        }
        report_outages.push(outage);
    }
    let summary = OutageSummary {
        outages: report_outages.len(),
        synthetic: report_outages.iter().filter(|o| o.synthetic).count(),
        scored: scored.len(),
        short_gaps,
        confidence: options.confidence,
        models: models
            .iter()
            .map(|&kind| {
                let scores: Vec<&OutageScore> = report_outages.iter().filter_map(|o| o.models.get(&kind)).collect();
                let (count, inside) = (scores.len(), scores.iter().filter(|s| s.inside).count());
                let ci = clopper_pearson(inside, count, 0.95);
                let coverage = (count > 0).then(|| inside as f64 / count as f64);
                let summary = ModelCoverage {
                    count,
                    inside,
                    coverage,
                    coverage_ci95: ci,
                    consistent: (count > 0).then(|| ci[0] <= options.confidence && options.confidence <= ci[1]),
                    mean_nees: (count > 0).then(|| scores.iter().map(|s| s.nees).sum::<f64>() / count as f64),
                };
                (kind, summary)
            })
            .collect(),
    };
    let references =
        drives.iter().filter_map(|d| d.trajectory.reference.as_ref().map(|r| FixGaps::of(r, &d.t))).collect();
    Ok(OutageReport { references, outages: report_outages, summary })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{noise::NoiseModel, InputKind, ModelConfig, MomentModel, Origin, Propagator, Systematic};
    use crate::predict::resolved_step;

    fn kitti_drive() -> Drive {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/kitti-oxts");
        let read = |name: &str| std::fs::read_to_string(root.join(name)).unwrap();
        let trajectory = crate::formats::kitti_oxts::parse(
            &read("2011_09_30_drive_0033_sync.oxts.txt"),
            &read("2011_09_30_drive_0033_sync.timestamps.txt"),
        )
        .unwrap();
        Drive::from_trajectory("0033", trajectory, None, "").unwrap()
    }

    fn noise() -> NoiseSpec {
        NoiseSpec { sigma_v: 0.02, sigma_theta: 0.0005, sigma_beta: 0.005, ..Default::default() }
    }

    /// The dead reckoning of the test itself: turn, then move along heading + slip.
    fn dead_reckon_by_hand(drive: &Drive, from: usize, to: usize) -> (f64, f64) {
        let r = drive.trajectory.reference.as_ref().unwrap();
        let (mut x, mut y, mut psi) = (r.x[from], r.y[from], r.heading.as_ref().unwrap()[from]);
        for i in from..to {
            psi += drive.trajectory.theta[i];
            let course = psi + drive.trajectory.beta[i];
            x += drive.trajectory.v[i] * course.cos();
            y += drive.trajectory.v[i] * course.sin();
        }
        (x, y)
    }

    #[test]
    fn synthetic_outages_of_10_30_60_s_equal_a_dead_reckoning_done_here() {
        let drive = kitti_drive();
        let t = drive.t.clone();
        let spans = [(5.0, 10.0), (20.0, 30.0), (60.0, 60.0)];
        let options = OutageOptions {
            synthetic: SyntheticOutages::Mask(
                spans.iter().map(|&(start_s, duration_s)| MaskSpan { start_s, duration_s }).collect(),
            ),
            ..Default::default()
        };
        let models = ModelKind::ALL;
        let report = outages(std::slice::from_ref(&drive), &options, &models, &noise()).unwrap();
        assert_eq!(report.outages.len(), 3, "{:?}", report.outages);
        assert_eq!((report.summary.synthetic, report.summary.scored), (3, 3));
        let r = drive.trajectory.reference.as_ref().unwrap();
        let sd = r.sd.as_ref().unwrap();
        // The windows' quadrature horizon: 1.5 × the longest window (docs/math.md §7).
        let longest = report.outages.iter().map(|o| o.duration_s).fold(0.0, f64::max);
        for (outage, &(start, length)) in report.outages.iter().zip(&spans) {
            // The fixes around the mask: the last point at or before its start, the first at or
            // after its end.
            let before = t.iter().rposition(|&x| x - t[0] <= start + 1e-9).unwrap();
            let after = t.iter().position(|&x| x - t[0] >= start + length - 1e-9).unwrap();
            assert_eq!((outage.start_step, outage.end_step), (before, after));
            assert!(outage.synthetic && outage.unscored.is_none());
            assert!((outage.duration_s - (t[after] - t[before])).abs() < 1e-12);
            // The drive's 10 Hz frames are not exactly 0.1 s apart: within a step or two.
            assert!((outage.duration_s - length).abs() < 0.25, "{} vs {length}", outage.duration_s);
            let (x, y) = dead_reckon_by_hand(&drive, before, after);
            let dr = outage.dead_reckoned.unwrap();
            assert!((dr.x_m - x).abs() < 1e-9 && (dr.y_m - y).abs() < 1e-9, "{dr:?} vs ({x}, {y})");
            let (ex, ey) = (x - r.x[after], y - r.y[after]);
            let error = outage.error.unwrap();
            assert!((error.x_m - ex).abs() < 1e-9 && (error.y_m - ey).abs() < 1e-9);
            let distance: f64 = drive.trajectory.v[before..after].iter().map(|v| v.abs()).sum();
            assert!((outage.distance_m - distance).abs() < 1e-9);
            let fix_var = sd[before].powi(2) + sd[after].powi(2);
            for kind in models {
                // The model run here over the same steps, from the pose at the fix before.
                let config = ModelConfig {
                    distribution: noise().distribution,
                    input: InputKind::Measured,
                    origin: Origin { heading: r.heading.as_ref().unwrap()[before], ..Default::default() },
                    systematic: Systematic { horizon_s: 1.5 * longest, ..noise().systematic() },
                };
                let noise_model: NoiseModel = noise().resolve(true).unwrap();
                let mut model = Propagator::new(kind, &config);
                for i in before..after {
                    let (s, n) = resolved_step(&drive.trajectory, i, &noise_model);
                    model.push(&s, &n);
                }
                let m = model.moments();
                let (dx, dy) = (ex - m.mean_x, ey - m.mean_y);
                let (a, c, b) = (m.var_x + fix_var, m.var_y + fix_var, m.cov_xy.unwrap_or(0.0));
                let nees = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / (a * c - b * b);
                let score = &outage.models[&kind];
                assert!(((score.nees - nees) / nees).abs() < 1e-9, "{kind:?}: {} vs {nees}", score.nees);
                assert_eq!(score.inside, nees <= chi2_2dof_quantile(0.95));
                assert!((score.predicted.x_m - (x - m.mean_x)).abs() < 1e-9);
            }
        }
        let exact = &report.summary.models[&ModelKind::Exact];
        assert_eq!(exact.count, 3);
        assert_eq!(exact.coverage_ci95, clopper_pearson(exact.inside, 3, 0.95));
        assert_eq!(report.references[0].no_fix_points, 0);
    }

    #[test]
    fn real_gaps_are_found_short_ones_counted_and_edges_unscored() {
        let mut drive = kitti_drive();
        let q = drive.trajectory.reference.as_mut().unwrap().fix_quality.as_mut().unwrap();
        // At 10 Hz: points 0..=80 (8 s, no fix before), 100..=109 (1 s: short), 300..=399 (10 s),
        // and the last 50 (never reacquired).
        let n = q.len();
        for i in (0..=80).chain(100..=109).chain(300..=399).chain(n - 50..n) {
            q[i] = 0;
        }
        let report = outages(std::slice::from_ref(&drive), &Default::default(), &[ModelKind::Exact], &noise()).unwrap();
        let kinds: Vec<_> = report.outages.iter().map(|o| (o.start_step, o.end_step, o.unscored)).collect();
        assert_eq!(
            kinds,
            vec![
                (0, 81, Some(Unscored::NoFixBefore)),
                (299, 400, None),
                (n - 51, n - 1, Some(Unscored::NotReacquired))
            ]
        );
        assert_eq!((report.summary.short_gaps, report.summary.scored), (1, 1));
        assert!(report.outages.iter().all(|o| !o.synthetic));
        assert_eq!(report.references[0].no_fix_points, 81 + 10 + 100 + 50);
        assert_eq!(report.references[0].gaps_s.len(), 4);
        assert!(report.outages[0].models.is_empty() && report.outages[0].dead_reckoned.is_none());
        assert!(report.outages[2].dead_reckoned.is_some() && report.outages[2].fix.is_none());
    }

    #[test]
    fn every_s_tiles_the_recording_and_bad_options_name_their_field() {
        let drive = kitti_drive();
        let total = duration(&drive);
        let options = OutageOptions {
            synthetic: SyntheticOutages::Every { every_s: 40.0, duration_s: 10.0 },
            ..Default::default()
        };
        let report = outages(std::slice::from_ref(&drive), &options, &[ModelKind::Exact], &noise()).unwrap();
        assert_eq!(report.outages.len(), ((total - 10.0) / 40.0).floor() as usize + 1);
        let field = |options: OutageOptions| options.validate(std::slice::from_ref(&drive)).unwrap_err().field;
        assert_eq!(field(OutageOptions { min_s: -1.0, ..Default::default() }), "/min_s");
        assert_eq!(field(OutageOptions { confidence: 1.0, ..Default::default() }), "/confidence");
        let mask = |start_s, duration_s| OutageOptions {
            synthetic: SyntheticOutages::Mask(vec![
                MaskSpan { start_s: 1.0, duration_s: 1.0 },
                MaskSpan { start_s, duration_s },
            ]),
            ..Default::default()
        };
        assert_eq!(field(mask(-1.0, 1.0)), "/mask/1/start_s");
        assert_eq!(field(mask(1.0, 0.0)), "/mask/1/duration_s");
        assert_eq!(field(mask(total - 1.0, 2.0)), "/mask/1");
        let every = |every_s, duration_s| OutageOptions {
            synthetic: SyntheticOutages::Every { every_s, duration_s },
            ..Default::default()
        };
        assert_eq!(field(every(0.0, 1.0)), "/every_s");
        assert_eq!(field(every(5.0, 6.0)), "/duration_s");
    }
}
