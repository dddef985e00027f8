//! Outage windows: pretend GPS drops out at a reference point, dead-reckon the drive's own
//! (measured) steps from the reference pose there, and compare the end with the reference.
//!
//! A window of nominal length L starts at reference point `s` and ends at the point `e` whose
//! time is nearest `t_s + L` (within half a step). Starts follow each other by the stride
//! (default: the window length, so windows of one length do not overlap). A window is skipped,
//! and counted under its reason (with the drives it came from), when the reference has no fix at
//! either end, when the vehicle stands still (its path is shorter than `min_distance_m`: a
//! standing vehicle tests only the reference noise), or, only if the reference filter is asked
//! for (`max_reference_sd_m`, off by default), when the reference at either end reports an sd
//! above it. The reference's reported sd goes into the covariance of every window: a window
//! whose reference is poor is scored against a wider ellipse, not dropped (issue 23).

use std::collections::BTreeMap;

use serde::Serialize;

use super::{HonestyError, RunError};
use crate::cancel::{CancelToken, Cancelled, CHECK_EVERY_STEPS};
use crate::formats::{ReferenceTrack, Trajectory};
use crate::model::DeadReckoner;

/// One drive with a reference track and the time of every reference point.
#[derive(Debug, Clone)]
pub struct Drive {
    pub name: String,
    pub trajectory: Trajectory,
    /// Time (s) of each reference point, `len == steps + 1`, increasing.
    pub t: Vec<f64>,
}

impl Drive {
    /// A drive whose reference carries its own times (KITTI OXTS), or, failing that, the
    /// given constant step rate.
    pub fn from_trajectory(
        name: impl Into<String>,
        trajectory: Trajectory,
        rate_hz: Option<f64>,
        field: &str,
    ) -> Result<Self, HonestyError> {
        let times = trajectory.reference.as_ref().and_then(|r| r.t.clone()).or_else(|| trajectory.t.clone());
        let t = match (times, rate_hz) {
            (Some(t), _) => t,
            (None, Some(hz)) if hz.is_finite() && hz > 0.0 => (0..=trajectory.len()).map(|i| i as f64 / hz).collect(),
            (None, Some(_)) => return Err(HonestyError::new("/rate_hz", "must be a positive number")),
            (None, None) => {
                return Err(HonestyError::new(
                    field,
                    "has no times: windows are cut in seconds, so give rate_hz (or a format with timestamps)",
                ))
            }
        };
        Self::new(name, trajectory, t, field)
    }

    /// Check that the drive can be cut: a reference with headings, and times, all aligned.
    /// `field` prefixes the error (e.g. `/trajectories/2`).
    pub fn new(
        name: impl Into<String>,
        trajectory: Trajectory,
        t: Vec<f64>,
        field: &str,
    ) -> Result<Self, HonestyError> {
        let n = trajectory.len();
        let Some(reference) = trajectory.reference.as_ref() else {
            return Err(HonestyError::new(
                field,
                "has no reference track: use a format that carries one (kitti_oxts GPS, or poses)",
            ));
        };
        if reference.heading.is_none() && n > 0 {
            return Err(HonestyError::new(field, "its reference has no heading to dead-reckon each window from"));
        }
        if t.len() != n + 1 {
            return Err(HonestyError::new(
                field,
                format!("needs a time for each of its {} points (steps + 1); it has {}", n + 1, t.len()),
            ));
        }
        if t.windows(2).any(|w| !(w[1] > w[0])) || t.iter().any(|x| !x.is_finite()) {
            return Err(HonestyError::new(field, "its times must be finite and increasing"));
        }
        Ok(Self { name: name.into(), trajectory, t })
    }
}

/// How windows are cut and which are kept.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowOptions {
    /// Window lengths (s).
    pub lengths_s: Vec<f64>,
    /// Time between window starts (s); `None`: the window's own length.
    pub stride_s: Option<f64>,
    /// The reference filter: skip windows whose reference sd at either end is above this (m).
    /// `None` (the default): every window with a fix at both ends is scored, its reference sd
    /// in the covariance.
    pub max_reference_sd_m: Option<f64>,
    /// Skip windows whose path is shorter than this (m): the vehicle stands still.
    pub min_distance_m: f64,
    /// sd of each reference coordinate (m) for drives whose file gives none (poses).
    pub reference_sd_m: f64,
}

impl Default for WindowOptions {
    fn default() -> Self {
        Self {
            lengths_s: vec![10.0, 30.0, 60.0, 120.0],
            stride_s: None,
            max_reference_sd_m: None,
            min_distance_m: 1.0,
            reference_sd_m: 0.0,
        }
    }
}

impl WindowOptions {
    /// Check the numbers; errors name the field (relative pointer).
    pub fn validate(&self) -> Result<(), HonestyError> {
        if self.lengths_s.is_empty() {
            return Err(HonestyError::new("/window_lengths_s", "name at least one window length"));
        }
        for (i, &l) in self.lengths_s.iter().enumerate() {
            if !(l.is_finite() && l > 0.0) {
                return Err(HonestyError::new(
                    format!("/window_lengths_s/{i}"),
                    "must be a positive number of seconds",
                ));
            }
        }
        if let Some(s) = self.stride_s {
            if !(s.is_finite() && s > 0.0) {
                return Err(HonestyError::new("/stride_s", "must be a positive number of seconds"));
            }
        }
        if let Some(v) = self.max_reference_sd_m {
            if !(v.is_finite() && v >= 0.0) {
                return Err(HonestyError::new("/max_reference_sd_m", "must be a finite, non-negative number"));
            }
        }
        for (name, v) in [("/min_distance_m", self.min_distance_m), ("/reference_sd_m", self.reference_sd_m)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(HonestyError::new(name, "must be a finite, non-negative number"));
            }
        }
        Ok(())
    }
}

/// Why a window was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    /// The reference sd at an end is above the threshold.
    ReferenceAccuracy,
    /// The reference has no fix at an end (KITTI `posmode` 0, a bag's outage: an unusable or
    /// missing `NavSatFix`): a window is never scored against a placeholder.
    NoFix,
    /// The path is shorter than the minimum distance.
    StandingStill,
}

/// One kept window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    /// Index of the drive in the list given to [`cut_windows`].
    pub drive: usize,
    /// Index of the nominal length in [`WindowOptions::lengths_s`].
    pub length: usize,
    /// First reference point (the window runs steps `start..end`).
    pub start: usize,
    pub end: usize,
    /// Actual duration (s).
    pub duration_s: f64,
    /// Dead-reckoned minus reference position at the end (m).
    pub error: [f64; 2],
    /// Variance of the reference noise of both ends, per axis (m²).
    pub reference_var: f64,
    /// Whether the drive's file gave the reference sd (else the fitted/given `reference_sd_m`).
    pub reference_sd_known: bool,
    /// Path length Σ|v| (m).
    pub distance_m: f64,
}

/// The windows of some drives: the kept ones, sorted by (drive, start, end), and the skips.
#[derive(Debug, Clone, Default)]
pub struct WindowSet {
    pub lengths_s: Vec<f64>,
    pub windows: Vec<Window>,
    /// Per length index: skipped windows by reason.
    pub skipped: Vec<BTreeMap<SkipReason, usize>>,
    /// Per length index: how many drives had at least one window skipped, by reason.
    pub skipped_drives: Vec<BTreeMap<SkipReason, usize>>,
}

/// The reference's own fixes on one trajectory.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FixGaps {
    /// Reference points (steps + 1).
    pub points: usize,
    /// Points without a usable fix in the recording (the mask not counted).
    pub no_fix_points: usize,
    /// The runs of points without a fix, as `[start_s, end_s]`: the first and last such point.
    pub gaps_s: Vec<[f64; 2]>,
}

impl FixGaps {
    /// The gaps of `reference` at times `t`.
    pub fn of(reference: &ReferenceTrack, t: &[f64]) -> Self {
        let t0 = t.first().copied().unwrap_or(0.0);
        Self {
            points: reference.x.len(),
            no_fix_points: reference.no_fix_count(),
            gaps_s: reference.no_fix_runs().into_iter().map(|(a, b)| [t[a] - t0, t[b] - t0]).collect(),
        }
    }
}

/// The end index for a window of `length` from `start`: the time nearest `t_s + length`,
/// accepted only within half the local step.
fn window_end(t: &[f64], start: usize, length: f64) -> Option<usize> {
    let target = t[start] + length;
    let e = t.partition_point(|&x| x < target);
    let candidates = [e.checked_sub(1), (e < t.len()).then_some(e)];
    let best = candidates
        .into_iter()
        .flatten()
        .filter(|&i| i > start)
        .min_by(|&a, &b| (t[a] - target).abs().total_cmp(&(t[b] - target).abs()))?;
    let local_dt = if best + 1 < t.len() { t[best + 1] - t[best] } else { t[best] - t[best - 1] };
    ((t[best] - target).abs() <= 0.5 * local_dt.max(t[best] - t[best - 1]) + 1e-9).then_some(best)
}

/// The nominal dead-reckoned end of steps `start..end` from the reference pose at `start`.
pub fn dead_reckon_window(trajectory: &Trajectory, start: usize, end: usize) -> [f64; 2] {
    // A token nobody cancels: the NaN is never returned.
    dead_reckon_window_with(trajectory, start, end, &CancelToken::never()).unwrap_or([f64::NAN; 2])
}

/// [`dead_reckon_window`], looking at `token` every [`CHECK_EVERY_STEPS`] steps (one window
/// can be as long as the drive).
fn dead_reckon_window_with(
    trajectory: &Trajectory,
    start: usize,
    end: usize,
    token: &CancelToken,
) -> Result<[f64; 2], Cancelled> {
    let r = trajectory.reference.as_ref().expect("checked by Drive::new");
    let heading = r.heading.as_ref().map_or(0.0, |h| h[start]);
    let mut dr = DeadReckoner::new(r.x[start], r.y[start], heading);
    for i in start..end {
        if (i - start) % CHECK_EVERY_STEPS == CHECK_EVERY_STEPS - 1 {
            token.check()?;
        }
        dr.push(&trajectory.step(i));
    }
    Ok([dr.x, dr.y])
}

/// Steps that one pass over every window of `options` takes on `drives`, each window run from
/// its start to its end (what cutting them costs: each is dead-reckoned): an estimate made
/// before cutting, from each drive's step count and mean step time, so that a request's cost
/// is known before its work (up to irregular step times).
pub fn pass_work_units(drives: &[Drive], options: &WindowOptions) -> u64 {
    drives.iter().map(|d| drive_pass(d, options, false)).fold(0, u64::saturating_add)
}

/// Model steps one pass of the model over the windows takes (`evaluate::window_moments`, once
/// per model of an evaluation, once per likelihood evaluation of a calibration): windows that
/// share a start share one run to the farthest end, which they do for every length when the
/// stride is given (the starts then depend on the stride only); at most [`pass_work_units`].
pub fn model_pass_work_units(drives: &[Drive], options: &WindowOptions) -> u64 {
    drives.iter().map(|d| drive_pass(d, options, true)).fold(0, u64::saturating_add)
}

/// One drive's share of [`pass_work_units`] (or, `shared`, of [`model_pass_work_units`]).
fn drive_pass(drive: &Drive, options: &WindowOptions, shared: bool) -> u64 {
    let each = |length: f64| starts_and_steps(drive, length, options.stride_s.unwrap_or(length));
    let unshared =
        options.lengths_s.iter().filter_map(|&l| each(l)).fold(0u64, |u, (a, b)| u.saturating_add(a.saturating_mul(b)));
    if !(shared && options.stride_s.is_some()) {
        return unshared;
    }
    // One run per start, to the end of its longest window: at most the shortest length's
    // starts, each of the longest length's steps.
    let shortest = options.lengths_s.iter().copied().fold(f64::INFINITY, f64::min);
    let longest = options.lengths_s.iter().copied().fold(0.0, f64::max);
    match (each(shortest), each(longest)) {
        (Some((starts, _)), Some((_, steps))) => starts.saturating_mul(steps).min(unshared),
        // The longest window does not fit: a run is at most the drive.
        (Some((starts, _)), None) => starts.saturating_mul(drive.trajectory.len() as u64).min(unshared),
        _ => unshared,
    }
}

/// The windows of one length on a drive, estimated from its step count and mean step time:
/// how many starts have a window that ends in the drive, and the steps of each. `None` when no
/// window of that length fits.
fn starts_and_steps(drive: &Drive, length: f64, stride: f64) -> Option<(u64, u64)> {
    let n = drive.trajectory.len();
    let duration = drive.t.last()? - drive.t.first()?;
    if n == 0 || !(duration > 0.0) {
        return None;
    }
    let dt = duration / n as f64;
    if !(length.is_finite() && length > 0.0) || length > duration + dt {
        return None;
    }
    // A stride under half a step finds no next start (`cut_windows`): one window. f64 → u64
    // saturates.
    let starts = if stride < 0.5 * dt {
        1
    } else {
        (((duration - length + dt).max(0.0) / stride).floor() as u64).saturating_add(1).min(n as u64)
    };
    let steps = ((length / dt).ceil() as u64).saturating_add(1).min(n as u64);
    Some((starts, steps))
}

/// Cut the windows of every length from every drive.
pub fn cut_windows(drives: &[Drive], options: &WindowOptions) -> Result<WindowSet, HonestyError> {
    cut_windows_with(drives, options, &CancelToken::never()).map_err(RunError::into_invalid)
}

/// [`cut_windows`], stopping with [`RunError::Cancelled`] soon after `token` is cancelled.
pub fn cut_windows_with(drives: &[Drive], options: &WindowOptions, token: &CancelToken) -> Result<WindowSet, RunError> {
    options.validate()?;
    let mut set = WindowSet {
        lengths_s: options.lengths_s.clone(),
        windows: Vec::new(),
        skipped: vec![BTreeMap::new(); options.lengths_s.len()],
        skipped_drives: vec![BTreeMap::new(); options.lengths_s.len()],
    };
    for (d, drive) in drives.iter().enumerate() {
        let trajectory = &drive.trajectory;
        let Some(reference) = trajectory.reference.as_ref() else { continue };
        let t = &drive.t;
        for (li, &length) in options.lengths_s.iter().enumerate() {
            let stride = options.stride_s.unwrap_or(length);
            let mut drive_skips: BTreeMap<SkipReason, usize> = BTreeMap::new();
            let mut start = 0;
            while let Some(end) = window_end(t, start, length) {
                let sd = |i: usize| reference.sd.as_ref().map(|s| s[i]);
                let skip = if !(reference.has_fix(start) && reference.has_fix(end)) {
                    Some(SkipReason::NoFix)
                } else if options
                    .max_reference_sd_m
                    .is_some_and(|limit| [sd(start), sd(end)].into_iter().flatten().any(|s| s > limit))
                {
                    Some(SkipReason::ReferenceAccuracy)
                } else {
                    None
                };
                // Once a window: a skipped window still costs its distance sum.
                token.check()?;
                let distance_m: f64 = trajectory.v[start..end].iter().map(|v| v.abs()).sum();
                let skip = skip.or((distance_m < options.min_distance_m).then_some(SkipReason::StandingStill));
                match skip {
                    Some(reason) => *drive_skips.entry(reason).or_default() += 1,
                    None => {
                        let dr = dead_reckon_window_with(trajectory, start, end, token)?;
                        let known = reference.sd.is_some();
                        let var = |i: usize| sd(i).unwrap_or(options.reference_sd_m).powi(2);
                        set.windows.push(Window {
                            drive: d,
                            length: li,
                            start,
                            end,
                            duration_s: t[end] - t[start],
                            error: [dr[0] - reference.x[end], dr[1] - reference.y[end]],
                            reference_var: var(start) + var(end),
                            reference_sd_known: known,
                            distance_m,
                        });
                    }
                }
                // The next start: the point nearest t_s + stride, and always forward.
                let next = window_end(t, start, stride).unwrap_or(t.len());
                start = next.max(start + 1);
                if start >= t.len() {
                    break;
                }
            }
            for (reason, n) in drive_skips {
                *set.skipped[li].entry(reason).or_default() += n;
                *set.skipped_drives[li].entry(reason).or_default() += 1;
            }
        }
    }
    set.windows.sort_by_key(|w| (w.drive, w.start, w.end));
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::ReferenceTrack;

    /// A straight drive at 10 m/s and 10 Hz for `n` steps whose reference is the same path.
    fn straight(n: usize, sd: f64) -> Drive {
        let reference = ReferenceTrack {
            x: (0..=n).map(|i| i as f64).collect(),
            y: vec![0.0; n + 1],
            sd: Some(vec![sd; n + 1]),
            heading: Some(vec![0.0; n + 1]),
            ..Default::default()
        };
        let trajectory = Trajectory {
            v: vec![1.0; n],
            theta: vec![0.0; n],
            beta: vec![0.0; n],
            reference: Some(reference),
            ..Default::default()
        };
        Drive::new("s", trajectory, (0..=n).map(|i| 0.1 * i as f64).collect(), "").unwrap()
    }

    #[test]
    fn windows_tile_the_drive_and_skip_bad_reference() {
        let d = straight(600, 0.02);
        let options = WindowOptions { lengths_s: vec![10.0, 30.0], ..Default::default() };
        let set = cut_windows(std::slice::from_ref(&d), &options).unwrap();
        let count = |l| set.windows.iter().filter(|w| w.length == l).count();
        assert_eq!((count(0), count(1)), (6, 2));
        for w in &set.windows {
            assert!((w.duration_s - options.lengths_s[w.length]).abs() < 1e-9);
            assert!(w.error[0].abs() < 1e-9 && w.error[1].abs() < 1e-9);
            assert!((w.reference_var - 2.0 * 0.02f64.powi(2)).abs() < 1e-15);
        }
        // A poor reference is scored by default (its sd in the covariance) ...
        let bad = straight(600, 0.5);
        let set = cut_windows(std::slice::from_ref(&bad), &options).unwrap();
        assert_eq!(set.windows.iter().filter(|w| w.length == 0).count(), 6);
        assert!(set.skipped[0].is_empty());
        // ... and dropped only when the filter is asked for, counted with its drives.
        let filtered = WindowOptions { max_reference_sd_m: Some(0.1), ..options };
        let set = cut_windows(&[bad.clone(), bad], &filtered).unwrap();
        assert!(set.windows.is_empty());
        assert_eq!(set.skipped[0][&SkipReason::ReferenceAccuracy], 12);
        assert_eq!(set.skipped_drives[0][&SkipReason::ReferenceAccuracy], 2);
    }

    #[test]
    fn standing_still_is_skipped_and_missing_reference_is_an_error() {
        let mut d = straight(200, 0.01);
        d.trajectory.v.iter_mut().for_each(|v| *v = 0.001);
        let set = cut_windows(&[d], &WindowOptions { lengths_s: vec![10.0], ..Default::default() }).unwrap();
        assert_eq!(set.skipped[0][&SkipReason::StandingStill], 2);
        assert_eq!(set.skipped_drives[0][&SkipReason::StandingStill], 1);
        let t = Trajectory { v: vec![1.0], theta: vec![0.0], beta: vec![0.0], ..Default::default() };
        let e = Drive::new("x", t, vec![0.0, 0.1], "/trajectories/0").unwrap_err();
        assert_eq!(e.field, "/trajectories/0");
        let bad = WindowOptions { lengths_s: vec![-1.0], ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "/window_lengths_s/0");
    }
}
