//! The error-moment models: pure, synchronous, allocation-free per step.
//!
//! Three models answer the same question — what are the mean and covariance of the dead-reckoned
//! position error after step n? — and sit behind one streaming trait, [`MomentModel`]:
//!
//! * [`ExactPropagator`] — docs/math.md §2 (and §4 for measured input): exact moments in O(1) per step.
//! * [`PaperPropagator`] — docs/math.md §3: Zhang et al. 2022, eqs. (20), (23), (24), as published.
//! * [`LinearizedPropagator`] — docs/math.md §5: first-order (EKF) covariance propagation.
//!
//! [`Propagator`] wraps the three in an enum so that callers (the prediction runner, the stream
//! sessions, the Monte Carlo comparison) dispatch statically and keep the state on the stack.
//!
//! Their answer, [`Moments`], is the one moments type from the model to the wire, and
//! [`MomentsSeries`] its columnar form: every answer that carries the five numbers contains one
//! of the two, flattened (docs/architecture.md, "One moments type").

mod ellipse;
mod exact;
mod linearized;
pub mod noise;
mod paper;
mod systematic;
#[cfg(test)]
mod tests;

pub use ellipse::{chi2_2dof_quantile, Ellipse, Level, LocalizationCheck, LocalizationSize, LocalizationThresholds};
pub use exact::ExactPropagator;
pub use linearized::LinearizedPropagator;
pub use noise::{Distribution, NoiseModel, StepNoise, Systematic};
pub use paper::PaperPropagator;
pub use systematic::{DEFAULT_HORIZON_S, MAX_NODES, NODE_TOLERANCE};

use serde::{Deserialize, Serialize};

/// One odometry step as measured (or as the true path, see [`InputKind`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Step {
    /// Distance travelled in the step (m).
    pub v: f64,
    /// Heading increment in the step (rad).
    pub theta: f64,
    /// Slip angle at the step (rad): velocity direction minus vehicle axis.
    pub beta: f64,
    /// Duration of the step (s); 0 when the input knows no time. Only the time-based noise terms
    /// (densities, yaw-rate bias) read it.
    pub dt: f64,
}

/// Moments of the position error (dead-reckoned minus true) after some step: means (m),
/// variances and covariance (m²); and of the heading error ψ̃ (dead-reckoned minus true heading,
/// rad) with its covariance with the position error (docs/math.md §2.5, §5, §7.8).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Moments {
    pub mean_x: f64,
    pub mean_y: f64,
    pub var_x: f64,
    pub var_y: f64,
    /// null for a model that does not give the cross term (the paper's).
    pub cov_xy: Option<f64>,
    /// Mean of the heading error (rad); null for a model without heading terms (the paper's).
    #[serde(default)]
    pub mean_heading: Option<f64>,
    /// Variance of the heading error (rad²); null for the paper's model.
    #[serde(default)]
    pub var_heading: Option<f64>,
    /// Covariance of the x error and the heading error (m·rad); null for the paper's model.
    #[serde(default)]
    pub cov_x_heading: Option<f64>,
    /// Covariance of the y error and the heading error (m·rad); null for the paper's model.
    #[serde(default)]
    pub cov_y_heading: Option<f64>,
}

impl Moments {
    /// The error ellipse at `confidence` (in (0, 1)); a model without `cov_xy` gives an
    /// axis-aligned ellipse.
    pub fn ellipse(&self, confidence: f64) -> Ellipse {
        Ellipse::from_covariance(self.var_x, self.var_y, self.cov_xy.unwrap_or(0.0), confidence)
    }

    /// The five numbers in field order, a missing `cov_xy` as 0 (for sums over runs).
    pub fn to_array(&self) -> [f64; 5] {
        [self.mean_x, self.mean_y, self.var_x, self.var_y, self.cov_xy.unwrap_or(0.0)]
    }

    /// [`Moments::to_array`] back, with `cov_xy` when `has_cov` (and no heading terms).
    pub fn from_array([mean_x, mean_y, var_x, var_y, cov_xy]: [f64; 5], has_cov: bool) -> Self {
        Self { mean_x, mean_y, var_x, var_y, cov_xy: has_cov.then_some(cov_xy), ..Self::default() }
    }

    /// The heading terms in field order `[mean, var, cov_x, cov_y]`, when the model gives them.
    pub fn heading(&self) -> Option<[f64; 4]> {
        Some([self.mean_heading?, self.var_heading?, self.cov_x_heading?, self.cov_y_heading?])
    }

    /// These moments with the heading terms `[mean, var, cov_x, cov_y]` (or none).
    pub fn with_heading(self, heading: Option<[f64; 4]>) -> Self {
        let get = |i: usize| heading.map(|h| h[i]);
        Self { mean_heading: get(0), var_heading: get(1), cov_x_heading: get(2), cov_y_heading: get(3), ..self }
    }
}

/// The moments at each reported step, columnar: entry j of every column is step j's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct MomentsSeries {
    /// Mean of the x error (m).
    pub mean_x: Vec<f64>,
    /// Mean of the y error (m).
    pub mean_y: Vec<f64>,
    /// Variance of the x error (m²).
    pub var_x: Vec<f64>,
    /// Variance of the y error (m²).
    pub var_y: Vec<f64>,
    /// Covariance of the x and y errors (m²); null for the paper's model, which has none.
    pub cov_xy: Option<Vec<f64>>,
    /// Mean of the heading error (rad); null for the paper's model, which has no heading terms.
    #[serde(default)]
    pub mean_heading: Option<Vec<f64>>,
    /// Variance of the heading error (rad²); null for the paper's model.
    #[serde(default)]
    pub var_heading: Option<Vec<f64>>,
    /// Covariance of the x error and the heading error (m·rad); null for the paper's model.
    #[serde(default)]
    pub cov_x_heading: Option<Vec<f64>>,
    /// Covariance of the y error and the heading error (m·rad); null for the paper's model.
    #[serde(default)]
    pub cov_y_heading: Option<Vec<f64>>,
}

impl MomentsSeries {
    /// The names of [`Self::write_csv_fields`]'s columns, with their units.
    pub const CSV_COLUMNS: [&'static str; 9] = [
        "mean_x_m",
        "mean_y_m",
        "var_x_m2",
        "var_y_m2",
        "cov_xy_m2",
        "mean_heading_rad",
        "var_heading_rad2",
        "cov_x_heading_m_rad",
        "cov_y_heading_m_rad",
    ];

    /// Room for `n` steps; with a `cov_xy` column when `has_cov` (and no heading columns).
    pub fn with_capacity(n: usize, has_cov: bool) -> Self {
        Self::with_columns(n, has_cov, false)
    }

    /// Room for `n` steps; with a `cov_xy` column when `has_cov`, the four heading columns when
    /// `has_heading`.
    pub fn with_columns(n: usize, has_cov: bool, has_heading: bool) -> Self {
        let column = || Vec::with_capacity(n);
        Self {
            mean_x: column(),
            mean_y: column(),
            var_x: column(),
            var_y: column(),
            cov_xy: has_cov.then(column),
            mean_heading: has_heading.then(column),
            var_heading: has_heading.then(column),
            cov_x_heading: has_heading.then(column),
            cov_y_heading: has_heading.then(column),
        }
    }

    /// Append one step's moments (their `cov_xy` and heading terms only to a series that has
    /// the columns).
    pub fn push(&mut self, m: &Moments) {
        self.mean_x.push(m.mean_x);
        self.mean_y.push(m.mean_y);
        self.var_x.push(m.var_x);
        self.var_y.push(m.var_y);
        if let (Some(out), Some(c)) = (self.cov_xy.as_mut(), m.cov_xy) {
            out.push(c);
        }
        let columns = [&mut self.mean_heading, &mut self.var_heading, &mut self.cov_x_heading, &mut self.cov_y_heading];
        for (column, value) in
            columns.into_iter().zip([m.mean_heading, m.var_heading, m.cov_x_heading, m.cov_y_heading])
        {
            if let (Some(out), Some(v)) = (column.as_mut(), value) {
                out.push(v);
            }
        }
    }

    /// Step `j`'s moments back.
    pub fn get(&self, j: usize) -> Moments {
        let at = |c: &Option<Vec<f64>>| c.as_ref().map(|c| c[j]);
        Moments {
            mean_x: self.mean_x[j],
            mean_y: self.mean_y[j],
            var_x: self.var_x[j],
            var_y: self.var_y[j],
            cov_xy: at(&self.cov_xy),
            mean_heading: at(&self.mean_heading),
            var_heading: at(&self.var_heading),
            cov_x_heading: at(&self.cov_x_heading),
            cov_y_heading: at(&self.cov_y_heading),
        }
    }

    /// Step `j` as CSV fields, each after a comma: `,mean_x,mean_y,var_x,var_y,cov_xy` and the
    /// four heading terms (`,mean_heading,var_heading,cov_x_heading,cov_y_heading`), each empty
    /// where the series has no such column; numbers in full (shortest round-trip form).
    pub fn write_csv_fields(&self, j: usize, out: &mut impl std::fmt::Write) -> std::fmt::Result {
        write!(out, ",{},{},{},{},", self.mean_x[j], self.mean_y[j], self.var_x[j], self.var_y[j])?;
        self.cov_xy.as_ref().map_or(Ok(()), |c| write!(out, "{}", c[j]))?;
        for column in [&self.mean_heading, &self.var_heading, &self.cov_x_heading, &self.cov_y_heading] {
            out.write_char(',')?;
            column.as_ref().map_or(Ok(()), |c| write!(out, "{}", c[j]))?;
        }
        Ok(())
    }
}

/// The steps' moments, with a `cov_xy` column when the first step has one and the heading
/// columns when it has those (a model's steps all have them or all lack them).
impl FromIterator<Moments> for MomentsSeries {
    fn from_iter<I: IntoIterator<Item = Moments>>(steps: I) -> Self {
        let mut steps = steps.into_iter().peekable();
        let has_cov = steps.peek().is_some_and(|m| m.cov_xy.is_some());
        let has_heading = steps.peek().is_some_and(|m| m.heading().is_some());
        let mut series = Self::with_columns(steps.size_hint().0, has_cov, has_heading);
        steps.for_each(|m| series.push(&m));
        series
    }
}

/// `T`'s schema with `cov_xy` required and of `C`'s schema (never null): for the Monte Carlo's
/// moments, which always have the cross term.
#[cfg(feature = "openapi")]
pub fn schema_with_cross_term<T: utoipa::PartialSchema, C: utoipa::PartialSchema>(
) -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
    let mut schema = T::schema();
    if let utoipa::openapi::RefOr::T(utoipa::openapi::schema::Schema::Object(object)) = &mut schema {
        object.properties.insert("cov_xy".to_owned(), C::schema());
        object.required.push("cov_xy".to_owned());
    }
    schema
}

/// Which of the three models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// Exact mean and covariance (docs/math.md §2).
    Exact,
    /// The paper's mean (eq. 20/23) and variance bound (eq. 24 form), no covariance.
    Paper,
    /// First-order EKF propagation (docs/math.md §5): zero mean.
    Linearized,
}

impl ModelKind {
    pub const ALL: [ModelKind; 3] = [Self::Exact, Self::Paper, Self::Linearized];

    pub fn name(self) -> &'static str {
        match self {
            Self::Exact => "exact",
            Self::Paper => "paper",
            Self::Linearized => "linearized",
        }
    }
}

/// What the step values describe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    /// The true path (the moments are exact given it).
    #[default]
    Reference,
    /// The noisy measurements themselves, as a fleet logger has them (docs/math.md §4).
    Measured,
}

/// Where a model's error starts: at the origin with no error by default, or at a position fix
/// whose own uncertainty carries into everything after it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Origin {
    /// Heading at the origin (rad): `psi0` of docs/math.md §1.
    pub heading: f64,
    /// sd of the heading error at the origin (rad, Gaussian): the initial-heading term of docs/math.md §2.
    pub heading_sd: f64,
    /// Covariance of the position error at the origin, `[[xx, xy], [xy, yy]]` (m²).
    pub position_cov: [[f64; 2]; 2],
}

/// Parse a lowercase name, listing the accepted ones on failure (for the CLI; serde has its own).
macro_rules! from_str_by_name {
    ($ty:ty, $all:expr) => {
        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                $all.into_iter().find(|k| k.name() == s).ok_or_else(|| {
                    let names: Vec<_> = $all.iter().map(|k| k.name()).collect();
                    format!("unknown {s:?}; expected one of {}", names.join(", "))
                })
            }
        }
    };
}

from_str_by_name!(ModelKind, ModelKind::ALL);
from_str_by_name!(Distribution, Distribution::ALL);
from_str_by_name!(InputKind, [InputKind::Reference, InputKind::Measured]);

impl InputKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Reference => "reference",
            Self::Measured => "measured",
        }
    }
}

/// What every model is configured with, besides the steps.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ModelConfig {
    pub distribution: Distribution,
    pub input: InputKind,
    pub origin: Origin,
    /// Per-run systematic errors (docs/math.md §7); zero for the white-noise model.
    pub systematic: Systematic,
}

/// A streaming error-moment model: push steps, read the moments after the last one.
pub trait MomentModel {
    /// Advance by one step with that step's noise sds.
    fn push(&mut self, step: &Step, noise: &StepNoise);
    /// Moments of the position error after the last pushed step (all zero before the first,
    /// apart from the origin's position covariance).
    fn moments(&self) -> Moments;
    /// Restart the error from `origin` (a GPS or landmark fix), keeping the configuration.
    fn reset(&mut self, origin: &Origin);
}

/// The three models as one statically dispatched type.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Propagator {
    Exact(ExactPropagator),
    Paper(PaperPropagator),
    Linearized(LinearizedPropagator),
}

impl Propagator {
    pub fn new(kind: ModelKind, config: &ModelConfig) -> Self {
        match kind {
            ModelKind::Exact => Self::Exact(ExactPropagator::new(config)),
            ModelKind::Paper => Self::Paper(PaperPropagator::new(config)),
            ModelKind::Linearized => Self::Linearized(LinearizedPropagator::new(config)),
        }
    }

    pub fn kind(&self) -> ModelKind {
        match self {
            Self::Exact(_) => ModelKind::Exact,
            Self::Paper(_) => ModelKind::Paper,
            Self::Linearized(_) => ModelKind::Linearized,
        }
    }
}

impl MomentModel for Propagator {
    #[inline]
    fn push(&mut self, step: &Step, noise: &StepNoise) {
        match self {
            Self::Exact(m) => m.push(step, noise),
            Self::Paper(m) => m.push(step, noise),
            Self::Linearized(m) => m.push(step, noise),
        }
    }

    fn moments(&self) -> Moments {
        match self {
            Self::Exact(m) => m.moments(),
            Self::Paper(m) => m.moments(),
            Self::Linearized(m) => m.moments(),
        }
    }

    fn reset(&mut self, origin: &Origin) {
        match self {
            Self::Exact(m) => m.reset(origin),
            Self::Paper(m) => m.reset(origin),
            Self::Linearized(m) => m.reset(origin),
        }
    }
}

/// The nominal dead-reckoned pose (docs/math.md §1): what the vehicle believes, no error model.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DeadReckoner {
    pub x: f64,
    pub y: f64,
    /// Vehicle heading psi (rad), unwrapped.
    pub heading: f64,
}

impl DeadReckoner {
    pub fn new(x: f64, y: f64, heading: f64) -> Self {
        Self { x, y, heading }
    }

    /// Apply one step: turn by `theta`, then move `v` along the course `heading + beta`.
    #[inline]
    pub fn push(&mut self, step: &Step) {
        self.heading += step.theta;
        let (s, c) = crate::math::sin_cos_checked(self.heading + step.beta);
        self.x += step.v * c;
        self.y += step.v * s;
    }
}
