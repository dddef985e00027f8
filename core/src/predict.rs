//! Running the models over a whole trajectory: what `POST /v1/predictions` and
//! `driftcast predict` both do.
//!
//! The request vocabulary shared by every entry point (noise, model list, input kind) lives
//! here too, so the HTTP API, the stream and the CLI read the same fields with the same defaults.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::formats::json::{FieldError, TrajectoryInput};
use crate::formats::{ReadOptions, ReadReport, Trajectory};
use crate::model::{
    DeadReckoner, Distribution, Ellipse, InputKind, Level, LocalizationCheck, LocalizationThresholds, ModelConfig,
    ModelKind, MomentModel, Moments, MomentsSeries, NoiseModel, Origin, Propagator, Step, StepNoise, Systematic,
};

/// Sensor noise: sds per step, white-noise densities, systematic errors and known corrections,
/// and the distribution family. Defaults are the paper's Table 2 (0.01 m, 0.0005 rad heading,
/// 0.005 rad slip, Gaussian) and no other term. The terms combine as in docs/math.md §7: the
/// white terms add to the per-step variances, the systematic ones are one draw per run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(remote = "Self", deny_unknown_fields, default)]
pub struct NoiseSpec {
    /// sd of the distance error per step (m).
    #[cfg_attr(feature = "openapi", schema(example = 0.01, minimum = 0.0))]
    pub sigma_v: f64,
    /// sd of the heading-increment error per step (rad).
    #[cfg_attr(feature = "openapi", schema(example = 0.0005, minimum = 0.0))]
    pub sigma_theta: f64,
    /// sd of the slip-angle error per step (rad).
    #[cfg_attr(feature = "openapi", schema(example = 0.005, minimum = 0.0))]
    pub sigma_beta: f64,
    pub distribution: Distribution,
    /// White speed-noise density (m/√s): adds σ_v = N·√dt per step. Needs time.
    #[serde(skip_serializing_if = "is_zero")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
    pub speed_noise_density: f64,
    /// White yaw-rate noise density (rad/√s): adds σ_θ = N·√dt per step. Needs time.
    #[serde(skip_serializing_if = "is_zero")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
    pub yaw_rate_noise_density: f64,
    /// Distance-proportional speed noise (sd per metre travelled): adds σ_v = k·|v| per step.
    #[serde(skip_serializing_if = "is_zero")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
    pub sigma_v_per_m: f64,
    /// sd of the speed scale factor k, one draw per run: the measured distance is (1 + k)·v.
    /// Exact and linearized models and the Monte Carlo; the paper's model ignores it.
    #[serde(skip_serializing_if = "is_zero")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
    pub speed_scale_sd: f64,
    /// sd of the yaw-rate bias b (rad/s), one draw per run: the heading error grows by b·t.
    /// Needs time. Exact and linearized models and the Monte Carlo; the paper's model ignores it.
    #[serde(skip_serializing_if = "is_zero")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0))]
    pub yaw_rate_bias_sd: f64,
    /// Known speed scale error s: the sensor reports (1 + s)·v, so every step's distance is
    /// divided by 1 + s before use (> −1).
    #[serde(skip_serializing_if = "is_zero")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = -1.0))]
    pub speed_scale: f64,
    /// Known yaw-rate bias c (rad/s): the sensor reports θ + c·dt, so c·dt is subtracted from
    /// every step's heading increment. Needs time.
    #[serde(skip_serializing_if = "is_zero")]
    pub yaw_rate_bias: f64,
}

// A JSON object only: `"noise": [0.1, 0.01]` is refused, on every route (formats/object.rs).
crate::objects_only!(NoiseSpec, Serialize);

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for NoiseSpec {
    fn default() -> Self {
        Self {
            sigma_v: 0.01,
            sigma_theta: 0.0005,
            sigma_beta: 0.005,
            distribution: Distribution::Gaussian,
            speed_noise_density: 0.0,
            yaw_rate_noise_density: 0.0,
            sigma_v_per_m: 0.0,
            speed_scale_sd: 0.0,
            yaw_rate_bias_sd: 0.0,
            speed_scale: 0.0,
            yaw_rate_bias: 0.0,
        }
    }
}

/// The noise fields that only make sense with the time of each step.
const NEEDS_TIME: [&str; 4] = ["speed_noise_density", "yaw_rate_noise_density", "yaw_rate_bias_sd", "yaw_rate_bias"];

impl NoiseSpec {
    /// The per-step sds alone (what a step without time-based terms uses).
    pub fn step_noise(&self) -> StepNoise {
        StepNoise { sigma_v: self.sigma_v, sigma_theta: self.sigma_theta, sigma_beta: self.sigma_beta }
    }

    /// The systematic (per-run) part.
    pub fn systematic(&self) -> Systematic {
        Systematic { speed_scale_sd: self.speed_scale_sd, yaw_rate_bias_sd: self.yaw_rate_bias_sd, horizon_s: 0.0 }
    }

    /// Whether any term needs the time of each step.
    pub fn needs_time(&self) -> bool {
        self.time_terms().next().is_some()
    }

    fn time_terms(&self) -> impl Iterator<Item = &'static str> + '_ {
        let values = [self.speed_noise_density, self.yaw_rate_noise_density, self.yaw_rate_bias_sd, self.yaw_rate_bias];
        NEEDS_TIME.into_iter().zip(values).filter(|(_, v)| *v != 0.0).map(|(n, _)| n)
    }

    /// Every value in range; errors point below `/noise`.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (name, value) in [
            ("sigma_v", self.sigma_v),
            ("sigma_theta", self.sigma_theta),
            ("sigma_beta", self.sigma_beta),
            ("speed_noise_density", self.speed_noise_density),
            ("yaw_rate_noise_density", self.yaw_rate_noise_density),
            ("sigma_v_per_m", self.sigma_v_per_m),
            ("speed_scale_sd", self.speed_scale_sd),
            ("yaw_rate_bias_sd", self.yaw_rate_bias_sd),
        ] {
            check_sd(&format!("/{name}"), value)?;
        }
        if !self.speed_scale.is_finite() || self.speed_scale <= -1.0 {
            return Err(FieldError::new("/speed_scale", "must be a finite number above −1 (distances scale by 1 + s)"));
        }
        if !self.yaw_rate_bias.is_finite() {
            return Err(FieldError::new("/yaw_rate_bias", "must be a finite number"));
        }
        Ok(())
    }

    /// Resolve the validated noise for a trajectory that has (`has_time`) or lacks the time of
    /// its steps: the one conversion every entry point (predictions, jobs, the stream, the CLI)
    /// uses. A term that needs time without it is an error naming the term (below `/noise`).
    pub fn resolve(&self, has_time: bool) -> Result<NoiseModel, FieldError> {
        self.validate()?;
        if !has_time {
            if let Some(name) = self.time_terms().next() {
                return Err(FieldError::new(
                    format!("/{name}"),
                    format!(
                        "{name} needs the duration of each step, and the trajectory has no time: give \
                         \"t\" (pose times), \"dt\" (step durations) or \"rate_hz\" with the steps, or \
                         a file that carries timestamps (kitti_oxts, tum, euroc, kitti_poses with times)"
                    ),
                ));
            }
        }
        Ok(NoiseModel {
            base: self.step_noise(),
            speed_noise_density: self.speed_noise_density,
            yaw_rate_noise_density: self.yaw_rate_noise_density,
            sigma_v_per_m: self.sigma_v_per_m,
            speed_scale: self.speed_scale,
            yaw_rate_bias: self.yaw_rate_bias,
            systematic: self.systematic(),
        })
    }
}

/// [`NoiseSpec::resolve`] for a whole trajectory; errors point below `/noise`.
pub fn resolve_noise(noise: &NoiseSpec, trajectory: &Trajectory) -> Result<NoiseModel, FieldError> {
    noise.resolve(trajectory.has_time())
}

/// Step `i` of `trajectory` as the models see it: corrected, with its total white sds
/// (docs/math.md §7.1).
#[inline]
pub fn resolved_step(trajectory: &Trajectory, i: usize, noise: &NoiseModel) -> (Step, StepNoise) {
    noise.step(&trajectory.step(i), &trajectory.noise(i, &noise.base))
}

/// The largest standard deviation accepted (declared with the noise, in the model, where the
/// trajectory readers see it too).
pub use crate::model::noise::MAX_SD;

/// A standard deviation must be a finite, non-negative number, at most [`MAX_SD`].
pub fn check_sd(pointer: &str, value: f64) -> Result<(), FieldError> {
    if !value.is_finite() {
        return Err(FieldError::new(pointer, "must be a finite number"));
    }
    if value < 0.0 {
        return Err(FieldError::new(pointer, "a standard deviation cannot be negative"));
    }
    if value > MAX_SD {
        return Err(FieldError::new(pointer, format!("must be at most {MAX_SD:e}: its variance would overflow")));
    }
    Ok(())
}

/// The model list: non-empty, no repeats.
pub fn validate_models(models: &[ModelKind]) -> Result<(), FieldError> {
    if models.is_empty() {
        return Err(FieldError::new("", "name at least one model: exact, paper or linearized"));
    }
    for (i, m) in models.iter().enumerate() {
        if models[..i].contains(m) {
            return Err(FieldError::new(format!("/{i}"), format!("{} is listed twice", m.name())));
        }
    }
    Ok(())
}

/// The scale and the warn/error thresholds of the Autoware-style localization sizes (the long
/// radius of the error ellipse and its size lateral to the vehicle, see `model::ellipse`).
/// Defaults are Autoware `localization_error_monitor`'s: 3σ, 1.2/1.5 m, 0.25/0.3 m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(remote = "Self", deny_unknown_fields, default)]
pub struct LocalizationSpec {
    /// Number of standard deviations the sizes are taken at.
    #[cfg_attr(feature = "openapi", schema(example = 3.0, exclusive_minimum = 0.0, maximum = 100.0))]
    pub scale: f64,
    /// Long radius (m) from which the level is `warn`.
    #[cfg_attr(feature = "openapi", schema(example = 1.2, exclusive_minimum = 0.0, maximum = 1e9))]
    pub warn_long_radius_m: f64,
    /// Long radius (m) from which the level is `error`.
    #[cfg_attr(feature = "openapi", schema(example = 1.5, exclusive_minimum = 0.0, maximum = 1e9))]
    pub error_long_radius_m: f64,
    /// Lateral size (m) from which the level is `warn`.
    #[cfg_attr(feature = "openapi", schema(example = 0.25, exclusive_minimum = 0.0, maximum = 1e9))]
    pub warn_lateral_m: f64,
    /// Lateral size (m) from which the level is `error`.
    #[cfg_attr(feature = "openapi", schema(example = 0.3, exclusive_minimum = 0.0, maximum = 1e9))]
    pub error_lateral_m: f64,
}

// A JSON object only: `"localization": [5]` is refused (formats/object.rs).
crate::objects_only!(LocalizationSpec, Serialize);

impl Default for LocalizationSpec {
    fn default() -> Self {
        let t = LocalizationThresholds::default();
        Self {
            scale: t.scale,
            warn_long_radius_m: t.warn_long_radius_m,
            error_long_radius_m: t.error_long_radius_m,
            warn_lateral_m: t.warn_lateral_m,
            error_lateral_m: t.error_lateral_m,
        }
    }
}

impl LocalizationSpec {
    /// Validated; pointers are relative to the spec.
    pub fn thresholds(&self) -> Result<LocalizationThresholds, FieldError> {
        let t = LocalizationThresholds {
            scale: self.scale,
            warn_long_radius_m: self.warn_long_radius_m,
            error_long_radius_m: self.error_long_radius_m,
            warn_lateral_m: self.warn_lateral_m,
            error_lateral_m: self.error_lateral_m,
        };
        match t.invalid_field() {
            Some((name, why)) => Err(FieldError::new(format!("/{name}"), why)),
            None => Ok(t),
        }
    }
}

/// A diagnostic level of a localization size (Autoware's OK / WARN / ERROR).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum DiagnosticLevel {
    Ok,
    Warn,
    Error,
}

impl From<Level> for DiagnosticLevel {
    fn from(l: Level) -> Self {
        match l {
            Level::Ok => Self::Ok,
            Level::Warn => Self::Warn,
            Level::Error => Self::Error,
        }
    }
}

/// The localization sizes of one model at one step (stream moments, fleet view).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct LocalizationMoments {
    /// Standard deviations the sizes are taken at.
    pub scale: f64,
    /// Long radius of the error ellipse: scale·sqrt(largest eigenvalue of Σ) (m).
    pub long_radius: f64,
    /// Size lateral to the nominal heading: scale·sqrt(nᵀΣn), n the unit normal (m).
    pub lateral: f64,
    pub long_radius_level: DiagnosticLevel,
    pub lateral_level: DiagnosticLevel,
}

impl LocalizationMoments {
    /// The sizes of `m`'s covariance (no cross term: 0) for a vehicle heading `heading`.
    pub fn new(m: &Moments, heading: f64, t: &LocalizationThresholds) -> Self {
        let c = localization_check(m, heading, t);
        Self {
            scale: t.scale,
            long_radius: c.size.long_radius,
            lateral: c.size.lateral,
            long_radius_level: c.long_radius_level.into(),
            lateral_level: c.lateral_level.into(),
        }
    }
}

/// The Autoware-style check of a model's moments at a heading.
pub fn localization_check(m: &Moments, heading: f64, t: &LocalizationThresholds) -> LocalizationCheck {
    t.check(m.var_x, m.var_y, m.cov_xy.unwrap_or(0.0), heading)
}

/// The localization sizes at each reported step, taken at the nominal heading.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct LocalizationSeries {
    /// Standard deviations the sizes are taken at.
    pub scale: f64,
    /// Long radius of the error ellipse (m).
    pub long_radius: Vec<f64>,
    /// Size lateral to the nominal heading (m).
    pub lateral: Vec<f64>,
    pub long_radius_level: Vec<DiagnosticLevel>,
    pub lateral_level: Vec<DiagnosticLevel>,
}

pub fn default_models() -> Vec<ModelKind> {
    vec![ModelKind::Exact]
}

pub fn default_every() -> usize {
    1
}

pub fn default_confidence() -> f64 {
    0.95
}

/// The options a request states besides its trajectory, as sent: the same fields in a
/// prediction, a job, the stream's `start` and on the command line. They become
/// [`PredictionOptions`] only through `TryFrom`, which validates each field once (pointers are
/// relative to the request body), so every entry point refuses the same values the same way.
/// The default is a prediction request's.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestedOptions {
    pub noise: NoiseSpec,
    pub models: Vec<ModelKind>,
    pub input: InputKind,
    pub initial_heading: Option<f64>,
    pub initial_heading_sd: f64,
    pub every: usize,
    pub confidence: f64,
    pub localization: LocalizationSpec,
    /// How to read a file input (`on_bad_time`, `plane`).
    pub read: ReadOptions,
}

impl Default for RequestedOptions {
    fn default() -> Self {
        Self {
            noise: NoiseSpec::default(),
            models: default_models(),
            input: InputKind::default(),
            initial_heading: None,
            initial_heading_sd: 0.0,
            every: default_every(),
            confidence: default_confidence(),
            localization: LocalizationSpec::default(),
            read: ReadOptions::default(),
        }
    }
}

impl TryFrom<RequestedOptions> for PredictionOptions {
    type Error = FieldError;

    fn try_from(requested: RequestedOptions) -> Result<Self, FieldError> {
        let RequestedOptions {
            noise,
            models,
            input,
            initial_heading,
            initial_heading_sd,
            every,
            confidence,
            localization,
            read,
        } = requested;
        noise.validate().map_err(|e| e.under("/noise"))?;
        validate_models(&models).map_err(|e| e.under("/models"))?;
        if let Some(h) = initial_heading {
            if !h.is_finite() {
                return Err(FieldError::new("/initial_heading", "must be a finite number"));
            }
        }
        check_sd("/initial_heading_sd", initial_heading_sd)?;
        if every == 0 {
            return Err(FieldError::new("/every", "must be at least 1"));
        }
        if !(confidence > 0.0 && confidence < 1.0) {
            return Err(FieldError::new("/confidence", "must be strictly between 0 and 1"));
        }
        let localization = localization.thresholds().map_err(|e| e.under("/localization"))?;
        Ok(PredictionOptions {
            noise,
            models,
            input,
            initial_heading,
            initial_heading_sd,
            every,
            confidence,
            localization,
            read,
            source: ReadReport::default(),
        })
    }
}

/// Everything besides the trajectory that a prediction needs, validated: outside the core only
/// `TryFrom<RequestedOptions>` builds one (the default is valid too), so no entry point runs
/// a model on an unchecked option.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionOptions {
    pub(crate) noise: NoiseSpec,
    pub(crate) models: Vec<ModelKind>,
    pub(crate) input: InputKind,
    /// Initial heading psi0 (rad); `None` takes the trajectory's own, else 0.
    pub(crate) initial_heading: Option<f64>,
    /// sd of the initial heading error (rad, Gaussian).
    pub(crate) initial_heading_sd: f64,
    /// Report every k-th step (1-based k, 2k, …) and always the last.
    pub(crate) every: usize,
    /// Confidence of the error ellipses, in (0, 1).
    pub(crate) confidence: f64,
    /// Scale and thresholds of the localization sizes.
    pub(crate) localization: LocalizationThresholds,
    /// How a file input is read.
    pub(crate) read: ReadOptions,
    /// What reading the input did (format, plane, dropped records), echoed in the response.
    pub(crate) source: ReadReport,
}

/// What the default request asks for (taken as it is: those values are valid).
impl Default for PredictionOptions {
    fn default() -> Self {
        let RequestedOptions {
            noise,
            models,
            input,
            initial_heading,
            initial_heading_sd,
            every,
            confidence,
            localization: _,
            read,
        } = RequestedOptions::default();
        Self {
            noise,
            models,
            input,
            initial_heading,
            initial_heading_sd,
            every,
            confidence,
            localization: LocalizationThresholds::default(),
            read,
            source: ReadReport::default(),
        }
    }
}

impl PredictionOptions {
    pub fn noise(&self) -> &NoiseSpec {
        &self.noise
    }

    pub fn models(&self) -> &[ModelKind] {
        &self.models
    }

    pub fn input(&self) -> InputKind {
        self.input
    }

    pub fn initial_heading(&self) -> Option<f64> {
        self.initial_heading
    }

    pub fn initial_heading_sd(&self) -> f64 {
        self.initial_heading_sd
    }

    pub fn every(&self) -> usize {
        self.every
    }

    pub fn confidence(&self) -> f64 {
        self.confidence
    }

    pub fn localization(&self) -> &LocalizationThresholds {
        &self.localization
    }

    pub fn source(&self) -> &ReadReport {
        &self.source
    }

    /// The options with what reading their trajectory did, for a job's spec, which keeps it.
    /// Public though it sets a field: the report is an echo of the reading, not an option any
    /// check depends on.
    pub fn with_source(self, source: ReadReport) -> Self {
        Self { source, ..self }
    }

    /// Read `input` under these options (`on_bad_time`, `plane`, at most `max_steps` steps) and
    /// check the noise against it (a term that needs time needs a trajectory with time); the
    /// options come back with what the reading did. Errors point into the request body.
    pub fn read_trajectory(self, input: TrajectoryInput, max_steps: usize) -> Result<(Trajectory, Self), FieldError> {
        let (trajectory, source) =
            input.into_trajectory_with(max_steps, &self.read).map_err(FieldError::under_trajectory)?;
        resolve_noise(&self.noise, &trajectory).map_err(|e| e.under("/noise"))?;
        Ok((trajectory, Self { source, ..self }))
    }

    pub fn model_config(&self, trajectory: &Trajectory) -> ModelConfig {
        ModelConfig {
            distribution: self.noise.distribution,
            input: self.input,
            origin: Origin {
                heading: self.initial_heading.or(trajectory.initial_heading).unwrap_or(0.0),
                heading_sd: self.initial_heading_sd,
                position_cov: [[0.0; 2]; 2],
            },
            systematic: Systematic {
                // The whole trajectory is known: choose the quadrature for its duration.
                horizon_s: trajectory.t.as_ref().map_or(0.0, |t| t[t.len() - 1] - t[0]),
                ..self.noise.systematic()
            },
        }
    }
}

/// Whether 1-based `step` of `n` is reported at `every`: k, 2k, …, and always the last.
#[inline]
pub fn is_reported(step: usize, n: usize, every: usize) -> bool {
    step.is_multiple_of(every.max(1)) || step == n
}

/// The 1-based step numbers reported for `n` steps at `every`.
pub fn reported_steps(n: usize, every: usize) -> impl Iterator<Item = usize> {
    (1..=n).filter(move |&s| is_reported(s, n, every))
}

/// Columnar moments of one model at the reported steps.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelSeries {
    #[serde(flatten)]
    pub moments: MomentsSeries,
    pub ellipse: EllipseSeries,
    pub localization: LocalizationSeries,
}

/// A model's series reads as its moments (`series.var_x`), the ellipse and sizes beside them.
impl std::ops::Deref for ModelSeries {
    type Target = MomentsSeries;
    fn deref(&self) -> &MomentsSeries {
        &self.moments
    }
}

/// The error ellipse at each reported step.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EllipseSeries {
    /// Confidence level of the ellipse.
    pub confidence: f64,
    /// Semi-major axis (m).
    pub semi_major: Vec<f64>,
    /// Semi-minor axis (m).
    pub semi_minor: Vec<f64>,
    /// Angle of the major axis from +x (rad).
    pub orientation: Vec<f64>,
}

impl EllipseSeries {
    fn with_capacity(n: usize, confidence: f64) -> Self {
        let column = || Vec::with_capacity(n);
        Self { confidence, semi_major: column(), semi_minor: column(), orientation: column() }
    }

    fn push(&mut self, e: &Ellipse) {
        self.semi_major.push(e.semi_major);
        self.semi_minor.push(e.semi_minor);
        self.orientation.push(e.orientation);
    }
}

/// The nominal dead-reckoned pose at each reported step.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct NominalSeries {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub heading: Vec<f64>,
}

/// The reference (ground-truth) track at each reported step.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ReferenceSeries {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Fix quality of the reference where the file reports it (KITTI `posmode`); 0 is no fix,
    /// and its `x`, `y` are then a placeholder, not a measurement.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fix_quality: Option<Vec<u8>>,
    /// Points of the whole trajectory (not only the reported ones) without a usable fix.
    pub no_fix_points: usize,
    /// The runs of points without a fix over the whole trajectory, as `[first, last]` point
    /// numbers (0 the start, i the end of step i): the GPS outages, never interpolated across.
    pub gaps: Vec<[usize; 2]>,
}

/// A whole prediction, columnar: entry j of every array belongs to step `step[j]`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Prediction {
    /// Number of steps in the trajectory.
    pub steps: usize,
    /// The reported 1-based step numbers.
    pub step: Vec<usize>,
    /// Time (s) at the end of each reported step, from the trajectory's start; absent when the
    /// input knows no time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t: Option<Vec<f64>>,
    /// Distance travelled (m) up to the end of each reported step: the sum of the step lengths |v|
    /// (after a known `speed_scale` correction).
    pub distance: Vec<f64>,
    pub nominal: NominalSeries,
    pub reference: Option<ReferenceSeries>,
    pub models: BTreeMap<ModelKind, ModelSeries>,
    /// What a model left out of the request, e.g. the paper's model ignoring the systematic
    /// terms (it is kept as published, docs/math.md §3). Absent when there is nothing to say.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
    /// The settings used, defaults and detections resolved.
    pub settings: Settings,
}

/// The settings a prediction was made with, every default filled in: what to quote with a result.
/// Predictions and jobs echo this one type (built by [`Settings::resolved`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Settings {
    pub noise: NoiseSpec,
    pub models: Vec<ModelKind>,
    pub input: InputKind,
    /// The initial heading used (rad): the request's, else the file's, else 0.
    pub initial_heading: f64,
    /// sd of the initial heading error (rad).
    pub initial_heading_sd: f64,
    pub every: usize,
    pub confidence: f64,
    /// What reading the trajectory did: format, plane, dropped or merged records.
    pub source: ReadReport,
}

impl Settings {
    /// The settings of validated options, with the initial heading they resolved to (the
    /// request's, else the trajectory's, else 0).
    pub fn resolved(options: &PredictionOptions, initial_heading: f64) -> Self {
        Self {
            noise: options.noise,
            models: options.models.clone(),
            input: options.input,
            initial_heading,
            initial_heading_sd: options.initial_heading_sd,
            every: options.every.max(1),
            confidence: options.confidence,
            source: options.source,
        }
    }
}

impl ModelSeries {
    /// Room for `n` steps; a model with `cov_xy` also has the heading terms (only the paper's
    /// model lacks both).
    fn with_capacity(n: usize, has_cov: bool, confidence: f64, scale: f64) -> Self {
        Self {
            moments: MomentsSeries::with_columns(n, has_cov, has_cov),
            ellipse: EllipseSeries::with_capacity(n, confidence),
            localization: LocalizationSeries {
                scale,
                long_radius: Vec::with_capacity(n),
                lateral: Vec::with_capacity(n),
                long_radius_level: Vec::with_capacity(n),
                lateral_level: Vec::with_capacity(n),
            },
        }
    }

    fn record(&mut self, model: &impl MomentModel, confidence: f64, heading: f64, t: &LocalizationThresholds) {
        let m = model.moments();
        self.moments.push(&m);
        self.ellipse.push(&m.ellipse(confidence));
        let c = localization_check(&m, heading, t);
        let l = &mut self.localization;
        l.long_radius.push(c.size.long_radius);
        l.lateral.push(c.size.lateral);
        l.long_radius_level.push(c.long_radius_level.into());
        l.lateral_level.push(c.lateral_level.into());
    }
}

/// Run the requested models over the trajectory (already validated).
pub fn predict(trajectory: &Trajectory, options: &PredictionOptions) -> Prediction {
    Predictor::new(trajectory, options, &options.models, true).next_rows(usize::MAX)
}

/// The settings a prediction of `trajectory` with `options` is made with.
pub fn settings(trajectory: &Trajectory, options: &PredictionOptions) -> Settings {
    Settings::resolved(options, options.model_config(trajectory).origin.heading)
}

/// A prediction computed a part at a time, so that a large one never has to be held whole:
/// some of the models only, with or without the columns they share (step, time, distance,
/// nominal pose, reference), and a block of reported rows at a time. The parts are the same
/// numbers as [`predict`]'s: each model is propagated on its own, so leaving one out changes
/// no other.
pub struct Predictor<'a> {
    trajectory: &'a Trajectory,
    options: &'a PredictionOptions,
    noise_model: NoiseModel,
    models: Vec<Propagator>,
    /// Whether the rows carry the shared columns.
    shared: bool,
    nominal: DeadReckoner,
    travelled: f64,
    /// 0-based index of the next step to run.
    next: usize,
    settings: Settings,
}

impl<'a> Predictor<'a> {
    /// A run of `models` (a subset of the options', which the settings still name) over the
    /// trajectory, with the shared columns when `shared`.
    pub fn new(trajectory: &'a Trajectory, options: &'a PredictionOptions, models: &[ModelKind], shared: bool) -> Self {
        let config = options.model_config(trajectory);
        // Validated by `into_parts`; a caller that skipped it gets the white-noise terms it can have.
        let noise_model =
            resolve_noise(&options.noise, trajectory).unwrap_or_else(|_| NoiseModel::white(options.noise.step_noise()));
        let settings = settings(trajectory, options);
        Self {
            trajectory,
            options,
            noise_model,
            models: models.iter().map(|&kind| Propagator::new(kind, &config)).collect(),
            shared,
            nominal: DeadReckoner::new(0.0, 0.0, config.origin.heading),
            travelled: 0.0,
            next: 0,
            settings,
        }
    }

    /// The settings the prediction is made with (the same in every part).
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Whether every step has run.
    pub fn is_done(&self) -> bool {
        self.next >= self.trajectory.len()
    }

    /// Reported rows among the first `steps` steps.
    fn reported_up_to(&self, steps: usize) -> usize {
        let (n, every) = (self.trajectory.len(), self.settings.every);
        steps / every + usize::from(steps == n && !n.is_multiple_of(every))
    }

    /// Run on until `rows` more rows are reported (or the trajectory ends): those rows, with
    /// the notes and settings of the whole prediction.
    pub fn next_rows(&mut self, rows: usize) -> Prediction {
        let n = self.trajectory.len();
        let every = self.settings.every;
        let capacity = (self.reported_up_to(n) - self.reported_up_to(self.next)).min(rows);
        let options = self.options;
        let mut series: Vec<ModelSeries> = self
            .models
            .iter()
            .map(|m| {
                let has_cov = m.kind() != ModelKind::Paper;
                ModelSeries::with_capacity(capacity, has_cov, options.confidence, options.localization.scale)
            })
            .collect();
        let columns = if self.shared { capacity } else { 0 };
        let mut out = Prediction {
            steps: n,
            step: Vec::with_capacity(columns),
            distance: Vec::with_capacity(columns),
            nominal: NominalSeries {
                x: Vec::with_capacity(columns),
                y: Vec::with_capacity(columns),
                heading: Vec::with_capacity(columns),
            },
            ..Default::default()
        };
        let mut reported = 0;
        while reported < capacity && self.next < n {
            let (step, noise) = resolved_step(self.trajectory, self.next, &self.noise_model);
            self.nominal.push(&step);
            self.travelled += step.v.abs();
            for model in &mut self.models {
                model.push(&step, &noise);
            }
            self.next += 1;
            let number = self.next;
            if is_reported(number, n, every) {
                reported += 1;
                if self.shared {
                    out.step.push(number);
                    out.distance.push(self.travelled);
                    out.nominal.x.push(self.nominal.x);
                    out.nominal.y.push(self.nominal.y);
                    out.nominal.heading.push(self.nominal.heading);
                }
                for (model, s) in self.models.iter().zip(&mut series) {
                    s.record(model, options.confidence, self.nominal.heading, &options.localization);
                }
            }
        }
        if self.shared {
            let trajectory = self.trajectory;
            out.t = trajectory.t.as_ref().map(|t| out.step.iter().map(|&s| t[s] - t[0]).collect());
            out.reference = trajectory.reference.as_ref().map(|r| ReferenceSeries {
                x: out.step.iter().map(|&s| r.x[s]).collect(),
                y: out.step.iter().map(|&s| r.y[s]).collect(),
                fix_quality: r.fix_quality.as_ref().map(|q| out.step.iter().map(|&s| q[s]).collect()),
                no_fix_points: r.no_fix_count(),
                gaps: r.no_fix_runs().into_iter().map(|(a, b)| [a, b]).collect(),
            });
        }
        out.models = self.models.iter().map(Propagator::kind).zip(series).collect();
        out.notes = model_notes(&options.models, &options.noise);
        out.settings = self.settings.clone();
        out
    }
}

impl Prediction {
    /// The JSON pointer (into the response) of the first non-finite number, looking at the
    /// nominal pose, then each model in turn, column by column.
    pub fn non_finite(&self) -> Option<String> {
        fn first(name: &str, values: &[f64]) -> Option<String> {
            values.iter().position(|x| !x.is_finite()).map(|i| format!("{name}/{i}"))
        }
        let n = &self.nominal;
        first("/nominal/x", &n.x)
            .or_else(|| first("/nominal/y", &n.y))
            .or_else(|| first("/nominal/heading", &n.heading))
            .or_else(|| {
                self.models.iter().find_map(|(kind, s)| {
                    let at = format!("/models/{}", kind.name());
                    let e = &s.ellipse;
                    first(&format!("{at}/mean_x"), &s.mean_x)
                        .or_else(|| first(&format!("{at}/mean_y"), &s.mean_y))
                        .or_else(|| first(&format!("{at}/var_x"), &s.var_x))
                        .or_else(|| first(&format!("{at}/var_y"), &s.var_y))
                        .or_else(|| s.cov_xy.as_deref().and_then(|c| first(&format!("{at}/cov_xy"), c)))
                        .or_else(|| first(&format!("{at}/ellipse/semi_major"), &e.semi_major))
                        .or_else(|| first(&format!("{at}/ellipse/semi_minor"), &e.semi_minor))
                        .or_else(|| first(&format!("{at}/ellipse/orientation"), &e.orientation))
                })
            })
    }
}

/// The models of a request in the order a prediction's `models` map lists them.
fn models_in_order(options: &PredictionOptions) -> std::collections::BTreeSet<ModelKind> {
    options.models.iter().copied().collect()
}

/// [`Prediction::non_finite`] of the whole prediction, computed a part at a time (the shared
/// columns, then one model at a time), so that at most one model's columns are held.
pub fn first_non_finite(trajectory: &Trajectory, options: &PredictionOptions) -> Option<String> {
    let shared = Predictor::new(trajectory, options, &[], true).next_rows(usize::MAX).non_finite();
    shared.or_else(|| {
        models_in_order(options)
            .into_iter()
            .find_map(|kind| Predictor::new(trajectory, options, &[kind], false).next_rows(usize::MAX).non_finite())
    })
}

/// Why an answer was not written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The number at this JSON pointer (into the answer, as [`Prediction::non_finite`] names
    /// it) is not finite; found before the first byte was written.
    #[error("{0} is not finite")]
    NonFinite(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Bytes of the columns of the whole prediction of `trajectory` with `options` (the shared
/// columns and, per model, 10 `f64` and 2 one-byte levels a reported row): what the writers
/// below hold to run the models once.
pub fn prediction_bytes(trajectory: &Trajectory, options: &PredictionOptions) -> u64 {
    let rows = trajectory.len().div_ceil(options.every.max(1)) as u64;
    let reference = trajectory.reference.as_ref();
    let shared = 8 * (5 + u64::from(trajectory.t.is_some()) + 2 * u64::from(reference.is_some()))
        + u64::from(reference.is_some_and(|r| r.fix_quality.is_some()));
    rows.saturating_mul(shared + 82 * options.models.len() as u64)
}

/// The whole prediction when its columns fit in `hold_bytes` ([`prediction_bytes`]): the models
/// run once, and a non-finite number is refused before anything is written. `None` when it
/// does not fit; the caller then goes a part at a time.
fn whole_if_it_fits(
    trajectory: &Trajectory,
    options: &PredictionOptions,
    hold_bytes: u64,
) -> Result<Option<Prediction>, WriteError> {
    if prediction_bytes(trajectory, options) > hold_bytes {
        return Ok(None);
    }
    let whole = predict(trajectory, options);
    match whole.non_finite() {
        Some(pointer) => Err(WriteError::NonFinite(pointer)),
        None => Ok(Some(whole)),
    }
}

/// `serde_json::to_vec(&predict(trajectory, options))`, byte for byte, written a part at a time
/// (the shared columns, then each model's), each part dropped once written, after a check that
/// every number is finite (JSON has none other). When the whole prediction's columns fit in
/// `hold_bytes`, the models run once, all together, and the check is on what is written.
/// Otherwise at most one model's columns are held (a whole prediction of 5 M steps and one
/// model is about 600 MB; one part is at most 410 MB), and each model runs twice: once for the
/// check ([`first_non_finite`]), once to write.
pub fn write_json(
    trajectory: &Trajectory,
    options: &PredictionOptions,
    hold_bytes: u64,
    out: &mut impl std::io::Write,
) -> Result<(), WriteError> {
    let (shared, mut models) = match whole_if_it_fits(trajectory, options, hold_bytes)? {
        Some(mut whole) => {
            let models = std::mem::take(&mut whole.models);
            (whole, Some(models))
        }
        None => {
            if let Some(pointer) = first_non_finite(trajectory, options) {
                return Err(WriteError::NonFinite(pointer));
            }
            (Predictor::new(trajectory, options, &[], true).next_rows(usize::MAX), None)
        }
    };
    let Prediction { steps, step, t, distance, nominal, reference, models: _, notes, settings } = shared;
    out.write_all(b"{\"steps\":")?;
    json(&mut *out, &steps)?;
    out.write_all(b",\"step\":")?;
    json(&mut *out, &step)?;
    drop(step);
    if let Some(t) = t {
        out.write_all(b",\"t\":")?;
        json(&mut *out, &t)?;
    }
    out.write_all(b",\"distance\":")?;
    json(&mut *out, &distance)?;
    drop(distance);
    out.write_all(b",\"nominal\":")?;
    json(&mut *out, &nominal)?;
    drop(nominal);
    out.write_all(b",\"reference\":")?;
    json(&mut *out, &reference)?;
    drop(reference);
    out.write_all(b",\"models\":{")?;
    for (i, kind) in models_in_order(options).into_iter().enumerate() {
        if i > 0 {
            out.write_all(b",")?;
        }
        json(&mut *out, &kind)?;
        out.write_all(b":")?;
        let series = match &mut models {
            Some(models) => models.remove(&kind),
            None => Predictor::new(trajectory, options, &[kind], false).next_rows(usize::MAX).models.remove(&kind),
        };
        json(&mut *out, &series.unwrap_or_default())?;
    }
    out.write_all(b"}")?;
    if !notes.is_empty() {
        out.write_all(b",\"notes\":")?;
        json(&mut *out, &notes)?;
    }
    out.write_all(b",\"settings\":")?;
    json(&mut *out, &settings)?;
    out.write_all(b"}")?;
    Ok(())
}

/// Write `value` as JSON (what `serde_json::to_writer` writes).
fn json(out: &mut impl std::io::Write, value: &impl Serialize) -> std::io::Result<()> {
    serde_json::to_writer(out, value).map_err(std::io::Error::from)
}

/// Rows of a streamed CSV run at a time (a few MB of columns at most).
const CSV_BLOCK_ROWS: usize = 4096;

/// [`write_csv`] of the whole prediction, byte for byte, after the same check as
/// [`write_json`]'s: the whole prediction, its models run once, when it fits in `hold_bytes`;
/// otherwise computed and written a block of rows at a time, so that nothing of its size is
/// held, after a check pass.
pub fn stream_csv(
    trajectory: &Trajectory,
    options: &PredictionOptions,
    hold_bytes: u64,
    out: &mut impl std::io::Write,
) -> Result<(), WriteError> {
    if let Some(whole) = whole_if_it_fits(trajectory, options, hold_bytes)? {
        return Ok(write_csv(&whole, out)?);
    }
    if let Some(pointer) = first_non_finite(trajectory, options) {
        return Err(WriteError::NonFinite(pointer));
    }
    let mut run = Predictor::new(trajectory, options, &options.models, true);
    let block = run.next_rows(CSV_BLOCK_ROWS);
    write_csv_header(&block, out)?;
    write_csv_rows(&block, out)?;
    while !run.is_done() {
        write_csv_rows(&run.next_rows(CSV_BLOCK_ROWS), out)?;
    }
    Ok(())
}

/// The CSV of a prediction, one row per reported step, shared by `POST /v1/predictions`
/// (`Accept: text/csv`) and `driftcast predict`. The header names carry the units:
/// `step`, `t_s` (when the input has time), `distance_m`, the nominal pose `x_m, y_m,
/// heading_rad`, the reference `ref_x_m, ref_y_m` (when the input has one), then per model
/// (`exact_`, `paper_`, `linearized_`) `mean_x_m, mean_y_m, var_x_m2, var_y_m2, cov_xy_m2`,
/// the heading terms `mean_heading_rad, var_heading_rad2, cov_x_heading_m_rad,
/// cov_y_heading_m_rad` (cov_xy and the heading terms empty for the paper's model, which has
/// none), the ellipse at the prediction's confidence
/// `ellipse95_semi_major_m, ellipse95_semi_minor_m, ellipse95_orientation_rad` (95 for 0.95),
/// and the localization sizes `long_radius_m, lateral_m`. Numbers are written in full
/// (shortest round-trip form).
pub fn write_csv(p: &Prediction, out: &mut impl std::io::Write) -> std::io::Result<()> {
    write_csv_header(p, out)?;
    write_csv_rows(p, out)
}

/// The header line of [`write_csv`].
fn write_csv_header(p: &Prediction, out: &mut impl std::io::Write) -> std::io::Result<()> {
    // The confidence in percent, to 4 decimals (0.9973 → 99_73: '.' would read as a separator).
    let percent = (p.settings.confidence * 1e6).round() / 1e4;
    let level = format!("ellipse{percent}").replace('.', "_");
    let mut header = vec!["step".to_owned()];
    if p.t.is_some() {
        header.push("t_s".into());
    }
    header.extend(["distance_m", "x_m", "y_m", "heading_rad"].map(String::from));
    if p.reference.is_some() {
        header.extend(["ref_x_m".into(), "ref_y_m".into()]);
    }
    for kind in p.models.keys() {
        let name = kind.name();
        for col in MomentsSeries::CSV_COLUMNS {
            header.push(format!("{name}_{col}"));
        }
        for col in ["semi_major_m", "semi_minor_m", "orientation_rad"] {
            header.push(format!("{name}_{level}_{col}"));
        }
        header.extend([format!("{name}_long_radius_m"), format!("{name}_lateral_m")]);
    }
    writeln!(out, "{}", header.join(","))
}

/// The rows of [`write_csv`].
fn write_csv_rows(p: &Prediction, out: &mut impl std::io::Write) -> std::io::Result<()> {
    let mut row = String::new();
    for j in 0..p.step.len() {
        use std::fmt::Write as _;
        row.clear();
        let _ = write!(row, "{}", p.step[j]);
        if let Some(t) = &p.t {
            let _ = write!(row, ",{}", t[j]);
        }
        let _ = write!(row, ",{},{},{},{}", p.distance[j], p.nominal.x[j], p.nominal.y[j], p.nominal.heading[j]);
        if let Some(r) = &p.reference {
            let _ = write!(row, ",{},{}", r.x[j], r.y[j]);
        }
        for s in p.models.values() {
            let _ = s.write_csv_fields(j, &mut row);
            let e = &s.ellipse;
            let _ = write!(
                row,
                ",{},{},{},{},{}",
                e.semi_major[j],
                e.semi_minor[j],
                e.orientation[j],
                s.localization.long_radius[j],
                s.localization.lateral[j]
            );
        }
        writeln!(out, "{row}")?;
    }
    Ok(())
}

/// The caveats of a model list for a noise spec (shared with jobs and the stream).
pub fn model_notes(models: &[ModelKind], noise: &NoiseSpec) -> Vec<String> {
    let mut notes = Vec::new();
    if models.contains(&ModelKind::Paper) && !noise.systematic().is_zero() {
        notes.push(
            "paper: ignores speed_scale_sd and yaw_rate_bias_sd (the published model has no \
             systematic terms; docs/math.md §3)"
                .to_owned(),
        );
    }
    notes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reports_every_kth_and_the_last_step() {
        assert_eq!(reported_steps(7, 3).collect::<Vec<_>>(), vec![3, 6, 7]);
        assert_eq!(reported_steps(6, 3).collect::<Vec<_>>(), vec![3, 6]);
        assert_eq!(reported_steps(2, 1).collect::<Vec<_>>(), vec![1, 2]);
    }

    #[test]
    fn prediction_arrays_are_aligned_with_the_reported_steps() {
        let t = Trajectory { v: vec![1.0; 10], theta: vec![0.1; 10], beta: vec![0.0; 10], ..Default::default() };
        let options = PredictionOptions { models: ModelKind::ALL.to_vec(), every: 4, ..Default::default() };
        let p = predict(&t, &options);
        assert_eq!(p.step, vec![4, 8, 10]);
        for (kind, s) in &p.models {
            assert_eq!(s.var_x.len(), 3, "{kind:?}");
            assert_eq!(s.cov_xy.is_some(), *kind != ModelKind::Paper);
        }
        assert!((p.nominal.heading[2] - 1.0).abs() < 1e-12);
        assert_eq!(p.distance, vec![4.0, 8.0, 10.0]);
        assert_eq!(p.t, None);
    }

    /// Trajectories and options that exercise every optional part of a prediction: time, a
    /// reference with fix quality, notes, each model alone and all three, `every` that does and
    /// does not divide the steps.
    fn cases() -> Vec<(Trajectory, PredictionOptions)> {
        let n = 10_007;
        let plain = Trajectory {
            v: (0..n).map(|i| 1.0 + 0.01 * (i % 7) as f64).collect(),
            theta: (0..n).map(|i| 1e-3 * ((i % 13) as f64 - 6.0)).collect(),
            beta: vec![0.0; n],
            ..Default::default()
        };
        let rich = Trajectory {
            t: Some((0..=n).map(|i| 0.1 * i as f64).collect()),
            reference: Some(crate::formats::ReferenceTrack {
                x: (0..=n).map(|i| i as f64).collect(),
                y: (0..=n).map(|i| 0.5 * i as f64).collect(),
                fix_quality: Some((0..=n).map(|i| (i % 3) as u8).collect()),
                ..Default::default()
            }),
            initial_heading: Some(0.3),
            ..plain.clone()
        };
        let systematic = NoiseSpec { speed_scale_sd: 0.01, yaw_rate_bias_sd: 1e-4, ..Default::default() };
        let mut cases = Vec::new();
        for (trajectory, every) in [(&plain, 1), (&plain, 4096), (&rich, 3), (&rich, n)] {
            for models in [vec![ModelKind::Exact], vec![ModelKind::Linearized, ModelKind::Paper, ModelKind::Exact]] {
                let options = PredictionOptions { models, every, noise: systematic, ..Default::default() };
                cases.push((trajectory.clone(), options));
            }
        }
        cases.push((plain, PredictionOptions { models: vec![ModelKind::Paper], ..Default::default() }));
        cases
    }

    #[test]
    fn the_json_written_in_parts_is_the_whole_predictions_json_byte_for_byte() {
        for (trajectory, options) in cases() {
            let whole = serde_json::to_vec(&predict(&trajectory, &options)).unwrap();
            for hold_bytes in [0, u64::MAX] {
                let mut parts = Vec::new();
                write_json(&trajectory, &options, hold_bytes, &mut parts).unwrap();
                assert!(parts == whole, "models {:?}, every {}, hold {hold_bytes}", options.models, options.every);
            }
        }
    }

    #[test]
    fn the_csv_written_in_blocks_is_the_whole_predictions_csv_byte_for_byte() {
        for (trajectory, options) in cases() {
            let mut whole = Vec::new();
            write_csv(&predict(&trajectory, &options), &mut whole).unwrap();
            for hold_bytes in [0, u64::MAX] {
                let mut blocks = Vec::new();
                stream_csv(&trajectory, &options, hold_bytes, &mut blocks).unwrap();
                assert!(blocks == whole, "models {:?}, every {}, hold {hold_bytes}", options.models, options.every);
            }
        }
    }

    #[test]
    fn the_first_non_finite_number_is_found_part_by_part_as_in_the_whole() {
        let (mut trajectory, _) = cases().swap_remove(0);
        let options = PredictionOptions { models: ModelKind::ALL.to_vec(), ..Default::default() };
        assert_eq!(first_non_finite(&trajectory, &options), None);
        // A step of 1e200 m overflows the variances (σ_v² ~ 1e398) but not the nominal pose.
        trajectory.v[5000] = 1e200;
        let found = first_non_finite(&trajectory, &options);
        assert!(found.as_deref().is_some_and(|p| p.starts_with("/models/exact/")), "{found:?}");
        assert_eq!(found, predict(&trajectory, &options).non_finite());
        trajectory.v[7000] = 1e308;
        trajectory.v[7001] = 1e308;
        let found = first_non_finite(&trajectory, &options);
        assert_eq!(found.as_deref(), Some("/nominal/x/7001"));
        assert_eq!(found, predict(&trajectory, &options).non_finite());
    }

    /// Held whole or written a part at a time, the writers refuse the same first non-finite
    /// number, and write nothing before they do.
    #[test]
    fn the_writers_refuse_a_non_finite_number_before_writing_held_whole_or_not() {
        let (mut trajectory, _) = cases().swap_remove(0);
        let options = PredictionOptions { models: ModelKind::ALL.to_vec(), ..Default::default() };
        for (at, v) in [(5000, 1e200), (7001, 1e308)] {
            trajectory.v[at] = v;
            if at == 7001 {
                trajectory.v[7000] = 1e308;
            }
            let want = first_non_finite(&trajectory, &options).expect("an overflow");
            for hold_bytes in [0, u64::MAX] {
                let mut json = Vec::new();
                match write_json(&trajectory, &options, hold_bytes, &mut json) {
                    Err(WriteError::NonFinite(p)) => assert_eq!(p, want, "hold {hold_bytes}"),
                    other => panic!("hold {hold_bytes}: {other:?}"),
                }
                let mut csv = Vec::new();
                match stream_csv(&trajectory, &options, hold_bytes, &mut csv) {
                    Err(WriteError::NonFinite(p)) => assert_eq!(p, want, "hold {hold_bytes}"),
                    other => panic!("hold {hold_bytes}: {other:?}"),
                }
                assert!(json.is_empty() && csv.is_empty(), "hold {hold_bytes}: written before the refusal");
            }
        }
    }

    #[test]
    fn prediction_bytes_counts_the_shared_columns_and_each_models() {
        let (plain, rich) = (cases().swap_remove(0).0, cases().swap_remove(4).0);
        let options = |models: Vec<ModelKind>, every| PredictionOptions { models, every, ..Default::default() };
        // 10 007 steps: 10 007 rows at every step, 3 at every 4096 (the last step is reported).
        assert_eq!(prediction_bytes(&plain, &options(vec![ModelKind::Exact], 1)), 10_007 * (40 + 82));
        assert_eq!(prediction_bytes(&plain, &options(ModelKind::ALL.to_vec(), 4096)), 3 * (40 + 3 * 82));
        // Time (8 B) and a reference with its fix quality (17 B) a row.
        assert_eq!(prediction_bytes(&rich, &options(vec![ModelKind::Exact], 1)), 10_007 * (40 + 25 + 82));
    }

    #[test]
    fn the_csv_has_units_time_distance_and_a_column_per_model_quantity() {
        let t = Trajectory {
            v: vec![1.0, -2.0, 1.5],
            theta: vec![0.1; 3],
            beta: vec![0.0; 3],
            t: Some(vec![10.0, 10.5, 11.0, 11.25]),
            ..Default::default()
        };
        let options = PredictionOptions { models: vec![ModelKind::Exact, ModelKind::Paper], ..Default::default() };
        let p = predict(&t, &options);
        let mut csv = Vec::new();
        write_csv(&p, &mut csv).unwrap();
        let csv = String::from_utf8(csv).unwrap();
        let lines: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
        let header = &lines[0];
        assert_eq!(header[..6], ["step", "t_s", "distance_m", "x_m", "y_m", "heading_rad"]);
        assert!(header.contains(&"exact_var_x_m2") && header.contains(&"paper_ellipse95_semi_major_m"), "{header:?}");
        assert_eq!(lines.len(), 4);
        assert!(lines.iter().all(|l| l.len() == header.len()));
        let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let last = &lines[3];
        assert_eq!(last[column("t_s")], "1.25");
        assert_eq!(last[column("distance_m")], "4.5");
        assert_eq!(last[column("paper_cov_xy_m2")], "");
        assert_eq!(last[column("exact_var_y_m2")], p.models[&ModelKind::Exact].var_y[2].to_string());
    }
}
