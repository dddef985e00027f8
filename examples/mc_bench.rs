//! Monte Carlo throughput on a real KITTI drive (run with `--release`; see benches/mc_compare.sh).
//!
//! Reads `2011_10_03_drive_0027_sync/oxts` with a tiny ad-hoc reader (the real OXTS parser lives
//! in `formats`), turns it into steps (v = |(vf, vl)|·dt, theta = wrapped yaw difference,
//! beta = atan2(vl, vf)), and runs the engine with the paper's sigmas (0.01 m, 0.0005 rad,
//! 0.005 rad). Prints sample-steps/s (one run × one step) for the fast kernel on 1 and 2
//! threads, the portable copy of the kernel, and the rand_distr reference sampler.
//!
//! Usage: mc_bench [runs=20000] [report_every=1] [oxts_dir]

use std::time::Instant;

use driftcast::formats::Trajectory;
use driftcast::model::{Distribution, ExactPropagator, ModelConfig, MomentModel, Origin, StepNoise};
use driftcast::sim::{KernelPath, McOutcome, McSetup, MonteCarloEngine, RunControl, Sampler};

#[path = "support/cpu.rs"]
mod cpu;
use cpu::cpu_seconds;

const DEFAULT_OXTS: &str = "../shared/data/kitti-oxts/2011_10_03_drive_0027_sync/oxts";

fn seconds_of_day(line: &str) -> f64 {
    let time = line.split_whitespace().nth(1).expect("date and time");
    let mut parts = time.split(':').map(|p| p.parse::<f64>().expect("number"));
    let (h, m, s) = (parts.next().unwrap(), parts.next().unwrap(), parts.next().unwrap());
    3600.0 * h + 60.0 * m + s
}

fn read_kitti_steps(dir: &str) -> Trajectory {
    let stamps: Vec<f64> = std::fs::read_to_string(format!("{dir}/timestamps.txt"))
        .expect("timestamps.txt")
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(seconds_of_day)
        .collect();
    let frames: Vec<Vec<f64>> = (0..stamps.len())
        .map(|i| {
            let text = std::fs::read_to_string(format!("{dir}/data/{i:010}.txt")).expect("frame");
            text.split_whitespace().map(|x| x.parse().expect("number")).collect()
        })
        .collect();
    let (yaw, vf, vl) = (5, 8, 9);
    let mut traj = Trajectory { initial_heading: Some(frames[0][yaw]), ..Default::default() };
    for i in 1..frames.len() {
        let dt = stamps[i] - stamps[i - 1];
        let (f, prev) = (&frames[i], &frames[i - 1]);
        let dyaw = f[yaw] - prev[yaw];
        traj.v.push(f[vf].hypot(f[vl]) * dt);
        traj.theta.push(dyaw.sin().atan2(dyaw.cos()));
        traj.beta.push(f[vl].atan2(f[vf]));
    }
    traj
}

/// Sample-steps per second of wall time and per CPU-second.
fn measure(label: &str, engine: &MonteCarloEngine, threads: usize) -> (f64, f64) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
    let (t, cpu0) = (Instant::now(), cpu_seconds());
    let outcome = pool.install(|| engine.run(RunControl::default()));
    let secs = t.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu0;
    let McOutcome::Finished(result) = outcome else { panic!("not cancelled") };
    let rate = result.sample_steps as f64 / secs;
    let cpu_rate = result.sample_steps as f64 / cpu.max(1e-9);
    let last = result.moments.last().expect("a step");
    println!(
        "{label:<34} threads={threads} runs={:>6} steps={} wall={secs:>7.3}s cpu={cpu:>7.2}s  {:>7.1} M sample-steps/s wall, {:>7.1} per CPU-second  (last step: sd_x={:.4} m, sd_y={:.4} m)",
        result.runs,
        result.steps.last().unwrap(),
        rate / 1e6,
        cpu_rate / 1e6,
        last.var_x.sqrt(),
        last.var_y.sqrt()
    );
    (rate, cpu_rate)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs: u64 = args.get(1).map_or(20_000, |s| s.parse().expect("runs"));
    let report_every: usize = args.get(2).map_or(1, |s| s.parse().expect("report_every"));
    let dir = args.get(3).map_or(DEFAULT_OXTS, String::as_str);
    let traj = read_kitti_steps(dir);
    let noise = StepNoise { sigma_v: 0.01, sigma_theta: 0.0005, sigma_beta: 0.005 };
    println!(
        "KITTI {dir}: {} steps, {:.0} m; paper sigmas; report every {report_every}; kernel {:?}",
        traj.len(),
        traj.v.iter().sum::<f64>(),
        KernelPath::detect()
    );
    let setup = McSetup { runs, seed: 2027, report_every, ..McSetup::default() };
    let engine = MonteCarloEngine::new(&traj, &noise, setup).expect("engine");
    // The exact model (spec §2) on the same path, as the yardstick for the sd printed below.
    let origin = Origin { heading: traj.initial_heading.unwrap_or(0.0), ..Default::default() };
    let mut exact = ExactPropagator::new(&ModelConfig { origin, ..Default::default() });
    (0..traj.len()).for_each(|i| exact.push(&traj.step(i), &noise));
    let m = exact.moments();
    println!(
        "exact model at the last step: sd_x={:.4} m, sd_y={:.4} m, mean=({:.4}, {:.4}) m",
        m.var_x.sqrt(),
        m.var_y.sqrt(),
        m.mean_x,
        m.mean_y
    );
    if let Ok(dist) = std::env::var("MC_BENCH_ONLY") {
        // One measurement (for perf stat / callgrind): MC_BENCH_ONLY=gaussian|uniform|laplace|portable.
        let mut e = match dist.as_str() {
            "portable" => engine.clone(),
            name => {
                let dist = name.parse().expect("distribution");
                MonteCarloEngine::new(&traj, &noise, McSetup { distribution: dist, ..setup }).expect("engine")
            }
        };
        if dist == "portable" {
            e.set_kernel(KernelPath::Portable);
        }
        measure(&format!("only {dist}"), &e, 1);
        return;
    }
    measure("warm-up", &engine, 2);
    let fast2 = measure("fast kernel (gaussian)", &engine, 2);
    let fast1 = measure("fast kernel (gaussian)", &engine, 1);
    for dist in [Distribution::Uniform, Distribution::Laplace] {
        let e = MonteCarloEngine::new(&traj, &noise, McSetup { distribution: dist, ..setup }).expect("engine");
        measure(&format!("fast kernel ({})", dist.name()), &e, 2);
    }
    let mut portable = engine.clone();
    portable.set_kernel(KernelPath::Portable);
    let port2 = measure("portable kernel (gaussian)", &portable, 2);
    let reference_runs = (runs / 10).max(256);
    let reference =
        MonteCarloEngine::new(&traj, &noise, McSetup { sampler: Sampler::Reference, runs: reference_runs, ..setup })
            .expect("engine");
    let ref2 = measure("rand_distr reference (gaussian)", &reference, 2);
    println!(
        "RESULT fast_2t={:.1} fast_1t={:.1} portable_2t={:.1} reference_2t={:.1} (M sample-steps/s wall); 2t/1t={:.2}x fast/reference={:.1}x",
        fast2.0 / 1e6,
        fast1.0 / 1e6,
        port2.0 / 1e6,
        ref2.0 / 1e6,
        fast2.0 / fast1.0,
        fast2.0 / ref2.0
    );
    println!(
        "RESULT_CPU fast_2t_cpu={:.1} fast_1t_cpu={:.1} portable_2t_cpu={:.1} reference_2t_cpu={:.1} (M sample-steps per CPU-second)",
        fast2.1 / 1e6,
        fast1.1 / 1e6,
        port2.1 / 1e6,
        ref2.1 / 1e6
    );
}
