//! Attacks of issue 12 against a running driftcast, with `/healthz` latency and a valid
//! prediction measured alongside: prints p50/p99/max of `/healthz`, the 5xx count of the valid
//! requests, and (with `ATTACK_PID`) the server's peak RSS.
//!
//! ```text
//! DRIFTCAST_DATA_DIR=$(mktemp -d) DRIFTCAST_ADDR=127.0.0.1:18182 target/release/driftcast &
//! ATTACK_URL=http://127.0.0.1:18182 ATTACK_PID=$! ATTACK=slowloris cargo run --release --example attack
//! ```
//!
//! `ATTACK`: `slowloris` (partial request heads, `ATTACK_N` sockets, default 2000), `forecast`
//! (stream batches of 3,000 distinct steps with an alert that never fires, `ATTACK_N`
//! connections, default 4), `forecast-steps` (single `step` messages of distinct steps with an
//! alert that never fires, each sent when the last was answered, `ATTACK_N` connections,
//! default 4, at most `ATTACK_RATE` a second each if set: issue 28's finding 7), `methods` (random 1,000-character methods, `ATTACK_N` requests),
//! `predictions` (`ATTACK_N` concurrent predictions of `ATTACK_STEPS` steps, defaults 4 and
//! 5,000,000). `ATTACK_SECS` (20) bounds the run.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::SinkExt;
use serde_json::json;
use tokio::io::AsyncWriteExt;

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:")).map(str::to_owned))
        .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

#[tokio::main]
async fn main() {
    let base: String = env("ATTACK_URL", "http://127.0.0.1:18182".to_owned());
    let addr = base.trim_start_matches("http://").to_owned();
    let kind: String = env("ATTACK", "slowloris".to_owned());
    let secs: u64 = env("ATTACK_SECS", 20);
    let pid: u32 = env("ATTACK_PID", 0);
    let until = Instant::now() + Duration::from_secs(secs);
    let peak = Arc::new(AtomicU64::new(0));
    if pid > 0 {
        let peak = peak.clone();
        tokio::spawn(async move {
            loop {
                peak.fetch_max(rss_kib(pid), Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        });
    }
    match kind.as_str() {
        "slowloris" => {
            let n: usize = env("ATTACK_N", 2000);
            let addr = addr.clone();
            tokio::spawn(async move {
                let mut held = Vec::new();
                while Instant::now() < until {
                    for _ in 0..n.saturating_sub(held.len()) {
                        if let Ok(mut s) = tokio::net::TcpStream::connect(&addr).await {
                            let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n").await;
                            held.push(s);
                        }
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    held.retain(|s| s.peer_addr().is_ok());
                }
            });
        }
        "forecast" => {
            for i in 0..env::<usize>("ATTACK_N", 4) {
                let url = format!("ws://{addr}/v1/stream");
                tokio::spawn(async move {
                    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(url).await else { return };
                    let start = json!({"type": "start", "vehicle_id": format!("attack-{i}"), "report_every": 1,
                        "alert": {"radius_m": 1.0e6}});
                    let _ = ws.send(tokio_tungstenite::tungstenite::Message::text(start.to_string())).await;
                    let mut seq = 1u64;
                    while Instant::now() < until {
                        let theta: Vec<f64> = (0..3000).map(|k| 1e-4 * k as f64).collect();
                        let m = json!({"type": "steps", "first_seq": seq, "v": vec![1.0; 3000], "theta": theta});
                        if ws.send(tokio_tungstenite::tungstenite::Message::text(m.to_string())).await.is_err() {
                            return;
                        }
                        seq += 3000;
                        // Drain replies without parsing.
                        let _ = tokio::time::timeout(Duration::from_millis(50), futures_util::StreamExt::next(&mut ws))
                            .await;
                    }
                });
            }
        }
        "forecast-steps" => {
            let rate: f64 = env("ATTACK_RATE", 0.0);
            for i in 0..env::<usize>("ATTACK_N", 4) {
                let url = format!("ws://{addr}/v1/stream");
                tokio::spawn(async move {
                    use tokio_tungstenite::tungstenite::Message;
                    let period = (rate > 0.0).then(|| Duration::from_secs_f64(1.0 / rate));
                    let mut next = Instant::now();
                    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(url).await else { return };
                    let start = json!({"type": "start", "vehicle_id": format!("attack-steps-{i}"),
                        "alert": {"radius_m": 1.0e6}});
                    let _ = ws.send(Message::text(start.to_string())).await;
                    let _ = futures_util::StreamExt::next(&mut ws).await; // started
                    let (mut seq, mut sent) = (1u64, 0u64);
                    while Instant::now() < until {
                        let m = json!({"type": "step", "seq": seq, "v": 1.0 + 1e-6 * seq as f64,
                            "theta": 1e-4 * (seq % 1000) as f64});
                        if ws.send(Message::text(m.to_string())).await.is_err() {
                            return;
                        }
                        seq += 1;
                        sent += 1;
                        // The moments reply (alerts never come: the radius is never reached).
                        if futures_util::StreamExt::next(&mut ws).await.is_none() {
                            return;
                        }
                        if let Some(p) = period {
                            next += p;
                            tokio::time::sleep_until(next.into()).await;
                        }
                    }
                    println!("forecast-steps socket {i}: {sent} steps answered");
                });
            }
        }
        "methods" => {
            let client = reqwest::Client::new();
            let base = base.clone();
            tokio::spawn(async move {
                let mut i = 0u64;
                while Instant::now() < until {
                    let name = format!("M{i}{}", "X".repeat(1000));
                    if let Ok(m) = reqwest::Method::from_bytes(name.as_bytes()) {
                        let _ = client.request(m, format!("{base}/v1/predictions")).send().await;
                    }
                    i += 1;
                }
            });
        }
        "predictions" => {
            let steps: usize = env("ATTACK_STEPS", 5_000_000);
            let body = Arc::new(
                json!({"trajectory": {"v": vec![1.0; steps], "theta": vec![0.001; steps]}}).to_string().into_bytes(),
            );
            for _ in 0..env::<usize>("ATTACK_N", 4) {
                let (body, base) = (body.clone(), base.clone());
                tokio::spawn(async move {
                    let client = reqwest::Client::new();
                    let r = client
                        .post(format!("{base}/v1/predictions"))
                        .header("content-type", "application/json")
                        .header("accept-encoding", "gzip")
                        .body(body.to_vec())
                        .send()
                        .await;
                    match r {
                        Ok(r) => {
                            let status = r.status();
                            let len = r.bytes().await.map(|b| b.len()).unwrap_or(0);
                            println!("heavy prediction: {status}, {len} bytes");
                        }
                        Err(e) => println!("heavy prediction failed: {e}"),
                    }
                });
            }
        }
        other => panic!("unknown ATTACK {other}"),
    }
    // Alongside: /healthz every 20 ms and a small valid prediction every 200 ms.
    let client = reqwest::Client::builder().pool_max_idle_per_host(0).build().unwrap();
    let mut hist = hdrhistogram::Histogram::<u64>::new(3).unwrap();
    let (mut fivexx, mut busy, mut valid, mut failed) = (0u64, 0u64, 0u64, 0u64);
    let small = json!({"trajectory": {"v": [1.0, 1.0], "theta": [0.0, 0.1]}});
    let mut next_valid = Instant::now();
    while Instant::now() < until {
        let t0 = Instant::now();
        match client.get(format!("{base}/healthz")).timeout(Duration::from_secs(30)).send().await {
            Ok(r) if r.status().is_success() => {
                hist.record(t0.elapsed().as_micros() as u64).ok();
            }
            _ => failed += 1,
        }
        if Instant::now() >= next_valid {
            next_valid += Duration::from_millis(200);
            valid += 1;
            match client.post(format!("{base}/v1/predictions")).json(&small).send().await {
                Ok(r) if r.status() == 503 => busy += 1,
                Ok(r) if r.status().is_server_error() => fivexx += 1,
                Ok(_) => {}
                Err(_) => fivexx += 1,
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    println!(
        "attack={kind} healthz: n={} p50={:.1} ms p99={:.1} ms max={:.1} ms failed={failed}; valid predictions: {valid}, 503 (budget) {busy}, other 5xx/errors: {fivexx}; peak RSS {} MiB",
        hist.len(),
        hist.value_at_quantile(0.5) as f64 / 1000.0,
        hist.value_at_quantile(0.99) as f64 / 1000.0,
        hist.max() as f64 / 1000.0,
        peak.load(Ordering::Relaxed) / 1024
    );
}
