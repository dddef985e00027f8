//! `/v1/jobs`: Monte Carlo validation jobs — submit, list, read, cancel, watch.

use std::time::Duration;

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::value::RawValue;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::TrajectoryBody;
use super::error::ApiError;
use super::extract::WsUpgrade;
use super::ws::{close_code, End, Flow, Handler, Outbox};
use super::AppState;
use crate::jobs::{JobLimits, JobRecord};
use crate::wire::job::{JobEvent, JobEventKind, JobLinks, JobList, JobRequest, JobView, ListParams};
use crate::wire::Problem;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_job, list_jobs))
        .routes(routes!(get_job, delete_job))
        .routes(routes!(cancel_job))
        .routes(routes!(job_events))
}

/// A job's URL: the API names jobs, the jobs layer is given this to name results.
pub fn job_url(id: &str) -> String {
    format!("/v1/jobs/{id}")
}

/// How much of a job a view shows.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Detail {
    /// One job: its settings and (once it has succeeded) its result.
    Full,
    /// A page of jobs: neither.
    Listing,
}

/// The settings a job's stored spec states; none (and a log line) for a spec that fails its
/// check as it is read back.
fn stored_settings(record: &JobRecord) -> Option<crate::predict::Settings> {
    crate::jobs::request::stored_settings(&record.request)
        .inspect_err(|e| tracing::warn!(job = %record.id, error = %e, "the job's stored settings cannot be shown"))
        .ok()
}

fn view(state: &AppState, record: JobRecord, detail: Detail) -> JobView {
    let live = state.jobs.live(&record.id).map(|l| l.events.borrow().progress);
    let progress = live.unwrap_or_else(|| record.progress_at_rest());
    let full = detail == Detail::Full;
    let settings = if full { stored_settings(&record) } else { None };
    let result = if full { record.result.and_then(|r| RawValue::from_string(r).ok()) } else { None };
    JobView {
        links: JobLinks { this: job_url(&record.id), events: format!("{}/events", job_url(&record.id)) },
        id: record.id,
        status: record.status,
        seed: record.seed,
        runs: record.runs_total,
        steps: record.steps,
        created_at_ms: record.created_at_ms,
        updated_at_ms: record.updated_at_ms,
        progress,
        settings,
        error: record.error,
        result,
    }
}

/// Blocking store access off the async runtime.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, ApiError> + Send + 'static) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(|e| ApiError::Internal(e.to_string()))?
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
            or as `multipart/form-data` with parts `bag` and `options` (see `POST /v1/predictions`). \
            Query parameters go with a bag body only: with a JSON or multipart body they are refused (400, \
            naming the parameter)",
        content(
            (JobRequest = "application/json", example = json!(super::examples::job_request())),
            ("application/octet-stream"),
            (crate::wire::BagUpload = "multipart/form-data"),
        )
    ),
    params(crate::wire::BagParams),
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
        (status = 400, description = "Malformed JSON, or a query parameter with a JSON or multipart body", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid or the job is over budget", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait"))),
        (status = 503, description = "Shutting down, or the memory budget (`--memory-budget-bytes`) is in use by other requests (then with Retry-After)", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait, when the memory budget is in use"))),
        (status = 507, description = "The job store cannot hold the job, and nothing was stored: it is full, or \
            (SQLite) the free space, less what the accepted unfinished jobs have reserved, cannot hold what this job \
            would still write (its checkpoints and result); the detail names the bytes", body = Problem, content_type = "application/problem+json"),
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
            request.into_spec(&limits).map_err(ApiError::InvalidField)
        })?;
        let id = uuid::Uuid::new_v4().to_string();
        Ok(jobs.submit(&id, spec)?)
    })
    .await?;
    crate::telemetry::job_submitted();
    let location = job_url(&record.id);
    let body = view(&state, record, Detail::Full);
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
    let Query(params) = params.map_err(|e| super::extract::query_problem(&e, &["limit", "before"]))?;
    let limit = params.limit.unwrap_or(20);
    if !(1..=100).contains(&limit) {
        return Err(ApiError::invalid("/limit", "must be between 1 and 100"));
    }
    let store = state.jobs.store.clone();
    let before = params.before;
    let records = blocking(move || Ok(store.list(limit + 1, before)?)).await?;
    // The cursor is the last shown job's insertion number.
    let next_before = if records.len() > limit { records.get(limit - 1).map(|r| r.seq) } else { None };
    let jobs: Vec<JobView> = records.into_iter().take(limit).map(|r| view(&state, r, Detail::Listing)).collect();
    Ok(Json(JobList { jobs, next_before }))
}

async fn load(state: &AppState, id: String) -> Result<JobRecord, ApiError> {
    let store = state.jobs.store.clone();
    let key = id.clone();
    blocking(move || Ok(store.get(&key)?)).await?.ok_or_else(|| ApiError::NotFound(format!("no job {id}")))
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
    Ok(Json(view(&state, record, Detail::Full)))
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
    if blocking(move || Ok(store.delete_finished(&key)?)).await? {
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
    blocking(move || Ok(jobs.cancel(&key)?)).await?;
    let record = load(&state, id).await?;
    Ok((StatusCode::ACCEPTED, Json(view(&state, record, Detail::Full))).into_response())
}

/// Least time between two progress messages on a job's socket.
const PROGRESS_INTERVAL: Duration = Duration::from_millis(250);

/// Live progress over WebSocket.
///
/// Sends a `snapshot` on connect, `progress` messages at most every 250 ms (with the partial
/// Monte Carlo moments at the last step), and a final `succeeded`, `failed` or `cancelled`
/// message (with the job's `duration_s` and mean `sample_steps_per_s`), then closes normally
/// (1000). A watcher of a job that has already ended gets only its final message.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/events",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol; messages are JobEvent"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
        (status = 426, description = "Not a WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The server holds its maximum of WebSockets (`--max-sockets`); retry after Retry-After",
            body = Problem, content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn job_events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ws: Result<WsUpgrade, ApiError>,
) -> Result<Response, ApiError> {
    let record = load(&state, id.clone()).await?;
    let WsUpgrade(ws) = ws?;
    let watcher = JobWatcher {
        jobs: state.jobs.clone(),
        rx: None,
        record,
        changed: false,
        left: false,
        last_sent: tokio::time::Instant::now(),
    };
    Ok(super::ws::upgrade(ws, &state.sockets, &state.config, 64 * 1024, watcher))
}

/// One job-events socket.
struct JobWatcher {
    jobs: std::sync::Arc<crate::jobs::JobManager>,
    /// The live job's events, once open (none: the job is not live here).
    rx: Option<tokio::sync::watch::Receiver<JobEvent>>,
    record: JobRecord,
    /// An event was seen and is not yet sent; `left`: the job left this process (it ended).
    /// Kept here: `ready` may be cancelled.
    changed: bool,
    left: bool,
    last_sent: tokio::time::Instant,
}

fn job_ended() -> End {
    End::close(close_code::NORMAL, "job ended")
}

impl Handler for JobWatcher {
    async fn open(&mut self, out: &mut Outbox) -> Flow {
        let Some(mut rx) = self.jobs.watch(&self.record) else {
            // Not live here: it has ended (or is about to be picked up after a restart).
            out.send_json(&self.record.event(job_url)).await?;
            return Err(job_ended());
        };
        let mut first = rx.borrow_and_update().clone();
        self.rx = Some(rx);
        if !first.is_final() {
            first.kind = JobEventKind::Snapshot;
        }
        out.send_json(&first).await?;
        self.last_sent = tokio::time::Instant::now();
        if first.is_final() {
            return Err(job_ended());
        }
        Ok(())
    }

    async fn ready(&mut self) {
        let Some(rx) = self.rx.as_mut() else { return std::future::pending().await };
        if !self.changed {
            self.left = rx.changed().await.is_err();
            self.changed = true;
        }
        if !self.left && !rx.borrow().is_final() {
            // Throttle: coalesce everything within the interval into one message.
            tokio::time::sleep_until(self.last_sent + PROGRESS_INTERVAL).await;
        }
    }

    async fn wake(&mut self, out: &mut Outbox) -> Flow {
        self.changed = false;
        let Some(rx) = self.rx.as_mut() else { return Ok(()) };
        if self.left {
            // The job left this process (ended): report what the store says.
            let (store, id) = (self.jobs.store.clone(), self.record.id.clone());
            if let Ok(Ok(Some(r))) = tokio::task::spawn_blocking(move || store.get(&id)).await {
                out.send_json(&r.event(job_url)).await?;
            }
            return Err(job_ended());
        }
        let event = rx.borrow_and_update().clone();
        out.send_json(&event).await?;
        self.last_sent = tokio::time::Instant::now();
        if event.is_final() {
            return Err(job_ended());
        }
        Ok(())
    }
}
