//! The job store: an embedded SQLite file (WAL mode) holding every job's request, status,
//! checkpoint and result, so jobs survive restarts (kill -9 included).
//!
//! `rusqlite::Connection` is not `Sync`; one connection behind a mutex is plenty for a store
//! written a few times a second. Callers on the async runtime go through `spawn_blocking`.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{params, Connection, OptionalExtension};

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    fn parse(s: &str) -> Self {
        match s {
            "queued" => Self::Queued,
            "running" => Self::Running,
            "succeeded" => Self::Succeeded,
            "cancelled" => Self::Cancelled,
            _ => Self::Failed,
        }
    }

    pub fn is_final(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

/// One row of the store.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: String,
    /// Insertion order, for newest-first listing and cursors.
    pub seq: i64,
    pub created_at_ms: i64,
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

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("job store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("job store: cannot create {path}: {source}")]
    Io { path: String, source: std::io::Error },
}

pub struct JobStore {
    conn: Mutex<Connection>,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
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
    error         TEXT
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status);
";

const COLUMNS: &str =
    "id, seq, created_at_ms, updated_at_ms, status, request, seed, runs_total, runs_done, steps, checkpoint, result, error";

fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64)
}

fn from_row(row: &rusqlite::Row<'_>) -> rusqlite::Result<JobRecord> {
    Ok(JobRecord {
        id: row.get(0)?,
        seq: row.get(1)?,
        created_at_ms: row.get(2)?,
        updated_at_ms: row.get(3)?,
        status: JobStatus::parse(&row.get::<_, String>(4)?),
        request: row.get(5)?,
        // SQLite integers are i64; seeds use all 64 bits, so they are stored bit-cast.
        seed: row.get::<_, i64>(6)? as u64,
        runs_total: row.get::<_, i64>(7)? as u64,
        runs_done: row.get::<_, i64>(8)? as u64,
        steps: row.get::<_, i64>(9)? as u64,
        checkpoint: row.get(10)?,
        result: row.get(11)?,
        error: row.get(12)?,
    })
}

impl JobStore {
    /// Open (or create) `dir/jobs.sqlite3`.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        std::fs::create_dir_all(dir).map_err(|source| StoreError::Io { path: dir.display().to_string(), source })?;
        let conn = Connection::open(dir.join("jobs.sqlite3"))?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        // FULL: a checkpoint that was acknowledged survives a power cut, not only a kill -9.
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        conn.execute_batch(SCHEMA)?;
        Ok(Self { conn: Mutex::new(conn) })
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave SQLite inconsistent (it has its own
        // transactions), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn insert(
        &self,
        id: &str,
        request: &str,
        seed: u64,
        runs_total: u64,
        steps: u64,
    ) -> Result<JobRecord, StoreError> {
        let now = now_ms();
        let conn = self.conn();
        conn.execute(
            "INSERT INTO jobs (id, created_at_ms, updated_at_ms, status, request, seed, runs_total, runs_done, steps)
             VALUES (?1, ?2, ?2, 'queued', ?3, ?4, ?5, 0, ?6)",
            params![id, now, request, seed as i64, runs_total as i64, steps as i64],
        )?;
        let record = conn.query_row(&format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"), [id], from_row)?;
        Ok(record)
    }

    pub fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        Ok(self.conn().query_row(&format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"), [id], from_row).optional()?)
    }

    /// Newest first; `before` is the `seq` cursor of the previous page's last job.
    pub fn list(&self, limit: usize, before: Option<i64>) -> Result<Vec<JobRecord>, StoreError> {
        let conn = self.conn();
        let mut stmt =
            conn.prepare(&format!("SELECT {COLUMNS} FROM jobs WHERE seq < ?1 ORDER BY seq DESC LIMIT ?2"))?;
        let rows = stmt.query_map(params![before.unwrap_or(i64::MAX), limit as i64], from_row)?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Jobs to pick up again after a restart, oldest first.
    pub fn unfinished(&self) -> Result<Vec<JobRecord>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn
            .prepare(&format!("SELECT {COLUMNS} FROM jobs WHERE status IN ('queued', 'running') ORDER BY seq ASC"))?;
        let rows = stmt.query_map([], from_row)?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    pub fn set_status(&self, id: &str, status: JobStatus) -> Result<(), StoreError> {
        self.conn().execute(
            "UPDATE jobs SET status = ?2, updated_at_ms = ?3 WHERE id = ?1",
            params![id, status.as_str(), now_ms()],
        )?;
        Ok(())
    }

    /// Record merged progress; the checkpoint and the count change together, in one statement.
    pub fn checkpoint(&self, id: &str, runs_done: u64, checkpoint: &str) -> Result<(), StoreError> {
        self.conn().execute(
            "UPDATE jobs SET runs_done = ?2, checkpoint = ?3, updated_at_ms = ?4 WHERE id = ?1",
            params![id, runs_done as i64, checkpoint, now_ms()],
        )?;
        Ok(())
    }

    /// The end of a job: its final status with the result or the error.
    pub fn finish(
        &self,
        id: &str,
        status: JobStatus,
        runs_done: u64,
        result: Option<&str>,
        error: Option<&str>,
    ) -> Result<(), StoreError> {
        self.conn().execute(
            "UPDATE jobs SET status = ?2, runs_done = ?3, result = ?4, error = ?5, updated_at_ms = ?6 WHERE id = ?1",
            params![id, status.as_str(), runs_done as i64, result, error, now_ms()],
        )?;
        Ok(())
    }

    /// Whether the store can be written (the readiness probe).
    pub fn is_writable(&self) -> bool {
        self.conn().execute_batch("BEGIN IMMEDIATE; ROLLBACK;").is_ok()
    }

    /// `PRAGMA integrity_check` == "ok".
    pub fn integrity_ok(&self) -> Result<bool, StoreError> {
        let s: String = self.conn().query_row("PRAGMA integrity_check", [], |r| r.get(0))?;
        Ok(s == "ok")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_survive_reopening_the_file() {
        let dir = tempfile::tempdir().unwrap();
        {
            let store = JobStore::open(dir.path()).unwrap();
            store.insert("a", "{}", u64::MAX, 100, 10).unwrap();
            store.insert("b", "{}", 7, 100, 10).unwrap();
            store.checkpoint("a", 50, "{\"x\":1}").unwrap();
            store.finish("b", JobStatus::Succeeded, 100, Some("{}"), None).unwrap();
        }
        let store = JobStore::open(dir.path()).unwrap();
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
