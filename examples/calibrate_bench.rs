//! Calibration speed on a 1-hour drive at 10 Hz (36,000 steps), the target being under
//! 5 s on one core. The drive is sampled with known white noise and a reference track
//! (`honesty::synthetic`), cut into the default 5, 10, 30 and 60 s windows and fitted with
//! the default terms, then with the systematic terms as well. Calibration runs on the calling
//! thread, so CPU seconds (from /proc/self/stat) are one core's.
//!
//! `cargo run --release --example calibrate_bench [seconds=3600]`
use std::time::Instant;

use driftcast::honesty::calibrate::{calibrate, CalibrationOptions};
use driftcast::honesty::synthetic::sampled_drive;
use driftcast::predict::NoiseSpec;
use rand::rngs::StdRng;
use rand::SeedableRng;

#[path = "support/cpu.rs"]
mod cpu;
use cpu::cpu_seconds;

fn main() {
    let seconds: f64 = std::env::args().nth(1).map_or(3600.0, |s| s.parse().expect("seconds"));
    let truth = NoiseSpec { sigma_v: 0.02, sigma_theta: 0.001, sigma_beta: 0.01, ..Default::default() };
    let drive = sampled_drive(&mut StdRng::seed_from_u64(42), "hour", seconds, &truth, 0.02);
    let drives = [drive];
    let systematic: Vec<String> =
        ["sigma_v", "sigma_theta", "sigma_beta", "speed_scale_sd", "yaw_rate_bias_sd"].map(String::from).to_vec();
    for (label, fit) in [("default terms", CalibrationOptions::default().fit), ("with systematic terms", systematic)] {
        let options = CalibrationOptions { fit, ..Default::default() };
        let (t, c) = (Instant::now(), cpu_seconds());
        let result = calibrate(&drives, &options).expect("calibration");
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        let fitted: Vec<String> = result.estimates.iter().map(|(k, e)| format!("{k}={:.4}", e.value)).collect();
        println!(
            "{label}: {seconds} s drive, {} windows, {} likelihood evaluations: wall={wall:.2}s cpu={cpu:.2}s ({:.1} ms per evaluation)  {}",
            result.windows,
            result.evaluations,
            1e3 * cpu / result.evaluations.max(1) as f64,
            fitted.join(" ")
        );
    }
}
