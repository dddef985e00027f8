//! The exact moments with the per-run systematic errors (docs/math.md §7): a speed scale factor
//! k ~ N(0, s²) and a yaw-rate bias b ~ N(0, σ_b²), both constant over a run.
//!
//! * **Given b**, the course of step i is shifted by the deterministic angle δ_i = b·τ_i (τ_i the
//!   time from the origin to the end of step i), so the conditional moments are the white-noise
//!   recursion of [`super::exact`] run on the shifted course (eqs. 7.4–7.6).
//! * **k** multiplies the distances: given b, `Cov = C + s²(C_S + m_S m_Sᵀ)`, with C_S the part of
//!   C that comes from the distances (not from σ_v, nor from the origin), m_S = E[S | b] (eq. 7.3).
//! * **b is integrated out** by Gauss–Hermite quadrature over one state per node, combined by the
//!   law of total covariance (eq. 7.7); the node count comes from [`NODE_TOLERANCE`] and
//!   ω = 2σ_b·T (eq. 7.9).
//!
//! For measured input (docs/math.md §4) the measured course already carries the bias, so the
//! conditional covariance is the same for every node and only the conditional means differ
//! (eq. 7.8): one covariance state, one mean per node.

use super::noise::StepFactors;
use super::{InputKind, Origin, Step, Systematic};
use crate::math::{gauss_hermite, gauss_hermite_nodes_for, sin_cos_checked, sin_cosm1};

/// The relative error bound the node count is chosen for (docs/math.md eq. 7.9): a tenth of the
/// stated 1e-9, as a margin for rounding.
pub const NODE_TOLERANCE: f64 = 1e-10;
/// Most nodes used; past σ_b·T ≈ 4 rad the bound is not met (see docs/math.md §7.4).
pub const MAX_NODES: usize = 64;
/// Horizon used to choose the nodes when the caller gives none (a stream): one hour.
pub const DEFAULT_HORIZON_S: f64 = 3600.0;

/// The conditional (given b) state of one node: the white-noise recursion on a shifted course.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
struct NodeState {
    gc: f64,
    gs: f64,
    hc: f64,
    hs: f64,
    pending: [f64; 4],
    /// Conditional mean error.
    mean: [f64; 2],
    /// Conditional covariance [xx, yy, xy] (all of it, origin included).
    cov: [f64; 3],
    /// The parts of `cov` not scaled by 1 + k: σ_v terms and the origin's position covariance.
    cov_w: [f64; 3],
    /// E[S | b]: the expected dead-reckoned displacement (not the error).
    mean_s: [f64; 2],
    /// Cov(e, ψ̃ | b) (x, y): eq. 2.17 on the shifted course.
    #[serde(default)]
    cov_heading: [f64; 2],
}

/// The systematic-error state of the exact model.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub(crate) struct SystematicState {
    input: InputKind,
    scale_var: f64,
    /// σ_b² (rad²/s²).
    #[serde(default)]
    bias_var: f64,
    /// Bias value at each node (rad/s) and its weight.
    bias: Vec<f64>,
    weight: Vec<f64>,
    /// One per node (reference input) or one shared (measured input).
    cov_states: Vec<NodeState>,
    /// Conditional means, one per node (measured input; reference keeps them in `cov_states`).
    means: Vec<[f64; 2]>,
    /// Time since the origin (s).
    tau: f64,
}

impl SystematicState {
    pub fn new(sys: &Systematic, input: InputKind) -> Self {
        let horizon = if sys.horizon_s > 0.0 { sys.horizon_s } else { DEFAULT_HORIZON_S };
        let omega = 2.0 * sys.yaw_rate_bias_sd * horizon;
        let n = gauss_hermite_nodes_for(omega, NODE_TOLERANCE, MAX_NODES);
        let (z, weight) = gauss_hermite(n);
        let bias: Vec<f64> = z.iter().map(|z| z * sys.yaw_rate_bias_sd).collect();
        let cov_nodes = if input == InputKind::Measured { 1 } else { n };
        Self {
            input,
            scale_var: sys.speed_scale_sd * sys.speed_scale_sd,
            bias_var: sys.yaw_rate_bias_sd * sys.yaw_rate_bias_sd,
            bias,
            weight,
            cov_states: vec![NodeState::default(); cov_nodes],
            means: vec![[0.0; 2]; n],
            tau: 0.0,
        }
    }

    pub fn nodes(&self) -> usize {
        self.bias.len()
    }

    pub fn reset(&mut self, origin: &Origin) {
        // k and b persist (one draw per run), but the prior of b is not updated by the fix, and
        // the errors after the fix are independent of those before given b: so the state restarts
        // with τ counted from the fix, on the same nodes (docs/math.md §7.5).
        let p = origin.position_cov;
        let start =
            NodeState { cov: [p[0][0], p[1][1], p[0][1]], cov_w: [p[0][0], p[1][1], p[0][1]], ..Default::default() };
        self.cov_states.iter_mut().for_each(|s| *s = start);
        self.means.iter_mut().for_each(|m| *m = [0.0; 2]);
        self.tau = 0.0;
    }

    /// One step. `heading` is the course's heading (already advanced), `f` the step's factors,
    /// `prods` = (A_k, 1 − A_k, B_k, 1 − B_k) through this step, `sv2` = σ_v², `heading_sin` =
    /// W_k = E[ψ̃_k sin ψ̃_k] of the white heading error (docs/math.md eq. 2.16).
    #[inline]
    pub fn push(&mut self, step: &Step, course: f64, f: &StepFactors, prods: [f64; 4], sv2: f64, heading_sin: f64) {
        let [a_prod, a_deficit, b_prod, b_deficit] = prods;
        self.tau += step.dt;
        let v = step.v;
        let ap = a_prod * f.p;
        let ap_deficit = a_deficit + a_prod * f.one_minus_p;
        let bq = b_prod * f.q;
        let bq_deficit = b_deficit + b_prod * f.one_minus_q;
        let g_own = ap_deficit * (2.0 - ap_deficit) - 0.5 * bq_deficit;
        let h_own = 0.5 * bq_deficit;
        let g = a_deficit * (2.0 - a_deficit) - 0.5 * b_deficit;
        let h = 0.5 * b_deficit;
        let (s0, c0) = sin_cos_checked(course);

        match self.input {
            InputKind::Reference => {
                for (j, st) in self.cov_states.iter_mut().enumerate() {
                    let delta = self.bias[j] * self.tau;
                    let (sd, cdm1) = shift(delta);
                    // The shifted course φ + δ and its difference from φ, without cancellation.
                    let dc = c0 * cdm1 - s0 * sd;
                    let ds = s0 * cdm1 + c0 * sd;
                    let (c, s) = (c0 + dc, s0 + ds);
                    // Conditional mean: Σ v (cos(φ+δ)·A p − cos φ) (eq. 7.5).
                    st.mean[0] += v * (dc - c * ap_deficit);
                    st.mean[1] += v * (ds - s * ap_deficit);
                    st.mean_s[0] += v * c * ap;
                    st.mean_s[1] += v * s * ap;
                    let vpw = v * f.p * heading_sin;
                    st.cov_heading[0] -= vpw * s;
                    st.cov_heading[1] += vpw * c;
                    white_cov(st, v, c, s, f, sv2, g_own, h_own, bq, g, h);
                }
            }
            InputKind::Measured => {
                let st = &mut self.cov_states[0];
                // The measured course carries the bias: the covariance is the white one on it.
                st.mean_s[0] += v * c0;
                st.mean_s[1] += v * s0;
                let vpw = v * f.p * heading_sin;
                st.cov_heading[0] -= vpw * s0;
                st.cov_heading[1] += vpw * c0;
                white_cov(st, v, c0, s0, f, sv2, g_own, h_own, bq, g, h);
                // Means per node: Σ vᵐ[(c, s) − R(−δ)(c, s)/(A p)] (eq. 7.8), guarded like §4.
                let ap_safe = if ap.abs() < f64::EPSILON { f64::EPSILON.copysign(ap) } else { ap };
                for (j, m) in self.means.iter_mut().enumerate() {
                    let delta = self.bias[j] * self.tau;
                    let (sd, cdm1) = shift(delta);
                    let dcr = c0 * cdm1 + s0 * sd;
                    let dsr = s0 * cdm1 - c0 * sd;
                    m[0] += v * (-c0 * ap_deficit - dcr) / ap_safe;
                    m[1] += v * (-s0 * ap_deficit - dsr) / ap_safe;
                }
            }
        }
    }

    /// The position error's mean given the bias of node `j`.
    #[inline]
    fn node_mean(&self, j: usize) -> [f64; 2] {
        match self.input {
            InputKind::Reference => self.cov_states[j].mean,
            InputKind::Measured => self.means[j],
        }
    }

    /// The unconditional mean of the position error: the nodes' means, weighted (eq. 7.7).
    fn mean(&self) -> [f64; 2] {
        let mut mean = [0.0; 2];
        for j in 0..self.nodes() {
            let m = self.node_mean(j);
            mean[0] += self.weight[j] * m[0];
            mean[1] += self.weight[j] * m[1];
        }
        mean
    }

    /// The unconditional moments: (mean x, mean y, var x, var y, cov xy).
    pub fn moments(&self) -> [f64; 5] {
        let k2 = self.scale_var;
        // Cov given b, with the scale factor (eq. 7.3).
        let scaled = |st: &NodeState| -> [f64; 3] {
            let cs = [st.cov[0] - st.cov_w[0], st.cov[1] - st.cov_w[1], st.cov[2] - st.cov_w[2]];
            let m = st.mean_s;
            [
                st.cov[0] + k2 * (cs[0] + m[0] * m[0]),
                st.cov[1] + k2 * (cs[1] + m[1] * m[1]),
                st.cov[2] + k2 * (cs[2] + m[0] * m[1]),
            ]
        };
        let mean_of = |j: usize| self.node_mean(j);
        let mean = self.mean();
        // Law of total covariance (eq. 7.7): E[Cov | b] + Cov(E[· | b]).
        let mut cov = [0.0; 3];
        for j in 0..self.nodes() {
            let w = self.weight[j];
            let m = mean_of(j);
            let (dx, dy) = (m[0] - mean[0], m[1] - mean[1]);
            cov[0] += w * dx * dx;
            cov[1] += w * dy * dy;
            cov[2] += w * dx * dy;
            if self.input == InputKind::Reference {
                let c = scaled(&self.cov_states[j]);
                cov[0] += w * c[0];
                cov[1] += w * c[1];
                cov[2] += w * c[2];
            }
        }
        if self.input == InputKind::Measured {
            let c = scaled(&self.cov_states[0]);
            cov[0] += c[0];
            cov[1] += c[1];
            cov[2] += c[2];
        }
        [mean[0], mean[1], cov[0], cov[1], cov[2]]
    }
}

impl SystematicState {
    /// The unconditional heading terms `[mean, var, cov_x, cov_y]` (docs/math.md §7.8), given
    /// the white heading variance `white_var` (origin included). Given b the heading error is
    /// white plus b τ: mean 0, variance `white_var + σ_b² τ²`; the cross terms follow from the
    /// law of total covariance, `E_b[Cov(e, ψ̃ | b)] + Cov_b(E[e | b], b τ)`. The scale factor k
    /// does not enter: it is independent of the heading and has zero mean.
    pub fn heading_moments(&self, white_var: f64) -> [f64; 4] {
        let tau = self.tau;
        let mean_of = |j: usize| self.node_mean(j);
        let mean = self.mean();
        let mut cov = [0.0; 2];
        for j in 0..self.nodes() {
            let w = self.weight[j];
            let m = mean_of(j);
            let heading_mean = self.bias[j] * tau;
            cov[0] += w * (m[0] - mean[0]) * heading_mean;
            cov[1] += w * (m[1] - mean[1]) * heading_mean;
            if self.input == InputKind::Reference {
                let c = self.cov_states[j].cov_heading;
                cov[0] += w * c[0];
                cov[1] += w * c[1];
            }
        }
        if self.input == InputKind::Measured {
            let c = self.cov_states[0].cov_heading;
            cov[0] += c[0];
            cov[1] += c[1];
        }
        [0.0, white_var + self.bias_var * tau * tau, cov[0], cov[1]]
    }
}

/// (sin δ, cos δ − 1) to full relative precision.
#[inline(always)]
fn shift(delta: f64) -> (f64, f64) {
    if delta.abs() < 1e6 {
        sin_cosm1(delta)
    } else {
        let (s, c) = delta.sin_cos();
        (s, c - 1.0)
    }
}

/// The white-noise covariance update of [`super::exact`] on the course (c, s), with the σ_v part
/// also kept apart in `cov_w` (docs/math.md eqs. 2.10–2.13).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn white_cov(
    st: &mut NodeState,
    v: f64,
    c: f64,
    s: f64,
    f: &StepFactors,
    sv2: f64,
    g_own: f64,
    h_own: f64,
    bq: f64,
    g: f64,
    h: f64,
) {
    st.gc = f.a * (st.gc + st.pending[0]);
    st.gs = f.a * (st.gs + st.pending[1]);
    st.hc = f.a * (st.hc + st.pending[2]);
    st.hs = f.a * (st.hs + st.pending[3]);
    let v2 = v * v;
    let cos2 = c * c - s * s;
    let w = [sv2 * 0.5 * (1.0 + cos2 * bq), sv2 * 0.5 * (1.0 - cos2 * bq), sv2 * c * s * bq];
    st.cov[0] += v2 * (c * c * g_own + s * s * h_own) + w[0];
    st.cov[1] += v2 * (c * c * h_own + s * s * g_own) + w[1];
    st.cov[2] += v2 * c * s * (g_own - h_own) + w[2];
    st.cov_w[0] += w[0];
    st.cov_w[1] += w[1];
    st.cov_w[2] += w[2];
    let vp = v * f.p;
    st.cov[0] += 2.0 * vp * (c * st.gc + s * st.hs);
    st.cov[1] += 2.0 * vp * (c * st.hc + s * st.gs);
    st.cov[2] += vp * (s * (st.gc - st.hc) + c * (st.gs - st.hs));
    st.pending = [vp * c * g, vp * s * g, vp * c * h, vp * s * h];
}

#[cfg(test)]
mod tests {
    //! The exact model with systematic errors against (1) a brute-force O(n²) sum of the raw
    //! characteristic-function moments, integrated over the bias by a fine trapezoid rule (not
    //! Gauss–Hermite), and (2) the Monte Carlo engine. docs/math.md §7.
    use super::*;
    use crate::formats::Trajectory;
    use crate::model::{Distribution, ExactPropagator, ModelConfig, MomentModel, Moments, StepNoise};
    use crate::sim::{McOutcome, McSetup, MonteCarloEngine, RunControl, Sampler};

    const PSI0: f64 = 0.4;

    fn track(n: usize, dt: f64) -> Trajectory {
        let f = |i: usize| i as f64;
        Trajectory {
            v: (0..n).map(|i| 1.0 + 0.4 * (f(i) / 5.0).sin()).collect(),
            theta: (0..n).map(|i| 0.05 * (f(i) / 7.0).cos()).collect(),
            beta: (0..n).map(|i| 0.03 * (f(i) / 3.0).sin()).collect(),
            t: Some((0..=n).map(|i| f(i) * dt).collect()),
            ..Default::default()
        }
    }

    fn exact(traj: &Trajectory, noise: &StepNoise, dist: Distribution, s0: f64, sys: Systematic) -> Vec<Moments> {
        let origin = Origin { heading: PSI0, heading_sd: s0, ..Default::default() };
        let config = ModelConfig { distribution: dist, input: InputKind::Reference, origin, systematic: sys };
        let mut m = ExactPropagator::new(&config);
        (0..traj.len())
            .map(|i| {
                m.push(&traj.step(i), noise);
                m.moments()
            })
            .collect()
    }

    /// Raw moments of the first `n` steps given z (b = σ_b z), averaged over k analytically:
    /// (E[X], E[X Xᵀ] as [xx, yy, xy]) of the error X = (1 + k)S + W − x_true.
    #[allow(clippy::too_many_arguments)]
    fn conditional_raw(
        traj: &Trajectory,
        n: usize,
        noise: &StepNoise,
        dist: Distribution,
        s0: f64,
        scale_sd: f64,
        b: f64,
    ) -> ([f64; 2], [f64; 3]) {
        let a = dist.cf(noise.sigma_theta, 1.0);
        let bb = dist.cf(noise.sigma_theta, 2.0);
        let p = dist.cf(noise.sigma_beta, 1.0);
        let q = dist.cf(noise.sigma_beta, 2.0);
        let (mut phi, mut phi_true, mut big_a, mut big_b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut psi, mut ap, mut bp) = (PSI0, (-0.5 * s0 * s0).exp(), (-2.0 * s0 * s0).exp());
        let t = traj.t.as_ref().unwrap();
        for i in 0..n {
            psi += traj.theta[i];
            ap *= a;
            bp *= bb;
            phi_true.push(psi + traj.beta[i]);
            phi.push(psi + traj.beta[i] + b * (t[i + 1] - t[0]));
            big_a.push(ap);
            big_b.push(bp);
        }
        let v = &traj.v;
        let sv2 = noise.sigma_v * noise.sigma_v;
        let (mut es, mut xt, mut ss, mut ww) = ([0.0; 2], [0.0; 2], [0.0; 3], [0.0; 3]);
        for i in 0..n {
            es[0] += v[i] * phi[i].cos() * big_a[i] * p;
            es[1] += v[i] * phi[i].sin() * big_a[i] * p;
            xt[0] += v[i] * phi_true[i].cos();
            xt[1] += v[i] * phi_true[i].sin();
            let c2 = (2.0 * phi[i]).cos() * big_b[i] * q;
            let s2 = (2.0 * phi[i]).sin() * big_b[i] * q;
            ss[0] += v[i] * v[i] * 0.5 * (1.0 + c2);
            ss[1] += v[i] * v[i] * 0.5 * (1.0 - c2);
            ss[2] += v[i] * v[i] * 0.5 * s2;
            ww[0] += sv2 * 0.5 * (1.0 + c2);
            ww[1] += sv2 * 0.5 * (1.0 - c2);
            ww[2] += sv2 * 0.5 * s2;
            for k in i + 1..n {
                let w = v[i] * v[k] * (big_a[k] / big_a[i]) * p * p;
                let sum = phi[i] + phi[k];
                let diff = (phi[k] - phi[i]).cos();
                ss[0] += w * (sum.cos() * big_b[i] + diff);
                ss[1] += w * (-sum.cos() * big_b[i] + diff);
                ss[2] += w * sum.sin() * big_b[i];
            }
        }
        let k2 = 1.0 + scale_sd * scale_sd;
        let mean = [es[0] - xt[0], es[1] - xt[1]];
        let second = [
            k2 * ss[0] + ww[0] - 2.0 * es[0] * xt[0] + xt[0] * xt[0],
            k2 * ss[1] + ww[1] - 2.0 * es[1] * xt[1] + xt[1] * xt[1],
            k2 * ss[2] + ww[2] - es[0] * xt[1] - es[1] * xt[0] + xt[0] * xt[1],
        ];
        (mean, second)
    }

    /// `E[X sin X]` of a noise of sd `sd`, differentiated by hand from the characteristic
    /// functions of docs/math.md eq. 2.1 (`−f′(1)`), independently of `noise.rs`.
    fn slope(dist: Distribution, sd: f64) -> f64 {
        match dist {
            Distribution::Gaussian => sd * sd * (-0.5 * sd * sd).exp(),
            Distribution::Uniform => {
                let h = sd * 3f64.sqrt();
                h.sin() / h - h.cos()
            }
            Distribution::Laplace => {
                let b2 = 0.5 * sd * sd;
                2.0 * b2 / ((1.0 + b2) * (1.0 + b2))
            }
        }
    }

    /// `E[e ψ̃_n | b]` (x, y) after `n` steps: the white cross term on the shifted course,
    /// `Σ_k v_k p (−sin φ'_k, cos φ'_k) W_k` with `W_k = e^{−s0²/2}(s0² a^k + k d a^{k−1})` (the
    /// constant-noise form of Σ_j E[u_j sin] Π_{i≠j} a_i), plus `E[e | b]·b τ_n`.
    fn conditional_heading(
        traj: &Trajectory,
        n: usize,
        noise: &StepNoise,
        dist: Distribution,
        s0: f64,
        b: f64,
    ) -> [f64; 2] {
        let a = dist.cf(noise.sigma_theta, 1.0);
        let d = slope(dist, noise.sigma_theta);
        let p = dist.cf(noise.sigma_beta, 1.0);
        let origin_a = (-0.5 * s0 * s0).exp();
        let t = traj.t.as_ref().unwrap();
        let tau_n = t[n] - t[0];
        let (mut psi, mut cross, mut mean) = (PSI0, [0.0; 2], [0.0; 2]);
        for k in 0..n {
            psi += traj.theta[k];
            let phi = psi + traj.beta[k];
            let shifted = phi + b * (t[k + 1] - t[0]);
            let steps = (k + 1) as f64;
            let w = origin_a * (s0 * s0 * a.powf(steps) + steps * d * a.powf(steps - 1.0));
            let big_a = origin_a * a.powf(steps);
            let v = traj.v[k];
            cross[0] -= v * p * w * shifted.sin();
            cross[1] += v * p * w * shifted.cos();
            mean[0] += v * (shifted.cos() * big_a * p - phi.cos());
            mean[1] += v * (shifted.sin() * big_a * p - phi.sin());
        }
        [cross[0] + mean[0] * b * tau_n, cross[1] + mean[1] * b * tau_n]
    }

    /// Brute force: the O(n²) conditional sums integrated over z ~ N(0, 1) by the trapezoid rule
    /// on [−12, 12] with h = 0.005 (error far below 1e-14 for these entire integrands).
    fn brute(traj: &Trajectory, n: usize, noise: &StepNoise, dist: Distribution, s0: f64, sys: Systematic) -> Moments {
        let h = 0.005;
        let points = (24.0 / h) as i64;
        let (mut m1, mut m2, mut mh) = ([0.0; 2], [0.0; 3], [0.0; 2]);
        let mut total = 0.0;
        for j in 0..=points {
            let z = -12.0 + j as f64 * h;
            let w = (-0.5 * z * z).exp() * if j == 0 || j == points { 0.5 } else { 1.0 };
            let b = sys.yaw_rate_bias_sd * z;
            let (m, s) = conditional_raw(traj, n, noise, dist, s0, sys.speed_scale_sd, b);
            let c = conditional_heading(traj, n, noise, dist, s0, b);
            total += w;
            (0..2).for_each(|i| m1[i] += w * m[i]);
            (0..3).for_each(|i| m2[i] += w * s[i]);
            (0..2).for_each(|i| mh[i] += w * c[i]);
            if sys.yaw_rate_bias_sd == 0.0 {
                total = 1.0;
                (m1, m2, mh) = (m, s, c);
                break;
            }
        }
        (0..2).for_each(|c| m1[c] /= total);
        (0..3).for_each(|c| m2[c] /= total);
        (0..2).for_each(|c| mh[c] /= total);
        let t = traj.t.as_ref().unwrap();
        let tau = t[n] - t[0];
        let var_heading =
            s0 * s0 + n as f64 * noise.sigma_theta * noise.sigma_theta + (sys.yaw_rate_bias_sd * tau).powi(2);
        Moments {
            mean_x: m1[0],
            mean_y: m1[1],
            var_x: m2[0] - m1[0] * m1[0],
            var_y: m2[1] - m1[1] * m1[1],
            cov_xy: Some(m2[2] - m1[0] * m1[1]),
            // E[ψ̃] = 0, so Cov(e, ψ̃) = E[e ψ̃].
            mean_heading: Some(0.0),
            var_heading: Some(var_heading),
            cov_x_heading: Some(mh[0]),
            cov_y_heading: Some(mh[1]),
        }
    }

    fn assert_close(got: &Moments, want: &Moments, tol: f64, ctx: &str) {
        let scale_var = want.var_x.max(want.var_y);
        let scale_mean = want.mean_x.abs().max(want.mean_y.abs()).max(scale_var.sqrt());
        let pairs = [
            ("mean_x", got.mean_x, want.mean_x, scale_mean),
            ("mean_y", got.mean_y, want.mean_y, scale_mean),
            ("var_x", got.var_x, want.var_x, scale_var),
            ("var_y", got.var_y, want.var_y, scale_var),
            ("cov_xy", got.cov_xy.unwrap(), want.cov_xy.unwrap(), scale_var),
            ("mean_heading", got.mean_heading.unwrap(), want.mean_heading.unwrap(), 1.0),
            ("var_heading", got.var_heading.unwrap(), want.var_heading.unwrap(), want.var_heading.unwrap()),
        ];
        // The cross terms relative to sqrt(var · var_heading), as they cross zero.
        let scale_cross = (scale_var * want.var_heading.unwrap()).sqrt();
        let pairs = pairs.into_iter().chain([
            ("cov_x_heading", got.cov_x_heading.unwrap(), want.cov_x_heading.unwrap(), scale_cross),
            ("cov_y_heading", got.cov_y_heading.unwrap(), want.cov_y_heading.unwrap(), scale_cross),
        ]);
        for (name, g, w, scale) in pairs {
            assert!(
                (g - w).abs() <= tol * scale,
                "{ctx} {name}: exact {g:e} vs brute force {w:e} (rel {:e})",
                (g - w).abs() / scale
            );
        }
    }

    #[test]
    fn exact_matches_brute_force_with_bias_and_scale() {
        let noise = StepNoise { sigma_v: 0.03, sigma_theta: 0.01, sigma_beta: 0.02 };
        let n = 30;
        let dt = 0.1;
        let traj = track(n, dt);
        let duration = n as f64 * dt;
        let cases = [
            // σ_b·T = 1 rad with a speed scale; then bias alone at 0.3 rad; scale alone; Laplace.
            (
                Distribution::Gaussian,
                0.0,
                Systematic { speed_scale_sd: 0.05, yaw_rate_bias_sd: 1.0 / duration, horizon_s: duration },
            ),
            (
                Distribution::Gaussian,
                0.02,
                Systematic { speed_scale_sd: 0.0, yaw_rate_bias_sd: 0.3 / duration, horizon_s: duration },
            ),
            (
                Distribution::Uniform,
                0.02,
                Systematic { speed_scale_sd: 0.1, yaw_rate_bias_sd: 0.0, horizon_s: duration },
            ),
            (
                Distribution::Laplace,
                0.0,
                Systematic { speed_scale_sd: 0.02, yaw_rate_bias_sd: 0.5 / duration, horizon_s: duration },
            ),
        ];
        for (dist, s0, sys) in cases {
            let got = exact(&traj, &noise, dist, s0, sys);
            for upto in [1, 7, 18, n] {
                let want = brute(&traj, upto, &noise, dist, s0, sys);
                assert_close(&got[upto - 1], &want, 1e-9, &format!("{dist:?} {sys:?} step {upto}"));
            }
        }
    }

    #[test]
    fn node_count_follows_the_bias_and_horizon() {
        let sys = |sd: f64, h: f64| Systematic { speed_scale_sd: 0.0, yaw_rate_bias_sd: sd, horizon_s: h };
        let nodes = |s: Systematic| SystematicState::new(&s, InputKind::Reference).nodes();
        assert_eq!(nodes(sys(0.0, 10.0)), 1);
        let small = nodes(sys(1e-4, 10.0));
        let one_rad = nodes(sys(0.1, 10.0));
        assert!(small < one_rad && one_rad <= MAX_NODES, "{small} {one_rad}");
        // The bound at the chosen count is met, and not at one node fewer.
        let omega = 2.0;
        assert!(crate::math::gauss_hermite_relative_bound(one_rad, omega) <= NODE_TOLERANCE);
        assert!(crate::math::gauss_hermite_relative_bound(one_rad - 1, omega) > NODE_TOLERANCE);
    }

    #[test]
    fn gauss_hermite_rule_integrates_gaussian_moments() {
        for n in [1, 2, 5, 14, 40] {
            let (z, w) = crate::math::gauss_hermite(n);
            let moment = |p: i32| z.iter().zip(&w).map(|(z, w)| w * z.powi(p)).sum::<f64>();
            let mut double_factorial = 1.0;
            for k in 0..n.min(10) {
                let p = 2 * k as i32;
                if k > 0 {
                    double_factorial *= (2 * k - 1) as f64;
                }
                assert!((moment(p) - double_factorial).abs() <= 1e-11 * double_factorial, "n {n} p {p}");
                assert!(moment(p + 1).abs() < 1e-12 * double_factorial.max(1.0), "n {n} odd {p}");
            }
        }
    }

    /// Exact against 10⁵ Monte Carlo runs (20 seeds × 5000), σ_b·T = 1 rad and a 5 % scale sd,
    /// the position and the heading terms.
    /// The standard errors come from the spread of the 20 batch estimates (the error is far from
    /// Gaussian with a 1 rad heading drift, so the Gaussian formula for a variance's sd would not
    /// do); every reported step must be within 5 of them.
    #[test]
    fn exact_matches_monte_carlo_with_systematic_errors() {
        let n = 200;
        let dt = 0.1;
        let traj = track(n, dt);
        let duration = n as f64 * dt;
        let noise = StepNoise { sigma_v: 0.02, sigma_theta: 0.005, sigma_beta: 0.01 };
        let sys = Systematic { speed_scale_sd: 0.05, yaw_rate_bias_sd: 1.0 / duration, horizon_s: duration };
        let model = crate::model::NoiseModel { base: noise, systematic: sys, ..Default::default() };
        let batches = 20;
        let per_batch = 5000;
        let mut estimates: Vec<Vec<Moments>> = Vec::new();
        let mut steps = Vec::new();
        for seed in 0..batches {
            let setup = McSetup {
                distribution: Distribution::Gaussian,
                runs: per_batch,
                seed: 1000 + seed,
                report_every: 20,
                initial_heading: Some(PSI0),
                initial_heading_sd: 0.0,
                sampler: Sampler::Fast,
            };
            let engine = MonteCarloEngine::with_noise(&traj, &model, setup).unwrap();
            let McOutcome::Finished(r) = engine.run(RunControl::default()) else { panic!("cancelled") };
            steps = r.steps.clone();
            estimates.push(r.moments);
        }
        let want = exact(&traj, &noise, Distribution::Gaussian, 0.0, sys);
        let b = batches as f64;
        for (slot, &step) in steps.iter().enumerate() {
            let e = &want[step - 1];
            let get = |m: &Moments, c: usize| {
                let h = m.heading().unwrap();
                [m.mean_x, m.mean_y, m.var_x, m.var_y, m.cov_xy.unwrap(), h[0], h[1], h[2], h[3]][c]
            };
            let names = ["mean_x", "mean_y", "var_x", "var_y", "cov_xy"];
            let heading = ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"];
            for (c, name) in names.iter().chain(&heading).enumerate() {
                let xs: Vec<f64> = estimates.iter().map(|m| get(&m[slot], c)).collect();
                let avg = xs.iter().sum::<f64>() / b;
                let sd = (xs.iter().map(|x| (x - avg) * (x - avg)).sum::<f64>() / (b - 1.0)).sqrt();
                let se = sd / b.sqrt();
                let z = (avg - get(e, c)) / se;
                assert!(z.abs() < 5.0, "step {step} {name}: MC {avg:e} ± {se:e}, exact {:e} (z = {z:.2})", get(e, c));
            }
        }
    }

    #[test]
    fn reset_keeps_the_systematic_terms_and_restarts_time() {
        let traj = track(40, 0.1);
        let noise = StepNoise { sigma_v: 0.02, sigma_theta: 0.005, sigma_beta: 0.01 };
        let sys = Systematic { speed_scale_sd: 0.05, yaw_rate_bias_sd: 0.2, horizon_s: 4.0 };
        let origin = Origin { heading: PSI0, ..Default::default() };
        let config =
            ModelConfig { distribution: Distribution::Gaussian, input: InputKind::Reference, origin, systematic: sys };
        let mut a = ExactPropagator::new(&config);
        for i in 0..20 {
            a.push(&traj.step(i), &noise);
        }
        let heading = PSI0 + traj.theta[..20].iter().sum::<f64>();
        a.reset(&Origin { heading, ..Default::default() });
        // A fresh model started at the fix's pose sees the same future.
        let mut b = ExactPropagator::new(&ModelConfig { origin: Origin { heading, ..Default::default() }, ..config });
        for i in 20..40 {
            a.push(&traj.step(i), &noise);
            b.push(&traj.step(i), &noise);
        }
        assert_eq!(a.moments(), b.moments());
        assert!(a.moments().var_x > 0.0);
    }
}

#[cfg(test)]
mod horizon_tests {
    use super::*;
    use crate::model::{Distribution, ExactPropagator, ModelConfig, MomentModel, StepNoise};

    /// More nodes than needed (a longer horizon) give the same moments to the tolerance.
    #[test]
    fn a_longer_horizon_changes_nothing_but_the_node_count() {
        let noise = StepNoise { sigma_v: 0.02, sigma_theta: 0.001, sigma_beta: 0.004 };
        let run = |horizon_s: f64| {
            let systematic = Systematic { speed_scale_sd: 0.02, yaw_rate_bias_sd: 0.01, horizon_s };
            let config = ModelConfig { distribution: Distribution::Gaussian, systematic, ..Default::default() };
            let mut m = ExactPropagator::new(&config);
            for i in 0..40 {
                let step = Step { v: 1.0, theta: 0.02 * (i as f64 * 0.3).cos(), beta: 0.0, dt: 0.1 };
                m.push(&step, &noise);
            }
            (m.bias_nodes(), m.moments())
        };
        let (n_short, short) = run(4.0);
        let (n_long, long) = run(3600.0);
        assert!(n_long > n_short, "{n_short} {n_long}");
        for (a, b) in [(short.mean_x, long.mean_x), (short.mean_y, long.mean_y), (short.var_x, long.var_x)] {
            assert!((a - b).abs() <= 1e-9 * short.var_x.max(a.abs()), "{a} vs {b}");
        }
    }
}
