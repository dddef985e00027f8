//! First-order (EKF) covariance propagation (spec §5), what robot_localization-style filters and
//! GTSAM Pose2 marginals give: zero mean, covariance of the linearised error.
//!
//! State (x, y, psi). Per step: `P_ψψ += σθ²`, then with `c, s` of the course `φ_k = ψ_k + β_k`,
//! `F = [[1,0,−v s],[0,1,v c],[0,0,1]]`, `G = [[c, −v s],[s, v c],[0,0]]`, `Q = diag(σv², σβ²)`,
//! `P ← F P Fᵀ + G Q Gᵀ`. nalgebra's fixed-size matrices live on the stack: no allocation.

use nalgebra::{Matrix2, Matrix3, Matrix3x2};

use super::noise::StepNoise;
use super::{ModelConfig, MomentModel, Moments, Origin, Step};

/// Linearised covariance propagation, streaming.
#[derive(Debug, Clone)]
pub struct LinearizedPropagator {
    heading: f64,
    p: Matrix3<f64>,
}

impl LinearizedPropagator {
    pub fn new(config: &ModelConfig) -> Self {
        let mut model = Self { heading: 0.0, p: Matrix3::zeros() };
        model.reset(&config.origin);
        model
    }
}

impl MomentModel for LinearizedPropagator {
    #[inline]
    fn push(&mut self, step: &Step, noise: &StepNoise) {
        self.heading += step.theta;
        self.p[(2, 2)] += noise.sigma_theta * noise.sigma_theta;
        let (s, c) = crate::math::sin_cos_checked(self.heading + step.beta);
        let v = step.v;
        #[rustfmt::skip]
        let f = Matrix3::new(
            1.0, 0.0, -v * s,
            0.0, 1.0, v * c,
            0.0, 0.0, 1.0,
        );
        #[rustfmt::skip]
        let g = Matrix3x2::new(
            c, -v * s,
            s, v * c,
            0.0, 0.0,
        );
        let q = Matrix2::new(noise.sigma_v * noise.sigma_v, 0.0, 0.0, noise.sigma_beta * noise.sigma_beta);
        self.p = f * self.p * f.transpose() + g * q * g.transpose();
    }

    fn moments(&self) -> Moments {
        Moments { mean_x: 0.0, mean_y: 0.0, var_x: self.p[(0, 0)], var_y: self.p[(1, 1)], cov_xy: Some(self.p[(0, 1)]) }
    }

    fn reset(&mut self, origin: &Origin) {
        self.heading = origin.heading;
        let pc = origin.position_cov;
        #[rustfmt::skip]
        let p = Matrix3::new(
            pc[0][0], pc[0][1], 0.0,
            pc[1][0], pc[1][1], 0.0,
            0.0, 0.0, origin.heading_sd * origin.heading_sd,
        );
        self.p = p;
    }
}
