//! Throughput of the error-moment models on one core: steps per second over a 1,000,000-step
//! synthetic curvy path.
//!
//! `cargo bench --bench model -- --warm-up-time 1 --measurement-time 3`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use driftcast::model::{
    DeadReckoner, ExactPropagator, LinearizedPropagator, ModelConfig, ModelKind, MomentModel, NoiseModel,
    PaperPropagator, Propagator, Step, StepNoise, Systematic,
};

const STEPS: usize = 1_000_000;

/// A smooth, always-turning path with 10 Hz-like steps.
fn curvy_path(n: usize) -> Vec<Step> {
    (0..n)
        .map(|k| {
            let t = k as f64;
            Step {
                v: 1.0 + 0.5 * (0.07 * t).sin(),
                theta: 0.01 + 0.03 * (0.05 * t).sin(),
                beta: 0.02 * (0.11 * t).cos(),
                dt: 0.0,
            }
        })
        .collect()
}

/// Like a real drive: the heading wiggles within about 1.2 rad instead of winding up to 1e4 rad
/// (libm's sin_cos is slower on large arguments).
fn bounded_heading_path(n: usize) -> Vec<Step> {
    (0..n)
        .map(|k| {
            let t = k as f64;
            Step {
                v: 1.0 + 0.5 * (0.07 * t).sin(),
                theta: 0.03 * (0.05 * t).sin(),
                beta: 0.02 * (0.11 * t).cos(),
                dt: 0.0,
            }
        })
        .collect()
}

/// The paper's sigmas (KITTI).
const PAPER: StepNoise = StepNoise { sigma_v: 0.01, sigma_theta: 0.0005, sigma_beta: 0.005 };

/// Per-step sigmas that change every step (heteroscedastic input defeats the factor cache).
fn varying_noise(n: usize) -> Vec<StepNoise> {
    (0..n)
        .map(|k| {
            let r = 1.0 + 0.5 * (0.013 * k as f64).sin();
            StepNoise {
                sigma_v: PAPER.sigma_v * r,
                sigma_theta: PAPER.sigma_theta * r,
                sigma_beta: PAPER.sigma_beta / r,
            }
        })
        .collect()
}

fn push_all<M: MomentModel>(mut model: M, steps: &[Step], noise: &[StepNoise]) -> M {
    for (s, n) in steps.iter().zip(noise) {
        model.push(s, n);
    }
    model
}

fn bench_models(c: &mut Criterion) {
    let curvy = curvy_path(STEPS);
    let bounded = bounded_heading_path(STEPS);
    let constant = vec![PAPER; STEPS];
    let varying = varying_noise(STEPS);
    let config = ModelConfig::default();

    let mut group = c.benchmark_group("model_1M_steps");
    group.throughput(Throughput::Elements(STEPS as u64));
    group.sample_size(20);

    macro_rules! case {
        ($name:expr, $make:expr, $steps:expr, $noise:expr) => {
            group.bench_function($name, |b| {
                b.iter_batched(
                    || $make,
                    |m| black_box(push_all(m, black_box($steps), black_box($noise)).moments()),
                    BatchSize::SmallInput,
                )
            });
        };
    }
    case!("exact/constant_sigmas", ExactPropagator::new(&config), &curvy, &constant);
    case!("exact/per_step_sigmas", ExactPropagator::new(&config), &curvy, &varying);
    case!("exact/constant_sigmas_bounded_heading", ExactPropagator::new(&config), &bounded, &constant);
    case!("exact_via_propagator_enum/constant_sigmas", Propagator::new(ModelKind::Exact, &config), &curvy, &constant);
    case!("paper/constant_sigmas", PaperPropagator::new(&config), &curvy, &constant);
    case!("linearized/constant_sigmas", LinearizedPropagator::new(&config), &curvy, &constant);

    // Every noise term of docs/math.md §7 at 10 Hz (densities, σ per metre, a 1 % speed scale
    // sd, a yaw-rate bias sd giving σ_b·T = 1 rad over the path), each step resolved by
    // `NoiseModel::step` as predictions do; the goal is ≥ 3 M steps/s.
    let dt = 0.1;
    let timed: Vec<Step> = curvy.iter().map(|s| Step { dt, ..*s }).collect();
    let horizon = STEPS as f64 * dt;
    let systematic = Systematic { speed_scale_sd: 0.01, yaw_rate_bias_sd: 1.0 / horizon, horizon_s: horizon };
    let noise_model = NoiseModel {
        base: PAPER,
        speed_noise_density: 0.02,
        yaw_rate_noise_density: 0.001,
        sigma_v_per_m: 0.005,
        systematic,
        ..Default::default()
    };
    let all_terms = ModelConfig { systematic, ..Default::default() };
    group.bench_function("exact/all_terms_sigma_b_t_1rad", |b| {
        b.iter_batched(
            || ExactPropagator::new(&all_terms),
            |mut m| {
                for s in black_box(&timed) {
                    let (step, sd) = noise_model.step(s, &noise_model.base);
                    m.push(&step, &sd);
                }
                black_box(m.moments())
            },
            BatchSize::SmallInput,
        )
    });

    // The floor: dead reckoning alone (heading sum and one sin_cos per step), no error model.
    group.bench_function("baseline/dead_reckoning_only", |b| {
        b.iter(|| {
            let mut dr = DeadReckoner::default();
            for s in black_box(&curvy).iter() {
                dr.push(s);
            }
            black_box(dr)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_models);
criterion_main!(benches);
