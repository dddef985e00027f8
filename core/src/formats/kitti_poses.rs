//! KITTI odometry poses: 12 numbers a line, the row-major 3×4 pose `[R | t]` of the left camera
//! in the first camera's frame (camera axes: x right, y down, z forward).
//!
//! **Ground plane.** The vehicle drives in the camera's x–z plane (what `plane: auto` finds for a
//! drive; `xy` and `yz` are there for other rigs). Driftcast's plane is
//! right-handed with z up, forward motion at zero rotation along +X and left turns positive, so
//! `X = t_z` (forward), `Y = −t_x` (left); up is `−y`, and `X × Y = z × (−x) = −y` checks the
//! handedness. The heading is the direction of the camera's optical axis, the third column of
//! `R`, `(R02, R12, R22)` in camera coordinates, projected the same way: `yaw = atan2(−R02, R22)`.
//! (A yaw ψ to the left is a rotation by −ψ about the camera's y axis, whose third column is
//! `(−sin ψ, 0, cos ψ)`, giving back ψ.) Conversion to steps is [`super::poses`]'.

use super::poses::{steps_on_plane, Frame, SpatialPose};
use super::text::{parse_record, record_lines, require_increasing, Separator};
use super::{Format, FormatError, Plane, ReadOptions, ReadReport, Trajectory};

const FIELDS: [&str; 12] = ["r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21", "r22", "tz"];

/// Parse a KITTI odometry pose file (default options).
pub fn parse(data: &str) -> Result<Trajectory, FormatError> {
    parse_with_times(data, None)
}

/// Parse a poses file with, optionally, the sequence's `times.txt` (default options).
pub fn parse_with_times(data: &str, times: Option<&str>) -> Result<Trajectory, FormatError> {
    parse_with(data, times, &ReadOptions::default()).map(|(t, _)| t)
}

/// Parse a poses file with, optionally, the sequence's `times.txt` (KITTI odometry: one time in
/// seconds a line, one line per pose), on `options.plane`. The times must increase and match the
/// poses one to one.
pub fn parse_with(
    data: &str,
    times: Option<&str>,
    options: &ReadOptions,
) -> Result<(Trajectory, ReadReport), FormatError> {
    let (mut trajectory, plane) = parse_poses(data, options.plane)?;
    if let Some(times) = times {
        let mut t = Vec::new();
        let mut previous = None;
        for (line_no, line) in record_lines(times) {
            let [value] = parse_record(Format::KittiPoses, line_no, line, Separator::Whitespace, &["times"], false)?;
            require_increasing(Format::KittiPoses, line_no, "times", previous, value)?;
            previous = Some(value);
            t.push(value);
        }
        if t.len() != trajectory.len() + 1 {
            return Err(FormatError::new(
                Format::KittiPoses,
                None,
                "times",
                format!("{} times for {} poses: give one time per pose", t.len(), trajectory.len() + 1),
            ));
        }
        let origin = t[0];
        trajectory.t = Some(t.iter().map(|x| x - origin).collect());
    }
    Ok((trajectory, ReadReport { format: Some(Format::KittiPoses), plane: Some(plane), ..Default::default() }))
}

fn parse_poses(data: &str, plane: Plane) -> Result<(Trajectory, Plane), FormatError> {
    let mut poses = Vec::new();
    let mut lines = Vec::new();
    for (line_no, line) in record_lines(data) {
        let [_, _, r02, tx, _, _, r12, ty, _, _, r22, tz] =
            parse_record(Format::KittiPoses, line_no, line, Separator::Whitespace, &FIELDS, false)?;
        // The heading is the optical axis, the rotation's third column.
        poses.push(SpatialPose { p: [tx, ty, tz], forward: [r02, r12, r22] });
        lines.push(line_no);
    }
    steps_on_plane(Format::KittiPoses, Frame::CameraYDown, &poses, plane, |i| lines.get(i).copied())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::poses::tests::{assert_steps_match, poses_from_steps, synthetic_steps};
    use crate::formats::poses::PlanarPose;

    /// Write planar poses as KITTI camera poses: rotation by −yaw about camera y, a small height
    /// change in y (which must be ignored), `t = (−Y, y, X)`.
    fn write_kitti(poses: &[PlanarPose]) -> String {
        let mut out = String::new();
        for (i, p) in poses.iter().enumerate() {
            let (c, s) = (p.yaw.cos(), p.yaw.sin());
            let height = 0.01 * i as f64;
            out += &format!("{c:e} 0 {:e} {:e} 0 1 0 {height:e} {s:e} 0 {c:e} {:e}\n", -s, -p.y, p.x);
        }
        out
    }

    #[test]
    fn round_trip_reproduces_the_steps() {
        let steps = synthetic_steps();
        let poses = poses_from_steps(PlanarPose { x: 0.0, y: 0.0, yaw: 0.0 }, &steps);
        let t = parse(&write_kitti(&poses)).unwrap();
        assert_steps_match(&t, &steps, 1e-9);
    }

    #[test]
    fn a_left_turn_is_positive_yaw_and_positive_y() {
        // Hand-written camera poses for a car driving forward, then turning left by 0.1 rad per
        // frame along a circle: the camera moves to its own −x (left) and rotates by a negative
        // angle about its y (down) axis.
        let mut text = String::from("1 0 0 0 0 1 0 0 0 0 1 0\n");
        for k in 1..=5 {
            let a = 0.1 * k as f64;
            let (c, s) = (a.cos(), a.sin());
            let (tx, tz) = (-(1.0 - c) * 10.0, 10.0 * s); // radius 10 m, centre at camera x = −10
            text += &format!("{c} 0 {} {tx} 0 1 0 0 {s} 0 {c} {tz}\n", -s);
        }
        let t = parse(&text).unwrap();
        assert!(t.theta.iter().all(|th| (th - 0.1).abs() < 1e-12), "{:?}", t.theta);
        let reference = t.reference.unwrap();
        assert!(reference.x[1] > 0.9 && reference.y[1] > 0.0 && reference.y[5] > reference.y[4]);
        // Along a circle the course is half a step behind the heading: beta = −0.05.
        assert!(t.beta.iter().all(|b| (b + 0.05).abs() < 1e-12), "{:?}", t.beta);
    }

    #[test]
    fn errors_name_line_and_field() {
        let good = "1 0 0 0 0 1 0 0 0 0 1 0\n";
        let cases = [
            (format!("{good}1 0 0 0 0 1 0 0 0 0 1\n"), 2, "tz"),
            (format!("{good}1 0 0 0 0 1 0 0 0 0 1 0 0\n"), 2, "line"),
            (format!("{good}1 0 0 x 0 1 0 0 0 0 1 0\n"), 2, "tx"),
            (format!("{good}1 0 0 0 0 1 0 0 0 0 1 -inf\n"), 2, "tz"),
            // The optical axis along y, the normal of the x–z plane: no heading there.
            (format!("{good}1 0 0 0 0 0 1 0 0 -1 0 0\n"), 2, "plane"),
        ];
        for (text, line, field) in cases {
            let e = parse(&text).unwrap_err();
            assert_eq!((e.line, e.field.as_str(), e.format), (Some(line), field, Format::KittiPoses), "{text:?}: {e}");
        }
        assert_eq!(parse(good).unwrap_err().field, "data");
    }
}
