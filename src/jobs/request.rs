//! What a Monte Carlo job is asked to do, and what it answers.

use serde::{Deserialize, Serialize};

use crate::formats::json::{FieldError, TrajectoryInput};
use crate::formats::ReadReport;
use crate::formats::Trajectory;
use crate::model::{InputKind, ModelKind};
use crate::predict::{default_confidence, default_every, NoiseSpec, PredictionOptions, RequestedOptions, Settings};

/// The body of `POST /v1/jobs`: a prediction request's fields plus the Monte Carlo set-up.
/// The trajectory is the true path; each run adds noise to it and dead-reckons.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobRequest {
    #[serde(deserialize_with = "crate::formats::object::object")]
    pub trajectory: TrajectoryInput,
    /// Initial heading psi0 (rad); defaults to the file's own or 0.
    #[serde(default)]
    pub initial_heading: Option<f64>,
    /// sd of the Gaussian initial heading error (rad).
    #[serde(default)]
    #[schema(minimum = 0.0)]
    pub initial_heading_sd: f64,
    #[serde(default, deserialize_with = "crate::formats::object::object")]
    pub noise: NoiseSpec,
    /// Models to compare with the simulation, each at most once; default all three.
    #[serde(default = "all_models")]
    #[schema(min_items = 1, max_items = 3)]
    pub models: Vec<ModelKind>,
    /// Report every k-th step, and always the last.
    #[serde(default = "default_every")]
    #[schema(minimum = 1)]
    pub every: usize,
    /// Confidence of the error ellipses.
    #[serde(default = "default_confidence")]
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub confidence: f64,
    /// Number of Monte Carlo runs.
    #[serde(default = "default_runs")]
    #[schema(minimum = 2, example = 10000)]
    pub runs: u64,
    /// RNG seed, any 64-bit unsigned integer (0 to 2⁶⁴ − 1); chosen and returned when absent.
    /// The same seed gives the same bits.
    #[serde(default)]
    #[schema(format = "uint64", minimum = 0, maximum = 18446744073709551615_u64)]
    pub seed: Option<u64>,
    /// Also feed each run's noisy measurements to the models (input "measured", docs/math.md §4) and
    /// report the mean over runs of their predictions.
    #[serde(default)]
    pub evaluate_measured: bool,
    /// POSTed the final status when the job ends (host must be on the server's allow-list).
    #[serde(default)]
    pub callback_url: Option<String>,
    /// tum and euroc: what to do with a record whose time is not after the previous one.
    /// Any value but `error` (the default) is refused (422) for the other inputs, which it
    /// would not change: the columnar and row forms, kitti_oxts, kitti_poses, a bag.
    #[serde(default)]
    pub on_bad_time: crate::formats::OnBadTime,
    /// Pose formats (tum, euroc, kitti_poses): the ground plane (`auto`: of largest extent).
    /// Any value but `auto` (the default) is refused (422) for the other inputs.
    #[serde(default)]
    pub plane: crate::formats::Plane,
}

fn all_models() -> Vec<ModelKind> {
    ModelKind::ALL.to_vec()
}

fn default_runs() -> u64 {
    10_000
}

/// A job request after validation: what the worker runs. Stored as JSON.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobSpec {
    pub v: Vec<f64>,
    pub theta: Vec<f64>,
    pub beta: Vec<f64>,
    pub sigma_v: Option<Vec<f64>>,
    pub sigma_theta: Option<Vec<f64>>,
    pub sigma_beta: Option<Vec<f64>>,
    /// Pose times (s), `steps + 1`, when the trajectory has them.
    #[serde(default)]
    pub t: Option<Vec<f64>>,
    pub initial_heading: f64,
    pub initial_heading_sd: f64,
    pub noise: NoiseSpec,
    pub models: Vec<ModelKind>,
    pub every: usize,
    pub confidence: f64,
    pub runs: u64,
    pub seed: u64,
    pub evaluate_measured: bool,
    pub callback_url: Option<String>,
    /// What reading the trajectory did (format, plane, dropped records); empty in the specs
    /// of jobs stored before it was kept.
    #[serde(default)]
    pub source: ReadReport,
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
    /// The options the models run with: the simulation's true path is their input.
    fn options(self) -> PredictionOptions {
        PredictionOptions {
            noise: self.noise,
            models: self.models,
            input: InputKind::Reference,
            initial_heading: Some(self.initial_heading),
            initial_heading_sd: self.initial_heading_sd,
            every: self.every,
            confidence: self.confidence,
            source: self.source,
            ..Default::default()
        }
    }
}

/// The settings of the job whose stored spec (JSON) this is.
pub fn stored_settings(spec_json: &str) -> Result<Settings, serde_json::Error> {
    let stored: StoredSettings = serde_json::from_str(spec_json)?;
    let initial_heading = stored.initial_heading;
    Ok(Settings::resolved(&stored.options(), initial_heading))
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

    pub fn options(&self) -> PredictionOptions {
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
    pub fn settings(&self) -> Settings {
        Settings::resolved(&self.options(), self.initial_heading)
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
/// checkpoint holds 5 u64 per reported step (at most 21 bytes each in JSON), and as many again
/// per model in the measured-input phase; the result's sizes per reported step were measured
/// on real jobs and rounded up (`tests/api/jobs.rs`, the storage-estimate test).
pub fn storage_needed(reported: u64, models: u64, evaluate_measured: bool) -> u64 {
    let measured_models = if evaluate_measured { models } else { 0 };
    let checkpoint = 512 + 105 * reported * (1 + measured_models);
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
const RESULT_BYTES_PER_STEP: u64 = 180;
const RESULT_BYTES_PER_STEP_AND_MODEL: u64 = 340;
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
            read: crate::formats::ReadOptions { on_bad_time: self.on_bad_time, plane: self.plane },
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
        let (t, source) = self
            .trajectory
            .into_trajectory_with(limits.max_steps, &options.read)
            .map_err(crate::formats::json::FieldError::under_trajectory)?;
        crate::predict::resolve_noise(&options.noise, &t).map_err(|e| e.under("/noise"))?;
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
        let initial_heading = options.initial_heading.or(t.initial_heading).unwrap_or(0.0);
        Ok(JobSpec {
            v: t.v,
            theta: t.theta,
            beta: t.beta,
            sigma_v: t.sigmas.sigma_v,
            sigma_theta: t.sigmas.sigma_theta,
            sigma_beta: t.sigmas.sigma_beta,
            t: t.t,
            initial_heading,
            initial_heading_sd: options.initial_heading_sd,
            noise: options.noise,
            models: options.models,
            every: options.every,
            confidence: options.confidence,
            runs: self.runs,
            seed: self.seed.unwrap_or_else(rand::random),
            evaluate_measured: self.evaluate_measured,
            callback_url: self.callback_url,
            source,
        })
    }
}
