//! The one moments type, from the model to the wire: [`Moments`] at one step and
//! [`MomentsSeries`] at every reported step (columnar). Every answer that carries the five
//! numbers (a prediction's models, a job's Monte Carlo, partial and measured moments, the
//! stream's moments) contains one of the two, flattened, so the fields are named once and
//! copied in one place ([`MomentsSeries::push`]).

use serde::{Deserialize, Serialize};

use super::Ellipse;

/// Moments of the position error (dead-reckoned minus true) after some step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Moments {
    /// Mean of the x error (m).
    pub mean_x: f64,
    /// Mean of the y error (m).
    pub mean_y: f64,
    /// Variance of the x error (m²).
    pub var_x: f64,
    /// Variance of the y error (m²).
    pub var_y: f64,
    /// Covariance of the x and y errors (m²); null for a model that does not give the cross
    /// term (the paper's).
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

    /// Whether every number is finite (JSON has no infinity).
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|x| x.is_finite())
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
        Self {
            mean_x: Vec::with_capacity(n),
            mean_y: Vec::with_capacity(n),
            var_x: Vec::with_capacity(n),
            var_y: Vec::with_capacity(n),
            cov_xy: has_cov.then(|| Vec::with_capacity(n)),
        }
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

    /// The columns by name, `cov_xy` where the series has it.
    pub fn columns(&self) -> impl Iterator<Item = (&'static str, &[f64])> {
        [("mean_x", &self.mean_x), ("mean_y", &self.mean_y), ("var_x", &self.var_x), ("var_y", &self.var_y)]
            .into_iter()
            .map(|(name, c)| (name, c.as_slice()))
            .chain(self.cov_xy.as_deref().map(|c| ("cov_xy", c)))
    }
}

/// The series of the steps' moments, with a `cov_xy` column when the first step has one (the
/// steps of one model all have it or all lack it).
impl FromIterator<Moments> for MomentsSeries {
    fn from_iter<I: IntoIterator<Item = Moments>>(steps: I) -> Self {
        let mut steps = steps.into_iter().peekable();
        let has_cov = steps.peek().is_some_and(|m| m.cov_xy.is_some());
        let mut series = Self::with_capacity(steps.size_hint().0, has_cov);
        steps.for_each(|m| series.push(&m));
        series
    }
}

/// The schema of `T` (moments, scalar or columnar) with `cov_xy` required and of `C`'s schema,
/// never null: for the Monte Carlo's moments, which always have the cross term (the shared type
/// says null for the paper's model).
#[cfg(feature = "openapi")]
pub fn schema_with_cross_term<T: utoipa::PartialSchema, C: utoipa::PartialSchema>(
) -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
    use utoipa::openapi::{schema::Schema, RefOr};
    let mut schema = T::schema();
    if let RefOr::T(Schema::Object(object)) = &mut schema {
        object.properties.insert("cov_xy".to_owned(), C::schema());
        object.required.push("cov_xy".to_owned());
    }
    schema
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(i: f64, cov: Option<f64>) -> Moments {
        Moments { mean_x: i, mean_y: -i, var_x: 2.0 * i, var_y: 3.0 * i, cov_xy: cov }
    }

    #[test]
    fn a_series_is_its_steps_column_by_column() {
        let s: MomentsSeries = (1..=3).map(|i| at(f64::from(i), Some(0.5 * f64::from(i)))).collect();
        assert_eq!(s.mean_x, [1.0, 2.0, 3.0]);
        assert_eq!(s.mean_y, [-1.0, -2.0, -3.0]);
        assert_eq!(s.var_x, [2.0, 4.0, 6.0]);
        assert_eq!(s.var_y, [3.0, 6.0, 9.0]);
        assert_eq!(s.cov_xy.as_deref(), Some(&[0.5, 1.0, 1.5][..]));
        let names: Vec<_> = s.columns().map(|(name, _)| name).collect();
        assert_eq!(names, ["mean_x", "mean_y", "var_x", "var_y", "cov_xy"]);
    }

    #[test]
    fn steps_without_the_cross_term_give_a_null_column() {
        let s: MomentsSeries = (1..=2).map(|i| at(f64::from(i), None)).collect();
        assert_eq!(s.cov_xy, None);
        assert_eq!(serde_json::to_value(&s).unwrap()["cov_xy"], serde_json::Value::Null);
        assert_eq!(s.columns().count(), 4);
        assert_eq!(serde_json::to_value(at(1.0, None)).unwrap()["cov_xy"], serde_json::Value::Null);
    }

    #[test]
    fn the_five_numbers_go_to_an_array_and_back() {
        let m = at(1.5, Some(-0.25));
        assert_eq!(m.to_array(), [1.5, -1.5, 3.0, 4.5, -0.25]);
        assert_eq!(Moments::from_array(m.to_array(), true), m);
        let paper = at(1.5, None);
        assert_eq!(paper.to_array()[4], 0.0);
        assert_eq!(Moments::from_array(paper.to_array(), false), paper);
        assert!(m.is_finite() && !at(f64::INFINITY, None).is_finite() && !at(1.0, Some(f64::NAN)).is_finite());
    }
}
