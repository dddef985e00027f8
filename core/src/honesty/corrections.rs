//! Deterministic sensor corrections estimated per drive (docs/math.md §7.7): the part of the
//! speed scale and of the yaw-rate bias that one drive shows, so that only the rest is left to
//! the noise the calibration fits.
//!
//! - **Speed scale** s (the sensor reports `(1 + s)·v`): `1 + ŝ = Σ c_odo / Σ c_ref` over
//!   chords of at least [`SEGMENT_S`] seconds and [`MIN_CHORD_M`] metres of the reference,
//!   `c_odo` the chord of the dead-reckoned path and `c_ref` the reference's. Chords, not path
//!   lengths, on both sides: the reference's noise would inflate a sum of small steps, and a
//!   chord is the same whatever the heading error at its start.
//! - **Yaw-rate bias** c (the sensor reports `θ + c·dt`): `ĉ = (Σ θ − Δψ_ref) / T`, the
//!   measured turn minus the reference's (unwrapped step by step) over the drive's duration.
//!
//! Both are ratios of sums over the whole drive, so one drive gives one value of each; a drive
//! that does not move far enough keeps a scale of 0.

use super::windows::Drive;
use crate::formats::poses::wrap_angle;
use crate::model::{DeadReckoner, NoiseModel};

/// Shortest chord span (s): over shorter ones the reference noise is a larger share.
pub const SEGMENT_S: f64 = 2.0;
/// Shortest reference chord (m) that counts (below it the vehicle is nearly standing).
pub const MIN_CHORD_M: f64 = 5.0;

/// One drive's estimated corrections, in the units of the noise fields of the same names.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Corrections {
    pub speed_scale: f64,
    pub yaw_rate_bias: f64,
}

impl Corrections {
    /// The corrections as a noise model with no noise: [`NoiseModel::step`] applies them.
    fn as_noise_model(&self) -> NoiseModel {
        NoiseModel { speed_scale: self.speed_scale, yaw_rate_bias: self.yaw_rate_bias, ..Default::default() }
    }
}

/// Estimate a drive's corrections from its reference track (module docs).
pub fn estimate(drive: &Drive) -> Corrections {
    let traj = &drive.trajectory;
    let Some(reference) = traj.reference.as_ref() else { return Corrections::default() };
    let n = traj.len();
    let duration = drive.t[n] - drive.t[0];
    // Yaw-rate bias: the measured turn against the reference's.
    let yaw_rate_bias = match (&reference.heading, duration > 0.0) {
        (Some(h), true) => {
            let measured: f64 = traj.theta.iter().sum();
            let actual: f64 = h.windows(2).map(|w| wrap_angle(w[1] - w[0])).sum();
            (measured - actual) / duration
        }
        _ => 0.0,
    };
    // Speed scale: chords of the dead-reckoned path against the reference's.
    let heading0 = reference.heading.as_ref().map_or(0.0, |h| h[0]);
    let mut dr = DeadReckoner::new(reference.x[0], reference.y[0], heading0);
    let mut path = Vec::with_capacity(n + 1);
    path.push((dr.x, dr.y));
    for i in 0..n {
        dr.push(&traj.step(i));
        path.push((dr.x, dr.y));
    }
    let (mut odometry, mut actual) = (0.0, 0.0);
    let mut start = 0;
    for end in 1..=n {
        if drive.t[end] - drive.t[start] < SEGMENT_S {
            continue;
        }
        // A segment that ends in an outage waits for the next fix; one from an outage starts
        // again there: no chord to or from a placeholder position.
        if !reference.has_fix(end) {
            continue;
        }
        if !reference.has_fix(start) {
            start = end;
            continue;
        }
        let chord = (reference.x[end] - reference.x[start]).hypot(reference.y[end] - reference.y[start]);
        if chord >= MIN_CHORD_M {
            actual += chord;
            odometry += (path[end].0 - path[start].0).hypot(path[end].1 - path[start].1);
        }
        start = end;
    }
    let speed_scale = if actual > 0.0 && odometry > 0.0 { odometry / actual - 1.0 } else { 0.0 };
    Corrections { speed_scale, yaw_rate_bias }
}

/// The drive with its steps corrected as predictions correct them ([`NoiseModel::step`]).
pub fn corrected(drive: &Drive, c: &Corrections) -> Drive {
    let model = c.as_noise_model();
    let mut out = drive.clone();
    let traj = &mut out.trajectory;
    for i in 0..traj.len() {
        let mut raw = traj.step(i);
        raw.dt = drive.t[i + 1] - drive.t[i];
        let (step, _) = model.step(&raw, &Default::default());
        traj.v[i] = step.v;
        traj.theta[i] = step.theta;
    }
    out
}

#[cfg(test)]
mod tests {
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    use super::*;
    use crate::honesty::synthetic::{sampled_drive_with_errors, SensorErrors};
    use crate::predict::NoiseSpec;

    fn noise() -> NoiseSpec {
        NoiseSpec { sigma_v: 0.02, sigma_theta: 0.001, sigma_beta: 0.01, ..Default::default() }
    }

    #[test]
    fn a_drives_scale_and_bias_are_recovered_within_their_standard_errors() {
        let truth = SensorErrors { speed_scale: 0.03, yaw_rate_bias: 0.004 };
        for seed in 0..5 {
            let drive = sampled_drive_with_errors(&mut StdRng::seed_from_u64(seed), "d", 300.0, &noise(), 0.02, truth);
            let c = estimate(&drive);
            // Bias: Σθ carries 3000 steps of σ_θ = 0.001 noise, the reference heading is
            // exact: SE = 0.001·√3000 / 300 s = 1.8e-4 rad/s.
            assert!((c.yaw_rate_bias - truth.yaw_rate_bias).abs() < 5.0 * 1.8e-4, "seed {seed}: {c:?}");
            // Scale: each 2 s chord of ≥ 10 m has odometry noise 0.02·√20 ≈ 0.09 m and reference
            // noise 0.03 m; over ~150 chords of ~20 m the ratio's SE is about
            // 0.1 / (20 · √150) = 4e-4 (plus the chords' bending by the heading noise).
            assert!((c.speed_scale - truth.speed_scale).abs() < 5.0 * 4e-4, "seed {seed}: {c:?}");
        }
    }

    #[test]
    fn a_drive_without_systematic_errors_gets_corrections_near_zero() {
        let drive = sampled_drive_with_errors(
            &mut StdRng::seed_from_u64(9),
            "d",
            300.0,
            &noise(),
            0.02,
            SensorErrors::default(),
        );
        let c = estimate(&drive);
        assert!(c.speed_scale.abs() < 2e-3 && c.yaw_rate_bias.abs() < 1e-3, "{c:?}");
    }

    #[test]
    fn correcting_removes_the_errors_from_the_steps() {
        let truth = SensorErrors { speed_scale: 0.05, yaw_rate_bias: 0.01 };
        // (NoiseSpec's default is the paper's sigmas: no noise at all is said explicitly.)
        let zero = NoiseSpec { sigma_v: 0.0, sigma_theta: 0.0, sigma_beta: 0.0, ..Default::default() };
        let drive = sampled_drive_with_errors(&mut StdRng::seed_from_u64(3), "d", 60.0, &zero, 0.0, truth);
        let c = Corrections { speed_scale: 0.05, yaw_rate_bias: 0.01 };
        let fixed = corrected(&drive, &c);
        // Noise-free odometry with its exact errors removed dead-reckons onto the reference.
        let r = fixed.trajectory.reference.as_ref().unwrap();
        let mut dr = DeadReckoner::new(r.x[0], r.y[0], r.heading.as_ref().unwrap()[0]);
        for i in 0..fixed.trajectory.len() {
            dr.push(&fixed.trajectory.step(i));
        }
        let n = fixed.trajectory.len();
        assert!((dr.x - r.x[n]).hypot(dr.y - r.y[n]) < 1e-6, "({}, {}) vs ({}, {})", dr.x, dr.y, r.x[n], r.y[n]);
    }
}
