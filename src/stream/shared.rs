//! Vehicle sessions shared by the replicas through PostgreSQL (`--database-url`).
//!
//! A vehicle's row in `stream_sessions` says which replica owns its session (`owner`) under a
//! fencing `generation`, and holds the session's last checkpoint ([`StreamSession::checkpoint`]
//! as CBOR), the fleet view of it, and the owner's heartbeat. The rules (docs/deploy.md,
//! "Vehicle sessions"):
//!
//! - A `start` on any replica **claims** the row: the generation goes up by one and the owner
//!   becomes that replica, at once, as a second connection takes a vehicle over on one node
//!   (the logger that reconnects is the newer one). The claimer resumes from its own memory if
//!   it was the owner of the generation just ended, else from the checkpoint.
//! - The owner writes a checkpoint of every changed session every `--stream-checkpoint-ms`,
//!   **fenced** by its generation: a write that finds a newer generation has lost the vehicle,
//!   and its connection closes with 4000 (taken over). After a write the connection is told
//!   `checkpointed {seq}`: what a logger may forget.
//! - Rows whose owner stopped heart-beating for the session TTL are deleted by any replica, as a
//!   detached session expires on one node.
//!
//! The registry stays free of SQL: the sync task here reads what changed from it and tells it
//! what was written, lost, or changed elsewhere (the other replicas' vehicles for the fleet view).
//! The words they exchange ([`CheckpointWrite`], [`PreviousOwner`], [`RemoteVehicle`]) are the
//! registry's, so this module imports the registry and the registry never imports this one.
//! The table is this module's too: [`SharedSessions::connect`] creates it (the jobs store only
//! lends the connection pool).

use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use deadpool_postgres::Pool;

use super::registry::{CheckpointWrite, PreviousOwner, RemoteVehicle, SessionRegistry};
use super::session::StreamSession;

/// The table, owned here: created at start if missing. Until the stream created its own, the
/// jobs store's migration 3 created it with this very statement (without `IF NOT EXISTS`), so a
/// database from before has it already and keeps its rows.
const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS stream_sessions (
    vehicle_id   TEXT PRIMARY KEY,
    session      TEXT NOT NULL,
    fingerprint  TEXT NOT NULL,
    owner        TEXT NOT NULL,
    generation   BIGINT NOT NULL,
    last_seq     BIGINT NOT NULL DEFAULT 0,
    state        BYTEA,
    view         TEXT,
    detached     BOOLEAN NOT NULL DEFAULT FALSE,
    heartbeat_ms BIGINT NOT NULL,
    updated_ms   BIGINT NOT NULL
);
CREATE INDEX IF NOT EXISTS stream_sessions_owner ON stream_sessions(owner);
";

/// Replicas starting together create the table one at a time: two concurrent `CREATE TABLE IF
/// NOT EXISTS` can both miss it and one fail on the catalog's unique index. (The jobs store's
/// migrations hold 7201302.)
const SCHEMA_LOCK: i64 = 7201303;

/// The database's clock in ms: heartbeats are compared on one clock.
const DB_NOW_MS: &str = "(extract(epoch from clock_timestamp()) * 1000)::bigint";

/// The shared store is unreachable or refused a statement.
#[derive(Debug, Clone, thiserror::Error)]
#[error("the shared session store failed: {0}")]
pub struct SharedStoreError(String);

impl From<tokio_postgres::Error> for SharedStoreError {
    fn from(e: tokio_postgres::Error) -> Self {
        Self(e.to_string())
    }
}

impl From<deadpool_postgres::PoolError> for SharedStoreError {
    fn from(e: deadpool_postgres::PoolError) -> Self {
        Self(e.to_string())
    }
}

/// What a claim found.
#[derive(Debug)]
pub enum SharedClaim {
    /// The vehicle has a live session with another configuration.
    ConfigMismatch,
    /// Claimed: `generation` is ours now. `previous` is the row as it was, if there was one.
    Claimed { generation: i64, previous: Option<PreviousOwner> },
}

/// The sessions table of one replica.
#[derive(Clone)]
pub struct SharedSessions {
    pool: Pool,
    /// This process: unique per start, so a restarted replica owns nothing of its past life.
    replica: Arc<str>,
    ttl: Duration,
}

impl SharedSessions {
    /// The sessions table on `pool`, created if missing.
    pub async fn connect(pool: Pool, ttl: Duration) -> Result<Self, SharedStoreError> {
        let mut client = pool.get().await?;
        let tx = client.transaction().await?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&SCHEMA_LOCK]).await?;
        tx.batch_execute(SCHEMA).await?;
        tx.commit().await?;
        drop(client);
        Ok(Self::new(pool, ttl))
    }

    fn new(pool: Pool, ttl: Duration) -> Self {
        let replica = format!(
            "{}-{}-{:x}",
            hostname(),
            std::process::id(),
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos())
        );
        Self { pool, replica: replica.into(), ttl }
    }

    pub fn replica(&self) -> &str {
        &self.replica
    }

    /// A short tag of this replica for the ids it makes (8 hex digits of a hash of its name).
    pub fn tag(&self) -> String {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        self.replica.hash(&mut h);
        format!("{:08x}", h.finish() as u32)
    }

    fn ttl_ms(&self) -> i64 {
        self.ttl.as_millis().min(i64::MAX as u128) as i64
    }

    /// Claim the vehicle for this replica (see the module docs). `session` names a new session.
    pub async fn claim(
        &self,
        vehicle_id: &str,
        fingerprint: &str,
        session: &str,
    ) -> Result<SharedClaim, SharedStoreError> {
        let mut client = self.pool.get().await?;
        let tx = client.transaction().await?;
        let row = tx
            .query_opt(
                &format!(
                    "SELECT owner, generation, session, state, fingerprint, heartbeat_ms < {DB_NOW_MS} - $2 \
                     FROM stream_sessions WHERE vehicle_id = $1 FOR UPDATE"
                ),
                &[&vehicle_id, &self.ttl_ms()],
            )
            .await?;
        let claim = match row {
            // A row past its TTL is an expired session that no sweep has deleted yet.
            Some(row) if !row.get::<_, bool>(5) => {
                if row.get::<_, &str>(4) != fingerprint {
                    return Ok(SharedClaim::ConfigMismatch);
                }
                let previous =
                    PreviousOwner { owner: row.get(0), generation: row.get(1), session: row.get(2), state: row.get(3) };
                let generation = previous.generation + 1;
                tx.execute(
                    &format!(
                        "UPDATE stream_sessions SET owner = $2, generation = $3, detached = FALSE, \
                         heartbeat_ms = {DB_NOW_MS} WHERE vehicle_id = $1"
                    ),
                    &[&vehicle_id, &&*self.replica, &generation],
                )
                .await?;
                SharedClaim::Claimed { generation, previous: Some(previous) }
            }
            stale => {
                if stale.is_some() {
                    tx.execute("DELETE FROM stream_sessions WHERE vehicle_id = $1", &[&vehicle_id]).await?;
                }
                // The row lock (or, for a new vehicle, the primary key) serialises claimers: a
                // concurrent insert of the same vehicle fails here and its logger retries.
                tx.execute(
                    &format!(
                        "INSERT INTO stream_sessions (vehicle_id, session, fingerprint, owner, generation, \
                         heartbeat_ms, updated_ms) VALUES ($1, $2, $3, $4, 1, {DB_NOW_MS}, {DB_NOW_MS})"
                    ),
                    &[&vehicle_id, &session, &fingerprint, &&*self.replica],
                )
                .await?;
                SharedClaim::Claimed { generation: 1, previous: None }
            }
        };
        tx.commit().await?;
        Ok(claim)
    }

    /// Write `writes` (fenced by generation) and heartbeat the rows of `held`. Returns
    /// the vehicle ids written, and the sessions of `held` (vehicle id, generation) that this
    /// replica no longer owns: another replica claimed them (or they expired).
    pub async fn write(
        &self,
        writes: &[CheckpointWrite],
        held: &[(String, i64)],
    ) -> Result<(HashSet<String>, Vec<(String, i64)>), SharedStoreError> {
        let client = self.pool.get().await?;
        let mut written = HashSet::new();
        if !writes.is_empty() {
            let ids: Vec<&str> = writes.iter().map(|w| w.vehicle_id.as_str()).collect();
            let generations: Vec<i64> = writes.iter().map(|w| w.generation).collect();
            let states: Vec<&[u8]> = writes.iter().map(|w| w.state.as_slice()).collect();
            let seqs: Vec<i64> = writes.iter().map(|w| w.last_seq as i64).collect();
            let views: Vec<&str> = writes.iter().map(|w| w.view.as_str()).collect();
            let detached: Vec<bool> = writes.iter().map(|w| w.detached).collect();
            let rows = client
                .query(
                    &format!(
                        "UPDATE stream_sessions AS s SET state = u.state, last_seq = u.last_seq, view = u.view, \
                         detached = u.detached, heartbeat_ms = {DB_NOW_MS}, updated_ms = {DB_NOW_MS} \
                         FROM unnest($1::text[], $2::bigint[], $3::bytea[], $4::bigint[], $5::text[], $6::bool[]) \
                         AS u(vehicle_id, generation, state, last_seq, view, detached) \
                         WHERE s.vehicle_id = u.vehicle_id AND s.generation = u.generation \
                         RETURNING s.vehicle_id"
                    ),
                    &[&ids, &generations, &states, &seqs, &views, &detached],
                )
                .await?;
            written = rows.iter().map(|r| r.get(0)).collect();
        }
        // Only the sessions held: a row claimed here and then refused (the replica was full)
        // is left to expire rather than kept alive by a replica that does not serve it.
        let held_ids: Vec<&str> = held.iter().map(|(v, _)| v.as_str()).collect();
        let owned: HashSet<(String, i64)> = client
            .query(
                &format!(
                    "UPDATE stream_sessions SET heartbeat_ms = {DB_NOW_MS} WHERE owner = $1 \
                     AND vehicle_id = ANY($2::text[]) RETURNING vehicle_id, generation"
                ),
                &[&&*self.replica, &held_ids],
            )
            .await?
            .iter()
            .map(|r| (r.get(0), r.get(1)))
            .collect();
        let mut lost: Vec<(String, i64)> = held.iter().filter(|h| !owned.contains(*h)).cloned().collect();
        lost.extend(
            writes.iter().filter(|w| !written.contains(&w.vehicle_id)).map(|w| (w.vehicle_id.clone(), w.generation)),
        );
        Ok((written, lost))
    }

    /// Delete this replica's expired sessions, and every row whose owner stopped heart-beating
    /// for the TTL (a dead replica's vehicles that never came back).
    pub async fn expire(&self, expired: &[(String, i64)]) -> Result<(), SharedStoreError> {
        let client = self.pool.get().await?;
        if !expired.is_empty() {
            let ids: Vec<&str> = expired.iter().map(|(v, _)| v.as_str()).collect();
            let generations: Vec<i64> = expired.iter().map(|(_, g)| *g).collect();
            client
                .execute(
                    "DELETE FROM stream_sessions AS s USING unnest($1::text[], $2::bigint[]) AS e(vehicle_id, generation) \
                     WHERE s.vehicle_id = e.vehicle_id AND s.generation = e.generation",
                    &[&ids, &generations],
                )
                .await?;
        }
        client
            .execute(&format!("DELETE FROM stream_sessions WHERE heartbeat_ms < {DB_NOW_MS} - $1"), &[&self.ttl_ms()])
            .await?;
        Ok(())
    }

    /// The other replicas' vehicles: `known` are (vehicle id, updated_ms) already held, whose
    /// views are not sent again. A vehicle counts as connected while its owner heart-beats
    /// (within `stale`) and it is not detached.
    pub async fn remote(
        &self,
        known: &[(String, i64)],
        stale: Duration,
    ) -> Result<Vec<RemoteVehicle>, SharedStoreError> {
        let client = self.pool.get().await?;
        let ids: Vec<&str> = known.iter().map(|(v, _)| v.as_str()).collect();
        let updated: Vec<i64> = known.iter().map(|(_, u)| *u).collect();
        let stale_ms = stale.as_millis().min(i64::MAX as u128) as i64;
        let rows = client
            .query(
                &format!(
                    "SELECT s.vehicle_id, s.updated_ms, NOT s.detached AND s.heartbeat_ms > {DB_NOW_MS} - $3, \
                     CASE WHEN k.updated_ms IS DISTINCT FROM s.updated_ms THEN s.view END \
                     FROM stream_sessions AS s \
                     LEFT JOIN unnest($1::text[], $2::bigint[]) AS k(vehicle_id, updated_ms) USING (vehicle_id) \
                     WHERE s.owner <> $4 AND s.view IS NOT NULL"
                ),
                &[&ids, &updated, &stale_ms, &&*self.replica],
            )
            .await?;
        Ok(rows
            .iter()
            .map(|r| RemoteVehicle {
                vehicle_id: r.get(0),
                updated_ms: r.get(1),
                connected: r.get(2),
                view: r.get::<_, Option<String>>(3),
            })
            .collect())
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map_or_else(|_| "replica".into(), |h| h.trim().to_owned())
}

/// Checkpoint, expire and refresh every `period` until the registry is gone. A failed round is
/// logged and retried next period: nothing is marked durable that was not written.
pub fn spawn_sync(registry: Arc<SessionRegistry>, store: SharedSessions, period: Duration) {
    let registry = Arc::downgrade(&registry);
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            let Some(registry) = registry.upgrade() else { return };
            if let Err(e) = sync_once(&registry, &store, period).await {
                tracing::warn!(error = %e, "stream session checkpoint failed; retrying");
            }
        }
    });
}

/// One round of [`spawn_sync`].
pub async fn sync_once(
    registry: &SessionRegistry,
    store: &SharedSessions,
    period: Duration,
) -> Result<(), SharedStoreError> {
    let held = registry.held();
    let writes = registry.pending_checkpoints(StreamSession::checkpoint);
    let (written, lost) = store.write(&writes, &held).await?;
    for w in writes.iter().filter(|w| written.contains(&w.vehicle_id)) {
        registry.checkpointed(&w.vehicle_id, w.generation, w.version, w.last_seq);
    }
    for (vehicle_id, generation) in &lost {
        tracing::info!(vehicle_id, "vehicle taken over by another replica");
        registry.lost(vehicle_id, *generation);
    }
    store.expire(&registry.take_expired()).await?;
    let remote = store.remote(&registry.remote_known(), period * 4).await?;
    registry.set_remote(remote);
    Ok(())
}
