//! The wire: everything a client sends or receives, declared once, in one place.
//!
//! Every request body, query, WebSocket message and response the edges define is a type here,
//! with its serde form and its OpenAPI schema; what the core computes and the service only
//! serialises (a prediction, a job's result, a calibration) keeps its one definition in the core,
//! the main ones re-exported below. The edges parse a request into one of these types once, then
//! convert it into the validated domain type it stands for, by one conversion beside the wire
//! type or the domain type:
//!
//! | a client sends | parsed as | becomes | by |
//! | --- | --- | --- | --- |
//! | `POST /v1/predictions`, `driftcast predict` | [`PredictionRequest`] | `Trajectory` + `PredictionOptions` | [`PredictionRequest::into_parts`] |
//! | `POST /v1/jobs` | [`JobRequest`] | `jobs::JobSpec` | `JobRequest::into_spec` (`jobs/request.rs`) |
//! | the stream's `start` | [`stream::StartMessage`] | `stream::SessionConfig` | `TryFrom<&StartMessage>` (`stream/session.rs`) |
//! | `POST /v1/calibrations`, `/v1/evaluations` | [`CalibrationRequest`], [`EvaluationRequest`] | `honesty` options | `api/calibrations.rs`, `api/evaluations.rs` |
//! | `POST /v1/outages`, `driftcast outages` | [`OutageRequest`] | `honesty::OutageOptions` | [`OutageRequest::options`] |
//!
//! The option fields a prediction, a job, a stream and the command line share (noise, models,
//! input, initial heading, reporting, confidence, localization, how a file is read) become
//! `PredictionOptions` through one `TryFrom<RequestedOptions>` in the core, so each is refused
//! the same way, with the same JSON pointer, wherever it came from. The field declarations stay
//! one per request: their defaults differ (a job compares all three models, a stream's steps
//! are measured), and serde's `flatten`, which could share them, buffers the fields it flattens
//! and reports an error inside them without its pointer.
//!
//! This layer imports only the core; the edges above it (jobs, stream, api, cli) import it.

pub mod fleet;
pub mod honesty;
pub mod job;
pub mod prediction;
pub mod problem;
pub mod stream;

pub use fleet::{FleetEvent, VehicleList, VehicleView};
pub use honesty::{CalibrationRequest, EvaluationRequest, MaskSpanInput, OutageRequest, WindowFields};
pub use job::{JobEvent, JobEventKind, JobList, JobProgress, JobRequest, JobStatus, JobView, PartialMoments};
pub use prediction::{BagParams, BagTopic, BagTopics, BagUpload, PredictionRequest};
pub use problem::{Problem, ProblemField};
pub use stream::{ClientMessage, ServerMessage};

/// What the core computes and the service sends as it is.
pub use crate::compare::JobResult;
pub use crate::predict::{NoiseSpec, Prediction, Settings};

use serde::Serialize;

use crate::model::ModelKind;

/// The default model list of the requests that compare every model (jobs, evaluations).
fn all_models() -> Vec<ModelKind> {
    ModelKind::ALL.to_vec()
}

/// Probe answer.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Health {
    #[schema(example = "ok")]
    pub status: &'static str,
    #[schema(example = "0.1.0")]
    pub version: &'static str,
}
