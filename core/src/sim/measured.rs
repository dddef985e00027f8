//! Feeding measured runs to the models: what the job API's "measured input" mode predicts.
//!
//! A fleet logger has only the noisy measurements, and the models then run with
//! [`InputKind::Measured`] (docs/math.md §4). To see how well that works, each Monte Carlo run's measured
//! steps are pushed through every requested model, and the models' predicted moments are averaged
//! over the runs at the reported steps; compare with the Monte Carlo moments of the same job.
//! This is a scalar path (the models dominate the cost), built on the reference sampler, with the
//! same block-ordered merge as the main engine so it is deterministic too.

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

/// Running sums of moments, `[model][slot]`, and the number of runs in them.
struct MomentSums {
    runs: u64,
    sums: Vec<Vec<[f64; 5]>>,
}

impl MomentSums {
    fn zeros(models: usize, slots: usize) -> Self {
        Self { runs: 0, sums: vec![vec![[0.0; 5]; slots]; models] }
    }

    fn add(&mut self, other: &Self) {
        self.runs += other.runs;
        for (a, b) in self.sums.iter_mut().flatten().zip(other.sums.iter().flatten()) {
            for k in 0..5 {
                a[k] += b[k];
            }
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
        let path = &self.path;
        let slots = path.reported.len();
        let progress = Progressor::new(control, 0, self.setup.runs, path.len());
        let simulate = |block: u64| -> Option<MomentSums> {
            let mut sums = MomentSums::zeros(models.len(), slots);
            for lane in 0..self.runs_in_block(block) {
                self.accumulate_measured_run(models, block, lane, &mut sums, &progress)?;
            }
            Some(sums)
        };
        let mut total = MomentSums::zeros(models.len(), slots);
        let values = 5 * slots * models.len();
        let done =
            for_blocks_in_order(0, self.total_blocks(), control.blocks_per_task, values, &progress, simulate, |b| {
                total.add(&b);
                progress.runs_merged(total.runs);
            });
        if !done {
            return Ok(None);
        }
        let inv = 1.0 / total.runs as f64;
        let mean = models
            .iter()
            .zip(&total.sums)
            .map(|(kind, per_slot)| {
                per_slot
                    .iter()
                    .map(|s| Moments {
                        mean_x: s[0] * inv,
                        mean_y: s[1] * inv,
                        var_x: s[2] * inv,
                        var_y: s[3] * inv,
                        cov_xy: (*kind != ModelKind::Paper).then_some(s[4] * inv),
                    })
                    .collect()
            })
            .collect();
        Ok(Some(MeasuredEvaluation { models: models.to_vec(), runs: total.runs, steps: path.reported.clone(), mean }))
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
                for (p, per_slot) in props.iter().zip(&mut sums.sums) {
                    let m = p.moments();
                    let s = &mut per_slot[slot];
                    s[0] += m.mean_x;
                    s[1] += m.mean_y;
                    s[2] += m.var_x;
                    s[3] += m.var_y;
                    s[4] += m.cov_xy.unwrap_or(0.0);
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
