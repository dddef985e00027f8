//! `POST /v1/outages`: a recording's GPS outages, each dead-reckoned across from the fix before
//! it and scored against the fix after it (see `crate::honesty::outages`). The input is what
//! `POST /v1/evaluations` takes, read by the same extractor.

use axum::extract::State;
use axum::response::Response;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::TrajectoryBody;
use super::calibrations::{field_error, read_drives};
use super::error::ApiError;
use super::AppState;
use crate::predict::validate_models;
use crate::wire::honesty::{OutageSettings, WithOutageSettings};
use crate::wire::{OutageRequest, Problem};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_outage_report))
}

/// How far off dead reckoning was after each GPS outage, and whether the models said so.
///
/// Finds every outage in each recording (a run of steps without a usable fix, at least `min_s`
/// long; plus the synthetic ones of `mask` or `every_s`, marked `synthetic`), dead-reckons
/// across it from the last fix before it and reports, per outage: start, end, duration,
/// distance driven, each model's predicted position and error moments at re-acquisition, the
/// actual error against the first fix after it, its NEES and whether it is inside the
/// `confidence` ellipse; and the coverage over outages per model with its exact
/// (Clopper–Pearson) 95 % interval. `references` gives each recording's own gaps.
#[utoipa::path(
    post,
    path = "/v1/outages",
    tag = "honesty",
    request_body(
        description = "A JSON request, or one ROS 2 bag (MCAP) with a reference topic as \
            `application/octet-stream` with the options as query parameters named as the JSON fields, or as \
            `multipart/form-data` with parts `bag` and `options` (as `POST /v1/evaluations`; `mask` only in \
            `options`)",
        content(
            (OutageRequest = "application/json"),
            ("application/octet-stream"),
            (crate::wire::BagUpload = "multipart/form-data"),
        )
    ),
    params(crate::wire::BagParams),
    responses(
        (status = 200, description = "The outages, their summary, each recording's gaps, and `settings`", body = crate::honesty::OutageReport),
        (status = 400, description = "Malformed JSON, or a query parameter with a JSON or multipart body", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "The request's deadline (`--request-timeout-s`) passed; its work was stopped", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid (`min_s` negative, a mask span outside the recording, …)", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The memory budget (`--memory-budget-bytes`) is in use by other requests; retry after Retry-After", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn create_outage_report(State(state): State<AppState>, body: TrajectoryBody) -> Result<Response, ApiError> {
    super::calibrations::honesty_route(&state, "/v1/outages", body, |request: OutageRequest, work| {
        request.noise.validate().map_err(|e| ApiError::InvalidField(e.under("/noise")))?;
        validate_models(&request.models).map_err(|e| ApiError::InvalidField(e.under("/models")))?;
        let options = request.options().map_err(field_error)?;
        let settings = OutageSettings {
            noise: request.noise,
            models: request.models.clone(),
            min_s: request.min_s,
            confidence: request.confidence,
            reference_sd_m: request.reference_sd_m,
            mask: request.mask.clone(),
            every_s: request.every_s,
            duration_s: request.duration_s,
            rate_hz: request.rate_hz,
            sources: Vec::new(),
        };
        let (drives, sources) = read_drives(request.trajectories, request.rate_hz, work.max_steps)?;
        options.validate(&drives).map_err(field_error)?;
        let units = crate::honesty::outage_work_units(&drives, request.models.len());
        if units > work.max_work_units {
            return Err(ApiError::invalid(
                "/trajectories",
                format!(
                    "this request would take up to {units} model steps, over the server's limit of {} \
                     (--max-work-units): give shorter or fewer trajectories, or fewer models",
                    work.max_work_units
                ),
            ));
        }
        let report = crate::honesty::outages_with(&drives, &options, &request.models, &request.noise, &work.token)
            .map_err(|e| work.run_error(e))?;
        Ok(WithOutageSettings { report, settings: OutageSettings { sources, ..settings } })
    })
    .await
}
