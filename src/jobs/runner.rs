//! Running one job on a blocking thread, in three parts: [`setup`] (the engine, resumed from
//! its checkpoint), [`Run::simulate`] (chunks of blocks, each checkpointed and published, then
//! the optional measured-input evaluation) and [`finish`] (the result assembled and stored).
//! The job's spec and checkpoint are read from the store when the job is taken up (the queue
//! holds ids only); after that the store is written, never read back, and the final event is
//! built from memory.

use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Instant;

use super::{JobEnd, JobSpec, JobStore, LiveJob, Queued};
use crate::compare::assemble_result;
use crate::formats::Trajectory;
use crate::model::Moments;
use crate::predict::PredictionOptions;
use crate::sim::{
    McAccumulator, McResult, McSetup, MeasuredAccumulator, MeasuredEvaluation, MonteCarloEngine, Progress, RunControl,
    Sampler,
};
use crate::wire::job::{JobEvent, JobEventKind, JobProgress, JobStatus, PartialMoments};

/// Aim for a checkpoint about this often: chunks of blocks grow from one block until a chunk
/// takes this long, so a job is checkpointed early and then about once a second.
const CHECKPOINT_INTERVAL: std::time::Duration = std::time::Duration::from_millis(750);

/// A job taken up: its id, live state, and what the store holds for it.
struct Taken<'a> {
    live: &'a LiveJob,
    id: &'a str,
    spec: JobSpec,
    /// The spec's options, checked as they were read back.
    options: PredictionOptions,
    /// The engine's partial sums stored before a restart (JSON), to resume from.
    checkpoint: Option<String>,
}

/// Run a queued job to its end: the final event, or `None` when halted for shutdown (the job
/// stays `running` in the store, with its checkpoint), and the job's callback URL.
pub(super) fn execute(store: &dyn JobStore, queued: &Queued) -> (Option<JobEvent>, Option<String>) {
    let live = &*queued.live;
    if !live.take_up() {
        return (Some(live.events.borrow().clone()), None); // cancelled while queued
    }
    let fail = |message: String| {
        tracing::error!(job = %queued.id, error = %message, "job failed");
        let end = JobEnd::Failed { error: &message };
        let _ = store.finish(&queued.id, end);
        Some(live.end(end, None))
    };
    let job = match take_up(store, live, &queued.id) {
        Ok(job) => job,
        Err(message) => return (fail(message), None),
    };
    let callback_url = job.spec.callback_url.clone();
    let mut run = match setup(store, &job) {
        Ok(run) => run,
        Err(message) => return (fail(message), callback_url),
    };
    let ended = match run.simulate(store, &job) {
        Err(message) => fail(message),
        Ok(Simulated::Halted(runs_done)) => halted(store, &job, runs_done),
        Ok(Simulated::Done { mc, measured, partial }) => {
            match finish(store, &job, &run.trajectory, &mc, measured, partial) {
                Ok(event) => Some(event),
                Err(message) => fail(message),
            }
        }
    };
    (ended, callback_url)
}

/// Read the job's spec and checkpoint back from the store.
fn take_up<'a>(store: &dyn JobStore, live: &'a LiveJob, id: &'a str) -> Result<Taken<'a>, String> {
    let record = store
        .get(id)
        .map_err(|e| format!("stored request unreadable: {e}"))?
        .ok_or_else(|| "the job's row is gone from the store".to_owned())?;
    let spec =
        serde_json::from_str::<JobSpec>(&record.request).map_err(|e| format!("stored request unreadable: {e}"))?;
    let options = spec.options()?;
    Ok(Taken { live, id, spec, options, checkpoint: record.checkpoint })
}

/// A job ready to simulate.
struct Run {
    trajectory: Trajectory,
    engine: MonteCarloEngine,
    acc: McAccumulator,
    /// The measured-input evaluation's merged blocks, when a checkpoint taken in that phase
    /// was resumed.
    measured: Option<MeasuredAccumulator>,
}

/// What a job's stored checkpoint holds: the simulation's merged blocks, and once the
/// simulation is done and the measured-input evaluation has begun, that evaluation's merged
/// blocks too, so a restart in either phase resumes where it was (issue 12, finding 11).
/// Untagged: a checkpoint written before the second phase existed reads as `Simulating`.
/// The shared store's merge keeps the same checkpoint (`shared.rs`).
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub(super) enum Checkpoint {
    Measuring { simulated: McAccumulator, measured: MeasuredAccumulator },
    Simulating(McAccumulator),
}

/// [`Checkpoint::Measuring`] as it is written, borrowed (the same JSON).
#[derive(serde::Serialize)]
pub(super) struct MeasuringCheckpoint<'a> {
    pub simulated: &'a McAccumulator,
    pub measured: &'a MeasuredAccumulator,
}

// Made once per job and moved once: its size (the result's moments, heading terms included)
// costs nothing worth an allocation.
#[allow(clippy::large_enum_variant)]
enum Simulated {
    /// Stopped early (cancel or shutdown) after this many runs.
    Halted(u64),
    Done {
        mc: McResult,
        measured: Option<MeasuredEvaluation>,
        partial: Option<PartialMoments>,
    },
}

/// Build the engine from the spec and resume from the checkpoint when it belongs to this job.
fn setup(store: &dyn JobStore, job: &Taken<'_>) -> Result<Run, String> {
    let (trajectory, engine) = engine_for(&job.spec)?;
    let fresh = engine.start();
    let (acc, measured) = match job.checkpoint.as_deref().and_then(|c| serde_json::from_str::<Checkpoint>(c).ok()) {
        Some(Checkpoint::Simulating(acc)) if acc.fingerprint == fresh.fingerprint => (acc, None),
        Some(Checkpoint::Measuring { simulated, measured })
            if simulated.fingerprint == fresh.fingerprint
                && measured.fingerprint == fresh.fingerprint
                && measured.models == job.spec.models =>
        {
            (simulated, Some(measured))
        }
        _ => (fresh, None),
    };
    store.set_status(job.id, JobStatus::Running).map_err(|e| e.to_string())?;
    Ok(Run { trajectory, engine, acc, measured })
}

/// The job's trajectory and engine (the same on every replica: the spec fixes the bits).
pub(super) fn engine_for(spec: &super::JobSpec) -> Result<(Trajectory, MonteCarloEngine), String> {
    let trajectory = spec.trajectory();
    let setup = McSetup {
        distribution: spec.noise.distribution,
        runs: spec.runs,
        seed: spec.seed,
        report_every: spec.every,
        initial_heading: Some(spec.initial_heading),
        initial_heading_sd: spec.initial_heading_sd,
        sampler: Sampler::Fast,
    };
    // The full noise model (densities, corrections, one k and one b per run: docs/math.md §6.3),
    // so the simulation samples what the models predict; white noise gives the same bits as before.
    let noise = crate::predict::resolve_noise(&spec.noise, &trajectory)
        .map_err(|e| format!("noise: {} ({})", e.message, e.pointer))?;
    let engine = MonteCarloEngine::with_noise(&trajectory, &noise, setup).map_err(|e| e.to_string())?;
    Ok((trajectory, engine))
}

impl Run {
    /// The simulation in chunks of blocks (each checkpointed, then published), then — when
    /// asked — the measured-input evaluation.
    fn simulate(&mut self, store: &dyn JobStore, job: &Taken<'_>) -> Result<Simulated, String> {
        let (spec, live, engine, acc) = (&job.spec, job.live, &self.engine, &mut self.acc);
        let steps = self.trajectory.len() as u64;
        let last_slot = engine.reported_steps().len() - 1;
        // Progress in work units: a simulated run-step is one, a run-step of the measured-input
        // evaluation costs every model's propagation (`MEASURED_STEP_COST` per model), so the
        // second phase is not counted as a mere repeat of the first (issue 28, finding 9).
        let simulation_work = spec.runs * steps;
        let cost = measured_step_cost(spec.models.len());
        let work_total = simulation_work + if spec.evaluate_measured { cost * simulation_work } else { 0 };
        let rate = Mutex::new(RateMeter::new(acc.runs_done * steps));
        let publisher =
            Publisher { live, id: job.id, runs_total: spec.runs, work_total, rate: &rate, partial: Mutex::new(None) };
        let observer = |p: Progress| publisher.progress(p.runs_done, None, p.sample_steps_done, 1);
        let control = RunControl { cancel: Some(&live.halt), observer: Some(&observer), blocks_per_task: 0 };
        let checkpoint_simulation = |acc: &McAccumulator| {
            if let Ok(json) = serde_json::to_string(acc) {
                store.checkpoint(job.id, acc.runs_done, &json).map_err(|e| e.to_string())?;
            }
            *publisher.partial.lock().unwrap_or_else(|p| p.into_inner()) =
                Some(partial(&acc.moments(last_slot), engine.reported_steps()[last_slot], acc.runs_done));
            publisher.progress(acc.runs_done, None, acc.runs_done * steps, 1);
            Ok(())
        };
        let advance = |acc: &mut McAccumulator, until| engine.advance(acc, until, control).map_err(|e| e.to_string());
        if !run_in_chunks(acc, engine.total_blocks(), |a| a.blocks_done, advance, checkpoint_simulation)? {
            return Ok(Simulated::Halted(acc.runs_done));
        }
        let mc = engine.finish(acc);
        // Also when a restart resumed after the simulation: the final event carries its moments.
        *publisher.partial.lock().unwrap_or_else(|p| p.into_inner()) =
            Some(partial(&acc.moments(last_slot), engine.reported_steps()[last_slot], acc.runs_done));
        let measured = if spec.evaluate_measured {
            // Its own progress counts from zero: its work comes after the simulation's, its runs
            // in `measured_runs_done` (the simulation's stay at the total), and its speed is
            // measured from its own start, so `eta_s` is its remaining work at its own rate.
            let measured_work = |runs_or_steps: u64| simulation_work + cost * runs_or_steps;
            let mut measuring = self.measured.take().unwrap_or_else(|| engine.start_measured(&spec.models));
            rate.lock().unwrap_or_else(|p| p.into_inner()).restart(measured_work(measuring.runs_done * steps));
            let measured_observer = |p: Progress| {
                publisher.progress(spec.runs, Some(p.runs_done), measured_work(p.sample_steps_done), cost)
            };
            let control = RunControl { observer: Some(&measured_observer), ..control };
            // Chunked and checkpointed like the simulation, the finished simulation alongside.
            let simulated = &*acc;
            let checkpoint_measuring = |measured: &MeasuredAccumulator| {
                if let Ok(json) = serde_json::to_string(&MeasuringCheckpoint { simulated, measured }) {
                    store.checkpoint(job.id, simulated.runs_done, &json).map_err(|e| e.to_string())?;
                }
                let done = measured.runs_done;
                publisher.progress(spec.runs, Some(done), measured_work(done * steps), cost);
                Ok(())
            };
            let advance = |m: &mut MeasuredAccumulator, until| {
                engine.advance_measured(m, until, control).map_err(|e| e.to_string())
            };
            if !run_in_chunks(&mut measuring, engine.total_blocks(), |m| m.blocks_done, advance, checkpoint_measuring)?
            {
                return Ok(Simulated::Halted(acc.runs_done));
            }
            Some(engine.finish_measured(&measuring))
        } else {
            None
        };
        let partial = *publisher.partial.lock().unwrap_or_else(|p| p.into_inner());
        Ok(Simulated::Done { mc, measured, partial })
    }
}

/// Advance one phase of a job (the simulation, or the measured-input evaluation) in chunks of
/// blocks, calling `checkpoint` after each: chunks grow from one block, doubling while a chunk
/// takes less than half of [`CHECKPOINT_INTERVAL`], so a job is checkpointed early and then
/// about once a second. `Ok(false)` when halted; `state` then holds every block merged before
/// the stop, and has been checkpointed.
fn run_in_chunks<S>(
    state: &mut S,
    total_blocks: u64,
    blocks_done: impl Fn(&S) -> u64,
    mut advance: impl FnMut(&mut S, u64) -> Result<bool, String>,
    mut checkpoint: impl FnMut(&S) -> Result<(), String>,
) -> Result<bool, String> {
    let mut chunk_blocks = 1u64;
    while blocks_done(state) < total_blocks {
        let started = Instant::now();
        let until = blocks_done(state) + chunk_blocks;
        let finished_chunk = advance(state, until)?;
        checkpoint(state)?;
        if !finished_chunk {
            return Ok(false);
        }
        if started.elapsed() < CHECKPOINT_INTERVAL / 2 {
            chunk_blocks *= 2;
        }
    }
    Ok(true)
}

/// Compare with the models, store the result, and publish the end that was stored.
fn finish(
    store: &dyn JobStore,
    job: &Taken<'_>,
    trajectory: &Trajectory,
    mc: &McResult,
    measured: Option<MeasuredEvaluation>,
    partial: Option<PartialMoments>,
) -> Result<JobEvent, String> {
    let result = assemble_result(trajectory, &job.options, job.spec.seed, mc, measured.as_ref());
    let json = serde_json::to_string(&result).map_err(|e| e.to_string())?;
    let end = JobEnd::Succeeded { runs: mc.runs, result: &json };
    store.finish(job.id, end).map_err(|e| e.to_string())?;
    tracing::info!(job = %job.id, runs = mc.runs, sample_steps = mc.sample_steps, "job succeeded");
    Ok(job.live.end(end, partial))
}

/// The engine stopped early: a user cancel ends the job; a shutdown leaves it to resume.
fn halted(store: &dyn JobStore, job: &Taken<'_>, runs_done: u64) -> Option<JobEvent> {
    let id = job.id;
    if job.live.cancelled.load(Ordering::SeqCst) {
        let end = JobEnd::Cancelled { runs_done };
        let _ = store.finish(id, end);
        tracing::info!(job = %id, runs_done, "job cancelled");
        Some(job.live.end(end, None))
    } else {
        tracing::info!(job = %id, runs_done, "job checkpointed for shutdown");
        None
    }
}

pub(super) fn partial(m: &Moments, step: usize, runs: u64) -> PartialMoments {
    PartialMoments { step, runs, moments: *m }
}

/// What a run-step of the measured-input evaluation costs, in simulated run-steps: every one
/// of the job's models propagates its moments over it (the rule the shared store's chunks are
/// sized by).
pub(super) fn measured_step_cost(models: usize) -> u64 {
    super::postgres::MEASURED_STEP_COST * models.max(1) as u64
}

/// Work units per second since the current phase began (in this process).
struct RateMeter {
    start: Instant,
    base: u64,
}

impl RateMeter {
    fn new(base: u64) -> Self {
        Self { start: Instant::now(), base }
    }

    /// Measure again from now, `base` units done: a new phase has its own speed.
    fn restart(&mut self, base: u64) {
        *self = Self::new(base);
    }

    fn rate(&self, work_done: u64) -> f64 {
        let secs = self.start.elapsed().as_secs_f64();
        if secs < 0.05 {
            return 0.0;
        }
        work_done.saturating_sub(self.base) as f64 / secs
    }
}

struct Publisher<'a> {
    live: &'a LiveJob,
    id: &'a str,
    runs_total: u64,
    /// Work units of the whole job (both phases, see [`measured_step_cost`]).
    work_total: u64,
    rate: &'a Mutex<RateMeter>,
    partial: Mutex<Option<PartialMoments>>,
}

/// A running job's progress: `work_done` of `work_total` units at `units_per_s`, in a phase
/// whose run-step costs `step_cost` units (so its speed in run-steps is `units_per_s / step_cost`).
fn running_progress(
    runs_done: u64,
    runs_total: u64,
    measured_runs_done: Option<u64>,
    (work_done, work_total): (u64, u64),
    units_per_s: f64,
    step_cost: u64,
) -> JobProgress {
    let remaining = work_total.saturating_sub(work_done) as f64;
    JobProgress {
        runs_done,
        runs_total,
        sample_steps_per_s: units_per_s / step_cost.max(1) as f64,
        eta_s: (units_per_s > 0.0).then(|| remaining / units_per_s),
        duration_s: None,
        measured_runs_done,
    }
}

impl Publisher<'_> {
    /// Publish progress: `runs_done` simulated runs, the measured phase's runs when it runs,
    /// `work_done` units, in a phase whose run-step costs `step_cost` units.
    fn progress(&self, runs_done: u64, measured_runs_done: Option<u64>, work_done: u64, step_cost: u64) {
        let rate = self.rate.lock().unwrap_or_else(|p| p.into_inner()).rate(work_done);
        let progress = running_progress(
            runs_done,
            self.runs_total,
            measured_runs_done,
            (work_done, self.work_total),
            rate,
            step_cost,
        );
        if rate > 0.0 {
            crate::telemetry::set_mc_rate(progress.sample_steps_per_s);
        }
        let event = JobEvent {
            kind: JobEventKind::Progress,
            id: self.id.to_owned(),
            status: JobStatus::Running,
            progress,
            partial: *self.partial.lock().unwrap_or_else(|p| p.into_inner()),
            error: None,
            result_url: None,
        };
        self.live.events.send_replace(event);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 28, finding 9: the measured-input evaluation was counted as much work again as
    /// the simulation, so at the end of the simulation `eta_s` said about as long again while
    /// the evaluation (every model over every run-step) takes tens of times longer; and its
    /// runs were not shown. Its work now counts at its cost, and its runs are reported.
    #[test]
    fn the_measured_phase_counts_at_its_cost_and_shows_its_runs() {
        let (runs, steps, models) = (1_000u64, 500u64, 3usize);
        let cost = measured_step_cost(models);
        assert_eq!(cost, 60, "20 simulated run-steps per model");
        let total = runs * steps * (1 + cost);
        // The simulation just done at 1e6 units/s: the evaluation's whole work is still ahead.
        let at_switch = running_progress(runs, runs, None, (runs * steps, total), 1e6, 1);
        let eta = at_switch.eta_s.unwrap();
        assert!((eta - (runs * steps * cost) as f64 / 1e6).abs() < 1e-9, "{at_switch:?}");
        assert!(eta > 30.0 * (runs * steps) as f64 / 1e6, "tens of times the simulation's time: {eta}");
        // Half of the evaluation done, at its own speed of 2e4 run-steps/s (1.2e6 units/s).
        let half = runs * steps + cost * runs * steps / 2;
        let mid = running_progress(runs, runs, Some(runs / 2), (half, total), 1.2e6, cost);
        assert_eq!((mid.runs_done, mid.measured_runs_done), (runs, Some(runs / 2)));
        assert!((mid.sample_steps_per_s - 2e4).abs() < 1e-6, "{mid:?}");
        // What is left (half the evaluation's run-steps) at its speed.
        assert!((mid.eta_s.unwrap() - (runs * steps / 2) as f64 / 2e4).abs() < 1e-6, "{mid:?}");
        // A job without the evaluation: the simulation's run-steps at their speed.
        let plain = running_progress(400, runs, None, (400 * steps, runs * steps), 1e6, 1);
        assert!((plain.eta_s.unwrap() - (600 * steps) as f64 / 1e6).abs() < 1e-9);
        assert_eq!(plain.measured_runs_done, None);
    }
}
