//! Independent checks of the three error-moment models (docs/math.md §2–§5).
//!
//! Nothing here reuses the models' arithmetic: the characteristic functions are re-derived from
//! the table of docs/math.md eq. 2.1 ([`cf`]), the double sums of eq. 2.4 are evaluated literally in O(n²)
//! ([`brute_force_raw`], [`brute_force_centred`]), and the Monte Carlo simulation
//! ([`monte_carlo`]) dead-reckons noisy copies of the path from docs/math.md §1. Every tolerance is
//! either a floating-point error bound (explained where it is used) or a multiple of a Monte
//! Carlo standard error; all randomness comes from fixed seeds.

use nalgebra::{Matrix2, SymmetricEigen};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution as Sampler, StandardNormal, Uniform};

use super::*;
use crate::formats::Trajectory;

const EPS: f64 = f64::EPSILON;

/// The paper's Table 2 sigmas (KITTI, 10 Hz): sigma_v, sigma_theta, sigma_beta.
const PAPER: StepNoise = StepNoise { sigma_v: 0.01, sigma_theta: 0.0005, sigma_beta: 0.005 };

// ------------------------------------------------------------------------------------------
// Helpers: paths, noise schedules, running a model
// ------------------------------------------------------------------------------------------

/// `E[cos(tX)]` for a noise of sd `sd`, straight from the docs/math.md eq. 2.1 table (not from `noise.rs`).
fn cf(dist: Distribution, sd: f64, t: f64) -> f64 {
    match dist {
        Distribution::Gaussian => (-0.5 * sd * sd * t * t).exp(),
        Distribution::Uniform => {
            let ht = sd * 3f64.sqrt() * t;
            if ht == 0.0 {
                1.0
            } else {
                ht.sin() / ht
            }
        }
        Distribution::Laplace => {
            let b = sd / 2f64.sqrt();
            1.0 / (1.0 + b * b * t * t)
        }
    }
}

fn config(dist: Distribution, input: InputKind, origin: Origin) -> ModelConfig {
    ModelConfig { distribution: dist, input, origin, ..Default::default() }
}

/// Run one model over a path; the moments after every step.
fn run(kind: ModelKind, config: &ModelConfig, steps: &[Step], noise: &[StepNoise]) -> Vec<Moments> {
    let mut model = Propagator::new(kind, config);
    steps
        .iter()
        .zip(noise)
        .map(|(s, n)| {
            model.push(s, n);
            model.moments()
        })
        .collect()
}

fn run_exact(dist: Distribution, origin: Origin, steps: &[Step], noise: &[StepNoise]) -> Vec<Moments> {
    run(ModelKind::Exact, &config(dist, InputKind::Reference, origin), steps, noise)
}

/// Random path of moderate steps: v in [0, 2], theta in ±0.3, beta in ±0.05.
fn random_path(rng: &mut StdRng, n: usize) -> Vec<Step> {
    (0..n)
        .map(|_| Step {
            v: rng.random_range(0.0..2.0),
            theta: rng.random_range(-0.3..0.3),
            beta: rng.random_range(-0.05..0.05),
            dt: 0.0,
        })
        .collect()
}

/// Random per-step sigmas, each uniform in its range.
fn random_noise(rng: &mut StdRng, n: usize, sv: (f64, f64), st: (f64, f64), sb: (f64, f64)) -> Vec<StepNoise> {
    (0..n)
        .map(|_| StepNoise {
            sigma_v: rng.random_range(sv.0..=sv.1),
            sigma_theta: rng.random_range(st.0..=st.1),
            sigma_beta: rng.random_range(sb.0..=sb.1),
        })
        .collect()
}

/// A smooth, always-turning path (about 0.01 rad/step on average, with wiggles), so that both
/// coordinates and their covariance carry signal.
fn curvy_path(n: usize) -> Vec<Step> {
    (0..n)
        .map(|k| {
            let t = k as f64;
            Step {
                v: 1.0 + 0.5 * (0.07 * t).sin(),
                theta: 0.01 + 0.03 * (0.05 * t).sin(),
                beta: 0.02 * (0.11 * t).cos(),
                dt: 0.0,
            }
        })
        .collect()
}

fn constant_noise(n: usize, noise: StepNoise) -> Vec<StepNoise> {
    vec![noise; n]
}

/// True course angles phi_i = psi0 + sum_{j<=i} theta_j + beta_i (docs/math.md §1).
fn courses(steps: &[Step], psi0: f64) -> Vec<f64> {
    let mut psi = psi0;
    steps
        .iter()
        .map(|s| {
            psi += s.theta;
            psi + s.beta
        })
        .collect()
}

/// Per-step characteristic-function values and the products A_i, B_i of docs/math.md §2 (the
/// initial-heading factors exp(−s0²/2), exp(−2 s0²) included), as plain running products.
struct Factors {
    a: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    big_a: Vec<f64>,
    big_b: Vec<f64>,
}

fn factors(dist: Distribution, noise: &[StepNoise], heading_sd: f64) -> Factors {
    let s0 = heading_sd * heading_sd;
    let (mut big_a, mut big_b) = ((-0.5 * s0).exp(), (-2.0 * s0).exp());
    let mut f = Factors { a: vec![], p: vec![], q: vec![], big_a: vec![], big_b: vec![] };
    for n in noise {
        let a = cf(dist, n.sigma_theta, 1.0);
        big_a *= a;
        big_b *= cf(dist, n.sigma_theta, 2.0);
        f.a.push(a);
        f.p.push(cf(dist, n.sigma_beta, 1.0));
        f.q.push(cf(dist, n.sigma_beta, 2.0));
        f.big_a.push(big_a);
        f.big_b.push(big_b);
    }
    f
}

/// The reference moments of one step, with the magnitude each value's rounding error scales with.
struct Reference {
    m: Moments,
    /// Σ|terms| of the mean sum.
    scale_mean: f64,
    /// Σ|terms| of the raw second-moment sums plus E[x^m]² (raw form) — the numbers that are
    /// subtracted to give the variance.
    scale_xx: f64,
    scale_yy: f64,
    scale_xy: f64,
}

/// Spec §2 literally, in raw-moment form: `Var x = E[(x^m)²] − E[x^m]²` with the O(n²) double sum
/// over pairs i < k, `M_ik = Π_{i<j≤k} a_j p_i p_k` multiplied out pair by pair (no recursion,
/// no division) and `P_ik = B_i M_ik`. The trigonometry uses the angle sums and differences
/// directly. Prefix sums are accumulated step by step, so all n steps cost O(n²) in total.
fn brute_force_raw(dist: Distribution, steps: &[Step], noise: &[StepNoise], origin: &Origin) -> Vec<Reference> {
    let phi = courses(steps, origin.heading);
    let f = factors(dist, noise, origin.heading_sd);
    let (mut ex, mut ey, mut exx, mut eyy, mut exy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut mean_x, mut mean_y, mut abs_mean) = (0.0, 0.0, 0.0);
    let (mut abs_xx, mut abs_yy, mut abs_xy) = (0.0f64, 0.0f64, 0.0f64);
    let mut out = Vec::with_capacity(steps.len());
    for k in 0..steps.len() {
        let vk = steps[k].v;
        let ap = f.big_a[k] * f.p[k];
        let bq = f.big_b[k] * f.q[k];
        ex += vk * phi[k].cos() * ap;
        ey += vk * phi[k].sin() * ap;
        mean_x += vk * phi[k].cos() * (ap - 1.0);
        mean_y += vk * phi[k].sin() * (ap - 1.0);
        abs_mean += (vk * (ap - 1.0)).abs();
        let w = vk * vk + noise[k].sigma_v * noise[k].sigma_v;
        let (txx, tyy, txy) = (
            w * 0.5 * (1.0 + (2.0 * phi[k]).cos() * bq),
            w * 0.5 * (1.0 - (2.0 * phi[k]).cos() * bq),
            w * 0.5 * (2.0 * phi[k]).sin() * bq,
        );
        exx += txx;
        eyy += tyy;
        exy += txy;
        abs_xx += txx.abs();
        abs_yy += tyy.abs();
        abs_xy += txy.abs();
        // Pairs (i, k), i < k: the 2·½ of the pair sums cancel.
        let mut ratio = 1.0; // A_k / A_i = Π_{i<j≤k} a_j, built up as i decreases
        for i in (0..k).rev() {
            ratio *= f.a[i + 1];
            let m_ik = ratio * f.p[i] * f.p[k];
            let p_ik = f.big_b[i] * m_ik;
            let vv = steps[i].v * vk;
            let (sum, diff) = (phi[i] + phi[k], phi[i] - phi[k]);
            let txx = vv * (sum.cos() * p_ik + diff.cos() * m_ik);
            let tyy = vv * (diff.cos() * m_ik - sum.cos() * p_ik);
            let txy = vv * sum.sin() * p_ik;
            exx += txx;
            eyy += tyy;
            exy += txy;
            abs_xx += txx.abs();
            abs_yy += tyy.abs();
            abs_xy += txy.abs();
        }
        let pc = origin.position_cov;
        out.push(Reference {
            m: Moments {
                mean_x,
                mean_y,
                var_x: pc[0][0] + exx - ex * ex,
                var_y: pc[1][1] + eyy - ey * ey,
                cov_xy: Some(pc[0][1] + exy - ex * ey),
                ..Default::default()
            },
            scale_mean: abs_mean,
            scale_xx: abs_xx + ex * ex,
            scale_yy: abs_yy + ey * ey,
            scale_xy: abs_xy + (ex * ey).abs(),
        });
    }
    out
}

/// `ln f(t)` from the closed forms, to full relative precision even when f is within 1e-7 of 1
/// (the paper's sigmas). Sums of these give ln A_i with absolute error ~ε|ln A_i|, i.e. A_i to
/// relative precision ~ε, where a running product of rounded factors (each 1 − 1e-7 stored to
/// absolute precision ε) drifts by ~k·ε and, multiplied into O(n²) cancelling pairs, would
/// dominate the comparison at 1e-9. Only for f > 0 (small noise).
fn ln_cf(dist: Distribution, sd: f64, t: f64) -> f64 {
    match dist {
        Distribution::Gaussian => -0.5 * sd * sd * t * t,
        Distribution::Laplace => {
            let b = sd / 2f64.sqrt();
            -(b * b * t * t).ln_1p()
        }
        Distribution::Uniform => {
            let x = sd * 3f64.sqrt() * t;
            if x < 0.1 {
                // ln(sin x / x) = −x²/6 − x⁴/180 − x⁶/2835 − x⁸/37800 − x¹⁰/467775 − 691x¹²/3831077250 …;
                // the first omitted term is < 1e-16 of the sum for x < 0.1.
                let x2 = x * x;
                -x2 * (1.0 / 6.0 + x2 * (1.0 / 180.0 + x2 * (1.0 / 2835.0 + x2 * (1.0 / 37800.0 + x2 / 467775.0))))
            } else {
                let f = x.sin() / x;
                assert!(f > 0.0, "ln_cf: f ≤ 0");
                f.ln()
            }
        }
    }
}

/// Spec §2 in centred form, pair by pair: `Var x = Σ_i Var(X_i) + 2 Σ_{i<k} Cov(X_i, X_k)`
/// with `Cov(X_i, X_k) = E[X_i X_k] − E[X_i] E[X_k]` formed for each pair separately from the
/// pair expectations of docs/math.md eq. 2.4 (X_i = v^m_i cos φ^m_i, Y_i = v^m_i sin φ^m_i). The cross covariance is
/// built from both orders `Cov(X_i, Y_k) + Cov(Y_i, X_k)` with their own product formulas.
/// Cancellation now happens per pair (~v² against ~v²·s), not over the whole drive, and the
/// characteristic-function products are taken in log space ([`ln_cf`]) so they carry no drift.
fn brute_force_centred(dist: Distribution, steps: &[Step], noise: &[StepNoise], origin: &Origin) -> Vec<Reference> {
    let phi = courses(steps, origin.heading);
    let s0 = origin.heading_sd * origin.heading_sd;
    let la: Vec<f64> = noise.iter().map(|n| ln_cf(dist, n.sigma_theta, 1.0)).collect();
    let lp: Vec<f64> = noise.iter().map(|n| ln_cf(dist, n.sigma_beta, 1.0)).collect();
    let lq: Vec<f64> = noise.iter().map(|n| ln_cf(dist, n.sigma_beta, 2.0)).collect();
    // ln A_i, ln B_i including the initial-heading factors.
    let (mut la_sum, mut lb_sum) = (-0.5 * s0, -2.0 * s0);
    let (big_la, big_lb): (Vec<f64>, Vec<f64>) = noise
        .iter()
        .zip(&la)
        .map(|(n, a)| {
            la_sum += a;
            lb_sum += ln_cf(dist, n.sigma_theta, 2.0);
            (la_sum, lb_sum)
        })
        .unzip();
    let pc = origin.position_cov;
    let (mut var_x, mut var_y, mut cov_xy) = (pc[0][0], pc[1][1], pc[0][1]);
    let (mut mean_x, mut mean_y, mut abs_mean) = (0.0, 0.0, 0.0);
    let mut out = Vec::with_capacity(steps.len());
    for k in 0..steps.len() {
        let vk = steps[k].v;
        let (sk, ck) = phi[k].sin_cos();
        let ap_k = (big_la[k] + lp[k]).exp();
        let ap_k_minus_1 = (big_la[k] + lp[k]).exp_m1();
        let bq = (big_lb[k] + lq[k]).exp();
        mean_x += vk * ck * ap_k_minus_1;
        mean_y += vk * sk * ap_k_minus_1;
        abs_mean += (vk * ap_k_minus_1).abs();
        let w = vk * vk + noise[k].sigma_v * noise[k].sigma_v;
        let (mx_k, my_k) = (vk * ck * ap_k, vk * sk * ap_k);
        var_x += w * 0.5 * (1.0 + (2.0 * phi[k]).cos() * bq) - mx_k * mx_k;
        var_y += w * 0.5 * (1.0 - (2.0 * phi[k]).cos() * bq) - my_k * my_k;
        cov_xy += w * 0.5 * (2.0 * phi[k]).sin() * bq - mx_k * my_k;
        let mut l_ratio = 0.0; // ln(A_k / A_i) = Σ_{i<j≤k} ln a_j, built up as i decreases
        for i in (0..k).rev() {
            l_ratio += la[i + 1];
            let m_ik = (l_ratio + lp[i] + lp[k]).exp();
            let p_ik = (big_lb[i] + l_ratio + lp[i] + lp[k]).exp();
            let vv = steps[i].v * vk;
            let (si, ci) = phi[i].sin_cos();
            let ap_i = (big_la[i] + lp[i]).exp();
            let (mx_i, my_i) = (steps[i].v * ci * ap_i, steps[i].v * si * ap_i);
            let (sum, diff) = (phi[i] + phi[k], phi[k] - phi[i]);
            // cos a cos b, sin a sin b, cos a sin b, sin a cos b as half sums of angle sums/differences.
            let exx = 0.5 * vv * (sum.cos() * p_ik + diff.cos() * m_ik);
            let eyy = 0.5 * vv * (diff.cos() * m_ik - sum.cos() * p_ik);
            let exy = 0.5 * vv * (sum.sin() * p_ik + diff.sin() * m_ik); // X_i Y_k
            let eyx = 0.5 * vv * (sum.sin() * p_ik - diff.sin() * m_ik); // Y_i X_k
            var_x += 2.0 * (exx - mx_i * mx_k);
            var_y += 2.0 * (eyy - my_i * my_k);
            cov_xy += (exy - mx_i * my_k) + (eyx - my_i * mx_k);
        }
        out.push(Reference {
            m: Moments { mean_x, mean_y, var_x, var_y, cov_xy: Some(cov_xy), ..Default::default() },
            scale_mean: abs_mean,
            scale_xx: 0.0,
            scale_yy: 0.0,
            scale_xy: 0.0,
        });
    }
    out
}

#[track_caller]
fn assert_close(what: &str, got: f64, want: f64, tol: f64) {
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got:e}, want {want:e}, |diff| {:e} > tol {tol:e}",
        (got - want).abs()
    );
}

// ------------------------------------------------------------------------------------------
// 1. Exact model against the literal double sums
// ------------------------------------------------------------------------------------------

/// Compare the exact model with the raw-moment brute force at every step. Tolerance: 1e-10
/// relative, plus the forward-error bound of the brute force's raw form. That form sums O(n²)
/// terms and then subtracts E[x^m]²; its rounding error is at most ~ n·ε·Σ|terms| (recursive
/// summation bound γ_n, each term carrying a few roundings of its own), which we allow as
/// `4·n·ε·scale`. We also assert that this allowance stays well below the 1e-10 relative part
/// for the variances, i.e. that the chosen sigmas make the raw form well-conditioned and the
/// comparison really is 1e-10-relative.
fn check_against_raw(label: &str, dist: Distribution, steps: &[Step], noise: &[StepNoise], origin: Origin) {
    let exact = run_exact(dist, origin, steps, noise);
    let brute = brute_force_raw(dist, steps, noise, &origin);
    let rel = 1e-10;
    for (k, (e, b)) in exact.iter().zip(&brute).enumerate() {
        let round = 4.0 * (k + 1) as f64 * EPS;
        let at = |q: &str| format!("{label} {dist:?} step {}: {q}", k + 1);
        assert_close(&at("mean_x"), e.mean_x, b.m.mean_x, rel * b.m.mean_x.abs() + round * b.scale_mean);
        assert_close(&at("mean_y"), e.mean_y, b.m.mean_y, rel * b.m.mean_y.abs() + round * b.scale_mean);
        for (q, got, want, scale) in
            [("var_x", e.var_x, b.m.var_x, b.scale_xx), ("var_y", e.var_y, b.m.var_y, b.scale_yy)]
        {
            assert!(round * scale <= 0.1 * rel * want, "{}: raw form ill-conditioned", at(q));
            assert_close(&at(q), got, want, rel * want.abs() + round * scale);
        }
        let (got, want) = (e.cov_xy.unwrap(), b.m.cov_xy.unwrap());
        assert_close(&at("cov_xy"), got, want, rel * want.abs() + round * b.scale_xy);
    }
}

#[test]
fn exact_matches_raw_double_sum_on_random_paths_all_families() {
    let mut rng = StdRng::seed_from_u64(0x5eed_0001);
    for dist in Distribution::ALL {
        for heading_sd in [0.0, 0.2] {
            for _ in 0..2 {
                let n = 200;
                let steps = random_path(&mut rng, n);
                let noise = random_noise(&mut rng, n, (0.1, 0.1), (0.05, 0.3), (0.05, 0.2));
                let origin = Origin { heading: rng.random_range(-3.0..3.0), heading_sd, ..Origin::default() };
                check_against_raw(&format!("heading_sd {heading_sd}"), dist, &steps, &noise, origin);
            }
        }
    }
}

/// `−f′(1) = E[X sin X]` of a noise of sd `sd`, differentiated by hand from the [`cf`] table
/// (not from `noise.rs`): Gaussian `sd² e^{−sd²/2}`, uniform `sin h/h − cos h`, Laplace
/// `2b²/(1 + b²)²`. The uniform form loses ~log10(3/h²) digits for small h, harmless for the
/// sds used below (h ≥ 0.05: ~1e-13 relative).
fn cf_slope(dist: Distribution, sd: f64) -> f64 {
    match dist {
        Distribution::Gaussian => sd * sd * (-0.5 * sd * sd).exp(),
        Distribution::Uniform => {
            let h = sd * 3f64.sqrt();
            if h == 0.0 {
                0.0
            } else {
                h.sin() / h - h.cos()
            }
        }
        Distribution::Laplace => {
            let b2 = 0.5 * sd * sd;
            2.0 * b2 / ((1.0 + b2) * (1.0 + b2))
        }
    }
}

/// The heading terms after every step by direct enumeration (docs/math.md §2.5), O(n³): for each
/// step k ≤ n and each heading noise u_j (j = 0 the origin's), `E[u_j cos(φ_k + ε_k)]` is
/// `−sin φ_k · p_k · (−f_j′(1)) · Π_{i≤k, i≠j} f_i(1)`, the product multiplied out literally;
/// the noises after k contribute nothing (independent, zero mean). Returns
/// `[var_heading, cov_x_heading, cov_y_heading]` and Σ|terms| of the cross sums.
fn brute_force_heading(
    dist: Distribution,
    steps: &[Step],
    noise: &[StepNoise],
    origin: &Origin,
) -> Vec<([f64; 3], f64)> {
    let phi = courses(steps, origin.heading);
    let s0 = origin.heading_sd;
    let origin_a = (-0.5 * s0 * s0).exp();
    let origin_slope = s0 * s0 * origin_a;
    let mut var = s0 * s0;
    let (mut cx, mut cy, mut scale) = (0.0, 0.0, 0.0);
    let mut out = Vec::new();
    for k in 0..steps.len() {
        var += noise[k].sigma_theta * noise[k].sigma_theta;
        // Σ_j E[u_j sin ε_k]/p_k over the heading noises up to k.
        let upto = &noise[..=k];
        let mut w = origin_slope;
        for n in upto {
            w *= cf(dist, n.sigma_theta, 1.0);
        }
        for (j, nj) in upto.iter().enumerate() {
            let mut term = origin_a * cf_slope(dist, nj.sigma_theta);
            for (i, n) in upto.iter().enumerate() {
                if i != j {
                    term *= cf(dist, n.sigma_theta, 1.0);
                }
            }
            w += term;
        }
        let vpw = steps[k].v * cf(dist, noise[k].sigma_beta, 1.0) * w;
        cx -= vpw * phi[k].sin();
        cy += vpw * phi[k].cos();
        scale += vpw.abs();
        out.push(([var, cx, cy], scale));
    }
    out
}

/// The exact model's heading terms against [`brute_force_heading`] at ≤ 1e-9 relative (the
/// cross terms relative to Σ|terms|, as they cross zero), all families, with and without an
/// origin heading sd; the mean is zero. Measured input gives the same terms on the same steps
/// (the plug-in of docs/math.md §4).
#[test]
fn exact_heading_terms_match_direct_enumeration_all_families() {
    let mut rng = StdRng::seed_from_u64(0x5eed_0025);
    for dist in Distribution::ALL {
        for heading_sd in [0.0, 0.2] {
            let n = 60;
            let steps = random_path(&mut rng, n);
            let noise = random_noise(&mut rng, n, (0.1, 0.1), (0.03, 0.3), (0.05, 0.2));
            let origin = Origin { heading: rng.random_range(-3.0..3.0), heading_sd, ..Origin::default() };
            let exact = run_exact(dist, origin, &steps, &noise);
            let measured = run(ModelKind::Exact, &config(dist, InputKind::Measured, origin), &steps, &noise);
            let brute = brute_force_heading(dist, &steps, &noise, &origin);
            for (k, ((e, (b, scale)), m)) in exact.iter().zip(&brute).zip(&measured).enumerate() {
                let at = |q: &str| format!("{dist:?} heading_sd {heading_sd} step {}: {q}", k + 1);
                assert_eq!(e.mean_heading, Some(0.0), "{}", at("mean_heading"));
                assert_close(&at("var_heading"), e.var_heading.unwrap(), b[0], 1e-12 * b[0]);
                assert_close(&at("cov_x_heading"), e.cov_x_heading.unwrap(), b[1], 1e-9 * scale);
                assert_close(&at("cov_y_heading"), e.cov_y_heading.unwrap(), b[2], 1e-9 * scale);
                assert_eq!(m.heading(), e.heading(), "{}", at("measured"));
            }
        }
    }
}

#[test]
fn the_paper_model_has_no_heading_terms_and_a_reset_restarts_them() {
    let steps = curvy_path(20);
    let noise = constant_noise(20, MC_NOISE);
    let cfg = config(Distribution::Gaussian, InputKind::Reference, Origin::default());
    let paper = run(ModelKind::Paper, &cfg, &steps, &noise);
    assert!(paper.iter().all(|m| m.heading().is_none()));
    let series: MomentsSeries = paper.into_iter().collect();
    let json = serde_json::to_value(&series).unwrap();
    for key in ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"] {
        assert_eq!(json[key], serde_json::Value::Null, "{key}");
    }
    // A fix with heading sd 0.1: the heading variance restarts at 0.01, the cross terms at 0.
    let mut m = ExactPropagator::new(&cfg);
    steps.iter().zip(&noise).for_each(|(s, n)| m.push(s, n));
    assert!(m.moments().cov_x_heading.unwrap().abs() > 0.0);
    m.reset(&Origin { heading_sd: 0.1, ..Origin::default() });
    assert_eq!(m.moments().heading(), Some([0.0, 0.1 * 0.1, 0.0, 0.0]));
}

/// Small noise (the paper's sigmas, constant or varying ±50 % per step): the raw form would keep
/// only ~8 digits here, so compare with the pairwise-centred brute force. Its per-pair
/// cancellation (E[X_i X_k] ~ v² against Cov ~ v²·s, s ≥ σβ² = 2.5e-5) costs ≲ 5–7 digits per
/// pair, but those rounding errors are independent across the ~n²/2 pairs and average out
/// (≈ √(n²/2)·ε·v² absolute against a variance ~n²·v²·s): ~1e-11 relative, so 1e-9 is safe. Scales: variances relative to themselves, the
/// covariance relative to sqrt(var_x var_y) (it crosses zero), the means relative to the sum of
/// their absolute terms Σ|v (A p − 1)| (they cross zero too).
fn check_against_centred(label: &str, dist: Distribution, steps: &[Step], noise: &[StepNoise], origin: Origin) {
    let exact = run_exact(dist, origin, steps, noise);
    let brute = brute_force_centred(dist, steps, noise, &origin);
    let rel = 1e-9;
    for (k, (e, b)) in exact.iter().zip(&brute).enumerate() {
        let at = |q: &str| format!("{label} {dist:?} step {}: {q}", k + 1);
        assert_close(&at("mean_x"), e.mean_x, b.m.mean_x, rel * b.scale_mean);
        assert_close(&at("mean_y"), e.mean_y, b.m.mean_y, rel * b.scale_mean);
        assert_close(&at("var_x"), e.var_x, b.m.var_x, rel * b.m.var_x);
        assert_close(&at("var_y"), e.var_y, b.m.var_y, rel * b.m.var_y);
        let cov_scale = (b.m.var_x * b.m.var_y).sqrt();
        assert_close(&at("cov_xy"), e.cov_xy.unwrap(), b.m.cov_xy.unwrap(), rel * cov_scale);
    }
}

#[test]
fn exact_matches_centred_double_sum_at_paper_sigmas_all_families() {
    let mut rng = StdRng::seed_from_u64(0x5eed_0002);
    let n = 600;
    for dist in Distribution::ALL {
        for heading_sd in [0.0, 0.002] {
            let origin = Origin { heading: 0.7, heading_sd, ..Origin::default() };
            let steps = curvy_path(n);
            check_against_centred("curvy, constant", dist, &steps, &constant_noise(n, PAPER), origin);
            let steps = random_path(&mut rng, n);
            let noise = random_noise(&mut rng, n, (0.005, 0.015), (0.00025, 0.00075), (0.0025, 0.0075));
            check_against_centred("random, per-step", dist, &steps, &noise, origin);
        }
    }
}

// ------------------------------------------------------------------------------------------
// 2. Closed forms: straight line, zero noise
// ------------------------------------------------------------------------------------------

#[test]
fn straight_line_without_heading_noise_has_var_x_n_sigma_v_squared() {
    // theta = beta = 0 and sigma_theta = sigma_beta = 0: x^m_n = Σ (v_i + ṽ_i), so
    // Var x = n σ_v² (a sum of n equal terms: rounding ≤ n ε relative, far below 1e-12), and
    // y^m ≡ 0, no bias, no covariance — exactly.
    let n = 500;
    let sigma_v = 0.1;
    let steps: Vec<Step> =
        (0..n).map(|k| Step { v: 0.5 + (k % 7) as f64 * 0.3, theta: 0.0, beta: 0.0, dt: 0.0 }).collect();
    let noise = constant_noise(n, StepNoise { sigma_v, sigma_theta: 0.0, sigma_beta: 0.0 });
    for dist in Distribution::ALL {
        for kind in [ModelKind::Exact, ModelKind::Linearized] {
            let out = run(kind, &config(dist, InputKind::Reference, Origin::default()), &steps, &noise);
            for (k, m) in out.iter().enumerate() {
                let want = (k + 1) as f64 * sigma_v * sigma_v;
                assert_close(&format!("{kind:?} {dist:?} var_x step {}", k + 1), m.var_x, want, 1e-12 * want);
                assert_eq!((m.var_y, m.cov_xy, m.mean_x, m.mean_y), (0.0, Some(0.0), 0.0, 0.0), "{kind:?} {dist:?}");
            }
        }
        // The paper's Cauchy–Schwarz bound is 2n·Σσ_v² = 2n² σ_v² here: a bound, not the value.
        let out = run(ModelKind::Paper, &config(dist, InputKind::Reference, Origin::default()), &steps, &noise);
        for (k, m) in out.iter().enumerate() {
            let nn = (k + 1) as f64;
            assert_close("paper var_x", m.var_x, 2.0 * nn * nn * sigma_v * sigma_v, 1e-12 * m.var_x);
            assert_eq!((m.var_y, m.mean_x, m.mean_y), (0.0, 0.0, 0.0));
        }
    }
}

#[test]
fn zero_noise_gives_exactly_zero_moments_for_all_models() {
    let steps = curvy_path(300);
    let noise = constant_noise(300, StepNoise::default());
    for kind in ModelKind::ALL {
        for dist in Distribution::ALL {
            for input in [InputKind::Reference, InputKind::Measured] {
                for m in run(kind, &config(dist, input, Origin { heading: 1.0, ..Origin::default() }), &steps, &noise) {
                    assert_eq!((m.mean_x, m.mean_y, m.var_x, m.var_y), (0.0, 0.0, 0.0, 0.0), "{kind:?} {dist:?}");
                    assert!(m.cov_xy.is_none_or(|c| c == 0.0), "{kind:?} {dist:?}");
                }
            }
        }
    }
}

// ------------------------------------------------------------------------------------------
// 3. Monte Carlo (docs/math.md §6): an independent simulation of docs/math.md §1
// ------------------------------------------------------------------------------------------

/// One draw of a zero-mean noise of sd `sd` from `dist`.
fn draw(dist: Distribution, sd: f64, rng: &mut StdRng) -> f64 {
    match dist {
        Distribution::Gaussian => sd * Sampler::<f64>::sample(&StandardNormal, rng),
        Distribution::Uniform => {
            let h = sd * 3f64.sqrt();
            h * Uniform::new(-1.0, 1.0).unwrap().sample(rng)
        }
        Distribution::Laplace => {
            // Inverse CDF: u uniform in (−½, ½), x = −b sgn(u) ln(1 − 2|u|), b = sd/√2.
            let b = sd / 2f64.sqrt();
            let u: f64 = rng.random::<f64>() - 0.5;
            -b * u.signum() * (1.0 - 2.0 * u.abs()).max(f64::MIN_POSITIVE).ln()
        }
    }
}

/// Sample moments of the error at one step over R runs, with their standard errors.
#[derive(Debug)]
struct McStats {
    mean: [f64; 2],
    se_mean: [f64; 2],
    var: [f64; 2],
    se_var: [f64; 2],
    cov: f64,
    se_cov: f64,
    /// Heading error: mean, variance, covariance with x and with y, and their standard errors.
    heading: [f64; 4],
    se_heading: [f64; 4],
}

/// The sample covariance of `a` and `b` (R − 1) and its standard error sd(z)/√R, z = da·db.
fn sample_cov(a: &[f64], b: &[f64]) -> (f64, f64) {
    let r = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / r, b.iter().sum::<f64>() / r);
    let z: Vec<f64> = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).collect();
    let mz = z.iter().sum::<f64>() / r;
    let m2z = z.iter().map(|x| (x - mz) * (x - mz)).sum::<f64>() / r;
    (mz * r / (r - 1.0), (m2z / r).sqrt())
}

fn sample_stats_with_heading(ex: &[f64], ey: &[f64], eh: &[f64]) -> McStats {
    let mut s = sample_stats(ex, ey);
    let r = eh.len() as f64;
    let mean = eh.iter().sum::<f64>() / r;
    let (var, se_var) = sample_cov(eh, eh);
    let (cx, se_cx) = sample_cov(ex, eh);
    let (cy, se_cy) = sample_cov(ey, eh);
    s.heading = [mean, var, cx, cy];
    s.se_heading = [(var / r).sqrt(), se_var, se_cx, se_cy];
    s
}

fn sample_stats(ex: &[f64], ey: &[f64]) -> McStats {
    let r = ex.len() as f64;
    let mean = |e: &[f64]| e.iter().sum::<f64>() / r;
    let (mx, my) = (mean(ex), mean(ey));
    let central = |e: &[f64], m: f64, p: i32| e.iter().map(|x| (x - m).powi(p)).sum::<f64>() / r;
    let (m2x, m2y) = (central(ex, mx, 2), central(ey, my, 2));
    let (m4x, m4y) = (central(ex, mx, 4), central(ey, my, 4));
    // The sample covariance is the mean of z = dx·dy; its sd is sd(z)/√R.
    let z: Vec<f64> = ex.iter().zip(ey).map(|(x, y)| (x - mx) * (y - my)).collect();
    let mz = mean(&z);
    let m2z = central(&z, mz, 2);
    let unbias = r / (r - 1.0);
    McStats {
        mean: [mx, my],
        se_mean: [(m2x * unbias / r).sqrt(), (m2y * unbias / r).sqrt()],
        var: [m2x * unbias, m2y * unbias],
        // sd of the sample variance ≈ sqrt((m4 − σ⁴)/R), from the sample fourth central moment.
        se_var: [((m4x - m2x * m2x) / r).sqrt(), ((m4y - m2y * m2y) / r).sqrt()],
        cov: mz * unbias,
        se_cov: (m2z / r).sqrt(),
        heading: [0.0; 4],
        se_heading: [0.0; 4],
    }
}

/// Dead-reckon `runs` noisy copies of the path (docs/math.md §1): the origin's heading error is
/// Gaussian with sd `heading_sd`, its position error Gaussian with covariance `position_cov`,
/// the step noises from `dist`. Returns the error statistics after each step in `checkpoints`
/// (1-based step numbers).
fn monte_carlo(
    dist: Distribution,
    steps: &[Step],
    noise: &[StepNoise],
    origin: &Origin,
    runs: usize,
    seed: u64,
    checkpoints: &[usize],
) -> Vec<McStats> {
    let mut rng = StdRng::seed_from_u64(seed);
    // True positions after each step, once.
    let phi = courses(steps, origin.heading);
    let (mut xt, mut yt) = (0.0, 0.0);
    let truth: Vec<(f64, f64)> = steps
        .iter()
        .zip(&phi)
        .map(|(s, p)| {
            xt += s.v * p.cos();
            yt += s.v * p.sin();
            (xt, yt)
        })
        .collect();
    // Cholesky factor of the origin's position covariance.
    let pc = origin.position_cov;
    let l11 = pc[0][0].sqrt();
    let l21 = if l11 > 0.0 { pc[0][1] / l11 } else { 0.0 };
    let l22 = (pc[1][1] - l21 * l21).max(0.0).sqrt();
    let mut ex = vec![Vec::with_capacity(runs); checkpoints.len()];
    let mut ey = vec![Vec::with_capacity(runs); checkpoints.len()];
    let mut eh = vec![Vec::with_capacity(runs); checkpoints.len()];
    let true_heading: Vec<f64> = courses(steps, origin.heading).iter().zip(steps).map(|(p, s)| p - s.beta).collect();
    for _ in 0..runs {
        let (z1, z2): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
        let (mut x, mut y) = (l11 * z1, l21 * z1 + l22 * z2);
        let e0: f64 = origin.heading_sd * Sampler::<f64>::sample(&StandardNormal, &mut rng);
        let mut psi = origin.heading + e0;
        let mut next = 0;
        for (k, (s, n)) in steps.iter().zip(noise).enumerate() {
            let v = s.v + draw(dist, n.sigma_v, &mut rng);
            psi += s.theta + draw(dist, n.sigma_theta, &mut rng);
            let (sn, cs) = (psi + s.beta + draw(dist, n.sigma_beta, &mut rng)).sin_cos();
            x += v * cs;
            y += v * sn;
            if next < checkpoints.len() && k + 1 == checkpoints[next] {
                ex[next].push(x - truth[k].0);
                ey[next].push(y - truth[k].1);
                eh[next].push(psi - true_heading[k]);
                next += 1;
            }
        }
    }
    ex.iter().zip(&ey).zip(&eh).map(|((x, y), h)| sample_stats_with_heading(x, y, h)).collect()
}

/// Exact model vs simulation at every 10th step: means within 4 standard errors, variances and
/// covariance within 5. Also asserts the bias is resolved (> 10 standard errors at the end), so
/// the test would reject a zero-mean model such as the linearized one.
fn assert_exact_matches_monte_carlo(dist: Distribution, noise: &[StepNoise], origin: Origin, runs: usize, seed: u64) {
    let steps = curvy_path(noise.len());
    let checkpoints: Vec<usize> = (1..=noise.len() / 10).map(|j| 10 * j).collect();
    let exact = run_exact(dist, origin, &steps, noise);
    let mc = monte_carlo(dist, &steps, noise, &origin, runs, seed, &checkpoints);
    for (&k, s) in checkpoints.iter().zip(&mc) {
        let m = &exact[k - 1];
        let at = |q: &str| format!("{dist:?} heading_sd {} step {k}: {q} (MC {s:?})", origin.heading_sd);
        assert_close(&at("mean_x"), m.mean_x, s.mean[0], 4.0 * s.se_mean[0]);
        assert_close(&at("mean_y"), m.mean_y, s.mean[1], 4.0 * s.se_mean[1]);
        assert_close(&at("var_x"), m.var_x, s.var[0], 5.0 * s.se_var[0]);
        assert_close(&at("var_y"), m.var_y, s.var[1], 5.0 * s.se_var[1]);
        assert_close(&at("cov_xy"), m.cov_xy.unwrap(), s.cov, 5.0 * s.se_cov);
        let h = m.heading().unwrap();
        for (i, q) in ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"].into_iter().enumerate() {
            assert_close(&at(q), h[i], s.heading[i], 5.0 * s.se_heading[i]);
        }
    }
    let last = mc.last().unwrap();
    let bias_z = (last.mean[0] / last.se_mean[0]).abs().max((last.mean[1] / last.se_mean[1]).abs());
    assert!(bias_z > 10.0, "{dist:?}: bias not resolved by the simulation ({bias_z:.1} SE)");
}

/// Heading noise large enough for a bias of several standard errors (σθ = 0.03 rad/step over
/// 100 steps: heading sd 0.3 rad at the end).
const MC_NOISE: StepNoise = StepNoise { sigma_v: 0.05, sigma_theta: 0.03, sigma_beta: 0.02 };
const MC_RUNS: usize = 30_000;

#[test]
fn exact_matches_monte_carlo_gaussian_with_per_step_sigmas() {
    // Heteroscedastic: sigma_theta alternates between 0.02 and 0.04, sigma_v and sigma_beta vary.
    let noise: Vec<StepNoise> = (0..100)
        .map(|k| StepNoise {
            sigma_v: 0.03 + 0.04 * ((k % 5) as f64 / 4.0),
            sigma_theta: if k % 2 == 0 { 0.02 } else { 0.04 },
            sigma_beta: 0.01 + 0.02 * ((k % 3) as f64 / 2.0),
        })
        .collect();
    assert_exact_matches_monte_carlo(Distribution::Gaussian, &noise, Origin::default(), MC_RUNS, 11);
}

#[test]
fn exact_matches_monte_carlo_uniform() {
    assert_exact_matches_monte_carlo(
        Distribution::Uniform,
        &constant_noise(100, MC_NOISE),
        Origin::default(),
        MC_RUNS,
        12,
    );
}

#[test]
fn exact_matches_monte_carlo_laplace() {
    assert_exact_matches_monte_carlo(
        Distribution::Laplace,
        &constant_noise(100, MC_NOISE),
        Origin::default(),
        MC_RUNS,
        13,
    );
}

#[test]
fn exact_matches_monte_carlo_with_initial_heading_sd_and_position_cov() {
    // The origin of a fix: heading sd 0.2 rad (Gaussian, as the model assumes for every family)
    // and a correlated position covariance; checked for a non-Gaussian step noise too.
    let origin = Origin { heading: 0.4, heading_sd: 0.2, position_cov: [[0.3, 0.1], [0.1, 0.2]] };
    for (dist, seed) in [(Distribution::Gaussian, 14), (Distribution::Laplace, 15)] {
        assert_exact_matches_monte_carlo(dist, &constant_noise(100, MC_NOISE), origin, MC_RUNS, seed);
    }
}

// ------------------------------------------------------------------------------------------
// 4. Measured input (docs/math.md §4): the mean-error estimate is unbiased
// ------------------------------------------------------------------------------------------

#[test]
fn measured_input_mean_estimate_is_unbiased() {
    // For each simulated run, feed the run's own noisy measurements to the exact model with
    // `input: Measured` and average its predicted mean error over runs. The average must equal
    // the true expected error (docs/math.md §2 on the true path, here from the brute force) within
    // 4 standard errors (sd of the per-run predictions / √R). At σθ = 0.1 rad/step the weights
    // (Ap − 1)/(Ap) and (Ap − 1) differ by the factor 1/(Ap) ≈ 1.7 at the end, so feeding the
    // measurements to the reference-input model must be visibly biased (> 10 standard errors).
    let dist = Distribution::Gaussian;
    let n = 100;
    let runs = 20_000;
    let steps = curvy_path(n);
    let sigma = StepNoise { sigma_v: 0.05, sigma_theta: 0.1, sigma_beta: 0.05 };
    let noise = constant_noise(n, sigma);
    let truth = brute_force_raw(dist, &steps, &noise, &Origin::default());
    let checkpoints: Vec<usize> = (1..=10).map(|j| 10 * j).collect();
    let unbiased = ExactPropagator::new(&config(dist, InputKind::Measured, Origin::default()));
    let plug_in = ExactPropagator::new(&config(dist, InputKind::Reference, Origin::default()));
    let mut rng = StdRng::seed_from_u64(21);
    // Per checkpoint: [x, y] predictions of both estimators across runs.
    let mut est = vec![[Vec::with_capacity(runs), Vec::with_capacity(runs)]; checkpoints.len()];
    let mut plug = vec![[Vec::with_capacity(runs), Vec::with_capacity(runs)]; checkpoints.len()];
    for _ in 0..runs {
        let (mut a, mut b) = (unbiased.clone(), plug_in.clone());
        let mut next = 0;
        for (k, s) in steps.iter().enumerate() {
            let measured = Step {
                v: s.v + draw(dist, sigma.sigma_v, &mut rng),
                theta: s.theta + draw(dist, sigma.sigma_theta, &mut rng),
                beta: s.beta + draw(dist, sigma.sigma_beta, &mut rng),
                dt: 0.0,
            };
            a.push(&measured, &sigma);
            b.push(&measured, &sigma);
            if k + 1 == checkpoints[next] {
                let (ma, mb) = (a.moments(), b.moments());
                est[next][0].push(ma.mean_x);
                est[next][1].push(ma.mean_y);
                plug[next][0].push(mb.mean_x);
                plug[next][1].push(mb.mean_y);
                next += 1;
            }
        }
    }
    let mean_se = |v: &[f64]| {
        let s = sample_stats(v, v);
        (s.mean[0], s.se_mean[0])
    };
    let mut plug_in_z: f64 = 0.0;
    for (j, &k) in checkpoints.iter().enumerate() {
        let want = [truth[k - 1].m.mean_x, truth[k - 1].m.mean_y];
        for axis in 0..2 {
            let (got, se) = mean_se(&est[j][axis]);
            assert_close(&format!("measured-input mean, axis {axis}, step {k}"), got, want[axis], 4.0 * se);
            let (p, se) = mean_se(&plug[j][axis]);
            plug_in_z = plug_in_z.max(((p - want[axis]) / se).abs());
        }
    }
    assert!(plug_in_z > 10.0, "the plug-in (reference-weight) estimate should be biased: {plug_in_z:.1} SE");
}

#[test]
fn measured_input_stays_finite_when_heading_information_is_lost() {
    // Regression (found by the proptest below): with input Measured the weight (Ap − 1)/(Ap)
    // divided by an A·p that had rounded to 0 — a fix with heading_sd = 10 rad ("heading
    // unknown"), or σβ ≈ 10 — giving −inf, then NaN from 0·inf (a zero-length step) or
    // inf − inf, which JSON cannot carry. Now the moments stay finite.
    let steps = [
        Step { v: 0.0, theta: 0.0, beta: 0.0, dt: 0.0 },
        Step { v: 1.0, theta: 0.1, beta: 0.0, dt: 0.0 },
        Step { v: -1.0, theta: 0.0, beta: 0.0, dt: 0.0 },
    ];
    let cases = [
        (
            Origin { heading_sd: 10.0, ..Origin::default() },
            StepNoise { sigma_v: 0.1, sigma_theta: 0.01, sigma_beta: 0.01 },
        ),
        (Origin::default(), StepNoise { sigma_v: 0.0, sigma_theta: 0.0, sigma_beta: 9.9 }),
        // Uniform noise with h = π: f(1) = sin(π)/π is exactly the singular point.
        (
            Origin::default(),
            StepNoise { sigma_v: 0.0, sigma_theta: std::f64::consts::PI / 3f64.sqrt(), sigma_beta: 0.0 },
        ),
    ];
    for dist in Distribution::ALL {
        for (origin, noise) in cases {
            let out = run(ModelKind::Exact, &config(dist, InputKind::Measured, origin), &steps, &[noise; 3]);
            for m in out {
                assert!(m.mean_x.is_finite() && m.mean_y.is_finite(), "{dist:?} {origin:?} {noise:?}: {m:?}");
            }
        }
    }
}

// ------------------------------------------------------------------------------------------
// 5. The paper's model
// ------------------------------------------------------------------------------------------

#[test]
fn paper_mean_equals_exact_mean_to_first_order_on_kitti_sigmas() {
    // Gaussian noise, reference input: A_i p_i = exp(−s_i/2) =: c_i with s_i = i σθ² + σβ².
    // Exact weight c − 1 ≈ −s/2; paper weight e^{−s} − e^{−s/2} = c(c − 1) ≈ −s/2: they agree to
    // first order and differ by exactly (c − 1)² = O(s²). Hence
    //   paper − exact = Σ v_i cos φ_i (1 − c_i)²   (checked against this identity), and
    //   |paper − exact| ≤ (1 − c_max)·Σ|v_i (c_i − 1)|  ≈ (s_max/2)·Σ|terms of the exact mean|.
    // Rounding: each mean is a sum of n terms, error ≤ n ε Σ|terms|; the difference of the two
    // is ~s/2 ≈ 1e-4 of them, so the identity holds to ~nε/1e-4 ≈ 1e-9 relative; allow 1e-7.
    let n = 3000;
    let steps = curvy_path(n);
    let noise = constant_noise(n, PAPER);
    let cfg = config(Distribution::Gaussian, InputKind::Reference, Origin::default());
    let exact = run(ModelKind::Exact, &cfg, &steps, &noise);
    let paper = run(ModelKind::Paper, &cfg, &steps, &noise);
    let phi = courses(&steps, 0.0);
    let (mut dx, mut dy, mut abs_d, mut abs_exact) = (0.0, 0.0, 0.0, 0.0);
    for k in 0..n {
        let s = (k + 1) as f64 * PAPER.sigma_theta.powi(2) + PAPER.sigma_beta.powi(2);
        let one_minus_c = -(-0.5 * s).exp_m1();
        dx += steps[k].v * phi[k].cos() * one_minus_c * one_minus_c;
        dy += steps[k].v * phi[k].sin() * one_minus_c * one_minus_c;
        abs_d += steps[k].v.abs() * one_minus_c * one_minus_c;
        abs_exact += steps[k].v.abs() * one_minus_c;
        let (e, p) = (&exact[k], &paper[k]);
        let round = 4.0 * (k + 1) as f64 * EPS * abs_exact;
        for (axis, pe, ee, d) in [("x", p.mean_x, e.mean_x, dx), ("y", p.mean_y, e.mean_y, dy)] {
            let at = format!("step {}: mean_{axis}", k + 1);
            assert_close(&format!("{at} identity"), pe - ee, d, 1e-7 * abs_d + round);
            assert!((pe - ee).abs() <= one_minus_c * abs_exact + round, "{at}: not first-order close");
        }
    }
    // On this path the final means do not cancel: the relative difference is O(s_max).
    let s_max = n as f64 * PAPER.sigma_theta.powi(2) + PAPER.sigma_beta.powi(2);
    let (e, p) = (exact[n - 1], paper[n - 1]);
    let rel = ((p.mean_x - e.mean_x).hypot(p.mean_y - e.mean_y)) / e.mean_x.hypot(e.mean_y);
    assert!(rel < 10.0 * s_max, "relative difference {rel:e} vs s_max {s_max:e}");
}

/// The paper's eq. (24) variance is a Cauchy–Schwarz bound: it must dominate the exact variance
/// (Gaussian noise, as the paper assumes) at every step, on both axes. Reusable on any
/// trajectory (real KITTI drives once a parser provides them); `noise` is the request default,
/// overridden by the trajectory's per-step sigmas. The only slack is rounding of the exact
/// variance, 1e-12 relative.
pub(crate) fn assert_bound_dominates(traj: &Trajectory, noise: &StepNoise) {
    let origin = Origin { heading: traj.initial_heading.unwrap_or(0.0), ..Origin::default() };
    let cfg = config(Distribution::Gaussian, InputKind::Reference, origin);
    let mut exact = ExactPropagator::new(&cfg);
    let mut paper = PaperPropagator::new(&cfg);
    for i in 0..traj.len() {
        let (step, sig) = (traj.step(i), traj.noise(i, noise));
        exact.push(&step, &sig);
        paper.push(&step, &sig);
        let (e, p) = (exact.moments(), paper.moments());
        assert!(p.var_x >= e.var_x * (1.0 - 1e-12), "step {}: bound var_x {} < exact {}", i + 1, p.var_x, e.var_x);
        assert!(p.var_y >= e.var_y * (1.0 - 1e-12), "step {}: bound var_y {} < exact {}", i + 1, p.var_y, e.var_y);
    }
}

fn trajectory(steps: &[Step], initial_heading: Option<f64>) -> Trajectory {
    Trajectory {
        v: steps.iter().map(|s| s.v).collect(),
        theta: steps.iter().map(|s| s.theta).collect(),
        beta: steps.iter().map(|s| s.beta).collect(),
        initial_heading,
        ..Trajectory::default()
    }
}

#[test]
fn paper_variance_bound_dominates_exact_variance_on_long_curvy_paths() {
    assert_bound_dominates(&trajectory(&curvy_path(5000), None), &PAPER);
    let mut rng = StdRng::seed_from_u64(0x5eed_0005);
    // A KITTI-like drive: 10 Hz, 0–2 m per step, gentle turns, a tenth of the paper's slip noise
    // in places (per-step sigmas) to make the sigma_v term matter.
    let steps: Vec<Step> = (0..4000)
        .map(|_| Step {
            v: rng.random_range(0.0..2.0),
            theta: rng.random_range(-0.05..0.05),
            beta: rng.random_range(-0.01..0.01),
            dt: 0.0,
        })
        .collect();
    let mut traj = trajectory(&steps, Some(1.2));
    traj.sigmas.sigma_beta = Some((0..4000).map(|k| if k % 100 < 50 { 0.005 } else { 0.0005 }).collect());
    assert_bound_dominates(&traj, &PAPER);
}

// ------------------------------------------------------------------------------------------
// 6. The linearized model
// ------------------------------------------------------------------------------------------

/// Largest relative difference of the linearized covariance from the exact one over all steps
/// (variances relative to themselves, covariance relative to sqrt(var_x var_y)).
fn linearized_rel_diff(steps: &[Step], noise: &[StepNoise]) -> f64 {
    let cfg = config(Distribution::Gaussian, InputKind::Reference, Origin::default());
    let exact = run(ModelKind::Exact, &cfg, steps, noise);
    let lin = run(ModelKind::Linearized, &cfg, steps, noise);
    exact
        .iter()
        .zip(&lin)
        .map(|(e, l)| {
            let scale = (e.var_x * e.var_y).sqrt();
            let (eh, lh) = (e.heading().unwrap(), l.heading().unwrap());
            // The cross terms relative to sqrt(var · var_heading): they cross zero.
            let cross = |i: usize, var: f64| ((lh[i] - eh[i]) / (var * eh[1]).sqrt()).abs();
            ((l.var_x - e.var_x) / e.var_x)
                .abs()
                .max(((l.var_y - e.var_y) / e.var_y).abs())
                .max(((l.cov_xy.unwrap() - e.cov_xy.unwrap()) / scale).abs())
                .max(((lh[1] - eh[1]) / eh[1]).abs())
                .max(cross(2, e.var_x))
                .max(cross(3, e.var_y))
        })
        .fold(0.0, f64::max)
}

#[test]
fn linearized_covariance_equals_exact_to_first_order_for_tiny_noise() {
    // The EKF covariance is the O(σ²) part of the exact one; the exact covariance has relative
    // corrections of order (heading variance) ~ n σθ² (e.g. H_i = ½(1 − e^{−2 s_i}) = s_i − s_i² …).
    // So scaling all sigmas by 10 should scale the relative difference by ~100 (quadratic);
    // accept anything between 50 and 200, which excludes a linear (×10) or no convergence.
    let n = 200;
    let steps = curvy_path(n);
    let scaled = |sc: f64| constant_noise(n, StepNoise { sigma_v: sc, sigma_theta: sc, sigma_beta: 2.0 * sc });
    let (small, large) = (linearized_rel_diff(&steps, &scaled(1e-4)), linearized_rel_diff(&steps, &scaled(1e-3)));
    // Sanity of the first-order claim: at σ = 1e-3 over 200 steps the difference is still small.
    assert!(large < 1e-2, "relative difference at σ = 1e-3: {large:e}");
    let ratio = large / small;
    assert!((50.0..200.0).contains(&ratio), "difference shrinks by {ratio} (small {small:e}, large {large:e})");
}

#[test]
fn linearized_overestimates_variance_at_large_heading_noise() {
    // Spec §5: once the heading sd is large, the linearization overstates the variance (exact:
    // E[cos] factors < 1 damp the far-apart correlations; the EKF keeps them at full size).
    let n = 2000;
    let steps = curvy_path(n);
    let noise = constant_noise(n, StepNoise { sigma_v: 0.01, sigma_theta: 0.05, sigma_beta: 0.005 });
    let cfg = config(Distribution::Gaussian, InputKind::Reference, Origin::default());
    let exact = run(ModelKind::Exact, &cfg, &steps, &noise);
    let lin = run(ModelKind::Linearized, &cfg, &steps, &noise);
    // Compared on the total variance var_x + var_y (the trace, rotation invariant): per axis the
    // EKF can fall below on one axis, because it keeps the error ellipse elongated across the
    // last course while the exact distribution smears towards isotropy as the heading diffuses
    // (here at step 2000 the EKF has var_x 2.30e4 < exact 2.43e4 but var_y 5.67e4 ≫ 2.48e4).
    for k in (99..n).step_by(100) {
        let (e, l) = (&exact[k], &lin[k]);
        assert!(
            l.var_x + l.var_y > e.var_x + e.var_y,
            "step {}: trace {} <= exact {}",
            k + 1,
            l.var_x + l.var_y,
            e.var_x + e.var_y
        );
    }
}

// ------------------------------------------------------------------------------------------
// 7. Reset at a fix
// ------------------------------------------------------------------------------------------

#[test]
fn reset_equals_fresh_model_with_that_origin_bit_for_bit() {
    let mut rng = StdRng::seed_from_u64(0x5eed_0007);
    let before = random_path(&mut rng, 37);
    let after = random_path(&mut rng, 80);
    let noise = random_noise(&mut rng, 117, (0.0, 0.1), (0.0, 0.1), (0.0, 0.05));
    let origin = Origin { heading: -0.8, heading_sd: 0.15, position_cov: [[0.4, -0.1], [-0.1, 0.25]] };
    for kind in ModelKind::ALL {
        for dist in Distribution::ALL {
            for input in [InputKind::Reference, InputKind::Measured] {
                let mut used = Propagator::new(kind, &config(dist, input, Origin::default()));
                for (s, n) in before.iter().zip(&noise) {
                    used.push(s, n);
                }
                used.reset(&origin);
                let mut fresh = Propagator::new(kind, &config(dist, input, origin));
                assert_eq!(used.moments(), fresh.moments(), "{kind:?} {dist:?} right after reset");
                for (k, (s, n)) in after.iter().zip(&noise[37..]).enumerate() {
                    used.push(s, n);
                    fresh.push(s, n);
                    assert_eq!(used.moments(), fresh.moments(), "{kind:?} {dist:?} {input:?} step {k} after reset");
                }
            }
        }
    }
}

// ------------------------------------------------------------------------------------------
// 8. Ellipse
// ------------------------------------------------------------------------------------------

#[test]
fn ellipse_semi_axes_are_scaled_eigenvalues_of_random_spd_matrices() {
    // semi_axis² / χ²₂(0.95) must be the eigenvalues of Σ. Eigenvalues of a symmetric matrix are
    // perfectly conditioned (perturbation ≤ ‖ΔΣ‖), so both methods agree to a few ε·λ_max;
    // allow 1e-12·λ_max. The major-axis direction is conditioned by the gap: its angle error is
    // ≲ ε λ_max / (λ_max − λ_min), checked only when the gap is not tiny.
    let mut rng = StdRng::seed_from_u64(0x5eed_0008);
    let k = chi2_2dof_quantile(0.95);
    for _ in 0..2000 {
        let scale = 10f64.powf(rng.random_range(-6.0..6.0));
        let l =
            Matrix2::new(rng.random_range(-1.0..1.0), 0.0, rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        let sigma = (l * l.transpose()) * scale;
        let e = Ellipse::from_covariance(sigma[(0, 0)], sigma[(1, 1)], sigma[(0, 1)], 0.95);
        let eig = SymmetricEigen::new(sigma);
        let (imax, imin) = if eig.eigenvalues[0] >= eig.eigenvalues[1] { (0, 1) } else { (1, 0) };
        let (lmax, lmin) = (eig.eigenvalues[imax], eig.eigenvalues[imin]);
        assert_close("major", e.semi_major * e.semi_major / k, lmax, 1e-12 * lmax);
        assert_close("minor", e.semi_minor * e.semi_minor / k, lmin.max(0.0), 1e-12 * lmax);
        if lmax - lmin > 1e-6 * lmax {
            let u = eig.eigenvectors.column(imax);
            let (so, co) = e.orientation.sin_cos();
            let cross = (u[0] * so - u[1] * co).abs();
            assert!(cross <= 1e-12 * lmax / (lmax - lmin) + 1e-14, "orientation off by {cross:e}");
        }
    }
}

// ------------------------------------------------------------------------------------------
// 9. Robustness on arbitrary inputs
// ------------------------------------------------------------------------------------------

fn sigma_strategy() -> impl Strategy<Value = f64> {
    // Zero and the uniform's first zero of f(1) (h = π: sd = π/√3) are the interesting points.
    prop_oneof![Just(0.0), Just(std::f64::consts::PI / 3f64.sqrt()), 0.0..10.0, 0.0..0.1]
}

fn step_strategy() -> impl Strategy<Value = (Step, StepNoise)> {
    (-1e3..1e3, -10.0..10.0, -10.0..10.0, sigma_strategy(), sigma_strategy(), sigma_strategy()).prop_map(
        |(v, theta, beta, sigma_v, sigma_theta, sigma_beta)| {
            (Step { v, theta, beta, dt: 0.0 }, StepNoise { sigma_v, sigma_theta, sigma_beta })
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// Every model, family and input kind gives finite moments and a covariance that is positive
    /// semi-definite up to rounding. The floor: each variance is a sum of O(n²) terms bounded by
    /// |v_i v_k| (+ σ_v², + the origin's), so its rounding error is ≤ ~n²ε·scale with
    /// scale = (Σ|v_i|)² + Σσ_v,i² + tr(Σ₀), ≈ 1e-12·scale for n ≤ 60; −1e-9·scale leaves a
    /// factor 1000 and anything below it is a real negative variance.
    #[test]
    fn models_give_finite_psd_moments_on_arbitrary_inputs(
        path in prop::collection::vec(step_strategy(), 1..60),
        dist in prop_oneof![Just(Distribution::Gaussian), Just(Distribution::Uniform), Just(Distribution::Laplace)],
        measured in any::<bool>(),
        heading in -10.0..10.0f64,
        heading_sd in sigma_strategy(),
        chol in (0.0..10.0f64, -10.0..10.0f64, 0.0..10.0f64),
    ) {
        let position_cov = [[chol.0 * chol.0, chol.0 * chol.1], [chol.0 * chol.1, chol.1 * chol.1 + chol.2 * chol.2]];
        let origin = Origin { heading, heading_sd, position_cov };
        let input = if measured { InputKind::Measured } else { InputKind::Reference };
        for kind in ModelKind::ALL {
            let mut model = Propagator::new(kind, &config(dist, input, origin));
            let (mut abs_v, mut sv2) = (0.0, 0.0);
            for (k, (s, n)) in path.iter().enumerate() {
                model.push(s, n);
                abs_v += s.v.abs();
                sv2 += n.sigma_v * n.sigma_v;
                let m = model.moments();
                let scale = abs_v * abs_v + sv2 + position_cov[0][0] + position_cov[1][1];
                let floor = -1e-9 * scale;
                let cov = m.cov_xy.unwrap_or(0.0);
                prop_assert!(
                    m.mean_x.is_finite() && m.mean_y.is_finite() && m.var_x.is_finite() && m.var_y.is_finite() && cov.is_finite(),
                    "{:?} {:?} {:?} step {}: non-finite {:?}", kind, dist, input, k + 1, m
                );
                prop_assert!(m.var_x >= floor && m.var_y >= floor, "{:?} {:?} step {}: negative variance {:?} (scale {})", kind, dist, k + 1, m, scale);
                prop_assert!(m.var_x * m.var_y - cov * cov >= -1e-9 * scale * scale, "{:?} {:?} step {}: not PSD {:?}", kind, dist, k + 1, m);
            }
        }
    }
}

/// The paper's eq. (24) bound on the shipped real KITTI drives (and on every drive of the shared
/// data set when it is there), with the paper's Table 2 sigmas.
#[test]
fn paper_bound_dominates_exact_variance_on_real_kitti_drives() {
    let root = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let shipped = root.join("tests/data/kitti-oxts");
    let mut checked = 0;
    for drive in ["2011_09_26_drive_0001_sync", "2011_09_26_drive_0093_sync", "2011_09_30_drive_0033_sync"] {
        let read = |s: &str| std::fs::read_to_string(shipped.join(format!("{drive}.{s}.txt"))).unwrap();
        let traj = crate::formats::kitti_oxts::parse(&read("oxts"), &read("timestamps")).unwrap();
        assert_bound_dominates(&traj, &PAPER);
        checked += 1;
    }
    let shared = root.join("../shared/data/kitti-oxts");
    if let Ok(entries) = std::fs::read_dir(&shared) {
        for entry in entries.flatten() {
            if let Ok(traj) = crate::formats::kitti_oxts::read_drive_dir(&entry.path()) {
                assert_bound_dominates(&traj, &PAPER);
                checked += 1;
            }
        }
    } else {
        eprintln!("note: {} absent; checked the {checked} shipped drives only", shared.display());
    }
    assert!(checked >= 3);
}

fn moments_at(i: f64, cov: Option<f64>) -> Moments {
    Moments { mean_x: i, mean_y: -i, var_x: 2.0 * i, var_y: 3.0 * i, cov_xy: cov, ..Default::default() }
}

#[test]
fn a_series_is_its_steps_column_by_column_with_cov_xy_when_they_have_it() {
    let s: MomentsSeries = [1.0, 2.0].map(|i| moments_at(i, Some(0.5 * i))).into_iter().collect();
    let want = [[1.0, 2.0], [-1.0, -2.0], [2.0, 4.0], [3.0, 6.0], [0.5, 1.0]];
    assert_eq!([s.mean_x, s.mean_y, s.var_x, s.var_y, s.cov_xy.unwrap()].map(|c| c.to_vec()), want.map(Vec::from));
    let paper: MomentsSeries = [moments_at(1.0, None)].into_iter().collect();
    assert_eq!(serde_json::to_value(paper).unwrap()["cov_xy"], serde_json::Value::Null);
    let m = moments_at(1.5, Some(-0.25));
    assert_eq!((m.to_array(), Moments::from_array(m.to_array(), true)), ([1.5, -1.5, 3.0, 4.5, -0.25], m));
    assert_eq!(Moments::from_array(moments_at(1.5, None).to_array(), false), moments_at(1.5, None));
}
