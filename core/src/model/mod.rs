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
/// variances and covariance (m²).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Moments {
    pub mean_x: f64,
    pub mean_y: f64,
    pub var_x: f64,
    pub var_y: f64,
    /// null for a model that does not give the cross term (the paper's).
    pub cov_xy: Option<f64>,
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

    /// [`Moments::to_array`] back, with `cov_xy` when `has_cov`.
    pub fn from_array([mean_x, mean_y, var_x, var_y, cov_xy]: [f64; 5], has_cov: bool) -> Self {
        Self { mean_x, mean_y, var_x, var_y, cov_xy: has_cov.then_some(cov_xy) }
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
}

impl MomentsSeries {
    /// Room for `n` steps; with a `cov_xy` column when `has_cov`.
    pub fn with_capacity(n: usize, has_cov: bool) -> Self {
        let column = || Vec::with_capacity(n);
        Self { mean_x: column(), mean_y: column(), var_x: column(), var_y: column(), cov_xy: has_cov.then(column) }
    }

    /// Append one step's moments (their `cov_xy` only to a series that has the column).
    pub fn push(&mut self, m: &Moments) {
        self.mean_x.push(m.mean_x);
        self.mean_y.push(m.mean_y);
        self.var_x.push(m.var_x);
        self.var_y.push(m.var_y);
        if let (Some(out), Some(c)) = (self.cov_xy.as_mut(), m.cov_xy) {
            out.push(c);
        }
    }

    /// Step `j` as CSV fields, each after a comma: `,mean_x,mean_y,var_x,var_y,cov_xy`, the last
    /// empty where the series has no `cov_xy`; numbers in full (shortest round-trip form).
    pub fn write_csv_fields(&self, j: usize, out: &mut impl std::fmt::Write) -> std::fmt::Result {
        write!(out, ",{},{},{},{},", self.mean_x[j], self.mean_y[j], self.var_x[j], self.var_y[j])?;
        self.cov_xy.as_ref().map_or(Ok(()), |c| write!(out, "{}", c[j]))
    }
}

/// The steps' moments, with a `cov_xy` column when the first step has one (a model's steps
/// all have it or all lack it).
impl FromIterator<Moments> for MomentsSeries {
    fn from_iter<I: IntoIterator<Item = Moments>>(steps: I) -> Self {
        let mut steps = steps.into_iter().peekable();
        let has_cov = steps.peek().is_some_and(|m| m.cov_xy.is_some());
        let mut series = Self::with_capacity(steps.size_hint().0, has_cov);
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
