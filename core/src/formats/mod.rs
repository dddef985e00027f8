//! Trajectory file formats: one parser per format, each returning a [`Trajectory`].
//!
//! A trajectory is columnar (`v`, `theta`, `beta` arrays, one entry per step) because that is
//! how clients send a million steps and how the models consume them. Formats that carry ground
//! truth (KITTI OXTS's GPS, pose files) also return it as the [`ReferenceTrack`].

pub mod cdr;
pub mod euroc;
pub mod json;
pub mod kitti_oxts;
pub mod kitti_poses;
pub mod mcap;
pub mod object;
pub mod poses;
mod text;
pub mod tum;

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::model::{Step, StepNoise};

/// A trajectory ready for the models.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    pub v: Vec<f64>,
    pub theta: Vec<f64>,
    pub beta: Vec<f64>,
    /// Per-step sigma overrides; `None` means "use the request's noise".
    pub sigmas: StepSigmas,
    /// Heading at the start (rad), when the file knows it (KITTI yaw, pose orientation).
    pub initial_heading: Option<f64>,
    /// Ground-truth track, when the file has one.
    pub reference: Option<ReferenceTrack>,
    /// Time (s) of each pose, `len() == steps + 1` like [`ReferenceTrack`]: index 0 is the start,
    /// index i the end of step i. Strictly increasing; only differences matter, and the formats
    /// make `t[0] = 0`. `None` when the input knows no time.
    pub t: Option<Vec<f64>>,
}

/// Optional per-step standard deviations (heteroscedastic noise).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepSigmas {
    pub sigma_v: Option<Vec<f64>>,
    pub sigma_theta: Option<Vec<f64>>,
    pub sigma_beta: Option<Vec<f64>>,
}

/// Reference (ground-truth) positions in local metres, relative to the first point, with
/// `len() == steps + 1`: index 0 is the start, index i the position after step i.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReferenceTrack {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Per-point fix quality where the source reports it (KITTI OXTS `posmode`: 0 no fix,
    /// 1 single, 2 differential, 4 RTK fixed, 5 RTK float). Lower than usual means "do not trust".
    pub fix_quality: Option<Vec<u8>>,
    /// Per-point sd of each position coordinate (m) where the source reports it (KITTI OXTS
    /// `posacc`, the north/east position accuracy). The honesty windows add its square to both
    /// axes of the covariance at both ends of a window, and skip points above a threshold.
    pub sd: Option<Vec<f64>>,
    /// Per-point heading of the vehicle (rad, counter-clockwise from +x, in the same frame as
    /// the steps) where the source has it (KITTI OXTS `yaw`, pose orientation), so that an
    /// outage window can dead-reckon from the reference pose at its start.
    pub heading: Option<Vec<f64>>,
    /// Time of each point (s from the first) where the source has it (KITTI OXTS timestamps):
    /// outage windows are cut by time.
    pub t: Option<Vec<f64>>,
}

impl ReferenceTrack {
    /// Whether point `i` is a usable fix: a source marks a point without one (an outage, a
    /// fix its receiver flags unusable, no message near the step) with fix quality 0, and its
    /// position is then only a placeholder, never a measurement.
    #[inline]
    pub fn has_fix(&self, i: usize) -> bool {
        self.fix_quality.as_ref().is_none_or(|q| q[i] != 0)
    }

    /// Points without a usable fix.
    pub fn no_fix_count(&self) -> usize {
        self.fix_quality.as_ref().map_or(0, |q| q.iter().filter(|&&q| q == 0).count())
    }

    /// The runs of points without a fix, as `(first, last)` indices (inclusive), in order.
    pub fn no_fix_runs(&self) -> Vec<(usize, usize)> {
        let Some(q) = self.fix_quality.as_ref() else { return Vec::new() };
        let mut runs = Vec::new();
        let mut i = 0;
        while i < q.len() {
            if q[i] != 0 {
                i += 1;
                continue;
            }
            let first = i;
            while i < q.len() && q[i] == 0 {
                i += 1;
            }
            runs.push((first, i - 1));
        }
        runs
    }
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }

    /// Whether the trajectory carries the time of its poses.
    pub fn has_time(&self) -> bool {
        self.t.is_some()
    }

    /// Duration (s) of step `i` (0-based), when the trajectory has time.
    #[inline]
    pub fn dt(&self, i: usize) -> Option<f64> {
        self.t.as_ref().map(|t| t[i + 1] - t[i])
    }

    /// Step `i` with its duration (0 when the trajectory has no time).
    #[inline]
    pub fn step(&self, i: usize) -> Step {
        Step { v: self.v[i], theta: self.theta[i], beta: self.beta[i], dt: self.dt(i).unwrap_or(0.0) }
    }

    /// The noise of step `i`: the per-step override where there is one, else `default`.
    #[inline]
    pub fn noise(&self, i: usize, default: &StepNoise) -> StepNoise {
        let pick = |o: &Option<Vec<f64>>, d: f64| o.as_ref().map_or(d, |s| s[i]);
        StepNoise {
            sigma_v: pick(&self.sigmas.sigma_v, default.sigma_v),
            sigma_theta: pick(&self.sigmas.sigma_theta, default.sigma_theta),
            sigma_beta: pick(&self.sigmas.sigma_beta, default.sigma_beta),
        }
    }
}

/// Check a time column of `steps + 1` pose times: finite and strictly increasing. The error
/// gives the offending index (into `t`) and what is wrong with it.
pub fn check_times(t: &[f64], steps: usize) -> Result<(), (Option<usize>, String)> {
    if t.len() != steps + 1 {
        return Err((
            None,
            format!("has {} entries but needs steps + 1 = {} (the start and each step's end)", t.len(), steps + 1),
        ));
    }
    if let Some(i) = t.iter().position(|x| !x.is_finite()) {
        return Err((Some(i), "must be a finite number".into()));
    }
    if let Some(i) = (1..t.len()).find(|&i| t[i] <= t[i - 1]) {
        return Err((Some(i), format!("time {} is not after the previous {}: times must increase", t[i], t[i - 1])));
    }
    Ok(())
}

/// Times from step durations: `t[0] = 0`, `t[i] = Σ_{j<i} dt[j]`. Each `dt` must be finite and
/// positive; the error gives the offending index (into `dt`).
pub fn times_from_dt(dt: &[f64]) -> Result<Vec<f64>, (usize, String)> {
    let mut t = Vec::with_capacity(dt.len() + 1);
    t.push(0.0);
    let mut now = 0.0;
    for (i, &d) in dt.iter().enumerate() {
        if !d.is_finite() {
            return Err((i, "must be a finite number".into()));
        }
        if d <= 0.0 {
            return Err((i, "a step's duration must be positive".into()));
        }
        now += d;
        t.push(now);
    }
    Ok(t)
}

/// Times of `steps` steps at a constant rate `rate_hz` (> 0): `t[i] = i / rate_hz`.
pub fn times_from_rate(rate_hz: f64, steps: usize) -> Result<Vec<f64>, String> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err("must be a finite, positive number of steps per second".into());
    }
    Ok((0..=steps).map(|i| i as f64 / rate_hz).collect())
}

/// The file formats driftcast reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// The columnar or row JSON trajectory (see [`json`]).
    Json,
    /// KITTI raw OXTS: frame lines of 30 values plus `timestamps.txt`.
    KittiOxts,
    /// KITTI odometry poses: 12 numbers a line (row-major 3×4).
    KittiPoses,
    /// TUM: `t x y z qx qy qz qw`.
    Tum,
    /// EuRoC ground-truth CSV.
    Euroc,
}

impl Format {
    /// Every format, in the order the documentation lists them.
    pub const ALL: [Format; 5] = [Self::Json, Self::KittiOxts, Self::KittiPoses, Self::Tum, Self::Euroc];

    /// The format's wire and command-line name (`kitti_oxts`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Json => "json",
            Self::KittiOxts => "kitti_oxts",
            Self::KittiPoses => "kitti_poses",
            Self::Tum => "tum",
            Self::Euroc => "euroc",
        }
    }
}

impl std::str::FromStr for Format {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|f| f.name() == name).ok_or_else(|| {
            let names: Vec<_> = Self::ALL.iter().map(|f| f.name()).collect();
            format!("unknown format `{name}`; one of {}", names.join(", "))
        })
    }
}

/// What to do with a record whose time is not after the previous one (tum and euroc; a real
/// TUM ground-truth file, fr2_desk, repeats one stamp).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum OnBadTime {
    /// Refuse the file, naming the line.
    #[default]
    Error,
    /// Skip such records (the count is reported as `dropped_records`).
    Drop,
    /// Average records with the same time into one pose (counted as `merged_records`); a time
    /// going backwards is still an error.
    Merge,
}

/// The ground plane a pose file's 3-D positions are put on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Plane {
    /// The plane of largest extent (the axis the positions spread least along is the normal).
    #[default]
    Auto,
    Xy,
    Xz,
    Yz,
}

impl Plane {
    pub const ALL: [Plane; 4] = [Self::Auto, Self::Xy, Self::Xz, Self::Yz];

    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Xy => "xy",
            Self::Xz => "xz",
            Self::Yz => "yz",
        }
    }
}

impl std::str::FromStr for Plane {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| format!("unknown plane `{name}`; one of auto, xy, xz, yz"))
    }
}

impl std::str::FromStr for OnBadTime {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        match name {
            "error" => Ok(Self::Error),
            "drop" => Ok(Self::Drop),
            "merge" => Ok(Self::Merge),
            _ => Err(format!("unknown on_bad_time `{name}`; one of error, drop, merge")),
        }
    }
}

/// How to read a text file beyond its format: the request's `on_bad_time` and `plane`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReadOptions {
    pub on_bad_time: OnBadTime,
    pub plane: Plane,
}

impl ReadOptions {
    /// Why these options do not fit an input of `format` (`None`: the columnar or row form, a
    /// drive folder or a bag), as the option's name and a message; `None` when they fit.
    pub fn misfit(&self, format: Option<Format>) -> Option<(&'static str, &'static str)> {
        if self.on_bad_time != OnBadTime::Error && !matches!(format, Some(Format::Tum | Format::Euroc)) {
            return Some((
                "on_bad_time",
                "on_bad_time applies to the formats with a time on each record: tum and euroc",
            ));
        }
        if self.plane != Plane::Auto && !matches!(format, Some(Format::Tum | Format::Euroc | Format::KittiPoses)) {
            return Some(("plane", "plane applies to the pose formats: tum, euroc and kitti_poses"));
        }
        None
    }
}

/// What reading did besides parsing, echoed in the response's `settings` (and stored with a job).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ReadReport {
    /// The format read (detected when the request named none); absent for the columnar and
    /// row forms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub format: Option<Format>,
    /// The ground plane used for a pose file (`auto` resolved).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plane: Option<Plane>,
    /// Records skipped under `on_bad_time: drop`.
    pub dropped_records: usize,
    /// Records averaged into the previous one under `on_bad_time: merge`.
    pub merged_records: usize,
}

/// The format of a text or JSON file from its content: JSON when it starts with `{`; a EuRoC
/// header (`#timestamp…p_RS_R_x`) or comma-separated records of at least 8 numbers: euroc;
/// otherwise by the count of whitespace-separated numbers in the first record: 8 tum, 12
/// kitti_poses, 30 kitti_oxts. One function for the command line and the API (a `data` without
/// `format`). The error names the candidates and what was seen.
pub fn detect(text: &str) -> Result<Format, String> {
    // The first 64 KiB say enough (a EuRoC header, the first record), at a character boundary.
    let mut end = text.len().min(64 * 1024);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let head = &text[..end];
    let trimmed = head.trim_start();
    if trimmed.starts_with('{') {
        return Ok(Format::Json);
    }
    let euroc_header = head.lines().any(|l| l.trim_start().starts_with('#') && l.contains("p_RS_R_x"));
    let Some((line_no, line)) = text::record_lines(head).next() else {
        return Err("cannot tell the format: no data line (blank lines and # comments only)".into());
    };
    let numbers = |fields: &[&str]| fields.iter().all(|f| f.trim().parse::<f64>().is_ok());
    let comma: Vec<&str> = line.split(',').collect();
    let spaced: Vec<&str> = line.split_whitespace().collect();
    let mut candidates = Vec::new();
    if comma.len() >= 8 && numbers(&comma) {
        candidates.push(Format::Euroc);
    }
    if comma.len() == 1 && numbers(&spaced) {
        match spaced.len() {
            8 => candidates.push(Format::Tum),
            12 => candidates.push(Format::KittiPoses),
            30 => candidates.push(Format::KittiOxts),
            _ => {}
        }
    }
    if euroc_header && !candidates.contains(&Format::Euroc) {
        candidates.push(Format::Euroc);
    }
    match candidates[..] {
        [format] => Ok(format),
        [] => Err(format!(
            "cannot tell the format from line {line_no} ({} comma-separated, {} whitespace-separated fields): \
             json starts with {{, euroc has at least 8 comma-separated numbers, tum 8, kitti_poses 12 and \
             kitti_oxts 30 whitespace-separated numbers; name the format",
            comma.len(),
            spaced.len()
        )),
        _ => Err(format!(
            "the format is ambiguous: line {line_no} could be {}; name the format",
            candidates.iter().map(|f| f.name()).collect::<Vec<_>>().join(" or ")
        )),
    }
}

/// A file that could not be read, naming where and what.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct FormatError {
    pub format: Format,
    /// 1-based line of the offending input, when it has lines.
    pub line: Option<usize>,
    /// Which field or column (e.g. `"vf"`, `"timestamps"`, `"qw"`).
    pub field: String,
    pub message: String,
}

impl FormatError {
    pub fn new(format: Format, line: Option<usize>, field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { format, line, field: field.into(), message: message.into() }
    }
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.format.name())?;
        if let Some(line) = self.line {
            write!(f, " line {line}")?;
        }
        write!(f, ", field {}: {}", self.field, self.message)
    }
}

/// Parse a text file of `format` with the default [`ReadOptions`] (see [`parse_text_with`]).
pub fn parse_text(format: Format, data: &str, timestamps: Option<&str>) -> Result<Trajectory, FormatError> {
    parse_text_with(format, data, timestamps, &ReadOptions::default()).map(|(t, _)| t)
}

/// Parse a text file of `format`. `timestamps` is the format's companion time file: KITTI OXTS's
/// `timestamps.txt` (required), or the KITTI odometry `times.txt` of a poses file (optional, one
/// time in seconds a line, one line per pose). TUM and EuRoC carry their own times and refuse it.
/// `options.on_bad_time` applies to tum and euroc, `options.plane` to the pose formats.
pub fn parse_text_with(
    format: Format,
    data: &str,
    timestamps: Option<&str>,
    options: &ReadOptions,
) -> Result<(Trajectory, ReadReport), FormatError> {
    let error = |field: &str, message: &str| FormatError::new(format, None, field, message);
    if !matches!(format, Format::KittiOxts | Format::KittiPoses) && timestamps.is_some() {
        return Err(error(
            "timestamps",
            "only kitti_oxts (timestamps.txt) and kitti_poses (times.txt) take a time file",
        ));
    }
    if let Some((field, why)) = options.misfit(Some(format)) {
        return Err(error(field, why));
    }
    let plain = |t: Trajectory| (t, ReadReport { format: Some(format), ..Default::default() });
    match format {
        Format::Json => Err(error("format", "JSON trajectories are read by formats::json")),
        Format::KittiOxts => {
            let timestamps =
                timestamps.ok_or_else(|| error("timestamps", "kitti_oxts needs the drive's timestamps.txt"))?;
            kitti_oxts::parse(data, timestamps).map(plain)
        }
        Format::KittiPoses => kitti_poses::parse_with(data, timestamps, options),
        Format::Tum => tum::parse_with(data, options),
        Format::Euroc => euroc::parse_with(data, options),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_text_dispatches_by_format() {
        let tum = "0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n";
        assert_eq!(parse_text(Format::Tum, tum, None).unwrap().v, vec![1.0]);
        let kitti = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 2\n";
        assert_eq!(parse_text(Format::KittiPoses, kitti, None).unwrap().v, vec![2.0]);
        let euroc = "#t\n1,0,0,0,1,0,0,0\n2,0,3,0,1,0,0,0\n";
        assert_eq!(parse_text(Format::Euroc, euroc, None).unwrap().v, vec![3.0]);
    }

    #[test]
    fn pose_formats_carry_their_times() {
        let tum = "10.5 0 0 0 0 0 0 1\n10.6 1 0 0 0 0 0 1\n10.8 2 0 0 0 0 0 1\n";
        let t = parse_text(Format::Tum, tum, None).unwrap();
        let times = t.t.as_ref().unwrap();
        assert_eq!(times.len(), 3);
        assert!((times[2] - 0.3).abs() < 1e-12 && times[0] == 0.0);
        // EuRoC: integer nanoseconds, taken exactly.
        let euroc = "#t\n1403715524907143168,0,0,0,1,0,0,0\n1403715524912143168,0,3,0,1,0,0,0\n";
        let e = parse_text(Format::Euroc, euroc, None).unwrap();
        assert_eq!(e.t, Some(vec![0.0, 0.005]));
        let kitti = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 2\n";
        assert!(!parse_text(Format::KittiPoses, kitti, None).unwrap().has_time());
        let k = parse_text(Format::KittiPoses, kitti, Some("0.0\n0.1\n")).unwrap();
        assert_eq!(k.t, Some(vec![0.0, 0.1]));
        let e = parse_text(Format::KittiPoses, kitti, Some("0.0\n0.0\n")).unwrap_err();
        assert_eq!(e.field, "times");
    }

    #[test]
    fn time_helpers_check_their_input() {
        assert!(check_times(&[0.0, 1.0], 1).is_ok());
        assert_eq!(check_times(&[0.0, 1.0], 2).unwrap_err().0, None);
        assert_eq!(check_times(&[0.0, f64::NAN], 1).unwrap_err().0, Some(1));
        assert_eq!(times_from_dt(&[0.1, 0.0]).unwrap_err().0, 1);
        assert!(times_from_rate(f64::INFINITY, 3).is_err());
    }

    #[test]
    fn detect_tells_the_formats_apart_and_says_why_not() {
        assert_eq!(detect("  {\"v\": [1]}"), Ok(Format::Json));
        assert_eq!(detect("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n"), Ok(Format::Tum));
        assert_eq!(detect("1 0 0 0 0 1 0 0 0 0 1 0\n"), Ok(Format::KittiPoses));
        assert_eq!(detect(&format!("{}\n", ["0.5"; 30].join(" "))), Ok(Format::KittiOxts));
        assert_eq!(detect("#timestamp, p_RS_R_x [m]\n1,0,0,0,1,0,0,0\n"), Ok(Format::Euroc));
        assert_eq!(detect("1,0,0,0,1,0,0,0,0,0,0\n"), Ok(Format::Euroc));
        let e = detect("# c\n1 2 3\n").unwrap_err();
        assert!(e.contains("line 2") && e.contains("3 whitespace-separated") && e.contains("name the format"), "{e}");
        assert!(detect("# only a comment\n\n").unwrap_err().contains("no data line"));
        // A EuRoC header over TUM-like records could be either.
        let e = detect("#timestamp, p_RS_R_x\n1 0 0 0 0 0 0 1\n").unwrap_err();
        assert!(e.contains("ambiguous") && e.contains("tum or euroc"), "{e}");
    }

    #[test]
    fn read_options_fit_only_their_formats() {
        let drop = ReadOptions { on_bad_time: OnBadTime::Drop, ..Default::default() };
        assert_eq!(drop.misfit(Some(Format::Tum)), None);
        assert_eq!(drop.misfit(Some(Format::Euroc)), None);
        assert_eq!(drop.misfit(Some(Format::KittiPoses)).unwrap().0, "on_bad_time");
        assert_eq!(drop.misfit(None).unwrap().0, "on_bad_time");
        let xz = ReadOptions { plane: Plane::Xz, ..Default::default() };
        assert_eq!(xz.misfit(Some(Format::KittiPoses)), None);
        assert_eq!(xz.misfit(Some(Format::KittiOxts)).unwrap().0, "plane");
        assert_eq!(ReadOptions::default().misfit(None), None);
        assert_eq!(parse_text_with(Format::KittiOxts, "", Some(""), &xz).unwrap_err().field, "plane");
        assert_eq!("yz".parse::<Plane>(), Ok(Plane::Yz));
        assert!("diagonal".parse::<Plane>().unwrap_err().contains("auto, xy, xz, yz"));
        assert_eq!("merge".parse::<OnBadTime>(), Ok(OnBadTime::Merge));
        assert!("ignore".parse::<OnBadTime>().is_err());
    }

    #[test]
    fn parse_text_refuses_json_and_misplaced_timestamps() {
        assert_eq!(parse_text(Format::Json, "{}", None).unwrap_err().field, "format");
        assert_eq!(parse_text(Format::KittiOxts, "", None).unwrap_err().field, "timestamps");
        assert_eq!(parse_text(Format::Tum, "", Some("x")).unwrap_err().field, "timestamps");
        assert_eq!(parse_text(Format::Euroc, "", Some("x")).unwrap_err().field, "timestamps");
    }
}
