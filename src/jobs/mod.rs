//! Monte Carlo validation jobs: a bounded queue, a few workers, live progress, and the SQLite
//! store that makes them survive restarts.
//!
//! A job's life: `POST /v1/jobs` validates the request into a [`JobSpec`], stores it `queued`
//! and puts its id on the queue. A worker loads it, runs the engine block by block on a blocking
//! thread, checkpoints the merged partial sums after every chunk, and stores the result. Every
//! live job has a [`LiveJob`] whose `watch` channel carries its latest [`JobEvent`] to any
//! number of WebSocket watchers. After a restart, `queued` and `running` jobs are put back on
//! the queue and resume from their checkpoints, so their results are bit-identical.

pub mod request;
mod runner;
pub mod store;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;
use tokio::sync::{mpsc, watch};

pub use request::{JobLimits, JobRequest, JobResult, JobSpec};
pub use runner::assemble_result;
pub use store::{JobRecord, JobStatus, JobStore, StoreError};

/// Progress as the API shows it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, utoipa::ToSchema)]
pub struct JobProgress {
    pub runs_done: u64,
    pub runs_total: u64,
    /// Recent simulation speed; 0 until measured.
    pub sample_steps_per_s: f64,
    /// Estimated seconds to go; null until measured.
    pub eta_s: Option<f64>,
}

/// The Monte Carlo moments at the last step so far, so a watcher sees them converge.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, utoipa::ToSchema)]
pub struct PartialMoments {
    pub step: usize,
    pub runs: u64,
    pub mean_x: f64,
    pub mean_y: f64,
    pub var_x: f64,
    pub var_y: f64,
    pub cov_xy: f64,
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

    /// The event a record stands for (for watchers of jobs not live in this process).
    pub fn from_record(record: &JobRecord) -> Self {
        let kind = match record.status {
            JobStatus::Succeeded => JobEventKind::Succeeded,
            JobStatus::Failed => JobEventKind::Failed,
            JobStatus::Cancelled => JobEventKind::Cancelled,
            _ => JobEventKind::Snapshot,
        };
        Self {
            kind,
            id: record.id.clone(),
            status: record.status,
            progress: JobProgress {
                runs_done: record.runs_done,
                runs_total: record.runs_total,
                sample_steps_per_s: 0.0,
                eta_s: None,
            },
            partial: None,
            error: record.error.clone(),
            result_url: (record.status == JobStatus::Succeeded).then(|| format!("/v1/jobs/{}", record.id)),
        }
    }
}

/// A job queued or running in this process.
pub struct LiveJob {
    /// Set by `DELETE /v1/jobs/{id}`.
    pub cancelled: AtomicBool,
    /// Set on user cancel or server shutdown: the engine stops at the next segment.
    pub halt: AtomicBool,
    pub events: watch::Sender<JobEvent>,
}

/// Why a job could not be accepted.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error("the job queue is full ({0} jobs waiting)")]
    QueueFull(usize),
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The queue, the workers and the live jobs.
pub struct JobManager {
    pub store: Arc<JobStore>,
    live: Mutex<HashMap<String, Arc<LiveJob>>>,
    queue: mpsc::Sender<String>,
    queue_capacity: usize,
    stopping: AtomicBool,
    callbacks: CallbackPolicy,
    /// Jobs a worker is executing now.
    running: AtomicUsize,
}

impl JobManager {
    /// Open the store, start `concurrency` workers, and requeue unfinished jobs.
    pub fn start(
        store: JobStore,
        queue_capacity: usize,
        concurrency: usize,
        max_steps: usize,
        callbacks: CallbackPolicy,
    ) -> Result<Arc<Self>, StoreError> {
        let store = Arc::new(store);
        let unfinished = store.unfinished()?;
        // Room for the requeued jobs on top of the configured capacity, so a restart never drops any.
        let (tx, rx) = mpsc::channel(queue_capacity.max(1) + unfinished.len());
        let manager = Arc::new(Self {
            store,
            live: Mutex::new(HashMap::new()),
            queue: tx,
            queue_capacity: queue_capacity.max(1),
            stopping: AtomicBool::new(false),
            callbacks,
            running: AtomicUsize::new(0),
        });
        for record in unfinished {
            tracing::info!(job = %record.id, runs_done = record.runs_done, "requeueing unfinished job");
            manager.register(&record);
            let _ = manager.queue.try_send(record.id);
        }
        let rx = Arc::new(tokio::sync::Mutex::new(rx));
        for _ in 0..concurrency.max(1) {
            let (manager, rx) = (manager.clone(), rx.clone());
            tokio::spawn(async move {
                loop {
                    let Some(id) = rx.lock().await.recv().await else { break };
                    let m = manager.clone();
                    let job = id.clone();
                    crate::telemetry::set_jobs_running(manager.running.fetch_add(1, Ordering::SeqCst) + 1);
                    let result = tokio::task::spawn_blocking(move || runner::execute(&m, &job, max_steps)).await;
                    let now_running = manager.running.fetch_sub(1, Ordering::SeqCst) - 1;
                    crate::telemetry::set_jobs_running(now_running);
                    if now_running == 0 {
                        crate::telemetry::set_mc_rate(0.0);
                    }
                    if let Err(e) = result {
                        tracing::error!(job = %id, error = %e, "job worker panicked");
                        let _ = manager.store.finish(&id, JobStatus::Failed, 0, None, Some("internal error"));
                    }
                    manager.after_job(&id).await;
                }
            });
        }
        Ok(manager)
    }

    fn lock_live(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<LiveJob>>> {
        self.live.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn register(&self, record: &JobRecord) -> Arc<LiveJob> {
        let (events, _) = watch::channel(JobEvent::from_record(record));
        let live = Arc::new(LiveJob { cancelled: AtomicBool::new(false), halt: AtomicBool::new(false), events });
        self.lock_live().insert(record.id.clone(), live.clone());
        live
    }

    pub fn live(&self, id: &str) -> Option<Arc<LiveJob>> {
        self.lock_live().get(id).cloned()
    }

    /// Delete ended jobs once they are `retention` old, checking now and then (at most every
    /// minute), for as long as the manager lives.
    pub fn start_retention(self: &Arc<Self>, retention: std::time::Duration) {
        let manager = Arc::downgrade(self);
        let period = (retention / 10).clamp(std::time::Duration::from_millis(100), std::time::Duration::from_secs(60));
        tokio::spawn(async move {
            loop {
                let Some(m) = manager.upgrade() else { return };
                let now = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_millis() as i64);
                let cutoff = now - retention.as_millis() as i64;
                let store = m.store.clone();
                drop(m);
                match tokio::task::spawn_blocking(move || store.delete_finished_before(cutoff)).await {
                    Ok(Ok(n)) if n > 0 => tracing::info!(deleted = n, "deleted ended jobs past the retention"),
                    Ok(Err(e)) => tracing::warn!(error = %e, "job retention sweep failed"),
                    _ => {}
                }
                tokio::time::sleep(period).await;
            }
        });
    }

    /// Jobs waiting in the queue now.
    pub fn queued(&self) -> usize {
        self.queue.max_capacity() - self.queue.capacity()
    }

    /// Store and enqueue a validated job.
    pub fn submit(&self, id: &str, spec: &JobSpec) -> Result<JobRecord, SubmitError> {
        if self.stopping.load(Ordering::SeqCst) {
            return Err(SubmitError::ShuttingDown);
        }
        // The queue slot is reserved before the row is written, so that a refused job leaves no
        // row (checking the length first and sending after the insert raced: concurrent
        // submitters could all pass the check and then find the queue full).
        let Ok(slot) = self.queue.try_reserve() else {
            return Err(SubmitError::QueueFull(self.queued()));
        };
        // The reservation counts itself; the channel has room for requeued jobs beyond it.
        let waiting = self.queued();
        if waiting > self.queue_capacity {
            return Err(SubmitError::QueueFull(waiting - 1));
        }
        let json = serde_json::to_string(spec)
            .map_err(|e| StoreError::Sqlite(rusqlite::Error::ToSqlConversionFailure(e.into())))?;
        let record = self.store.insert(id, &json, spec.seed, spec.runs, spec.steps() as u64)?;
        self.register(&record);
        slot.send(id.to_owned());
        Ok(record)
    }

    /// Cancel a queued or running job; `Ok(false)` if it had already ended.
    pub fn cancel(&self, id: &str) -> Result<bool, StoreError> {
        let Some(live) = self.live(id) else { return Ok(false) };
        live.cancelled.store(true, Ordering::SeqCst);
        live.halt.store(true, Ordering::SeqCst);
        let record = self.store.get(id)?;
        if let Some(record) = record.filter(|r| r.status == JobStatus::Queued) {
            // Not started: end it now; the worker will skip it.
            self.store.finish(id, JobStatus::Cancelled, record.runs_done, None, None)?;
            if let Some(r) = self.store.get(id)? {
                live.events.send_replace(JobEvent::from_record(&r));
            }
        }
        Ok(true)
    }

    /// Shutdown: refuse new jobs and make running ones checkpoint and stop (they stay
    /// `running` in the store and resume at the next start).
    pub fn stop(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        for live in self.lock_live().values() {
            live.halt.store(true, Ordering::SeqCst);
        }
    }

    pub fn is_stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// Jobs a worker is executing now.
    pub fn running(&self) -> usize {
        self.running.load(Ordering::SeqCst)
    }

    /// After [`stop`](Self::stop): completes once no worker is executing a job, i.e. every
    /// running job has stored its checkpoint.
    pub async fn wait_idle(&self) {
        while self.running() > 0 {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }

    /// Drop the live entry of an ended job and send its callback.
    async fn after_job(&self, id: &str) {
        let record = match self.store.get(id) {
            Ok(Some(r)) => r,
            _ => return,
        };
        if !record.status.is_final() {
            return; // halted by shutdown: it stays live until the process exits
        }
        self.lock_live().remove(id);
        crate::telemetry::job_finished(record.status.as_str());
        let spec: Option<JobSpec> = serde_json::from_str(&record.request).ok();
        if let Some(url) = spec.and_then(|s| s.callback_url) {
            let body = JobEvent::from_record(&record);
            let policy = self.callbacks.clone();
            tokio::spawn(async move { deliver_callback(&policy, &url, &body).await });
        }
    }
}

/// POST the final event, retrying with exponential backoff (0.5 s, 1 s, 2 s, 4 s).
///
/// The host was on the allow-list when the job was accepted; here it is resolved once per
/// attempt, every address is checked ([`callback_address_allowed`]) and the request goes to
/// the checked address only (no second lookup to rebind), and redirects are not followed: a
/// 3xx from an allowed host must not send the job's event anywhere else.
async fn deliver_callback(allow: &CallbackPolicy, url: &str, body: &JobEvent) {
    let mut delay = std::time::Duration::from_millis(500);
    for attempt in 1..=5 {
        match callback_client(allow, url).await {
            Err(reason) => {
                tracing::warn!(%url, reason, "job callback not sent");
                return;
            }
            Ok(http) => match http.post(url).json(body).send().await {
                Ok(res) if res.status().is_success() => return,
                Ok(res) if res.status().is_redirection() => {
                    tracing::warn!(%url, status = %res.status(), "job callback redirected; redirects are not followed");
                    return;
                }
                Ok(res) => tracing::warn!(%url, attempt, status = %res.status(), "job callback refused"),
                Err(e) => tracing::warn!(%url, attempt, error = %e, "job callback failed"),
            },
        }
        if attempt < 5 {
            tokio::time::sleep(delay).await;
            delay *= 2;
        }
    }
}

/// Which callback addresses may be reached.
#[derive(Debug, Clone, Default)]
pub struct CallbackPolicy {
    /// The allow-listed hosts (names or IP literals).
    pub allow_hosts: Vec<String>,
    /// Whether names may resolve to private, loopback or link-local addresses.
    pub allow_private: bool,
}

/// A client bound to the callback host's checked addresses, with redirects off.
async fn callback_client(policy: &CallbackPolicy, url: &str) -> Result<reqwest::Client, String> {
    let parsed = reqwest::Url::parse(url).map_err(|e| format!("not a URL: {e}"))?;
    let host = parsed.host_str().ok_or("no host")?.to_owned();
    if !policy.allow_hosts.iter().any(|h| h.eq_ignore_ascii_case(&host)) {
        return Err(format!("host {host:?} is not on the allow-list"));
    }
    let port = parsed.port_or_known_default().ok_or("no port")?;
    let builder = reqwest::Client::builder()
        .timeout(std::time::Duration::from_secs(5))
        .redirect(reqwest::redirect::Policy::none())
        .no_proxy();
    // An IP literal is connected to as written: allow-listing it is the explicit consent.
    if host.trim_start_matches('[').trim_end_matches(']').parse::<std::net::IpAddr>().is_ok() {
        return builder.build().map_err(|e| e.to_string());
    }
    let addrs: Vec<std::net::SocketAddr> = tokio::net::lookup_host((host.as_str(), port))
        .await
        .map_err(|e| format!("cannot resolve {host}: {e}"))?
        .collect();
    if addrs.is_empty() {
        return Err(format!("{host} has no address"));
    }
    if let Some(bad) = addrs.iter().find(|a| !callback_address_allowed(a.ip(), policy.allow_private)) {
        return Err(format!(
            "{host} resolves to {}, a private, loopback or link-local address \
             (allow with --callback-allow-private-addresses)",
            bad.ip()
        ));
    }
    builder.resolve_to_addrs(&host, &addrs).build().map_err(|e| e.to_string())
}

/// Is `ip` a public address (or are private ones allowed)? Loopback, private (RFC 1918, ULA),
/// link-local, unspecified, CGNAT, broadcast and multicast addresses are not public.
pub fn callback_address_allowed(ip: std::net::IpAddr, allow_private: bool) -> bool {
    use std::net::IpAddr;
    if allow_private {
        return !ip.is_unspecified() && !ip.is_multicast();
    }
    match ip {
        IpAddr::V4(v4) => {
            let o = v4.octets();
            !(v4.is_loopback()
                || v4.is_private()
                || v4.is_link_local()
                || v4.is_unspecified()
                || v4.is_broadcast()
                || v4.is_multicast()
                || v4.is_documentation()
                || o[0] == 0
                || (o[0] == 100 && (o[1] & 0xc0) == 64))
        }
        IpAddr::V6(v6) => {
            if let Some(v4) = v6.to_ipv4_mapped() {
                return callback_address_allowed(IpAddr::V4(v4), false);
            }
            let first = v6.segments()[0];
            !(v6.is_loopback()
                || v6.is_unspecified()
                || v6.is_multicast()
                || (first & 0xfe00) == 0xfc00
                || (first & 0xffc0) == 0xfe80)
        }
    }
}

#[cfg(test)]
mod callback_tests {
    use super::callback_address_allowed as ok;

    #[test]
    fn only_public_addresses_unless_private_is_allowed() {
        for private in [
            "127.0.0.1",
            "10.1.2.3",
            "172.16.0.1",
            "192.168.1.1",
            "169.254.169.254",
            "0.0.0.0",
            "100.64.0.1",
            "::1",
            "fe80::1",
            "fd00::1",
            "::ffff:127.0.0.1",
        ] {
            assert!(!ok(private.parse().unwrap(), false), "{private}");
        }
        for public in ["93.184.216.34", "2606:4700::1111"] {
            assert!(ok(public.parse().unwrap(), false), "{public}");
        }
        assert!(ok("127.0.0.1".parse().unwrap(), true));
    }
}
