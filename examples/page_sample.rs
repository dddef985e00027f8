//! The web page's default sample (`static/samples/synthetic-route.json`): a `POST /v1/predictions`
//! request on a synthetic 10 Hz route with the paper's Table 2 noise per step (σv 0.01 m,
//! σθ 0.0005 rad, σβ 0.005 rad), all three models, every 10th step reported. The route is the
//! true path of `honesty::synthetic::sampled_drive` (noise-free steps), from a fixed seed, so
//! the file is reproducible and free of any data set's licence.
//!
//! `cargo run --example page_sample > static/samples/synthetic-route.json`
use driftcast::honesty::synthetic::sampled_drive;
use driftcast::predict::NoiseSpec;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::json;

const SEED: u64 = 2022;
const SECONDS: f64 = 100.0;
const RATE_HZ: f64 = 10.0;

/// Six decimals (µm, µrad) keep the file small; the rounded values *are* the route.
fn rounded(values: &[f64]) -> Vec<f64> {
    values.iter().map(|v| (v * 1e6).round() / 1e6).collect()
}

fn main() {
    let noiseless = NoiseSpec { sigma_v: 0.0, sigma_theta: 0.0, sigma_beta: 0.0, ..Default::default() };
    let drive = sampled_drive(&mut StdRng::seed_from_u64(SEED), "synthetic route", SECONDS, &noiseless, 0.0);
    let t = &drive.trajectory;
    let heading = t.reference.as_ref().and_then(|r| r.heading.as_ref()).map_or(0.0, |h| h[0]);
    let request = json!({
        "trajectory": { "v": rounded(&t.v), "theta": rounded(&t.theta), "beta": rounded(&t.beta), "rate_hz": RATE_HZ },
        "noise": { "sigma_v": 0.01, "sigma_theta": 0.0005, "sigma_beta": 0.005 },
        "models": ["exact", "paper", "linearized"],
        "initial_heading": (heading * 1e6).round() / 1e6,
        "every": 10
    });
    println!("{}", serde_json::to_string(&request).expect("a JSON value serialises"));
}
