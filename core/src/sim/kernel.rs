//! The hot loop: one block of runs in lock-step, struct-of-arrays, vectorisable (docs/math.md §1, §6).
//!
//! A [`RunBlock`] holds, for each of its [`BLOCK_RUNS`] lanes (runs), the heading error and the
//! position error (dead-reckoned minus true) accumulated so far. Per step it draws the three
//! noises of every lane in **f32** (8 lanes per AVX2 register), then advances every lane in
//! **f64**: heading error `eψ += σθ·zθ`, course error `e = eψ + σβ·zβ`, and with the true
//! course's `(cos φ, sin φ)` (the same for all runs, precomputed once per step in `SimPath`)
//!
//! ```text
//! e_x += σv·zv·cos φ + (v + σv·zv)·(cos φ·(cos e − 1) − sin φ·sin e)      (likewise e_y)
//! ```
//!
//! which is `(v + σv zv) cos(φ + e) − v cos φ` without ever forming the large positions: no
//! cancellation, and only the small angle `e` needs a sine and cosine. While every lane has
//! |e| ≤ [`SMALL_ANGLE`] (the common case) that is a bare polynomial; otherwise the step takes
//! the path with range reduction, which gives the same bits for the small lanes. Each of those
//! is a loop over lanes with no branches and no calls (see [`crate::math`]), which the compiler
//! vectorises. The whole block walk is compiled twice — portable x86-64 (SSE2) and AVX2+FMA —
//! and chosen at run time; both compute the same bits (no `mul_add` anywhere, and the f32 noise
//! uses only IEEE-exact operations: +, ×, sqrt and int↔float conversions).
//!
//! f32 noise is plenty for the statistics: 2²³-level resolution of each unit noise, far below
//! anything 10⁶ runs can resolve; the tests compare the samplers' moments and CDFs with
//! `rand_distr`'s. Noise is drawn for every step even where a sigma is 0 (then `0·z` adds
//! exactly nothing), so every lane's random stream is consumed identically whatever the sigmas.
//!
//! Samplers, all unit sd and fed by three 32-bit xoshiro128+ words per lane and step (only bits
//! 8–31 are used):
//! * Gaussian: Box–Muller. Words a, b give (z_v, z_theta); word c of lane l and of lane
//!   l + BLOCK_RUNS/2 give z_beta of both lanes. Radii are `sqrt(−2 ln u)` with u in (0, 1) on a
//!   2⁻²³ grid (midpoints), so the tail is cut at 5.8 sd (probability 3e-8).
//! * Uniform: `√3 u`, u in (−1, 1) on a 2⁻²³ grid (midpoints, symmetric).
//! * Laplace (scale 1/√2): `±ln(u)/√2`, u from bits 9–31, sign from bit 8.

use super::accumulate::BlockStats;
use super::rng::LaneRng;
use super::{Progressor, SimPath, TrueTrack, BLOCK_RUNS};
use crate::math::{ln_f32, sin_cos_turn_f32, sin_cosm1, sin_cosm1_small, SMALL_ANGLE};
use crate::model::Distribution;

/// Steps between progress reports and cancellation checks inside a block.
pub(crate) const SEGMENT_STEPS: usize = 512;
const HALF: usize = BLOCK_RUNS / 2;
const SQRT_3: f32 = 1.732_050_8;
const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
const TWO_POW_M23: f32 = 1.0 / (1u32 << 23) as f32;
const ABS_MASK: u64 = !(1 << 63);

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
        a: &Lanes<u32>,
        b: &Lanes<u32>,
        c: &Lanes<u32>,
        zv: &mut Lanes<f32>,
        zt: &mut Lanes<f32>,
        zb: &mut Lanes<f32>,
    );
}

pub(crate) struct GaussianNoise;
pub(crate) struct UniformNoise;
pub(crate) struct LaplaceNoise;

/// A word to a uniform in (0, 1): bits 9–31 as k, (k + ½)·2⁻²³ (exact in f32).
#[inline(always)]
fn unit_open(word: u32) -> f32 {
    ((word >> 9) as i32 as f32 + 0.5) * TWO_POW_M23
}

/// A word to a uniform in (−1, 1), symmetric about 0: bits 8–31 as k, (k − 2²³ + ½)·2⁻²³.
#[inline(always)]
fn unit_symmetric(word: u32) -> f32 {
    (((word >> 8) as i32 - (1 << 23)) as f32 + 0.5) * TWO_POW_M23
}

/// Two independent N(0, 1) from two words.
#[inline(always)]
fn box_muller(radius_word: u32, angle_word: u32) -> (f32, f32) {
    let r = (-2.0 * ln_f32(unit_open(radius_word))).sqrt();
    let (s, c) = sin_cos_turn_f32(angle_word);
    (r * c, r * s)
}

impl NoiseFamily for GaussianNoise {
    #[inline(always)]
    fn unit_noise(
        a: &Lanes<u32>,
        b: &Lanes<u32>,
        c: &Lanes<u32>,
        zv: &mut Lanes<f32>,
        zt: &mut Lanes<f32>,
        zb: &mut Lanes<f32>,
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

/// The unit noises of a family that turns each random word into one draw on its own.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn one_draw_per_word(
    a: &Lanes<u32>,
    b: &Lanes<u32>,
    c: &Lanes<u32>,
    zv: &mut Lanes<f32>,
    zt: &mut Lanes<f32>,
    zb: &mut Lanes<f32>,
    draw: impl Fn(u32) -> f32,
) {
    for l in 0..BLOCK_RUNS {
        zv[l] = draw(a[l]);
        zt[l] = draw(b[l]);
        zb[l] = draw(c[l]);
    }
}

#[inline(always)]
fn uniform(word: u32) -> f32 {
    SQRT_3 * unit_symmetric(word)
}

impl NoiseFamily for UniformNoise {
    #[inline(always)]
    fn unit_noise(
        a: &Lanes<u32>,
        b: &Lanes<u32>,
        c: &Lanes<u32>,
        zv: &mut Lanes<f32>,
        zt: &mut Lanes<f32>,
        zb: &mut Lanes<f32>,
    ) {
        one_draw_per_word(a, b, c, zv, zt, zb, uniform);
    }
}

#[inline(always)]
fn laplace(word: u32) -> f32 {
    let magnitude = -FRAC_1_SQRT_2 * ln_f32(unit_open(word));
    f32::from_bits(magnitude.to_bits() ^ ((word & (1 << 8)) << 23))
}

impl NoiseFamily for LaplaceNoise {
    #[inline(always)]
    fn unit_noise(
        a: &Lanes<u32>,
        b: &Lanes<u32>,
        c: &Lanes<u32>,
        zv: &mut Lanes<f32>,
        zt: &mut Lanes<f32>,
        zb: &mut Lanes<f32>,
    ) {
        one_draw_per_word(a, b, c, zv, zt, zb, laplace);
    }
}

/// What a block walker must provide: advance all lanes by one step, expose their positions and
/// headings (or, for the fast kernel, their errors).
pub(crate) trait LaneSimulator {
    fn step(&mut self, path: &SimPath, i: usize);
    fn positions(&self) -> (&[f64], &[f64]);
    fn headings(&self) -> &[f64];
}

/// Walk a block through every step: record the reported steps, report progress and check for
/// cancellation every [`SEGMENT_STEPS`]. `None` when cancelled. Shared by the fast kernel and
/// the reference sampler.
#[inline(always)]
pub(crate) fn walk_block<S: LaneSimulator>(
    sim: &mut S,
    path: &SimPath,
    truth: Option<&TrueTrack>,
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
                let truth = truth.map_or([0.0; 3], |t| [t.x[slot], t.y[slot], t.heading[slot]]);
                stats.record(slot, x, y, sim.headings(), truth);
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
    /// Heading error of every lane.
    psi_err: Lanes<f64>,
    /// Course error of the current step.
    course_err: Lanes<f64>,
    /// Position error (dead-reckoned minus true).
    ex: Lanes<f64>,
    ey: Lanes<f64>,
    words: [Lanes<u32>; 3],
    z: [Lanes<f32>; 3],
    /// Per-run speed scale 1 + k and yaw-rate bias b (only read when the path is systematic).
    scale: Lanes<f64>,
    bias: Lanes<f64>,
    family: std::marker::PhantomData<D>,
}

impl<D: NoiseFamily> RunBlock<D> {
    /// Block `block` at the start: every lane at the origin with heading error s0·N(0, 1).
    #[inline(always)]
    fn start(path: &SimPath, seed: u64, block: u64) -> Box<Self> {
        let mut b = Box::new(Self {
            rng: LaneRng::for_block(seed, block),
            psi_err: [0.0; BLOCK_RUNS],
            course_err: [0.0; BLOCK_RUNS],
            ex: [0.0; BLOCK_RUNS],
            ey: [0.0; BLOCK_RUNS],
            words: [[0; BLOCK_RUNS]; 3],
            z: [[0.0; BLOCK_RUNS]; 3],
            scale: [1.0; BLOCK_RUNS],
            bias: [0.0; BLOCK_RUNS],
            family: std::marker::PhantomData,
        });
        if path.systematic {
            for l in 0..BLOCK_RUNS {
                (b.scale[l], b.bias[l]) = path.systematic_draw(seed, block, l);
            }
        }
        let [wa, wb, wc] = &mut b.words;
        b.rng.fill3(wa, wb, wc);
        for l in 0..BLOCK_RUNS {
            b.psi_err[l] = path.s0 * f64::from(box_muller(wa[l], wb[l]).0);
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

    /// Add step `i`'s position errors, given `(sin e, cos e − 1)` of the course errors.
    // Lane loops index fixed-size arrays with a compile-time trip count: no bounds checks.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    fn advance(&mut self, path: &SimPath, i: usize, trig: impl Fn(f64) -> (f64, f64)) {
        let (v, sv) = (path.v[i], path.sigma_v[i]);
        let (cphi, sphi) = (path.cos_course[i], path.sin_course[i]);
        let zv = &self.z[0];
        for l in 0..BLOCK_RUNS {
            let (se, cm1) = trig(self.course_err[l]);
            let dv = sv * f64::from(zv[l]);
            let vm = v + dv;
            self.ex[l] += dv * cphi + vm * (cphi * cm1 - sphi * se);
            self.ey[l] += dv * sphi + vm * (sphi * cm1 + cphi * se);
        }
    }
}

impl<D: NoiseFamily> RunBlock<D> {
    /// Step `i` with the run's systematic errors: the heading error also gains b·dt, and the
    /// measured distance is (1 + k)·v + σv·zv, so the error's own-course part is k·v + σv·zv.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    fn step_systematic(&mut self, path: &SimPath, i: usize) {
        let (st, sb, dt) = (path.sigma_theta[i], path.sigma_beta[i], path.dt(i));
        let (zt, zb) = (&self.z[1], &self.z[2]);
        for l in 0..BLOCK_RUNS {
            let psi = self.psi_err[l] + st * f64::from(zt[l]) + self.bias[l] * dt;
            self.psi_err[l] = psi;
            self.course_err[l] = psi + sb * f64::from(zb[l]);
        }
        let (v, sv) = (path.v[i], path.sigma_v[i]);
        let (cphi, sphi) = (path.cos_course[i], path.sin_course[i]);
        let zv = &self.z[0];
        for l in 0..BLOCK_RUNS {
            let (se, cm1) = sin_cosm1(self.course_err[l]);
            let dv = (self.scale[l] - 1.0) * v + sv * f64::from(zv[l]);
            let vm = v + dv;
            self.ex[l] += dv * cphi + vm * (cphi * cm1 - sphi * se);
            self.ey[l] += dv * sphi + vm * (sphi * cm1 + cphi * se);
        }
    }
}

impl<D: NoiseFamily> LaneSimulator for RunBlock<D> {
    #[inline(always)]
    fn step(&mut self, path: &SimPath, i: usize) {
        self.draw();
        if path.systematic {
            self.step_systematic(path, i);
            return;
        }
        let (st, sb) = (path.sigma_theta[i], path.sigma_beta[i]);
        let (zt, zb) = (&self.z[1], &self.z[2]);
        // The sign bit of `limit − |e|` (as integers) is set iff |e| > limit.
        let limit = SMALL_ANGLE.to_bits();
        let mut over = 0u64;
        for l in 0..BLOCK_RUNS {
            let psi = self.psi_err[l] + st * f64::from(zt[l]);
            self.psi_err[l] = psi;
            let e = psi + sb * f64::from(zb[l]);
            self.course_err[l] = e;
            over |= limit.wrapping_sub(e.to_bits() & ABS_MASK);
        }
        if over >> 63 == 0 {
            self.advance(path, i, sin_cosm1_small);
        } else {
            self.advance(path, i, sin_cosm1);
        }
    }

    #[inline(always)]
    fn positions(&self) -> (&[f64], &[f64]) {
        (&self.ex, &self.ey)
    }

    #[inline(always)]
    fn headings(&self) -> &[f64] {
        &self.psi_err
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
    walk_block(&mut *b, path, None, runs, progress)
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
            b.z.iter().for_each(|z| out.extend(z.iter().map(|&x| f64::from(x))));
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_conversions_stay_in_range_and_are_symmetric() {
        for w in [0u32, 1, 255, 256, 511, 512, u32::MAX, u32::MAX - 255, 1 << 31, (1 << 31) - 1] {
            let a = unit_open(w);
            let b = unit_symmetric(w);
            assert!(a > 0.0 && a < 1.0, "{w}: {a}");
            assert!(b > -1.0 && b < 1.0, "{w}: {b}");
            assert_eq!(unit_symmetric(w), -unit_symmetric(!w), "{w}");
        }
        assert!(box_muller(0, 0).0.is_finite());
    }
}
