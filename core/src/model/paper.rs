//! The paper's model as published (docs/math.md §3): Zhang et al., Electronics 2022, 11, 647.
//!
//! Mean error, eqs. (20) and (23), evaluated on the measurements:
//! `E[e_x,n] = Σ vᵐ_i (e^{−s_i} − e^{−s_i/2}) cos φᵐ_i`, `s_i = Σ_{j≤i} σθ_j² + σβ_i²`.
//! Variance bound, eq. (24) form for both axes, with `C_i = cos² φᵐ_i` (x) or `sin² φᵐ_i` (y):
//!
//! ```text
//! var_n ≤ 4n Σ (vᵐ_i² + σ_v²)[C e^{−4s} − C e^{−3s} − e^{−4s}/2 + e^{−3s}/2 − e^{−s}/2 + ½]
//!       + 2n σ_v² Σ (C e^{−4s} − e^{−4s}/2 + ½)
//! ```
//!
//! Errata, documented rather than copied (docs/math.md §3):
//! * eq. (9) prints `exp(+(…)/2)` and wrong signs; the derivation uses `E[cos X] = e^{−σ²/2}`,
//!   `E[cos² X] = (1 + e^{−2σ²})/2`, `E[sin² X] = (1 − e^{−2σ²})/2`, which is what eq. (20)–(24) need.
//! * eq. (10) prints the noise angles inside `cos` where the true angles belong.
//! * eq. (22) (the x bound) repeats `−e^{−4s}/2` where eq. (24) has `+e^{−3s}/2 − e^{−s}/2`; we
//!   use the eq. (24) form for both axes.
//!
//! The factors 4n and 2n come from Cauchy–Schwarz, so this is a bound, not the variance: it is
//! 70×–800× the exact variance on KITTI drives. The paper gives no covariance (`cov_xy: None`).
//! It assumes Gaussian noise; for other families we keep its formulas with the same variances.
//! After a fix, the fix's heading variance joins every `s_i` and its position variances add.
//!
//! The brackets are rewritten with `expm1` (`E_m = e^{−ms} − 1`), which is algebraically the same
//! and keeps precision when `s` is ~10⁻⁵: bracket₁ = `C(E₄ − E₃) + (E₃ − E₄ − E₁)/2`,
//! bracket₂ = `C + E₄(C − ½)`.

use super::noise::StepNoise;
use super::{ModelConfig, MomentModel, Moments, Origin, Step};

/// The paper's mean and variance bound, streaming.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PaperPropagator {
    heading: f64,
    /// Σ σθ_j² so far, including the origin's heading variance.
    theta_var: f64,
    steps: u64,
    mean_x: f64,
    mean_y: f64,
    /// Σ (vᵐ² + σ_v²)·bracket₁ and Σ σ_v²·bracket₂, for x and y; multiplied by n when read.
    sum1_x: f64,
    sum1_y: f64,
    sum2_x: f64,
    sum2_y: f64,
    base_var_x: f64,
    base_var_y: f64,
}

impl PaperPropagator {
    pub fn new(config: &ModelConfig) -> Self {
        let mut model = Self {
            heading: 0.0,
            theta_var: 0.0,
            steps: 0,
            mean_x: 0.0,
            mean_y: 0.0,
            sum1_x: 0.0,
            sum1_y: 0.0,
            sum2_x: 0.0,
            sum2_y: 0.0,
            base_var_x: 0.0,
            base_var_y: 0.0,
        };
        model.reset(&config.origin);
        model
    }
}

impl MomentModel for PaperPropagator {
    #[inline]
    fn push(&mut self, step: &Step, noise: &StepNoise) {
        self.steps += 1;
        self.heading += step.theta;
        let (s, c) = crate::math::sin_cos_checked(self.heading + step.beta);
        self.theta_var += noise.sigma_theta * noise.sigma_theta;
        let s_i = self.theta_var + noise.sigma_beta * noise.sigma_beta;

        // eq. (20) / (23): weight e^{−s} − e^{−s/2}.
        let weight = (-s_i).exp_m1() - (-0.5 * s_i).exp_m1();
        self.mean_x += step.v * weight * c;
        self.mean_y += step.v * weight * s;

        let e1 = (-s_i).exp_m1();
        let e3 = (-3.0 * s_i).exp_m1();
        let e4 = (-4.0 * s_i).exp_m1();
        let sv2 = noise.sigma_v * noise.sigma_v;
        let w = step.v * step.v + sv2;
        let bracket1 = |cc: f64| cc * (e4 - e3) + 0.5 * (e3 - e4 - e1);
        let bracket2 = |cc: f64| cc + e4 * (cc - 0.5);
        let (cx, cy) = (c * c, s * s);
        self.sum1_x += w * bracket1(cx);
        self.sum1_y += w * bracket1(cy);
        self.sum2_x += sv2 * bracket2(cx);
        self.sum2_y += sv2 * bracket2(cy);
    }

    fn moments(&self) -> Moments {
        let n = self.steps as f64;
        Moments {
            mean_x: self.mean_x,
            mean_y: self.mean_y,
            var_x: self.base_var_x + 4.0 * n * self.sum1_x + 2.0 * n * self.sum2_x,
            var_y: self.base_var_y + 4.0 * n * self.sum1_y + 2.0 * n * self.sum2_y,
            cov_xy: None,
            // The paper has no heading terms.
            ..Moments::default()
        }
    }

    fn reset(&mut self, origin: &Origin) {
        self.heading = origin.heading;
        self.theta_var = origin.heading_sd * origin.heading_sd;
        self.steps = 0;
        self.mean_x = 0.0;
        self.mean_y = 0.0;
        self.sum1_x = 0.0;
        self.sum1_y = 0.0;
        self.sum2_x = 0.0;
        self.sum2_y = 0.0;
        self.base_var_x = origin.position_cov[0][0];
        self.base_var_y = origin.position_cov[1][1];
    }
}
