//! Confidence ellipse of a 2-D Gaussian-shaped error from its covariance.

use serde::Serialize;

/// Semi-axes (m) and orientation (rad, of the major axis from +x, in (−π/2, π/2]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Ellipse {
    pub semi_major: f64,
    pub semi_minor: f64,
    pub orientation: f64,
}

/// Quantile of the χ² distribution with two degrees of freedom: `−2 ln(1 − p)`.
/// (5.991 at p = 0.95.)
pub fn chi2_2dof_quantile(p: f64) -> f64 {
    -2.0 * (-p).ln_1p()
}

impl Ellipse {
    /// The region `eᵀ Σ⁻¹ e ≤ χ²₂(confidence)` for `Σ = [[var_x, cov], [cov, var_y]]`.
    pub fn from_covariance(var_x: f64, var_y: f64, cov: f64, confidence: f64) -> Self {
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

#[cfg(test)]
mod tests {
    use super::*;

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
