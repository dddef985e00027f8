//! First-order (EKF) covariance propagation (docs/math.md §5), what robot_localization-style filters and
//! GTSAM Pose2 marginals give: zero mean, covariance of the linearised error.
//!
//! State (x, y, psi). Per step: `P_ψψ += σθ²`, then with `c, s` of the course `φ_k = ψ_k + β_k`,
//! `F = [[1,0,−v s],[0,1,v c],[0,0,1]]`, `G = [[c, −v s],[s, v c],[0,0]]`, `Q = diag(σv², σβ²)`,
//! `P ← F P Fᵀ + G Q Gᵀ`. nalgebra's fixed-size matrices live on the stack: no allocation.
//!
//! With systematic errors (docs/math.md §5.2) the state is augmented to (x, y, ψ, k, b): the
//! heading error gains `b·dt` per step, the position error `v·(c, s)·k`, and k, b are constants
//! with prior variances s², σ_b². A fix resets x, y, ψ and their correlations with k and b; the
//! variances of k and b stay (they are per-run constants the fix does not measure).

use nalgebra::{Matrix2, Matrix3, Matrix3x2, Matrix5, Matrix5x2};

use super::noise::StepNoise;
use super::{ModelConfig, MomentModel, Moments, Origin, Step};

/// Linearised covariance propagation, streaming.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LinearizedPropagator {
    heading: f64,
    p: Matrix3<f64>,
    /// The augmented covariance over (x, y, ψ, k, b) when there are systematic errors.
    aug: Option<Matrix5<f64>>,
    /// Prior variances of k and b.
    sys_var: [f64; 2],
}

impl LinearizedPropagator {
    pub fn new(config: &ModelConfig) -> Self {
        let sys = config.systematic;
        let sys_var = [sys.speed_scale_sd * sys.speed_scale_sd, sys.yaw_rate_bias_sd * sys.yaw_rate_bias_sd];
        let aug = (!sys.is_zero()).then(Matrix5::zeros);
        let mut model = Self { heading: 0.0, p: Matrix3::zeros(), aug, sys_var };
        model.reset(&config.origin);
        model
    }

    /// The augmented step (docs/math.md eq. 5.3).
    #[inline]
    fn push_augmented(p: &mut Matrix5<f64>, step: &Step, c: f64, s: f64, noise: &StepNoise) {
        let v = step.v;
        // Heading first: ψ ← ψ + b·dt + εθ.
        let mut f1 = Matrix5::identity();
        f1[(2, 4)] = step.dt;
        *p = f1 * *p * f1.transpose();
        p[(2, 2)] += noise.sigma_theta * noise.sigma_theta;
        // Then the position with the new heading: x ← x − v s ψ + v c k + c εv − v s εβ.
        let mut f2 = Matrix5::identity();
        f2[(0, 2)] = -v * s;
        f2[(1, 2)] = v * c;
        f2[(0, 3)] = v * c;
        f2[(1, 3)] = v * s;
        let mut g = Matrix5x2::zeros();
        g[(0, 0)] = c;
        g[(1, 0)] = s;
        g[(0, 1)] = -v * s;
        g[(1, 1)] = v * c;
        let q = Matrix2::new(noise.sigma_v * noise.sigma_v, 0.0, 0.0, noise.sigma_beta * noise.sigma_beta);
        *p = f2 * *p * f2.transpose() + g * q * g.transpose();
    }
}

impl MomentModel for LinearizedPropagator {
    #[inline]
    fn push(&mut self, step: &Step, noise: &StepNoise) {
        self.heading += step.theta;
        if let Some(p) = self.aug.as_mut() {
            let (s, c) = crate::math::sin_cos_checked(self.heading + step.beta);
            Self::push_augmented(p, step, c, s, noise);
            return;
        }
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
        // The (x, y, ψ) block of the (possibly augmented) covariance; the mean error is zero.
        let block = |p: &dyn Fn(usize, usize) -> f64| Moments {
            mean_x: 0.0,
            mean_y: 0.0,
            var_x: p(0, 0),
            var_y: p(1, 1),
            cov_xy: Some(p(0, 1)),
            mean_heading: Some(0.0),
            var_heading: Some(p(2, 2)),
            cov_x_heading: Some(p(0, 2)),
            cov_y_heading: Some(p(1, 2)),
        };
        match &self.aug {
            Some(p) => block(&|i, j| p[(i, j)]),
            None => block(&|i, j| self.p[(i, j)]),
        }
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
        if let Some(aug) = self.aug.as_mut() {
            *aug = Matrix5::zeros();
            for i in 0..3 {
                for j in 0..3 {
                    aug[(i, j)] = p[(i, j)];
                }
            }
            aug[(3, 3)] = self.sys_var[0];
            aug[(4, 4)] = self.sys_var[1];
        }
    }
}
