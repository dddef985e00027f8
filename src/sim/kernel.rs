//! The hot loop: one block of runs in lock-step, struct-of-arrays, vectorisable (spec §1, §6).
//!
//! A [`RunBlock`] holds, for each of its [`BLOCK_RUNS`] lanes (runs), the measured heading and
//! dead-reckoned position. Per step it draws the three noises of every lane, then advances every
//! lane: `psi += theta + σθ·z`, course `psi + beta + σβ·z`, `x += (v + σv·z)·cos`, `y += …·sin`.
//! Each of those is a loop over lanes with no branches and no calls (see [`super::math`]), which
//! the compiler vectorises. The whole block walk is compiled twice — portable x86-64 (SSE2) and
//! AVX2+FMA — and chosen at run time; both compute the same bits (no `mul_add` anywhere).
//!
//! Noise is drawn for every step even where a sigma is 0 (then `0·z` adds exactly nothing), so
//! every lane's random stream is consumed identically whatever the sigmas are.
//!
//! Samplers, all unit sd and fed by three 64-bit words per lane and step:
//! * Gaussian: Box–Muller. Words a, b give (z_v, z_theta); word c of lane l and of lane
//!   l + BLOCK_RUNS/2 give z_beta of both lanes. Radii are `sqrt(−2 ln u)` with u in (0, 1] on a
//!   2⁻⁵² grid, so the tail is cut at 8.5 sd (probability 1e-17).
//! * Uniform: `√3 (2u − 1)`, u in [0, 1).
//! * Laplace (scale 1/√2): `±ln(u)/√2`, sign from bit 11 of the same word (bits 12–63 give u).

use super::accumulate::BlockStats;
use super::math::{ln, sin_cos};
use super::rng::{unit_closed_open, unit_open_closed, LaneRng};
use super::{Progressor, SimPath, TrueTrack, BLOCK_RUNS};
use crate::model::Distribution;

/// Steps between progress reports and cancellation checks inside a block.
pub(crate) const SEGMENT_STEPS: usize = 512;
const HALF: usize = BLOCK_RUNS / 2;
const TWO_PI: f64 = std::f64::consts::TAU;
const SQRT_3: f64 = 1.732_050_807_568_877_2;
const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;

type Lanes<T> = [T; BLOCK_RUNS];

/// Which compiled copy of the kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelPath {
    /// Baseline x86-64 (or whatever the target is): runs anywhere.
    Portable,
    /// `#[target_feature(enable = "avx2,fma")]`, only when the CPU has both.
    Avx2Fma,
}

impl KernelPath {
    /// The fastest copy this CPU can run.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Self::Avx2Fma;
        }
        Self::Portable
    }
}

/// A noise family as a map from three random words per lane to three unit-sd noises per lane.
pub(crate) trait NoiseFamily {
    fn unit_noise(
        a: &Lanes<u64>,
        b: &Lanes<u64>,
        c: &Lanes<u64>,
        zv: &mut Lanes<f64>,
        zt: &mut Lanes<f64>,
        zb: &mut Lanes<f64>,
    );
}

pub(crate) struct GaussianNoise;
pub(crate) struct UniformNoise;
pub(crate) struct LaplaceNoise;

/// Two independent N(0, 1) from two words.
#[inline(always)]
fn box_muller(radius_word: u64, angle_word: u64) -> (f64, f64) {
    let r = (-2.0 * ln(unit_open_closed(radius_word))).sqrt();
    let (s, c) = sin_cos(TWO_PI * unit_closed_open(angle_word));
    (r * c, r * s)
}

impl NoiseFamily for GaussianNoise {
    #[inline(always)]
    fn unit_noise(
        a: &Lanes<u64>,
        b: &Lanes<u64>,
        c: &Lanes<u64>,
        zv: &mut Lanes<f64>,
        zt: &mut Lanes<f64>,
        zb: &mut Lanes<f64>,
    ) {
        for l in 0..BLOCK_RUNS {
            (zv[l], zt[l]) = box_muller(a[l], b[l]);
        }
        let (lo, hi) = zb.split_at_mut(HALF);
        for l in 0..HALF {
            (lo[l], hi[l]) = box_muller(c[l], c[l + HALF]);
        }
    }
}

#[inline(always)]
fn uniform(word: u64) -> f64 {
    SQRT_3 * (2.0 * unit_closed_open(word) - 1.0)
}

impl NoiseFamily for UniformNoise {
    #[inline(always)]
    fn unit_noise(
        a: &Lanes<u64>,
        b: &Lanes<u64>,
        c: &Lanes<u64>,
        zv: &mut Lanes<f64>,
        zt: &mut Lanes<f64>,
        zb: &mut Lanes<f64>,
    ) {
        for l in 0..BLOCK_RUNS {
            zv[l] = uniform(a[l]);
            zt[l] = uniform(b[l]);
            zb[l] = uniform(c[l]);
        }
    }
}

#[inline(always)]
fn laplace(word: u64) -> f64 {
    let magnitude = -FRAC_1_SQRT_2 * ln(unit_open_closed(word));
    f64::from_bits(magnitude.to_bits() ^ ((word & (1 << 11)) << 52))
}

impl NoiseFamily for LaplaceNoise {
    #[inline(always)]
    fn unit_noise(
        a: &Lanes<u64>,
        b: &Lanes<u64>,
        c: &Lanes<u64>,
        zv: &mut Lanes<f64>,
        zt: &mut Lanes<f64>,
        zb: &mut Lanes<f64>,
    ) {
        for l in 0..BLOCK_RUNS {
            zv[l] = laplace(a[l]);
            zt[l] = laplace(b[l]);
            zb[l] = laplace(c[l]);
        }
    }
}

/// What a block walker must provide: advance all lanes by one step, expose their positions.
pub(crate) trait LaneSimulator {
    fn step(&mut self, path: &SimPath, i: usize);
    fn positions(&self) -> (&[f64], &[f64]);
}

/// Walk a block through every step: record the reported steps, report progress and check for
/// cancellation every [`SEGMENT_STEPS`]. `None` when cancelled. Shared by the fast kernel and
/// the reference sampler.
#[inline(always)]
pub(crate) fn walk_block<S: LaneSimulator>(
    sim: &mut S,
    path: &SimPath,
    truth: &TrueTrack,
    runs: usize,
    progress: &Progressor,
) -> Option<BlockStats> {
    let mut stats = BlockStats::new(runs, path.reported.len());
    let mut slot = 0;
    let n = path.len();
    let mut start = 0;
    while start < n {
        let end = n.min(start + SEGMENT_STEPS);
        for i in start..end {
            sim.step(path, i);
            if path.reported.get(slot) == Some(&(i + 1)) {
                let (x, y) = sim.positions();
                stats.record(slot, x, y, truth.x[slot], truth.y[slot]);
                slot += 1;
            }
        }
        progress.segment_done((runs * (end - start)) as u64);
        if progress.cancelled() {
            return None;
        }
        start = end;
    }
    Some(stats)
}

/// The lock-step state of one block of runs, with its scratch buffers.
pub(crate) struct RunBlock<D> {
    rng: Box<LaneRng>,
    psi: Lanes<f64>,
    x: Lanes<f64>,
    y: Lanes<f64>,
    words: [Lanes<u64>; 3],
    z: [Lanes<f64>; 3],
    family: std::marker::PhantomData<D>,
}

impl<D: NoiseFamily> RunBlock<D> {
    /// Block `block` at the start: every lane at the origin with heading psi0 + s0·N(0, 1).
    #[inline(always)]
    fn start(path: &SimPath, seed: u64, block: u64) -> Box<Self> {
        let mut b = Box::new(Self {
            rng: LaneRng::for_block(seed, block),
            psi: [0.0; BLOCK_RUNS],
            x: [0.0; BLOCK_RUNS],
            y: [0.0; BLOCK_RUNS],
            words: [[0; BLOCK_RUNS]; 3],
            z: [[0.0; BLOCK_RUNS]; 3],
            family: std::marker::PhantomData,
        });
        let [wa, wb, wc] = &mut b.words;
        b.rng.fill3(wa, wb, wc);
        for l in 0..BLOCK_RUNS {
            b.psi[l] = path.psi0 + path.s0 * box_muller(wa[l], wb[l]).0;
        }
        b
    }

    /// One block's unit-sd noises for the next step (exposed for the sampler tests).
    #[inline(always)]
    fn draw(&mut self) {
        let [wa, wb, wc] = &mut self.words;
        self.rng.fill3(wa, wb, wc);
        let [zv, zt, zb] = &mut self.z;
        D::unit_noise(wa, wb, wc, zv, zt, zb);
    }
}

impl<D: NoiseFamily> LaneSimulator for RunBlock<D> {
    #[inline(always)]
    fn step(&mut self, path: &SimPath, i: usize) {
        self.draw();
        let (v, theta, beta) = (path.v[i], path.theta[i], path.beta[i]);
        let (sv, st, sb) = (path.sigma_v[i], path.sigma_theta[i], path.sigma_beta[i]);
        let [zv, zt, zb] = &self.z;
        for l in 0..BLOCK_RUNS {
            let psi = self.psi[l] + (theta + st * zt[l]);
            self.psi[l] = psi;
            let (s, c) = sin_cos(psi + (beta + sb * zb[l]));
            let vm = v + sv * zv[l];
            self.x[l] += vm * c;
            self.y[l] += vm * s;
        }
    }

    #[inline(always)]
    fn positions(&self) -> (&[f64], &[f64]) {
        (&self.x, &self.y)
    }
}

#[inline(always)]
fn simulate_generic<D: NoiseFamily>(
    path: &SimPath,
    seed: u64,
    block: u64,
    runs: usize,
    progress: &Progressor,
) -> Option<BlockStats> {
    let mut b = RunBlock::<D>::start(path, seed, block);
    walk_block(&mut *b, path, &path.truth_fast, runs, progress)
}

fn simulate_portable<D: NoiseFamily>(
    path: &SimPath,
    seed: u64,
    block: u64,
    runs: usize,
    progress: &Progressor,
) -> Option<BlockStats> {
    simulate_generic::<D>(path, seed, block, runs, progress)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn simulate_avx2<D: NoiseFamily>(
    path: &SimPath,
    seed: u64,
    block: u64,
    runs: usize,
    progress: &Progressor,
) -> Option<BlockStats> {
    simulate_generic::<D>(path, seed, block, runs, progress)
}

/// Simulate the first `runs` lanes of block `block` with the fast samplers.
pub(crate) fn simulate_block(
    kernel: KernelPath,
    dist: Distribution,
    path: &SimPath,
    seed: u64,
    block: u64,
    runs: usize,
    progress: &Progressor,
) -> Option<BlockStats> {
    fn by_path<D: NoiseFamily>(
        kernel: KernelPath,
        path: &SimPath,
        seed: u64,
        block: u64,
        runs: usize,
        progress: &Progressor,
    ) -> Option<BlockStats> {
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `KernelPath::Avx2Fma` is only chosen by `detect` (or `set_kernel`, which
            // checks `detect`) after `is_x86_feature_detected!` confirmed AVX2 and FMA.
            KernelPath::Avx2Fma => unsafe { simulate_avx2::<D>(path, seed, block, runs, progress) },
            _ => simulate_portable::<D>(path, seed, block, runs, progress),
        }
    }
    match dist {
        Distribution::Gaussian => by_path::<GaussianNoise>(kernel, path, seed, block, runs, progress),
        Distribution::Uniform => by_path::<UniformNoise>(kernel, path, seed, block, runs, progress),
        Distribution::Laplace => by_path::<LaplaceNoise>(kernel, path, seed, block, runs, progress),
    }
}

/// `count` unit-sd noises of family `dist` from the fast sampler, in draw order (for tests).
#[cfg(test)]
pub(crate) fn fast_unit_samples(dist: Distribution, seed: u64, count: usize) -> Vec<f64> {
    fn collect<D: NoiseFamily>(seed: u64, count: usize) -> Vec<f64> {
        let path = SimPath::for_sampler_tests();
        let mut b = RunBlock::<D>::start(&path, seed, 0);
        let mut out = Vec::with_capacity(count + 3 * BLOCK_RUNS);
        while out.len() < count {
            b.draw();
            b.z.iter().for_each(|z| out.extend_from_slice(z));
        }
        out.truncate(count);
        out
    }
    match dist {
        Distribution::Gaussian => collect::<GaussianNoise>(seed, count),
        Distribution::Uniform => collect::<UniformNoise>(seed, count),
        Distribution::Laplace => collect::<LaplaceNoise>(seed, count),
    }
}
