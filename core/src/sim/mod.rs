//! Monte Carlo validation of the error moments: the ground truth of docs/math.md §6.
//!
//! The exact model (docs/math.md §2) is only as trustworthy as its check, and the check is brute force:
//! draw the odometry noises (docs/math.md §1: measured = true + independent zero-mean noise, the heading
//! error starting from N(0, s0²)), dead-reckon every run, and accumulate per reported step the
//! mean of `e = x^m − x_true` and the unbiased variances and covariance across runs.
//!
//! What this module adds to that recipe, and why:
//! * **Determinism.** Runs come in fixed blocks of [`BLOCK_RUNS`]; a block's random streams
//!   depend only on (seed, block index) ([`rng`]), and block results are merged in block order
//!   ([`accumulate`]). Same seed ⇒ same bits, for any thread count, chunking, or resume point.
//! * **Checkpoints.** [`McAccumulator`] (blocks `0..b` merged) serialises losslessly; a job can
//!   stop ([`McOutcome::Cancelled`] hands it back) and [`MonteCarloEngine::resume`] later.
//! * **Progress and cancellation** every [`kernel::SEGMENT_STEPS`] steps of every block, so a
//!   long trajectory still reports several times a second and stops within milliseconds.
//! * **Speed.** [`kernel`] runs a block's lanes in lock-step, struct-of-arrays, with branch-free
//!   samplers and trigonometry ([`crate::math`]) compiled for AVX2+FMA when the CPU has it.
//! * **A reference.** [`Sampler::Reference`] does the same with `rand_distr` and libm
//!   ([`reference`]); the tests check the fast samplers' distributions against it and the CDFs.
//!
//! Memory is O(reported steps × blocks in flight), never O(steps × runs).

mod accumulate;
mod kernel;
mod measured;
mod reference;
mod rng;
#[cfg(test)]
mod tests;

pub use accumulate::{BlockStats, McAccumulator};
pub use kernel::KernelPath;
pub use measured::{MeasuredAccumulator, MeasuredBlock, MeasuredEvaluation};

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use rayon::prelude::*;

use crate::formats::Trajectory;
use crate::model::{Distribution, Moments, NoiseModel, StepNoise};

/// Runs per block: the unit of random streams, of work, of merging and of checkpoints.
/// Changing it changes every result, so it is a constant.
pub const BLOCK_RUNS: usize = 256;
/// Bumped whenever the fast kernel's random streams or arithmetic change (it is in the
/// checkpoint fingerprint).
const FAST_STREAMS_VERSION: u64 = 2;
/// Blocks of one wave handed to each rayon thread, unless the caller says otherwise.
const DEFAULT_BLOCKS_PER_TASK: usize = 2;
/// Upper bound on the block statistics held in flight (f64 values), ~32 MB.
const WAVE_BUDGET_F64: usize = 4 << 20;
/// Least time between two progress callbacks (ms), well under the 250 ms promise.
const REPORT_INTERVAL_MS: u64 = 100;

/// Which samplers and trigonometry the runs use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Sampler {
    /// The vectorised kernel ([`kernel`]).
    #[default]
    Fast,
    /// `rand_distr` draws and libm trigonometry, one run at a time ([`reference`]).
    Reference,
}

/// What to simulate besides the path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct McSetup {
    pub distribution: Distribution,
    /// Number of runs R.
    pub runs: u64,
    pub seed: u64,
    /// Report every k-th step (1-based: k, 2k, …), and always the last step.
    pub report_every: usize,
    /// Initial heading psi0; `None` takes the trajectory's, else 0.
    pub initial_heading: Option<f64>,
    /// sd of the Gaussian initial-heading error s0 (rad).
    pub initial_heading_sd: f64,
    pub sampler: Sampler,
}

impl Default for McSetup {
    fn default() -> Self {
        Self {
            distribution: Distribution::Gaussian,
            runs: 10_000,
            seed: 0,
            report_every: 1,
            initial_heading: None,
            initial_heading_sd: 0.0,
            sampler: Sampler::Fast,
        }
    }
}

/// A snapshot of a job's progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Runs fully simulated and merged.
    pub runs_done: u64,
    pub runs_total: u64,
    /// Run-steps simulated so far, including blocks still in flight.
    pub sample_steps_done: u64,
    pub sample_steps_total: u64,
}

/// How a call may be observed and stopped.
#[derive(Clone, Copy, Default)]
pub struct RunControl<'a> {
    /// Set it to stop: the call returns [`McOutcome::Cancelled`] within a segment of steps.
    pub cancel: Option<&'a AtomicBool>,
    /// Called (from any thread, never concurrently, with non-decreasing counts) at least every
    /// few hundred ms of work, and once at the end of a finished job.
    pub observer: Option<&'a (dyn Fn(Progress) + Sync)>,
    /// Blocks per rayon task in a wave; `0` for the default. Never changes the result.
    pub blocks_per_task: usize,
}

/// Why a job could not be set up or resumed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum McError {
    #[error("the trajectory has no steps")]
    EmptyTrajectory,
    #[error("column `{0}` has a different length from `v`")]
    LengthMismatch(&'static str),
    #[error("runs and report_every must be positive")]
    ZeroCount,
    #[error("step {step}: {what} must be finite (sigmas non-negative)")]
    BadValue { step: usize, what: &'static str },
    #[error("the checkpoint belongs to another job")]
    CheckpointMismatch,
}

/// The moments at every reported step.
#[derive(Debug, Clone, PartialEq)]
pub struct McResult {
    pub runs: u64,
    /// Reported steps, 1-based.
    pub steps: Vec<usize>,
    /// Mean error and unbiased (R − 1) variances and covariances (position and heading), one
    /// per reported step.
    pub moments: Vec<Moments>,
    /// Runs × steps simulated.
    pub sample_steps: u64,
}

/// The end of a call: finished, or stopped with everything merged so far.
#[derive(Debug, Clone, PartialEq)]
pub enum McOutcome {
    Finished(McResult),
    /// Blocks `0..acc.blocks_done` are in the checkpoint; resume it to continue.
    Cancelled(McAccumulator),
}

/// The true path's position at the reported steps, computed with one family of trigonometry.
#[derive(Debug, Clone)]
pub(crate) struct TrueTrack {
    x: Vec<f64>,
    y: Vec<f64>,
    heading: Vec<f64>,
}

impl TrueTrack {
    /// Dead-reckon the true path with the same operations (and `sin_cos`) as the runs, so that
    /// zero noise (`x + 0·z == x`) gives exactly zero error.
    fn new(path: &SimPath, sin_cos: impl Fn(f64) -> (f64, f64)) -> Self {
        let (mut psi, mut x, mut y) = (path.psi0, 0.0, 0.0);
        let slots = path.reported.len();
        let mut track =
            Self { x: Vec::with_capacity(slots), y: Vec::with_capacity(slots), heading: Vec::with_capacity(slots) };
        let mut slot = 0;
        for i in 0..path.len() {
            psi += path.theta[i];
            let (s, c) = sin_cos(psi + path.beta[i]);
            x += path.v[i] * c;
            y += path.v[i] * s;
            if path.reported.get(slot) == Some(&(i + 1)) {
                track.x.push(x);
                track.y.push(y);
                track.heading.push(psi);
                slot += 1;
            }
        }
        track
    }
}

/// The path in the kernel's layout: true steps and per-step sigmas as columns.
#[derive(Debug, Clone)]
pub(crate) struct SimPath {
    v: Vec<f64>,
    theta: Vec<f64>,
    beta: Vec<f64>,
    sigma_v: Vec<f64>,
    sigma_theta: Vec<f64>,
    sigma_beta: Vec<f64>,
    psi0: f64,
    s0: f64,
    /// cos, sin of the true course phi_i (libm), for the fast kernel's error recursion.
    cos_course: Vec<f64>,
    sin_course: Vec<f64>,
    /// Reported steps, 1-based, increasing.
    reported: Vec<usize>,
    /// The true position at the reported steps, for the reference sampler (which dead-reckons
    /// positions, not errors).
    truth_libm: TrueTrack,
    /// Per-run systematic errors (docs/math.md §6.3): sd of k and of b; `dt` of each step
    /// (empty without time). `systematic` is false on the white-noise path, which then runs
    /// exactly the code (and gives exactly the bits) it did before these terms existed.
    systematic: bool,
    scale_sd: f64,
    bias_sd: f64,
    dt: Vec<f64>,
}

impl SimPath {
    fn new(traj: &Trajectory, noise: &NoiseModel, setup: &McSetup) -> Result<Self, McError> {
        let n = traj.len();
        if n == 0 {
            return Err(McError::EmptyTrajectory);
        }
        if setup.runs == 0 || setup.report_every == 0 {
            return Err(McError::ZeroCount);
        }
        for (name, len) in [("theta", traj.theta.len()), ("beta", traj.beta.len())] {
            if len != n {
                return Err(McError::LengthMismatch(name));
            }
        }
        let s = &traj.sigmas;
        for (name, col) in [("sigma_v", &s.sigma_v), ("sigma_theta", &s.sigma_theta), ("sigma_beta", &s.sigma_beta)] {
            if col.as_ref().is_some_and(|c| c.len() != n) {
                return Err(McError::LengthMismatch(name));
            }
        }
        // The steps as the models see them (corrected) and their total white sds (docs/math.md
        // §7.1): the simulation samples exactly the model the predictions compute.
        let (steps, noises): (Vec<_>, Vec<StepNoise>) =
            (0..n).map(|i| noise.step(&traj.step(i), &traj.noise(i, &noise.base))).unzip();
        for (i, nz) in noises.iter().enumerate() {
            let step = steps[i];
            if ![step.v, step.theta, step.beta].iter().all(|x| x.is_finite()) {
                return Err(McError::BadValue { step: i + 1, what: "v, theta, beta" });
            }
            if ![nz.sigma_v, nz.sigma_theta, nz.sigma_beta].iter().all(|s| s.is_finite() && *s >= 0.0) {
                return Err(McError::BadValue { step: i + 1, what: "sigma" });
            }
        }
        let psi0 = setup.initial_heading.or(traj.initial_heading).unwrap_or(0.0);
        let s0 = setup.initial_heading_sd;
        if !(psi0.is_finite() && s0.is_finite() && s0 >= 0.0) {
            return Err(McError::BadValue { step: 0, what: "initial heading" });
        }
        let k = setup.report_every;
        let mut reported: Vec<usize> = (1..=n / k).map(|j| j * k).collect();
        if reported.last() != Some(&n) {
            reported.push(n);
        }
        let empty = TrueTrack { x: Vec::new(), y: Vec::new(), heading: Vec::new() };
        let sys = noise.systematic;
        let mut path = Self {
            v: steps.iter().map(|s| s.v).collect(),
            theta: steps.iter().map(|s| s.theta).collect(),
            beta: steps.iter().map(|s| s.beta).collect(),
            sigma_v: noises.iter().map(|z| z.sigma_v).collect(),
            sigma_theta: noises.iter().map(|z| z.sigma_theta).collect(),
            sigma_beta: noises.iter().map(|z| z.sigma_beta).collect(),
            psi0,
            s0,
            cos_course: Vec::with_capacity(n),
            sin_course: Vec::with_capacity(n),
            reported,
            truth_libm: empty,
            systematic: !sys.is_zero(),
            scale_sd: sys.speed_scale_sd,
            bias_sd: sys.yaw_rate_bias_sd,
            dt: if traj.has_time() { steps.iter().map(|s| s.dt).collect() } else { Vec::new() },
        };
        let valid_sd = |sd: f64| sd.is_finite() && sd >= 0.0;
        if !valid_sd(sys.speed_scale_sd) || !valid_sd(sys.yaw_rate_bias_sd) {
            return Err(McError::BadValue { step: 0, what: "systematic sd" });
        }
        if sys.yaw_rate_bias_sd > 0.0 && path.dt.is_empty() {
            return Err(McError::BadValue { step: 0, what: "time (the yaw-rate bias needs dt)" });
        }
        let mut psi = psi0;
        for i in 0..n {
            psi += path.theta[i];
            let (s, c) = (psi + path.beta[i]).sin_cos();
            path.cos_course.push(c);
            path.sin_course.push(s);
        }
        path.truth_libm = TrueTrack::new(&path, f64::sin_cos);
        Ok(path)
    }

    fn len(&self) -> usize {
        self.v.len()
    }

    /// A one-step path with unit sigmas, for drawing raw samples in tests.
    #[cfg(test)]
    fn for_sampler_tests() -> Self {
        let traj = Trajectory { v: vec![0.0], theta: vec![0.0], beta: vec![0.0], ..Default::default() };
        let noise = StepNoise { sigma_v: 1.0, sigma_theta: 1.0, sigma_beta: 1.0 };
        Self::new(&traj, &NoiseModel::white(noise), &McSetup::default()).expect("valid")
    }

    /// A hash of everything that determines the result, to tie checkpoints to their job.
    fn fingerprint(&self, setup: &McSetup) -> u64 {
        let mut h = rng::splitmix64(0x6472_6966_7463_6173); // "driftcas"
        let mut eat = |x: u64| h = rng::splitmix64(h ^ x);
        eat(setup.distribution as u64);
        eat(setup.runs);
        eat(setup.seed);
        eat(setup.sampler as u64);
        if setup.sampler == Sampler::Fast {
            // The fast kernel's streams changed (f32 noise from xoshiro128+, error recursion):
            // checkpoints of the earlier kernel must not be resumed with this one.
            eat(FAST_STREAMS_VERSION);
        }
        eat(BLOCK_RUNS as u64);
        eat(self.psi0.to_bits());
        eat(self.s0.to_bits());
        for col in [&self.v, &self.theta, &self.beta, &self.sigma_v, &self.sigma_theta, &self.sigma_beta] {
            eat(col.len() as u64);
            col.iter().for_each(|x| eat(x.to_bits()));
        }
        self.reported.iter().for_each(|&s| eat(s as u64));
        if self.systematic {
            // Only then, so that every white-noise fingerprint (and checkpoint) stays valid.
            eat(self.scale_sd.to_bits());
            eat(self.bias_sd.to_bits());
            eat(self.dt.len() as u64);
            self.dt.iter().for_each(|x| eat(x.to_bits()));
        }
        h
    }

    /// Duration of step `i` (0 without time).
    #[inline(always)]
    fn dt(&self, i: usize) -> f64 {
        self.dt.get(i).copied().unwrap_or(0.0)
    }

    /// (1 + k, b) of run `lane` of block `block`.
    #[inline]
    fn systematic_draw(&self, seed: u64, block: u64, lane: usize) -> (f64, f64) {
        let (zk, zb) = rng::systematic_unit_normals(seed, block, lane);
        (1.0 + self.scale_sd * zk, self.bias_sd * zb)
    }
}

/// Shared by the workers of one call: counters, cancellation, rate-limited callbacks.
pub(crate) struct Progressor<'a> {
    control: RunControl<'a>,
    runs_done: AtomicU64,
    runs_total: u64,
    sample_steps: AtomicU64,
    sample_steps_total: u64,
    started: Instant,
    last_report_ms: AtomicU64,
    report_lock: Mutex<()>,
}

impl<'a> Progressor<'a> {
    fn new(control: RunControl<'a>, runs_done: u64, runs_total: u64, steps: usize) -> Self {
        Self {
            control,
            runs_done: AtomicU64::new(runs_done),
            runs_total,
            sample_steps: AtomicU64::new(runs_done * steps as u64),
            sample_steps_total: runs_total * steps as u64,
            started: Instant::now(),
            last_report_ms: AtomicU64::new(0),
            report_lock: Mutex::new(()),
        }
    }

    pub(crate) fn cancelled(&self) -> bool {
        self.control.cancel.is_some_and(|c| c.load(Ordering::Relaxed))
    }

    pub(crate) fn segment_done(&self, sample_steps: u64) {
        self.sample_steps.fetch_add(sample_steps, Ordering::Relaxed);
        self.report(false);
    }

    fn runs_merged(&self, runs_done: u64) {
        self.runs_done.store(runs_done, Ordering::Relaxed);
        self.report(false);
    }

    /// Call the observer if it is due (or `force`d); snapshots are read under the lock, so the
    /// observer sees non-decreasing counts.
    fn report(&self, force: bool) {
        let Some(observer) = self.control.observer else {
            return;
        };
        let now = self.started.elapsed().as_millis() as u64;
        if !force && now < self.last_report_ms.load(Ordering::Relaxed) + REPORT_INTERVAL_MS {
            return;
        }
        let _guard = if force {
            self.report_lock.lock().unwrap_or_else(|e| e.into_inner())
        } else {
            match self.report_lock.try_lock() {
                Ok(g) => g,
                Err(_) => return,
            }
        };
        self.last_report_ms.store(now, Ordering::Relaxed);
        observer(Progress {
            runs_done: self.runs_done.load(Ordering::Relaxed),
            runs_total: self.runs_total,
            sample_steps_done: self.sample_steps.load(Ordering::Relaxed),
            sample_steps_total: self.sample_steps_total,
        });
    }
}

/// Process blocks `first..last` in parallel waves, handing each finished block to `merge` in
/// block order. Stops at the first block that returned `None` (cancelled); returns whether all
/// blocks were merged.
fn for_blocks_in_order<T: Send>(
    first: u64,
    last: u64,
    blocks_per_task: usize,
    values_per_block: usize,
    progress: &Progressor,
    simulate: impl Fn(u64) -> Option<T> + Sync,
    mut merge: impl FnMut(T),
) -> bool {
    let per_task = if blocks_per_task == 0 { DEFAULT_BLOCKS_PER_TASK } else { blocks_per_task };
    let threads = rayon::current_num_threads().max(1);
    let budget = (WAVE_BUDGET_F64 / values_per_block.max(1)).max(threads);
    let wave = (threads * per_task).min(budget).max(1) as u64;
    let mut next = first;
    while next < last {
        if progress.cancelled() {
            return false;
        }
        let end = last.min(next + wave);
        // usize ranges are indexed (u64 ones are not), so `collect` keeps block order.
        let results: Vec<Option<T>> = (next as usize..end as usize)
            .into_par_iter()
            .with_min_len(per_task)
            .map(|b| if progress.cancelled() { None } else { simulate(b as u64) })
            .collect();
        for r in results {
            match r {
                Some(t) => merge(t),
                None => return false,
            }
        }
        next = end;
    }
    true
}

/// The Monte Carlo engine for one path, noise model, seed and run count.
#[derive(Debug, Clone)]
pub struct MonteCarloEngine {
    path: SimPath,
    setup: McSetup,
    kernel: KernelPath,
    fingerprint: u64,
}

impl MonteCarloEngine {
    /// `noise` is the default for steps without per-step sigma overrides.
    pub fn new(traj: &Trajectory, noise: &StepNoise, setup: McSetup) -> Result<Self, McError> {
        Self::with_noise(traj, &NoiseModel::white(*noise), setup)
    }

    /// With the full noise model: densities, corrections and per-run systematic errors
    /// (one k and one b per run, docs/math.md §6.3).
    pub fn with_noise(traj: &Trajectory, noise: &NoiseModel, setup: McSetup) -> Result<Self, McError> {
        let path = SimPath::new(traj, noise, &setup)?;
        let fingerprint = path.fingerprint(&setup);
        Ok(Self { path, setup, kernel: KernelPath::detect(), fingerprint })
    }

    pub fn setup(&self) -> &McSetup {
        &self.setup
    }

    /// Reported steps, 1-based.
    pub fn reported_steps(&self) -> &[usize] {
        &self.path.reported
    }

    pub fn kernel(&self) -> KernelPath {
        self.kernel
    }

    /// Choose the compiled kernel copy (both give the same bits); AVX2 only if the CPU has it.
    pub fn set_kernel(&mut self, kernel: KernelPath) {
        self.kernel = if kernel == KernelPath::Avx2Fma { KernelPath::detect() } else { kernel };
    }

    pub fn total_blocks(&self) -> u64 {
        self.setup.runs.div_ceil(BLOCK_RUNS as u64)
    }

    fn runs_in_block(&self, block: u64) -> usize {
        (self.setup.runs - block * BLOCK_RUNS as u64).min(BLOCK_RUNS as u64) as usize
    }

    /// An empty checkpoint for this job.
    pub fn start(&self) -> McAccumulator {
        McAccumulator::new(self.fingerprint, self.path.reported.len())
    }

    /// Merge blocks `acc.blocks_done..until_block` into `acc` (clamped to the job's blocks).
    /// `Ok(false)` if cancelled part-way; `acc` then holds every block merged before the stop.
    pub fn advance(&self, acc: &mut McAccumulator, until_block: u64, control: RunControl) -> Result<bool, McError> {
        if acc.fingerprint != self.fingerprint || acc.slots() != self.path.reported.len() {
            return Err(McError::CheckpointMismatch);
        }
        let until = until_block.min(self.total_blocks());
        let progress = Progressor::new(control, acc.runs_done, self.setup.runs, self.path.len());
        let (seed, dist, kernel, path) = (self.setup.seed, self.setup.distribution, self.kernel, &self.path);
        let simulate = |block: u64| {
            let runs = self.runs_in_block(block);
            match self.setup.sampler {
                Sampler::Fast => kernel::simulate_block(kernel, dist, path, seed, block, runs, &progress),
                Sampler::Reference => reference::simulate_block_reference(dist, path, seed, block, runs, &progress),
            }
        };
        let values = 5 * path.reported.len();
        let done =
            for_blocks_in_order(acc.blocks_done, until, control.blocks_per_task, values, &progress, simulate, |b| {
                acc.merge_next(&b);
                progress.runs_merged(acc.runs_done);
            });
        Ok(done)
    }

    /// Simulate blocks `first..last` (clamped to the job's blocks) without merging them, for a
    /// merge elsewhere with [`McAccumulator::merge_block`] in block order (how replicas share a
    /// job). `Ok(None)` if cancelled part-way.
    pub fn simulate_blocks(&self, first: u64, last: u64, control: RunControl) -> Option<Vec<BlockStats>> {
        let last = last.min(self.total_blocks());
        let first = first.min(last);
        let progress = Progressor::new(control, 0, self.setup.runs, self.path.len());
        let (seed, dist, kernel, path) = (self.setup.seed, self.setup.distribution, self.kernel, &self.path);
        let simulate = |block: u64| {
            let runs = self.runs_in_block(block);
            match self.setup.sampler {
                Sampler::Fast => kernel::simulate_block(kernel, dist, path, seed, block, runs, &progress),
                Sampler::Reference => reference::simulate_block_reference(dist, path, seed, block, runs, &progress),
            }
        };
        let mut blocks = Vec::with_capacity((last - first) as usize);
        let values = 5 * path.reported.len();
        for_blocks_in_order(first, last, control.blocks_per_task, values, &progress, simulate, |b| blocks.push(b))
            .then_some(blocks)
    }

    /// Run the whole job.
    pub fn run(&self, control: RunControl) -> McOutcome {
        self.resume(self.start(), control).expect("a fresh checkpoint matches its own job")
    }

    /// Continue a job from a checkpoint (possibly deserialised) to the end.
    pub fn resume(&self, mut acc: McAccumulator, control: RunControl) -> Result<McOutcome, McError> {
        if !self.advance(&mut acc, u64::MAX, control)? {
            return Ok(McOutcome::Cancelled(acc));
        }
        let progress = Progressor::new(control, acc.runs_done, self.setup.runs, self.path.len());
        progress.report(true);
        Ok(McOutcome::Finished(self.finish(&acc)))
    }

    /// The moments of a checkpoint (of all runs merged so far).
    pub fn finish(&self, acc: &McAccumulator) -> McResult {
        McResult {
            runs: acc.runs_done,
            steps: self.path.reported.clone(),
            moments: (0..acc.slots()).map(|s| acc.moments(s)).collect(),
            sample_steps: acc.runs_done * self.path.len() as u64,
        }
    }
}
