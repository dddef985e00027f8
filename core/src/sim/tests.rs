//! Engine tests: determinism, checkpoints, agreement with the exact model (docs/math.md §2, §6),
//! sampler distributions, cancellation and progress. Fixed seeds; tolerances from standard errors.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::kernel::fast_unit_samples;
use super::reference::reference_unit_samples;
use super::*;
use crate::formats::StepSigmas;
use crate::model::{ExactPropagator, InputKind, ModelConfig, ModelKind, MomentModel, Origin};

const NOISE: StepNoise = StepNoise { sigma_v: 0.05, sigma_theta: 0.01, sigma_beta: 0.02 };
const PSI0: f64 = 0.3;
const S0: f64 = 0.02;

/// A curvy 300-step path; sigma_theta varies per step (heteroscedastic override).
fn curvy_path(steps: usize) -> Trajectory {
    let f = |i: usize| i as f64;
    Trajectory {
        v: (0..steps).map(|i| 1.0 + 0.5 * (f(i) / 17.0).sin()).collect(),
        theta: (0..steps).map(|i| 0.03 * (f(i) / 23.0).sin()).collect(),
        beta: (0..steps).map(|i| 0.02 * (f(i) / 11.0).cos()).collect(),
        sigmas: StepSigmas {
            sigma_theta: Some((0..steps).map(|i| 0.01 * (1.0 + 0.5 * (f(i) / 40.0).sin())).collect()),
            ..Default::default()
        },
        ..Default::default()
    }
}

fn setup(dist: Distribution, runs: u64, seed: u64) -> McSetup {
    McSetup {
        distribution: dist,
        runs,
        seed,
        report_every: 10,
        initial_heading: Some(PSI0),
        initial_heading_sd: S0,
        sampler: Sampler::Fast,
    }
}

fn finished(outcome: McOutcome) -> McResult {
    match outcome {
        McOutcome::Finished(r) => r,
        McOutcome::Cancelled(_) => panic!("unexpectedly cancelled"),
    }
}

/// The position moments' bits, as before the heading terms existed (the golden digest's input).
fn position_bits(r: &McResult) -> Vec<u64> {
    r.moments.iter().flat_map(|m| m.to_array()).map(f64::to_bits).collect()
}

fn bits(r: &McResult) -> Vec<u64> {
    // The heading terms too: they must be as deterministic as the position's.
    r.moments
        .iter()
        .flat_map(|m| [m.mean_x, m.mean_y, m.var_x, m.var_y, m.cov_xy.unwrap()].into_iter().chain(m.heading().unwrap()))
        .map(f64::to_bits)
        .collect()
}

fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool").install(f)
}

fn exact_moments(traj: &Trajectory, dist: Distribution, steps: &[usize]) -> Vec<Moments> {
    exact_moments_with(traj, &NOISE, dist, steps)
}

fn exact_moments_with(traj: &Trajectory, noise: &StepNoise, dist: Distribution, steps: &[usize]) -> Vec<Moments> {
    let origin = Origin { heading: PSI0, heading_sd: S0, ..Default::default() };
    let config = ModelConfig { distribution: dist, input: InputKind::Reference, origin, ..Default::default() };
    let mut model = ExactPropagator::new(&config);
    let mut out = Vec::new();
    for i in 0..traj.len() {
        model.push(&traj.step(i), &traj.noise(i, noise));
        if steps.contains(&(i + 1)) {
            out.push(model.moments());
        }
    }
    out
}

#[test]
fn same_seed_same_bits_for_any_threads_chunking_and_kernel() {
    let traj = curvy_path(120);
    // 5 full blocks and a partial one.
    let engine = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 5 * 256 + 77, 11)).unwrap();
    let base = bits(&finished(with_threads(1, || engine.run(RunControl::default()))));
    for threads in [1, 2] {
        for blocks_per_task in [1, 3] {
            let control = RunControl { blocks_per_task, ..Default::default() };
            let r = finished(with_threads(threads, || engine.run(control)));
            assert_eq!(bits(&r), base, "threads {threads}, blocks/task {blocks_per_task}");
        }
    }
    let mut portable = engine.clone();
    portable.set_kernel(KernelPath::Portable);
    assert_eq!(bits(&finished(with_threads(2, || portable.run(RunControl::default())))), base, "portable kernel");
    let other_seed = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 5 * 256 + 77, 12)).unwrap();
    assert_ne!(bits(&finished(other_seed.run(RunControl::default()))), base);
}

#[test]
fn resume_from_a_json_checkpoint_is_bit_identical() {
    let traj = curvy_path(80);
    for sampler in [Sampler::Fast, Sampler::Reference] {
        let engine =
            MonteCarloEngine::new(&traj, &NOISE, McSetup { sampler, ..setup(Distribution::Laplace, 1000, 5) }).unwrap();
        let whole = bits(&finished(engine.run(RunControl::default())));
        let mut acc = engine.start();
        assert!(engine.advance(&mut acc, 2, RunControl::default()).unwrap());
        assert_eq!((acc.blocks_done, acc.runs_done), (2, 512));
        let json = serde_json::to_string(&acc).unwrap();
        let restored: McAccumulator = serde_json::from_str(&json).unwrap();
        assert_eq!(restored, acc);
        let resumed = finished(with_threads(2, || engine.resume(restored, RunControl::default())).unwrap());
        assert_eq!(bits(&resumed), whole, "{sampler:?}");
        assert_eq!(resumed.runs, 1000);
    }
    // A checkpoint of another job is refused.
    let a = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 1000, 5)).unwrap();
    let b = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 1000, 6)).unwrap();
    assert_eq!(b.resume(a.start(), RunControl::default()), Err(McError::CheckpointMismatch));
}

#[test]
fn blocks_simulated_apart_and_merged_in_order_give_the_same_bits() {
    // How replicas share a job: uneven ranges of blocks, simulated separately (in any order),
    // carried as JSON, then merged in block order, give the single-process result.
    let traj = curvy_path(80);
    let engine = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 2000, 9)).unwrap();
    let whole = bits(&finished(engine.run(RunControl::default())));
    let ranges = [(5, 8), (0, 1), (1, 5)];
    let mut pieces: Vec<(u64, String)> = ranges
        .iter()
        .map(|&(a, b)| {
            let blocks = engine.simulate_blocks(a, b, RunControl::default()).unwrap();
            assert_eq!(blocks.len() as u64, b - a);
            (a, serde_json::to_string(&blocks).unwrap())
        })
        .collect();
    pieces.sort();
    let mut acc = engine.start();
    for (_, json) in &pieces {
        for block in serde_json::from_str::<Vec<BlockStats>>(json).unwrap() {
            acc.merge_block(&block).unwrap();
        }
    }
    assert_eq!((acc.blocks_done, acc.runs_done), (8, 2000));
    assert_eq!(bits(&engine.finish(&acc)), whole);
    // A block of another shape is refused, and a cancelled range gives nothing.
    let other = MonteCarloEngine::new(&curvy_path(40), &NOISE, setup(Distribution::Gaussian, 2000, 9)).unwrap();
    let foreign = other.simulate_blocks(0, 1, RunControl::default()).unwrap();
    assert_eq!(acc.merge_block(&foreign[0]), Err(McError::CheckpointMismatch));
    let stop = AtomicBool::new(true);
    assert!(engine.simulate_blocks(0, 8, RunControl { cancel: Some(&stop), ..RunControl::default() }).is_none());
}

/// Monte Carlo against the exact moments, every reported step.
///
/// Means: within 4 standard errors sqrt(var/R). Variances: within 5 standard errors, taking the
/// sd of a sample variance as sqrt(2/R)·var — the Gaussian value. The position error is a sum of
/// hundreds of independent per-step contributions, so it is close to Gaussian even for uniform
/// or Laplace step noise (at the first reported step, ten summed Laplace terms have excess
/// kurtosis 0.3, which widens that sd by only 7 %). Covariance: sd sqrt((var_x var_y + cov²)/R).
fn check_against_exact(dist: Distribution, sampler: Sampler, runs: u64, seed: u64) {
    check_against_exact_with(&NOISE, dist, sampler, runs, seed);
}

fn check_against_exact_with(noise: &StepNoise, dist: Distribution, sampler: Sampler, runs: u64, seed: u64) {
    let traj = curvy_path(300);
    let engine = MonteCarloEngine::new(&traj, noise, McSetup { sampler, ..setup(dist, runs, seed) }).unwrap();
    let mc = finished(engine.run(RunControl::default()));
    let exact = exact_moments_with(&traj, noise, dist, &mc.steps);
    assert_eq!(mc.steps.len(), 30);
    let r = runs as f64;
    for ((step, m), e) in mc.steps.iter().zip(&mc.moments).zip(&exact) {
        let ctx = format!("{dist:?} {sampler:?} step {step}");
        for (got, want, var) in [(m.mean_x, e.mean_x, e.var_x), (m.mean_y, e.mean_y, e.var_y)] {
            let se = (var / r).sqrt();
            assert!((got - want).abs() < 4.0 * se, "{ctx}: mean {got} vs {want} (se {se:e})");
        }
        for (got, want) in [(m.var_x, e.var_x), (m.var_y, e.var_y)] {
            let se = (2.0 / r).sqrt() * want;
            assert!((got - want).abs() < 5.0 * se, "{ctx}: var {got} vs {want} (se {se:e})");
        }
        let (got, want) = (m.cov_xy.unwrap(), e.cov_xy.unwrap());
        let se = ((e.var_x * e.var_y + want * want) / r).sqrt();
        assert!((got - want).abs() < 5.0 * se, "{ctx}: cov {got} vs {want} (se {se:e})");
        // The heading terms, their standard errors from the simulation's own estimates: the
        // heading error is a plain sum of the noises, close to Gaussian after ten steps.
        let (h, eh) = (m.heading().unwrap(), e.heading().unwrap());
        let ses = [
            (h[1] / r).sqrt(),
            (2.0 / r).sqrt() * h[1],
            ((m.var_x * h[1] + h[2] * h[2]) / r).sqrt(),
            ((m.var_y * h[1] + h[3] * h[3]) / r).sqrt(),
        ];
        for (i, name) in ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"].into_iter().enumerate() {
            let (got, want, se) = (h[i], eh[i], ses[i]);
            assert!((got - want).abs() < 5.0 * se, "{ctx}: {name} {got} vs {want} (se {se:e})");
        }
    }
    // The heading noise must matter here, or the test would not test the angle moments.
    let last = exact.last().unwrap();
    assert!(last.mean_x.abs().max(last.mean_y.abs()) > 5.0 * (last.var_x / r).sqrt(), "bias visible");
}

#[test]
fn fast_kernel_matches_exact_model_gaussian() {
    check_against_exact(Distribution::Gaussian, Sampler::Fast, 20_000, 101);
}

#[test]
fn fast_kernel_matches_exact_model_uniform() {
    check_against_exact(Distribution::Uniform, Sampler::Fast, 20_000, 102);
}

#[test]
fn fast_kernel_matches_exact_model_laplace() {
    check_against_exact(Distribution::Laplace, Sampler::Fast, 20_000, 103);
}

/// Slip noise of 0.4 rad puts course errors beyond π/4 in every block at every step, so the
/// kernel takes its range-reducing path throughout; it must still match the exact moments, and
/// the portable and AVX2 copies must still agree bit for bit.
#[test]
fn fast_kernel_with_large_angle_errors() {
    let wild = StepNoise { sigma_beta: 0.4, ..NOISE };
    check_against_exact_with(&wild, Distribution::Gaussian, Sampler::Fast, 20_000, 106);
    check_against_exact_with(&wild, Distribution::Uniform, Sampler::Fast, 20_000, 107);
    let engine = MonteCarloEngine::new(&curvy_path(60), &wild, setup(Distribution::Laplace, 600, 8)).unwrap();
    let mut portable = engine.clone();
    portable.set_kernel(KernelPath::Portable);
    let a = bits(&finished(engine.run(RunControl::default())));
    assert_eq!(bits(&finished(portable.run(RunControl::default()))), a);
}

#[test]
fn reference_sampler_matches_exact_model() {
    check_against_exact(Distribution::Gaussian, Sampler::Reference, 8_000, 104);
    check_against_exact(Distribution::Laplace, Sampler::Reference, 8_000, 105);
}

/// Normal CDF through erfc (Numerical Recipes' Chebyshev `erfcc`, relative error < 1.2e-7,
/// far below the KS resolution of ~2e-3 at 10⁶ samples).
fn normal_cdf(x: f64) -> f64 {
    let z = x.abs() / 2f64.sqrt();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    }
}

fn unit_cdf(dist: Distribution, x: f64) -> f64 {
    match dist {
        Distribution::Gaussian => normal_cdf(x),
        Distribution::Uniform => ((x + 3f64.sqrt()) / (2.0 * 3f64.sqrt())).clamp(0.0, 1.0),
        Distribution::Laplace => {
            let b = std::f64::consts::FRAC_1_SQRT_2;
            if x < 0.0 {
                0.5 * (x / b).exp()
            } else {
                1.0 - 0.5 * (-x / b).exp()
            }
        }
    }
}

/// E[X⁴] and E[X⁸] of the unit-sd family: Gaussian 3, 105; uniform 9/5, 9; Laplace 6, 2520.
fn even_moments(dist: Distribution) -> (f64, f64) {
    match dist {
        Distribution::Gaussian => (3.0, 105.0),
        Distribution::Uniform => (1.8, 9.0),
        Distribution::Laplace => (6.0, 2520.0),
    }
}

/// Mean, variance and fourth moment within 5 standard errors of the family's, and the
/// one-sample KS distance below the α = 0.001 critical value 1.95/√n.
fn check_unit_samples(dist: Distribution, mut z: Vec<f64>, label: &str) {
    let n = z.len() as f64;
    let (m4, m8) = even_moments(dist);
    let mean = z.iter().sum::<f64>() / n;
    let second = z.iter().map(|x| x * x).sum::<f64>() / n;
    let fourth = z.iter().map(|x| x.powi(4)).sum::<f64>() / n;
    assert!(mean.abs() < 5.0 / n.sqrt(), "{label}: mean {mean}");
    assert!((second - 1.0).abs() < 5.0 * ((m4 - 1.0) / n).sqrt(), "{label}: variance {second}");
    assert!((fourth - m4).abs() < 5.0 * ((m8 - m4 * m4) / n).sqrt(), "{label}: E[z^4] {fourth} vs {m4}");
    z.sort_by(f64::total_cmp);
    let d = z
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let f = unit_cdf(dist, x);
            (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
        })
        .fold(0.0, f64::max);
    assert!(d < 1.95 / n.sqrt(), "{label}: KS D = {d}");
}

#[test]
fn fast_and_reference_samplers_have_the_right_distributions() {
    for (k, dist) in Distribution::ALL.into_iter().enumerate() {
        let seed = 900 + k as u64;
        check_unit_samples(dist, fast_unit_samples(dist, seed, 1_000_000), &format!("fast {dist:?}"));
        check_unit_samples(dist, reference_unit_samples(dist, seed, 1_000_000), &format!("reference {dist:?}"));
    }
}

#[test]
fn zero_noise_gives_exactly_zero_moments_and_counts_sample_steps() {
    let traj = curvy_path(300);
    let quiet = StepNoise::default();
    let mut traj_quiet = traj.clone();
    traj_quiet.sigmas = StepSigmas::default();
    for sampler in [Sampler::Fast, Sampler::Reference] {
        let s = McSetup { sampler, initial_heading_sd: 0.0, ..setup(Distribution::Gaussian, 300, 1) };
        let engine = MonteCarloEngine::new(&traj_quiet, &quiet, s).unwrap();
        let r = finished(engine.run(RunControl::default()));
        assert!(bits(&r).iter().all(|&b| f64::from_bits(b) == 0.0), "{sampler:?}");
        assert_eq!(r.sample_steps, 300 * 300);
        assert_eq!(r.runs, 300);
        assert_eq!(*r.steps.last().unwrap(), 300);
    }
    // Last step always reported, even off the grid.
    let engine =
        MonteCarloEngine::new(&curvy_path(25), &NOISE, McSetup { report_every: 10, ..Default::default() }).unwrap();
    assert_eq!(engine.reported_steps(), &[10, 20, 25]);
}

#[test]
fn progress_is_monotone_and_reaches_all_runs() {
    let traj = curvy_path(3000);
    let engine = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Uniform, 2000, 3)).unwrap();
    let seen = Mutex::new(Vec::<Progress>::new());
    let observer = |p: Progress| seen.lock().unwrap().push(p);
    let control = RunControl { observer: Some(&observer), ..Default::default() };
    let r = finished(engine.run(control));
    let seen = seen.into_inner().unwrap();
    let last = *seen.last().expect("at least the final report");
    assert_eq!(last.runs_done, 2000);
    assert_eq!(last.sample_steps_done, r.sample_steps);
    assert_eq!(last.sample_steps_total, 2000 * 3000);
    for w in seen.windows(2) {
        assert!(w[0].runs_done <= w[1].runs_done && w[0].sample_steps_done <= w[1].sample_steps_done, "{w:?}");
    }
}

#[test]
fn cancellation_returns_promptly_with_a_resumable_prefix() {
    // Far more work than the test will wait for.
    let traj = curvy_path(100_000);
    let engine = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 1 << 20, 9)).unwrap();
    let cancel = AtomicBool::new(false);
    let cancelled_at = Mutex::new(None::<Instant>);
    let outcome = std::thread::scope(|scope| {
        scope.spawn(|| {
            std::thread::sleep(Duration::from_millis(300));
            *cancelled_at.lock().unwrap() = Some(Instant::now());
            cancel.store(true, Ordering::Relaxed);
        });
        engine.run(RunControl { cancel: Some(&cancel), ..Default::default() })
    });
    let latency = cancelled_at.into_inner().unwrap().expect("cancel was set").elapsed();
    assert!(latency < Duration::from_secs(1), "took {latency:?}");
    match outcome {
        McOutcome::Cancelled(acc) => {
            assert!(acc.blocks_done < engine.total_blocks());
            assert_eq!(acc.runs_done, acc.blocks_done * BLOCK_RUNS as u64);
        }
        McOutcome::Finished(_) => panic!("should have been cancelled"),
    }
}

#[test]
fn measured_evaluation_tracks_the_monte_carlo_moments() {
    let traj = curvy_path(100);
    let engine = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 600, 21)).unwrap();
    let kinds = [ModelKind::Exact, ModelKind::Paper];
    let eval = engine.evaluate_measured(&kinds, RunControl::default()).unwrap().expect("not cancelled");
    assert_eq!(eval.runs, 600);
    assert_eq!(eval.steps, engine.reported_steps());
    let exact = exact_moments(&traj, Distribution::Gaussian, &eval.steps);
    for (m, e) in eval.mean[0].iter().zip(&exact) {
        // Plug-in variances on measured paths are close to the truth-conditioned ones (docs/math.md §4).
        assert!((m.var_x / e.var_x - 1.0).abs() < 0.05, "{} vs {}", m.var_x, e.var_x);
        assert!(m.cov_xy.is_some());
    }
    assert!(eval.mean[1].iter().all(|m| m.cov_xy.is_none()));
}

/// Issue 12, finding 11: the measured-input evaluation resumes from a serialised checkpoint
/// (taken part-way, as a job does before a restart) to the same bits as an uninterrupted run,
/// and a checkpoint of another job is refused.
#[test]
fn measured_evaluation_resumes_from_its_checkpoint_bit_identical() {
    let traj = curvy_path(80);
    let engine = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 5 * BLOCK_RUNS as u64, 5)).unwrap();
    let kinds = [ModelKind::Exact, ModelKind::Paper, ModelKind::Linearized];
    let whole = engine.evaluate_measured(&kinds, RunControl::default()).unwrap().expect("not cancelled");
    let mut acc = engine.start_measured(&kinds);
    assert!(engine.advance_measured(&mut acc, 2, RunControl::default()).unwrap());
    assert_eq!((acc.blocks_done, acc.runs_done), (2, 2 * BLOCK_RUNS as u64));
    let json = serde_json::to_string(&acc).unwrap();
    let mut resumed: super::MeasuredAccumulator = serde_json::from_str(&json).unwrap();
    assert_eq!(resumed, acc);
    assert!(engine.advance_measured(&mut resumed, u64::MAX, RunControl::default()).unwrap());
    assert_eq!(engine.finish_measured(&resumed), whole);
    let other = MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 5 * BLOCK_RUNS as u64, 6)).unwrap();
    assert!(matches!(
        other.advance_measured(&mut acc, u64::MAX, RunControl::default()),
        Err(McError::CheckpointMismatch)
    ));
}

/// Measured-input blocks evaluated apart in uneven chunks (as replicas do), sent through JSON
/// and merged in block order give the bits of one uninterrupted evaluation; a block of another
/// shape is refused.
#[test]
fn measured_blocks_merged_elsewhere_give_the_same_bits() {
    let traj = curvy_path(80);
    let engine =
        MonteCarloEngine::new(&traj, &NOISE, setup(Distribution::Gaussian, 5 * BLOCK_RUNS as u64 - 3, 5)).unwrap();
    let kinds = [ModelKind::Exact, ModelKind::Paper];
    let whole = engine.evaluate_measured(&kinds, RunControl::default()).unwrap().expect("not cancelled");
    let mut acc = engine.start_measured(&kinds);
    for (a, b) in [(0, 2), (2, 3), (3, 9)] {
        let blocks = engine.measure_blocks(&kinds, a, b, RunControl::default()).unwrap();
        let json = serde_json::to_string(&blocks).unwrap();
        for block in serde_json::from_str::<Vec<super::MeasuredBlock>>(&json).unwrap() {
            acc.merge_block(&block).unwrap();
        }
    }
    assert_eq!((acc.blocks_done, acc.runs_done), (5, 5 * BLOCK_RUNS as u64 - 3));
    assert_eq!(engine.finish_measured(&acc), whole);
    let one_model = engine.measure_blocks(&kinds[..1], 0, 1, RunControl::default()).unwrap();
    assert!(matches!(acc.merge_block(&one_model[0]), Err(McError::CheckpointMismatch)));
    let stop = std::sync::atomic::AtomicBool::new(true);
    assert!(engine.measure_blocks(&kinds, 0, 2, RunControl { cancel: Some(&stop), ..RunControl::default() }).is_none());
}

/// Golden digest of one small job, so that kernel rewrites that should not change the streams
/// (e.g. loop fusion) are checked to give the same bits.
#[test]
fn golden_digest_of_a_small_job() {
    let traj = curvy_path(50);
    let digests = Distribution::ALL.map(|dist| {
        let engine = MonteCarloEngine::new(&traj, &NOISE, setup(dist, 300, 77)).unwrap();
        // The position moments only: the heading terms, added later, must leave them untouched.
        position_bits(&finished(engine.run(RunControl::default())))
            .into_iter()
            .fold(0u64, |h, b| rng::splitmix64(h ^ b))
    });
    assert_eq!(digests, GOLDEN, "{digests:#018x?}");
}

/// Changed with the f32-noise / xoshiro128+ / error-recursion kernel (FAST_STREAMS_VERSION 2).
const GOLDEN: [u64; 3] = [0xffec_ba6d_4237_10ef, 0x0af0_a263_13ff_b25f, 0x70a9_c1c7_03a2_7b70];
