//! Running one job on a blocking thread: engine, checkpoints, progress, result.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Instant;

use super::request::{JobResult, JobSpec, MeasuredEvaluationSeries};
use super::{JobEvent, JobEventKind, JobManager, JobProgress, JobStatus, LiveJob, PartialMoments};
use crate::compare::{compare, McSeries};
use crate::formats::Trajectory;
use crate::model::Moments;
use crate::predict::{predict, EllipseSeries, ModelSeries, PredictionOptions};
use crate::sim::{
    McAccumulator, McResult, McSetup, MeasuredEvaluation, MonteCarloEngine, Progress, RunControl, Sampler,
};

/// Aim for a checkpoint about this often: chunks of blocks grow from one block until a chunk
/// takes this long, so a job is checkpointed early and then about once a second.
const CHECKPOINT_INTERVAL: std::time::Duration = std::time::Duration::from_millis(750);

pub(super) fn execute(manager: &JobManager, id: &str, _max_steps: usize) {
    let Some(live) = manager.live(id) else { return };
    let record = match manager.store.get(id) {
        Ok(Some(r)) if !r.status.is_final() => r,
        _ => return,
    };
    let fail = |message: String| {
        tracing::error!(job = %id, error = %message, "job failed");
        let _ = manager.store.finish(id, JobStatus::Failed, 0, None, Some(&message));
        if let Ok(Some(r)) = manager.store.get(id) {
            live.events.send_replace(JobEvent::from_record(&r));
        }
    };
    let spec: JobSpec = match serde_json::from_str(&record.request) {
        Ok(s) => s,
        Err(e) => return fail(format!("stored request unreadable: {e}")),
    };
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
    let noise = match crate::predict::resolve_noise(&spec.noise, &trajectory) {
        Ok(n) => n,
        Err(e) => return fail(format!("noise: {} ({})", e.message, e.pointer)),
    };
    let engine = match MonteCarloEngine::with_noise(&trajectory, &noise, setup) {
        Ok(e) => e,
        Err(e) => return fail(e.to_string()),
    };
    // Resume from the checkpoint when it belongs to this job; else start over.
    let mut acc = record
        .checkpoint
        .as_deref()
        .and_then(|c| serde_json::from_str::<McAccumulator>(c).ok())
        .filter(|a| a.fingerprint == engine.start().fingerprint)
        .unwrap_or_else(|| engine.start());
    if let Err(e) = manager.store.set_status(id, JobStatus::Running) {
        return fail(e.to_string());
    }

    let steps = trajectory.len() as u64;
    let total_blocks = engine.total_blocks();
    let mut chunk_blocks = 1u64;
    let last_slot = engine.reported_steps().len() - 1;
    let rate = RateMeter::new(acc.runs_done * steps);
    // The whole job's work: the simulation, then (when asked) as much again for the
    // measured-input evaluation, so that progress only goes forward across the two phases.
    let phases = if spec.evaluate_measured { 2 } else { 1 };
    let publisher = Publisher {
        live: &live,
        id,
        runs_total: spec.runs,
        work_total: phases * spec.runs * steps,
        rate: &rate,
        partial: Mutex::new(None),
    };
    let observer = |p: Progress| publisher.progress(p.runs_done, p.sample_steps_done);
    let control = RunControl { cancel: Some(&live.halt), observer: Some(&observer), blocks_per_task: 0 };

    while acc.blocks_done < total_blocks {
        let until = acc.blocks_done + chunk_blocks;
        let started = Instant::now();
        let finished_chunk = match engine.advance(&mut acc, until, control) {
            Ok(done) => done,
            Err(e) => return fail(e.to_string()),
        };
        if let Ok(json) = serde_json::to_string(&acc) {
            if let Err(e) = manager.store.checkpoint(id, acc.runs_done, &json) {
                return fail(e.to_string());
            }
        }
        *publisher.partial.lock().unwrap_or_else(|p| p.into_inner()) =
            Some(partial(&acc.moments(last_slot), engine.reported_steps()[last_slot], acc.runs_done));
        publisher.progress(acc.runs_done, acc.runs_done * steps);
        if !finished_chunk {
            return halted(manager, &live, id, acc.runs_done);
        }
        if started.elapsed() < CHECKPOINT_INTERVAL / 2 {
            chunk_blocks *= 2;
        }
    }

    let mc = engine.finish(&acc);
    let measured = if spec.evaluate_measured {
        // Its own progress counts from zero: report it after the simulation's, runs at the total.
        let simulated = spec.runs * steps;
        let measured_observer = |p: Progress| publisher.progress(spec.runs, simulated + p.sample_steps_done);
        let control = RunControl { observer: Some(&measured_observer), ..control };
        match engine.evaluate_measured(&spec.models, control) {
            Ok(Some(eval)) => Some(eval),
            Ok(None) => return halted(manager, &live, id, acc.runs_done),
            Err(e) => return fail(e.to_string()),
        }
    } else {
        None
    };
    let result = assemble_result(&trajectory, &spec.options(), spec.seed, &mc, measured.as_ref());
    let json = match serde_json::to_string(&result) {
        Ok(j) => j,
        Err(e) => return fail(e.to_string()),
    };
    if let Err(e) = manager.store.finish(id, JobStatus::Succeeded, mc.runs, Some(&json), None) {
        return fail(e.to_string());
    }
    if let Ok(Some(r)) = manager.store.get(id) {
        let mut event = JobEvent::from_record(&r);
        event.partial = *publisher.partial.lock().unwrap_or_else(|p| p.into_inner());
        live.events.send_replace(event);
    }
    tracing::info!(job = %id, runs = mc.runs, sample_steps = mc.sample_steps, "job succeeded");
}

/// The job's answer from the simulation: the models' predictions at the same steps, each
/// compared with the Monte Carlo moments (and, when evaluated, with measured input).
pub fn assemble_result(
    trajectory: &Trajectory,
    options: &PredictionOptions,
    seed: u64,
    mc: &McResult,
    measured: Option<&MeasuredEvaluation>,
) -> JobResult {
    let mc_series = mc_series(&mc.moments);
    let prediction = predict(trajectory, options);
    let comparison = prediction.models.iter().map(|(k, s)| (*k, compare(s, &mc_series, mc.runs))).collect();
    let measured = measured.map(|eval| {
        eval.models
            .iter()
            .zip(&eval.mean)
            .map(|(kind, per_step)| (*kind, measured_series(per_step, &mc_series, mc.runs)))
            .collect::<BTreeMap<_, _>>()
    });
    JobResult {
        step: mc.steps.clone(),
        runs: mc.runs,
        seed,
        monte_carlo: mc_series,
        models: prediction.models,
        comparison,
        measured,
        sample_steps: mc.sample_steps,
    }
}

/// The engine stopped early: a user cancel ends the job; a shutdown leaves it to resume.
fn halted(manager: &JobManager, live: &LiveJob, id: &str, runs_done: u64) {
    if live.cancelled.load(Ordering::SeqCst) {
        let _ = manager.store.finish(id, JobStatus::Cancelled, runs_done, None, None);
        if let Ok(Some(r)) = manager.store.get(id) {
            live.events.send_replace(JobEvent::from_record(&r));
        }
        tracing::info!(job = %id, runs_done, "job cancelled");
    } else {
        tracing::info!(job = %id, runs_done, "job checkpointed for shutdown");
    }
}

fn partial(m: &Moments, step: usize, runs: u64) -> PartialMoments {
    PartialMoments {
        step,
        runs,
        mean_x: m.mean_x,
        mean_y: m.mean_y,
        var_x: m.var_x,
        var_y: m.var_y,
        cov_xy: m.cov_xy.unwrap_or(0.0),
    }
}

fn mc_series(moments: &[Moments]) -> McSeries {
    McSeries {
        mean_x: moments.iter().map(|m| m.mean_x).collect(),
        mean_y: moments.iter().map(|m| m.mean_y).collect(),
        var_x: moments.iter().map(|m| m.var_x).collect(),
        var_y: moments.iter().map(|m| m.var_y).collect(),
        cov_xy: moments.iter().map(|m| m.cov_xy.unwrap_or(0.0)).collect(),
    }
}

fn measured_series(per_step: &[Moments], mc: &McSeries, runs: u64) -> MeasuredEvaluationSeries {
    let has_cov = per_step.first().is_some_and(|m| m.cov_xy.is_some());
    let series = ModelSeries {
        mean_x: per_step.iter().map(|m| m.mean_x).collect(),
        mean_y: per_step.iter().map(|m| m.mean_y).collect(),
        var_x: per_step.iter().map(|m| m.var_x).collect(),
        var_y: per_step.iter().map(|m| m.var_y).collect(),
        cov_xy: has_cov.then(|| per_step.iter().map(|m| m.cov_xy.unwrap_or(0.0)).collect()),
        ellipse: EllipseSeries::default(),
        localization: Default::default(),
    };
    let comparison = compare(&series, mc, runs);
    MeasuredEvaluationSeries {
        mean_x: series.mean_x,
        mean_y: series.mean_y,
        var_x: series.var_x,
        var_y: series.var_y,
        cov_xy: series.cov_xy,
        comparison,
    }
}

/// Sample-steps per second since this process took the job up.
struct RateMeter {
    start: Instant,
    base: u64,
}

impl RateMeter {
    fn new(base: u64) -> Self {
        Self { start: Instant::now(), base }
    }

    fn rate(&self, sample_steps_done: u64) -> f64 {
        let secs = self.start.elapsed().as_secs_f64();
        if secs < 0.05 {
            return 0.0;
        }
        sample_steps_done.saturating_sub(self.base) as f64 / secs
    }
}

struct Publisher<'a> {
    live: &'a LiveJob,
    id: &'a str,
    runs_total: u64,
    /// Sample-steps of the whole job (both phases).
    work_total: u64,
    rate: &'a RateMeter,
    partial: Mutex<Option<PartialMoments>>,
}

impl Publisher<'_> {
    fn progress(&self, runs_done: u64, sample_steps_done: u64) {
        let rate = self.rate.rate(sample_steps_done);
        if rate > 0.0 {
            crate::telemetry::set_mc_rate(rate);
        }
        let remaining = self.work_total.saturating_sub(sample_steps_done) as f64;
        let event = JobEvent {
            kind: JobEventKind::Progress,
            id: self.id.to_owned(),
            status: JobStatus::Running,
            progress: JobProgress {
                runs_done,
                runs_total: self.runs_total,
                sample_steps_per_s: rate,
                eta_s: (rate > 0.0).then(|| remaining / rate),
            },
            partial: *self.partial.lock().unwrap_or_else(|p| p.into_inner()),
            error: None,
            result_url: None,
        };
        self.live.events.send_replace(event);
    }
}
