//! Soak: steady prediction and job traffic (plus WebSocket job watchers, and a hook for stream
//! sessions once `/v1/stream` lands) against a driftcast server for a fixed time, with the
//! server's RSS sampled throughout. Fails (exit 1) on any error or unbounded memory growth.
//!
//! Against a separately started server (so RSS is the server's alone):
//!
//! ```text
//! DRIFTCAST_DATA_DIR=$(mktemp -d) DRIFTCAST_ADDR=127.0.0.1:18181 target/release/driftcast &
//! SOAK_URL=http://127.0.0.1:18181 SOAK_PID=$! cargo run --release --example soak
//! ```
//!
//! Without `SOAK_URL` it starts the server in this process (RSS then includes the clients).
//! Knobs: `SOAK_SECS` (60), `SOAK_PREDICTORS` (4), `SOAK_JOBBERS` (2), `SOAK_STREAMS` (0).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::{json, Value};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[derive(Default)]
struct Counts {
    predictions: AtomicU64,
    jobs: AtomicU64,
    ws_messages: AtomicU64,
    stream_sessions: AtomicU64,
    busy: AtomicU64,
    errors: AtomicU64,
}

fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:")).map(str::to_owned))
        .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

fn error(counts: &Counts, what: impl std::fmt::Display) {
    if counts.errors.fetch_add(1, Ordering::Relaxed) < 10 {
        eprintln!("error: {what}");
    }
}

async fn predictor(client: reqwest::Client, base: String, body: Arc<Vec<u8>>, until: Instant, counts: Arc<Counts>) {
    while Instant::now() < until {
        let res = client
            .post(format!("{base}/v1/predictions"))
            .header("content-type", "application/json")
            .body(body.as_ref().clone())
            .send()
            .await;
        match res {
            Ok(r) if r.status() == 200 => match r.bytes().await {
                Ok(_) => counts.predictions.fetch_add(1, Ordering::Relaxed),
                Err(e) => {
                    error(&counts, format!("prediction body: {e}"));
                    0
                }
            },
            Ok(r) => {
                error(&counts, format!("prediction: {}", r.status()));
                0
            }
            Err(e) => {
                error(&counts, format!("prediction: {e}"));
                0
            }
        };
    }
}

/// Submit a small job, watch it to the end on its events socket, repeat.
async fn jobber(client: reqwest::Client, base: String, seed: u64, until: Instant, counts: Arc<Counts>) {
    let mut seed = seed;
    while Instant::now() < until {
        seed += 1000;
        let body = json!({"trajectory": {"v": vec![1.0; 300], "theta": vec![0.01; 300]}, "runs": 20_000, "seed": seed});
        let res = match client.post(format!("{base}/v1/jobs")).json(&body).send().await {
            Ok(r) => r,
            Err(e) => {
                error(&counts, format!("job submit: {e}"));
                continue;
            }
        };
        if res.status() == 429 {
            counts.busy.fetch_add(1, Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(500)).await;
            continue;
        }
        if res.status() != 202 {
            error(&counts, format!("job submit: {}", res.status()));
            continue;
        }
        let job: Value = res.json().await.unwrap_or_default();
        let ws_url = format!("{}{}", base.replace("http://", "ws://"), job["links"]["events"].as_str().unwrap_or(""));
        let Ok((mut ws, _)) = tokio_tungstenite::connect_async(&ws_url).await else {
            error(&counts, "job socket: no upgrade");
            continue;
        };
        let mut last = Value::Null;
        while let Some(Ok(msg)) = ws.next().await {
            if let Ok(text) = msg.to_text() {
                if let Ok(v) = serde_json::from_str::<Value>(text) {
                    counts.ws_messages.fetch_add(1, Ordering::Relaxed);
                    last = v;
                }
            }
        }
        if last["type"] == "succeeded" {
            counts.jobs.fetch_add(1, Ordering::Relaxed);
        } else {
            error(&counts, format!("job ended as {last}"));
        }
    }
}

/// HOOK for the stream endpoint (lands on another branch): one vehicle's session — connect to
/// `/v1/stream`, send steps at a steady rate until `until`, read the moments, close with 1000.
/// Until then it only counts itself; `SOAK_STREAMS` sessions are started.
async fn stream_session(_base: String, _vehicle: usize, until: Instant, counts: Arc<Counts>) {
    counts.stream_sessions.fetch_add(1, Ordering::Relaxed);
    tokio::time::sleep_until(until.into()).await;
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let secs: u64 = env("SOAK_SECS", 60);
    let predictors: usize = env("SOAK_PREDICTORS", 4);
    let jobbers: usize = env("SOAK_JOBBERS", 2);
    let streams: usize = env("SOAK_STREAMS", 0);
    let (base, pid) = match std::env::var("SOAK_URL") {
        Ok(url) => (url.trim_end_matches('/').to_owned(), env("SOAK_PID", std::process::id())),
        Err(_) => {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            let addr = listener.local_addr().unwrap();
            let mut config = driftcast::config::ServeConfig::defaults();
            config.data_dir = std::env::temp_dir().join(format!("driftcast-soak-{}", std::process::id()));
            tokio::spawn(driftcast::server::run(listener, config, std::future::pending()));
            (format!("http://{addr}"), std::process::id())
        }
    };
    let body = Arc::new(
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/requests/kitti-2011_09_26_drive_0001.json"))
            .unwrap(),
    );
    let client = reqwest::Client::new();
    for _ in 0..100 {
        if client.get(format!("{base}/healthz")).send().await.is_ok() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let counts = Arc::new(Counts::default());
    let started = Instant::now();
    let until = started + Duration::from_secs(secs);
    let mut tasks = Vec::new();
    for _ in 0..predictors {
        tasks.push(tokio::spawn(predictor(client.clone(), base.clone(), body.clone(), until, counts.clone())));
    }
    for i in 0..jobbers {
        tasks.push(tokio::spawn(jobber(client.clone(), base.clone(), i as u64, until, counts.clone())));
    }
    for v in 0..streams {
        tasks.push(tokio::spawn(stream_session(base.clone(), v, until, counts.clone())));
    }
    let mut samples = Vec::new();
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_secs(5)).await;
        let rss = rss_kib(pid);
        samples.push(rss);
        println!(
            "t={:>3}s rss={:>7} KiB predictions={} jobs={} ws_messages={} errors={}",
            started.elapsed().as_secs(),
            rss,
            counts.predictions.load(Ordering::Relaxed),
            counts.jobs.load(Ordering::Relaxed),
            counts.ws_messages.load(Ordering::Relaxed),
            counts.errors.load(Ordering::Relaxed)
        );
    }
    for t in tasks {
        let _ = tokio::time::timeout(Duration::from_secs(60), t).await;
    }
    let metrics = client.get(format!("{base}/metrics")).send().await.ok();
    let metrics_ok = match metrics {
        Some(r) => r.text().await.unwrap_or_default().contains("driftcast_http_requests_total"),
        None => false,
    };
    let errors = counts.errors.load(Ordering::Relaxed);
    // Bounded: after the first third (warm-up: allocator arenas, caches), RSS grows < 50 %.
    let warm = samples.get(samples.len() / 3).copied().unwrap_or(0);
    let peak = samples.iter().copied().max().unwrap_or(0);
    let last = samples.last().copied().unwrap_or(0);
    let bounded = warm == 0 || (peak as f64) < warm as f64 * 1.5 + 32_768.0;
    println!(
        "soak {secs}s: {} predictions ({:.1}/s), {} jobs, {} ws messages, {} stream sessions, {} queue-full, {errors} errors; \
         rss warm {warm} KiB, peak {peak} KiB, last {last} KiB; metrics {}",
        counts.predictions.load(Ordering::Relaxed),
        counts.predictions.load(Ordering::Relaxed) as f64 / secs as f64,
        counts.jobs.load(Ordering::Relaxed),
        counts.ws_messages.load(Ordering::Relaxed),
        counts.stream_sessions.load(Ordering::Relaxed),
        counts.busy.load(Ordering::Relaxed),
        if metrics_ok { "ok" } else { "MISSING" },
    );
    if errors == 0 && bounded && metrics_ok {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    }
}
