//! EuRoC MAV ground truth (`state_groundtruth_estimate0/data.csv`): `#` header line(s), then
//! `timestamp_ns, px, py, pz, qw, qx, qy, qz, vx, vy, vz, …` — note the quaternion is w first.
//!
//! Only the pose columns are read (the velocity and bias columns may be present or not); the
//! ground plane is the request's `plane` (default: of largest extent; z is up in EuRoC's Vicon/Leica frame) and the heading is
//! the body quaternion's yaw. Conversion to steps is [`super::poses`]'.

use super::poses::{body_x, steps_on_plane, Frame, Kept, SpatialPose, TimedPoses};
use super::text::{parse_record, record_lines, Separator};
use super::{Format, FormatError, ReadOptions, ReadReport, Trajectory};

const FIELDS: [&str; 8] = ["timestamp", "px", "py", "pz", "qw", "qx", "qy", "qz"];

/// Parse a EuRoC ground-truth CSV file (default options).
pub fn parse(data: &str) -> Result<Trajectory, FormatError> {
    parse_with(data, &ReadOptions::default()).map(|(t, _)| t)
}

/// Parse a EuRoC ground-truth CSV file under `options` (`on_bad_time`, `plane`).
pub fn parse_with(data: &str, options: &ReadOptions) -> Result<(Trajectory, ReadReport), FormatError> {
    let mut timed = TimedPoses::new(options.on_bad_time);
    let mut stamps: Vec<Option<i64>> = Vec::new();
    let mut lines = Vec::new();
    for (line_no, line) in record_lines(data) {
        let [t, x, y, z, qw, qx, qy, qz] = parse_record(Format::Euroc, line_no, line, Separator::Comma, &FIELDS, true)?;
        let forward = body_x(qw, qx, qy, qz)
            .ok_or_else(|| FormatError::new(Format::Euroc, Some(line_no), "qw", "the quaternion is zero"))?;
        // Nanosecond stamps (~1.4e18) are exact to 256 ns in an f64: plenty to check ordering.
        if timed.push(Format::Euroc, line_no, "timestamp", t, SpatialPose { p: [x, y, z], forward })? == Kept::New {
            // The pose times come from the integer nanoseconds where the file has them (an f64
            // holds 1.4e18 ns only to 256 ns, 5e-5 of a 5 ms step), else from the parsed number.
            let first = line.split(',').next().unwrap_or("").trim();
            stamps.push(first.parse::<i64>().ok());
            lines.push(line_no);
        }
    }
    let (poses, float_stamps, dropped, merged) = timed.finish();
    let (mut trajectory, plane) =
        steps_on_plane(Format::Euroc, Frame::ZUp, &poses, options.plane, |i| lines.get(i).copied())?;
    trajectory.t = Some(match stamps.iter().copied().collect::<Option<Vec<i64>>>() {
        // i64 differences taken in i128 cannot overflow.
        Some(ints) => ints.iter().map(|&s| (i128::from(s) - i128::from(ints[0])) as f64 * 1e-9).collect(),
        None => float_stamps.iter().map(|&s| (s - float_stamps[0]) * 1e-9).collect(),
    });
    let report = ReadReport {
        format: Some(Format::Euroc),
        plane: Some(plane),
        dropped_records: dropped,
        merged_records: merged,
    };
    Ok((trajectory, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::poses::tests::{assert_steps_match, poses_from_steps, synthetic_steps};
    use crate::formats::poses::PlanarPose;

    /// Write poses as a EuRoC CSV with all 17 columns; the attitude is a yaw plus a small roll,
    /// which must not change the yaw read back.
    fn write_euroc(poses: &[PlanarPose]) -> String {
        let mut out = String::from("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], …\n");
        let (roll_c, roll_s) = (0.05_f64.cos(), 0.05_f64.sin());
        for (i, p) in poses.iter().enumerate() {
            // q = q_yaw ⊗ q_roll (z-y-x order: yaw applied last).
            let (c, s) = ((p.yaw / 2.0).cos(), (p.yaw / 2.0).sin());
            let (qw, qx, qy, qz) = (c * roll_c, c * roll_s, s * roll_s, s * roll_c);
            let t = 1_403_715_524_907_143_168_u64 + 5_000_000 * i as u64;
            out += &format!("{t},{:e},{:e},0.9,{qw:e},{qx:e},{qy:e},{qz:e},0,0,0,0,0,0,0,0,0\n", p.x, p.y);
        }
        out
    }

    #[test]
    fn round_trip_reproduces_the_steps() {
        let steps = synthetic_steps();
        let poses = poses_from_steps(PlanarPose { x: -1.0, y: 0.0, yaw: -2.5 }, &steps);
        let t = parse(&write_euroc(&poses)).unwrap();
        assert_steps_match(&t, &steps, 1e-9);
    }

    #[test]
    fn errors_name_line_and_field() {
        let good = "#timestamp,px\n1,0,0,0,1,0,0,0\n";
        let cases = [
            (format!("{good}2,1,0,0,1,0,0\n"), 3, "qz"),
            (format!("{good}2,1,0,0,w,0,0,0\n"), 3, "qw"),
            (format!("{good}2,1,,0,1,0,0,0\n"), 3, "py"),
            (format!("{good}1,1,0,0,1,0,0,0\n"), 3, "timestamp"),
            (format!("{good}2,1,0,0,0,0,0,0\n"), 3, "qw"),
            (format!("{good}2,1,0,0,1,0,0,inf\n"), 3, "qz"),
        ];
        for (text, line, field) in cases {
            let e = parse(&text).unwrap_err();
            assert_eq!((e.line, e.field.as_str(), e.format), (Some(line), field, Format::Euroc), "{text:?}: {e}");
        }
    }
}
