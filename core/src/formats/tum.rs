//! TUM RGB-D trajectories: `t x y z qx qy qz qw` a line, `#` comments and blank lines skipped.
//!
//! The ground plane is the file's x–y plane and the heading is the quaternion's yaw; the
//! conversion to steps is [`super::poses`]'. Times must increase strictly, since a file out of
//! order would otherwise turn into a path of jumps without any error.

use super::poses::{steps_from_poses, yaw_from_quaternion, PlanarPose};
use super::text::{parse_record, record_lines, require_increasing, Separator};
use super::{Format, FormatError, Trajectory};

const FIELDS: [&str; 8] = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"];

/// Parse a TUM trajectory file.
pub fn parse(data: &str) -> Result<Trajectory, FormatError> {
    let mut poses = Vec::new();
    let mut times = Vec::new();
    let mut previous_t = None;
    for (line_no, line) in record_lines(data) {
        let [t, x, y, _z, qx, qy, qz, qw] =
            parse_record(Format::Tum, line_no, line, Separator::Whitespace, &FIELDS, false)?;
        require_increasing(Format::Tum, line_no, "t", previous_t, t)?;
        previous_t = Some(t);
        times.push(t);
        let yaw = yaw_from_quaternion(qw, qx, qy, qz)
            .ok_or_else(|| FormatError::new(Format::Tum, Some(line_no), "qw", "the quaternion is zero"))?;
        poses.push(PlanarPose { x, y, yaw });
    }
    let mut trajectory = steps_from_poses(Format::Tum, &poses)?;
    let origin = times[0];
    trajectory.t = Some(times.iter().map(|&t| t - origin).collect());
    Ok(trajectory)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::poses::tests::{assert_steps_match, poses_from_steps, synthetic_steps};

    /// Write poses as a TUM file, the rotation as a pure yaw quaternion.
    fn write_tum(poses: &[PlanarPose]) -> String {
        let mut out = String::from("# timestamp tx ty tz qx qy qz qw\n");
        for (i, p) in poses.iter().enumerate() {
            let (qz, qw) = ((p.yaw / 2.0).sin(), (p.yaw / 2.0).cos());
            out += &format!("{} {:e} {:e} 1.5 0 0 {qz:e} {qw:e}\n", 100.0 + 0.01 * i as f64, p.x, p.y);
        }
        out
    }

    #[test]
    fn round_trip_reproduces_the_steps() {
        let steps = synthetic_steps();
        let poses = poses_from_steps(PlanarPose { x: 0.5, y: 2.0, yaw: 1.0 }, &steps);
        let t = parse(&write_tum(&poses)).unwrap();
        assert_steps_match(&t, &steps, 1e-9);
        assert!((t.initial_heading.unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn errors_name_line_and_field() {
        let good = "# c\n1 0 0 0 0 0 0 1\n";
        let cases = [
            (format!("{good}2 1 0 0 0 0 0\n"), 3, "qw"),
            (format!("{good}2 1 0 0 0 0 0 1 9\n"), 3, "line"),
            (format!("{good}2 1 zero 0 0 0 0 1\n"), 3, "y"),
            (format!("{good}2 1 0 0 0 0 0 NaN\n"), 3, "qw"),
            (format!("{good}2 inf 0 0 0 0 0 1\n"), 3, "x"),
            (format!("{good}\n1 1 0 0 0 0 0 1\n"), 4, "t"),
            (format!("{good}2 1 0 0 0 0 0 0\n"), 3, "qw"),
        ];
        for (text, line, field) in cases {
            let e = parse(&text).unwrap_err();
            assert_eq!((e.line, e.field.as_str(), e.format), (Some(line), field, Format::Tum), "{text:?}: {e}");
        }
        let e = parse(good).unwrap_err();
        assert_eq!(e.field, "data");
    }
}
