//! Planar poses (x, y, yaw) to odometry steps: the one conversion behind the KITTI-poses, TUM
//! and EuRoC parsers, which differ only in how they read a line and project it to the plane.
//!
//! For step i (pose i−1 → pose i):
//! * `v_i`     = planar distance between the two positions (never negative),
//! * `theta_i` = `wrap(yaw_i − yaw_{i−1})`,
//! * `beta_i`  = `wrap(course_i − yaw_i)`, `course_i = atan2(dy, dx)` of the step.
//!
//! With `initial_heading = yaw_0` this makes the model's course `phi_i = yaw_0 + Σθ + β_i` equal
//! the step's course (mod 2π), so dead-reckoning the steps reproduces the positions exactly.
//!
//! **Short steps.** Below [`MIN_COURSE_STEP_M`] the direction of a step is noise (or undefined at
//! zero), so `beta` is 0 there. The threshold is 0.1 mm, the print resolution of the coarsest
//! file we read (TUM: 4 decimals). Its choice hardly matters for positions: a wrong slip moves a
//! step's end point by at most `v·|Δβ|`, under 0.1 mm for every step it applies to.
//!
//! **Reversing.** A vehicle backing up moves against its axis, so `beta ≈ ±π`. That is kept:
//! the motion model allows any slip and the positions stay exact. A consumer that treats
//! `beta` as a small slip angle should look for `|beta| > π/2`.

use super::{Format, FormatError, ReferenceTrack, Trajectory};

/// Steps shorter than this (m) get `beta = 0` (see the module docs).
pub const MIN_COURSE_STEP_M: f64 = 1e-4;

/// A pose projected to the ground plane: position (m) and yaw (rad, counter-clockwise from +x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Wrap an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let r = a.rem_euclid(std::f64::consts::TAU);
    if r > std::f64::consts::PI {
        r - std::f64::consts::TAU
    } else {
        r
    }
}

/// Yaw (rad) of a rotation given as a quaternion: the z angle of its z-y-x Euler decomposition,
/// `atan2(2(w z + x y), w² + x² − y² − z²)`. That is the usual `1 − 2(y² + z²)` form with the
/// norm kept, so a slightly non-unit quaternion (files print 4–6 decimals) needs no
/// normalising. `None` for a (near-)zero quaternion, which is no rotation at all.
pub fn yaw_from_quaternion(w: f64, x: f64, y: f64, z: f64) -> Option<f64> {
    let norm2 = w * w + x * x + y * y + z * z;
    (norm2 > 1e-12).then(|| (2.0 * (w * z + x * y)).atan2(w * w + x * x - y * y - z * z))
}

/// Convert a pose sequence to steps plus the reference track (positions relative to the first).
/// `format` only labels the error for fewer than two poses.
pub fn steps_from_poses(format: Format, poses: &[PlanarPose]) -> Result<Trajectory, FormatError> {
    let Some(first) = poses.first().filter(|_| poses.len() >= 2) else {
        return Err(FormatError::new(
            format,
            None,
            "data",
            format!("need at least 2 poses to make a step, found {}", poses.len()),
        ));
    };
    let n = poses.len() - 1;
    let (mut v, mut theta, mut beta) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for pair in poses.windows(2) {
        let (prev, cur) = (pair[0], pair[1]);
        let (dx, dy) = (cur.x - prev.x, cur.y - prev.y);
        let distance = dx.hypot(dy);
        v.push(distance);
        theta.push(wrap_angle(cur.yaw - prev.yaw));
        beta.push(if distance < MIN_COURSE_STEP_M { 0.0 } else { wrap_angle(dy.atan2(dx) - cur.yaw) });
    }
    let reference = ReferenceTrack {
        x: poses.iter().map(|p| p.x - first.x).collect(),
        y: poses.iter().map(|p| p.y - first.y).collect(),
        fix_quality: None,
        sd: None,
        heading: Some(poses.iter().map(|p| p.yaw).collect()),
        t: None,
    };
    Ok(Trajectory {
        v,
        theta,
        beta,
        initial_heading: Some(first.yaw),
        reference: Some(reference),
        ..Default::default()
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Dead-reckon steps from `psi0` (docs/math.md §1) and return every point, start included.
    pub(crate) fn dead_reckon(t: &Trajectory, psi0: f64) -> Vec<(f64, f64)> {
        let (mut x, mut y, mut psi) = (0.0, 0.0, psi0);
        let mut points = vec![(0.0, 0.0)];
        for i in 0..t.len() {
            psi += t.theta[i];
            let phi = psi + t.beta[i];
            x += t.v[i] * phi.cos();
            y += t.v[i] * phi.sin();
            points.push((x, y));
        }
        points
    }

    /// Poses driven by known steps from (x0, y0, yaw0): the inverse of [`steps_from_poses`].
    pub(crate) fn poses_from_steps(start: PlanarPose, steps: &[(f64, f64, f64)]) -> Vec<PlanarPose> {
        let mut poses = vec![start];
        let mut p = start;
        for &(v, theta, beta) in steps {
            p.yaw += theta;
            p.x += v * (p.yaw + beta).cos();
            p.y += v * (p.yaw + beta).sin();
            poses.push(p);
        }
        poses
    }

    /// A left-curving drive with slip, a sharp right turn, and a stop (zero-length step).
    pub(crate) fn synthetic_steps() -> Vec<(f64, f64, f64)> {
        let mut steps: Vec<_> = (0..40).map(|i| (1.0 + 0.05 * i as f64, 0.03, 0.01 * (i as f64 * 0.3).sin())).collect();
        steps.push((0.8, -1.2, -0.02));
        steps.push((0.0, 0.0, 0.0));
        steps.extend((0..10).map(|_| (0.5, 0.1, 0.0)));
        steps
    }

    pub(crate) fn assert_steps_match(t: &Trajectory, steps: &[(f64, f64, f64)], tol: f64) {
        assert_eq!(t.len(), steps.len());
        for (i, &(v, theta, beta)) in steps.iter().enumerate() {
            assert!((t.v[i] - v).abs() < tol, "v[{i}] = {} vs {v}", t.v[i]);
            assert!((t.theta[i] - theta).abs() < tol, "theta[{i}] = {} vs {theta}", t.theta[i]);
            assert!((t.beta[i] - beta).abs() < tol, "beta[{i}] = {} vs {beta}", t.beta[i]);
        }
    }

    #[test]
    fn wrap_angle_range_is_half_open() {
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-15);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-15);
        assert_eq!(wrap_angle(0.25), 0.25);
    }

    #[test]
    fn steps_round_trip_through_poses() {
        let steps = synthetic_steps();
        let start = PlanarPose { x: 3.0, y: -2.0, yaw: 3.0 };
        let t = steps_from_poses(Format::Tum, &poses_from_steps(start, &steps)).unwrap();
        assert_steps_match(&t, &steps, 1e-9);
        assert_eq!(t.initial_heading, Some(3.0));
    }

    #[test]
    fn dead_reckoning_the_steps_reproduces_the_reference() {
        let poses = poses_from_steps(PlanarPose { x: 1.0, y: 1.0, yaw: -2.0 }, &synthetic_steps());
        let t = steps_from_poses(Format::Tum, &poses).unwrap();
        let reference = t.reference.as_ref().unwrap();
        assert_eq!(reference.x.len(), t.len() + 1);
        assert_eq!((reference.x[0], reference.y[0]), (0.0, 0.0));
        for (i, (x, y)) in dead_reckon(&t, t.initial_heading.unwrap()).into_iter().enumerate() {
            assert!((x - reference.x[i]).abs() < 1e-9 && (y - reference.y[i]).abs() < 1e-9, "point {i}");
        }
    }

    #[test]
    fn reversing_gives_slip_near_pi_and_still_reproduces_positions() {
        let poses = [PlanarPose { x: 0.0, y: 0.0, yaw: 0.0 }, PlanarPose { x: -1.0, y: 0.01, yaw: 0.0 }];
        let t = steps_from_poses(Format::KittiPoses, &poses).unwrap();
        assert!((t.beta[0].abs() - PI).abs() < 0.02, "beta = {}", t.beta[0]);
        let end = dead_reckon(&t, 0.0)[1];
        assert!((end.0 + 1.0).abs() < 1e-12 && (end.1 - 0.01).abs() < 1e-12);
    }

    #[test]
    fn quaternion_yaw_matches_a_pure_z_rotation_and_ignores_scale() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.9] {
            let (w, z) = ((yaw / 2.0_f64).cos(), (yaw / 2.0_f64).sin());
            assert!((yaw_from_quaternion(w, 0.0, 0.0, z).unwrap() - yaw).abs() < 1e-12);
            assert!((yaw_from_quaternion(3.0 * w, 0.0, 0.0, 3.0 * z).unwrap() - yaw).abs() < 1e-12);
        }
        assert_eq!(yaw_from_quaternion(0.0, 0.0, 0.0, 0.0), None);
    }

    #[test]
    fn too_few_poses_is_an_error() {
        let one = [PlanarPose { x: 0.0, y: 0.0, yaw: 0.0 }];
        assert!(steps_from_poses(Format::Tum, &one).is_err());
        assert!(steps_from_poses(Format::Tum, &[]).is_err());
    }
}
