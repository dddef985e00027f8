//! The reference sampling path: plain `rand` / `rand_distr` draws and libm trigonometry.
//!
//! It answers "is the fast kernel right?" without sharing any of its numerics: a ChaCha-based
//! `StdRng` per run (seeded from the same (seed, block, lane) key scheme), `rand_distr::Normal`,
//! `rand::distr::Uniform`, Laplace by inverse CDF, `f64::sin_cos`. It walks the same steps and
//! records the same statistics through [`super::kernel::walk_block`], so only the sampling and
//! the trigonometry differ. It is also what [`super::MonteCarloEngine::evaluate_measured`] uses
//! to build measured inputs, one run at a time.

use rand::distr::{Distribution as _, Open01, Uniform};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::Normal;

use super::accumulate::BlockStats;
use super::kernel::{walk_block, LaneSimulator};
use super::rng::{block_key, splitmix64};
use super::{Progressor, SimPath, BLOCK_RUNS};
use crate::model::{Distribution, Step};

/// A unit-sd sampler of one noise family, built from `rand_distr`.
#[derive(Debug, Clone, Copy)]
pub(crate) enum ReferenceNoise {
    Gaussian(Normal<f64>),
    Uniform(Uniform<f64>),
    /// Scale b = 1/√2, by inverse CDF on an open-interval uniform.
    Laplace,
}

impl ReferenceNoise {
    pub fn new(dist: Distribution) -> Self {
        match dist {
            Distribution::Gaussian => Self::Gaussian(Normal::new(0.0, 1.0).expect("unit normal")),
            Distribution::Uniform => {
                let h = 3f64.sqrt();
                Self::Uniform(Uniform::new(-h, h).expect("non-empty range"))
            }
            Distribution::Laplace => Self::Laplace,
        }
    }

    #[inline]
    pub fn draw(&self, rng: &mut StdRng) -> f64 {
        match self {
            Self::Gaussian(n) => n.sample(rng),
            Self::Uniform(u) => u.sample(rng),
            Self::Laplace => {
                let u: f64 = Open01.sample(rng);
                let centred = u - 0.5;
                -centred.signum() * std::f64::consts::FRAC_1_SQRT_2 * (1.0 - 2.0 * centred.abs()).ln()
            }
        }
    }
}

/// The generator of run `lane` of block `block`.
pub(crate) fn run_rng(seed: u64, block: u64, lane: usize) -> StdRng {
    StdRng::seed_from_u64(splitmix64(block_key(seed, block) ^ lane as u64))
}

/// The noise of one run, drawn step by step: the measured step and the initial heading error.
pub(crate) struct RunNoise {
    rng: StdRng,
    noise: ReferenceNoise,
    /// The run's speed scale 1 + k and yaw-rate bias b (1 and 0 without systematic errors).
    scale: f64,
    bias: f64,
}

impl RunNoise {
    pub fn new(dist: Distribution, seed: u64, block: u64, lane: usize) -> Self {
        Self { rng: run_rng(seed, block, lane), noise: ReferenceNoise::new(dist), scale: 1.0, bias: 0.0 }
    }

    /// With the run's systematic draws, when the path has them.
    pub fn for_path(path: &SimPath, dist: Distribution, seed: u64, block: u64, lane: usize) -> Self {
        let mut run = Self::new(dist, seed, block, lane);
        if path.systematic {
            (run.scale, run.bias) = path.systematic_draw(seed, block, lane);
        }
        run
    }

    /// The initial heading error, always Gaussian (docs/math.md §2); drawn first.
    pub fn heading_error(&mut self, s0: f64) -> f64 {
        s0 * ReferenceNoise::new(Distribution::Gaussian).draw(&mut self.rng)
    }

    /// Step `i` of `path` as measured.
    #[inline]
    pub fn measured_step(&mut self, path: &SimPath, i: usize) -> Step {
        let zv = self.noise.draw(&mut self.rng);
        let zt = self.noise.draw(&mut self.rng);
        let zb = self.noise.draw(&mut self.rng);
        if path.systematic {
            let dt = path.dt(i);
            return Step {
                v: self.scale * path.v[i] + path.sigma_v[i] * zv,
                theta: path.theta[i] + path.sigma_theta[i] * zt + self.bias * dt,
                beta: path.beta[i] + path.sigma_beta[i] * zb,
                dt,
            };
        }
        Step {
            v: path.v[i] + path.sigma_v[i] * zv,
            theta: path.theta[i] + path.sigma_theta[i] * zt,
            beta: path.beta[i] + path.sigma_beta[i] * zb,
            dt: path.dt(i),
        }
    }
}

/// A block of runs advanced in lock-step with the reference sampler.
struct ReferenceBlock {
    runs: Vec<RunNoise>,
    psi: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
}

impl LaneSimulator for ReferenceBlock {
    fn step(&mut self, path: &SimPath, i: usize) {
        for (l, run) in self.runs.iter_mut().enumerate() {
            let m = run.measured_step(path, i);
            self.psi[l] += m.theta;
            let (s, c) = (self.psi[l] + m.beta).sin_cos();
            self.x[l] += m.v * c;
            self.y[l] += m.v * s;
        }
    }

    fn positions(&self) -> (&[f64], &[f64]) {
        (&self.x, &self.y)
    }

    fn headings(&self) -> &[f64] {
        &self.psi
    }
}

/// Simulate the first `runs` lanes of block `block` with the reference sampler.
pub(crate) fn simulate_block_reference(
    dist: Distribution,
    path: &SimPath,
    seed: u64,
    block: u64,
    runs: usize,
    progress: &Progressor,
) -> Option<BlockStats> {
    debug_assert!(runs <= BLOCK_RUNS);
    let mut lanes: Vec<RunNoise> = (0..runs).map(|l| RunNoise::for_path(path, dist, seed, block, l)).collect();
    let psi = lanes.iter_mut().map(|r| path.psi0 + r.heading_error(path.s0)).collect();
    let mut sim = ReferenceBlock { runs: lanes, psi, x: vec![0.0; runs], y: vec![0.0; runs] };
    walk_block(&mut sim, path, Some(&path.truth_libm), runs, progress)
}

/// `count` unit-sd noises from the reference sampler (for the sampler tests).
#[cfg(test)]
pub(crate) fn reference_unit_samples(dist: Distribution, seed: u64, count: usize) -> Vec<f64> {
    let mut rng = run_rng(seed, 0, 0);
    let noise = ReferenceNoise::new(dist);
    (0..count).map(|_| noise.draw(&mut rng)).collect()
}
