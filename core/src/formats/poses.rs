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

use super::{Format, FormatError, OnBadTime, Plane, ReferenceTrack, Trajectory};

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

/// A pose in 3-D before it is put on a ground plane: position (m) and the direction the body
/// faces (any length; TUM and EuRoC: the body's x axis, KITTI: the camera's optical axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpatialPose {
    pub p: [f64; 3],
    pub forward: [f64; 3],
}

/// How a format's frame is oriented, which fixes the sign of each plane's normal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// z up (TUM, EuRoC): native plane x–y.
    ZUp,
    /// KITTI's camera frame, y down: native plane x–z, seen from above (−y).
    CameraYDown,
}

impl Frame {
    fn native(self) -> Plane {
        match self {
            Self::ZUp => Plane::Xy,
            Self::CameraYDown => Plane::Xz,
        }
    }

    /// The plane's axes (X, Y) as 3-D unit vectors. Each pair is right-handed about the plane's
    /// normal; the normal points up where the frame's up axis is the normal (KITTI x–z: X = z
    /// forward, Y = −x left, normal −y), and along the positive remaining axis otherwise.
    fn basis(self, plane: Plane) -> ([f64; 3], [f64; 3]) {
        match (self, plane) {
            (Self::CameraYDown, Plane::Xz) => ([0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]),
            (_, Plane::Xz) => ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
            (_, Plane::Yz) => ([0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
            (_, Plane::Xy | Plane::Auto) => ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        }
    }
}

/// The plane of largest extent: the axis along which the positions spread least is its
/// normal (ties go to the format's native plane).
pub fn auto_plane(frame: Frame, poses: &[SpatialPose]) -> Plane {
    let extent = |k: usize| {
        let (lo, hi) =
            poses.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.p[k]), hi.max(p.p[k])));
        if poses.is_empty() {
            0.0
        } else {
            hi - lo
        }
    };
    let normal_of = |plane: Plane| match plane {
        Plane::Xz => 1,
        Plane::Yz => 0,
        _ => 2,
    };
    let native = frame.native();
    let mut best = native;
    for plane in [Plane::Xy, Plane::Xz, Plane::Yz] {
        if extent(normal_of(plane)) < extent(normal_of(best)) {
            best = plane;
        }
    }
    best
}

/// Put 3-D poses on `plane` (auto: [`auto_plane`]); returns the planar poses and the plane used.
/// A pose facing along the plane's normal has no heading on it: an error naming its index.
pub fn project(frame: Frame, poses: &[SpatialPose], plane: Plane) -> Result<(Vec<PlanarPose>, Plane), usize> {
    let plane = if plane == Plane::Auto { auto_plane(frame, poses) } else { plane };
    let (u, w) = frame.basis(plane);
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut out = Vec::with_capacity(poses.len());
    for (i, pose) in poses.iter().enumerate() {
        let norm = dot(&pose.forward, &pose.forward).sqrt();
        let (fu, fw) = (dot(&pose.forward, &u), dot(&pose.forward, &w));
        if fu.hypot(fw) <= 1e-6 * norm {
            return Err(i);
        }
        out.push(PlanarPose { x: dot(&pose.p, &u), y: dot(&pose.p, &w), yaw: fw.atan2(fu) });
    }
    Ok((out, plane))
}

/// Poses read with their times under an [`OnBadTime`] policy: a record whose time is not after
/// the previous kept one is an error, dropped, or (same time only) averaged into it.
pub(crate) struct TimedPoses {
    policy: OnBadTime,
    pub poses: Vec<SpatialPose>,
    pub times: Vec<f64>,
    counts: Vec<u32>,
    pub dropped: usize,
    pub merged: usize,
}

/// What [`TimedPoses::push`] did with a record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kept {
    New,
    Dropped,
    Merged,
}

impl TimedPoses {
    pub fn new(policy: OnBadTime) -> Self {
        Self { policy, poses: Vec::new(), times: Vec::new(), counts: Vec::new(), dropped: 0, merged: 0 }
    }

    pub fn push(
        &mut self,
        format: Format,
        line_no: usize,
        field: &str,
        t: f64,
        pose: SpatialPose,
    ) -> Result<Kept, FormatError> {
        if let Some(&prev) = self.times.last() {
            if t <= prev {
                let error = |why: String| Err(FormatError::new(format, Some(line_no), field, why));
                return match self.policy {
                    OnBadTime::Error => error(format!(
                        "time {t} is not after the previous record's {prev}; set on_bad_time to drop (skip such \
                         records) or merge (average records with the same time) to read through it"
                    )),
                    OnBadTime::Drop => {
                        self.dropped += 1;
                        Ok(Kept::Dropped)
                    }
                    OnBadTime::Merge if t == prev => {
                        // Running sums; divided by the count in `finish`.
                        let (last, n) =
                            (self.poses.last_mut().expect("a previous pose"), self.counts.last_mut().expect("a count"));
                        for k in 0..3 {
                            last.p[k] += pose.p[k];
                            last.forward[k] += pose.forward[k];
                        }
                        *n += 1;
                        self.merged += 1;
                        Ok(Kept::Merged)
                    }
                    OnBadTime::Merge => error(format!(
                        "time {t} goes back from the previous record's {prev}; merge joins only records with \
                         the same time: set on_bad_time to drop"
                    )),
                };
            }
        }
        self.poses.push(pose);
        self.times.push(t);
        self.counts.push(1);
        Ok(Kept::New)
    }

    /// The poses, merged ones averaged (the forward directions are summed, which averages the
    /// heading of nearly equal directions).
    pub fn finish(mut self) -> (Vec<SpatialPose>, Vec<f64>, usize, usize) {
        for (pose, &n) in self.poses.iter_mut().zip(&self.counts) {
            if n > 1 {
                for k in 0..3 {
                    pose.p[k] /= f64::from(n);
                }
            }
        }
        (self.poses, self.times, self.dropped, self.merged)
    }
}

/// Project, then convert: the end of every pose parser. `index_line` maps a pose index to its
/// line for an error.
pub(crate) fn steps_on_plane(
    format: Format,
    frame: Frame,
    poses: &[SpatialPose],
    plane: Plane,
    index_line: impl Fn(usize) -> Option<usize>,
) -> Result<(Trajectory, Plane), FormatError> {
    let (planar, plane) = project(frame, poses, plane).map_err(|i| {
        FormatError::new(
            format,
            index_line(i),
            "plane",
            format!("the pose faces along the normal of the {} plane, so it has no heading on it", plane.name()),
        )
    })?;
    Ok((steps_from_poses(format, &planar)?, plane))
}

/// The body's x axis in the world frame, `R·(1, 0, 0)` of the quaternion, its norm kept (any
/// scale is fine for a direction). Its yaw on the x–y plane is [`yaw_from_quaternion`]'s.
/// `None` for a (near-)zero quaternion.
pub fn body_x(w: f64, x: f64, y: f64, z: f64) -> Option<[f64; 3]> {
    let norm2 = w * w + x * x + y * y + z * z;
    (norm2 > 1e-12).then_some([w * w + x * x - y * y - z * z, 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)])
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
