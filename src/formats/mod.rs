//! Trajectory file formats: one parser per format, each returning a [`Trajectory`].
//!
//! A trajectory is columnar (`v`, `theta`, `beta` arrays, one entry per step) because that is
//! how clients send a million steps and how the models consume them. Formats that carry ground
//! truth (KITTI OXTS's GPS, pose files) also return it as the [`ReferenceTrack`].

pub mod euroc;
pub mod json;
pub mod kitti_oxts;
pub mod kitti_poses;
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

impl Trajectory {
    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }

    #[inline]
    pub fn step(&self, i: usize) -> Step {
        Step { v: self.v[i], theta: self.theta[i], beta: self.beta[i] }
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

/// The file formats driftcast reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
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

/// Parse a text file of `format` (`timestamps`: KITTI OXTS's `timestamps.txt`, required for that
/// format and refused by the others, which carry their own times or none).
pub fn parse_text(format: Format, data: &str, timestamps: Option<&str>) -> Result<Trajectory, FormatError> {
    let error = |field: &str, message: &str| FormatError::new(format, None, field, message);
    if format != Format::KittiOxts && timestamps.is_some() {
        return Err(error("timestamps", "only the kitti_oxts format takes timestamps"));
    }
    match format {
        Format::Json => Err(error("format", "JSON trajectories are read by formats::json")),
        Format::KittiOxts => {
            let timestamps =
                timestamps.ok_or_else(|| error("timestamps", "kitti_oxts needs the drive's timestamps.txt"))?;
            kitti_oxts::parse(data, timestamps)
        }
        Format::KittiPoses => kitti_poses::parse(data),
        Format::Tum => tum::parse(data),
        Format::Euroc => euroc::parse(data),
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
    fn parse_text_refuses_json_and_misplaced_timestamps() {
        assert_eq!(parse_text(Format::Json, "{}", None).unwrap_err().field, "format");
        assert_eq!(parse_text(Format::KittiOxts, "", None).unwrap_err().field, "timestamps");
        assert_eq!(parse_text(Format::Tum, "", Some("x")).unwrap_err().field, "timestamps");
    }
}
