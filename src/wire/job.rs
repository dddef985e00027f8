//! A Monte Carlo job's messages: the request of `POST /v1/jobs`, a job's view and list, and the
//! events its WebSocket sends.

use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;

use crate::formats::json::TrajectoryInput;
use crate::formats::{OnBadTime, Plane};
use crate::model::ModelKind;
use crate::predict::{default_confidence, default_every, NoiseSpec};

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
    #[serde(default = "super::all_models")]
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
    pub on_bad_time: OnBadTime,
    /// Pose formats (tum, euroc, kitti_poses): the ground plane (`auto`: of largest extent).
    /// Any value but `auto` (the default) is refused (422) for the other inputs.
    #[serde(default)]
    pub plane: Plane,
}

fn default_runs() -> u64 {
    10_000
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    pub(crate) fn parse(s: &str) -> Self {
        match s {
            "queued" => Self::Queued,
            "running" => Self::Running,
            "succeeded" => Self::Succeeded,
            "cancelled" => Self::Cancelled,
            _ => Self::Failed,
        }
    }

    pub fn is_final(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

/// Progress as the API shows it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, utoipa::ToSchema)]
pub struct JobProgress {
    pub runs_done: u64,
    pub runs_total: u64,
    /// While the job runs, its recent simulation speed (0 until measured); once it has ended,
    /// the mean over its duration: runs done × steps / `duration_s` (0 if it never started).
    pub sample_steps_per_s: f64,
    /// Estimated seconds to go; null until measured. With `evaluate_measured`, the second
    /// phase is counted at its cost (each of its run-steps runs every model), not as much again
    /// as the simulation.
    pub eta_s: Option<f64>,
    /// With `evaluate_measured`, while the measured-input evaluation (the second phase) runs:
    /// its runs merged so far, up to `runs_total` (`runs_done`, the simulation's, is then at its
    /// total). Absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured_runs_done: Option<u64>,
    /// Once the job has ended: the wall-clock seconds from its first start to its end (a job
    /// resumed after a restart counts the time the server was down); null before, and for a job
    /// cancelled before it started.
    pub duration_s: Option<f64>,
}

impl JobProgress {
    /// An ended job's progress: its duration and mean speed from when it started and ended.
    pub fn ended(runs_done: u64, runs_total: u64, steps: u64, started_at_ms: Option<i64>, ended_at_ms: i64) -> Self {
        let duration_s = started_at_ms.map(|start| (ended_at_ms - start).max(0) as f64 / 1000.0);
        let sample_steps_per_s = match duration_s {
            Some(d) if d > 0.0 => (runs_done * steps) as f64 / d,
            _ => 0.0,
        };
        Self { runs_done, runs_total, sample_steps_per_s, eta_s: None, duration_s, measured_runs_done: None }
    }
}

/// The Monte Carlo moments at the last step so far, so a watcher sees them converge.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PartialMoments {
    pub step: usize,
    pub runs: u64,
    #[serde(flatten)]
    #[schema(schema_with = crate::model::schema_with_cross_term::<crate::model::Moments, f64>)]
    pub moments: crate::model::Moments,
}

/// What a job's WebSocket sends: a snapshot on connect, progress, then one final message.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct JobEvent {
    /// `snapshot`, `progress`, `succeeded`, `failed` or `cancelled`.
    #[serde(rename = "type")]
    pub kind: JobEventKind,
    pub id: String,
    pub status: JobStatus,
    #[serde(flatten)]
    pub progress: JobProgress,
    /// Monte Carlo moments at the last step so far (absent before the first checkpoint).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub partial: Option<PartialMoments>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Where the result is, once there is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result_url: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobEventKind {
    Snapshot,
    Progress,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobEvent {
    pub fn is_final(&self) -> bool {
        self.status.is_final()
    }

    /// A job with no live measurement: a snapshot while it waits, else its end.
    pub fn at_rest(id: &str, status: JobStatus, runs_done: u64, runs_total: u64, error: Option<String>) -> Self {
        let kind = match status {
            JobStatus::Succeeded => JobEventKind::Succeeded,
            JobStatus::Failed => JobEventKind::Failed,
            JobStatus::Cancelled => JobEventKind::Cancelled,
            _ => JobEventKind::Snapshot,
        };
        Self {
            kind,
            id: id.to_owned(),
            status,
            progress: JobProgress { runs_done, runs_total, ..JobProgress::default() },
            partial: None,
            error,
            result_url: None,
        }
    }
}

/// A job as the API shows it.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct JobView {
    pub id: String,
    pub status: JobStatus,
    /// The RNG seed (returned even when the server chose it): 0 to 2⁶⁴ − 1.
    #[schema(format = "uint64", minimum = 0, maximum = 18446744073709551615_u64)]
    pub seed: u64,
    pub runs: u64,
    pub steps: u64,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
    pub progress: JobProgress,
    /// The settings the job runs with, every default filled in, as a prediction echoes them
    /// (`input` is `reference`: the trajectory is the simulation's true path). Absent in listings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settings: Option<crate::predict::Settings>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The result, once the job has succeeded (absent in listings).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<crate::compare::JobResult>)]
    pub result: Option<Box<RawValue>>,
    pub links: JobLinks,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct JobLinks {
    #[serde(rename = "self")]
    pub this: String,
    /// WebSocket with live progress.
    pub events: String,
}

/// One page of jobs, newest first.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct JobList {
    pub jobs: Vec<JobView>,
    /// Pass as `before` for the next page; null on the last page.
    pub next_before: Option<i64>,
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ListParams {
    /// Jobs per page (1–100, default 20).
    #[param(minimum = 1, maximum = 100)]
    pub limit: Option<usize>,
    /// Cursor from the previous page's `next_before`.
    pub before: Option<i64>,
}
