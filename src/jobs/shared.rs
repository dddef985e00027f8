//! Jobs shared by replicas through PostgreSQL: the worker loop (claim a chunk of blocks,
//! simulate it under a renewed lease, store its block statistics, merge), and the mirrors
//! that carry a job's progress to watchers on any replica.
//!
//! Why the result is bit-identical to a single process: a block's random streams depend only on
//! (seed, block index), and the merge takes finished chunks strictly in block order into the
//! job's checkpoint (`McAccumulator::merge_block`, the same update `advance` applies), under
//! the job row's lock. A chunk simulated twice (its first owner's lease ran out) has the same
//! bits both times; the second copy is dropped. A replica dying mid-merge rolls its transaction
//! back; the chunks stay finished and the next merge takes them.
//!
//! The measured-input evaluation (`evaluate_measured`) is the job's second phase, shared the
//! same way: once the simulation's blocks `0..B` are merged, the merge opens the evaluation's
//! blocks as chunks `B..2B` (evaluation block `b - B`) and keeps [`Checkpoint::Measuring`]
//! (the checkpoint the single-process runner writes), so no replica evaluates the whole phase
//! alone and a replica dying in it loses only its unfinished chunks.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::watch;

use super::postgres::{measured_chunk_blocks, ClaimedChunk, PgStore};
use super::runner::{engine_for, partial, Checkpoint, MeasuringCheckpoint};
use super::{callback, JobEnd, JobError, JobManager, JobSpec, JobStore};
use crate::compare::assemble_result;
use crate::formats::Trajectory;
use crate::predict::PredictionOptions;
use crate::sim::{BlockStats, McAccumulator, MeasuredBlock, MeasuredEvaluation, MonteCarloEngine, RunControl};
use crate::wire::job::{JobEvent, JobEventKind, JobProgress, JobStatus, PartialMoments};

/// How often an idle worker looks for a chunk to claim or a merge to do.
const IDLE_POLL: Duration = Duration::from_millis(100);
/// How often a watcher's mirror reads the job's row: the bound on an event's delay.
const MIRROR_POLL: Duration = Duration::from_millis(200);
/// Job engines kept per replica (a job's engine is built once, not per chunk).
const ENGINE_CACHE: usize = 8;

/// What the merge writes for watchers: the cluster-wide speed and the moments so far.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct MergedProgress {
    sample_steps_per_s: f64,
    eta_s: Option<f64>,
    partial: Option<PartialMoments>,
    /// The measured-input evaluation's runs merged, once it has begun (absent in rows written
    /// before it was kept).
    #[serde(default)]
    measured_runs_done: Option<u64>,
}

struct Prepared {
    spec: JobSpec,
    /// The spec's options, checked as they were read back.
    options: PredictionOptions,
    trajectory: Trajectory,
    engine: MonteCarloEngine,
}

/// This replica's side of the shared jobs.
pub struct Shared {
    pub store: Arc<PgStore>,
    /// Names this replica's leases (host, process and a random part: a restarted process is
    /// another owner).
    owner: String,
    lease: Duration,
    engines: Mutex<HashMap<String, Arc<Prepared>>>,
    mirrors: Mutex<HashMap<String, watch::Sender<JobEvent>>>,
}

impl Prepared {
    /// Run a claimed chunk's blocks, as its JSON statistics to store: blocks below the
    /// simulation's total are simulated; those above are the measured-input evaluation's
    /// blocks, offset by that total. `None` if halted.
    fn run_blocks(&self, first: u64, last: u64, control: RunControl) -> Option<serde_json::Result<String>> {
        let simulation_blocks = self.engine.total_blocks();
        if first < simulation_blocks {
            let blocks = self.engine.simulate_blocks(first, last, control)?;
            return Some(serde_json::to_string(&blocks));
        }
        let (first, last) = (first - simulation_blocks, last - simulation_blocks);
        let blocks = self.engine.measure_blocks(&self.spec.models, first, last, control)?;
        Some(serde_json::to_string(&blocks))
    }

    /// The merged state the job's stored checkpoint holds, when it is this job's and at
    /// `blocks_done`; else a fresh start (its chunks are then merged again from block 0).
    fn resume(&self, checkpoint: Option<&str>, blocks_done: u64) -> Checkpoint {
        let engine = &self.engine;
        let fingerprint = engine.start().fingerprint;
        let resumed = checkpoint.and_then(|c| serde_json::from_str::<Checkpoint>(c).ok()).filter(|c| match c {
            Checkpoint::Simulating(acc) => acc.fingerprint == fingerprint,
            Checkpoint::Measuring { simulated, measured } => {
                simulated.fingerprint == fingerprint
                    && measured.fingerprint == fingerprint
                    && measured.models == self.spec.models
                    && simulated.blocks_done == engine.total_blocks()
            }
        });
        resumed
            .filter(|c| c.blocks_done(engine.total_blocks()) == blocks_done)
            .unwrap_or_else(|| Checkpoint::Simulating(engine.start()))
    }

    /// What a merge publishes, and the job's runs done: progress over the whole job (the
    /// simulation, then as much again for the measured-input evaluation when asked), so that
    /// it only goes forward across the two phases; in the second phase the runs stay at the
    /// total, the evaluation's own runs are reported beside them, and the moments stay at the
    /// simulation's, as in one process (`runner.rs`).
    fn progress(&self, merging: &Checkpoint, started_at_ms: Option<i64>) -> (MergedProgress, u64) {
        let (spec, engine) = (&self.spec, &self.engine);
        let steps = self.trajectory.len() as u64;
        let (simulated, measured_runs) = match merging {
            Checkpoint::Simulating(acc) => (acc, None),
            Checkpoint::Measuring { simulated, measured } => (simulated, Some(measured.runs_done)),
        };
        // Work units as in one process (`runner.rs`): a run-step of the measured-input
        // evaluation costs every model's propagation, not one simulated run-step.
        let cost = super::runner::measured_step_cost(spec.models.len());
        let simulation_work = spec.runs * steps;
        let work_total = simulation_work + if spec.evaluate_measured { cost * simulation_work } else { 0 };
        let sample_steps = (simulated.runs_done + measured_runs.unwrap_or(0)) * steps;
        let work_done = simulated.runs_done * steps + cost * measured_runs.unwrap_or(0) * steps;
        let elapsed_ms = started_at_ms.map_or(0, |t| super::store::now_ms() - t).max(1);
        let units_per_s = work_done as f64 * 1000.0 / elapsed_ms as f64;
        let remaining = work_total.saturating_sub(work_done);
        let last_slot = engine.reported_steps().len() - 1;
        let moments = simulated.moments(last_slot);
        let progress = MergedProgress {
            sample_steps_per_s: sample_steps as f64 * 1000.0 / elapsed_ms as f64,
            eta_s: (units_per_s > 0.0).then(|| remaining as f64 / units_per_s),
            partial: Some(partial(&moments, engine.reported_steps()[last_slot], simulated.runs_done)),
            measured_runs_done: measured_runs,
        };
        (progress, simulated.runs_done)
    }
}

impl Checkpoint {
    /// Blocks merged, counting the measured-input evaluation's after the simulation's
    /// `simulation_blocks` (the chunks' numbering).
    fn blocks_done(&self, simulation_blocks: u64) -> u64 {
        match self {
            Self::Simulating(acc) => acc.blocks_done,
            Self::Measuring { measured, .. } => simulation_blocks + measured.blocks_done,
        }
    }
}

impl Shared {
    pub fn new(store: Arc<PgStore>, lease: Duration) -> Self {
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "replica".into());
        let owner = format!("{host}-{}-{}", std::process::id(), &uuid::Uuid::new_v4().simple().to_string()[..8]);
        Self {
            store,
            owner,
            lease: lease.max(Duration::from_millis(200)),
            engines: Mutex::new(HashMap::new()),
            mirrors: Mutex::new(HashMap::new()),
        }
    }

    /// The job's engine, built from its stored request on first use.
    fn prepared(&self, id: &str, request: Option<&str>) -> Result<Arc<Prepared>, String> {
        if let Some(p) = self.engines.lock().unwrap_or_else(|p| p.into_inner()).get(id) {
            return Ok(p.clone());
        }
        let request = match request {
            Some(r) => r.to_owned(),
            None => match self.store.get_request(id) {
                Ok(Some(r)) => r,
                Ok(None) => return Err("the job is gone".into()),
                Err(e) => return Err(e.to_string()),
            },
        };
        let spec: JobSpec = serde_json::from_str(&request).map_err(|e| format!("stored request unreadable: {e}"))?;
        let options = spec.options()?;
        let (trajectory, engine) = engine_for(&spec)?;
        let prepared = Arc::new(Prepared { spec, options, trajectory, engine });
        let mut engines = self.engines.lock().unwrap_or_else(|p| p.into_inner());
        if engines.len() >= ENGINE_CACHE {
            engines.clear();
        }
        engines.insert(id.to_owned(), prepared.clone());
        Ok(prepared)
    }

    fn forget(&self, id: &str) {
        self.engines.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
    }
}

impl JobManager {
    /// One worker's loop on the shared store, until the manager stops.
    pub(super) async fn shared_worker(self: Arc<Self>) {
        while !self.stopping.load(Ordering::SeqCst) {
            let manager = self.clone();
            let worked = tokio::task::spawn_blocking(move || manager.shared_step()).await.unwrap_or(false);
            if !worked {
                tokio::time::sleep(IDLE_POLL).await;
            }
        }
    }

    fn shared(&self) -> &Shared {
        self.shared.as_ref().expect("shared mode")
    }

    /// Claim and simulate one chunk, or merge what others finished; `true` if there was work.
    fn shared_step(self: &Arc<Self>) -> bool {
        let sh = self.shared();
        match sh.store.claim(&sh.owner, sh.lease) {
            Ok(Some(chunk)) => {
                crate::telemetry::set_jobs_running(self.running.fetch_add(1, Ordering::SeqCst) + 1);
                self.run_chunk(&chunk);
                let id = chunk.job_id.clone();
                if let Err(e) = self.try_merge(&id) {
                    tracing::warn!(job = %id, error = %e, "merge failed; another worker will retry");
                }
                crate::telemetry::set_jobs_running(self.running.fetch_sub(1, Ordering::SeqCst) - 1);
                true
            }
            Ok(None) => {
                let mut worked = false;
                match sh.store.mergeable(4) {
                    Ok(ids) => {
                        for id in ids {
                            match self.try_merge(&id) {
                                Ok(merged) => worked |= merged,
                                Err(e) => tracing::warn!(job = %id, error = %e, "merge failed; will retry"),
                            }
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "cannot read the shared job store"),
                }
                worked
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot claim from the shared job store");
                false
            }
        }
    }

    /// Simulate a claimed chunk while a scoped thread renews its lease; store its blocks.
    fn run_chunk(&self, chunk: &ClaimedChunk) {
        let sh = self.shared();
        let prepared = match sh.prepared(&chunk.job_id, None) {
            Ok(p) => p,
            Err(message) => {
                tracing::error!(job = %chunk.job_id, error = %message, "job failed");
                let _ = sh.store.finish(&chunk.job_id, JobEnd::Failed { error: &message });
                return;
            }
        };
        if chunk.claims > 1 {
            tracing::info!(job = %chunk.job_id, first_block = chunk.first_block, claims = chunk.claims,
                "re-claimed a chunk whose lease ran out");
        }
        let halt = AtomicBool::new(false);
        let done = AtomicBool::new(false);
        let tick = (sh.lease / 4).min(Duration::from_millis(250));
        let blocks = std::thread::scope(|scope| {
            scope.spawn(|| {
                let mut since = Duration::ZERO;
                while !done.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(25));
                    if self.stopping.load(Ordering::SeqCst) {
                        halt.store(true, Ordering::SeqCst);
                        return;
                    }
                    since += Duration::from_millis(25);
                    if since < tick {
                        continue;
                    }
                    since = Duration::ZERO;
                    match sh.store.heartbeat(&sh.owner, chunk, sh.lease) {
                        Ok(true) => {}
                        // Cancelled, or the lease went to another worker: stop, its work is not ours.
                        Ok(false) => {
                            halt.store(true, Ordering::SeqCst);
                            return;
                        }
                        Err(e) => tracing::warn!(error = %e, "lease heartbeat failed"),
                    }
                }
            });
            let control = RunControl { cancel: Some(&halt), ..RunControl::default() };
            let blocks = prepared.run_blocks(chunk.first_block, chunk.last_block, control);
            done.store(true, Ordering::SeqCst);
            blocks
        });
        let Some(json) = blocks else {
            if self.stopping.load(Ordering::SeqCst) {
                // Shutting down: hand the chunk over at once instead of after the lease.
                let _ = sh.store.release(&sh.owner, chunk);
            }
            return;
        };
        match json {
            Ok(json) => {
                if let Err(e) = sh.store.complete(chunk, &json) {
                    tracing::warn!(job = %chunk.job_id, error = %e, "cannot store a chunk; its lease will run out");
                }
            }
            Err(e) => tracing::error!(error = %e, "cannot serialise block statistics"),
        }
    }

    /// Merge the finished chunks that continue the job's checkpoint, in block order; open the
    /// measured-input evaluation's chunks once the simulation is merged (when asked), and end
    /// the job when every block is in. `Ok(false)` when another worker holds the job.
    fn try_merge(&self, id: &str) -> Result<bool, JobError> {
        let sh = self.shared();
        let store = &sh.store;
        let tx = store.begin()?;
        let Some(state) = store.lock_for_merge(&tx, id)? else { return Ok(false) };
        if state.status != JobStatus::Running {
            return Ok(false);
        }
        let prepared = match sh.prepared(id, Some(&state.request)) {
            Ok(p) => p,
            Err(message) => {
                store.finish_in(&tx, id, JobEnd::Failed { error: &message })?;
                tx.commit()?;
                crate::telemetry::job_finished(JobStatus::Failed.as_str());
                return Ok(true);
            }
        };
        let (spec, engine) = (&prepared.spec, &prepared.engine);
        let simulation_blocks = engine.total_blocks();
        let mut merging = prepared.resume(state.checkpoint.as_deref(), state.blocks_done);
        let before = merging.blocks_done(simulation_blocks);
        for (first, last, stats) in store.done_chunks(&tx, id, before)? {
            if first != merging.blocks_done(simulation_blocks) {
                break; // a gap: an earlier chunk is still being simulated
            }
            let corrupt = |e: String| JobError::Postgres(format!("chunk {first}..{last} statistics: {e}"));
            match &mut merging {
                Checkpoint::Simulating(acc) if last <= simulation_blocks => {
                    for block in serde_json::from_str::<Vec<BlockStats>>(&stats).map_err(|e| corrupt(e.to_string()))? {
                        acc.merge_block(&block).map_err(|e| corrupt(e.to_string()))?;
                    }
                }
                Checkpoint::Measuring { measured, .. } if first >= simulation_blocks => {
                    for block in
                        serde_json::from_str::<Vec<MeasuredBlock>>(&stats).map_err(|e| corrupt(e.to_string()))?
                    {
                        measured.merge_block(&block).map_err(|e| corrupt(e.to_string()))?;
                    }
                }
                _ => return Err(corrupt("a chunk of the other phase".into())),
            }
            if merging.blocks_done(simulation_blocks) != last {
                return Err(corrupt(format!("merged to block {}", merging.blocks_done(simulation_blocks))));
            }
        }
        let blocks_done = merging.blocks_done(simulation_blocks);
        match &merging {
            Checkpoint::Simulating(acc) if blocks_done >= simulation_blocks && spec.evaluate_measured => {
                let per_chunk = measured_chunk_blocks(
                    prepared.trajectory.len() as u64,
                    engine.reported_steps().len() as u64,
                    spec.models.len() as u64,
                    simulation_blocks,
                );
                store.open_measured_phase(&tx, id, simulation_blocks, 2 * simulation_blocks, per_chunk)?;
                merging =
                    Checkpoint::Measuring { simulated: acc.clone(), measured: engine.start_measured(&spec.models) };
            }
            Checkpoint::Simulating(acc) if blocks_done >= simulation_blocks => {
                self.finish_shared(tx, id, &prepared, acc, None, state.started_at_ms)?;
                return Ok(true);
            }
            Checkpoint::Measuring { simulated, measured } if measured.blocks_done >= simulation_blocks => {
                let measured = engine.finish_measured(measured);
                self.finish_shared(tx, id, &prepared, simulated, Some(measured), state.started_at_ms)?;
                return Ok(true);
            }
            _ if blocks_done == before => return Ok(false),
            _ => {}
        }
        let (progress, runs_done) = prepared.progress(&merging, state.started_at_ms);
        let checkpoint = match &merging {
            Checkpoint::Simulating(acc) => serde_json::to_string(acc),
            Checkpoint::Measuring { simulated, measured } => {
                serde_json::to_string(&MeasuringCheckpoint { simulated, measured })
            }
        };
        let checkpoint = checkpoint.map_err(|e| JobError::Postgres(e.to_string()))?;
        let progress = serde_json::to_string(&progress).map_err(|e| JobError::Postgres(e.to_string()))?;
        store.save_merge(&tx, id, blocks_done, runs_done, &checkpoint, &progress)?;
        tx.commit()?;
        Ok(true)
    }

    /// Every block is merged: compare with the models and store the result, in the merge's
    /// transaction (so it is written once; a replica dying here leaves it to the next merge).
    fn finish_shared(
        &self,
        tx: super::postgres::Tx<'_>,
        id: &str,
        prepared: &Prepared,
        acc: &McAccumulator,
        measured: Option<MeasuredEvaluation>,
        started_at_ms: Option<i64>,
    ) -> Result<(), JobError> {
        let store = &self.shared().store;
        let (spec, engine) = (&prepared.spec, &prepared.engine);
        let mc = engine.finish(acc);
        let result = assemble_result(&prepared.trajectory, &prepared.options, spec.seed, &mc, measured.as_ref());
        let json = serde_json::to_string(&result).map_err(|e| JobError::Postgres(e.to_string()))?;
        store.finish_in(&tx, id, JobEnd::Succeeded { runs: mc.runs, result: &json })?;
        tx.commit()?;
        self.shared().forget(id);
        tracing::info!(job = %id, runs = mc.runs, sample_steps = mc.sample_steps, "job succeeded");
        crate::telemetry::job_finished(JobStatus::Succeeded.as_str());
        if let Some(url) = spec.callback_url.clone() {
            let event = JobEvent {
                result_url: Some((self.result_url)(id)),
                progress: JobProgress::ended(
                    mc.runs,
                    spec.runs,
                    spec.steps() as u64,
                    started_at_ms,
                    super::store::now_ms(),
                ),
                ..JobEvent::at_rest(id, JobStatus::Succeeded, mc.runs, spec.runs, None)
            };
            let policy = self.callbacks.clone();
            store.runtime().spawn(async move { callback::deliver(&policy, &url, &event).await });
        }
        Ok(())
    }

    /// A job's events for a watcher on this replica, read from the shared store every
    /// [`MIRROR_POLL`]; `None` for an ended job.
    pub(super) fn mirror(self: &Arc<Self>, record: &super::JobRecord) -> Option<watch::Receiver<JobEvent>> {
        if record.status.is_final() {
            return None;
        }
        let sh = self.shared();
        let mut mirrors = sh.mirrors.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(tx) = mirrors.get(&record.id) {
            return Some(tx.subscribe());
        }
        let first = JobEvent::at_rest(&record.id, record.status, record.runs_done, record.runs_total, None);
        let (tx, rx) = watch::channel(first);
        mirrors.insert(record.id.clone(), tx.clone());
        drop(mirrors);
        let (manager, id) = (self.clone(), record.id.clone());
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(MIRROR_POLL).await;
                if tx.receiver_count() == 0 {
                    break;
                }
                let (store, key) = (manager.shared().store.clone(), id.clone());
                let Ok(read) = tokio::task::spawn_blocking(move || store.get_with_progress(&key)).await else { break };
                let (record, progress) = match read {
                    Ok(Some(found)) => found,
                    Ok(None) => break, // deleted
                    Err(_) => continue,
                };
                let event = event_of(&record, progress.as_deref(), manager.result_url);
                let is_final = event.is_final();
                tx.send_if_modified(|now| {
                    let changed = *now != event;
                    *now = event;
                    changed
                });
                if is_final {
                    break;
                }
            }
            manager.shared().mirrors.lock().unwrap_or_else(|p| p.into_inner()).remove(&id);
        });
        Some(rx)
    }

    /// Cancel on the shared store (from any replica).
    pub(super) fn cancel_shared(&self, id: &str) -> Result<bool, JobError> {
        let cancelled = self.shared().store.cancel(id)?;
        if cancelled {
            crate::telemetry::job_finished(JobStatus::Cancelled.as_str());
            tracing::info!(job = %id, "job cancelled");
        }
        Ok(cancelled)
    }
}

/// The event a shared job's row stands for.
fn event_of(record: &super::JobRecord, progress: Option<&str>, result_url: fn(&str) -> String) -> JobEvent {
    let merged = progress.and_then(|p| serde_json::from_str::<MergedProgress>(p).ok());
    let partial = merged.and_then(|m| m.partial);
    if record.status == JobStatus::Running {
        let m = merged.unwrap_or(MergedProgress {
            sample_steps_per_s: 0.0,
            eta_s: None,
            partial: None,
            measured_runs_done: None,
        });
        return JobEvent {
            kind: JobEventKind::Progress,
            id: record.id.clone(),
            status: JobStatus::Running,
            progress: JobProgress {
                runs_done: record.runs_done,
                runs_total: record.runs_total,
                sample_steps_per_s: m.sample_steps_per_s,
                eta_s: m.eta_s,
                duration_s: None,
                measured_runs_done: m.measured_runs_done,
            },
            partial,
            error: None,
            result_url: None,
        };
    }
    JobEvent { partial: if record.status.is_final() { partial } else { None }, ..record.event(result_url) }
}
