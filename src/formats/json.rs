//! The JSON trajectory: columnar `{"v":[…],"theta":[…],"beta":[…]}` (beta optional), rows
//! `{"steps":[{"v":…,"theta":…,"beta":…},…]}`, or a text file in another format carried as a
//! string, `{"format":"kitti_oxts","data":"…","timestamps":"…"}`. Per-step sigma arrays
//! (`sigma_v`, `sigma_theta`, `sigma_beta`) are optional in the first two forms.
//!
//! The same document is the `trajectory` field of `POST /v1/predictions` and a `--format json`
//! file for the CLI, so its validation lives here and reports JSON pointers relative to it.

use serde::Deserialize;

use super::{Format, FormatError, StepSigmas, Trajectory};

/// The JSON trajectory document (see the module docs for its three forms).
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryInput {
    /// Columnar: distance per step (m).
    pub v: Option<Vec<f64>>,
    /// Columnar: heading increment per step (rad).
    pub theta: Option<Vec<f64>>,
    /// Columnar: slip angle per step (rad); all zero when absent.
    pub beta: Option<Vec<f64>>,
    /// Rows: one object per step.
    #[serde(default, deserialize_with = "super::object::objects_opt")]
    pub steps: Option<Vec<RowStep>>,
    /// Per-step sd of the distance error (m), overriding `noise.sigma_v`.
    pub sigma_v: Option<Vec<f64>>,
    /// Per-step sd of the heading-increment error (rad).
    pub sigma_theta: Option<Vec<f64>>,
    /// Per-step sd of the slip error (rad).
    pub sigma_beta: Option<Vec<f64>>,
    /// A text file in another format, carried in `data`.
    pub format: Option<Format>,
    /// The file's content (for `kitti_oxts`: the frame lines, one per frame, in order).
    pub data: Option<String>,
    /// `kitti_oxts` only: the drive's `timestamps.txt`.
    pub timestamps: Option<String>,
}

/// One step in the row form.
#[derive(Debug, Clone, Copy, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RowStep {
    pub v: f64,
    pub theta: f64,
    #[serde(default)]
    pub beta: f64,
}

/// A client mistake in a JSON document: where (a JSON pointer, RFC 6901) and what.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{pointer}: {message}")]
pub struct FieldError {
    pub pointer: String,
    pub message: String,
}

impl FieldError {
    pub fn new(pointer: impl Into<String>, message: impl Into<String>) -> Self {
        Self { pointer: pointer.into(), message: message.into() }
    }

    /// The same error seen from a parent document: `/v/3` under `/trajectory`.
    pub fn under(mut self, parent: &str) -> Self {
        self.pointer = format!("{parent}{}", self.pointer);
        self
    }
}

impl From<FormatError> for FieldError {
    fn from(e: FormatError) -> Self {
        let pointer = if e.field == "timestamps" { "/timestamps" } else { "/data" };
        FieldError::new(pointer, e.to_string())
    }
}

impl TrajectoryInput {
    /// Validate and convert; `max_steps` bounds the trajectory length.
    pub fn into_trajectory(self, max_steps: usize) -> Result<Trajectory, FieldError> {
        let columnar = self.v.is_some() || self.theta.is_some() || self.beta.is_some();
        let forms = [columnar, self.steps.is_some(), self.format.is_some()];
        match forms.iter().filter(|f| **f).count() {
            0 => {
                return Err(FieldError::new(
                    "",
                    "give one of: columnar v/theta/beta arrays, steps rows, or format + data",
                ))
            }
            1 => {}
            _ => {
                return Err(FieldError::new(
                    "",
                    "give only one of: columnar v/theta/beta arrays, steps rows, or format + data",
                ))
            }
        }
        let trajectory = if let Some(format) = self.format {
            if format == Format::Json {
                return Err(FieldError::new(
                    "/format",
                    "\"json\" is this document itself: send v/theta/beta or steps directly",
                ));
            }
            for (name, present) in [
                ("sigma_v", self.sigma_v.is_some()),
                ("sigma_theta", self.sigma_theta.is_some()),
                ("sigma_beta", self.sigma_beta.is_some()),
            ] {
                if present {
                    return Err(FieldError::new(
                        format!("/{name}"),
                        "per-step sigmas go with the columnar or row form, not with a file",
                    ));
                }
            }
            let data = self.data.ok_or_else(|| FieldError::new("/data", "required with format"))?;
            super::parse_text(format, &data, self.timestamps.as_deref())?
        } else {
            for (name, present) in [("data", self.data.is_some()), ("timestamps", self.timestamps.is_some())] {
                if present {
                    return Err(FieldError::new(format!("/{name}"), "only allowed together with format"));
                }
            }
            let (v, theta, beta) = if let Some(rows) = self.steps {
                let mut v = Vec::with_capacity(rows.len());
                let mut theta = Vec::with_capacity(rows.len());
                let mut beta = Vec::with_capacity(rows.len());
                for r in &rows {
                    v.push(r.v);
                    theta.push(r.theta);
                    beta.push(r.beta);
                }
                (v, theta, beta)
            } else {
                let v = self.v.ok_or_else(|| FieldError::new("/v", "required in the columnar form"))?;
                let theta = self.theta.ok_or_else(|| FieldError::new("/theta", "required in the columnar form"))?;
                let n = v.len();
                let beta = self.beta.unwrap_or_else(|| vec![0.0; n]);
                (v, theta, beta)
            };
            Trajectory {
                v,
                theta,
                beta,
                sigmas: StepSigmas {
                    sigma_v: self.sigma_v,
                    sigma_theta: self.sigma_theta,
                    sigma_beta: self.sigma_beta,
                },
                initial_heading: None,
                reference: None,
            }
        };
        validate(&trajectory, max_steps)?;
        Ok(trajectory)
    }
}

/// Shape and range checks shared by every form: equal lengths, non-empty, within the limit,
/// finite values, non-negative sigmas. (JSON itself cannot spell NaN or infinity, but the text
/// formats can, and a value like 1e308·10 overflows on the way in.)
pub fn validate(t: &Trajectory, max_steps: usize) -> Result<(), FieldError> {
    let n = t.v.len();
    if n == 0 {
        return Err(FieldError::new("/v", "the trajectory has no steps"));
    }
    if n > max_steps {
        return Err(FieldError::new("/v", format!("{n} steps is over the limit of {max_steps}")));
    }
    let columns: [(&str, Option<&Vec<f64>>, bool); 6] = [
        ("v", Some(&t.v), false),
        ("theta", Some(&t.theta), false),
        ("beta", Some(&t.beta), false),
        ("sigma_v", t.sigmas.sigma_v.as_ref(), true),
        ("sigma_theta", t.sigmas.sigma_theta.as_ref(), true),
        ("sigma_beta", t.sigmas.sigma_beta.as_ref(), true),
    ];
    for (name, column, is_sigma) in columns {
        let Some(column) = column else { continue };
        if column.len() != n {
            return Err(FieldError::new(format!("/{name}"), format!("has {} entries but v has {n}", column.len())));
        }
        if let Some(i) = column.iter().position(|x| !x.is_finite()) {
            return Err(FieldError::new(format!("/{name}/{i}"), "must be a finite number"));
        }
        if is_sigma {
            if let Some(i) = column.iter().position(|x| *x < 0.0) {
                return Err(FieldError::new(format!("/{name}/{i}"), "a standard deviation cannot be negative"));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc(s: &str) -> Result<Trajectory, FieldError> {
        serde_json::from_str::<TrajectoryInput>(s).unwrap().into_trajectory(1000)
    }

    #[test]
    fn columnar_and_rows_agree() {
        let a = doc(r#"{"v":[1,2],"theta":[0.1,0.2],"beta":[0,0.01]}"#).unwrap();
        let b = doc(r#"{"steps":[{"v":1,"theta":0.1},{"v":2,"theta":0.2,"beta":0.01}]}"#).unwrap();
        assert_eq!(a, b);
        assert_eq!(doc(r#"{"v":[1],"theta":[0]}"#).unwrap().beta, vec![0.0]);
    }

    #[test]
    fn errors_name_the_field() {
        let e = doc(r#"{"v":[1,2],"theta":[0.1]}"#).unwrap_err();
        assert_eq!(e.pointer, "/theta");
        let e = doc(r#"{"v":[1],"theta":[0],"sigma_v":[-1]}"#).unwrap_err();
        assert_eq!(e.pointer, "/sigma_v/0");
        let e = doc(r#"{"v":[],"theta":[]}"#).unwrap_err();
        assert_eq!(e.pointer, "/v");
        let e = doc(r#"{"v":[1],"theta":[0],"steps":[]}"#).unwrap_err();
        assert_eq!(e.pointer, "");
    }
}
