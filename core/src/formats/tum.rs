//! TUM RGB-D trajectories: `t x y z qx qy qz qw` a line, `#` comments and blank lines skipped.
//!
//! The ground plane is the request's `plane` (default: the plane of largest extent; x–y gives the
//! quaternion's yaw as the heading); the
//! conversion to steps is [`super::poses`]'. Times must increase strictly, since a file out of
//! order would otherwise turn into a path of jumps without any error.

use super::poses::{body_x, steps_on_plane, Frame, Kept, SpatialPose, TimedPoses};
use super::text::{parse_record, record_lines, Separator};
use super::{Format, FormatError, ReadOptions, ReadReport, Trajectory};

const FIELDS: [&str; 8] = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"];

/// Parse a TUM trajectory file (default options: repeated times refused, plane auto).
pub fn parse(data: &str) -> Result<Trajectory, FormatError> {
    parse_with(data, &ReadOptions::default()).map(|(t, _)| t)
}

/// Parse a TUM trajectory file under `options` (`on_bad_time`, `plane`).
pub fn parse_with(data: &str, options: &ReadOptions) -> Result<(Trajectory, ReadReport), FormatError> {
    let mut timed = TimedPoses::new(options.on_bad_time);
    let mut lines = Vec::new();
    for (line_no, line) in record_lines(data) {
        let [t, x, y, z, qx, qy, qz, qw] =
            parse_record(Format::Tum, line_no, line, Separator::Whitespace, &FIELDS, false)?;
        let forward = body_x(qw, qx, qy, qz)
            .ok_or_else(|| FormatError::new(Format::Tum, Some(line_no), "qw", "the quaternion is zero"))?;
        if timed.push(Format::Tum, line_no, "t", t, SpatialPose { p: [x, y, z], forward })? == Kept::New {
            lines.push(line_no);
        }
    }
    let (poses, times, dropped, merged) = timed.finish();
    let (mut trajectory, plane) =
        steps_on_plane(Format::Tum, Frame::ZUp, &poses, options.plane, |i| lines.get(i).copied())?;
    let origin = times.first().copied().unwrap_or(0.0);
    trajectory.t = Some(times.iter().map(|&t| t - origin).collect());
    let report =
        ReadReport { format: Some(Format::Tum), plane: Some(plane), dropped_records: dropped, merged_records: merged };
    Ok((trajectory, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::poses::tests::{assert_steps_match, poses_from_steps, synthetic_steps};
    use crate::formats::poses::PlanarPose;
    use crate::formats::{OnBadTime, Plane};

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
    fn a_repeated_time_is_refused_naming_the_option_or_dropped_or_merged() {
        let text = "0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n1 3 0 0 0 0 0 1\n2 4 0 0 0 0 0 1\n";
        let e = parse(text).unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (Some(3), "t"));
        assert!(e.to_string().contains("on_bad_time"), "{e}");
        let with = |on_bad_time| parse_with(text, &ReadOptions { on_bad_time, ..Default::default() });
        let (t, report) = with(OnBadTime::Drop).unwrap();
        assert_eq!((report.dropped_records, report.merged_records), (1, 0));
        assert_eq!(t.v, vec![1.0, 3.0]);
        assert_eq!(t.t, Some(vec![0.0, 1.0, 2.0]));
        let (t, report) = with(OnBadTime::Merge).unwrap();
        assert_eq!((report.dropped_records, report.merged_records), (0, 1));
        // x = 1 and x = 3 at t = 1 average to 2.
        assert_eq!(t.v, vec![2.0, 2.0]);
        // Merging joins equal times only: a time going back is still an error, and drop skips it.
        let back = "0 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n1 3 0 0 0 0 0 1\n3 2 0 0 0 0 0 1\n";
        let merge = ReadOptions { on_bad_time: OnBadTime::Merge, ..Default::default() };
        assert_eq!(parse_with(back, &merge).unwrap_err().line, Some(3));
        let (t, report) =
            parse_with(back, &ReadOptions { on_bad_time: OnBadTime::Drop, ..Default::default() }).unwrap();
        assert_eq!((t.v.clone(), report.dropped_records), (vec![1.0, 1.0], 1));
    }

    #[test]
    fn the_plane_is_the_one_of_largest_extent_unless_named() {
        // Body x along world x throughout; the positions spread 3 m in x, 2 m in z, none in y.
        let text = "0 0 5 0 0 0 0 1\n1 1 5 0 0 0 0 1\n2 1 5 2 0 0 0 1\n3 3 5 2 0 0 0 1\n";
        let on = |plane| parse_with(text, &ReadOptions { plane, ..Default::default() });
        let (auto, report) = on(Plane::Auto).unwrap();
        assert_eq!(report.plane, Some(Plane::Xz));
        // x–z in a z-up frame: X along z, Y along x; the path is 1 + 2 + 2 m and faces +Y.
        assert!((auto.v.iter().sum::<f64>() - 5.0).abs() < 1e-12, "{:?}", auto.v);
        assert!((auto.initial_heading.unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let (xy, report) = on(Plane::Xy).unwrap();
        assert_eq!(report.plane, Some(Plane::Xy));
        assert!((xy.v.iter().sum::<f64>() - 3.0).abs() < 1e-12, "{:?}", xy.v);
        assert_eq!(xy.initial_heading, Some(0.0));
        // On y–z the body faces along the normal: no heading, named by line and option.
        let e = on(Plane::Yz).unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (Some(1), "plane"));
        assert!(e.to_string().contains("yz"), "{e}");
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
