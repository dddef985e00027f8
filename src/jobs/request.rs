//! A job's domain type, [`JobSpec`]: what a validated [`JobRequest`] becomes, what a worker
//! runs and what the store keeps; and what it will still write.

use serde::{Deserialize, Serialize};

use crate::formats::json::FieldError;
use crate::formats::{ReadOptions, ReadReport, Trajectory};
use crate::model::{InputKind, ModelKind};
use crate::predict::{NoiseSpec, PredictionOptions, RequestedOptions, Settings};
use crate::wire::JobRequest;

/// A job request after validation: what the worker runs. Stored as JSON. Outside the store's
/// read-back (which checks its options again), only [`JobRequest::into_spec`] builds one, and
/// only the jobs layer reads its fields.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobSpec {
    pub(super) v: Vec<f64>,
    pub(super) theta: Vec<f64>,
    pub(super) beta: Vec<f64>,
    pub(super) sigma_v: Option<Vec<f64>>,
    pub(super) sigma_theta: Option<Vec<f64>>,
    pub(super) sigma_beta: Option<Vec<f64>>,
    /// Pose times (s), `steps + 1`, when the trajectory has them.
    #[serde(default)]
    pub(super) t: Option<Vec<f64>>,
    pub(super) initial_heading: f64,
    pub(super) initial_heading_sd: f64,
    pub(super) noise: NoiseSpec,
    pub(super) models: Vec<ModelKind>,
    pub(super) every: usize,
    pub(super) confidence: f64,
    pub(super) runs: u64,
    pub(super) seed: u64,
    pub(super) evaluate_measured: bool,
    pub(super) callback_url: Option<String>,
    /// What reading the trajectory did (format, plane, dropped records); empty in the specs
    /// of jobs stored before it was kept.
    #[serde(default)]
    pub(super) source: ReadReport,
}

/// The fields of a stored [`JobSpec`] that its settings are made of, read without its columns
/// (a job's trajectory can be millions of numbers; a job's view needs only these).
#[derive(Deserialize)]
struct StoredSettings {
    initial_heading: f64,
    initial_heading_sd: f64,
    noise: NoiseSpec,
    models: Vec<ModelKind>,
    every: usize,
    confidence: f64,
    #[serde(default)]
    source: ReadReport,
}

impl StoredSettings {
    /// The options the models run with (the simulation's true path is their input), checked
    /// again as they are read back: a row another build wrote is not trusted blindly.
    fn options(self) -> Result<PredictionOptions, String> {
        let requested = RequestedOptions {
            noise: self.noise,
            models: self.models,
            input: InputKind::Reference,
            initial_heading: Some(self.initial_heading),
            initial_heading_sd: self.initial_heading_sd,
            every: self.every,
            confidence: self.confidence,
            ..Default::default()
        };
        PredictionOptions::try_from(requested)
            .map(|options| options.with_source(self.source))
            .map_err(|e| format!("the stored spec is invalid at {}: {}", e.pointer, e.message))
    }
}

/// The settings of the job whose stored spec (JSON) this is.
pub fn stored_settings(spec_json: &str) -> Result<Settings, String> {
    let stored: StoredSettings = serde_json::from_str(spec_json).map_err(|e| e.to_string())?;
    let initial_heading = stored.initial_heading;
    Ok(Settings::resolved(&stored.options()?, initial_heading))
}

impl JobSpec {
    pub fn trajectory(&self) -> Trajectory {
        Trajectory {
            v: self.v.clone(),
            theta: self.theta.clone(),
            beta: self.beta.clone(),
            sigmas: crate::formats::StepSigmas {
                sigma_v: self.sigma_v.clone(),
                sigma_theta: self.sigma_theta.clone(),
                sigma_beta: self.sigma_beta.clone(),
            },
            initial_heading: Some(self.initial_heading),
            reference: None,
            t: self.t.clone(),
        }
    }

    pub fn options(&self) -> Result<PredictionOptions, String> {
        StoredSettings {
            initial_heading: self.initial_heading,
            initial_heading_sd: self.initial_heading_sd,
            noise: self.noise,
            models: self.models.clone(),
            every: self.every,
            confidence: self.confidence,
            source: self.source,
        }
        .options()
    }

    /// The resolved settings, as a prediction echoes them.
    pub fn settings(&self) -> Result<Settings, String> {
        Ok(Settings::resolved(&self.options()?, self.initial_heading))
    }

    pub fn steps(&self) -> usize {
        self.v.len()
    }

    /// The bytes the job will still write to the store once accepted: see [`storage_needed`].
    pub fn storage_needed(&self) -> u64 {
        let reported = (self.steps() as u64).div_ceil(self.every.max(1) as u64);
        storage_needed(reported, self.models.len() as u64, self.evaluate_measured)
    }
}

/// The bytes a job with `reported` reported steps and `models` models will still write to the
/// store once accepted: its largest checkpoint and its result, each counted twice (the row in
/// the database file, and its pages in the write-ahead log until they are copied back). A
/// checkpoint holds 9 u64 per reported step (the five position and four heading sums, at most 21
/// bytes each in JSON), and 5 per model in the measured-input phase; the result's sizes per reported step were measured
/// on real jobs and rounded up (`tests/api/jobs.rs`, the storage-estimate test).
pub fn storage_needed(reported: u64, models: u64, evaluate_measured: bool) -> u64 {
    let measured_models = if evaluate_measured { models } else { 0 };
    let checkpoint = 512 + 189 * reported + 105 * reported * measured_models;
    let result = RESULT_BYTES
        + reported * (RESULT_BYTES_PER_STEP + models * RESULT_BYTES_PER_STEP_AND_MODEL)
        + reported * measured_models * RESULT_BYTES_PER_STEP_AND_MEASURED_MODEL;
    2 * (checkpoint + result)
}

/// A result's size: a fixed part, then per reported step (the Monte Carlo columns), per step
/// and model (its prediction, ellipse and comparison), and per step and model evaluated on
/// measured input. Measured on drive 0033 (1 594 steps; five shapes, see [`storage_needed`]):
/// about 650 B, 140 B, 268 B and 169 B; each is taken about 25 % larger, as the JSON of a
/// float is up to 24 characters and most are 18 to 20.
const RESULT_BYTES: u64 = 2_048;
// With the heading terms (issue 25): four more Monte Carlo columns per step, and per model four
// more columns and three more comparison columns.
const RESULT_BYTES_PER_STEP: u64 = 270;
const RESULT_BYTES_PER_STEP_AND_MODEL: u64 = 480;
const RESULT_BYTES_PER_STEP_AND_MEASURED_MODEL: u64 = 210;

/// Limits a job must respect.
#[derive(Debug, Clone)]
pub struct JobLimits {
    pub max_steps: usize,
    pub max_runs: u64,
    pub max_sample_steps: u64,
    pub callback_allow_hosts: Vec<String>,
}

impl JobRequest {
    /// Validate and resolve defaults (a missing seed is drawn here, so it can be returned).
    pub fn into_spec(self, limits: &JobLimits) -> Result<JobSpec, FieldError> {
        let options = PredictionOptions::try_from(RequestedOptions {
            noise: self.noise,
            models: self.models,
            input: InputKind::Reference,
            initial_heading: self.initial_heading,
            initial_heading_sd: self.initial_heading_sd,
            every: self.every,
            confidence: self.confidence,
            read: ReadOptions { on_bad_time: self.on_bad_time, plane: self.plane },
            ..Default::default()
        })?;
        if self.runs < 2 {
            return Err(FieldError::new("/runs", "at least 2 runs are needed for a variance"));
        }
        if self.runs > limits.max_runs {
            return Err(FieldError::new(
                "/runs",
                format!("{} runs is over the limit of {}", self.runs, limits.max_runs),
            ));
        }
        if let Some(url) = &self.callback_url {
            super::callback::check_url(url, &limits.callback_allow_hosts)?;
        }
        let (t, options) = options.read_trajectory(self.trajectory, limits.max_steps)?;
        let sample_steps = self.runs.saturating_mul(t.len() as u64);
        if sample_steps > limits.max_sample_steps {
            return Err(FieldError::new(
                "/runs",
                format!(
                    "{} runs × {} steps = {sample_steps} sample-steps is over the budget of {}",
                    self.runs,
                    t.len(),
                    limits.max_sample_steps
                ),
            ));
        }
        let initial_heading = options.initial_heading().or(t.initial_heading).unwrap_or(0.0);
        let spec = JobSpec {
            v: t.v,
            theta: t.theta,
            beta: t.beta,
            sigma_v: t.sigmas.sigma_v,
            sigma_theta: t.sigmas.sigma_theta,
            sigma_beta: t.sigmas.sigma_beta,
            t: t.t,
            initial_heading,
            initial_heading_sd: options.initial_heading_sd(),
            noise: *options.noise(),
            models: options.models().to_vec(),
            every: options.every(),
            confidence: options.confidence(),
            runs: self.runs,
            seed: self.seed.unwrap_or_else(rand::random),
            evaluate_measured: self.evaluate_measured,
            callback_url: self.callback_url,
            source: *options.source(),
        };
        check_magnitudes(&spec)?;
        Ok(spec)
    }
}

/// The largest magnitude of a job's steps, sds and heading: far beyond any vehicle, and small
/// enough that no sum of squares of the simulation overflows (JSON has no infinity).
const MAX_MAGNITUDE: f64 = 1e9;

/// Every step, sd and heading of `spec` within ±[`MAX_MAGNITUDE`]; errors point into the request.
fn check_magnitudes(spec: &JobSpec) -> Result<(), FieldError> {
    let columns = [
        ("/trajectory/v", Some(&spec.v)),
        ("/trajectory/theta", Some(&spec.theta)),
        ("/trajectory/beta", Some(&spec.beta)),
        ("/trajectory/sigma_v", spec.sigma_v.as_ref()),
        ("/trajectory/sigma_theta", spec.sigma_theta.as_ref()),
        ("/trajectory/sigma_beta", spec.sigma_beta.as_ref()),
    ];
    for (pointer, values) in columns {
        if let Some(i) = values.and_then(|v| v.iter().position(|x| x.abs() > MAX_MAGNITUDE)) {
            return Err(FieldError::new(format!("{pointer}/{i}"), format!("must be within ±{MAX_MAGNITUDE:e}")));
        }
    }
    let n = &spec.noise;
    for (pointer, x) in [
        ("/noise/sigma_v", n.sigma_v),
        ("/noise/sigma_theta", n.sigma_theta),
        ("/noise/sigma_beta", n.sigma_beta),
        ("/initial_heading", spec.initial_heading),
        ("/initial_heading_sd", spec.initial_heading_sd),
    ] {
        if x.abs() > MAX_MAGNITUDE {
            return Err(FieldError::new(pointer, format!("must be within ±{MAX_MAGNITUDE:e}")));
        }
    }
    Ok(())
}
