//! The job store: the [`JobStore`] interface both backends give, and the default backend, an
//! embedded SQLite file (WAL mode) holding every job's request, status, checkpoint and result,
//! so jobs survive restarts (kill -9 included). The PostgreSQL backend, shared by replicas, is
//! in `postgres.rs`.
//!
//! `rusqlite::Connection` is not `Sync`; one connection behind a mutex is plenty for a store
//! written a few times a second. Every call blocks: callers on the async runtime go through `spawn_blocking`.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{params, Connection, OptionalExtension};

use super::JobError;
use crate::wire::job::{JobEvent, JobProgress, JobStatus};

/// One row of the store.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: String,
    /// Insertion order, for newest-first listing and cursors.
    pub seq: i64,
    pub created_at_ms: i64,
    /// When a worker first took the job up (kept across restarts); none while it waits.
    pub started_at_ms: Option<i64>,
    /// The last change; once the job has ended, when it ended.
    pub updated_at_ms: i64,
    pub status: JobStatus,
    /// The validated request, as JSON.
    pub request: String,
    pub seed: u64,
    pub runs_total: u64,
    pub runs_done: u64,
    pub steps: u64,
    /// The engine's partial state, as JSON (see `sim::McAccumulator`).
    pub checkpoint: Option<String>,
    /// The final result, as JSON.
    pub result: Option<String>,
    pub error: Option<String>,
}

/// A job to store: what its row is made of at submission.
#[derive(Debug, Clone, Copy)]
pub struct NewJob<'a> {
    pub id: &'a str,
    /// The spec as JSON (stored compressed).
    pub request: &'a str,
    pub seed: u64,
    pub runs_total: u64,
    pub steps: u64,
    /// What the job will still write (its checkpoints and result:
    /// [`JobSpec::storage_needed`](super::JobSpec::storage_needed)).
    pub reserve_bytes: u64,
}

/// How a job ended: what its row keeps, and so what its final event says. A success always
/// has its result and a failure its message, so a store cannot record one without it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JobEnd<'a> {
    /// Every run done; `result` is the result's JSON.
    Succeeded { runs: u64, result: &'a str },
    /// Stopped by an error, which the row keeps (with no runs counted).
    Failed { error: &'a str },
    /// Stopped by its user after `runs_done` merged runs.
    Cancelled { runs_done: u64 },
}

impl JobEnd<'_> {
    pub fn status(&self) -> JobStatus {
        match self {
            Self::Succeeded { .. } => JobStatus::Succeeded,
            Self::Failed { .. } => JobStatus::Failed,
            Self::Cancelled { .. } => JobStatus::Cancelled,
        }
    }

    pub fn runs_done(&self) -> u64 {
        match *self {
            Self::Succeeded { runs, .. } => runs,
            Self::Failed { .. } => 0,
            Self::Cancelled { runs_done } => runs_done,
        }
    }

    pub fn result(&self) -> Option<&str> {
        match self {
            Self::Succeeded { result, .. } => Some(result),
            _ => None,
        }
    }

    pub fn error(&self) -> Option<&str> {
        match self {
            Self::Failed { error } => Some(error),
            _ => None,
        }
    }
}

impl JobRecord {
    /// The event this stored row stands for (for watchers of a job not live in this process);
    /// `result_url` names a result.
    pub fn event(&self, result_url: fn(&str) -> String) -> JobEvent {
        JobEvent {
            progress: self.progress_at_rest(),
            result_url: (self.status == JobStatus::Succeeded).then(|| result_url(&self.id)),
            ..JobEvent::at_rest(&self.id, self.status, self.runs_done, self.runs_total, self.error.clone())
        }
    }

    /// The row a store has just inserted: queued, nothing run yet (built, not read back).
    pub fn inserted(job: &NewJob<'_>, seq: i64, now_ms: i64) -> Self {
        Self {
            id: job.id.to_owned(),
            seq,
            created_at_ms: now_ms,
            started_at_ms: None,
            updated_at_ms: now_ms,
            status: JobStatus::Queued,
            request: job.request.to_owned(),
            seed: job.seed,
            runs_total: job.runs_total,
            runs_done: 0,
            steps: job.steps,
            checkpoint: None,
            result: None,
            error: None,
        }
    }

    /// Its progress as stored: for an ended job, with its duration and mean speed.
    pub fn progress_at_rest(&self) -> JobProgress {
        if self.status.is_final() {
            JobProgress::ended(self.runs_done, self.runs_total, self.steps, self.started_at_ms, self.updated_at_ms)
        } else {
            JobProgress { runs_done: self.runs_done, runs_total: self.runs_total, ..Default::default() }
        }
    }
}

/// The `user_version` of the schema this build writes; a newer one is refused.
/// 2 added `started_at_ms` (a version-1 file gains the column on open); 3 added
/// `request_zstd`, where requests are now stored (older rows keep theirs in `request`); 4 added
/// `reserved_bytes`, what an accepted job reserves for its later writes; 5 put the summary
/// columns before the large ones (a rebuild of the table) and added `checkpoint_bytes`.
pub const SCHEMA_VERSION: i64 = 5;

/// zstd level of stored requests: the default, fast to write (a 5 M-step request in about
/// 0.1 s) and, on the JSON of float columns, several times smaller than the text.
const REQUEST_ZSTD_LEVEL: i32 = 3;

/// A request as a store keeps it (both stores): its JSON, zstd-compressed. The JSON of a
/// validated request spells out every column in full precision (`beta` even when the client
/// sent none), several times the body that was posted.
pub(crate) fn pack_request(json: &str) -> Result<Vec<u8>, JobError> {
    zstd::bulk::compress(json.as_bytes(), REQUEST_ZSTD_LEVEL)
        .map_err(|e| JobError::Encoding(format!("the request could not be compressed: {e}")))
}

/// The JSON of a stored request: unpacked from `packed` when the row has it, else the
/// plain `text` of a row written before requests were compressed.
pub(crate) fn unpack_request(text: String, packed: Option<&[u8]>) -> Result<String, String> {
    let Some(packed) = packed else { return Ok(text) };
    let json = zstd::stream::decode_all(packed).map_err(|e| format!("the stored request does not decompress: {e}"))?;
    String::from_utf8(json).map_err(|e| format!("the stored request is not text: {e}"))
}

/// A file next to the store saying it once held a store: an emptied or missing store file is
/// then damage (lost jobs), not a first start.
const MARKER: &str = "jobs.sqlite3.held";

const DAMAGED_TODO: &str = "The server will not start on it, so that no job is lost silently: stop, \
     keep a copy of the folder, then restore jobs.sqlite3 from a backup (or try `sqlite3 jobs.sqlite3 .recover`); \
     to start over with an empty store instead, move jobs.sqlite3* and jobs.sqlite3.held away";

/// What the job manager and the API need of a store, whichever backend. Every call blocks:
/// callers on the async runtime go through `spawn_blocking`.
pub trait JobStore: Send + Sync {
    /// Store a new `queued` job that will still write about `job.reserve_bytes`. The SQLite
    /// store refuses it ([`JobError::NoRoom`]) when its file system, less what the accepted
    /// unfinished jobs have reserved, cannot hold that; PostgreSQL's disk is not visible from
    /// here, so it reserves nothing.
    fn insert(&self, job: NewJob<'_>) -> Result<JobRecord, JobError>;
    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError>;
    /// Newest first, summary columns only; `before` is the previous page's last `seq`.
    fn list(&self, limit: usize, before: Option<i64>) -> Result<Vec<JobRecord>, JobError>;
    /// Queued and running jobs, oldest first.
    fn unfinished(&self) -> Result<Vec<JobRecord>, JobError>;
    fn set_status(&self, id: &str, status: JobStatus) -> Result<(), JobError>;
    /// Record merged progress: the checkpoint and the count together.
    fn checkpoint(&self, id: &str, runs_done: u64, checkpoint: &str) -> Result<(), JobError>;
    /// The end of a job: its final status with the result or the error.
    fn finish(&self, id: &str, end: JobEnd<'_>) -> Result<(), JobError>;
    /// Remove an ended job; `Ok(false)` if there is no such ended job.
    fn delete_finished(&self, id: &str) -> Result<bool, JobError>;
    /// Remove the jobs that ended before `cutoff_ms`; returns how many.
    fn delete_finished_before(&self, cutoff_ms: i64) -> Result<usize, JobError>;
    /// The readiness probe: a committed write and a read of the jobs table.
    fn health(&self) -> Result<(), String>;
    /// The store's size in bytes.
    fn size_bytes(&self) -> Result<u64, JobError>;
}

/// The embedded SQLite backend (the default).
pub struct SqliteStore {
    conn: Mutex<Connection>,
    /// The folder holding the file: its file system's free space bounds what may be accepted.
    dir: std::path::PathBuf,
    /// The last write's failure, while writes fail (readiness reports it).
    write_failure: Mutex<Option<WriteFailure>>,
}

/// Smallest readiness probe: a run of pages about the size of a small job.
const PROBE_MIN_BYTES: usize = 64 * 1024;
/// Largest readiness probe: a refused write bigger than this (a huge trajectory) does not keep
/// the service unready while ordinary jobs still fit.
const PROBE_MAX_BYTES: usize = 8 * 1024 * 1024;

/// Why writes are failing, kept until a write shows they no longer do.
#[derive(Debug)]
struct WriteFailure {
    /// For a failure for want of space: how many bytes the refused write needed (capped), so
    /// only a write at least that large shows that space is back. A small checkpoint update
    /// fitting in a nearly full file proves nothing for the job that was refused.
    needed: Option<usize>,
}

/// The summary columns first, the large ones (a request, a checkpoint, a result: megabytes
/// each) last: SQLite reads a row's columns in order, following its overflow pages, so a
/// listing that needs only the leading columns never touches the large ones (issue 28,
/// finding 9: listing 8 rows took 1.6 s when `error` and `started_at_ms` came after them).
/// `checkpoint_bytes` is the size of the job's last checkpoint, what it has written of its
/// reservation, kept so that the sum of the reservations does not read the checkpoints either
/// (and kept after the checkpoint itself is dropped at the job's end).
const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    created_at_ms INTEGER NOT NULL,
    updated_at_ms INTEGER NOT NULL,
    started_at_ms INTEGER,
    status        TEXT NOT NULL,
    seed          INTEGER NOT NULL,
    runs_total    INTEGER NOT NULL,
    runs_done     INTEGER NOT NULL,
    steps         INTEGER NOT NULL,
    reserved_bytes INTEGER NOT NULL DEFAULT 0,
    checkpoint_bytes INTEGER NOT NULL DEFAULT 0,
    error         TEXT,
    request       TEXT NOT NULL,
    request_zstd  BLOB,
    checkpoint    TEXT,
    result        TEXT
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status);
";

/// The jobs table's columns in [`SCHEMA`]'s order: a file whose table has another order
/// (written before version 5) is rebuilt in this one when it is opened.
const LAYOUT: [&str; 17] = [
    "seq",
    "id",
    "created_at_ms",
    "updated_at_ms",
    "started_at_ms",
    "status",
    "seed",
    "runs_total",
    "runs_done",
    "steps",
    "reserved_bytes",
    "checkpoint_bytes",
    "error",
    "request",
    "request_zstd",
    "checkpoint",
    "result",
];

const COLUMNS: &str =
    "id, seq, created_at_ms, updated_at_ms, started_at_ms, status, seed, runs_total, runs_done, steps, \
     error, request, request_zstd, checkpoint, result";

/// [`COLUMNS`] with the large ones left empty: literals, so SQLite reads only the leading
/// columns of each row.
const SUMMARY_COLUMNS: &str =
    "id, seq, created_at_ms, updated_at_ms, started_at_ms, status, seed, runs_total, runs_done, \
     steps, error, '', NULL, NULL, NULL";

/// What the accepted unfinished jobs have reserved and not yet written (their reservation less
/// their stored checkpoint and result), and how many they are.
fn reserved(conn: &Connection) -> Result<(u64, u64), JobError> {
    let (bytes, jobs): (i64, i64) = conn.query_row(
        "SELECT COALESCE(SUM(MAX(reserved_bytes - checkpoint_bytes, 0)), 0), count(*)
         FROM jobs WHERE status IN ('queued', 'running') AND reserved_bytes > 0",
        [],
        |r| Ok((r.get(0)?, r.get(1)?)),
    )?;
    Ok((bytes.max(0) as u64, jobs.max(0) as u64))
}

/// The bytes an unprivileged process may still write on the file system holding `dir`
/// (statvfs: available blocks × fragment size); `None` where it cannot be asked.
fn free_disk_bytes(dir: &Path) -> Option<u64> {
    #[cfg(unix)]
    {
        let stat = rustix::fs::statvfs(dir).ok()?;
        Some(stat.f_bavail.saturating_mul(stat.f_frsize))
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        None
    }
}

pub(crate) fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64)
}

fn from_row(row: &rusqlite::Row<'_>) -> rusqlite::Result<JobRecord> {
    Ok(JobRecord {
        id: row.get(0)?,
        seq: row.get(1)?,
        created_at_ms: row.get(2)?,
        updated_at_ms: row.get(3)?,
        started_at_ms: row.get(4)?,
        status: JobStatus::parse(&row.get::<_, String>(5)?),
        // SQLite integers are i64; seeds use all 64 bits, so they are stored bit-cast.
        seed: row.get::<_, i64>(6)? as u64,
        runs_total: row.get::<_, i64>(7)? as u64,
        runs_done: row.get::<_, i64>(8)? as u64,
        steps: row.get::<_, i64>(9)? as u64,
        error: row.get(10)?,
        request: unpack_request(row.get(11)?, row.get_ref(12)?.as_blob_or_null()?)
            .map_err(|e| rusqlite::Error::FromSqlConversionFailure(12, rusqlite::types::Type::Blob, e.into()))?,
        checkpoint: row.get(13)?,
        result: row.get(14)?,
    })
}

/// The jobs table's columns, in order.
fn table_columns(conn: &Connection) -> rusqlite::Result<Vec<String>> {
    let mut stmt = conn.prepare("SELECT name FROM pragma_table_info('jobs') ORDER BY cid")?;
    let names = stmt.query_map([], |r| r.get(0))?;
    names.collect()
}

/// Rebuild the jobs table in [`LAYOUT`]'s order (version 5), in one transaction: every row
/// copied by column name, each job's checkpoint size kept in `checkpoint_bytes`,
/// and the checkpoints of ended jobs dropped (nothing reads them; a success's was kept
/// beside its result, 29× the body in all: issue 28, finding 9). The AUTOINCREMENT counter
/// is carried over, so a deleted job's `seq` is never given again.
fn rebuild_in_layout(conn: &Connection) -> rusqlite::Result<()> {
    let create = SCHEMA
        .replace("CREATE TABLE IF NOT EXISTS jobs (", "CREATE TABLE jobs_v5 (")
        .replace("CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status);", "");
    let columns = LAYOUT.join(", ");
    let copied = LAYOUT
        .map(|c| match c {
            "checkpoint_bytes" => "COALESCE(length(CAST(checkpoint AS BLOB)), 0)",
            "checkpoint" => "CASE WHEN status IN ('queued', 'running') THEN checkpoint END",
            other => other,
        })
        .join(", ");
    conn.execute_batch(&format!(
        "BEGIN IMMEDIATE;
         {create}
         INSERT INTO jobs_v5 ({columns}) SELECT {copied} FROM jobs ORDER BY seq;
         CREATE TEMP TABLE counter AS SELECT seq FROM sqlite_sequence WHERE name = 'jobs';
         DROP TABLE jobs;
         ALTER TABLE jobs_v5 RENAME TO jobs;
         DELETE FROM sqlite_sequence WHERE name = 'jobs';
         INSERT INTO sqlite_sequence (name, seq)
             SELECT 'jobs', MAX(COALESCE((SELECT MAX(seq) FROM temp.counter), 0), COALESCE((SELECT MAX(seq) FROM jobs), 0));
         DROP TABLE temp.counter;
         CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status);
         COMMIT;"
    ))
    .inspect_err(|_| {
        let _ = conn.execute_batch("ROLLBACK;");
    })
}

impl SqliteStore {
    /// Open (or create) `dir/jobs.sqlite3`, refusing a damaged one: it must pass
    /// `PRAGMA quick_check`, have a known schema version, and — when the folder's marker says
    /// a store was here — still hold the jobs table.
    pub fn open(dir: &Path) -> Result<Self, JobError> {
        std::fs::create_dir_all(dir).map_err(|source| JobError::Io { path: dir.display().to_string(), source })?;
        let path = dir.join("jobs.sqlite3");
        let damaged = |what: String| JobError::Damaged { path: path.display().to_string(), what, todo: DAMAGED_TODO };
        let held = dir.join(MARKER).exists();
        let conn = Connection::open(&path)?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        let check: Result<String, rusqlite::Error> = conn.query_row("PRAGMA quick_check", [], |r| r.get(0));
        match check {
            Ok(ok) if ok == "ok" => {}
            Ok(problem) => return Err(damaged(format!("PRAGMA quick_check reports {problem:?}"))),
            Err(e) => return Err(damaged(format!("it cannot be read ({e})"))),
        }
        let has_table: bool = conn
            .query_row("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = 'jobs'", [], |r| {
                r.get::<_, i64>(0)
            })
            .map_err(|e| damaged(format!("it cannot be read ({e})")))?
            > 0;
        if held && !has_table {
            return Err(damaged(format!(
                "the folder held a job store ({MARKER} is there) but jobs.sqlite3 is empty or missing its jobs table"
            )));
        }
        let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if version > SCHEMA_VERSION {
            return Err(damaged(format!(
                "its schema version {version} is newer than this build's {SCHEMA_VERSION} (written by a newer driftcast)"
            )));
        }
        // Version 0 with the table: written before versions were recorded, the same schema.
        conn.pragma_update(None, "journal_mode", "WAL")?;
        // FULL: a checkpoint that was acknowledged survives a power cut, not only a kill -9.
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.execute_batch(SCHEMA)?;
        // Version 1 had no start time: add the column (its jobs report no duration).
        if conn.prepare("SELECT started_at_ms FROM jobs LIMIT 0").is_err() {
            conn.execute_batch("ALTER TABLE jobs ADD COLUMN started_at_ms INTEGER")?;
        }
        // Version 2 stored requests as text: add the column for compressed ones (the old rows
        // stay as they are, read from `request`).
        if conn.prepare("SELECT request_zstd FROM jobs LIMIT 0").is_err() {
            conn.execute_batch("ALTER TABLE jobs ADD COLUMN request_zstd BLOB")?;
        }
        // Version 3 reserved no space for a job's later writes: add the column (its jobs
        // reserve none).
        if conn.prepare("SELECT reserved_bytes FROM jobs LIMIT 0").is_err() {
            conn.execute_batch("ALTER TABLE jobs ADD COLUMN reserved_bytes INTEGER NOT NULL DEFAULT 0")?;
        }
        // Version 4 and older kept the large columns before some summary ones, and had no
        // `checkpoint_bytes`: rebuild the table in today's order (once; it copies every row).
        if conn.prepare("SELECT checkpoint_bytes FROM jobs LIMIT 0").is_err() {
            conn.execute_batch("ALTER TABLE jobs ADD COLUMN checkpoint_bytes INTEGER NOT NULL DEFAULT 0")?;
        }
        if table_columns(&conn)? != LAYOUT {
            tracing::info!("rebuilding the job store's table with its summary columns first (schema version 5)");
            rebuild_in_layout(&conn)?;
        }
        conn.execute_batch(
            "CREATE TABLE IF NOT EXISTS probe (k INTEGER PRIMARY KEY, v BLOB); INSERT OR IGNORE INTO probe VALUES (1, NULL);",
        )?;
        conn.pragma_update(None, "user_version", SCHEMA_VERSION)?;
        if !held {
            std::fs::write(dir.join(MARKER), "this folder holds a driftcast job store (jobs.sqlite3)\n")
                .map_err(|source| JobError::Io { path: dir.join(MARKER).display().to_string(), source })?;
        }
        Ok(Self { conn: Mutex::new(conn), dir: dir.to_path_buf(), write_failure: Mutex::new(None) })
    }

    /// Note a write's outcome: a failure is kept (readiness reports it) until a write succeeds.
    fn noted<T>(&self, result: Result<T, rusqlite::Error>) -> Result<T, JobError> {
        self.noted_sized(result, 0)
    }

    /// [`Self::noted`] for a write of about `bytes`: a failure for want of space is cleared
    /// only by a write at least as large as the one refused.
    fn noted_sized<T>(&self, result: Result<T, rusqlite::Error>, bytes: usize) -> Result<T, JobError> {
        let mut failure = self.write_failure.lock().unwrap_or_else(|p| p.into_inner());
        match result {
            Ok(v) => {
                if failure.as_ref().is_some_and(|f| f.needed.is_none_or(|needed| bytes >= needed)) {
                    *failure = None;
                }
                Ok(v)
            }
            Err(e) => {
                let full =
                    matches!(&e, rusqlite::Error::SqliteFailure(f, _) if f.code == rusqlite::ErrorCode::DiskFull);
                let needed = full.then(|| bytes.clamp(PROBE_MIN_BYTES, PROBE_MAX_BYTES));
                *failure = Some(WriteFailure { needed });
                Err(e.into())
            }
        }
    }

    /// Limit the file to about `bytes` (SQLite's `max_page_count`): past it, writes fail as
    /// on a full disk.
    pub fn set_max_bytes(&self, bytes: u64) -> Result<(), JobError> {
        let conn = self.conn();
        let page: i64 = conn.query_row("PRAGMA page_size", [], |r| r.get(0))?;
        let pages = (bytes / page.max(512) as u64).max(1);
        conn.query_row(&format!("PRAGMA max_page_count = {pages}"), [], |_| Ok(()))?;
        Ok(())
    }

    /// `Err(JobError::NoRoom)` unless the store's room, less what the accepted unfinished jobs
    /// have reserved, holds `needed` bytes.
    fn has_room(&self, conn: &Connection, needed: u64) -> Result<(), JobError> {
        let Some(room) = self.room(conn)? else { return Ok(()) };
        let (reserved, jobs) = reserved(conn)?;
        if room < reserved.saturating_add(needed) {
            // The exact figures are for the operator's log; the client's answer rounds them.
            tracing::warn!(needed, room, reserved, jobs, "job refused: the job store has no room for it");
            return Err(JobError::NoRoom { needed, room, reserved, jobs });
        }
        Ok(())
    }

    /// The bytes the store can still take: its free pages, plus what the file may grow by —
    /// the free space of its file system (for unprivileged users), within the page limit
    /// (`DRIFTCAST_STORE_MAX_BYTES`). `None` when the file system cannot be asked.
    fn room(&self, conn: &Connection) -> Result<Option<u64>, JobError> {
        let pragma = |name: &str| conn.query_row(&format!("PRAGMA {name}"), [], |r| r.get::<_, i64>(0));
        let page = pragma("page_size")?.max(512) as u64;
        let free_pages = pragma("freelist_count")?.max(0) as u64;
        let page_limit = (pragma("max_page_count")? - pragma("page_count")?).max(0) as u64;
        let Some(disk) = free_disk_bytes(&self.dir) else { return Ok(None) };
        Ok(Some(free_pages * page + disk.min(page_limit.saturating_mul(page))))
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave SQLite inconsistent (it has its own
        // transactions), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether the store can be written (the readiness probe).
    pub fn is_writable(&self) -> bool {
        self.health().is_ok()
    }

    /// `PRAGMA integrity_check` == "ok".
    pub fn integrity_ok(&self) -> Result<bool, JobError> {
        let s: String = self.conn().query_row("PRAGMA integrity_check", [], |r| r.get(0))?;
        Ok(s == "ok")
    }
}

impl JobStore for SqliteStore {
    /// Store a new job, refused with [`JobError::NoRoom`] when the store cannot hold its
    /// request (twice: file and write-ahead log) and the `reserve_bytes` it will still write,
    /// beside what the accepted unfinished jobs have reserved. Checked and written under the
    /// connection's lock, so concurrent submissions cannot all pass on the same room.
    fn insert(&self, job: NewJob<'_>) -> Result<JobRecord, JobError> {
        let now = now_ms();
        let packed = pack_request(job.request)?;
        let conn = self.conn();
        let needed = job.reserve_bytes + 2 * packed.len() as u64;
        // A refusal here leaves readiness alone: nothing failed to write, and the room is
        // what clients' own jobs reserved, so a client could otherwise switch readiness off by
        // reserving the room and then posting one job too large (issue 28, finding 6).
        self.has_room(&conn, needed)?;
        self.noted_sized(conn.execute(
            "INSERT INTO jobs (id, created_at_ms, updated_at_ms, status, request, request_zstd, seed, runs_total, runs_done, steps, reserved_bytes)
             VALUES (?1, ?2, ?2, 'queued', '', ?3, ?4, ?5, 0, ?6, ?7)",
            params![
                job.id,
                now,
                packed,
                job.seed as i64,
                job.runs_total as i64,
                job.steps as i64,
                job.reserve_bytes.min(i64::MAX as u64) as i64
            ],
        ), needed as usize)?;
        // The row as written (`seq` is the rowid), not read back.
        Ok(JobRecord::inserted(&job, conn.last_insert_rowid(), now))
    }

    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError> {
        Ok(self.conn().query_row(&format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"), [id], from_row).optional()?)
    }

    /// Newest first; `before` is the `seq` cursor of the previous page's last job. Summary
    /// columns only: `request`, `checkpoint` and `result` (megabytes for a long trajectory)
    /// come back empty and, being the last columns of a row, are not read: a listing reads
    /// a few hundred bytes per job.
    fn list(&self, limit: usize, before: Option<i64>) -> Result<Vec<JobRecord>, JobError> {
        let conn = self.conn();
        let mut stmt =
            conn.prepare(&format!("SELECT {SUMMARY_COLUMNS} FROM jobs WHERE seq < ?1 ORDER BY seq DESC LIMIT ?2"))?;
        let rows = stmt.query_map(params![before.unwrap_or(i64::MAX), limit as i64], from_row)?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Jobs to pick up again after a restart, oldest first.
    fn unfinished(&self) -> Result<Vec<JobRecord>, JobError> {
        let conn = self.conn();
        let mut stmt = conn
            .prepare(&format!("SELECT {COLUMNS} FROM jobs WHERE status IN ('queued', 'running') ORDER BY seq ASC"))?;
        let rows = stmt.query_map([], from_row)?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    fn set_status(&self, id: &str, status: JobStatus) -> Result<(), JobError> {
        let result = self.conn().execute(
            "UPDATE jobs SET status = ?2, updated_at_ms = ?3,
                 started_at_ms = CASE WHEN ?2 = 'running' THEN COALESCE(started_at_ms, ?3) ELSE started_at_ms END
             WHERE id = ?1",
            params![id, status.as_str(), now_ms()],
        );
        self.noted(result)?;
        Ok(())
    }

    /// Record merged progress; the checkpoint and the count change together, in one statement.
    fn checkpoint(&self, id: &str, runs_done: u64, checkpoint: &str) -> Result<(), JobError> {
        let result = self.conn().execute(
            "UPDATE jobs SET runs_done = ?2, checkpoint = ?3, checkpoint_bytes = ?5, updated_at_ms = ?4 WHERE id = ?1",
            params![id, runs_done as i64, checkpoint, now_ms(), checkpoint.len() as i64],
        );
        self.noted(result)?;
        Ok(())
    }

    /// The end of a job: its final status with the result or the error. The checkpoint is
    /// dropped: nothing resumes an ended job, and a success's checkpoint beside its result
    /// made the row many times what it must hold (issue 28, finding 9).
    fn finish(&self, id: &str, end: JobEnd<'_>) -> Result<(), JobError> {
        let outcome = self.conn().execute(
            "UPDATE jobs SET status = ?2, runs_done = ?3, result = ?4, error = ?5, updated_at_ms = ?6, checkpoint = NULL
             WHERE id = ?1",
            params![id, end.status().as_str(), end.runs_done() as i64, end.result(), end.error(), now_ms()],
        );
        self.noted(outcome)?;
        Ok(())
    }

    /// Remove an ended job; `Ok(false)` if there is no such ended job.
    fn delete_finished(&self, id: &str) -> Result<bool, JobError> {
        let result = self
            .conn()
            .execute("DELETE FROM jobs WHERE id = ?1 AND status IN ('succeeded', 'failed', 'cancelled')", [id]);
        Ok(self.noted(result)? > 0)
    }

    /// Remove the jobs that ended before `cutoff_ms`; returns how many.
    fn delete_finished_before(&self, cutoff_ms: i64) -> Result<usize, JobError> {
        let result = self.conn().execute(
            "DELETE FROM jobs WHERE status IN ('succeeded', 'failed', 'cancelled') AND updated_at_ms < ?1",
            [cutoff_ms],
        );
        self.noted(result)
    }

    /// The readiness probe: the store must pass a committed write of a small job's size (so a
    /// full disk or page limit shows) and answer a read of its table; after a write that
    /// really failed for want of space, the probe is as large as that write (capped). What
    /// accepted jobs have reserved plays no part: reservations are made by clients, and
    /// readiness must not be theirs to switch off (issue 28, finding 6); a job that does not
    /// fit beside them is refused with 507 instead.
    fn health(&self) -> Result<(), String> {
        let bytes = {
            let failure = self.write_failure.lock().unwrap_or_else(|p| p.into_inner());
            failure.as_ref().and_then(|f| f.needed).unwrap_or(PROBE_MIN_BYTES)
        };
        let conn = self.conn();
        let probe = conn
            .execute_batch(&format!(
                "BEGIN IMMEDIATE; UPDATE probe SET v = zeroblob({bytes}) WHERE k = 1; COMMIT;
                 UPDATE probe SET v = NULL WHERE k = 1;"
            ))
            .and_then(|()| conn.query_row("SELECT count(*) FROM jobs", [], |r| r.get::<_, i64>(0)));
        if probe.is_err() {
            let _ = conn.execute_batch("ROLLBACK;");
        }
        drop(conn);
        match self.noted_sized(probe, bytes) {
            Ok(_) => Ok(()),
            Err(e) => Err(e.to_string()),
        }
    }

    /// The store's size in bytes (pages in use × page size).
    fn size_bytes(&self) -> Result<u64, JobError> {
        let conn = self.conn();
        let pages: i64 = conn.query_row("PRAGMA page_count", [], |r| r.get(0))?;
        let page: i64 = conn.query_row("PRAGMA page_size", [], |r| r.get(0))?;
        Ok((pages * page) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A new job of 10 runs over 5 steps, seed 1, reserving nothing.
    fn job<'a>(id: &'a str, request: &'a str) -> NewJob<'a> {
        NewJob { id, request, seed: 1, runs_total: 10, steps: 5, reserve_bytes: 0 }
    }

    /// A store file of schema `version`: today's schema without the column `without` (its SQL
    /// as in [`SCHEMA`]), holding one job `old` in `status` with `request`.
    fn old_store(dir: &std::path::Path, without: &str, version: i64, status: &str, request: &str, steps: i64) {
        let conn = Connection::open(dir.join("jobs.sqlite3")).unwrap();
        let schema = SCHEMA.replace(without, "");
        assert_ne!(schema, SCHEMA, "{without:?} is in today's schema");
        conn.execute_batch(&schema).unwrap();
        let runs_done = if status == "succeeded" { 10 } else { 0 };
        conn.execute(
            "INSERT INTO jobs (id, created_at_ms, updated_at_ms, status, request, seed, runs_total, runs_done, steps)
             VALUES ('old', 1, 2, ?1, ?2, 1, 10, ?3, ?4)",
            params![status, request, runs_done, steps],
        )
        .unwrap();
        conn.pragma_update(None, "user_version", version).unwrap();
    }

    /// A version-1 file (no `started_at_ms`) opens, gains the column, and its jobs keep
    /// working: an old ended job has no duration, a job started now has one.
    #[test]
    fn a_version_1_store_gains_the_start_time() {
        let dir = tempfile::tempdir().unwrap();
        old_store(dir.path(), ",\n    started_at_ms INTEGER", 1, "succeeded", "{}", 5);
        let store = SqliteStore::open(dir.path()).unwrap();
        let old = store.get("old").unwrap().unwrap();
        assert_eq!(old.started_at_ms, None);
        assert_eq!(old.progress_at_rest().duration_s, None);
        store.insert(job("new", "{}")).unwrap();
        store.set_status("new", JobStatus::Running).unwrap();
        let started = store.get("new").unwrap().unwrap().started_at_ms.expect("a start time");
        // A second `running` (a resume after a restart) keeps the first start.
        std::thread::sleep(std::time::Duration::from_millis(5));
        store.set_status("new", JobStatus::Running).unwrap();
        assert_eq!(store.get("new").unwrap().unwrap().started_at_ms, Some(started));
        store.finish("new", JobEnd::Succeeded { runs: 10, result: "{}" }).unwrap();
        let done = store.get("new").unwrap().unwrap().progress_at_rest();
        assert!(done.duration_s.is_some_and(|d| d >= 0.005), "{done:?}");
    }

    /// A version-2 file (requests as text, no `request_zstd`) opens as version 3: its rows
    /// keep their text requests and read as before; new rows are stored compressed, a fraction
    /// of their JSON, and read back the same.
    #[test]
    fn a_version_2_store_keeps_its_requests_and_new_ones_are_compressed() {
        let dir = tempfile::tempdir().unwrap();
        let old_request = r#"{"v":[1.0,2.0],"theta":[0.0,0.1]}"#;
        old_store(dir.path(), ",\n    request_zstd  BLOB", 2, "queued", old_request, 2);
        let store = SqliteStore::open(dir.path()).unwrap();
        assert_eq!(store.get("old").unwrap().unwrap().request, old_request);
        assert_eq!(store.unfinished().unwrap()[0].request, old_request);
        let values: Vec<String> = (0..50_000).map(|i| (1.0 + 1e-3 * f64::from(i).sin()).to_string()).collect();
        let new_request = format!(r#"{{"v":[{}],"beta":[{}]}}"#, values.join(","), vec!["0.0"; 50_000].join(","));
        store.insert(NewJob { steps: 50_000, ..job("new", &new_request) }).unwrap();
        assert_eq!(store.get("new").unwrap().unwrap().request, new_request);
        let (text, packed): (i64, i64) = store
            .conn()
            .query_row("SELECT length(request), length(request_zstd) FROM jobs WHERE id = 'new'", [], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .unwrap();
        assert_eq!(text, 0, "stored once");
        assert!((packed as usize) < new_request.len() / 2, "{packed} bytes for {} of JSON", new_request.len());
        let version: i64 = store.conn().query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(version, SCHEMA_VERSION);
    }

    /// A version-3 file (no `reserved_bytes`) opens as version 4: its unfinished jobs reserve
    /// nothing, a new job's reservation counts until it ends, less what it has written.
    #[test]
    fn a_version_3_store_gains_the_reservations() {
        let dir = tempfile::tempdir().unwrap();
        old_store(dir.path(), ",\n    reserved_bytes INTEGER NOT NULL DEFAULT 0", 3, "running", "{}", 5);
        let store = SqliteStore::open(dir.path()).unwrap();
        assert_eq!(reserved(&store.conn()).unwrap(), (0, 0));
        store.insert(NewJob { reserve_bytes: 5_000, ..job("new", "{}") }).unwrap();
        assert_eq!(reserved(&store.conn()).unwrap(), (5_000, 1));
        store.checkpoint("new", 5, &"7".repeat(1_000)).unwrap();
        assert_eq!(reserved(&store.conn()).unwrap(), (4_000, 1));
        store.finish("new", JobEnd::Succeeded { runs: 10, result: "{}" }).unwrap();
        assert_eq!(reserved(&store.conn()).unwrap(), (0, 0));
        let version: i64 = store.conn().query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(version, SCHEMA_VERSION);
    }

    /// The jobs table of versions 4 and earlier, as it was written: the large columns
    /// (`request`, `checkpoint`, `result`) before `error`, `started_at_ms` and the others.
    const SCHEMA_V4: &str = "
    CREATE TABLE jobs (
        seq           INTEGER PRIMARY KEY AUTOINCREMENT,
        id            TEXT NOT NULL UNIQUE,
        created_at_ms INTEGER NOT NULL,
        updated_at_ms INTEGER NOT NULL,
        status        TEXT NOT NULL,
        request       TEXT NOT NULL,
        seed          INTEGER NOT NULL,
        runs_total    INTEGER NOT NULL,
        runs_done     INTEGER NOT NULL,
        steps         INTEGER NOT NULL,
        checkpoint    TEXT,
        result        TEXT,
        error         TEXT,
        started_at_ms INTEGER,
        request_zstd  BLOB,
        reserved_bytes INTEGER NOT NULL DEFAULT 0
    );
    CREATE INDEX jobs_status ON jobs(status);
    CREATE TABLE probe (k INTEGER PRIMARY KEY, v BLOB); INSERT INTO probe VALUES (1, NULL);
    ";

    /// Pages the connection fetched (from its cache or the file) since the last call.
    fn pages_fetched(conn: &Connection) -> i64 {
        let mut total = 0;
        for op in [rusqlite::ffi::SQLITE_DBSTATUS_CACHE_HIT, rusqlite::ffi::SQLITE_DBSTATUS_CACHE_MISS] {
            let (mut now, mut high) = (0, 0);
            // SAFETY: the handle is the open connection's, used on this thread under its lock.
            let rc = unsafe { rusqlite::ffi::sqlite3_db_status(conn.handle(), op, &mut now, &mut high, 1) };
            assert_eq!(rc, rusqlite::ffi::SQLITE_OK);
            total += i64::from(now);
        }
        total
    }

    /// Issue 28, finding 9: a version-4 file (large columns before the summary ones) opens as
    /// version 5, rebuilt in today's column order: every row and the `seq` counter are kept,
    /// an ended job's checkpoint is dropped, an unfinished job keeps its checkpoint and what
    /// it wrote counts against its reservation.
    #[test]
    fn a_version_4_store_is_rebuilt_with_its_summary_columns_first() {
        let dir = tempfile::tempdir().unwrap();
        {
            let conn = Connection::open(dir.path().join("jobs.sqlite3")).unwrap();
            conn.execute_batch(SCHEMA_V4).unwrap();
            let packed = pack_request(r#"{"v":[1.0]}"#).unwrap();
            for (seq, id, status, checkpoint, result, error) in [
                (1, "done", "succeeded", Some("c".repeat(5_000)), Some("{\"r\":1}"), None),
                (2, "gone", "failed", None, None, Some("boom")),
                (3, "busy", "running", Some("k".repeat(3_000)), None, None),
                (9, "last", "queued", None, None, None),
            ] {
                conn.execute(
                    "INSERT INTO jobs (seq, id, created_at_ms, updated_at_ms, status, request, seed, runs_total, runs_done,
                         steps, checkpoint, result, error, started_at_ms, request_zstd, reserved_bytes)
                     VALUES (?1, ?2, 1, 2, ?3, '', -1, 10, 5, 1, ?4, ?5, ?6, 1, ?7, 10000)",
                    params![seq, id, status, checkpoint, result, error, packed],
                )
                .unwrap();
            }
            // The newest job was deleted: its seq must not be given again.
            conn.execute("DELETE FROM jobs WHERE id = 'last'", []).unwrap();
            conn.pragma_update(None, "user_version", 4).unwrap();
        }
        let store = SqliteStore::open(dir.path()).unwrap();
        assert_eq!(table_columns(&store.conn()).unwrap(), LAYOUT);
        let version: i64 = store.conn().query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(version, SCHEMA_VERSION);
        let done = store.get("done").unwrap().unwrap();
        assert_eq!(
            (done.status, done.checkpoint, done.result.as_deref()),
            (JobStatus::Succeeded, None, Some("{\"r\":1}"))
        );
        assert_eq!((done.seed, done.started_at_ms, done.request.as_str()), (u64::MAX, Some(1), r#"{"v":[1.0]}"#));
        assert_eq!(store.get("gone").unwrap().unwrap().error.as_deref(), Some("boom"));
        let busy = store.get("busy").unwrap().unwrap();
        assert_eq!(busy.checkpoint.as_deref().map(str::len), Some(3_000));
        assert_eq!(reserved(&store.conn()).unwrap(), (7_000, 1), "the running job wrote 3 000 of its 10 000");
        let new = store.insert(job("new", "{}")).unwrap();
        assert_eq!(new.seq, 10, "after the deleted job's 9");
        assert_eq!(
            store.list(10, None).unwrap().iter().map(|r| r.id.as_str()).collect::<Vec<_>>(),
            ["new", "busy", "gone", "done"]
        );
        assert!(store.integrity_ok().unwrap());
        drop(store);
        // Opening it again rebuilds nothing.
        let store = SqliteStore::open(dir.path()).unwrap();
        assert_eq!(store.get("new").unwrap().unwrap().seq, 10);
    }

    /// Issue 28, finding 9: a job's row after success holds its request and its result, not
    /// its last checkpoint too.
    #[test]
    fn a_succeeded_job_keeps_its_result_and_drops_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(dir.path()).unwrap();
        store.insert(NewJob { reserve_bytes: 3_000_000, ..job("a", "{}") }).unwrap();
        store.checkpoint("a", 5, &"7".repeat(1_000_000)).unwrap();
        assert_eq!(reserved(&store.conn()).unwrap(), (2_000_000, 1));
        let result = "8".repeat(1_000_000);
        store.finish("a", JobEnd::Succeeded { runs: 10, result: &result }).unwrap();
        let (row, checkpoint): (i64, Option<i64>) = store
            .conn()
            .query_row(
                "SELECT COALESCE(length(request_zstd), 0) + length(request) + COALESCE(length(checkpoint), 0)
                        + COALESCE(length(result), 0), length(checkpoint) FROM jobs WHERE id = 'a'",
                [],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .unwrap();
        assert_eq!(checkpoint, None);
        assert!(row < 1_000_100, "{row} bytes for a 1 MB result");
        assert_eq!(store.get("a").unwrap().unwrap().result.as_deref(), Some(result.as_str()));
        // A cancelled or failed job keeps none either.
        store.insert(job("b", "{}")).unwrap();
        store.checkpoint("b", 5, "{}").unwrap();
        store.finish("b", JobEnd::Cancelled { runs_done: 5 }).unwrap();
        assert_eq!(store.get("b").unwrap().unwrap().checkpoint, None);
    }

    /// Issue 28, finding 9: a listing reads the summary columns of its rows, not their
    /// multi-MB results and checkpoints: counted in pages SQLite fetched (structurally, not by
    /// time). Each 2 MB value spans about 500 pages; the listing of 8 rows fetches a handful,
    /// whereas with the summary columns after the large ones it fetched every overflow page.
    #[test]
    fn a_listing_reads_no_result_or_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(dir.path()).unwrap();
        let big = "9".repeat(2_000_000);
        for i in 0..8 {
            let id = format!("job-{i}");
            store.insert(job(&id, "{}")).unwrap();
            store.set_status(&id, JobStatus::Running).unwrap();
            store.checkpoint(&id, 5, &big).unwrap();
            if i % 2 == 0 {
                store.finish(&id, JobEnd::Succeeded { runs: 10, result: &big }).unwrap();
            } else {
                store.finish(&id, JobEnd::Failed { error: "boom" }).unwrap();
                // The others back to running with a big checkpoint: unfinished rows list too.
                store
                    .conn()
                    .execute("UPDATE jobs SET checkpoint = ?2, status = 'running' WHERE id = ?1", params![id, big])
                    .unwrap();
            }
        }
        let conn = store.conn();
        pages_fetched(&conn);
        drop(conn);
        let page = store.list(8, None).unwrap();
        let fetched = pages_fetched(&store.conn());
        assert_eq!(page.len(), 8);
        assert!(page.iter().all(|r| r.started_at_ms.is_some() && r.result.is_none() && r.checkpoint.is_none()));
        assert_eq!(page[0].status, JobStatus::Running);
        assert_eq!(page[1].status, JobStatus::Succeeded);
        assert!(fetched < 40, "the listing fetched {fetched} pages");
        drop(store);
        // The same rows in version 4's column order, listed as version 4 did: reaching
        // `error` and `started_at_ms` walks each row's overflow pages (what the counter would
        // have seen before the fix).
        let old = Connection::open(dir.path().join("v4.sqlite3")).unwrap();
        old.execute_batch(SCHEMA_V4).unwrap();
        for i in 0..8 {
            old.execute(
                "INSERT INTO jobs (id, created_at_ms, updated_at_ms, status, request, seed, runs_total, runs_done, steps,
                     checkpoint, result, started_at_ms)
                 VALUES (?1, 1, 2, 'succeeded', '', 1, 10, 10, 5, ?2, ?2, 1700000000000)",
                params![format!("job-{i}"), big],
            )
            .unwrap();
        }
        pages_fetched(&old);
        let mut stmt = old
            .prepare(
                "SELECT id, seq, created_at_ms, updated_at_ms, status, '', seed, runs_total, runs_done, steps, NULL, NULL,
                     error, started_at_ms, NULL FROM jobs ORDER BY seq DESC LIMIT 8",
            )
            .unwrap();
        let rows = stmt.query_map([], |r| r.get::<_, Option<i64>>(13)).unwrap().count();
        assert_eq!(rows, 8);
        let fetched_v4 = pages_fetched(&old);
        assert!(fetched_v4 > 8 * 400, "version 4's listing fetched {fetched_v4} pages");
    }

    /// Issue 28, finding 6: a job refused for want of room beside the reservations leaves the
    /// store ready (nothing failed to write, and reservations are clients' to make); a store
    /// that really cannot write is not ready.
    #[test]
    fn readiness_ignores_reservations_and_follows_real_writes() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(dir.path()).unwrap();
        store.set_max_bytes(4_000_000).unwrap();
        let room = store.room(&store.conn()).unwrap().unwrap();
        // A job reserving nearly all the room, then one that does not fit beside it.
        store.insert(NewJob { reserve_bytes: room - 200_000, ..job("hog", "{}") }).unwrap();
        let refused = store.insert(NewJob { reserve_bytes: 1_000_000, ..job("big", "{}") }).unwrap_err();
        assert!(matches!(refused, JobError::NoRoom { .. }), "{refused}");
        let text = refused.to_string();
        assert!(text.contains("about 1 MiB") && !text.contains(&room.to_string()), "{text}");
        assert_eq!(store.health(), Ok(()), "ready: the store can write");
        // A small job still fits, and the store is still ready.
        store.insert(NewJob { reserve_bytes: 10_000, ..job("small", "{}") }).unwrap();
        assert_eq!(store.health(), Ok(()));
        // Really full: no free page (VACUUM) and the page limit at the file's size.
        store.conn().execute_batch("VACUUM").unwrap();
        let size = store.size_bytes().unwrap();
        store.set_max_bytes(size).unwrap();
        assert!(store.health().is_err(), "a store that cannot write is not ready");
        let failed = store.checkpoint("small", 1, &"x".repeat(100_000)).unwrap_err();
        assert!(failed.is_full(), "{failed}");
        store.set_max_bytes(size + 8_000_000).unwrap();
        assert_eq!(store.health(), Ok(()), "ready again once it can write");
    }

    #[test]
    fn jobs_survive_reopening_the_file() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = SqliteStore::open(dir.path()).unwrap();
            store.insert(NewJob { seed: u64::MAX, runs_total: 100, steps: 10, ..job("a", "{}") }).unwrap();
            store.insert(NewJob { seed: 7, runs_total: 100, steps: 10, ..job("b", "{}") }).unwrap();
            store.checkpoint("a", 50, "{\"x\":1}").unwrap();
            store.finish("b", JobEnd::Succeeded { runs: 100, result: "{}" }).unwrap();
        }
        let store = SqliteStore::open(dir.path()).unwrap();
        let a = store.get("a").unwrap().unwrap();
        assert_eq!(a.seed, u64::MAX, "all 64 bits of the seed");
        assert_eq!((a.runs_done, a.checkpoint.as_deref()), (50, Some("{\"x\":1}")));
        assert_eq!(store.get("b").unwrap().unwrap().status, JobStatus::Succeeded);
        assert_eq!(store.unfinished().unwrap().iter().map(|r| r.id.as_str()).collect::<Vec<_>>(), ["a"]);
        let page = store.list(1, None).unwrap();
        assert_eq!(page[0].id, "b", "newest first");
        let next = store.list(1, Some(page[0].seq)).unwrap();
        assert_eq!(next[0].id, "a");
        assert!(store.integrity_ok().unwrap());
        assert!(store.is_writable());
        assert!(store.get("zzz").unwrap().is_none());
    }
}
