//! End-to-end benchmark of `POST /v1/predictions` on a million-step trajectory, JSON parsing
//! and serialisation included, against the real server in this process on a loopback port.
//!
//! `cargo run --release --example predict_bench [-- STEPS]`

use std::time::Instant;

use driftcast::config::ServeConfig;

fn body(n: usize, models: &[&str], every: usize) -> Vec<u8> {
    let v: Vec<f64> = (0..n).map(|i| 0.8 + 0.2 * (i as f64 * 1e-3).sin()).collect();
    let theta: Vec<f64> = (0..n).map(|i| 0.01 * (i as f64 * 7e-4).cos()).collect();
    let beta: Vec<f64> = (0..n).map(|i| 0.003 * (i as f64 * 0.01).sin()).collect();
    serde_json::to_vec(&serde_json::json!({
        "trajectory": {"v": v, "theta": theta, "beta": beta},
        "models": models,
        "every": every,
    }))
    .unwrap()
}

#[tokio::main]
async fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(1_000_000);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let mut config = ServeConfig::defaults();
    config.data_dir = std::env::temp_dir().join("driftcast-predict-bench");
    tokio::spawn(driftcast::server::run(listener, config, std::future::pending()));
    let client = reqwest::Client::new();
    let url = format!("http://{addr}/v1/predictions");

    for (label, models, every) in [
        ("all three models, every 1000", &["exact", "paper", "linearized"][..], 1000),
        ("exact only, every 1", &["exact"][..], 1),
    ] {
        let payload = body(n, models, every);
        let mut best = f64::INFINITY;
        let mut size = 0;
        for _ in 0..3 {
            let start = Instant::now();
            let res = client
                .post(&url)
                .header("content-type", "application/json")
                .body(payload.clone())
                .send()
                .await
                .unwrap();
            assert_eq!(res.status(), 200);
            let bytes = res.bytes().await.unwrap();
            best = best.min(start.elapsed().as_secs_f64());
            size = bytes.len();
        }
        println!(
            "{n} steps, {label}: request {:.1} MB, best of 3 {:.3} s, response {:.1} MB",
            payload.len() as f64 / 1e6,
            best,
            size as f64 / 1e6
        );
    }
}
