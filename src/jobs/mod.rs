//! Monte Carlo validation jobs: a bounded queue, a few workers, live progress, and the SQLite
//! store that makes them survive restarts.
//!
//! A job's life: `POST /v1/jobs` validates the request into a [`JobSpec`], stores it `queued`
//! and puts its id, with its [`LiveJob`], on the queue (a waiting job holds no trajectory in
//! memory). A worker reads the spec back once, runs the engine block by block on a blocking
//! thread, checkpoints the merged partial sums after every chunk, and stores the result. The job's state lives in memory: its `LiveJob`, whose `watch`
//! channel carries the latest [`JobEvent`] to any number of WebSocket watchers, is the source of
//! every event; the store is written, never read back, while the process runs. After a restart,
//! `queued` and `running` jobs are read from the store once, put back on the queue, and resume
//! from their checkpoints, so their results are bit-identical.

mod callback;
pub mod postgres;
pub mod request;
mod runner;
mod shared;
pub mod store;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::{mpsc, watch};

pub use callback::CallbackPolicy;
pub use postgres::PgStore;
pub use request::{JobLimits, JobSpec};
pub use store::{JobEnd, JobRecord, JobStore, NewJob, SqliteStore};

use crate::wire::job::{JobEvent, JobProgress, JobStatus, PartialMoments};

/// What the jobs layer fails with; the API turns it into a problem once, at its edge.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("the job queue is full ({0} jobs waiting)")]
    QueueFull(usize),
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("job store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("job store (PostgreSQL): {0}")]
    Postgres(String),
    /// PostgreSQL cannot be reached (no connection, or it closed): a 503, not a 500.
    #[error("job store (PostgreSQL) unavailable: {0}")]
    StoreUnavailable(String),
    /// The SQLite store cannot hold what an accepted job would still write (issue 12, finding 10).
    /// The message gives the job's need rounded up to a MiB and no free room at all: the room
    /// to the byte let a client size a job that reserves all of it (issue 28, finding 6). The
    /// exact figures are logged.
    #[error(
        "the job needs about {} MiB of the job store for its request, checkpoints and result, more than \
         the store has room for beside the room reserved by {jobs} accepted unfinished jobs",
        mib_up(*needed)
    )]
    NoRoom { needed: u64, room: u64, reserved: u64, jobs: u64 },
    /// PostgreSQL answered `disk_full` (SQLSTATE 53100).
    #[error("job store (PostgreSQL): {0}")]
    PostgresFull(String),
    #[error("job store: cannot create {path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// Found damaged (or emptied) at start; the message says what to do.
    #[error("job store {path} is damaged: {what}. {todo}")]
    Damaged { path: String, what: String, todo: &'static str },
    /// The blocking thread of a store call panicked.
    #[error("job store: {0}")]
    Aborted(String),
    /// A request could not be packed for the store.
    #[error("job store: {0}")]
    Encoding(String),
}

/// `bytes` in MiB, rounded up (at least 1): coarse enough to say nothing of the store's exact room.
fn mib_up(bytes: u64) -> u64 {
    bytes.div_ceil(1 << 20).max(1)
}

impl JobError {
    /// Did a write fail for want of space (`SQLITE_FULL`: the disk, or the page limit)?
    pub fn is_full(&self) -> bool {
        matches!(self, Self::Sqlite(rusqlite::Error::SqliteFailure(e, _)) if e.code == rusqlite::ErrorCode::DiskFull)
            || matches!(self, Self::PostgresFull(_) | Self::NoRoom { .. })
    }
}

impl From<tokio_postgres::Error> for JobError {
    fn from(e: tokio_postgres::Error) -> Self {
        // The server's message, not only "db error".
        let text = match e.as_db_error() {
            Some(db) => format!("{db}"),
            None => e.to_string(),
        };
        if e.code() == Some(&tokio_postgres::error::SqlState::DISK_FULL) {
            Self::PostgresFull(text)
        } else if connection_lost(&e) {
            Self::StoreUnavailable(text)
        } else {
            Self::Postgres(text)
        }
    }
}

/// Did the connection, not the statement, fail: closed, an I/O error, or SQLSTATE class 08
/// (connection exception) or 57P (the server is shutting down or starting)?
fn connection_lost(e: &tokio_postgres::Error) -> bool {
    let io = std::error::Error::source(e).is_some_and(|s| s.is::<std::io::Error>());
    let code = e.code().map(|c| c.code()).unwrap_or_default();
    e.is_closed() || io || code.starts_with("08") || code.starts_with("57P")
}

/// Which store the jobs live in.
pub enum StoreBackend {
    /// The embedded file: this process runs its own jobs.
    Sqlite(SqliteStore),
    /// PostgreSQL: jobs shared by every replica, chunks leased for `lease`.
    Postgres { store: PgStore, lease: std::time::Duration },
}

/// Run store calls on a blocking thread: rusqlite blocks, the async runtime must not.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, JobError> + Send + 'static) -> Result<T, JobError> {
    tokio::task::spawn_blocking(f).await.unwrap_or_else(|e| Err(JobError::Aborted(e.to_string())))
}

/// A job queued or running in this process: its state in memory.
pub struct LiveJob {
    /// Set by `DELETE /v1/jobs/{id}`.
    pub cancelled: AtomicBool,
    /// Set on user cancel or server shutdown: the engine stops at the next segment.
    pub halt: AtomicBool,
    pub events: watch::Sender<JobEvent>,
    /// The job's steps, for its mean speed at the end.
    steps: u64,
    /// Names a success's result in its final event (the API's URL for it).
    result_url: fn(&str) -> String,
    /// When a worker first took it up (from the store after a restart), for its duration.
    started_at_ms: Mutex<Option<i64>>,
    /// Queued, running or ended. A worker taking the job up and a cancel of the queued job both
    /// decide under this lock, so exactly one of them wins.
    status: Mutex<JobStatus>,
}

impl LiveJob {
    fn status(&self) -> std::sync::MutexGuard<'_, JobStatus> {
        self.status.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A worker takes the job up; `false` if it ended while queued.
    fn take_up(&self) -> bool {
        let mut status = self.status();
        let open = !status.is_final();
        if open {
            *status = JobStatus::Running;
            self.started_at_ms.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert_with(store::now_ms);
        }
        open
    }

    /// The event of the job's end now, with its duration and mean speed (and, for a success,
    /// where its result is).
    fn final_event(&self, end: JobEnd<'_>, partial: Option<PartialMoments>) -> JobEvent {
        let (status, runs_done, error) = (end.status(), end.runs_done(), end.error().map(str::to_owned));
        let (id, runs_total) = {
            let now = self.events.borrow();
            (now.id.clone(), now.progress.runs_total)
        };
        let started = *self.started_at_ms.lock().unwrap_or_else(|p| p.into_inner());
        JobEvent {
            partial,
            result_url: (status == JobStatus::Succeeded).then(|| (self.result_url)(&id)),
            progress: JobProgress::ended(runs_done, runs_total, self.steps, started, store::now_ms()),
            ..JobEvent::at_rest(&id, status, runs_done, runs_total, error)
        }
    }

    /// The job has ended (and the store says so): publish its final event.
    fn end(&self, end: JobEnd<'_>, partial: Option<PartialMoments>) -> JobEvent {
        let mut guard = self.status();
        *guard = end.status();
        let event = self.final_event(end, partial);
        self.events.send_replace(event.clone());
        event
    }
}

/// A job on the queue: only its id and live state. The spec (the whole trajectory: about
/// 280 MB parsed for 5 M steps) stays in the store until a worker takes the job up, so a full
/// queue holds a few hundred bytes per job, not gigabytes.
struct Queued {
    live: Arc<LiveJob>,
    id: String,
}

/// The queue, the workers and the live jobs.
pub struct JobManager {
    pub store: Arc<dyn JobStore>,
    /// Set with the PostgreSQL store: jobs are shared with the other replicas (`shared.rs`)
    /// instead of run from this process's queue.
    shared: Option<shared::Shared>,
    live: Mutex<HashMap<String, Arc<LiveJob>>>,
    queue: mpsc::Sender<Queued>,
    queue_capacity: usize,
    stopping: AtomicBool,
    callbacks: CallbackPolicy,
    /// Where a job's result is: the API's URL for it.
    result_url: fn(&str) -> String,
    /// Jobs a worker is executing now.
    running: AtomicUsize,
}

impl JobManager {
    /// Start `concurrency` workers and requeue the store's unfinished jobs (a job whose stored
    /// request cannot be read fails here). `result_url` names a job's result in its events.
    /// With the PostgreSQL store, the workers share every replica's jobs instead (nothing to
    /// requeue: unfinished jobs' chunks are claimed again once their leases run out).
    pub async fn start(
        backend: StoreBackend,
        queue_capacity: usize,
        concurrency: usize,
        callbacks: CallbackPolicy,
        result_url: fn(&str) -> String,
    ) -> Result<Arc<Self>, JobError> {
        let (store, shared): (Arc<dyn JobStore>, _) = match backend {
            StoreBackend::Sqlite(store) => (Arc::new(store), None),
            StoreBackend::Postgres { store, lease } => {
                let store = Arc::new(store);
                (store.clone() as Arc<dyn JobStore>, Some(shared::Shared::new(store, lease)))
            }
        };
        let reader = store.clone();
        let is_shared = shared.is_some();
        // Only the ids and progress stay in memory; a stored request that cannot be read fails
        // when a worker takes its job up.
        let unfinished = blocking(move || {
            if is_shared {
                return Ok(Vec::new());
            }
            let summaries = reader.unfinished()?.into_iter().map(|r| JobRecord {
                request: String::new(),
                checkpoint: None,
                result: None,
                ..r
            });
            Ok(summaries.collect::<Vec<_>>())
        })
        .await?;
        // Room for the requeued jobs on top of the configured capacity, so a restart never drops any.
        let (tx, rx) = mpsc::channel(queue_capacity.max(1) + unfinished.len());
        let manager = Arc::new(Self {
            store,
            shared,
            live: Mutex::new(HashMap::new()),
            queue: tx,
            queue_capacity: queue_capacity.max(1),
            stopping: AtomicBool::new(false),
            callbacks,
            result_url,
            running: AtomicUsize::new(0),
        });
        if is_shared {
            for _ in 0..concurrency.max(1) {
                tokio::spawn(manager.clone().shared_worker());
            }
            return Ok(manager);
        }
        for record in unfinished {
            tracing::info!(job = %record.id, runs_done = record.runs_done, "requeueing unfinished job");
            let live = manager.register(&record, record.runs_done);
            let _ = manager.queue.try_send(Queued { live, id: record.id });
        }
        let rx = Arc::new(tokio::sync::Mutex::new(rx));
        for _ in 0..concurrency.max(1) {
            let (manager, rx) = (manager.clone(), rx.clone());
            tokio::spawn(async move {
                loop {
                    let Some(job) = rx.lock().await.recv().await else { break };
                    manager.work(job).await;
                }
            });
        }
        Ok(manager)
    }

    /// A job's events for a watcher: the live job's channel in this process, or (shared store)
    /// a mirror of the job's row, wherever it runs. `None` if it has ended.
    pub fn watch(self: &Arc<Self>, record: &JobRecord) -> Option<watch::Receiver<JobEvent>> {
        if self.shared.is_some() {
            return self.mirror(record);
        }
        self.live(&record.id).map(|live| live.events.subscribe())
    }

    /// Whether jobs are shared with other replicas (the PostgreSQL store).
    pub fn is_shared(&self) -> bool {
        self.shared.is_some()
    }

    /// Run one job on a blocking thread, then drop its live entry and send its callback.
    async fn work(self: &Arc<Self>, job: Queued) {
        let (id, live) = (job.id.clone(), job.live.clone());
        crate::telemetry::set_jobs_running(self.running.fetch_add(1, Ordering::SeqCst) + 1);
        let store = self.store.clone();
        let outcome = tokio::task::spawn_blocking(move || runner::execute(&*store, &job)).await;
        let now_running = self.running.fetch_sub(1, Ordering::SeqCst) - 1;
        crate::telemetry::set_jobs_running(now_running);
        if now_running == 0 {
            crate::telemetry::set_mc_rate(0.0);
        }
        let (ended, callback_url) = match outcome {
            Ok(ended) => ended,
            Err(e) => {
                tracing::error!(job = %id, error = %e, "job worker panicked");
                let (store, key) = (self.store.clone(), id.clone());
                let end = JobEnd::Failed { error: "internal error" };
                let _ = blocking(move || store.finish(&key, end)).await;
                (Some(live.end(end, None)), None)
            }
        };
        // None: halted by shutdown, it stays live until the process exits.
        let Some(event) = ended else { return };
        self.lock_live().remove(&id);
        crate::telemetry::job_finished(event.status.as_str());
        if let Some(url) = callback_url {
            // The callback carries the job's end, not its last partial moments.
            let body = JobEvent { partial: None, ..event };
            let policy = self.callbacks.clone();
            tokio::spawn(async move { callback::deliver(&policy, &url, &body).await });
        }
    }

    fn lock_live(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<LiveJob>>> {
        self.live.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn register(&self, record: &JobRecord, runs_done: u64) -> Arc<LiveJob> {
        let (id, status) = (&record.id, record.status);
        let (events, _) = watch::channel(JobEvent::at_rest(id, status, runs_done, record.runs_total, None));
        let live = Arc::new(LiveJob {
            cancelled: AtomicBool::new(false),
            halt: AtomicBool::new(false),
            events,
            steps: record.steps,
            result_url: self.result_url,
            started_at_ms: Mutex::new(record.started_at_ms),
            status: Mutex::new(status),
        });
        self.lock_live().insert(id.to_owned(), live.clone());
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

    /// Store `spec` as the new queued job `id`, with the room it will still need.
    fn store_spec(&self, id: &str, spec: &JobSpec) -> Result<JobRecord, JobError> {
        let json = serde_json::to_string(spec)
            .map_err(|e| JobError::Sqlite(rusqlite::Error::ToSqlConversionFailure(e.into())))?;
        self.store.insert(NewJob {
            id,
            request: &json,
            seed: spec.seed,
            runs_total: spec.runs,
            steps: spec.steps() as u64,
            reserve_bytes: spec.storage_needed(),
        })
    }

    /// Store and enqueue a validated job (call it off the async runtime: it writes the store).
    /// The queue gets the id only; the worker reads the spec back from the store.
    pub fn submit(&self, id: &str, spec: JobSpec) -> Result<JobRecord, JobError> {
        if self.stopping.load(Ordering::SeqCst) {
            return Err(JobError::ShuttingDown);
        }
        // The queue slot is reserved before the row is written, so that a refused job leaves no
        // row (checking the length first and sending after the insert raced: concurrent
        // submitters could all pass the check and then find the queue full).
        if let Some(sh) = &self.shared {
            // The queue is the cluster's: jobs no worker has started yet.
            let waiting = sh.store.queued_count()? as usize;
            if waiting >= self.queue_capacity {
                return Err(JobError::QueueFull(waiting));
            }
            return self.store_spec(id, &spec);
        }
        let Ok(slot) = self.queue.try_reserve() else {
            return Err(JobError::QueueFull(self.queued()));
        };
        // The reservation counts itself; the channel has room for requeued jobs beyond it.
        let waiting = self.queued();
        if waiting > self.queue_capacity {
            return Err(JobError::QueueFull(waiting - 1));
        }
        let record = self.store_spec(id, &spec)?;
        let live = self.register(&record, 0);
        drop(spec);
        slot.send(Queued { live, id: id.to_owned() });
        Ok(record)
    }

    /// Cancel a queued or running job; `Ok(false)` if it had already ended. Call it off the
    /// async runtime: ending a queued job writes the store.
    pub fn cancel(&self, id: &str) -> Result<bool, JobError> {
        if self.shared.is_some() {
            return self.cancel_shared(id);
        }
        let Some(live) = self.live(id) else { return Ok(false) };
        live.cancelled.store(true, Ordering::SeqCst);
        live.halt.store(true, Ordering::SeqCst);
        let mut status = live.status();
        if *status == JobStatus::Queued {
            // Not started: end it now. A worker taking it up waits for this lock, then skips it;
            // if the store write fails, it stays queued and the worker ends it (halt is set).
            let runs_done = live.events.borrow().progress.runs_done;
            let end = JobEnd::Cancelled { runs_done };
            self.store.finish(id, end)?;
            *status = end.status();
            live.events.send_replace(live.final_event(end, None));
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
}
