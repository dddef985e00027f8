//! `POST /v1/evaluations`: the honesty report of a noise model on trajectories with a
//! reference track (see `crate::honesty::evaluate`).

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::calibrations::{field_error, read_drives, WindowFields};
use super::error::{ApiError, Problem};
use super::extract::{parse_json, JsonBody};
use super::AppState;
use crate::formats::json::TrajectoryInput;
use crate::model::ModelKind;
use crate::predict::{validate_models, NoiseSpec};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_evaluation))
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
    #[serde(default = "all_models")]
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
}

fn all_models() -> Vec<ModelKind> {
    ModelKind::ALL.to_vec()
}

fn default_lengths() -> Vec<f64> {
    vec![10.0, 30.0, 60.0, 120.0]
}

/// Judge a noise model on real outage windows.
///
/// For each model and window length: the count of windows, the coverage of the 50/95/99 %
/// ellipses with binomial bounds, the mean and median NEES with the bounds of an honest model,
/// the median error and the median predicted 95 % radius; and the windows skipped, by reason.
#[utoipa::path(
    post,
    path = "/v1/evaluations",
    tag = "honesty",
    request_body(content = EvaluationRequest),
    responses(
        (status = 200, description = "The honesty report", body = Object),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn create_evaluation(State(state): State<AppState>, JsonBody(body): JsonBody) -> Result<Response, ApiError> {
    let max_steps = state.config.max_steps;
    let json = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, ApiError> {
        let request: EvaluationRequest = parse_json(&body)?;
        drop(body);
        request.noise.validate().map_err(|e| ApiError::InvalidField(e.under("/noise")))?;
        validate_models(&request.models).map_err(|e| ApiError::InvalidField(e.under("/models")))?;
        if !(request.reference_sd_m.is_finite() && request.reference_sd_m >= 0.0) {
            return Err(ApiError::invalid("/reference_sd_m", "must be a finite, non-negative number"));
        }
        let options = request.windows.options(request.window_lengths_s, request.reference_sd_m);
        options.validate().map_err(field_error)?;
        let drives = read_drives(request.trajectories, request.windows.rate_hz, max_steps)?;
        let set = crate::honesty::cut_windows(&drives, &options).map_err(field_error)?;
        let report = crate::honesty::evaluate(&drives, &set, &request.models, &request.noise);
        serde_json::to_vec(&report).map_err(|e| ApiError::Internal(e.to_string()))
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))??;
    Ok(([(header::CONTENT_TYPE, "application/json")], json).into_response())
}
