//! Prometheus metrics: one process-wide recorder, its rendering for `/metrics` (served by
//! `api::metrics`), and small helpers the
//! rest of the code calls (`steps_ingested`, `ws_opened`/`ws_closed` or [`WsSession`], …).
//!
//! | metric | kind | labels |
//! | --- | --- | --- |
//! | `driftcast_http_requests_total` | counter | `method`, `route` (matched template), `status` |
//! | `driftcast_http_request_duration_seconds` | histogram | `method`, `route`, `status` |
//! | `driftcast_ws_sessions_open` | gauge | |
//! | `driftcast_steps_ingested_total` | counter | `source` (`predictions`, `stream`, …) |
//! | `driftcast_jobs_submitted_total` | counter | |
//! | `driftcast_jobs_finished_total` | counter | `status` |
//! | `driftcast_jobs_queued`, `driftcast_jobs_running` | gauge | |
//! | `driftcast_mc_sample_steps_per_second` | gauge | |
//! | `driftcast_job_store_bytes` | gauge | |
//! | `driftcast_stream_fixes_scored_total` | counter | `inside` (`true`, `false`): the lead model's ellipse held the fix |
//! | `driftcast_stream_miscalibrated_total` | counter | `state` (`raised`, `cleared`) |
//! | `driftcast_stream_forecast_steps_total` | counter | |
//! | `driftcast_cancelled_total` | counter | `route`: calibrations and evaluations whose work stopped because nobody waits for it (timed out, client gone) |
//! | `driftcast_build_info` | gauge (1) | `version` |

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use metrics::{counter, describe_counter, describe_gauge, describe_histogram, gauge, histogram, Unit};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

const HTTP_REQUESTS: &str = "driftcast_http_requests_total";
const HTTP_DURATION: &str = "driftcast_http_request_duration_seconds";
const WS_OPEN: &str = "driftcast_ws_sessions_open";
const STEPS_INGESTED: &str = "driftcast_steps_ingested_total";
const JOBS_SUBMITTED: &str = "driftcast_jobs_submitted_total";
const JOBS_FINISHED: &str = "driftcast_jobs_finished_total";
const JOBS_QUEUED: &str = "driftcast_jobs_queued";
const JOBS_RUNNING: &str = "driftcast_jobs_running";
const MC_RATE: &str = "driftcast_mc_sample_steps_per_second";
const BUILD_INFO: &str = "driftcast_build_info";
const STORE_BYTES: &str = "driftcast_job_store_bytes";
const FIXES_SCORED: &str = "driftcast_stream_fixes_scored_total";
const MISCALIBRATED: &str = "driftcast_stream_miscalibrated_total";
const FORECAST_STEPS: &str = "driftcast_stream_forecast_steps_total";
const CANCELLED: &str = "driftcast_cancelled_total";

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// Install the process-wide recorder (once; later calls return the same handle). `None` if
/// another recorder was installed first (then metrics go there and `/metrics` is empty).
pub fn init() -> Option<&'static PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(
                    Matcher::Full(HTTP_DURATION.to_owned()),
                    &[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 120.0],
                )
                .ok()?;
            let handle = builder.install_recorder().ok()?;
            describe();
            gauge!(BUILD_INFO, "version" => env!("CARGO_PKG_VERSION")).set(1.0);
            gauge!(WS_OPEN).set(0.0);
            counter!(STEPS_INGESTED, "source" => "predictions").absolute(0);
            // Histograms keep raw samples until upkeep folds them in; do it in the background
            // so memory stays bounded even when nobody scrapes.
            let upkeep = handle.clone();
            std::thread::Builder::new()
                .name("metrics-upkeep".into())
                .spawn(move || loop {
                    std::thread::sleep(Duration::from_secs(5));
                    upkeep.run_upkeep();
                })
                .ok()?;
            Some(handle)
        })
        .as_ref()
}

fn describe() {
    describe_counter!(HTTP_REQUESTS, "HTTP requests by method, matched route and status");
    describe_histogram!(HTTP_DURATION, Unit::Seconds, "HTTP request latency (to the response head)");
    describe_gauge!(WS_OPEN, "Open WebSocket sessions");
    describe_counter!(STEPS_INGESTED, "Trajectory steps taken in (predictions, stream)");
    describe_counter!(JOBS_SUBMITTED, "Monte Carlo jobs accepted");
    describe_counter!(JOBS_FINISHED, "Monte Carlo jobs ended, by final status");
    describe_gauge!(JOBS_QUEUED, "Jobs waiting in the queue");
    describe_gauge!(JOBS_RUNNING, "Jobs running now");
    describe_gauge!(MC_RATE, "Monte Carlo speed of the latest running job, in sample-steps per second");
    describe_gauge!(BUILD_INFO, "Always 1; the labels tell the build");
    describe_counter!(FIXES_SCORED, "Stream fixes scored against the lead model's ellipse, by whether it held the fix");
    describe_counter!(MISCALIBRATED, "Stream miscalibrated alerts, raised and cleared");
    describe_counter!(FORECAST_STEPS, "Model steps spent on stream alert forecasts (at most 1,000 per message)");
    describe_gauge!(STORE_BYTES, Unit::Bytes, "Size of the job store (SQLite pages in use)");
    describe_counter!(
        CANCELLED,
        "Requests whose work stopped part-way because nobody waits for it (timed out, client gone)"
    );
}

/// The work of a request on `route` (a route template) saw its cancellation and stopped.
pub fn work_cancelled(route: &'static str) {
    counter!(CANCELLED, "route" => route).increment(1);
}

/// A stream fix scored against the lead model (docs/math.md §8).
pub fn fix_scored(inside: bool) {
    counter!(FIXES_SCORED, "inside" => if inside { "true" } else { "false" }).increment(1);
}

/// A vehicle's lead model became miscalibrated (`true`) or honest again.
pub fn miscalibration(miscalibrated: bool) {
    counter!(MISCALIBRATED, "state" => if miscalibrated { "raised" } else { "cleared" }).increment(1);
}

/// Trajectory steps taken in by `source` (`"predictions"`, `"stream"`).
pub fn steps_ingested(source: &'static str, steps: u64) {
    counter!(STEPS_INGESTED, "source" => source).increment(steps);
}

/// Model steps spent on stream alert forecasts (bounded per message, docs/deploy.md).
pub fn forecast_steps(steps: u64) {
    if steps > 0 {
        counter!(FORECAST_STEPS).increment(steps);
    }
}

/// A WebSocket session opened; pair with [`ws_closed`] (or hold a [`WsSession`]).
pub fn ws_opened() {
    gauge!(WS_OPEN).increment(1.0);
}

/// A WebSocket session closed.
pub fn ws_closed() {
    gauge!(WS_OPEN).decrement(1.0);
}

/// Counts one open WebSocket session for as long as it lives.
#[must_use = "the session counts only while the guard is held"]
pub struct WsSession(());

impl WsSession {
    pub fn open() -> Self {
        ws_opened();
        Self(())
    }
}

impl Drop for WsSession {
    fn drop(&mut self) {
        ws_closed();
    }
}

pub fn job_submitted() {
    counter!(JOBS_SUBMITTED).increment(1);
}

pub fn job_finished(status: &'static str) {
    counter!(JOBS_FINISHED, "status" => status).increment(1);
}

pub fn set_jobs_running(n: usize) {
    gauge!(JOBS_RUNNING).set(n as f64);
}

/// Monte Carlo speed from a running job's progress (0 when none runs).
pub fn set_mc_rate(sample_steps_per_s: f64) {
    if sample_steps_per_s.is_finite() {
        gauge!(MC_RATE).set(sample_steps_per_s);
    }
}

/// The `method` label: a standard method's name, `other` for any other token (a client may
/// send any token as the method, so the raw one would let it grow the label set at will).
pub fn method_label(method: &axum::http::Method) -> &'static str {
    match method.as_str() {
        "GET" => "GET",
        "POST" => "POST",
        "PUT" => "PUT",
        "DELETE" => "DELETE",
        "HEAD" => "HEAD",
        "OPTIONS" => "OPTIONS",
        "PATCH" => "PATCH",
        "CONNECT" => "CONNECT",
        "TRACE" => "TRACE",
        _ => "other",
    }
}

/// Middleware: count and time every request by its matched route template (never the raw
/// URI, so the label set stays small) and known method; unmatched requests are
/// `route="unmatched"`, unknown methods `method="other"`.
pub async fn track_http(req: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = method_label(req.method());
    let route =
        req.extensions().get::<MatchedPath>().map(|m| m.as_str().to_owned()).unwrap_or_else(|| "unmatched".to_owned());
    let response = next.run(req).await;
    let status = response.status().as_u16().to_string();
    let labels = [("method", method.to_owned()), ("route", route), ("status", status)];
    counter!(HTTP_REQUESTS, &labels).increment(1);
    histogram!(HTTP_DURATION, &labels).record(started.elapsed().as_secs_f64());
    response
}

/// The metrics in the Prometheus text exposition format (0.0.4), after setting the job gauges
/// the caller read from the job manager (telemetry knows nothing of the API or the jobs).
pub fn render(jobs_queued: usize, jobs_running: usize, store_bytes: Option<u64>) -> String {
    gauge!(JOBS_QUEUED).set(jobs_queued as f64);
    set_jobs_running(jobs_running);
    if let Some(bytes) = store_bytes {
        gauge!(STORE_BYTES).set(bytes as f64);
    }
    init().map(|h| h.render()).unwrap_or_default()
}
