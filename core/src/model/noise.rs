//! Noise families and their characteristic functions (docs/math.md §2, table).
//!
//! Every model needs, per step, `f(1)` and `f(2)` of the heading-increment and slip noise, and —
//! to keep the centred variance recursion accurate when the noise is tiny — `1 − f(t)` computed
//! without cancellation. A Gaussian heading noise of 5e-4 rad gives `1 − f(1) ≈ 1.25e-7`; the
//! naive `1.0 - f` would keep only nine significant digits of it.

use serde::{Deserialize, Serialize};

use super::Step;

/// The distribution of every odometry noise (zero mean, symmetric, parametrised by its sd).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Distribution {
    /// Normal with the given sd.
    #[default]
    Gaussian,
    /// Uniform on [−h, h] with h = sd·√3.
    Uniform,
    /// Laplace with scale b = sd/√2.
    Laplace,
}

impl Distribution {
    pub const ALL: [Distribution; 3] = [Self::Gaussian, Self::Uniform, Self::Laplace];

    pub fn name(self) -> &'static str {
        match self {
            Self::Gaussian => "gaussian",
            Self::Uniform => "uniform",
            Self::Laplace => "laplace",
        }
    }

    /// Characteristic function `f(t) = E[cos(tX)]` of a noise with sd `sd`.
    pub fn cf(self, sd: f64, t: f64) -> f64 {
        1.0 - self.one_minus_cf(sd, t)
    }

    /// `1 − f(t)`, accurate to full relative precision even when it is tiny.
    pub fn one_minus_cf(self, sd: f64, t: f64) -> f64 {
        match self {
            Self::Gaussian => -(-0.5 * sd * sd * t * t).exp_m1(),
            Self::Uniform => {
                let x = (sd * 3f64.sqrt() * t).abs();
                one_minus_sinc(x)
            }
            Self::Laplace => {
                let bt2 = 0.5 * sd * sd * t * t;
                bt2 / (1.0 + bt2)
            }
        }
    }
}

/// `sin(x)/x − cos x` without cancellation for small x (Taylor series up to x¹⁶, error < 1e-17
/// there): `Σ_{k≥1} (−1)^{k+1} 2k x^{2k} / (2k+1)!`.
fn sinc_minus_cos(x: f64) -> f64 {
    if x == 0.0 {
        return 0.0;
    }
    if x < 0.5 {
        let x2 = x * x;
        // term_k = (−1)^{k+1} x^{2k} / (2k+1)!, weighted by 2k.
        let mut term = x2 / 6.0;
        let mut sum = 2.0 * term;
        for k in 2..=8u32 {
            let k = f64::from(k);
            term *= -x2 / ((2.0 * k) * (2.0 * k + 1.0));
            sum += 2.0 * k * term;
        }
        sum
    } else {
        x.sin() / x - x.cos()
    }
}

/// `1 − sin(x)/x` without cancellation for small x (Taylor series up to x¹⁴, error < 1e-17 there).
fn one_minus_sinc(x: f64) -> f64 {
    if x == 0.0 {
        return 0.0;
    }
    if x < 0.5 {
        let x2 = x * x;
        // Σ_{k≥1} (−1)^{k+1} x^{2k} / (2k+1)!
        let mut term = x2 / 6.0;
        let mut sum = term;
        for k in 2..=7u32 {
            let k = f64::from(k);
            term *= -x2 / ((2.0 * k) * (2.0 * k + 1.0));
            sum += term;
        }
        sum
    } else {
        1.0 - x.sin() / x
    }
}

impl Distribution {
    /// `E[X sin X]` of a noise with sd `sd` (= −f′(1)): what a heading noise contributes to the
    /// covariance of the position and heading errors (docs/math.md eq. 2.15). Gaussian
    /// `s² e^{−s²/2}`, uniform `sin h/h − cos h` (h = s√3), Laplace `2β²/(1 + β²)²` (β = s/√2).
    pub fn sin_moment(self, sd: f64) -> f64 {
        match self {
            Self::Gaussian => sd * sd * (-0.5 * sd * sd).exp(),
            Self::Uniform => sinc_minus_cos((sd * 3f64.sqrt()).abs()),
            Self::Laplace => {
                let b2 = 0.5 * sd * sd;
                2.0 * b2 / ((1.0 + b2) * (1.0 + b2))
            }
        }
    }
}

/// The largest standard deviation accepted (any unit: metres, radians, per metre, per √s):
/// far beyond any sensor, and small enough that its square summed over any trajectory stays
/// finite. Above it the variances overflowed and the overflow was blamed on the steps (`/v`,
/// `/trajectory`) instead of the sd (issue 28, finding 9: `sigma_v = 1e200`). It lives here,
/// not in `predict`, so that the trajectory readers (`formats`, below `predict`) can use it.
pub const MAX_SD: f64 = 1e9;

/// Sensor noise of one step: the standard deviations of the three measurement errors.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StepNoise {
    /// sd of the distance error (m).
    pub sigma_v: f64,
    /// sd of the heading-increment error (rad).
    pub sigma_theta: f64,
    /// sd of the slip-angle error (rad).
    pub sigma_beta: f64,
}

/// The systematic errors of a run: constant over one run, random across runs (docs/math.md §7).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Systematic {
    /// sd of the speed scale factor k: the measured distance is (1 + k)·v.
    pub speed_scale_sd: f64,
    /// sd of the yaw-rate bias b (rad/s): the heading error grows by b·t.
    pub yaw_rate_bias_sd: f64,
    /// Longest time from an origin (start or fix) the moments are wanted at (s): the exact model
    /// chooses its quadrature nodes for it (docs/math.md §7.4). 0: one hour.
    pub horizon_s: f64,
}

impl Systematic {
    pub fn is_zero(&self) -> bool {
        self.speed_scale_sd == 0.0 && self.yaw_rate_bias_sd == 0.0
    }
}

/// The noise of a request resolved for the models: the white per-step terms, the known
/// corrections, and the systematic part. Built (and validated) from the wire `NoiseSpec` by
/// `predict::NoiseSpec::resolve`; [`NoiseModel::step`] is the one place where a raw step becomes
/// the step and noise the models see (docs/math.md §7.1).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NoiseModel {
    /// Per-step sds used where the trajectory has no per-step override.
    pub base: StepNoise,
    /// White speed noise density N_v (m/√s): adds N_v²·dt to σ_v².
    pub speed_noise_density: f64,
    /// White yaw-rate noise density N_θ (rad/√s): adds N_θ²·dt to σ_θ².
    pub yaw_rate_noise_density: f64,
    /// Distance-proportional speed noise k_m (sd per metre): adds (k_m·|v|)² to σ_v².
    pub sigma_v_per_m: f64,
    /// Known scale error s of the distances: the sensor reports (1 + s)·v, corrected by ÷(1 + s).
    pub speed_scale: f64,
    /// Known yaw-rate bias c (rad/s): the sensor reports θ + c·dt, corrected by −c·dt.
    pub yaw_rate_bias: f64,
    pub systematic: Systematic,
}

impl NoiseModel {
    /// The model with only per-step sds, as before the time-based terms.
    pub fn white(base: StepNoise) -> Self {
        Self { base, ..Default::default() }
    }

    /// Whether any term beyond the per-step sds is present (the fast path skips them all).
    pub fn has_extras(&self) -> bool {
        self.speed_noise_density != 0.0
            || self.yaw_rate_noise_density != 0.0
            || self.sigma_v_per_m != 0.0
            || self.speed_scale != 0.0
            || self.yaw_rate_bias != 0.0
    }

    /// A raw step (as given, with its `dt`) and its per-step sds (the trajectory's override or
    /// [`Self::base`]) → the corrected step and the total white sds, the white terms adding as
    /// independent variances: σ_v² = σ² + N_v²·dt + (k_m·|v|)², σ_θ² = σ² + N_θ²·dt
    /// (docs/math.md eq. 7.1). Validation guarantees `dt` where a term needs it.
    #[inline]
    pub fn step(&self, raw: &Step, sigmas: &StepNoise) -> (Step, StepNoise) {
        if !self.has_extras() {
            return (*raw, *sigmas);
        }
        let dt = raw.dt;
        let v = if self.speed_scale != 0.0 { raw.v / (1.0 + self.speed_scale) } else { raw.v };
        let theta = raw.theta - self.yaw_rate_bias * dt;
        let step = Step { v, theta, beta: raw.beta, dt };
        let mut noise = *sigmas;
        if self.speed_noise_density != 0.0 || self.sigma_v_per_m != 0.0 {
            let nv = self.speed_noise_density;
            let km = self.sigma_v_per_m * v;
            noise.sigma_v = (sigmas.sigma_v * sigmas.sigma_v + nv * nv * dt + km * km).sqrt();
        }
        if self.yaw_rate_noise_density != 0.0 {
            let nt = self.yaw_rate_noise_density;
            noise.sigma_theta = (sigmas.sigma_theta * sigmas.sigma_theta + nt * nt * dt).sqrt();
        }
        (step, noise)
    }
}

/// The four characteristic-function values of docs/math.md §2 for one step, with their deficits.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub(crate) struct StepFactors {
    /// a = f_theta(1), and 1 − a.
    pub a: f64,
    pub one_minus_a: f64,
    /// b = f_theta(2), and 1 − b.
    pub b: f64,
    pub one_minus_b: f64,
    /// p = f_beta(1), and 1 − p.
    pub p: f64,
    pub one_minus_p: f64,
    /// q = f_beta(2), and 1 − q.
    pub q: f64,
    pub one_minus_q: f64,
    /// `E[θ̃ sin θ̃]` of the heading-increment noise ([`Distribution::sin_moment`]).
    pub theta_sin: f64,
}

impl StepFactors {
    pub fn new(dist: Distribution, noise: &StepNoise) -> Self {
        let one_minus_a = dist.one_minus_cf(noise.sigma_theta, 1.0);
        let one_minus_b = dist.one_minus_cf(noise.sigma_theta, 2.0);
        let one_minus_p = dist.one_minus_cf(noise.sigma_beta, 1.0);
        let one_minus_q = dist.one_minus_cf(noise.sigma_beta, 2.0);
        Self {
            a: 1.0 - one_minus_a,
            one_minus_a,
            b: 1.0 - one_minus_b,
            one_minus_b,
            p: 1.0 - one_minus_p,
            one_minus_p,
            q: 1.0 - one_minus_q,
            one_minus_q,
            theta_sin: dist.sin_moment(noise.sigma_theta),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn characteristic_functions_match_closed_forms() {
        let sd = 0.3;
        let g = Distribution::Gaussian.cf(sd, 2.0);
        assert!((g - (-0.5f64 * 0.09 * 4.0).exp()).abs() < 1e-15);
        let h = sd * 3f64.sqrt();
        let u = Distribution::Uniform.cf(sd, 2.0);
        assert!((u - (2.0 * h).sin() / (2.0 * h)).abs() < 1e-15);
        let b = sd / 2f64.sqrt();
        let l = Distribution::Laplace.cf(sd, 2.0);
        assert!((l - 1.0 / (1.0 + b * b * 4.0)).abs() < 1e-15);
    }

    #[test]
    fn deficits_keep_relative_precision_for_tiny_noise() {
        for dist in Distribution::ALL {
            let sd = 5e-4;
            let d = dist.one_minus_cf(sd, 1.0);
            // All three families have 1 − f(t) = sd² t²/2 − O(sd⁴) near zero.
            let leading = 0.5 * sd * sd;
            assert!(((d - leading) / leading).abs() < 1e-6, "{dist:?}: {d}");
        }
    }

    /// `E[X sin X]` against a midpoint-rule integral over the density (Gaussian and Laplace
    /// on ±40 sd, uniform on its support), for small and large sds.
    #[test]
    fn sin_moment_matches_numerical_integration() {
        for sd in [1e-3, 0.05, 0.3, 1.0, 2.5] {
            for dist in Distribution::ALL {
                let (lo, hi, density): (f64, f64, Box<dyn Fn(f64) -> f64>) = match dist {
                    Distribution::Gaussian => (
                        -40.0 * sd,
                        40.0 * sd,
                        Box::new(move |x: f64| {
                            (-0.5 * (x / sd).powi(2)).exp() / (sd * (2.0 * std::f64::consts::PI).sqrt())
                        }),
                    ),
                    Distribution::Uniform => {
                        let h = sd * 3f64.sqrt();
                        (-h, h, Box::new(move |_| 0.5 / h))
                    }
                    Distribution::Laplace => {
                        let b = sd / 2f64.sqrt();
                        (-40.0 * sd, 40.0 * sd, Box::new(move |x: f64| (-x.abs() / b).exp() / (2.0 * b)))
                    }
                };
                let n = 400_000;
                let h = (hi - lo) / n as f64;
                let integral: f64 = (0..n)
                    .map(|i| {
                        let x = lo + (i as f64 + 0.5) * h;
                        x * x.sin() * density(x) * h
                    })
                    .sum();
                let got = dist.sin_moment(sd);
                assert!((got - integral).abs() <= 1e-8 * integral.abs(), "{dist:?} sd {sd}: {got} vs {integral}");
            }
        }
    }

    #[test]
    fn sinc_minus_cos_series_joins_the_direct_formula() {
        for x in [0.499_999, 0.5, 0.3, 0.1] {
            let direct = f64::sin(x) / x - f64::cos(x);
            assert!((sinc_minus_cos(x) - direct).abs() < 1e-15, "{x}");
        }
    }

    #[test]
    fn sinc_series_joins_the_direct_formula() {
        for x in [0.499_999, 0.5, 0.3, 0.1] {
            let direct = 1.0 - f64::sin(x) / x;
            assert!((one_minus_sinc(x) - direct).abs() < 1e-15, "{x}");
        }
    }
}
