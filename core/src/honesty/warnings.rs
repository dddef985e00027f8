//! Warnings for a calibration or an honesty report that is computed correctly and still means
//! nothing: the answer's `warnings` (issue 27, finding 6).
//!
//! * A drive whose steps are its reference's own increments — a pose file (TUM, EuRoC, KITTI
//!   poses) is ground truth only — dead-reckons back onto its reference exactly: every window's
//!   error is zero, so a fit drives the noise to its floor (σ ≈ 1e-9) and a coverage of 100 %
//!   compares the ground truth with itself.
//! * A per-step σ_v larger than the typical step: per-step noise taken from a lower-rate sensor
//!   (the paper's 10 Hz Table 2) on a high-rate file (TUM's 100 Hz), whose ellipses are then
//!   larger than the path.

use super::stats::median;
use super::windows::Drive;
use crate::model::DeadReckoner;
use crate::predict::NoiseSpec;

/// Whether dead-reckoning the drive's steps from its reference's first pose retraces the
/// reference, to rounding (a relative 1e-9 of the path travelled): the steps were computed
/// from the reference itself.
pub fn steps_retrace_reference(drive: &Drive) -> bool {
    let trajectory = &drive.trajectory;
    let Some(reference) = &trajectory.reference else { return false };
    let Some(heading) = &reference.heading else { return false };
    if trajectory.is_empty() {
        return false;
    }
    let mut reckoner = DeadReckoner::new(reference.x[0], reference.y[0], heading[0]);
    let mut path = 0.0;
    for i in 0..trajectory.len() {
        let step = trajectory.step(i);
        reckoner.push(&step);
        path += step.v.abs();
        let off = (reckoner.x - reference.x[i + 1]).hypot(reckoner.y - reference.y[i + 1]);
        // A non-finite offset (a NaN reference point) is no retracing either.
        if off.is_nan() || off > 1e-9 * (1.0 + path) {
            return false;
        }
    }
    true
}

/// The warnings for `noise` (fitted, or judged) on `drives`; empty when there is nothing to say.
pub fn meaningless_results(drives: &[Drive], noise: &NoiseSpec) -> Vec<String> {
    let mut out = Vec::new();
    for drive in drives.iter().filter(|d| steps_retrace_reference(d)) {
        out.push(format!(
            "{}: its steps are its reference's own increments (ground truth only, as in a TUM, EuRoC or \
             KITTI poses file): dead reckoning retraces the reference exactly, so every window's error is \
             zero and the result says nothing about an odometry; give odometry and a reference from \
             different sensors (KITTI OXTS, a bag with both topics)",
            drive.name
        ));
    }
    let steps: Vec<f64> = drives.iter().flat_map(|d| d.trajectory.v.iter().map(|v| v.abs())).collect();
    if !steps.is_empty() {
        let typical = median(&steps);
        if noise.sigma_v > typical {
            out.push(format!(
                "sigma_v is {} m per step, more than the median step of {typical:.3e} m: per-step noise of a \
                 lower-rate sensor on a high-rate file draws ellipses larger than the path; give the noise per \
                 second (speed_noise_density) or per metre (sigma_v_per_m) instead",
                noise.sigma_v
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::{parse_text, Format, Trajectory};

    fn drive(trajectory: Trajectory) -> Drive {
        let t = (0..=trajectory.len()).map(|i| i as f64 * 0.1).collect();
        Drive::new("d", trajectory, t, "").unwrap()
    }

    #[test]
    fn a_pose_file_retraces_its_reference_and_is_warned_about() {
        // Four TUM poses along a curve: the steps are the poses' increments.
        let tum =
            "0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0.0998 0.995\n0.2 2 0.2 0 0 0 0.1987 0.980\n0.3 3 0.6 0 0 0 0.2955 0.955\n";
        let d = drive(parse_text(Format::Tum, tum, None).unwrap());
        assert!(steps_retrace_reference(&d));
        let w = meaningless_results(&[d], &NoiseSpec { sigma_v: 0.001, ..NoiseSpec::default() });
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].starts_with("d: its steps are its reference's own increments"), "{w:?}");
    }

    #[test]
    fn odometry_off_its_reference_is_not_and_a_large_sigma_v_is() {
        let tum = "0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n0.2 2 0 0 0 0 0 1\n";
        let mut t = parse_text(Format::Tum, tum, None).unwrap();
        // Odometry that reads 1 % long: it leaves the reference.
        t.v.iter_mut().for_each(|v| *v *= 1.01);
        let d = drive(t);
        assert!(!steps_retrace_reference(&d));
        assert!(meaningless_results(std::slice::from_ref(&d), &NoiseSpec { sigma_v: 1.0, ..NoiseSpec::default() })
            .is_empty());
        let w = meaningless_results(&[d], &NoiseSpec { sigma_v: 1.5, ..NoiseSpec::default() });
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].starts_with("sigma_v is 1.5 m per step, more than the median step of 1.010e0 m"), "{w:?}");
    }
}
