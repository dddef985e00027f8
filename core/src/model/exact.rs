//! Exact error moments in O(1) per step (docs/math.md §2; §4 for measured input, §7 for the
//! systematic terms, which live in [`super::systematic`]).
//!
//! Raw second moment minus squared mean, `E[x²] − E[x]²`, would lose eight digits on a 4 km
//! KITTI drive (`E[x²]` ~10⁷ m², the variance ~10⁻¹ m²), so we propagate the *centred*
//! covariance instead. For a pair of steps i < k (docs/math.md eqs. 2.8–2.9)
//!
//! ```text
//! Cov(v_i cos φᵐ_i, v_k cos φᵐ_k) = v_i v_k p_i p_k (A_k/A_i) [c_i c_k G_i + s_i s_k H_i]
//! Cov(v_i sin φᵐ_i, v_k sin φᵐ_k) = v_i v_k p_i p_k (A_k/A_i) [c_i c_k H_i + s_i s_k G_i]
//! Cov(x-term i, y-term k) + Cov(y-term i, x-term k)
//!                                 = v_i v_k p_i p_k (A_k/A_i) K_i (c_i s_k + s_i c_k)
//! with G_i = ½(1 + B_i) − A_i²,  H_i = ½(1 − B_i),  K_i = G_i − H_i = B_i − A_i²,
//! ```
//!
//! `G`, `H` are computed from the deficits `1 − A`, `1 − B` (eq. 2.13, kept to full relative
//! precision, see [`super::noise`]), so nothing cancels catastrophically. The decayed sums
//! `Gc, Gs, Hc, Hs` (eqs. 2.10–2.12) take one multiplication by `a_k ≤ 1` per step, never a
//! division.

use super::noise::{Distribution, StepFactors, StepNoise};
use super::systematic::SystematicState;
use super::{InputKind, ModelConfig, MomentModel, Moments, Origin, Step};

/// Exact mean and covariance of the dead-reckoning error, streaming.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ExactPropagator {
    distribution: Distribution,
    input: InputKind,
    /// Heading psi of the (true or measured) path.
    heading: f64,
    /// A_k = Π a_j (times the initial-heading factor) and 1 − A_k; likewise B.
    a_prod: f64,
    a_deficit: f64,
    b_prod: f64,
    b_deficit: f64,
    /// Decayed sums over earlier steps i < k of `v_i {c_i, s_i} p_i {G_i, H_i} (A_k/A_i)`.
    gc: f64,
    gs: f64,
    hc: f64,
    hs: f64,
    /// The last step's own terms, folded into the sums (and decayed) when the next step arrives.
    pending: [f64; 4],
    mean_x: f64,
    mean_y: f64,
    var_x: f64,
    var_y: f64,
    cov_xy: f64,
    /// Var ψ̃_k: the origin's heading variance plus Σ σθ_j² (docs/math.md eq. 2.14).
    #[serde(default)]
    var_heading: f64,
    /// W_k = E[ψ̃_k sin ψ̃_k], by W_k = a_k W_{k−1} + E[θ̃_k sin θ̃_k] A_{k−1} (eq. 2.16).
    #[serde(default)]
    heading_sin: f64,
    /// Cov(e_x, ψ̃) and Cov(e_y, ψ̃) on the white-noise path (eq. 2.17).
    #[serde(default)]
    cov_heading: [f64; 2],
    /// Factors of the last step's noise: most streams have constant sigmas, so they are reused.
    cached: Option<(StepNoise, StepFactors)>,
    /// The per-run systematic errors, when there are any (docs/math.md §7); the white-noise
    /// path above never touches it.
    sys: Option<Box<SystematicState>>,
}

impl ExactPropagator {
    /// Quadrature nodes in use for the yaw-rate bias (1 without it; 0 on the white-noise path).
    pub fn bias_nodes(&self) -> usize {
        self.sys.as_ref().map_or(0, |s| s.nodes())
    }

    pub fn new(config: &ModelConfig) -> Self {
        let mut model = Self {
            distribution: config.distribution,
            input: config.input,
            heading: 0.0,
            a_prod: 1.0,
            a_deficit: 0.0,
            b_prod: 1.0,
            b_deficit: 0.0,
            gc: 0.0,
            gs: 0.0,
            hc: 0.0,
            hs: 0.0,
            pending: [0.0; 4],
            mean_x: 0.0,
            mean_y: 0.0,
            var_x: 0.0,
            var_y: 0.0,
            cov_xy: 0.0,
            var_heading: 0.0,
            heading_sin: 0.0,
            cov_heading: [0.0; 2],
            cached: None,
            sys: (!config.systematic.is_zero())
                .then(|| Box::new(SystematicState::new(&config.systematic, config.input))),
        };
        model.reset(&config.origin);
        model
    }

    #[inline]
    fn factors(&mut self, noise: &StepNoise) -> StepFactors {
        match self.cached {
            // The factors depend on the angle sds only: σ_v may vary per step (σ_v per metre).
            Some((n, f)) if n.sigma_theta == noise.sigma_theta && n.sigma_beta == noise.sigma_beta => f,
            _ => {
                let f = StepFactors::new(self.distribution, noise);
                self.cached = Some((*noise, f));
                f
            }
        }
    }
}

impl MomentModel for ExactPropagator {
    #[inline]
    fn push(&mut self, step: &Step, noise: &StepNoise) {
        let f = self.factors(noise);
        self.heading += step.theta;
        // The heading error through this step (docs/math.md §2.5), before A moves on: W uses A_{k−1}.
        self.var_heading += noise.sigma_theta * noise.sigma_theta;
        self.heading_sin = f.a * self.heading_sin + f.theta_sin * self.a_prod;
        if let Some(sys) = self.sys.as_deref_mut() {
            self.a_deficit += self.a_prod * f.one_minus_a;
            self.a_prod *= f.a;
            self.b_deficit += self.b_prod * f.one_minus_b;
            self.b_prod *= f.b;
            let prods = [self.a_prod, self.a_deficit, self.b_prod, self.b_deficit];
            sys.push(step, self.heading + step.beta, &f, prods, noise.sigma_v * noise.sigma_v, self.heading_sin);
            return;
        }
        let (s, c) = crate::math::sin_cos_checked(self.heading + step.beta);
        let v = step.v;

        // A_k, B_k through this step (docs/math.md §2), deficits first since they use the old products.
        self.a_deficit += self.a_prod * f.one_minus_a;
        self.a_prod *= f.a;
        self.b_deficit += self.b_prod * f.one_minus_b;
        self.b_prod *= f.b;

        // Decay the sums to step k, after adding step k−1's own terms: A_k/A_{k−1} = a_k.
        self.gc = f.a * (self.gc + self.pending[0]);
        self.gs = f.a * (self.gs + self.pending[1]);
        self.hc = f.a * (self.hc + self.pending[2]);
        self.hs = f.a * (self.hs + self.pending[3]);

        // E[cos e_k] = A_k p_k and E[cos 2e_k] = B_k q_k, with their deficits.
        let ap = self.a_prod * f.p;
        let ap_deficit = self.a_deficit + self.a_prod * f.one_minus_p;
        let bq = self.b_prod * f.q;
        let bq_deficit = self.b_deficit + self.b_prod * f.one_minus_q;

        // Mean error: Σ v c (A p − 1); for measured input the unbiased estimate divides by A p (§4).
        let weight = match self.input {
            InputKind::Reference => -ap_deficit,
            // (Ap − 1)/(Ap) is singular where Ap → 0 (huge heading sd: the measurements carry no
            // direction information), and `ap = 1 − deficit` is only known to absolute precision
            // ε there. Unguarded, Ap rounding to 0 gave −inf, and NaN from 0·inf or inf − inf
            // (e.g. a fix with heading_sd = 10, or σβ ≈ 10). Below ε the value of Ap is pure
            // rounding, so bounding |Ap| ≥ ε loses nothing and keeps the moments finite.
            InputKind::Measured => -ap_deficit / if ap.abs() < f64::EPSILON { f64::EPSILON.copysign(ap) } else { ap },
        };
        self.mean_x += v * c * weight;
        self.mean_y += v * s * weight;

        // Own variance of step k's term: E[(vᵐ)² cos² φᵐ] − (v c A p)², with E[(vᵐ)²] = v² + σ_v².
        let g_own = ap_deficit * (2.0 - ap_deficit) - 0.5 * bq_deficit;
        let h_own = 0.5 * bq_deficit;
        let v2 = v * v;
        let sv2 = noise.sigma_v * noise.sigma_v;
        let cos2 = c * c - s * s;
        self.var_x += v2 * (c * c * g_own + s * s * h_own) + sv2 * 0.5 * (1.0 + cos2 * bq);
        self.var_y += v2 * (c * c * h_own + s * s * g_own) + sv2 * 0.5 * (1.0 - cos2 * bq);
        self.cov_xy += v2 * c * s * (g_own - h_own) + sv2 * c * s * bq;

        // Covariance with every earlier step (both orders, hence the 2 on the diagonal terms).
        let vp = v * f.p;
        self.var_x += 2.0 * vp * (c * self.gc + s * self.hs);
        self.var_y += 2.0 * vp * (c * self.hc + s * self.gs);
        self.cov_xy += vp * (s * (self.gc - self.hc) + c * (self.gs - self.hs));

        // Covariance with the heading error: E[ψ̃ (cos, sin)(φ + ε_k)] = p_k W_k (−sin φ, cos φ) (eq. 2.17);
        // later heading noise is independent of this step's term and has zero mean.
        let vpw = vp * self.heading_sin;
        self.cov_heading[0] -= vpw * s;
        self.cov_heading[1] += vpw * c;

        // This step's terms for the sums seen by later steps: G_k, H_k without the slip factor.
        let g = self.a_deficit * (2.0 - self.a_deficit) - 0.5 * self.b_deficit;
        let h = 0.5 * self.b_deficit;
        self.pending = [vp * c * g, vp * s * g, vp * c * h, vp * s * h];
    }

    fn moments(&self) -> Moments {
        if let Some(sys) = &self.sys {
            let [mean_x, mean_y, var_x, var_y, cov_xy] = sys.moments();
            let heading = sys.heading_moments(self.var_heading);
            return Moments { mean_x, mean_y, var_x, var_y, cov_xy: Some(cov_xy), ..Moments::default() }
                .with_heading(Some(heading));
        }
        Moments {
            mean_x: self.mean_x,
            mean_y: self.mean_y,
            var_x: self.var_x,
            var_y: self.var_y,
            cov_xy: Some(self.cov_xy),
            // Symmetric noise: the heading error has zero mean (a known bias is corrected in the steps).
            mean_heading: Some(0.0),
            var_heading: Some(self.var_heading),
            cov_x_heading: Some(self.cov_heading[0]),
            cov_y_heading: Some(self.cov_heading[1]),
        }
    }

    fn reset(&mut self, origin: &Origin) {
        // A Gaussian heading error of sd s0 at the origin multiplies every A_k by exp(−s0²/2)
        // and every B_k by exp(−2 s0²); differences e_k − e_i do not see it (docs/math.md §2).
        let s0 = origin.heading_sd * origin.heading_sd;
        self.heading = origin.heading;
        self.a_deficit = -(-0.5 * s0).exp_m1();
        self.a_prod = 1.0 - self.a_deficit;
        self.b_deficit = -(-2.0 * s0).exp_m1();
        self.b_prod = 1.0 - self.b_deficit;
        self.gc = 0.0;
        self.gs = 0.0;
        self.hc = 0.0;
        self.hs = 0.0;
        self.pending = [0.0; 4];
        // The fix is unbiased; its position error is independent of everything after it.
        self.mean_x = 0.0;
        self.mean_y = 0.0;
        self.var_x = origin.position_cov[0][0];
        self.var_y = origin.position_cov[1][1];
        self.cov_xy = origin.position_cov[0][1];
        // The fix's heading error is Gaussian with sd s0 and independent of its position error.
        self.var_heading = s0;
        self.heading_sin = s0 * (-0.5 * s0).exp();
        self.cov_heading = [0.0; 2];
        if let Some(sys) = self.sys.as_deref_mut() {
            sys.reset(origin);
        }
    }
}
