//! The honesty routes' requests, `POST /v1/calibrations`, `POST /v1/evaluations` and
//! `POST /v1/outages`, and the resolved settings their answers echo.

use serde::{Deserialize, Serialize};

use crate::formats::json::TrajectoryInput;
use crate::formats::ReadReport;
use crate::honesty::outages::{MaskSpan, OutageOptions, SyntheticOutages, DEFAULT_MIN_S};
use crate::honesty::{CalibrationOptions, HonestyError, WindowOptions};
use crate::model::ModelKind;
use crate::predict::NoiseSpec;

/// How windows are cut (shared by calibrations and evaluations).
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct WindowFields {
    /// Time between window starts (s); default: each window's own length.
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub stride_s: Option<f64>,
    /// The reference filter, off by default (null): skip windows whose reference sd at an end
    /// is above this (m). Without it every window with a fix at both ends is scored, the
    /// reference's reported sd in its covariance; `skipped` counts what the filter removed and
    /// from how many drives.
    #[serde(default)]
    #[schema(minimum = 0.0, example = json!(null))]
    pub max_reference_sd_m: Option<f64>,
    /// Skip windows whose path is shorter than this (m): the vehicle stands still.
    #[serde(default = "default_min_distance")]
    #[schema(minimum = 0.0, example = 1.0)]
    pub min_distance_m: f64,
    /// Step rate (Hz) for trajectories without timestamps (the pose formats).
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub rate_hz: Option<f64>,
}

// A JSON object only: `"windows": [5]` is refused (formats/object.rs).
driftcast_core::objects_only!(WindowFields);

impl Default for WindowFields {
    fn default() -> Self {
        Self { stride_s: None, max_reference_sd_m: None, min_distance_m: default_min_distance(), rate_hz: None }
    }
}

fn default_min_distance() -> f64 {
    WindowOptions::default().min_distance_m
}

/// The body of `POST /v1/calibrations`.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRequest {
    /// Trajectories with a reference track, in any trajectory form (KITTI OXTS carries GPS and
    /// its `pos_accuracy`; the pose formats carry ground truth, and then a reference sd is fitted).
    #[schema(min_items = 1)]
    pub trajectories: Vec<TrajectoryInput>,
    /// Terms to fit (default: `sigma_v`, `sigma_theta`, `sigma_beta`).
    #[serde(default)]
    pub fit: Option<Vec<String>>,
    /// Window lengths (s) to fit on.
    #[serde(default = "default_fit_lengths")]
    #[schema(example = json!([5.0, 10.0, 30.0, 60.0]))]
    pub window_lengths_s: Vec<f64>,
    /// Fixed values of the terms not fitted, and the starting point of the fitted ones.
    #[serde(default)]
    pub noise: NoiseSpec,
    /// How windows are cut and which are kept.
    #[serde(default)]
    pub windows: WindowFields,
    /// Estimate each trajectory's speed scale and yaw-rate bias from its reference first, fit
    /// the noise on the corrected steps, and report them in `corrections` (docs/math.md §7.7).
    #[serde(default)]
    pub estimate_corrections: bool,
}

fn default_fit_lengths() -> Vec<f64> {
    CalibrationOptions::default().windows.lengths_s
}

/// The body of `POST /v1/evaluations`.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EvaluationRequest {
    /// Trajectories with a reference track, in any trajectory form.
    #[schema(min_items = 1)]
    pub trajectories: Vec<TrajectoryInput>,
    /// The noise to judge (e.g. a calibration's `noise`).
    #[serde(default)]
    pub noise: NoiseSpec,
    /// Models to judge, each at most once.
    #[serde(default = "super::all_models")]
    #[schema(min_items = 1, max_items = 3)]
    pub models: Vec<ModelKind>,
    /// Window lengths (s).
    #[serde(default = "default_lengths")]
    #[schema(example = json!([10.0, 30.0, 60.0, 120.0]))]
    pub window_lengths_s: Vec<f64>,
    /// sd of each reference coordinate (m) for trajectories whose format gives none (poses).
    #[serde(default)]
    #[schema(minimum = 0.0)]
    pub reference_sd_m: f64,
    /// How windows are cut and which are kept.
    #[serde(default)]
    pub windows: WindowFields,
    /// Ellipse levels whose coverage is counted, each in (0, 1), at most 16.
    #[serde(default = "default_levels")]
    #[schema(min_items = 1, max_items = 16, example = json!([0.5, 0.95, 0.99]))]
    pub levels: Vec<f64>,
}

fn default_levels() -> Vec<f64> {
    crate::honesty::evaluate::LEVELS.to_vec()
}

fn default_lengths() -> Vec<f64> {
    WindowOptions::default().lengths_s
}

/// A calibration's or evaluation's answer with the settings it was computed with, every
/// default filled in, as predictions and jobs echo theirs.
#[derive(Debug, Serialize)]
pub struct WithSettings<R> {
    #[serde(flatten)]
    pub report: R,
    pub settings: HonestySettings,
    /// Why the result, computed correctly, may mean nothing (a ground-truth-only file, a
    /// per-step σ larger than the step); absent when there is nothing to say.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// The resolved settings of a calibration or an evaluation.
#[derive(Debug, Serialize)]
pub struct HonestySettings {
    /// The noise judged (evaluations), or the fixed terms and the fit's starting point
    /// (calibrations).
    pub noise: NoiseSpec,
    /// The models judged (evaluations only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub models: Option<Vec<ModelKind>>,
    /// The terms fitted (calibrations only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fit: Option<Vec<String>>,
    /// Whether per-trajectory corrections were estimated first (calibrations only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub estimate_corrections: Option<bool>,
    pub window_lengths_s: Vec<f64>,
    /// Time between window starts (s); null: each window's own length.
    pub stride_s: Option<f64>,
    /// The reference filter; null: off (every window with a fix at both ends scored).
    pub max_reference_sd_m: Option<f64>,
    pub min_distance_m: f64,
    /// The ellipse levels counted (evaluations only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub levels: Option<Vec<f64>>,
    /// sd of each reference coordinate assumed where the format gives none (evaluations).
    pub reference_sd_m: f64,
    /// Step rate for trajectories without timestamps; null when none was needed or given.
    pub rate_hz: Option<f64>,
    /// What reading each trajectory did, in order: format, plane, dropped or merged records.
    pub sources: Vec<ReadReport>,
}

impl HonestySettings {
    pub fn new(noise: NoiseSpec, windows: &WindowOptions, rate_hz: Option<f64>, sources: Vec<ReadReport>) -> Self {
        Self {
            noise,
            models: None,
            fit: None,
            estimate_corrections: None,
            window_lengths_s: windows.lengths_s.clone(),
            stride_s: windows.stride_s,
            max_reference_sd_m: windows.max_reference_sd_m,
            min_distance_m: windows.min_distance_m,
            levels: None,
            reference_sd_m: windows.reference_sd_m,
            rate_hz,
            sources,
        }
    }
}

/// The body of `POST /v1/outages`.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutageRequest {
    /// Recordings with a reference track, in any trajectory form (a bag: its `NavSatFix`).
    #[schema(min_items = 1)]
    pub trajectories: Vec<TrajectoryInput>,
    /// The noise the models predict with (e.g. a calibration's `noise`).
    #[serde(default)]
    pub noise: NoiseSpec,
    /// Models to predict with, each at most once.
    #[serde(default = "super::all_models")]
    #[schema(min_items = 1, max_items = 3)]
    pub models: Vec<ModelKind>,
    /// The shortest real outage reported (s): a run of steps without a usable fix at least this
    /// long, from the last fix before it to the first after it. Synthetic outages are always
    /// reported.
    #[serde(default = "default_min_s")]
    #[schema(minimum = 0.0, example = 5.0)]
    pub min_s: f64,
    /// The ellipse level each re-acquisition error is checked against.
    #[serde(default = "default_confidence")]
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub confidence: f64,
    /// sd of each reference coordinate (m) for trajectories whose format gives none (poses).
    #[serde(default)]
    #[schema(minimum = 0.0)]
    pub reference_sd_m: f64,
    /// Synthetic outages: no fix strictly inside each span (s from the recording's start). Not
    /// with `every_s`.
    #[serde(default)]
    pub mask: Option<Vec<MaskSpanInput>>,
    /// Synthetic outages of `duration_s` every `every_s` seconds from the start (both or neither;
    /// not with `mask`).
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub every_s: Option<f64>,
    /// The length of each `every_s` outage (s).
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub duration_s: Option<f64>,
    /// Step rate for trajectories without timestamps.
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub rate_hz: Option<f64>,
}

/// One synthetic outage of `POST /v1/outages`.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MaskSpanInput {
    /// Start (s from the recording's first point).
    pub start_s: f64,
    /// Length (s).
    pub duration_s: f64,
}

fn default_min_s() -> f64 {
    DEFAULT_MIN_S
}

fn default_confidence() -> f64 {
    OutageOptions::default().confidence
}

impl OutageRequest {
    /// The outage options the request names; the numbers themselves are checked by
    /// [`OutageOptions::validate`] against the drives.
    pub fn options(&self) -> Result<OutageOptions, HonestyError> {
        let synthetic = match (&self.mask, self.every_s, self.duration_s) {
            (Some(_), Some(_), _) => return Err(HonestyError::new("/every_s", "give mask or every_s, not both")),
            (Some(_), None, Some(_)) => {
                return Err(HonestyError::new("/duration_s", "goes with every_s; each mask span has its own"))
            }
            (Some(spans), None, None) => SyntheticOutages::Mask(
                spans.iter().map(|s| MaskSpan { start_s: s.start_s, duration_s: s.duration_s }).collect(),
            ),
            (None, Some(every_s), Some(duration_s)) => SyntheticOutages::Every { every_s, duration_s },
            (None, Some(_), None) => return Err(HonestyError::new("/duration_s", "every_s needs duration_s")),
            (None, None, Some(_)) => return Err(HonestyError::new("/every_s", "duration_s needs every_s")),
            (None, None, None) => SyntheticOutages::None,
        };
        Ok(OutageOptions {
            min_s: self.min_s,
            confidence: self.confidence,
            reference_sd_m: self.reference_sd_m,
            synthetic,
        })
    }
}

/// The resolved settings of an outage report.
#[derive(Debug, Serialize)]
pub struct OutageSettings {
    pub noise: NoiseSpec,
    pub models: Vec<ModelKind>,
    pub min_s: f64,
    pub confidence: f64,
    pub reference_sd_m: f64,
    /// The synthetic outages asked for (null: none).
    pub mask: Option<Vec<MaskSpanInput>>,
    pub every_s: Option<f64>,
    pub duration_s: Option<f64>,
    /// Step rate for trajectories without timestamps; null when none was given.
    pub rate_hz: Option<f64>,
    /// What reading each trajectory did, in order.
    pub sources: Vec<ReadReport>,
}

/// An outage report with the settings it was computed with.
#[derive(Debug, Serialize)]
pub struct WithOutageSettings {
    #[serde(flatten)]
    pub report: crate::honesty::OutageReport,
    pub settings: OutageSettings,
}
