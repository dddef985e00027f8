//! Drives sampled with known noise: the ground truth the calibration tests and the
//! calibration benchmark (`examples/calibrate_bench.rs`) fit on.

use rand::Rng;
use rand_distr::{Distribution as _, Normal};

use super::windows::Drive;
use crate::formats::{ReferenceTrack, Trajectory};
use crate::predict::NoiseSpec;

/// A 10 Hz drive of `seconds` with a wandering true path; the steps carry Gaussian noise of
/// `noise` (per step), the reference is the true path plus N(0, ref_sd²) per coordinate, with
/// the true heading. An sd of 0 (or below) adds no noise; an infinite sd panics.
pub fn sampled_drive<R: Rng>(rng: &mut R, name: &str, seconds: f64, noise: &NoiseSpec, ref_sd: f64) -> Drive {
    sampled_drive_with_errors(rng, name, seconds, noise, ref_sd, SensorErrors::default())
}

/// Systematic sensor errors of one drive, as docs/math.md §7 defines them: the sensor reports
/// `(1 + speed_scale)·v` and `θ + yaw_rate_bias·dt`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SensorErrors {
    pub speed_scale: f64,
    pub yaw_rate_bias: f64,
}

/// [`sampled_drive`] whose odometry also carries the given systematic errors.
pub fn sampled_drive_with_errors<R: Rng>(
    rng: &mut R,
    name: &str,
    seconds: f64,
    noise: &NoiseSpec,
    ref_sd: f64,
    errors: SensorErrors,
) -> Drive {
    let n = (seconds * 10.0).round() as usize;
    let gauss = |rng: &mut R, sd: f64| if sd > 0.0 { Normal::new(0.0, sd).unwrap().sample(rng) } else { 0.0 };
    let (phase, speed) = (rng.random::<f64>() * 6.0, 5.0 + 10.0 * rng.random::<f64>());
    let (mut x, mut y, mut psi) = (0.0, 0.0, rng.random::<f64>() * 6.0);
    let mut reference = ReferenceTrack {
        x: vec![gauss(rng, ref_sd)],
        y: vec![gauss(rng, ref_sd)],
        sd: Some(vec![ref_sd; n + 1]),
        heading: Some(vec![psi]),
        ..Default::default()
    };
    let mut t = Trajectory::default();
    for i in 0..n {
        let v = speed * 0.1;
        let theta = 0.03 * (phase + 0.02 * i as f64).sin();
        let beta = 0.01 * (phase + 0.05 * i as f64).cos();
        psi += theta;
        x += v * (psi + beta).cos();
        y += v * (psi + beta).sin();
        reference.x.push(x + gauss(rng, ref_sd));
        reference.y.push(y + gauss(rng, ref_sd));
        reference.heading.as_mut().unwrap().push(psi);
        t.v.push((1.0 + errors.speed_scale) * v + gauss(rng, noise.sigma_v));
        t.theta.push(theta + errors.yaw_rate_bias * 0.1 + gauss(rng, noise.sigma_theta));
        t.beta.push(beta + gauss(rng, noise.sigma_beta));
    }
    t.reference = Some(reference);
    Drive::new(name, t, (0..=n).map(|i| 0.1 * i as f64).collect(), "").unwrap()
}
