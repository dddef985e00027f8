//! `/v1/jobs`: Monte Carlo validation jobs — submit, list, read, cancel, watch.

use std::time::Duration;

use axum::extract::rejection::QueryRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::TrajectoryBody;
use super::error::{ApiError, Problem};
use super::extract::WsUpgrade;
use super::AppState;
use crate::jobs::{JobEvent, JobEventKind, JobLimits, JobProgress, JobRecord, JobRequest, JobStatus, SubmitError};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_job, list_jobs))
        .routes(routes!(get_job, delete_job))
        .routes(routes!(cancel_job))
        .routes(routes!(job_events))
}

/// A job as the API shows it.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct JobView {
    pub id: String,
    pub status: JobStatus,
    /// The RNG seed (returned even when the server chose it).
    pub seed: u64,
    pub runs: u64,
    pub steps: u64,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
    pub progress: JobProgress,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The result, once the job has succeeded (absent in listings).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<crate::jobs::JobResult>)]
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

fn view(state: &AppState, record: JobRecord, with_result: bool) -> JobView {
    let live = state.jobs.live(&record.id).map(|l| l.events.borrow().progress);
    let progress = live.unwrap_or(JobProgress {
        runs_done: record.runs_done,
        runs_total: record.runs_total,
        sample_steps_per_s: 0.0,
        eta_s: None,
    });
    let result = if with_result { record.result.and_then(|r| RawValue::from_string(r).ok()) } else { None };
    JobView {
        links: JobLinks { this: format!("/v1/jobs/{}", record.id), events: format!("/v1/jobs/{}/events", record.id) },
        id: record.id,
        status: record.status,
        seed: record.seed,
        runs: record.runs_total,
        steps: record.steps,
        created_at_ms: record.created_at_ms,
        updated_at_ms: record.updated_at_ms,
        progress,
        error: record.error,
        result,
    }
}

fn store_error(e: impl std::fmt::Display) -> ApiError {
    ApiError::Internal(e.to_string())
}

/// Blocking store access off the async runtime.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, ApiError> + Send + 'static) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(store_error)?
}

/// The largest magnitude of a job's steps, sds and heading: far beyond any vehicle, and small
/// enough that no sum of squares of the simulation overflows (JSON has no infinity).
const MAX_MAGNITUDE: f64 = 1e9;

fn check_magnitudes(spec: &crate::jobs::JobSpec) -> Result<(), ApiError> {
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
            return Err(ApiError::invalid(format!("{pointer}/{i}"), format!("must be within ±{MAX_MAGNITUDE:e}")));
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
            return Err(ApiError::invalid(pointer, format!("must be within ±{MAX_MAGNITUDE:e}")));
        }
    }
    Ok(())
}

/// Launch a Monte Carlo validation job.
///
/// Simulates `runs` noisy dead-reckoning runs of the trajectory (taken as the true path),
/// compares the simulated error moments with each model's prediction, and stores the result.
/// Watch it on the `events` WebSocket. Every step, sd and heading must be within ±1e9.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    request_body(
        description = "A JSON request, or a ROS 2 bag (MCAP) as `application/octet-stream` with the options \
            as query parameters named as the JSON fields (flat: `sigma_v`, `runs`, `seed`, `models=exact,paper`), \
            or as `multipart/form-data` with parts `bag` and `options` (see `POST /v1/predictions`)",
        content(
            (JobRequest = "application/json", example = json!(super::examples::job_request())),
            ("application/octet-stream"),
            (super::bag::BagUpload = "multipart/form-data"),
        )
    ),
    params(super::bag::BagParams),
    responses(
        (status = 202, description = "Accepted; see Location", body = JobView,
            headers(("Location" = String, description = "The job's URL")),
            links(
                ("GetJob" = (operation_id = "get_job", parameters(("id" = "$response.body#/id")),
                    description = "The job's status, progress and result")),
                ("CancelJob" = (operation_id = "cancel_job", parameters(("id" = "$response.body#/id")),
                    description = "Cancel the job")),
                ("JobEvents" = (operation_id = "job_events", parameters(("id" = "$response.body#/id")),
                    description = "Watch the job's progress (WebSocket)")),
            ),
            example = json!(super::examples::job_accepted())),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid or the job is over budget", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait"))),
        (status = 503, description = "Shutting down", body = Problem, content_type = "application/problem+json"),
        (status = 507, description = "The job store is full: the job was not stored", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn create_job(State(state): State<AppState>, body: TrajectoryBody) -> Result<Response, ApiError> {
    let config = state.config.clone();
    let limits = JobLimits {
        max_steps: config.max_steps,
        max_runs: config.max_runs,
        max_sample_steps: config.max_sample_steps,
        callback_allow_hosts: config.callback_allow_hosts.clone(),
    };
    let jobs = state.jobs.clone();
    let record = blocking(move || {
        // JSON, or a ROS 2 bag with the options in the query or a multipart part (api/bag.rs).
        let spec = body.handle(limits.max_steps, |request: JobRequest| {
            let spec = request.into_spec(&limits).map_err(ApiError::InvalidField)?;
            check_magnitudes(&spec).map(|()| spec)
        })?;
        let id = uuid::Uuid::new_v4().to_string();
        jobs.submit(&id, &spec).map_err(|e| match e {
            SubmitError::QueueFull(_) => ApiError::TooManyRequests { detail: e.to_string(), retry_after_s: 10 },
            SubmitError::ShuttingDown => ApiError::Unavailable(e.to_string()),
            SubmitError::Store(e) if e.is_full() => ApiError::InsufficientStorage(format!(
                "the job store has no room for the job, so it was not accepted ({e}); free disk space or raise \
                 --store-max-bytes"
            )),
            SubmitError::Store(e) => store_error(e),
        })
    })
    .await?;
    crate::telemetry::job_submitted();
    let location = format!("/v1/jobs/{}", record.id);
    let body = view(&state, record, false);
    Ok((StatusCode::ACCEPTED, [(header::LOCATION, location)], Json(body)).into_response())
}

/// List jobs, newest first.
#[utoipa::path(
    get,
    path = "/v1/jobs",
    tag = "jobs",
    params(ListParams),
    responses(
        (status = 200, description = "One page of jobs", body = JobList,
            example = json!(super::examples::job_list())),
        (status = 400, description = "Bad query", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "`limit` out of range", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn list_jobs(
    State(state): State<AppState>,
    params: Result<Query<ListParams>, QueryRejection>,
) -> Result<Json<JobList>, ApiError> {
    let Query(params) = params.map_err(|e| {
        // serde names the parameter first ("limit: invalid digit found in string").
        let text = e.body_text();
        let detail = text.strip_prefix("Failed to deserialize query string: ").unwrap_or(&text).to_owned();
        let name = detail.split_once(':').map(|(n, _)| n.trim()).filter(|n| ["limit", "before"].contains(n));
        ApiError::BadQuery(crate::formats::json::FieldError::new(
            name.map(|n| format!("/{n}")).unwrap_or_default(),
            detail,
        ))
    })?;
    let limit = params.limit.unwrap_or(20);
    if !(1..=100).contains(&limit) {
        return Err(ApiError::invalid("/limit", "must be between 1 and 100"));
    }
    let store = state.jobs.store.clone();
    let before = params.before;
    let records = blocking(move || store.list(limit + 1, before).map_err(store_error)).await?;
    let more = records.len() > limit;
    let jobs: Vec<JobView> = records.into_iter().take(limit).map(|r| view(&state, r, false)).collect();
    let next_before = if more { jobs.last().map(|_| 0) } else { None };
    let next_before = next_before.and_then(|_| {
        // The cursor is the last shown job's insertion number.
        let store = &state.jobs.store;
        jobs.last().and_then(|j| store.get(&j.id).ok().flatten()).map(|r| r.seq)
    });
    Ok(Json(JobList { jobs, next_before }))
}

async fn load(state: &AppState, id: String) -> Result<JobRecord, ApiError> {
    let store = state.jobs.store.clone();
    let key = id.clone();
    blocking(move || store.get(&key).map_err(store_error))
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))
}

/// A job's status, progress and (once done) result.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "The job", body = JobView, example = json!(super::examples::job())),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn get_job(State(state): State<AppState>, Path(id): Path<String>) -> Result<Json<JobView>, ApiError> {
    let record = load(&state, id).await?;
    Ok(Json(view(&state, record, true)))
}

/// Delete an ended job (204), or cancel a queued or running one (202, as
/// `POST /v1/jobs/{id}/cancel`; delete it once it has ended).
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 202, description = "The job had not ended: cancellation under way (or done)", body = JobView),
        (status = 204, description = "The ended job is deleted"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn delete_job(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let record = load(&state, id.clone()).await?;
    if !record.status.is_final() {
        return cancel(state, id).await;
    }
    let store = state.jobs.store.clone();
    let key = id.clone();
    if blocking(move || store.delete_finished(&key).map_err(store_error)).await? {
        Ok(StatusCode::NO_CONTENT.into_response())
    } else {
        Err(ApiError::NotFound(format!("no job {id}")))
    }
}

/// Cancel a queued or running job (a running job stops within a second).
#[utoipa::path(
    post,
    path = "/v1/jobs/{id}/cancel",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 202, description = "Cancellation under way (or done)", body = JobView),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has already ended", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn cancel_job(State(state): State<AppState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let record = load(&state, id.clone()).await?;
    if record.status.is_final() {
        return Err(ApiError::Conflict(format!("job {id} has already {}", record.status.as_str())));
    }
    cancel(state, id).await
}

async fn cancel(state: AppState, id: String) -> Result<Response, ApiError> {
    let jobs = state.jobs.clone();
    let key = id.clone();
    blocking(move || jobs.cancel(&key).map_err(store_error)).await?;
    let record = load(&state, id).await?;
    Ok((StatusCode::ACCEPTED, Json(view(&state, record, false))).into_response())
}

/// Least time between two progress messages on a job's socket.
const PROGRESS_INTERVAL: Duration = Duration::from_millis(250);

/// Live progress over WebSocket.
///
/// Sends a `snapshot` on connect, `progress` messages at most every 250 ms (with the partial
/// Monte Carlo moments at the last step), and a final `succeeded`, `failed` or `cancelled`
/// message, then closes normally (1000). A watcher of an ended job gets the final message at once.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/events",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol; messages are JobEvent"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
        (status = 426, description = "Not a WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn job_events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ws: Result<WsUpgrade, ApiError>,
) -> Result<Response, ApiError> {
    let record = load(&state, id.clone()).await?;
    let WsUpgrade(ws) = ws?;
    Ok(super::stream::socket_limits(ws, 64 * 1024).on_upgrade(move |socket| watch_job(socket, state, record)))
}

async fn send_event(socket: &mut WebSocket, event: &JobEvent) -> bool {
    match serde_json::to_string(event) {
        Ok(text) => socket.send(Message::Text(text.into())).await.is_ok(),
        Err(_) => false,
    }
}

async fn close(socket: &mut WebSocket, code: u16, reason: &'static str) {
    let _ = socket.send(Message::Close(Some(CloseFrame { code, reason: reason.into() }))).await;
}

async fn watch_job(mut socket: WebSocket, state: AppState, record: JobRecord) {
    let _session = crate::telemetry::WsSession::open();
    let _guard = state.stream.track();
    let Some(live) = state.jobs.live(&record.id) else {
        // Not live here: it has ended (or is about to be picked up after a restart).
        let _ = send_event(&mut socket, &JobEvent::from_record(&record)).await;
        close(&mut socket, 1000, "job ended").await;
        return;
    };
    let mut rx = live.events.subscribe();
    let mut shutdown = state.shutdown_signal();
    let mut first = rx.borrow_and_update().clone();
    if !first.is_final() {
        first.kind = JobEventKind::Snapshot;
    }
    if !send_event(&mut socket, &first).await {
        return;
    }
    if first.is_final() {
        return close(&mut socket, 1000, "job ended").await;
    }
    let mut last_sent = tokio::time::Instant::now();
    let mut keep_alive = super::stream::KeepAlive::new(&state.config);
    loop {
        let (due, idle) = keep_alive.due();
        tokio::select! {
            () = tokio::time::sleep_until(due) => {
                if idle {
                    return close(&mut socket, 1001, "idle timeout").await;
                }
                keep_alive.pinged();
                let ping = tokio::time::timeout(Duration::from_secs(5), socket.send(Message::Ping(Default::default())));
                if !matches!(ping.await, Ok(Ok(()))) {
                    return;
                }
            }
            changed = rx.changed() => {
                if changed.is_err() {
                    // The job left this process (ended): report what the store says.
                    if let Ok(Some(r)) = state.jobs.store.get(&record.id) {
                        let _ = send_event(&mut socket, &JobEvent::from_record(&r)).await;
                    }
                    return close(&mut socket, 1000, "job ended").await;
                }
                let is_final = rx.borrow().is_final();
                if !is_final {
                    // Throttle: coalesce everything within the interval into one message.
                    tokio::time::sleep_until(last_sent + PROGRESS_INTERVAL).await;
                }
                let event = rx.borrow_and_update().clone();
                if !send_event(&mut socket, &event).await {
                    return;
                }
                last_sent = tokio::time::Instant::now();
                if event.is_final() {
                    return close(&mut socket, 1000, "job ended").await;
                }
            }
            incoming = socket.recv() => {
                match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    _ => keep_alive.heard(), // pongs; watchers have nothing else to say
                }
            }
            _ = shutdown.changed() => {
                return close(&mut socket, 1001, "server shutting down").await;
            }
        }
    }
}
