//! The parsers on real files: the slices shipped in `tests/data/` (see its README for sources
//! and licences), and, when present, every KITTI drive in the shared data folder.
//!
//! The main check is the one from the issue: dead-reckon a KITTI drive's OXTS odometry from
//! its initial yaw and compare the end point with the drive's own GPS track. Both come from the
//! same navigation unit, so they should agree to well under 2 % of the distance — unless the
//! parser mixes up an axis, a sign, a unit or the time base.

use std::f64::consts::PI;
use std::fs;
use std::path::{Path, PathBuf};

use driftcast::formats::{self, kitti_oxts, poses::wrap_angle, Format, Plane, ReadOptions, Trajectory};

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

fn read(path: &Path) -> String {
    fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A drive shipped as `<drive>.oxts.txt` + `<drive>.timestamps.txt`.
fn shipped_drive(drive: &str) -> Trajectory {
    let dir = data_dir().join("kitti-oxts");
    let data = read(&dir.join(format!("{drive}.oxts.txt")));
    let timestamps = read(&dir.join(format!("{drive}.timestamps.txt")));
    formats::parse_text(Format::KittiOxts, &data, Some(&timestamps)).unwrap_or_else(|e| panic!("{drive}: {e}"))
}

/// Dead-reckoned end point (docs/math.md §1) from the trajectory's initial heading.
fn dead_reckoned_end(t: &Trajectory) -> (f64, f64) {
    let (mut x, mut y, mut psi) = (0.0, 0.0, t.initial_heading.unwrap_or(0.0));
    for i in 0..t.len() {
        psi += t.theta[i];
        x += t.v[i] * (psi + t.beta[i]).cos();
        y += t.v[i] * (psi + t.beta[i]).sin();
    }
    (x, y)
}

fn path_length(t: &Trajectory) -> f64 {
    t.v.iter().map(|v| v.abs()).sum()
}

/// `|dead-reckoned end − GPS end| / path length`, or `None` for a drive under 20 m.
fn end_point_error_ratio(t: &Trajectory) -> Option<f64> {
    let length = path_length(t);
    if length < 20.0 {
        return None;
    }
    let reference = t.reference.as_ref().expect("OXTS has a GPS track");
    let (x, y) = dead_reckoned_end(t);
    let (gx, gy) = (*reference.x.last().unwrap(), *reference.y.last().unwrap());
    Some((x - gx).hypot(y - gy) / length)
}

/// The files' own east/north velocities `(ve, vn)` per frame, read straight from the frame lines
/// (fields 8 and 7), independent of the parser's yaw/slip handling.
fn raw_enu_velocities(frame_lines: &str) -> Vec<(f64, f64)> {
    frame_lines
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            (v[7], v[6])
        })
        .collect()
}

/// `|∫(ve, vn) dt − GPS end| / path length`: how well the data agree with themselves, with
/// the trapezoid over the same time steps (`dt = v / mean vf` is not robust, so take the
/// times from the parsed steps' source, the timestamps).
fn enu_end_error_ratio(t: &Trajectory, enu: &[(f64, f64)], times: &[f64]) -> f64 {
    let (mut x, mut y) = (0.0, 0.0);
    for i in 1..enu.len() {
        let dt = times[i] - times[i - 1];
        x += 0.5 * (enu[i - 1].0 + enu[i].0) * dt;
        y += 0.5 * (enu[i - 1].1 + enu[i].1) * dt;
    }
    let reference = t.reference.as_ref().unwrap();
    let (gx, gy) = (*reference.x.last().unwrap(), *reference.y.last().unwrap());
    (x - gx).hypot(y - gy) / path_length(t)
}

/// Seconds of each `timestamps.txt` line from the first, with a plain `HH:MM:SS.f` reading
/// (the KITTI drives do not cross midnight).
fn seconds_of_day(timestamps: &str) -> Vec<f64> {
    timestamps
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let hms: Vec<f64> = l.split(' ').nth(1).unwrap().split(':').map(|x| x.parse().unwrap()).collect();
            hms[0] * 3600.0 + hms[1] * 60.0 + hms[2]
        })
        .collect()
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// The drive whose GPS loses its fix: its reference is not ground truth.
const GPS_LOST_DRIVE: &str = "2011_09_26_drive_0093_sync";

#[test]
fn shipped_oxts_drives_end_where_their_gps_ends() {
    let mut ratios = Vec::new();
    for drive in ["2011_09_26_drive_0001_sync", "2011_09_30_drive_0033_sync"] {
        let t = shipped_drive(drive);
        let ratio = end_point_error_ratio(&t).expect("a moving drive");
        println!("{drive}: path {:.1} m, end error {:.3} %", path_length(&t), 100.0 * ratio);
        assert!(ratio < 0.02, "{drive}: end error {:.2} % of the path", 100.0 * ratio);
        ratios.push(ratio);
    }
    let median = median(&mut ratios);
    println!("median end error {:.3} %", 100.0 * median);
    assert!(median < 0.01);
}

#[test]
fn shipped_drive_lengths_and_counts_match_the_sources_table() {
    // SOURCES.md: frames and ∫vf dt (m) per drive.
    for (drive, frames, distance) in [
        ("2011_09_26_drive_0001_sync", 108, 107.6),
        ("2011_09_26_drive_0017_sync", 114, -0.1),
        ("2011_09_26_drive_0093_sync", 433, 178.9),
        ("2011_09_30_drive_0033_sync", 1594, 1705.7),
    ] {
        let t = shipped_drive(drive);
        assert_eq!(t.len(), frames - 1, "{drive}");
        assert_eq!(t.reference.as_ref().unwrap().x.len(), frames, "{drive}");
        // timestamps.txt gives every pose a time; KITTI raw is recorded at ~10 Hz.
        let times = t.t.as_ref().unwrap();
        assert_eq!(times.len(), frames, "{drive}");
        let mean_dt = (times[frames - 1] - times[0]) / (frames - 1) as f64;
        assert!((mean_dt - 0.1).abs() < 0.005, "{drive}: mean dt {mean_dt}");
        let signed_distance: f64 = t.v.iter().sum();
        assert!((signed_distance - distance).abs() < 0.05 + 1e-3 * distance.abs(), "{drive}: {signed_distance}");
    }
}

#[test]
fn the_stationary_drive_stays_put() {
    let t = shipped_drive("2011_09_26_drive_0017_sync");
    assert!(path_length(&t) < 1.0, "{}", path_length(&t));
    assert!(end_point_error_ratio(&t).is_none());
    let (x, y) = dead_reckoned_end(&t);
    assert!(x.hypot(y) < 0.5, "dead-reckoned {x}, {y}");
    assert!(t.beta.iter().all(|b| *b == 0.0), "no slip below the speed threshold");
}

#[test]
fn the_gps_lost_drive_reports_lost_fixes() {
    let t = shipped_drive(GPS_LOST_DRIVE);
    let quality = t.reference.unwrap().fix_quality.unwrap();
    let no_fix = quality.iter().filter(|q| **q == 0).count();
    // posmode is 0 (no solution) for 258 frames and −1 for one, 4 for the other 174.
    assert_eq!((no_fix, quality.iter().filter(|q| **q == 4).count()), (259, 174));
    assert_eq!(quality[0], 0);
    // The good drive has a fix (posmode 6) throughout.
    let good = shipped_drive("2011_09_26_drive_0001_sync").reference.unwrap().fix_quality.unwrap();
    assert!(good.iter().all(|q| *q == 6));
}

#[test]
fn read_drive_dir_reads_the_folder_and_its_oxts_subfolder() {
    let concatenated = shipped_drive("2011_09_26_drive_0001_sync");
    let drive = data_dir().join("kitti-oxts/2011_09_26_drive_0001_sync");
    assert_eq!(kitti_oxts::read_drive_dir(&drive).unwrap(), concatenated);
    assert_eq!(kitti_oxts::read_drive_dir(&drive.join("oxts")).unwrap(), concatenated);
    let not_a_drive = kitti_oxts::read_drive_dir(&data_dir()).unwrap_err();
    assert!(matches!(not_a_drive, kitti_oxts::DriveDirError::NotADrive { .. }), "{not_a_drive}");
}

#[test]
fn read_drive_dir_names_the_bad_frame_file() {
    let scratch = std::env::temp_dir().join(format!("driftcast-formats-drive-{}", std::process::id()));
    let source = data_dir().join("kitti-oxts/2011_09_26_drive_0001_sync/oxts");
    fs::create_dir_all(scratch.join("oxts/data")).unwrap();
    fs::copy(source.join("timestamps.txt"), scratch.join("oxts/timestamps.txt")).unwrap();
    for entry in fs::read_dir(source.join("data")).unwrap() {
        let path = entry.unwrap().path();
        fs::copy(&path, scratch.join("oxts/data").join(path.file_name().unwrap())).unwrap();
    }
    let bad = scratch.join("oxts/data/0000000042.txt");
    let mut values: Vec<String> = read(&bad).split_whitespace().map(String::from).collect();
    values[8] = "fast".into(); // vf
    fs::write(&bad, values.join(" ")).unwrap();
    let error = kitti_oxts::read_drive_dir(&scratch);
    fs::remove_dir_all(&scratch).unwrap();
    match error {
        Err(kitti_oxts::DriveDirError::Format { path, source }) => {
            assert!(path.ends_with("oxts/data/0000000042.txt"), "{}", path.display());
            assert_eq!((source.line, source.field.as_str()), (Some(1), "vf"));
        }
        other => panic!("expected a format error, got {other:?}"),
    }
}

/// Every drive under `/work/shared/data/kitti-oxts` (outside this repository; skipped if absent).
///
/// A few short drives miss their GPS end by more than 2 % even when integrating the files' own
/// east/north velocity, which involves no parsing choice at all: their velocity and position
/// disagree in the data. Those are reported and left out of the 2 % bound (at most 4 may be,
/// so that this cannot hide a parser bug); every drive must also stay within 1 percentage
/// point of that velocity integration.
#[test]
fn all_shared_oxts_drives_end_where_their_gps_ends() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti-oxts");
    if !root.is_dir() {
        println!("skipped: {} is absent", root.display());
        return;
    }
    let mut drives: Vec<PathBuf> = fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).collect();
    drives.sort();
    let mut ratios = Vec::new();
    let mut inconsistent = Vec::new();
    let mut worst = (0.0, String::new());
    for drive in &drives {
        let name = drive.file_name().unwrap().to_string_lossy().to_string();
        let t = kitti_oxts::read_drive_dir(drive).unwrap_or_else(|e| panic!("{e}"));
        let Some(ratio) = end_point_error_ratio(&t) else {
            continue;
        };
        let mut frame_files: Vec<PathBuf> =
            fs::read_dir(drive.join("oxts/data")).unwrap().map(|e| e.unwrap().path()).collect();
        frame_files.sort();
        let frames: String = frame_files.iter().map(|f| read(f) + "\n").collect();
        let times = seconds_of_day(&read(&drive.join("oxts/timestamps.txt")));
        let enu_ratio = enu_end_error_ratio(&t, &raw_enu_velocities(&frames), &times);
        println!(
            "{name}: path {:7.1} m, end error {:.3} % (∫(ve, vn) dt: {:.3} %)",
            path_length(&t),
            100.0 * ratio,
            100.0 * enu_ratio
        );
        if name == GPS_LOST_DRIVE {
            continue;
        }
        assert!((ratio - enu_ratio).abs() < 0.01, "{name}: {ratio} vs the velocity integration's {enu_ratio}");
        if enu_ratio > 0.02 {
            inconsistent.push(name);
            continue;
        }
        assert!(ratio < 0.02, "{name}: end error {:.2} % of the path", 100.0 * ratio);
        if ratio > worst.0 {
            worst = (ratio, name);
        }
        ratios.push(ratio);
    }
    let count = ratios.len();
    let median = median(&mut ratios);
    println!(
        "{count} moving drives: median end error {:.3} %, worst {:.3} % ({})",
        100.0 * median,
        100.0 * worst.0,
        worst.1
    );
    println!("left out, velocity and GPS disagree in the data: {inconsistent:?}");
    assert!(inconsistent.len() <= 4, "{inconsistent:?}");
    assert!(count >= 40 && median < 0.01, "{count} drives");
}

/// The slip sign (see `kitti_oxts`'s docs): rotating the parsed course back to east/north must
/// reproduce the files' own `(ve, vn)` on the shipped moving drives.
#[test]
fn oxts_course_matches_the_files_east_north_velocity() {
    for drive in ["2011_09_26_drive_0001_sync", "2011_09_30_drive_0033_sync"] {
        let t = shipped_drive(drive);
        let frames = read(&data_dir().join(format!("kitti-oxts/{drive}.oxts.txt")));
        let enu = raw_enu_velocities(&frames);
        // Residuals with the parsed slip and, for contrast, with the documented `vl` sign.
        let (mut parsed, mut documented) = (Vec::new(), Vec::new());
        let mut psi = t.initial_heading.unwrap();
        for i in 0..t.len() {
            psi += t.theta[i];
            let (ve, vn) = enu[i + 1];
            let speed = ve.hypot(vn);
            if speed > 5.0 {
                let residual = |course: f64| (speed * course.cos() - ve).hypot(speed * course.sin() - vn);
                parsed.push(residual(psi + t.beta[i]));
                documented.push(residual(psi - t.beta[i]));
            }
        }
        let (parsed_median, documented_median) = (median(&mut parsed), median(&mut documented));
        println!(
            "{drive}: median |course velocity − (ve, vn)| {parsed_median:.4} m/s \
             ({documented_median:.4} with vl leftward)"
        );
        assert!(parsed.len() > 50 && parsed_median < 0.05, "{drive}: {parsed_median}");
        assert!(parsed_median < 0.5 * documented_median, "{drive}: {parsed_median} vs {documented_median}");
    }
}

#[test]
fn kitti_poses_slice_maps_the_camera_to_the_ground_plane() {
    let t = formats::parse_text(Format::KittiPoses, &read(&data_dir().join("kitti-poses-00-head.txt")), None).unwrap();
    assert_eq!(t.len(), 199);
    // A car moves along its axis: with the right axis mapping the slip is small on every moving
    // step (a wrong sign or swapped axis gives ±π/2 or ±π). The camera sits ahead of the rear
    // axle, so in the sharp turn of these frames its slip reaches ~0.17 rad.
    let mut slips: Vec<f64> = (0..t.len()).filter(|&i| t.v[i] > 0.1).map(|i| t.beta[i].abs()).collect();
    assert!(slips.len() > 150);
    let median_slip = median(&mut slips);
    println!("kitti poses 00 head: median |beta| {median_slip:.4}, max {:.4}", slips.last().unwrap());
    assert!(median_slip < 0.05 && *slips.last().unwrap() < 0.3, "{median_slip} {:?}", slips.last());
    // The first pose is the identity: heading 0, forward along +X.
    assert_eq!(t.initial_heading, Some((-2.326809e-11_f64).atan2(9.999999e-01)));
    assert!(t.reference.unwrap().x[10] > 5.0);
}

#[test]
fn tum_and_euroc_slices_parse() {
    let tum = read(&data_dir().join("tum-freiburg1_xyz-groundtruth-head.txt"));
    assert_eq!(formats::parse_text(Format::Tum, &tum, None).unwrap().len(), 299);
    let euroc = read(&data_dir().join("euroc-V102_groundtruth-head.csv"));
    let t = formats::parse_text(Format::Euroc, &euroc, None).unwrap();
    assert_eq!(t.len(), 299);
    // First row: (0.515356, 1.996773) at 200 Hz; the MAV moves a few mm per row.
    assert!(t.v.iter().all(|v| *v < 0.05));
}

/// Numbers from evo 1.38.1 (PyPI, with numpy 2.4.6, in a throwaway venv), printed by
/// `tests/data/evo_crosscheck.py` run on these `tests/data` files; its core:
///
/// ```python
/// tum = file_interface.read_tum_trajectory_file("tum-freiburg1_xyz-groundtruth-head.txt")
/// xy = tum.positions_xyz[:, :2]
/// np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))           # 0.628985056956
/// tr.euler_from_matrix(tum.poses_se3[-1], "sxyz")[2]              # 1.439569023639 (z of Rz·Ry·Rx)
/// kitti = file_interface.read_kitti_poses_file("kitti-poses-00-head.txt")
/// p = kitti.positions_xyz; planar = np.column_stack([p[:, 2], -p[:, 0]])
/// np.sum(np.linalg.norm(np.diff(planar, axis=0), axis=1))       # 144.779581405784
/// R = kitti.poses_se3[-1][:3, :3]; math.atan2(-R[0, 2], R[2, 2])  # -1.344825960605
/// ```
#[test]
fn path_length_and_final_yaw_agree_with_evo() {
    // evo's numbers are on x–y for TUM, as driftcast's `plane: xy` (`auto` takes x–z for this
    // handheld slice, which spreads least along y), and on the camera's x–z for KITTI, which
    // `auto` finds.
    let cases = [
        (Format::Tum, Plane::Xy, "tum-freiburg1_xyz-groundtruth-head.txt", 0.628985056956, 1.439569023639),
        (Format::KittiPoses, Plane::Auto, "kitti-poses-00-head.txt", 144.779581405784, -1.344825960605),
    ];
    for (format, plane, file, evo_length, evo_final_yaw) in cases {
        let options = ReadOptions { plane, ..Default::default() };
        let (t, report) = formats::parse_text_with(format, &read(&data_dir().join(file)), None, &options).unwrap();
        let want = if format == Format::Tum { Plane::Xy } else { Plane::Xz };
        assert_eq!(report.plane, Some(want), "{file}: the plane used is named");
        let length: f64 = t.v.iter().sum();
        let final_yaw = wrap_angle(t.initial_heading.unwrap() + t.theta.iter().sum::<f64>());
        assert!((length - evo_length).abs() < 1e-9, "{file}: path {length} vs evo {evo_length}");
        assert!(wrap_angle(final_yaw - evo_final_yaw).abs() < 1e-9, "{file}: yaw {final_yaw} vs evo {evo_final_yaw}");
        assert!(final_yaw.abs() <= PI);
    }
}
