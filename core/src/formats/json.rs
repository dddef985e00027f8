//! The JSON trajectory: columnar `{"v":[…],"theta":[…],"beta":[…]}` (beta optional), rows
//! `{"steps":[{"v":…,"theta":…,"beta":…},…]}`, or a text file in another format carried as a
//! string, `{"format":"kitti_oxts","data":"…","timestamps":"…"}` (or
//! `{"format":"kitti_poses","data":"…","times":"…"}`). Per-step sigma arrays (`sigma_v`,
//! `sigma_theta`, `sigma_beta`) are optional in the first two forms.
//!
//! Time: the file formats bring their own (OXTS and KITTI-poses time files, TUM and EuRoC
//! stamps). Otherwise at most one of `t` (the `steps + 1` pose times, s), `dt` (the `steps`
//! durations, s) or `rate_hz` (a constant step rate) gives it. The time-based noise terms need
//! it (see [`crate::predict::NoiseSpec`]).
//!
//! The same document is the `trajectory` field of `POST /v1/predictions` and a `--format json`
//! file for the CLI, so its validation lives here and reports JSON pointers relative to it.

use serde::Deserialize;

use super::{Format, FormatError, ReadOptions, ReadReport, StepSigmas, Trajectory};

/// The JSON trajectory document (see the module docs for its three forms).
#[derive(Debug, Clone, Default, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
    /// A text file in another format, carried in `data`; detected from the content when `data`
    /// comes without it.
    pub format: Option<Format>,
    /// The file's content (for `kitti_oxts`: the frame lines, one per frame, in order).
    pub data: Option<String>,
    /// `kitti_oxts` only: the drive's `timestamps.txt`.
    pub timestamps: Option<String>,
    /// `kitti_poses` only: the sequence's `times.txt` (one time in seconds per pose).
    pub times: Option<String>,
    /// Time of each pose (s): `steps + 1` strictly increasing values, the start first.
    pub t: Option<Vec<f64>>,
    /// Duration of each step (s): `steps` positive values.
    pub dt: Option<Vec<f64>>,
    /// A constant step rate (steps per second), for a logger sampling at a fixed rate.
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, example = 10.0))]
    pub rate_hz: Option<f64>,
    /// A trajectory already read from a non-JSON body (a ROS 2 bag, `src/api/bag.rs`); never
    /// in the JSON.
    #[serde(skip)]
    pub decoded: Option<Box<Trajectory>>,
    /// The format `decoded` was read from, when it has one (a KITTI drive folder); never in the
    /// JSON.
    #[serde(skip)]
    pub decoded_format: Option<Format>,
}

/// One step in the row form.
#[derive(Debug, Clone, Copy, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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

    /// An error of [`TrajectoryInput::into_trajectory_with`] seen from the request: under
    /// `/trajectory`, except `/plane` and `/on_bad_time`, which are the request's own fields.
    pub fn under_trajectory(self) -> Self {
        if matches!(self.pointer.as_str(), "/plane" | "/on_bad_time") {
            self
        } else {
            self.under("/trajectory")
        }
    }

    /// The same error seen from a parent document: `/v/3` under `/trajectory`.
    pub fn under(mut self, parent: &str) -> Self {
        self.pointer = format!("{parent}{}", self.pointer);
        self
    }
}

impl From<FormatError> for FieldError {
    fn from(e: FormatError) -> Self {
        let pointer = match e.field.as_str() {
            "timestamps" if e.format == Format::KittiPoses => "/times",
            "timestamps" => "/timestamps",
            "times" => "/times",
            "format" => "/format",
            // The request's own options, not the trajectory's (see `under_trajectory`).
            "plane" => "/plane",
            "on_bad_time" => "/on_bad_time",
            _ => "/data",
        };
        FieldError::new(pointer, e.to_string())
    }
}

impl TrajectoryInput {
    /// Validate and convert; `max_steps` bounds the trajectory length.
    pub fn into_trajectory(self, max_steps: usize) -> Result<Trajectory, FieldError> {
        self.into_trajectory_with(max_steps, &ReadOptions::default()).map(|(t, _)| t)
    }

    /// [`Self::into_trajectory`] with the request's read options; also says what reading did
    /// (the format, detected when only `data` is given, the plane, dropped records).
    pub fn into_trajectory_with(
        self,
        max_steps: usize,
        read: &ReadOptions,
    ) -> Result<(Trajectory, ReadReport), FieldError> {
        if let Some(trajectory) = self.decoded {
            if let Some((field, why)) = read.misfit(self.decoded_format) {
                return Err(FieldError::new(format!("/{field}"), why));
            }
            validate(&trajectory, max_steps)?;
            return Ok((*trajectory, ReadReport { format: self.decoded_format, ..Default::default() }));
        }
        let time = TimeInput { t: self.t.clone(), dt: self.dt.clone(), rate_hz: self.rate_hz };
        let (mut trajectory, report) = self.into_untimed(read)?;
        validate(&trajectory, max_steps)?;
        if let Some(t) = time.resolve(trajectory.len())? {
            if trajectory.has_time() {
                return Err(FieldError::new(time.pointer(), "the file already carries its times; leave this out"));
            }
            trajectory.t = Some(t);
        }
        Ok((trajectory, report))
    }

    fn into_untimed(mut self, read: &ReadOptions) -> Result<(Trajectory, ReadReport), FieldError> {
        let columnar = self.v.is_some() || self.theta.is_some() || self.beta.is_some();
        // `data` alone: the format from the content, by the same function as the command line.
        if self.format.is_none() && !columnar && self.steps.is_none() {
            if let Some(data) = &self.data {
                let format = super::detect(data).map_err(|m| FieldError::new("/format", m))?;
                self.format = Some(format);
            }
        }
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
        if self.format.is_none() {
            if let Some((field, why)) = read.misfit(None) {
                return Err(FieldError::new(format!("/{field}"), why));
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
            if self.times.is_some() && format != Format::KittiPoses {
                return Err(FieldError::new("/times", "only the kitti_poses format takes a times file"));
            }
            if self.timestamps.is_some() && format != Format::KittiOxts {
                return Err(FieldError::new(
                    "/timestamps",
                    "only the kitti_oxts format takes timestamps (kitti_poses: times)",
                ));
            }
            return Ok(super::parse_text_with(
                format,
                &data,
                self.timestamps.as_deref().or(self.times.as_deref()),
                read,
            )?);
        } else {
            for (name, present) in [
                ("data", self.data.is_some()),
                ("timestamps", self.timestamps.is_some()),
                ("times", self.times.is_some()),
            ] {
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
                t: None,
            }
        };
        Ok((trajectory, ReadReport::default()))
    }
}

/// The three ways a JSON document (or a stream message) gives time, before validation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TimeInput {
    pub t: Option<Vec<f64>>,
    pub dt: Option<Vec<f64>>,
    pub rate_hz: Option<f64>,
}

impl TimeInput {
    /// The pointer of the field given (for errors about the time as a whole).
    pub fn pointer(&self) -> &'static str {
        if self.t.is_some() {
            "/t"
        } else if self.dt.is_some() {
            "/dt"
        } else {
            "/rate_hz"
        }
    }

    /// The `steps + 1` pose times (starting at 0 for `dt` and `rate_hz`, as given for `t`), or
    /// `None` when no time is given. At most one of the three may be present.
    pub fn resolve(&self, steps: usize) -> Result<Option<Vec<f64>>, FieldError> {
        let given = [self.t.is_some(), self.dt.is_some(), self.rate_hz.is_some()];
        if given.iter().filter(|g| **g).count() > 1 {
            let second = if self.t.is_some() && self.dt.is_some() { "/dt" } else { "/rate_hz" };
            return Err(FieldError::new(second, "give the time one way only: t, dt or rate_hz"));
        }
        if let Some(t) = &self.t {
            super::check_times(t, steps).map_err(|(i, m)| match i {
                Some(i) => FieldError::new(format!("/t/{i}"), m),
                None => FieldError::new("/t", m),
            })?;
            return Ok(Some(t.clone()));
        }
        if let Some(dt) = &self.dt {
            if dt.len() != steps {
                return Err(FieldError::new("/dt", format!("has {} entries but there are {steps} steps", dt.len())));
            }
            return super::times_from_dt(dt).map(Some).map_err(|(i, m)| FieldError::new(format!("/dt/{i}"), m));
        }
        if let Some(rate) = self.rate_hz {
            return super::times_from_rate(rate, steps).map(Some).map_err(|m| FieldError::new("/rate_hz", m));
        }
        Ok(None)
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
    if let Some(times) = &t.t {
        super::check_times(times, n).map_err(|(i, m)| match i {
            Some(i) => FieldError::new(format!("/t/{i}"), m),
            None => FieldError::new("/t", m),
        })?;
    }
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
            // As for the noise's sds: a larger one overflows the variances (crate::model::noise::MAX_SD).
            if let Some(i) = column.iter().position(|x| *x > crate::model::noise::MAX_SD) {
                let max = crate::model::noise::MAX_SD;
                return Err(FieldError::new(format!("/{name}/{i}"), format!("must be at most {max:e}")));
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
    fn time_from_t_dt_or_rate() {
        let t = doc(r#"{"v":[1,2],"theta":[0,0],"t":[5,5.1,5.3]}"#).unwrap();
        assert_eq!(t.t, Some(vec![5.0, 5.1, 5.3]));
        assert!((t.dt(1).unwrap() - 0.2).abs() < 1e-12);
        let d = doc(r#"{"v":[1,2],"theta":[0,0],"dt":[0.1,0.2]}"#).unwrap();
        assert_eq!(d.t, Some(vec![0.0, 0.1, 0.1 + 0.2]));
        let r = doc(r#"{"v":[1,2],"theta":[0,0],"rate_hz":4}"#).unwrap();
        assert_eq!(r.t, Some(vec![0.0, 0.25, 0.5]));
        assert_eq!(r.step(0).dt, 0.25);
        let none = doc(r#"{"v":[1],"theta":[0]}"#).unwrap();
        assert!(!none.has_time() && none.dt(0).is_none() && none.step(0).dt == 0.0);
    }

    #[test]
    fn time_errors_name_the_field() {
        for (text, pointer) in [
            (r#"{"v":[1,2],"theta":[0,0],"t":[0,1]}"#, "/t"),
            (r#"{"v":[1,2],"theta":[0,0],"t":[0,2,1]}"#, "/t/2"),
            (r#"{"v":[1,2],"theta":[0,0],"dt":[0.1]}"#, "/dt"),
            (r#"{"v":[1,2],"theta":[0,0],"dt":[0.1,-1]}"#, "/dt/1"),
            (r#"{"v":[1],"theta":[0],"rate_hz":-1}"#, "/rate_hz"),
            (r#"{"v":[1],"theta":[0],"t":[0,1],"dt":[1]}"#, "/dt"),
            (r#"{"v":[1],"theta":[0],"dt":[1],"rate_hz":1}"#, "/rate_hz"),
            (r#"{"format":"kitti_oxts","data":"","times":"0"}"#, "/times"),
            (r#"{"format":"kitti_poses","data":"","timestamps":"0"}"#, "/timestamps"),
            (r#"{"v":[1],"theta":[0],"times":"0\n1"}"#, "/times"),
        ] {
            let e = doc(text).map(|_| ()).unwrap_err();
            assert_eq!(e.pointer, pointer, "{text}: {e}");
        }
    }

    #[test]
    fn kitti_poses_take_a_times_file() {
        let poses = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 2\n1 0 0 0 0 1 0 0 0 0 1 3\n";
        let json = serde_json::json!({"format": "kitti_poses", "data": poses, "times": "1.0\n1.1\n1.3\n"});
        let t = serde_json::from_value::<TrajectoryInput>(json).unwrap().into_trajectory(10).unwrap();
        let times = t.t.unwrap();
        assert!((times[2] - 0.3).abs() < 1e-12 && times[0] == 0.0, "{times:?}");
        let bad = serde_json::json!({"format": "kitti_poses", "data": poses, "times": "1.0\n1.1\n"});
        let e = serde_json::from_value::<TrajectoryInput>(bad).unwrap().into_trajectory(10).unwrap_err();
        assert_eq!(e.pointer, "/times", "{e}");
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
