//! `POST /v1/evaluations`: the honesty report of a noise model on trajectories with a
//! reference track (see `crate::honesty::evaluate`).

use axum::extract::State;
use axum::response::Response;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::TrajectoryBody;
use super::calibrations::{field_error, read_drives};
use super::error::ApiError;
use super::AppState;
use crate::predict::validate_models;
use crate::wire::honesty::{HonestySettings, WithSettings};
use crate::wire::{EvaluationRequest, Problem};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_evaluation))
}

/// Judge a noise model on real outage windows.
///
/// Every window with a fix at both ends is scored (the reference filter `max_reference_sd_m` is
/// off unless asked for). For each model and window length: the count of windows, of drives and
/// their effective numbers, the coverage of the 50/95/99 % (or `levels`) ellipses with binomial
/// and drive-cluster bootstrap intervals, the mean NEES (with its cluster interval) and the
/// median NEES with the bounds of an honest model, a Kolmogorov–Smirnov test of the NEES against
/// χ²₂, the median error and the median predicted 95 % radius; and the windows skipped, by
/// reason, with how many drives they came from.
#[utoipa::path(
    post,
    path = "/v1/evaluations",
    tag = "honesty",
    request_body(
        description = "A JSON request, or one ROS 2 bag (MCAP) with a reference topic as \
            `application/octet-stream` with the options as query parameters named as the JSON fields, or as \
            `multipart/form-data` with parts `bag` and `options` (see `POST /v1/calibrations`). \
            Query parameters go with a bag body only: with a JSON or multipart body they are refused (400, \
            naming the parameter)",
        content(
            (EvaluationRequest = "application/json"),
            ("application/octet-stream"),
            (crate::wire::BagUpload = "multipart/form-data"),
        )
    ),
    params(crate::wire::BagParams),
    responses(
        (status = 200, description = "The honesty report, and `settings`: the noise and models judged, the window options and what reading each trajectory did, defaults filled in; `warnings` (absent when empty) says why a result may mean nothing: a trajectory whose steps are its reference's own increments (ground truth compared with itself), a per-step sigma_v larger than the median step", body = Object),
        (status = 400, description = "Malformed JSON, or a query parameter with a JSON or multipart body", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "The request's deadline (`--request-timeout-s`) passed; its work was stopped", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The memory budget (`--memory-budget-bytes`) is in use by other requests; retry after Retry-After", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn create_evaluation(State(state): State<AppState>, body: TrajectoryBody) -> Result<Response, ApiError> {
    super::calibrations::honesty_route(&state, "/v1/evaluations", body, |request: EvaluationRequest, work| {
        request.noise.validate().map_err(|e| ApiError::InvalidField(e.under("/noise")))?;
        validate_models(&request.models).map_err(|e| ApiError::InvalidField(e.under("/models")))?;
        if !(request.reference_sd_m.is_finite() && request.reference_sd_m >= 0.0) {
            return Err(ApiError::invalid("/reference_sd_m", "must be a finite, non-negative number"));
        }
        crate::honesty::evaluate::validate_levels(&request.levels).map_err(field_error)?;
        let options = request.windows.options(request.window_lengths_s, request.reference_sd_m);
        options.validate().map_err(field_error)?;
        let (drives, sources) = read_drives(request.trajectories, request.windows.rate_hz, work.max_steps)?;
        let per_pass = crate::honesty::model_pass_work_units(&drives, &options);
        let units = crate::honesty::evaluation_work_units(&drives, &options, request.models.len());
        work.refuse_over_cap(units, per_pass, request.models.len() as u64, &options)?;
        let set = crate::honesty::cut_windows_with(&drives, &options, &work.token).map_err(|e| work.run_error(e))?;
        let report = crate::honesty::evaluate::evaluate_at_levels_with(
            &drives,
            &set,
            &request.models,
            &request.noise,
            &request.levels,
            &work.token,
        )
        .map_err(|e| work.run_error(e.into()))?;
        let settings = HonestySettings {
            models: Some(request.models),
            levels: Some(request.levels),
            ..HonestySettings::new(request.noise, &options, request.windows.rate_hz, sources)
        };
        let warnings = crate::honesty::warnings::meaningless_results(&drives, &request.noise);
        Ok(WithSettings { report, settings, warnings })
    })
    .await
}
