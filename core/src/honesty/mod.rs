//! Honesty on real drives: does a noise model's ellipse hold the real error of dead reckoning
//! during a GPS outage, and which noise makes it hold?
//!
//! * [`windows`] — cut outage windows from trajectories with a reference track: dead-reckon each
//!   from the reference pose at its start, compare its end with the reference.
//! * [`evaluate`] — the honesty report: coverage of the 50/95/99 % ellipses with binomial
//!   bounds, NEES with χ² bounds, per model and window length.
//! * [`calibrate`] — maximum-likelihood noise from the windows, with cluster-robust intervals.
//! * [`live`] — the running coverage of a streaming vehicle's fixes, and its binomial test.
//! * [`warnings`] — why a result computed correctly may mean nothing (ground truth only, a
//!   per-step σ larger than the step).
//! * [`outages`] — a recording's GPS outages (real, or masked by the request): each
//!   dead-reckoned from the fix before it and scored against the fix after it.
//!
//! Pure: no HTTP, no async, no CLI types. The steps of a drive are what its sensors gave, so the
//! models run with measured input (docs/math.md, measured input).

pub mod accuracy;
pub mod calibrate;
pub mod corrections;
pub mod evaluate;
pub mod live;
pub mod outages;
pub mod stats;
pub mod synthetic;
pub mod warnings;
pub mod windows;

pub use calibrate::{
    calibrate, calibrate_with, calibration_work_units, CalibrationOptions, CalibrationResult, Estimate,
};
pub use evaluate::{evaluate, evaluate_with, evaluation_work_units, EvaluationReport, LengthReport};
pub use live::{CoverageSummary, FixCoverage, FixScore};
pub use outages::{outage_work_units, outages, outages_with, OutageOptions, OutageReport};
pub use windows::{
    cut_windows, cut_windows_with, model_pass_work_units, pass_work_units, Drive, SkipReason, Window, WindowOptions,
    WindowSet,
};

/// A request the honesty code cannot serve, naming the offending field (a JSON pointer relative
/// to the request body, or a CLI option).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct HonestyError {
    pub field: String,
    pub message: String,
}

impl HonestyError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { field: field.into(), message: message.into() }
    }
}

/// Why a cancellable honesty computation ended without a result: the request is invalid, or
/// its [`crate::cancel::CancelToken`] was cancelled.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Invalid(#[from] HonestyError),
    #[error(transparent)]
    Cancelled(#[from] crate::cancel::Cancelled),
}

impl RunError {
    /// For the entry points without a token (whose token is never cancelled): the invalid
    /// request; a cancellation, which cannot happen there, is named as one rather than panicking.
    pub fn into_invalid(self) -> HonestyError {
        match self {
            Self::Invalid(e) => e,
            Self::Cancelled(c) => HonestyError::new("", c.to_string()),
        }
    }
}

#[cfg(test)]
mod tests;
