//! `POST /v1/calibrations`, and what `POST /v1/evaluations` shares with it: trajectories with a
//! reference track in, fitted noise (or the honesty report) out. The requests and answers are in
//! `crate::wire::honesty`, the mathematics in `crate::honesty`; this file reads the drives and
//! maps errors.

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::{BagRequest, TrajectoryBody};
use super::error::ApiError;
use super::AppState;
use crate::cancel::CancelToken;
use crate::formats::json::TrajectoryInput;
use crate::formats::{ReadOptions, ReadReport};
use crate::honesty::{self, Drive, HonestyError, RunError, WindowOptions};
use crate::wire::honesty::{HonestySettings, WithSettings};
use crate::wire::{CalibrationRequest, Problem, WindowFields};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_calibration))
}

/// A `HonestyError` as a 422 naming the field.
/// The window options sit under `/windows` in these requests.
pub fn field_error(e: HonestyError) -> ApiError {
    let under_windows = ["/stride_s", "/max_reference_sd_m", "/min_distance_m", "/rate_hz"];
    let field = if under_windows.contains(&e.field.as_str()) { format!("/windows{}", e.field) } else { e.field };
    ApiError::invalid(field, e.message)
}

/// What the work of one calibration or evaluation may take, and its token.
pub struct Work {
    pub max_steps: usize,
    /// `--max-work-units`: model steps, estimated before the work.
    pub max_work_units: u64,
    /// Cancelled when nobody waits for the answer any more (see [`honesty_route`]).
    pub token: CancelToken,
    /// The route template, for the cancellation counter.
    pub route: &'static str,
}

impl Work {
    /// A 422 when the work estimated before it (`units`, model steps; `per_pass` of them per
    /// pass over the windows) is over the cap, naming the field that drives it: an overlapping
    /// stride, more window lengths than the default four, else the trajectories' length.
    pub fn refuse_over_cap(
        &self,
        units: u64,
        per_pass: u64,
        passes: u64,
        windows: &WindowOptions,
    ) -> Result<(), ApiError> {
        if units <= self.max_work_units {
            return Ok(());
        }
        let longest = windows.lengths_s.iter().copied().fold(0.0, f64::max);
        let field = if windows.stride_s.is_some_and(|s| s < longest) {
            "/windows/stride_s"
        } else if windows.lengths_s.len() > honesty::CalibrationOptions::default().windows.lengths_s.len() {
            "/window_lengths_s"
        } else {
            "/trajectories"
        };
        Err(ApiError::invalid(
            field,
            format!(
                "this request would take up to {units} model steps (the cut of its outage windows, then {per_pass} \
                 per model pass over them × up to {passes} passes), over the server's limit of {} (--max-work-units): give shorter or fewer \
                 trajectories, fewer window lengths or a longer stride",
                self.max_work_units
            ),
        ))
    }

    /// A [`RunError`] as the answer: the invalid field, or (cancelled) the timeout the client
    /// already had or will never read, counted in `driftcast_cancelled_total`.
    pub fn run_error(&self, e: RunError) -> ApiError {
        match e {
            RunError::Invalid(e) => field_error(e),
            RunError::Cancelled(_) => {
                crate::telemetry::work_cancelled(self.route);
                tracing::info!(route = self.route, "work stopped: its request timed out or its client left");
                ApiError::RequestTimeout("the request's time ran out; its work was stopped".into())
            }
        }
    }
}

/// Parse the trajectories into drives, with what reading each did; errors point under
/// `/trajectories/i`.
pub fn read_drives(
    trajectories: Vec<TrajectoryInput>,
    rate_hz: Option<f64>,
    max_steps: usize,
) -> Result<(Vec<Drive>, Vec<ReadReport>), ApiError> {
    if trajectories.is_empty() {
        return Err(ApiError::invalid("/trajectories", "give at least one trajectory"));
    }
    let mut budget = max_steps;
    trajectories
        .into_iter()
        .enumerate()
        .map(|(i, input)| {
            let at = format!("/trajectories/{i}");
            let (trajectory, report) = input
                .into_trajectory_with(budget, &ReadOptions::default())
                .map_err(|e| ApiError::InvalidField(e.under(&at)))?;
            budget = budget.saturating_sub(trajectory.len());
            let drive =
                Drive::from_trajectory(format!("trajectory {i}"), trajectory, rate_hz, &at).map_err(field_error)?;
            Ok((drive, report))
        })
        .collect::<Result<Vec<_>, _>>()
        .map(|pairs| pairs.into_iter().unzip())
}

impl WindowFields {
    pub fn options(&self, lengths_s: Vec<f64>, reference_sd_m: f64) -> WindowOptions {
        WindowOptions {
            lengths_s,
            stride_s: self.stride_s,
            max_reference_sd_m: self.max_reference_sd_m,
            min_distance_m: self.min_distance_m,
            reference_sd_m,
        }
    }
}

/// Fit the noise to trajectories with a reference track.
///
/// Cuts outage windows from each trajectory, dead-reckons each from the reference pose at its
/// start, and maximises the likelihood of the windows' end errors under the exact model plus
/// the reference noise. The `noise` of the answer is accepted as it is by predictions, jobs
/// and the stream; `estimates` gives each fitted term with a 95 % interval.
#[utoipa::path(
    post,
    path = "/v1/calibrations",
    tag = "honesty",
    request_body(
        description = "A JSON request, or one ROS 2 bag (MCAP) with a reference topic as \
            `application/octet-stream` with the options as query parameters named as the JSON fields (flat: \
            `sigma_v`, `stride_s`, `window_lengths_s=5,10`, `fit=sigma_v,sigma_theta`), or as \
            `multipart/form-data` with parts `bag` and `options` (see `POST /v1/predictions`). \
            Query parameters go with a bag body only: with a JSON or multipart body they are refused (400, \
            naming the parameter)",
        content(
            (CalibrationRequest = "application/json"),
            ("application/octet-stream"),
            (crate::wire::BagUpload = "multipart/form-data"),
        )
    ),
    params(crate::wire::BagParams),
    responses(
        (status = 200, description = "The fitted noise, with intervals, and `settings`: the terms fitted, the fixed terms and starting point, the window options and what reading each trajectory did, defaults filled in; `warnings` (absent when empty) says why a result may mean nothing: a trajectory whose steps are its reference's own increments (ground truth only), a per-step sigma_v larger than the median step", body = Object),
        (status = 400, description = "Malformed JSON, or a query parameter with a JSON or multipart body", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "The request's deadline (`--request-timeout-s`) passed; its work was stopped", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The memory budget (`--memory-budget-bytes`) is in use by other requests; retry after Retry-After", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn create_calibration(State(state): State<AppState>, body: TrajectoryBody) -> Result<Response, ApiError> {
    honesty_route(&state, "/v1/calibrations", body, |request: CalibrationRequest, work| {
        let (drives, sources) = read_drives(request.trajectories, request.windows.rate_hz, work.max_steps)?;
        let defaults = honesty::CalibrationOptions::default();
        let options = honesty::CalibrationOptions {
            fit: request.fit.unwrap_or(defaults.fit),
            windows: request.windows.options(request.window_lengths_s, 0.0),
            start: request.noise,
            start_reference_sd_m: defaults.start_reference_sd_m,
            estimate_corrections: request.estimate_corrections,
        };
        // The windows' options are checked first: the estimate needs them valid.
        options.windows.validate().map_err(field_error)?;
        let per_pass = honesty::model_pass_work_units(&drives, &options.windows);
        let units = honesty::calibration_work_units(&drives, &options);
        let passes = honesty::calibrate::max_evaluations(options.fit.len() + 1);
        work.refuse_over_cap(units, per_pass, passes, &options.windows)?;
        let report = honesty::calibrate_with(&drives, &options, &work.token).map_err(|e| work.run_error(e))?;
        let settings = HonestySettings {
            fit: Some(options.fit.clone()),
            estimate_corrections: Some(options.estimate_corrections),
            ..HonestySettings::new(options.start, &options.windows, request.windows.rate_hz, sources)
        };
        let warnings = honesty::warnings::meaningless_results(&drives, &report.noise);
        Ok(WithSettings { report, settings, warnings })
    })
    .await
}

/// The frame shared by calibrations and evaluations: the body (JSON or a bag, see
/// `super::bag`) parsed on a blocking thread — the fit is CPU work — then `run`, and the answer
/// as JSON.
///
/// The blocking thread outlives this future when it is dropped (the timeout middleware's 408,
/// a client that disconnects): `run` gets a token that a guard held here cancels on drop, and
/// that cancels itself at the request's deadline, so the work stops within milliseconds of
/// either instead of computing an answer nobody reads.
pub async fn honesty_route<T, R>(
    state: &AppState,
    route: &'static str,
    body: TrajectoryBody,
    run: fn(T, &Work) -> Result<R, ApiError>,
) -> Result<Response, ApiError>
where
    T: BagRequest + Send + 'static,
    R: serde::Serialize + Send + 'static,
{
    let timeout = std::time::Duration::from_secs(state.config.request_timeout_s.max(1));
    let token = CancelToken::with_deadline(std::time::Instant::now() + timeout);
    let _cancel_on_drop = CancelOnDrop(token.clone());
    let work = Work { max_steps: state.config.max_steps, max_work_units: state.config.max_work_units, token, route };
    // On the compute pool (`api/compute.rs`): a queue of one thread per core at a lower
    // priority, so that probes and streams are answered while calibrations run.
    let json = super::compute::run(move || -> Result<Vec<u8>, ApiError> {
        let stop = || work.token.is_cancelled();
        let result = body.handle_until(work.max_steps, &stop, |request: T| run(request, &work))?;
        serde_json::to_vec(&result).map_err(|e| ApiError::Internal(e.to_string()))
    })
    .await
    .ok_or_else(|| ApiError::Internal(format!("the work of {route} panicked")))??;
    Ok(([(header::CONTENT_TYPE, "application/json")], json).into_response())
}

/// Cancels its token when dropped: held by a request's future, so that dropping the future
/// (timeout, disconnect) stops the blocking work it started. Cancelling a token whose work has
/// ended is harmless.
struct CancelOnDrop(CancelToken);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}
