//! Feeding measured runs to the models: what the job API's "measured input" mode predicts.
//!
//! A fleet logger has only the noisy measurements, and the models then run with
//! [`InputKind::Measured`] (docs/math.md §4). To see how well that works, each Monte Carlo run's measured
//! steps are pushed through every requested model, and the models' predicted moments are averaged
//! over the runs at the reported steps; compare with the Monte Carlo moments of the same job.
//! This is a scalar path (the models dominate the cost), built on the reference sampler, with the
//! same block-ordered merge as the main engine so it is deterministic too.

use serde::{Deserialize, Serialize};

use super::kernel::SEGMENT_STEPS;
use super::reference::RunNoise;
use super::{for_blocks_in_order, McError, MonteCarloEngine, Progressor, RunControl, BLOCK_RUNS};
use crate::model::{InputKind, ModelConfig, ModelKind, MomentModel, Moments, Origin, Propagator, StepNoise};

/// The mean over runs of each model's predicted moments, evaluated on each run's measurements.
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredEvaluation {
    pub models: Vec<ModelKind>,
    pub runs: u64,
    /// Reported steps, 1-based.
    pub steps: Vec<usize>,
    /// `mean[m][s]`: model `models[m]` at step `steps[s]`; `cov_xy` is `None` for models without it.
    pub mean: Vec<Vec<Moments>>,
}

/// The merged state of blocks `0..blocks_done` of a job's measured-input evaluation: its
/// resumable checkpoint, as [`super::McAccumulator`] is the simulation's. Every f64 serialises
/// as its bits, and blocks merge in block order, so a resumed evaluation gives the same bits as
/// an uninterrupted one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasuredAccumulator {
    /// The job's engine fingerprint; resuming checks it.
    pub fingerprint: u64,
    pub models: Vec<ModelKind>,
    /// Blocks merged so far; always a prefix `0..blocks_done`.
    pub blocks_done: u64,
    /// Runs merged so far.
    pub runs_done: u64,
    sums: MomentSums,
}

/// One block's measured-input sums, simulated without merging them, for a merge elsewhere with
/// [`MeasuredAccumulator::merge_block`] in block order (how replicas share the phase). Every
/// f64 serialises as its bits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct MeasuredBlock(MomentSums);

impl MeasuredAccumulator {
    /// Merge `block` as the next block (`blocks_done`), as
    /// [`MonteCarloEngine::advance_measured`] does: merging a job's blocks in block order gives
    /// the same bits wherever they were evaluated. Refuses a block of another shape.
    pub fn merge_block(&mut self, block: &MeasuredBlock) -> Result<(), McError> {
        if block.0.slots != self.sums.slots || block.0.sums.len() != self.sums.sums.len() {
            return Err(McError::CheckpointMismatch);
        }
        self.merge_next(&block.0);
        Ok(())
    }

    fn merge_next(&mut self, block: &MomentSums) {
        self.sums.add(block);
        self.blocks_done += 1;
        self.runs_done = self.sums.runs;
    }
}

/// Running sums of moments, `[model][slot][mean_x, mean_y, var_x, var_y, cov_xy]` flattened,
/// and the number of runs in them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct MomentSums {
    runs: u64,
    slots: usize,
    #[serde(with = "super::accumulate::f64_bits")]
    sums: Vec<f64>,
}

impl MomentSums {
    fn zeros(models: usize, slots: usize) -> Self {
        Self { runs: 0, slots, sums: vec![0.0; models * slots * 5] }
    }

    fn at(&mut self, model: usize, slot: usize) -> &mut [f64] {
        let at = (model * self.slots + slot) * 5;
        &mut self.sums[at..at + 5]
    }

    fn add(&mut self, other: &Self) {
        self.runs += other.runs;
        for (a, b) in self.sums.iter_mut().zip(&other.sums) {
            *a += b;
        }
    }
}

impl MonteCarloEngine {
    /// Average, over the job's runs, of the `models`' moments computed from each run's measured
    /// steps (origin: the run's measured initial heading, with sd s0). `Err` only for bad input;
    /// `Ok(None)` if cancelled.
    pub fn evaluate_measured(
        &self,
        models: &[ModelKind],
        control: RunControl,
    ) -> Result<Option<MeasuredEvaluation>, McError> {
        let mut acc = self.start_measured(models);
        if !self.advance_measured(&mut acc, u64::MAX, control)? {
            return Ok(None);
        }
        Ok(Some(self.finish_measured(&acc)))
    }

    /// An empty measured-input checkpoint for this job and these models.
    pub fn start_measured(&self, models: &[ModelKind]) -> MeasuredAccumulator {
        MeasuredAccumulator {
            fingerprint: self.fingerprint,
            models: models.to_vec(),
            blocks_done: 0,
            runs_done: 0,
            sums: MomentSums::zeros(models.len(), self.path.reported.len()),
        }
    }

    /// Merge blocks `acc.blocks_done..until_block` of the measured-input evaluation into `acc`
    /// (clamped to the job's blocks). `Ok(false)` if cancelled part-way; `acc` then holds every
    /// block merged before the stop. A checkpoint of another job is refused.
    pub fn advance_measured(
        &self,
        acc: &mut MeasuredAccumulator,
        until_block: u64,
        control: RunControl,
    ) -> Result<bool, McError> {
        let slots = self.path.reported.len();
        let shape = acc.models.len() * slots * 5;
        if acc.fingerprint != self.fingerprint || acc.sums.slots != slots || acc.sums.sums.len() != shape {
            return Err(McError::CheckpointMismatch);
        }
        let models = acc.models.clone();
        let until = until_block.min(self.total_blocks());
        let progress = Progressor::new(control, acc.runs_done, self.setup.runs, self.path.len());
        let simulate = |block: u64| self.measure_block(&models, block, &progress);
        let values = 5 * slots * models.len();
        let done =
            for_blocks_in_order(acc.blocks_done, until, control.blocks_per_task, values, &progress, simulate, |b| {
                acc.merge_next(&b);
                progress.runs_merged(acc.runs_done);
            });
        Ok(done)
    }

    /// Evaluate blocks `first..last` (clamped to the job's blocks) of the measured-input
    /// evaluation without merging them, for a merge elsewhere with
    /// [`MeasuredAccumulator::merge_block`] in block order. `None` if cancelled part-way.
    pub fn measure_blocks(
        &self,
        models: &[ModelKind],
        first: u64,
        last: u64,
        control: RunControl,
    ) -> Option<Vec<MeasuredBlock>> {
        let last = last.min(self.total_blocks());
        let first = first.min(last);
        let progress = Progressor::new(control, 0, self.setup.runs, self.path.len());
        let simulate = |block: u64| self.measure_block(models, block, &progress);
        let mut blocks = Vec::with_capacity((last - first) as usize);
        let values = 5 * self.path.reported.len() * models.len();
        for_blocks_in_order(first, last, control.blocks_per_task, values, &progress, simulate, |b| {
            blocks.push(MeasuredBlock(b))
        })
        .then_some(blocks)
    }

    /// One block's runs through the models; `None` if cancelled.
    fn measure_block(&self, models: &[ModelKind], block: u64, progress: &Progressor) -> Option<MomentSums> {
        let mut sums = MomentSums::zeros(models.len(), self.path.reported.len());
        for lane in 0..self.runs_in_block(block) {
            self.accumulate_measured_run(models, block, lane, &mut sums, progress)?;
        }
        Some(sums)
    }

    /// The evaluation of the runs merged into `acc` so far.
    pub fn finish_measured(&self, acc: &MeasuredAccumulator) -> MeasuredEvaluation {
        let inv = 1.0 / acc.runs_done.max(1) as f64;
        let per_model = acc.sums.slots * 5;
        let mean = acc
            .models
            .iter()
            .zip(acc.sums.sums.chunks(per_model.max(1)))
            .map(|(kind, per_slot)| {
                per_slot
                    .chunks(5)
                    .map(|s| Moments::from_array(std::array::from_fn(|i| s[i] * inv), *kind != ModelKind::Paper))
                    .collect()
            })
            .collect();
        MeasuredEvaluation { models: acc.models.clone(), runs: acc.runs_done, steps: self.path.reported.clone(), mean }
    }

    /// One run: draw its measurements, push them through fresh models, add their moments.
    fn accumulate_measured_run(
        &self,
        models: &[ModelKind],
        block: u64,
        lane: usize,
        sums: &mut MomentSums,
        progress: &Progressor,
    ) -> Option<()> {
        debug_assert!(lane < BLOCK_RUNS);
        let path = &self.path;
        let mut noise = RunNoise::for_path(path, self.setup.distribution, self.setup.seed, block, lane);
        let origin = Origin {
            heading: path.psi0 + noise.heading_error(path.s0),
            heading_sd: path.s0,
            position_cov: [[0.0; 2]; 2],
        };
        let systematic = crate::model::Systematic {
            speed_scale_sd: path.scale_sd,
            yaw_rate_bias_sd: path.bias_sd,
            horizon_s: path.dt.iter().sum(),
        };
        let config =
            ModelConfig { distribution: self.setup.distribution, input: InputKind::Measured, origin, systematic };
        let mut props: Vec<Propagator> = models.iter().map(|&k| Propagator::new(k, &config)).collect();
        let (mut slot, mut unreported) = (0, 0u64);
        for i in 0..path.len() {
            let step = noise.measured_step(path, i);
            let sd = StepNoise {
                sigma_v: path.sigma_v[i],
                sigma_theta: path.sigma_theta[i],
                sigma_beta: path.sigma_beta[i],
            };
            for p in &mut props {
                p.push(&step, &sd);
            }
            if path.reported.get(slot) == Some(&(i + 1)) {
                for (model, p) in props.iter().enumerate() {
                    for (sum, x) in sums.at(model, slot).iter_mut().zip(p.moments().to_array()) {
                        *sum += x;
                    }
                }
                slot += 1;
            }
            unreported += 1;
            if unreported == SEGMENT_STEPS as u64 || i + 1 == path.len() {
                progress.segment_done(std::mem::take(&mut unreported));
                if progress.cancelled() {
                    return None;
                }
            }
        }
        sums.runs += 1;
        Some(())
    }
}
