//! Confidence ellipse of a 2-D Gaussian-shaped error from its covariance, and the two sizes
//! Autoware's `localization_error_monitor` checks: the long radius of the ellipse and its size
//! lateral to the vehicle, both at a scale of k standard deviations (k = 3 by default).
//!
//! For `Σ = [[var_x, cov], [cov, var_y]]` and heading ψ:
//! * long radius `= k·sqrt(λ_max(Σ))`, the semi-axis along the principal direction;
//! * lateral size `= k·sqrt(nᵀ Σ n)` with `n = (−sin ψ, cos ψ)` the unit normal to the heading,
//!   i.e. `k·sqrt(Σ_body[1][1])` of `Σ_body = Rᵀ(ψ) Σ R(ψ)`, the covariance in the body frame —
//!   what Autoware computes (`calc_ellipse_size_lateral_direction`).
//!
//! Both describe the spread around the error's mean (the covariance), as Autoware's monitor does
//! with the localizer's covariance; a bias shows in the moments' `mean_x`/`mean_y`.

use serde::Serialize;

/// Semi-axes (m) and orientation (rad, of the major axis from +x, in (−π/2, π/2]). The one
/// ellipse type from the model to the stream's wire (named `EllipseAxes` there).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
#[cfg_attr(
    feature = "openapi",
    derive(utoipa::ToSchema),
    schema(as = EllipseAxes, description = "The error ellipse at the session's confidence.")
)]
pub struct Ellipse {
    /// Semi-major axis (m).
    pub semi_major: f64,
    /// Semi-minor axis (m).
    pub semi_minor: f64,
    /// Angle of the major axis from +x (rad).
    pub orientation: f64,
}

/// Quantile of the χ² distribution with two degrees of freedom: `−2 ln(1 − p)`.
/// (5.991 at p = 0.95.)
pub fn chi2_2dof_quantile(p: f64) -> f64 {
    -2.0 * (-p).ln_1p()
}

impl Ellipse {
    /// The region `eᵀ Σ⁻¹ e ≤ χ²₂(confidence)` for `Σ = [[var_x, cov], [cov, var_y]]`. Finite
    /// for every finite Σ: variances near `f64::MAX`, whose eigenvalue times the quantile
    /// overflows, are scaled first (the axes of `Σ / s` times `√s`), so a huge but finite
    /// covariance never becomes an infinite axis (JSON `null`).
    pub fn from_covariance(var_x: f64, var_y: f64, cov: f64, confidence: f64) -> Self {
        let e = Self::unscaled(var_x, var_y, cov, confidence);
        if e.semi_major.is_finite() {
            return e;
        }
        match overflow_scale(var_x, var_y, cov) {
            Some(s) => {
                let e = Self::unscaled(var_x / s, var_y / s, cov / s, confidence);
                let r = s.sqrt();
                Self { semi_major: e.semi_major * r, semi_minor: e.semi_minor * r, orientation: e.orientation }
            }
            None => e,
        }
    }

    fn unscaled(var_x: f64, var_y: f64, cov: f64, confidence: f64) -> Self {
        let half_sum = 0.5 * (var_x + var_y);
        let half_diff = 0.5 * (var_x - var_y);
        let radius = half_diff.hypot(cov);
        let k = chi2_2dof_quantile(confidence);
        // Rounding can push the smaller eigenvalue of a near-singular matrix just below zero.
        let major = (half_sum + radius).max(0.0);
        let minor = (half_sum - radius).max(0.0);
        Self {
            semi_major: (k * major).sqrt(),
            semi_minor: (k * minor).sqrt(),
            orientation: 0.5 * cov.atan2(half_diff) * if radius == 0.0 { 0.0 } else { 1.0 },
        }
    }
}

/// The largest magnitude of a finite covariance, to divide it by when its eigenvalues overflow
/// (`None` when an entry is not finite or all are 0: nothing to rescale).
fn overflow_scale(var_x: f64, var_y: f64, cov: f64) -> Option<f64> {
    let s = var_x.abs().max(var_y.abs()).max(cov.abs());
    (s.is_finite() && s > 0.0 && [var_x, var_y, cov].iter().all(|v| v.is_finite())).then_some(s)
}

/// Autoware's `localization_error_monitor` defaults: scale 3, long radius warn 1.2 m / error
/// 1.5 m, lateral size warn 0.25 m / error 0.3 m.
pub const AUTOWARE_SCALE: f64 = 3.0;
pub const AUTOWARE_WARN_LONG_RADIUS_M: f64 = 1.2;
pub const AUTOWARE_ERROR_LONG_RADIUS_M: f64 = 1.5;
pub const AUTOWARE_WARN_LATERAL_M: f64 = 0.25;
pub const AUTOWARE_ERROR_LATERAL_M: f64 = 0.3;

/// The long radius and the lateral (body-frame) size of the error ellipse at `scale` sds (m).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LocalizationSize {
    pub long_radius: f64,
    pub lateral: f64,
}

impl LocalizationSize {
    /// The sizes of `Σ = [[var_x, cov], [cov, var_y]]` for a vehicle heading `heading` (rad, from
    /// +x, counter-clockwise), at `scale` standard deviations (module docs).
    /// Finite for every finite Σ (scaled like [`Ellipse::from_covariance`] when it overflows)
    /// and a `scale` whose product with the sizes fits an f64.
    pub fn from_covariance(var_x: f64, var_y: f64, cov: f64, heading: f64, scale: f64) -> Self {
        let size = Self::unscaled(var_x, var_y, cov, heading, scale);
        if size.long_radius.is_finite() && size.lateral.is_finite() {
            return size;
        }
        match overflow_scale(var_x, var_y, cov) {
            Some(s) => {
                let size = Self::unscaled(var_x / s, var_y / s, cov / s, heading, 1.0);
                let r = s.sqrt();
                Self { long_radius: scale * (size.long_radius * r), lateral: scale * (size.lateral * r) }
            }
            None => size,
        }
    }

    fn unscaled(var_x: f64, var_y: f64, cov: f64, heading: f64, scale: f64) -> Self {
        let half_sum = 0.5 * (var_x + var_y);
        let largest = (half_sum + (0.5 * (var_x - var_y)).hypot(cov)).max(0.0);
        let (s, c) = heading.sin_cos();
        // nᵀ Σ n with n = (−s, c); clamped like the eigenvalue, against rounding below zero.
        let lateral_var = (var_x * s * s - 2.0 * cov * s * c + var_y * c * c).max(0.0);
        Self { long_radius: scale * largest.sqrt(), lateral: scale * lateral_var.sqrt() }
    }
}

/// A diagnostic level, as in Autoware's diagnostics (OK, WARN, ERROR).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    #[default]
    Ok,
    Warn,
    Error,
}

impl Level {
    /// Autoware's rule: WARN from `warn` on, ERROR from `error` on (both inclusive).
    pub fn of(value: f64, warn: f64, error: f64) -> Self {
        if value >= error {
            Self::Error
        } else if value >= warn {
            Self::Warn
        } else {
            Self::Ok
        }
    }
}

/// The largest `scale` a localization spec may take: sizes are taken at this many standard
/// deviations at most.
pub const MAX_SCALE: f64 = 100.0;

/// The largest threshold a localization spec may set, in metres.
pub const MAX_THRESHOLD_M: f64 = 1e9;

/// The scale and the warn/error thresholds of the two sizes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizationThresholds {
    pub scale: f64,
    pub warn_long_radius_m: f64,
    pub error_long_radius_m: f64,
    pub warn_lateral_m: f64,
    pub error_lateral_m: f64,
}

impl Default for LocalizationThresholds {
    fn default() -> Self {
        Self {
            scale: AUTOWARE_SCALE,
            warn_long_radius_m: AUTOWARE_WARN_LONG_RADIUS_M,
            error_long_radius_m: AUTOWARE_ERROR_LONG_RADIUS_M,
            warn_lateral_m: AUTOWARE_WARN_LATERAL_M,
            error_lateral_m: AUTOWARE_ERROR_LATERAL_M,
        }
    }
}

/// The sizes at one step with their levels.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LocalizationCheck {
    pub size: LocalizationSize,
    pub long_radius_level: Level,
    pub lateral_level: Level,
}

impl LocalizationThresholds {
    pub fn check(&self, var_x: f64, var_y: f64, cov: f64, heading: f64) -> LocalizationCheck {
        let size = LocalizationSize::from_covariance(var_x, var_y, cov, heading, self.scale);
        LocalizationCheck {
            size,
            long_radius_level: Level::of(size.long_radius, self.warn_long_radius_m, self.error_long_radius_m),
            lateral_level: Level::of(size.lateral, self.warn_lateral_m, self.error_lateral_m),
        }
    }

    /// The first invalid field (name, reason): every value finite and positive, the scale at most
    /// [`MAX_SCALE`], the sizes at most [`MAX_THRESHOLD_M`], warn ≤ error.
    pub fn invalid_field(&self) -> Option<(&'static str, &'static str)> {
        let fields = [
            ("scale", self.scale),
            ("warn_long_radius_m", self.warn_long_radius_m),
            ("error_long_radius_m", self.error_long_radius_m),
            ("warn_lateral_m", self.warn_lateral_m),
            ("error_lateral_m", self.error_lateral_m),
        ];
        if let Some((name, _)) = fields.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Some((name, "must be a finite number above 0"));
        }
        // Bounded so that a size (scale × a standard deviation) stays finite: an unbounded
        // scale turned every size into infinity, which was then blamed on the trajectory.
        if self.scale > MAX_SCALE {
            return Some(("scale", "must be at most 100 (a number of standard deviations)"));
        }
        if let Some((name, _)) = fields[1..].iter().find(|(_, v)| *v > MAX_THRESHOLD_M) {
            return Some((name, "must be at most 1e9 m"));
        }
        if self.warn_long_radius_m > self.error_long_radius_m {
            return Some(("warn_long_radius_m", "must not exceed error_long_radius_m"));
        }
        if self.warn_lateral_m > self.error_lateral_m {
            return Some(("warn_lateral_m", "must not exceed error_lateral_m"));
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix2, Rotation2, SymmetricEigen, Vector2};

    #[test]
    fn a_scale_or_threshold_too_large_to_stay_finite_is_refused() {
        let huge_scale = LocalizationThresholds { scale: 1e300, ..LocalizationThresholds::default() };
        assert_eq!(huge_scale.invalid_field().map(|f| f.0), Some("scale"));
        let at_cap = LocalizationThresholds { scale: MAX_SCALE, ..LocalizationThresholds::default() };
        assert_eq!(at_cap.invalid_field(), None);
        let far = LocalizationThresholds {
            error_long_radius_m: 1e10,
            error_lateral_m: 1e10,
            ..LocalizationThresholds::default()
        };
        assert_eq!(far.invalid_field().map(|f| f.0), Some("error_long_radius_m"));
    }

    /// The long radius from a numerical eigen-decomposition and the lateral size from rotating
    /// Σ into the body frame — independent of the closed forms above.
    fn direct(var_x: f64, var_y: f64, cov: f64, heading: f64, scale: f64) -> (f64, f64) {
        let sigma = Matrix2::new(var_x, cov, cov, var_y);
        let eig = SymmetricEigen::new(sigma);
        let largest = eig.eigenvalues.max();
        let r = Rotation2::new(heading).into_inner();
        let body = r.transpose() * sigma * r;
        // Cross-check the body-frame lateral axis against the rotated unit vector.
        let n = r * Vector2::new(0.0, 1.0);
        assert!((body[(1, 1)] - (n.transpose() * sigma * n)[(0, 0)]).abs() < 1e-12 * (1.0 + body[(1, 1)].abs()));
        (scale * largest.max(0.0).sqrt(), scale * body[(1, 1)].max(0.0).sqrt())
    }

    #[test]
    fn localization_sizes_match_eigen_decomposition_and_rotation() {
        // A fixed pseudo-random sweep of covariances (Σ = A Aᵀ) and headings, plus edge cases.
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut uniform = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut cases = vec![(4.0, 1.0, 0.0, 0.0), (1.0, 1.0, 0.0, 1.0), (2.0, 0.5, 0.9, -2.5), (0.0, 0.0, 0.0, 0.3)];
        for _ in 0..500 {
            let (a, b, c, d) =
                (uniform() * 3.0 - 1.5, uniform() * 3.0 - 1.5, uniform() * 3.0 - 1.5, uniform() * 3.0 - 1.5);
            let heading = (uniform() * 2.0 - 1.0) * std::f64::consts::PI * 2.0;
            cases.push((a * a + b * b, c * c + d * d, a * c + b * d, heading));
        }
        for (var_x, var_y, cov, heading) in cases {
            for scale in [1.0, 3.0] {
                let got = LocalizationSize::from_covariance(var_x, var_y, cov, heading, scale);
                let (long, lateral) = direct(var_x, var_y, cov, heading, scale);
                assert!((got.long_radius - long).abs() < 1e-9, "{var_x} {var_y} {cov}: {} vs {long}", got.long_radius);
                assert!(
                    (got.lateral - lateral).abs() < 1e-9,
                    "{var_x} {var_y} {cov} {heading}: {} vs {lateral}",
                    got.lateral
                );
                assert!(got.lateral <= got.long_radius + 1e-12);
            }
        }
    }

    #[test]
    fn lateral_size_follows_the_heading() {
        // Long along x (sd 2), narrow along y (sd 0.1): heading east sees the narrow side.
        let east = LocalizationSize::from_covariance(4.0, 0.01, 0.0, 0.0, 3.0);
        assert!((east.long_radius - 6.0).abs() < 1e-12 && (east.lateral - 0.3).abs() < 1e-12);
        let north = LocalizationSize::from_covariance(4.0, 0.01, 0.0, std::f64::consts::FRAC_PI_2, 3.0);
        assert!((north.lateral - 6.0).abs() < 1e-12);
    }

    #[test]
    fn levels_use_autoware_defaults_inclusively() {
        let t = LocalizationThresholds::default();
        assert_eq!((t.scale, t.warn_long_radius_m, t.error_long_radius_m), (3.0, 1.2, 1.5));
        assert_eq!((t.warn_lateral_m, t.error_lateral_m), (0.25, 0.3));
        assert_eq!(Level::of(1.19, 1.2, 1.5), Level::Ok);
        assert_eq!(Level::of(1.2, 1.2, 1.5), Level::Warn);
        assert_eq!(Level::of(1.5, 1.2, 1.5), Level::Error);
        // sd 0.45 m round: long radius 1.35 m (warn), lateral 1.35 m (error).
        let c = t.check(0.2025, 0.2025, 0.0, 0.7);
        assert_eq!((c.long_radius_level, c.lateral_level), (Level::Warn, Level::Error));
        assert_eq!(LocalizationThresholds { warn_lateral_m: 0.4, ..t }.invalid_field().unwrap().0, "warn_lateral_m");
        assert_eq!(LocalizationThresholds { scale: f64::NAN, ..t }.invalid_field().unwrap().0, "scale");
        assert_eq!(t.invalid_field(), None);
    }

    /// Issue 28, finding 9: a covariance of 1e308 gave an infinite semi-major axis and long
    /// radius (`null` on the wire). Scaled, they are finite and what the exact arithmetic gives.
    #[test]
    fn huge_finite_covariances_give_finite_sizes() {
        let k = chi2_2dof_quantile(0.95);
        for (vx, vy, c) in [(1e308, 1e308, 0.0), (f64::MAX, f64::MAX, f64::MAX * 0.999), (1e308, 1.0, -5e307)] {
            let e = Ellipse::from_covariance(vx, vy, c, 0.95);
            let size = LocalizationSize::from_covariance(vx, vy, c, 0.4, 3.0);
            for x in [e.semi_major, e.semi_minor, e.orientation, size.long_radius, size.lateral] {
                assert!(x.is_finite(), "{vx} {vy} {c}: {e:?} {size:?}");
            }
            // λ_max ≤ max(|var|) + |cov| ·… : at least the larger variance, at most twice the largest entry.
            let largest = vx.max(vy);
            assert!(e.semi_major >= (k.sqrt() * largest.sqrt()) * (1.0 - 1e-12), "{e:?}");
            assert!(size.long_radius >= 3.0 * largest.sqrt() * (1.0 - 1e-12), "{size:?}");
            assert!(size.long_radius <= 3.0 * (2.0 * vx.abs().max(vy.abs()).max(c.abs())).sqrt(), "{size:?}");
        }
        // 1e308 round: exactly √(k · 1e308).
        let e = Ellipse::from_covariance(1e308, 1e308, 0.0, 0.95);
        assert!((e.semi_major / (k.sqrt() * 1e154) - 1.0).abs() < 1e-12, "{e:?}");
        // Ordinary covariances keep their bits (the scaled path is only taken on overflow).
        assert_eq!(Ellipse::from_covariance(4.0, 1.0, 0.5, 0.95), Ellipse::unscaled(4.0, 1.0, 0.5, 0.95));
    }

    #[test]
    fn axis_aligned_and_rotated_ellipses() {
        let e = Ellipse::from_covariance(4.0, 1.0, 0.0, 0.95);
        let k = chi2_2dof_quantile(0.95);
        assert!((k - 5.991_464_547_107_979).abs() < 1e-12);
        assert!((e.semi_major - (4.0 * k).sqrt()).abs() < 1e-12);
        assert!((e.semi_minor - k.sqrt()).abs() < 1e-12);
        assert_eq!(e.orientation, 0.0);
        // Σ = R diag(9, 1) Rᵀ with R a rotation by 30°.
        let (s, c) = 30f64.to_radians().sin_cos();
        let (vx, vy, cxy) = (9.0 * c * c + s * s, 9.0 * s * s + c * c, 8.0 * s * c);
        let e = Ellipse::from_covariance(vx, vy, cxy, 0.95);
        assert!((e.orientation - 30f64.to_radians()).abs() < 1e-12);
        assert!((e.semi_major - (9.0 * k).sqrt()).abs() < 1e-12);
        assert!((e.semi_minor - k.sqrt()).abs() < 1e-12);
    }
}
