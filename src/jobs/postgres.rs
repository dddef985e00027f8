//! The PostgreSQL job store (`--database-url postgres://...`), shared by every replica.
//!
//! Besides the rows of [`JobStore`], a job here is cut into *chunks*: ranges of the engine's
//! blocks of runs (`job_chunks`). Any replica's worker claims an open chunk with
//! `FOR UPDATE SKIP LOCKED` and a lease that it renews while it simulates; a chunk whose lease
//! ran out (its replica died) is claimed again. A finished chunk stores its blocks' statistics;
//! whoever then holds the job row's lock merges the finished chunks that continue the job's
//! checkpoint, in block order, so the result has the bits of a single-process run however the
//! chunks were spread (see `shared.rs`). A job's measured-input evaluation, when asked, is cut
//! into chunks numbered after the simulation's once the simulation is merged.
//!
//! tokio-postgres is async; the store's interface blocks like SQLite's, so each call runs the
//! query on the runtime's handle from the blocking thread it is called on.

use std::time::Duration;

use deadpool_postgres::{Manager, ManagerConfig, Object, Pool, RecyclingMethod};
use tokio::runtime::Handle;
use tokio_postgres::{NoTls, Row};

use super::store::{now_ms, pack_request, unpack_request, JobEnd, JobRecord, JobStore, NewJob};
use super::JobError;
use crate::wire::job::JobStatus;

/// The schema, one migration per entry; `driftcast_schema` records how many ran. Migrations run
/// at start under an advisory lock, so replicas starting together run each once.
const MIGRATIONS: &[&str] = &[
    "
CREATE TABLE jobs (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    created_at_ms BIGINT NOT NULL,
    updated_at_ms BIGINT NOT NULL,
    status        TEXT NOT NULL,
    request       TEXT NOT NULL,
    seed          BIGINT NOT NULL,
    runs_total    BIGINT NOT NULL,
    runs_done     BIGINT NOT NULL,
    steps         BIGINT NOT NULL,
    checkpoint    TEXT,
    result        TEXT,
    error         TEXT,
    blocks_total  BIGINT NOT NULL,
    blocks_done   BIGINT NOT NULL DEFAULT 0,
    started_at_ms BIGINT,
    progress      TEXT
);
CREATE INDEX jobs_status ON jobs(status);
CREATE TABLE job_chunks (
    job_id         TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    first_block    BIGINT NOT NULL,
    last_block     BIGINT NOT NULL,
    state          TEXT NOT NULL DEFAULT 'open',
    lease_owner    TEXT,
    lease_until_ms BIGINT NOT NULL DEFAULT 0,
    claims         INTEGER NOT NULL DEFAULT 0,
    stats          TEXT,
    PRIMARY KEY (job_id, first_block)
);
CREATE INDEX job_chunks_open ON job_chunks(state, lease_until_ms);
CREATE TABLE driftcast_probe (k INTEGER PRIMARY KEY, at_ms BIGINT NOT NULL);
INSERT INTO driftcast_probe VALUES (1, 0);
",
    "
-- Requests are stored zstd-compressed (store::pack_request); older rows keep theirs in `request`.
ALTER TABLE jobs ADD COLUMN request_zstd BYTEA;
",
    RETIRED_STREAM_SESSIONS,
];

/// Migration 3 created the stream's `stream_sessions` table until the stream created its own
/// (`stream::shared::SharedSessions::connect`, `IF NOT EXISTS`, so a database where this ran
/// keeps its table and sessions). The number stays, as a no-op, so that a database's version
/// means the same jobs schema for every build: one at 3 has run it, one at 2 runs nothing here.
const RETIRED_STREAM_SESSIONS: &str = "SELECT 1";

/// The database's clock in ms: leases are compared on one clock, whatever the replicas' clocks say.
const DB_NOW_MS: &str = "(extract(epoch from clock_timestamp()) * 1000)::bigint";

const COLUMNS: &str = "id, seq, created_at_ms, updated_at_ms, status, request, seed, runs_total, runs_done, steps, \
     checkpoint, result, error, started_at_ms, request_zstd";
const SUMMARY_COLUMNS: &str = "id, seq, created_at_ms, updated_at_ms, status, '', seed, runs_total, runs_done, steps, \
     NULL::text, NULL::text, error, started_at_ms, NULL::bytea";

/// Engine blocks per chunk of the simulation: about 5·10⁷ sample-steps (a fraction of a second
/// of one replica), at most ~16 MB of block statistics (5 f64 per reported step per block; the
/// reported steps are at most the steps), and at least 16 chunks a job when it has the blocks,
/// so that several replicas share even a mid-sized job.
pub fn chunk_blocks(steps: u64, blocks: u64) -> u64 {
    chunk_blocks_by_cost(steps, 40 * steps.max(1), blocks)
}

/// Evaluating a measured step through one model costs about this many simulated sample-steps
/// (the models run scalar, one run at a time). Measured on the release build, a 2 000-step path,
/// 32 blocks, `measure_blocks` against `simulate_blocks`: 17× (exact), 16× (paper), 11×
/// (linearized).
pub(crate) const MEASURED_STEP_COST: u64 = 20;

/// Engine blocks per chunk of the measured-input evaluation, by the same rule as
/// [`chunk_blocks`]: its cost per run-step is `models` × [`MEASURED_STEP_COST`], and a block's
/// sums are 5 f64 per reported step per model.
pub fn measured_chunk_blocks(steps: u64, reported: u64, models: u64, blocks: u64) -> u64 {
    let models = models.max(1);
    chunk_blocks_by_cost(steps.max(1) * models * MEASURED_STEP_COST, 40 * reported.max(1) * models, blocks)
}

/// The rule of both: `cost` sample-steps per run, `bytes` of statistics per block.
fn chunk_blocks_by_cost(cost: u64, bytes: u64, blocks: u64) -> u64 {
    let by_time = 50_000_000 / (crate::sim::BLOCK_RUNS as u64 * cost.max(1));
    let by_bytes = 16_000_000 / bytes.max(1);
    by_time.min(by_bytes).min(blocks.div_ceil(16)).clamp(1, 256)
}

/// PostgreSQL text cannot hold NUL: an id from a URL with one names no job (and must not reach
/// the database, which would refuse the parameter with an error).
fn storable(id: &str) -> bool {
    !id.contains('\0')
}

fn from_row(row: &Row) -> Result<JobRecord, JobError> {
    Ok(JobRecord {
        id: row.get(0),
        seq: row.get(1),
        created_at_ms: row.get(2),
        updated_at_ms: row.get(3),
        status: JobStatus::parse(row.get(4)),
        request: unpack_request(row.get(5), row.get(14)).map_err(JobError::Encoding)?,
        // BIGINT is i64; seeds use all 64 bits, so they are stored bit-cast (as in SQLite).
        seed: row.get::<_, i64>(6) as u64,
        runs_total: row.get::<_, i64>(7) as u64,
        runs_done: row.get::<_, i64>(8) as u64,
        steps: row.get::<_, i64>(9) as u64,
        checkpoint: row.get(10),
        result: row.get(11),
        error: row.get(12),
        started_at_ms: row.get(13),
    })
}

/// A chunk a worker holds the lease of.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClaimedChunk {
    pub job_id: String,
    pub first_block: u64,
    pub last_block: u64,
    /// How many times it has been claimed (> 1: a replica died or let it go).
    pub claims: i32,
}

/// A job's row as the merge needs it, read under the row's lock.
pub struct MergeState {
    pub status: JobStatus,
    pub request: String,
    pub checkpoint: Option<String>,
    pub blocks_done: u64,
    pub blocks_total: u64,
    pub started_at_ms: Option<i64>,
}

/// A transaction on one pooled connection: rolled back unless committed (also when the thread
/// unwinds), so that a connection never goes back to the pool inside a transaction.
pub struct Tx<'a> {
    store: &'a PgStore,
    client: Option<Object>,
}

impl Tx<'_> {
    fn client(&self) -> &Object {
        self.client.as_ref().expect("open until committed")
    }

    pub fn commit(mut self) -> Result<(), JobError> {
        let client = self.client.take().expect("open until committed");
        self.store.run(client.batch_execute("COMMIT"))?;
        Ok(())
    }
}

impl Drop for Tx<'_> {
    fn drop(&mut self) {
        if let Some(client) = self.client.take() {
            if self.store.run(client.batch_execute("ROLLBACK")).is_err() {
                // A connection in an unknown state is not given back to the pool.
                let _ = Object::take(client);
            }
        }
    }
}

pub struct PgStore {
    pool: Pool,
    rt: Handle,
    write_failure: std::sync::Mutex<Option<String>>,
}

impl PgStore {
    /// Connect (retrying for up to `wait`, so replicas can start before the database) and run
    /// the migrations. Call it on the runtime (it keeps the runtime's handle for later calls).
    pub async fn connect(url: &str, wait: Duration) -> Result<Self, JobError> {
        let config: tokio_postgres::Config =
            url.parse().map_err(|e: tokio_postgres::Error| JobError::Postgres(e.to_string()))?;
        let manager = Manager::from_config(config, NoTls, ManagerConfig { recycling_method: RecyclingMethod::Fast });
        let pool = Pool::builder(manager).max_size(16).build().map_err(|e| JobError::Postgres(e.to_string()))?;
        let deadline = tokio::time::Instant::now() + wait;
        let mut client = loop {
            match pool.get().await {
                Ok(c) => break c,
                Err(e) if tokio::time::Instant::now() < deadline => {
                    tracing::warn!(error = %e, "waiting for PostgreSQL");
                    tokio::time::sleep(Duration::from_millis(250)).await;
                }
                Err(e) => return Err(JobError::Postgres(format!("cannot connect: {e}"))),
            }
        };
        migrate(&mut client).await?;
        drop(client);
        Ok(Self { pool, rt: Handle::current(), write_failure: std::sync::Mutex::new(None) })
    }

    /// The connection pool, which the shared vehicle sessions use as well (`stream/shared.rs`).
    pub fn pool(&self) -> Pool {
        self.pool.clone()
    }

    /// Run one future to its end from a blocking thread.
    fn run<T>(&self, f: impl std::future::Future<Output = Result<T, tokio_postgres::Error>>) -> Result<T, JobError> {
        self.rt.block_on(f).map_err(JobError::from)
    }

    fn client(&self) -> Result<Object, JobError> {
        self.rt.block_on(self.pool.get()).map_err(|e| JobError::StoreUnavailable(e.to_string()))
    }

    fn noted<T>(&self, result: Result<T, JobError>) -> Result<T, JobError> {
        let mut failure = self.write_failure.lock().unwrap_or_else(|p| p.into_inner());
        *failure = result.as_ref().err().map(ToString::to_string);
        result
    }

    pub fn begin(&self) -> Result<Tx<'_>, JobError> {
        let client = self.client()?;
        self.run(client.batch_execute("BEGIN"))?;
        Ok(Tx { store: self, client: Some(client) })
    }

    /// Jobs waiting for their first chunk to be claimed (the queue, cluster-wide).
    pub fn queued_count(&self) -> Result<u64, JobError> {
        let c = self.client()?;
        let row = self.run(c.query_one("SELECT count(*) FROM jobs WHERE status = 'queued'", &[]))?;
        Ok(row.get::<_, i64>(0) as u64)
    }

    /// Claim the oldest job's first open chunk whose lease is free or ran out, for `lease`.
    pub fn claim(&self, owner: &str, lease: Duration) -> Result<Option<ClaimedChunk>, JobError> {
        let c = self.client()?;
        let sql = format!(
            "UPDATE job_chunks c SET lease_owner = $1, lease_until_ms = {DB_NOW_MS} + $2, claims = c.claims + 1
             FROM (SELECT c2.job_id, c2.first_block FROM job_chunks c2 JOIN jobs j ON j.id = c2.job_id
                   WHERE c2.state = 'open' AND c2.lease_until_ms < {DB_NOW_MS} AND j.status IN ('queued', 'running')
                   ORDER BY j.seq, c2.first_block LIMIT 1
                   FOR UPDATE OF c2 SKIP LOCKED) pick
             WHERE c.job_id = pick.job_id AND c.first_block = pick.first_block
             RETURNING c.job_id, c.first_block, c.last_block, c.claims"
        );
        let row = self.run(c.query_opt(&sql, &[&owner, &(lease.as_millis() as i64)]))?;
        let Some(row) = row else { return Ok(None) };
        let chunk = ClaimedChunk {
            job_id: row.get(0),
            first_block: row.get::<_, i64>(1) as u64,
            last_block: row.get::<_, i64>(2) as u64,
            claims: row.get(3),
        };
        let started = format!(
            "UPDATE jobs SET status = 'running', started_at_ms = COALESCE(started_at_ms, {DB_NOW_MS}),
             updated_at_ms = {DB_NOW_MS} WHERE id = $1 AND status = 'queued'"
        );
        self.run(c.execute(&started, &[&chunk.job_id]))?;
        Ok(Some(chunk))
    }

    /// Extend a held lease; `Ok(false)` when it is no longer this worker's (ran out and was
    /// claimed again, or the job ended: cancelled, so its chunks are gone).
    pub fn heartbeat(&self, owner: &str, chunk: &ClaimedChunk, lease: Duration) -> Result<bool, JobError> {
        let c = self.client()?;
        let sql = format!(
            "UPDATE job_chunks c SET lease_until_ms = {DB_NOW_MS} + $4 FROM jobs j
             WHERE c.job_id = $1 AND c.first_block = $2 AND c.lease_owner = $3 AND c.state = 'open'
               AND j.id = c.job_id AND j.status IN ('queued', 'running')"
        );
        let n = self
            .run(c.execute(&sql, &[&chunk.job_id, &(chunk.first_block as i64), &owner, &(lease.as_millis() as i64)]))?;
        Ok(n > 0)
    }

    /// Let a chunk go at once (this replica is stopping), so another replica claims it now.
    pub fn release(&self, owner: &str, chunk: &ClaimedChunk) -> Result<(), JobError> {
        let c = self.client()?;
        self.run(c.execute(
            "UPDATE job_chunks SET lease_until_ms = 0 WHERE job_id = $1 AND first_block = $2 AND lease_owner = $3",
            &[&chunk.job_id, &(chunk.first_block as i64), &owner],
        ))?;
        Ok(())
    }

    /// Store a simulated chunk's block statistics (JSON). Whoever simulated it, the bits are the
    /// same (counter-derived streams), so a late duplicate is harmless; it is ignored.
    pub fn complete(&self, chunk: &ClaimedChunk, stats: &str) -> Result<bool, JobError> {
        let c = self.client()?;
        let n = self.run(c.execute(
            "UPDATE job_chunks SET state = 'done', stats = $3, lease_owner = NULL
             WHERE job_id = $1 AND first_block = $2 AND state = 'open'",
            &[&chunk.job_id, &(chunk.first_block as i64), &stats],
        ))?;
        Ok(n > 0)
    }

    /// Jobs that a merge can advance: a finished chunk continues the checkpoint, or all blocks
    /// are merged and the result is still to be written (its finisher died).
    pub fn mergeable(&self, limit: i64) -> Result<Vec<String>, JobError> {
        let c = self.client()?;
        let rows = self.run(c.query(
            "SELECT j.id FROM jobs j WHERE j.status = 'running' AND (j.blocks_done = j.blocks_total OR EXISTS
                (SELECT 1 FROM job_chunks c WHERE c.job_id = j.id AND c.state = 'done' AND c.first_block = j.blocks_done))
             ORDER BY j.seq LIMIT $1",
            &[&limit],
        ))?;
        Ok(rows.iter().map(|r| r.get(0)).collect())
    }

    /// Lock a running job's row for a merge; `None` if another worker holds it or it is not running.
    pub fn lock_for_merge<'a>(&'a self, tx: &Tx<'a>, id: &str) -> Result<Option<MergeState>, JobError> {
        let row = self.run(tx.client().query_opt(
            "SELECT status, request, checkpoint, blocks_done, blocks_total, started_at_ms, request_zstd FROM jobs
             WHERE id = $1 FOR UPDATE SKIP LOCKED",
            &[&id],
        ))?;
        row.map(|r| {
            Ok(MergeState {
                status: JobStatus::parse(r.get(0)),
                request: unpack_request(r.get(1), r.get(6)).map_err(JobError::Encoding)?,
                checkpoint: r.get(2),
                blocks_done: r.get::<_, i64>(3) as u64,
                blocks_total: r.get::<_, i64>(4) as u64,
                started_at_ms: r.get(5),
            })
        })
        .transpose()
    }

    /// The finished chunks from `from_block` on, in block order: (first, last, stats JSON).
    pub fn done_chunks(&self, tx: &Tx<'_>, id: &str, from_block: u64) -> Result<Vec<(u64, u64, String)>, JobError> {
        let rows = self.run(tx.client().query(
            "SELECT first_block, last_block, stats FROM job_chunks
             WHERE job_id = $1 AND state = 'done' AND first_block >= $2 ORDER BY first_block",
            &[&id, &(from_block as i64)],
        ))?;
        Ok(rows.iter().map(|r| (r.get::<_, i64>(0) as u64, r.get::<_, i64>(1) as u64, r.get(2))).collect())
    }

    /// Record a merge: the new checkpoint, counts and progress, and drop the merged chunks.
    pub fn save_merge(
        &self,
        tx: &Tx<'_>,
        id: &str,
        blocks_done: u64,
        runs_done: u64,
        checkpoint: &str,
        progress: &str,
    ) -> Result<(), JobError> {
        let c = tx.client();
        self.run(c.execute(
            "UPDATE jobs SET blocks_done = $2, runs_done = $3, checkpoint = $4, progress = $5, updated_at_ms = $6
             WHERE id = $1",
            &[&id, &(blocks_done as i64), &(runs_done as i64), &checkpoint, &progress, &now_ms()],
        ))?;
        self.run(
            c.execute("DELETE FROM job_chunks WHERE job_id = $1 AND last_block <= $2", &[&id, &(blocks_done as i64)]),
        )?;
        Ok(())
    }

    /// Cut blocks `first..last` into chunks of `per_chunk` to be claimed, in one statement.
    fn add_chunks(&self, tx: &Tx<'_>, id: &str, first: u64, last: u64, per_chunk: u64) -> Result<(), JobError> {
        self.run(tx.client().execute(
            "INSERT INTO job_chunks (job_id, first_block, last_block)
             SELECT $1, b, LEAST(b + $2::bigint, $4::bigint) FROM generate_series($3::bigint, $4::bigint - 1, $2::bigint) AS b",
            &[&id, &(per_chunk as i64), &(first as i64), &(last as i64)],
        ))?;
        Ok(())
    }

    /// The job's simulation is merged (blocks `0..first`): open its measured-input evaluation as
    /// the blocks `first..last` that follow, in chunks of `per_chunk`, claimed and merged like
    /// the simulation's (inside the merge's transaction).
    pub fn open_measured_phase(
        &self,
        tx: &Tx<'_>,
        id: &str,
        first: u64,
        last: u64,
        per_chunk: u64,
    ) -> Result<(), JobError> {
        self.add_chunks(tx, id, first, last, per_chunk)?;
        self.run(tx.client().execute("UPDATE jobs SET blocks_total = $2 WHERE id = $1", &[&id, &(last as i64)]))?;
        Ok(())
    }

    /// End a job inside a transaction (the merge's, so the result is written once).
    /// A job that has already ended keeps its end (a cancel from another replica stands).
    pub fn finish_in(&self, tx: &Tx<'_>, id: &str, end: JobEnd<'_>) -> Result<(), JobError> {
        let c = tx.client();
        self.run(c.execute(
            "UPDATE jobs SET status = $2, runs_done = $3, result = $4, error = $5, updated_at_ms = $6, checkpoint = NULL
             WHERE id = $1 AND status IN ('queued', 'running')",
            &[&id, &end.status().as_str(), &(end.runs_done() as i64), &end.result(), &end.error(), &now_ms()],
        ))?;
        self.run(c.execute("DELETE FROM job_chunks WHERE job_id = $1", &[&id]))?;
        Ok(())
    }

    /// Cancel from any replica: the job ends now at the runs merged so far, its chunks are
    /// dropped, and the workers simulating them stop at their next heartbeat. `Ok(false)` if it
    /// had already ended.
    pub fn cancel(&self, id: &str) -> Result<bool, JobError> {
        if !storable(id) {
            return Ok(false);
        }
        let tx = self.begin()?;
        let n = self.run(tx.client().execute(
            "UPDATE jobs SET status = 'cancelled', updated_at_ms = $2, checkpoint = NULL
             WHERE id = $1 AND status IN ('queued', 'running')",
            &[&id, &now_ms()],
        ))?;
        self.run(tx.client().execute("DELETE FROM job_chunks WHERE job_id = $1", &[&id]))?;
        tx.commit()?;
        Ok(n > 0)
    }

    pub fn runtime(&self) -> &Handle {
        &self.rt
    }

    /// A job's stored request (JSON).
    pub fn get_request(&self, id: &str) -> Result<Option<String>, JobError> {
        if !storable(id) {
            return Ok(None);
        }
        let c = self.client()?;
        let row = self.run(c.query_opt("SELECT request, request_zstd FROM jobs WHERE id = $1", &[&id]))?;
        row.map(|r| unpack_request(r.get(0), r.get(1)).map_err(JobError::Encoding)).transpose()
    }

    /// A job's record and its last merge's progress (JSON), for watchers on any replica.
    pub fn get_with_progress(&self, id: &str) -> Result<Option<(JobRecord, Option<String>)>, JobError> {
        if !storable(id) {
            return Ok(None);
        }
        let c = self.client()?;
        let sql = format!("SELECT {SUMMARY_COLUMNS}, progress FROM jobs WHERE id = $1");
        let row = self.run(c.query_opt(&sql, &[&id]))?;
        row.map(|r| Ok((from_row(&r)?, r.get(15)))).transpose()
    }
}

async fn migrate(client: &mut Object) -> Result<(), JobError> {
    let tx = client.transaction().await?;
    // One migrator at a time across replicas (released at commit).
    tx.batch_execute(
        "SELECT pg_advisory_xact_lock(7201302); CREATE TABLE IF NOT EXISTS driftcast_schema (version INTEGER NOT NULL)",
    )
    .await?;
    let done: i64 = match tx.query_opt("SELECT version FROM driftcast_schema", &[]).await? {
        Some(row) => i64::from(row.get::<_, i32>(0)),
        None => {
            tx.execute("INSERT INTO driftcast_schema VALUES (0)", &[]).await?;
            0
        }
    };
    if done > MIGRATIONS.len() as i64 {
        return Err(JobError::Postgres(format!(
            "the database's schema version {done} is newer than this build's {} (written by a newer driftcast)",
            MIGRATIONS.len()
        )));
    }
    for (i, sql) in MIGRATIONS.iter().enumerate().skip(done as usize) {
        tracing::info!(version = i + 1, "running PostgreSQL migration");
        tx.batch_execute(sql).await?;
        tx.execute("UPDATE driftcast_schema SET version = $1", &[&(i as i32 + 1)]).await?;
    }
    tx.commit().await?;
    Ok(())
}

impl JobStore for PgStore {
    /// `job.reserve_bytes` is not checked: the server cannot see the database's disk; a write
    /// that finds it full fails with `disk_full`, answered with 507.
    fn insert(&self, job: NewJob<'_>) -> Result<JobRecord, JobError> {
        let NewJob { id, request, seed, runs_total, steps, reserve_bytes: _ } = job;
        let now = now_ms();
        let packed = pack_request(request)?;
        let blocks = runs_total.div_ceil(crate::sim::BLOCK_RUNS as u64);
        let per_chunk = chunk_blocks(steps, blocks);
        let result = (|| {
            let tx = self.begin()?;
            let row = self.run(tx.client().query_one(
                "INSERT INTO jobs (id, created_at_ms, updated_at_ms, status, request, request_zstd, seed, runs_total, runs_done, steps, blocks_total)
                 VALUES ($1, $2, $2, 'queued', '', $3, $4, $5, 0, $6, $7) RETURNING seq",
                &[&id, &now, &packed, &(seed as i64), &(runs_total as i64), &(steps as i64), &(blocks as i64)],
            ))?;
            self.add_chunks(&tx, id, 0, blocks, per_chunk)?;
            tx.commit()?;
            Ok(row.get::<_, i64>(0))
        })();
        let seq = self.noted(result)?;
        Ok(JobRecord::inserted(&job, seq, now))
    }

    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError> {
        if !storable(id) {
            return Ok(None); // no stored id has a NUL: no such job, not a database error
        }
        let c = self.client()?;
        let row = self.run(c.query_opt(&format!("SELECT {COLUMNS} FROM jobs WHERE id = $1"), &[&id]))?;
        row.as_ref().map(from_row).transpose()
    }

    fn list(&self, limit: usize, before: Option<i64>) -> Result<Vec<JobRecord>, JobError> {
        let c = self.client()?;
        let rows = self.run(c.query(
            &format!("SELECT {SUMMARY_COLUMNS} FROM jobs WHERE seq < $1 ORDER BY seq DESC LIMIT $2"),
            &[&before.unwrap_or(i64::MAX), &(limit as i64)],
        ))?;
        rows.iter().map(from_row).collect()
    }

    fn unfinished(&self) -> Result<Vec<JobRecord>, JobError> {
        let c = self.client()?;
        let rows = self.run(c.query(
            &format!("SELECT {COLUMNS} FROM jobs WHERE status IN ('queued', 'running') ORDER BY seq ASC"),
            &[],
        ))?;
        rows.iter().map(from_row).collect()
    }

    fn set_status(&self, id: &str, status: JobStatus) -> Result<(), JobError> {
        let result = self.client().and_then(|c| {
            self.run(c.execute(
                "UPDATE jobs SET status = $2, updated_at_ms = $3,
                     started_at_ms = CASE WHEN $2 = 'running' THEN COALESCE(started_at_ms, $3) ELSE started_at_ms END
                 WHERE id = $1",
                &[&id, &status.as_str(), &now_ms()],
            ))
        });
        self.noted(result).map(|_| ())
    }

    fn checkpoint(&self, id: &str, runs_done: u64, checkpoint: &str) -> Result<(), JobError> {
        let result = self.client().and_then(|c| {
            self.run(c.execute(
                "UPDATE jobs SET runs_done = $2, checkpoint = $3, updated_at_ms = $4 WHERE id = $1",
                &[&id, &(runs_done as i64), &checkpoint, &now_ms()],
            ))
        });
        self.noted(result).map(|_| ())
    }

    fn finish(&self, id: &str, end: JobEnd<'_>) -> Result<(), JobError> {
        let outcome = self.begin().and_then(|tx| {
            self.finish_in(&tx, id, end)?;
            tx.commit()
        });
        self.noted(outcome)
    }

    fn delete_finished(&self, id: &str) -> Result<bool, JobError> {
        if !storable(id) {
            return Ok(false);
        }
        let result = self.client().and_then(|c| {
            self.run(
                c.execute("DELETE FROM jobs WHERE id = $1 AND status IN ('succeeded', 'failed', 'cancelled')", &[&id]),
            )
        });
        Ok(self.noted(result)? > 0)
    }

    fn delete_finished_before(&self, cutoff_ms: i64) -> Result<usize, JobError> {
        let result = self.client().and_then(|c| {
            self.run(c.execute(
                "DELETE FROM jobs WHERE status IN ('succeeded', 'failed', 'cancelled') AND updated_at_ms < $1",
                &[&cutoff_ms],
            ))
        });
        Ok(self.noted(result)? as usize)
    }

    fn health(&self) -> Result<(), String> {
        let probe = self.client().and_then(|c| {
            self.run(c.execute("UPDATE driftcast_probe SET at_ms = $1 WHERE k = 1", &[&now_ms()]))?;
            self.run(c.query_one("SELECT count(*) FROM jobs", &[]))
        });
        self.noted(probe).map(|_| ()).map_err(|e| e.to_string())
    }

    fn size_bytes(&self) -> Result<u64, JobError> {
        let c = self.client()?;
        let row = self.run(c.query_one(
            "SELECT (pg_total_relation_size('jobs') + pg_total_relation_size('job_chunks'))::bigint",
            &[],
        ))?;
        Ok(row.get::<_, i64>(0) as u64)
    }
}
