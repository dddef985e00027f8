//! Steps per CPU-second of the exact model on one core (the machine may be shared, so CPU time
//! from /proc/self/stat is reported next to wall time). Same curvy path and paper sigmas as
//! `benches/model.rs`. Usage: model_rate [steps=2000000]
//!
//! Then the same path at 10 Hz with every noise term of docs/math.md §7 (densities, σ per metre,
//! a 1 % speed scale sd and a yaw-rate bias sd giving σ_b·T = 0.1, 0.3 and 1 rad over the path),
//! resolved per step by `NoiseModel::step` as the predictions do.
use std::hint::black_box;
use std::time::Instant;

use driftcast::model::{ExactPropagator, ModelConfig, MomentModel, NoiseModel, Step, StepNoise, Systematic};

#[path = "support/cpu.rs"]
mod cpu;
use cpu::cpu_seconds;

fn main() {
    let n: usize = std::env::args().nth(1).map_or(2_000_000, |s| s.parse().expect("steps"));
    let steps: Vec<Step> = (0..n)
        .map(|k| {
            let t = k as f64;
            Step {
                v: 1.0 + 0.5 * (0.07 * t).sin(),
                theta: 0.01 + 0.03 * (0.05 * t).sin(),
                beta: 0.02 * (0.11 * t).cos(),
                dt: 0.0,
            }
        })
        .collect();
    let noise = StepNoise { sigma_v: 0.01, sigma_theta: 0.0005, sigma_beta: 0.005 };
    for round in 0..3 {
        let (t, c) = (Instant::now(), cpu_seconds());
        let mut m = ExactPropagator::new(&ModelConfig::default());
        for s in black_box(&steps) {
            m.push(s, &noise);
        }
        black_box(m.moments());
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        println!(
            "exact push round {round}: {n} steps wall={wall:.3}s cpu={cpu:.2}s  {:.1} M steps/s wall, {:.1} M per CPU-second",
            n as f64 / wall / 1e6,
            n as f64 / cpu.max(1e-9) / 1e6
        );
    }

    let dt = 0.1;
    let timed: Vec<Step> = steps.iter().map(|s| Step { dt, ..*s }).collect();
    let horizon = n as f64 * dt;
    for sigma_b_t in [0.1, 0.3, 1.0] {
        let systematic = Systematic { speed_scale_sd: 0.01, yaw_rate_bias_sd: sigma_b_t / horizon, horizon_s: horizon };
        let noise_model = NoiseModel {
            base: noise,
            speed_noise_density: 0.02,
            yaw_rate_noise_density: 0.001,
            sigma_v_per_m: 0.005,
            systematic,
            ..Default::default()
        };
        let config = ModelConfig { systematic, ..Default::default() };
        for round in 0..2 {
            let (t, c) = (Instant::now(), cpu_seconds());
            let mut m = ExactPropagator::new(&config);
            for s in black_box(&timed) {
                let (step, sd) = noise_model.step(s, &noise_model.base);
                m.push(&step, &sd);
            }
            black_box(m.moments());
            let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
            println!(
                "exact all terms σ_b·T={sigma_b_t} rad ({} nodes) round {round}: {n} steps wall={wall:.3}s cpu={cpu:.2}s  {:.1} M steps/s wall, {:.1} M per CPU-second",
                m.bias_nodes(),
                n as f64 / wall / 1e6,
                n as f64 / cpu.max(1e-9) / 1e6
            );
        }
    }
}
