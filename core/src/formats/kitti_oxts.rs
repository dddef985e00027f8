//! KITTI raw OXTS (GPS/IMU) drives: one line of 30 values per frame plus `timestamps.txt`.
//!
//! The odometry comes from the inertial navigation solution, the reference from its GPS
//! position, so a drive carries both the input and the ground truth for the models. Step i is
//! frame i−1 → frame i:
//! * `dt_i = t_i − t_{i−1}` (must be positive),
//! * `v_i = ½(vf_{i−1} + vf_i)·dt_i` — the trapezoid of the forward speed, signed,
//! * `theta_i = wrap(yaw_i − yaw_{i−1})` into (−π, π],
//! * `beta_i` = the slip of frame i's velocity against the vehicle axis, counter-clockwise
//!   positive like `yaw`: `atan2(−vl, vf)`, or 0 below [`MIN_SLIP_SPEED`] where the direction is
//!   noise.
//!
//! **The sign of `vl`.** KITTI's `dataformat.txt` calls `vl` the "leftward velocity", which
//! would make the slip `atan2(vl, vf)`. The data disagree: rotating `(vf, vl)` by `yaw` into
//! east/north reproduces the files' own `(ve, vn)` only with `vl` taken as *rightward* (median
//! residual 0.007 m/s over 2000 frames at > 5 m/s of 60 drives, against 0.088 m/s — twice the
//! typical |vl| — with the documented sign). With the documented sign the OXTS-vs-GPS end-point
//! error of the 52 moving drives has median 0.65 % and four drives over 2 %; with the measured
//! sign, 0.29 %, and only drives whose own `vn`/`ve` already miss their GPS end are over 2 %.
//! `tests/formats.rs` checks the sign against `vn`/`ve` on the shipped drives.
//!
//! **Reversing.** Because `v` keeps the sign of `vf`, a reversing frame (`vf < 0`) takes its slip
//! against the *rear* axis, `atan2(vl, −vf)` ∈ [−π/2, π/2]: a slip near ±π together with a
//! negative `v` would flip the step twice and move the vehicle forwards. (The pose formats
//! instead have `v ≥ 0` and `beta ≈ ±π`; both reproduce the motion, see [`super::poses`].)
//! Real reversing is rare in KITTI, but `2011_09_26_drive_0093`, whose navigation solution
//! degrades, reports `vf` down to −11 m/s.
//!
//! Times are parsed by hand (no date crate) from `YYYY-MM-DD HH:MM:SS.fffffffff` to whole
//! seconds plus nanoseconds, and only differences are turned into `f64`: seconds since 1970 in
//! an `f64` would lose ~0.2 µs, a relative error of 2e-6 on a 0.1 s step.
//!
//! The reference track is the GPS position in the KITTI devkit's Mercator projection
//! (`scale = cos lat_0`, `x = scale·R·lon`, `y = scale·R·ln tan(π(90 + lat)/360)`), minus the first
//! point; with `yaw` measured from east, counter-clockwise, it is in the frame the steps are
//! dead-reckoned in from `initial_heading = yaw_0`. `fix_quality` is `posmode`, `sd` is `posacc`
//! (field 24, the north/east position accuracy in metres) and `heading` is `yaw` per frame. A frame
//! is *no fix* (fix quality 0) unless `navstat` is 4 (locked), `numsats` is at least 4 and
//! `posmode` is above 0 ([`usable_fix`]): its position is kept as a placeholder, never scored.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use super::poses::wrap_angle;
use super::text::{parse_record, record_lines, require_increasing, Separator};
use super::{Format, FormatError, ReferenceTrack, Trajectory};

/// The 30 values of a frame, in file order (KITTI's `dataformat.txt`).
pub const FIELDS: [&str; 30] = [
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu", "posacc", "velacc", "navstat", "numsats", "posmode", "velmode", "orimode",
];

/// Below this speed (m/s) the direction of the velocity is noise, and the slip is taken as 0.
pub const MIN_SLIP_SPEED: f64 = 0.1;

/// WGS-84 equatorial radius (m), as in the KITTI devkit's `latlonToMercator`.
const EARTH_RADIUS_M: f64 = 6_378_137.0;

const FMT: Format = Format::KittiOxts;

/// The values of a frame that the conversion uses.
#[derive(Debug, Clone, Copy)]
struct Frame {
    lat: f64,
    lon: f64,
    yaw: f64,
    vf: f64,
    vl: f64,
    posacc: f64,
    posmode: u8,
    /// Whether the receiver says the position is usable ([`usable_fix`]).
    usable: bool,
}

/// A `timestamps.txt` time: whole seconds since 1970-01-01 (UTC, no leap seconds) and nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Timestamp {
    seconds: i64,
    nanos: u32,
}

impl Timestamp {
    /// Seconds since `origin`, exact before the one conversion to `f64`.
    fn seconds_since(self, origin: Timestamp) -> f64 {
        (self.seconds - origin.seconds) as f64 + (i64::from(self.nanos) - i64::from(origin.nanos)) as f64 * 1e-9
    }
}

/// Parse a drive: `data` is the frame lines in order, `timestamps` its `timestamps.txt`.
pub fn parse(data: &str, timestamps: &str) -> Result<Trajectory, FormatError> {
    let frames = record_lines(data).map(|(line_no, line)| parse_frame(line_no, line)).collect::<Result<Vec<_>, _>>()?;
    let stamps: Vec<(usize, Timestamp)> = record_lines(timestamps)
        .map(|(line_no, line)| parse_timestamp(line_no, line).map(|t| (line_no, t)))
        .collect::<Result<_, _>>()?;
    if frames.len() != stamps.len() {
        let first_unpaired = frames.len().min(stamps.len()) + 1;
        return Err(FormatError::new(
            FMT,
            Some(first_unpaired),
            "timestamps",
            format!("{} timestamps for {} frames: frame {first_unpaired} has no partner", stamps.len(), frames.len()),
        ));
    }
    if frames.len() < 2 {
        return Err(FormatError::new(FMT, None, "data", format!("need at least 2 frames, found {}", frames.len())));
    }

    let origin = stamps[0].1;
    let mut previous_t = None;
    let mut times = Vec::with_capacity(stamps.len());
    for &(line_no, stamp) in &stamps {
        let t = stamp.seconds_since(origin);
        require_increasing(FMT, line_no, "timestamps", previous_t, t)?;
        previous_t = Some(t);
        times.push(t);
    }

    let mut reference = gps_track(&frames);
    reference.t = Some(times.clone());
    let n = frames.len() - 1;
    let (mut v, mut theta, mut beta) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 1..frames.len() {
        let (prev, cur) = (frames[i - 1], frames[i]);
        v.push(0.5 * (prev.vf + cur.vf) * (times[i] - times[i - 1]));
        theta.push(wrap_angle(cur.yaw - prev.yaw));
        beta.push(slip(cur.vf, cur.vl));
    }
    Ok(Trajectory {
        v,
        theta,
        beta,
        initial_heading: Some(frames[0].yaw),
        reference: Some(reference),
        t: Some(times),
        ..Default::default()
    })
}

/// Slip (counter-clockwise) of the velocity `(vf, vl)`, `vl` rightward as the data have it,
/// against the axis the signed `v` moves along (module docs).
fn slip(vf: f64, vl: f64) -> f64 {
    let leftward = -vl;
    if vf.hypot(leftward) <= MIN_SLIP_SPEED {
        0.0
    } else if vf >= 0.0 {
        leftward.atan2(vf)
    } else {
        (-leftward).atan2(-vf)
    }
}

/// The GPS positions in the devkit's Mercator projection, relative to the first frame.
fn gps_track(frames: &[Frame]) -> ReferenceTrack {
    let scale = frames[0].lat.to_radians().cos();
    let mercator = |f: &Frame| {
        let x = scale * EARTH_RADIUS_M * f.lon.to_radians();
        let y = scale * EARTH_RADIUS_M * (std::f64::consts::PI * (90.0 + f.lat) / 360.0).tan().ln();
        (x, y)
    };
    let (x0, y0) = mercator(&frames[0]);
    let (x, y) = frames.iter().map(mercator).map(|(x, y)| (x - x0, y - y0)).unzip();
    ReferenceTrack {
        x,
        y,
        fix_quality: Some(frames.iter().map(|f| if f.usable { f.posmode } else { 0 }).collect()),
        sd: Some(frames.iter().map(|f| f.posacc).collect()),
        heading: Some(frames.iter().map(|f| f.yaw).collect()),
        t: None,
    }
}

fn parse_frame(line_no: usize, line: &str) -> Result<Frame, FormatError> {
    let [lat, lon, _alt, _roll, _pitch, yaw, _vn, _ve, vf, vl, .., posacc, _velacc, navstat, numsats, posmode_value, _velmode, _orimode] =
        parse_record(FMT, line_no, line, Separator::Whitespace, &FIELDS, false)?;
    if lat.abs() >= 90.0 {
        return Err(FormatError::new(FMT, Some(line_no), "lat", format!("latitude {lat} is not inside (−90, 90)")));
    }
    if lon.abs() > 180.0 {
        return Err(FormatError::new(FMT, Some(line_no), "lon", format!("longitude {lon} is not inside [−180, 180]")));
    }
    if !(posacc >= 0.0) {
        return Err(FormatError::new(FMT, Some(line_no), "posacc", format!("position accuracy {posacc} is negative")));
    }
    let posmode = posmode(line_no, posmode_value)?;
    Ok(Frame { lat, lon, yaw, vf, vl, posacc, posmode, usable: usable_fix(navstat, numsats, posmode) })
}

/// The OXTS navigation status of a solution that navigates ("locked"; 0 is invalid, 1 raw IMU
/// only, 2 initialising, 3 locking).
pub const NAVSTAT_LOCKED: f64 = 4.0;

/// The fewest satellites that give a position (three coordinates and the clock).
pub const MIN_SATELLITES: f64 = 4.0;

/// Whether a frame's GPS position is a usable fix: the navigation is locked (`navstat` 4), at
/// least [`MIN_SATELLITES`] satellites are in view (`numsats`), and there is a position solution
/// (`posmode` above 0). Every other frame is *no fix* (fix quality 0), whatever its `posacc`.
fn usable_fix(navstat: f64, numsats: f64, posmode: u8) -> bool {
    navstat == NAVSTAT_LOCKED && numsats >= MIN_SATELLITES && posmode > 0
}

/// `posmode` as a fix quality. Some files write it as a float (`4.00000000000000`), and
/// `2011_09_26_drive_0093` has a `-1`, which is taken as 0 ("no solution").
fn posmode(line_no: usize, value: f64) -> Result<u8, FormatError> {
    if value.fract() != 0.0 || value > f64::from(u8::MAX) {
        return Err(FormatError::new(FMT, Some(line_no), "posmode", format!("{value} is not a GPS position mode")));
    }
    Ok(value.max(0.0) as u8)
}

/// Parse `YYYY-MM-DD HH:MM:SS[.fraction]` (up to 9 fraction digits).
fn parse_timestamp(line_no: usize, text: &str) -> Result<Timestamp, FormatError> {
    let bad = |why: &str| {
        FormatError::new(FMT, Some(line_no), "timestamps", format!("{text:?} is not YYYY-MM-DD HH:MM:SS.fff: {why}"))
    };
    let (date, time) = text.split_once(' ').ok_or_else(|| bad("no space between date and time"))?;
    let integer = |part: &str, what: &str| -> Result<i64, FormatError> {
        if part.is_empty() || !part.bytes().all(|b| b.is_ascii_digit()) || part.len() > 4 {
            return Err(bad(what));
        }
        part.parse().map_err(|_| bad(what))
    };
    let date_parts: Vec<&str> = date.split('-').collect();
    let [year, month, day] = date_parts[..] else {
        return Err(bad("the date needs three parts"));
    };
    let (year, month, day) = (integer(year, "year")?, integer(month, "month")?, integer(day, "day")?);
    if !(1..=12).contains(&month) || day < 1 || day > days_in_month(year, month) {
        return Err(bad("no such date"));
    }
    let (hms, fraction) = time.trim().split_once('.').unwrap_or((time.trim(), ""));
    let time_parts: Vec<&str> = hms.split(':').collect();
    let [hour, minute, second] = time_parts[..] else {
        return Err(bad("the time needs three parts"));
    };
    let (hour, minute, second) = (integer(hour, "hour")?, integer(minute, "minute")?, integer(second, "second")?);
    // Second 60 is a leap second; without a leap table it counts like the next second's 0.
    if hour > 23 || minute > 59 || second > 60 {
        return Err(bad("no such time of day"));
    }
    if fraction.len() > 9 || !fraction.bytes().all(|b| b.is_ascii_digit()) {
        return Err(bad("the fraction must be 1 to 9 digits"));
    }
    let nanos = if fraction.is_empty() { 0 } else { fraction.parse::<u32>().map_err(|_| bad("fraction"))? }
        * 10_u32.pow(9 - fraction.len() as u32);
    let seconds = days_from_civil(year, month, day) * 86_400 + hour * 3_600 + minute * 60 + second;
    Ok(Timestamp { seconds, nanos })
}

fn days_in_month(year: i64, month: i64) -> i64 {
    let leap = (year % 4 == 0 && year % 100 != 0) || year % 400 == 0;
    match month {
        2 if leap => 29,
        2 => 28,
        4 | 6 | 9 | 11 => 30,
        _ => 31,
    }
}

/// Days from 1970-01-01 to a proleptic Gregorian date (H. Hinnant's `days_from_civil`).
fn days_from_civil(year: i64, month: i64, day: i64) -> i64 {
    let year = if month <= 2 { year - 1 } else { year };
    let era = year.div_euclid(400);
    let year_of_era = year - era * 400;
    let day_of_year = (153 * ((month + 9) % 12) + 2) / 5 + day - 1;
    let day_of_era = year_of_era * 365 + year_of_era / 4 - year_of_era / 100 + day_of_year;
    era * 146_097 + day_of_era - 719_468
}

/// A drive folder that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DriveDirError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: io::Error },
    #[error("{}: no oxts/data/*.txt with oxts/timestamps.txt (give a drive folder or its oxts/)", path.display())]
    NotADrive { path: PathBuf },
    /// A bad value; `path` is the frame file or `timestamps.txt` it is in.
    #[error("{}: {source}", path.display())]
    Format { path: PathBuf, source: FormatError },
}

/// Read a KITTI drive folder: the folder that contains `oxts/`, or `oxts/` itself, with
/// `data/*.txt` (one frame a file, taken in name order) and `timestamps.txt`.
pub fn read_drive_dir(path: &Path) -> Result<Trajectory, DriveDirError> {
    let oxts = [path.join("oxts"), path.to_path_buf()]
        .into_iter()
        .find(|dir| dir.join("data").is_dir() && dir.join("timestamps.txt").is_file())
        .ok_or_else(|| DriveDirError::NotADrive { path: path.to_path_buf() })?;
    let io_error = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DriveDirError::Io { path, source }
    };
    let data_dir = oxts.join("data");
    let mut frame_files: Vec<PathBuf> = fs::read_dir(&data_dir)
        .map_err(io_error(&data_dir))?
        .map(|entry| entry.map(|e| e.path()).map_err(io_error(&data_dir)))
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .filter(|p| p.extension().is_some_and(|ext| ext == "txt") && p.is_file())
        .collect();
    frame_files.sort();

    let mut data = String::new();
    for file in &frame_files {
        let text = fs::read_to_string(file).map_err(io_error(file))?;
        let lines: Vec<&str> = record_lines(&text).map(|(_, line)| line).collect();
        if lines.len() != 1 {
            let source =
                FormatError::new(FMT, None, "data", format!("a frame file needs 1 line, found {}", lines.len()));
            return Err(DriveDirError::Format { path: file.clone(), source });
        }
        data.push_str(lines[0]);
        data.push('\n');
    }
    let timestamps_path = oxts.join("timestamps.txt");
    let timestamps = fs::read_to_string(&timestamps_path).map_err(io_error(&timestamps_path))?;

    parse(&data, &timestamps).map_err(|mut source| {
        // Line k of the joined data is frame file k; inside that file it is line 1.
        let path = match source.line {
            _ if source.field == "timestamps" => timestamps_path.clone(),
            Some(k) if source.field != "data" => {
                source.line = Some(1);
                frame_files[k - 1].clone()
            }
            _ => data_dir.clone(),
        };
        DriveDirError::Format { path, source }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::poses::tests::dead_reckon;

    /// A frame line with the given values and plausible others (posmode 4).
    fn frame_line(lat: f64, lon: f64, yaw: f64, vf: f64, vl: f64) -> String {
        let mut values = vec!["0".to_string(); 30];
        for (name, value) in [
            ("lat", lat),
            ("lon", lon),
            ("yaw", yaw),
            ("vf", vf),
            ("vl", vl),
            ("navstat", 4.0),
            ("numsats", 8.0),
            ("posmode", 4.0),
        ] {
            values[FIELDS.iter().position(|f| *f == name).unwrap()] = format!("{value:e}");
        }
        values.join(" ")
    }

    fn timestamps_every(dt_ns: u64, count: usize) -> String {
        // Start one second before midnight on New Year's Eve, so the drive crosses a year.
        let start = (59 * 60 + 59) * 1_000_000_000_u64 + 950_000_000 + 23 * 3_600_000_000_000;
        (0..count)
            .map(|i| {
                let ns = start + dt_ns * i as u64;
                let (day, ns_of_day) = (ns / 86_400_000_000_000, ns % 86_400_000_000_000);
                let date = if day == 0 { "2011-12-31" } else { "2012-01-01" };
                let s = ns_of_day / 1_000_000_000;
                format!("{date} {:02}:{:02}:{:02}.{:09}\n", s / 3600, s / 60 % 60, s % 60, ns_of_day % 1_000_000_000)
            })
            .collect()
    }

    #[test]
    fn timestamps_parse_across_midnight_and_year_end() {
        let a = parse_timestamp(1, "2011-12-31 23:59:59.950000000").unwrap();
        let b = parse_timestamp(2, "2012-01-01 00:00:00.050000001").unwrap();
        assert!((b.seconds_since(a) - 0.100000001).abs() < 1e-15);
        let c = parse_timestamp(3, "2011-09-26 13:02:25.964389445").unwrap();
        assert_eq!((c.seconds, c.nanos), (1_317_042_145, 964_389_445));
        assert_eq!(parse_timestamp(4, "2012-02-29 00:00:00.5").unwrap().nanos, 500_000_000);
        for bad in
            ["2011-02-29 00:00:00.0", "2011-09-26T13:02:25.9", "2011-09-26 24:00:00", "2011-09-26 1:2:3.1234567890"]
        {
            let e = parse_timestamp(5, bad).unwrap_err();
            assert_eq!((e.line, e.field.as_str()), (Some(5), "timestamps"), "{bad}");
        }
    }

    #[test]
    fn synthetic_frames_give_the_expected_steps() {
        // Speeds, slips and headings chosen per frame; the heading wraps through ±π.
        let frames: Vec<(f64, f64, f64)> =
            (0..30).map(|i| (3.0 - 0.25 * i as f64, 0.3 * (i as f64).sin(), 2.9 + 0.05 * i as f64)).collect();
        let data: String = frames.iter().map(|&(vf, vl, yaw)| frame_line(49.0, 8.4, yaw, vf, vl) + "\n").collect();
        let t = parse(&data, &timestamps_every(100_000_000, frames.len())).unwrap();
        assert_eq!(t.len(), frames.len() - 1);
        assert_eq!(t.initial_heading, Some(frames[0].2));
        for i in 1..frames.len() {
            let ((vf0, _, yaw0), (vf1, vl1, yaw1)) = (frames[i - 1], frames[i]);
            assert!((t.v[i - 1] - 0.05 * (vf0 + vf1)).abs() < 1e-9, "v[{i}]");
            assert!((t.theta[i - 1] - wrap_angle(yaw1 - yaw0)).abs() < 1e-9 && t.theta[i - 1].abs() < 0.06);
            let expected_beta = if vf1.hypot(vl1) <= MIN_SLIP_SPEED { 0.0 } else { (-vl1 / vf1).atan() };
            assert!((t.beta[i - 1] - expected_beta).abs() < 1e-9, "beta[{i}] = {}", t.beta[i - 1]);
        }
        // vf goes negative from frame 13 on (reversing): the slip stays within ±π/2.
        assert!(t.v[20] < 0.0 && t.beta.iter().all(|b| b.abs() <= std::f64::consts::FRAC_PI_2));
    }

    #[test]
    fn reversing_moves_backwards_along_the_velocity() {
        let data = [frame_line(49.0, 8.4, 0.0, -2.0, -0.2), frame_line(49.0, 8.4, 0.0, -2.0, -0.2)].join("\n");
        let t = parse(&data, &timestamps_every(1_000_000_000, 2)).unwrap();
        // vl = −0.2 is 0.2 m/s to the left: the step points along (−2, 0.2) (x forward, y left);
        // its length is |vf|·dt, as for any slip.
        let end = dead_reckon(&t, 0.0)[1];
        assert!((end.1.atan2(end.0) - 0.2_f64.atan2(-2.0)).abs() < 1e-12, "{end:?}");
        assert!((end.0.hypot(end.1) - 2.0).abs() < 1e-12, "{end:?}");
    }

    #[test]
    fn a_rightward_vl_is_a_clockwise_slip() {
        let data = [frame_line(49.0, 8.4, 0.0, 10.0, 1.0), frame_line(49.0, 8.4, 0.0, 10.0, 1.0)].join("\n");
        let t = parse(&data, &timestamps_every(100_000_000, 2)).unwrap();
        assert!((t.beta[0] + 0.1_f64.atan()).abs() < 1e-12, "{}", t.beta[0]);
    }

    #[test]
    fn the_gps_track_is_the_devkit_mercator_projection() {
        // 0.001° of longitude east and of latitude north at 49°N.
        let data = [frame_line(49.0, 8.4, 0.0, 1.0, 0.0), frame_line(49.001, 8.401, 0.0, 1.0, 0.0)].join("\n");
        let reference = parse(&data, &timestamps_every(100_000_000, 2)).unwrap().reference.unwrap();
        let scale = 49.0_f64.to_radians().cos();
        let east = scale * EARTH_RADIUS_M * 0.001_f64.to_radians();
        assert!((reference.x[1] - east).abs() < 1e-9);
        // Mercator stretches north by 1/cos(lat): 111.2 m · (1/cos 49°) · cos 49° ≈ 111.3 m.
        assert!((reference.y[1] - 111.3).abs() < 0.1, "{}", reference.y[1]);
        assert_eq!(reference.fix_quality, Some(vec![4, 4]));
        assert_eq!(reference.sd, Some(vec![0.0, 0.0]));
        assert_eq!(reference.heading, Some(vec![0.0, 0.0]));
        assert_eq!((reference.x[0], reference.y[0]), (0.0, 0.0));
    }

    #[test]
    fn errors_name_line_and_field() {
        let line = frame_line(49.0, 8.4, 0.0, 1.0, 0.0);
        let ts2 = timestamps_every(100_000_000, 2);
        let vf_index = FIELDS.iter().position(|f| *f == "vf").unwrap();
        let with = |index: usize, value: &str| {
            let mut values: Vec<&str> = line.split(' ').collect();
            values[index] = value;
            values.join(" ")
        };
        let cases: Vec<(String, String, usize, &str)> = vec![
            (format!("{line}\n{}", with(vf_index, "fast")), ts2.clone(), 2, "vf"),
            (format!("{line}\n{}", with(vf_index, "nan")), ts2.clone(), 2, "vf"),
            (format!("{line}\n{}", with(27, "4.5")), ts2.clone(), 2, "posmode"),
            (format!("{line}\n{}", with(0, "91")), ts2.clone(), 2, "lat"),
            (format!("{line}\n{}", &line[..line.rfind(' ').unwrap()]), ts2.clone(), 2, "orimode"),
            (format!("{line}\n{line}\n"), timestamps_every(100_000_000, 3), 3, "timestamps"),
            (format!("{line}\n{line}\n{line}\n"), ts2.clone(), 3, "timestamps"),
            (format!("{line}\n{line}\n"), "2011-09-26 13:02:25.9\n2011-09-26 13:02:25.9\n".into(), 2, "timestamps"),
            (format!("{line}\n{line}\n"), "2011-09-26 13:02:25.9\n\n2011-09-26 13:02:25.8\n".into(), 3, "timestamps"),
            (format!("{line}\n{line}\n"), "2011-09-26 13:02:25.9\n2011-09-26 13:02\n".into(), 2, "timestamps"),
        ];
        for (data, timestamps, line_no, field) in cases {
            let e = parse(&data, &timestamps).unwrap_err();
            assert_eq!(
                (e.line, e.field.as_str(), e.format),
                (Some(line_no), field, FMT),
                "{data:?} / {timestamps:?}: {e}"
            );
        }
        let e = parse(&line, &timestamps_every(100_000_000, 1)).unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (None, "data"));
    }

    #[test]
    fn posmode_minus_one_is_no_fix() {
        let mut values: Vec<String> = frame_line(49.0, 8.4, 0.0, 1.0, 0.0).split(' ').map(String::from).collect();
        values[27] = "-1.00000000000000".into();
        let line = values.join(" ");
        let data = format!("{line}\n{line}\n");
        let reference = parse(&data, &timestamps_every(100_000_000, 2)).unwrap().reference.unwrap();
        assert_eq!(reference.fix_quality, Some(vec![0, 0]));
    }

    #[test]
    fn an_unlocked_navigation_or_too_few_satellites_is_no_fix() {
        let with = |name: &str, value: &str| {
            let mut values: Vec<String> = frame_line(49.0, 8.4, 0.0, 1.0, 0.0).split(' ').map(String::from).collect();
            values[FIELDS.iter().position(|f| *f == name).unwrap()] = value.into();
            values.join(" ")
        };
        let good = frame_line(49.0, 8.4, 0.0, 1.0, 0.0);
        for (name, value) in [("navstat", "3"), ("navstat", "0"), ("numsats", "3"), ("posmode", "0")] {
            let data = format!("{good}\n{}\n{good}\n", with(name, value));
            let reference = parse(&data, &timestamps_every(100_000_000, 3)).unwrap().reference.unwrap();
            assert_eq!(reference.fix_quality, Some(vec![4, 0, 4]), "{name} {value}");
            assert_eq!((reference.no_fix_count(), reference.no_fix_runs()), (1, vec![(1, 1)]));
            assert!(reference.has_fix(0) && !reference.has_fix(1));
        }
    }
}
