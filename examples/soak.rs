//! Soak (issues 12 and 28): steady predictions, bag predictions, calibrations, jobs watched on
//! their sockets, stream sessions that disconnect and resume, and the hostile requests of issues
//! 12 and 28 at a bounded rate (crafted bags on every bag route, calibrations over the work cap
//! and ones dropped by their client, a stream socket whose alert never fires, idle keep-alive
//! connections from another address), against a driftcast server for a fixed time, with the server's RSS sampled and `/healthz` probed
//! throughout. Fails (exit 1) on any error, a lost or duplicated stream step, a job that does
//! not succeed, a `/healthz` p99 of 100 ms or more, or RSS still growing after warm-up.
//!
//! Against a separately started server (so RSS is the server's alone):
//!
//! ```text
//! DRIFTCAST_DATA_DIR=$(mktemp -d) DRIFTCAST_ADDR=127.0.0.1:18181 target/release/driftcast &
//! SOAK_URL=http://127.0.0.1:18181 SOAK_PID=$! cargo run --release --example soak
//! ```
//!
//! Without `SOAK_URL` it starts the server in this process (RSS then includes the clients).
//! Knobs: `SOAK_SECS` (60), `SOAK_PREDICTORS` (4), `SOAK_JOBBERS` (2), `SOAK_STREAMS` (20
//! vehicles at 10 Hz), `SOAK_BAGGERS` (1), `SOAK_CALIBRATORS` (1), `SOAK_ATTACK` (1; 0 turns the
//! attacks off).

#[path = "../core/tests/support/crafted.rs"]
mod crafted;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[derive(Default)]
struct Counts {
    predictions: AtomicU64,
    bag_predictions: AtomicU64,
    calibrations: AtomicU64,
    jobs: AtomicU64,
    ws_messages: AtomicU64,
    stream_sessions: AtomicU64,
    stream_steps: AtomicU64,
    stream_resumes: AtomicU64,
    stream_lost: AtomicU64,
    stream_duplicated: AtomicU64,
    attacks: AtomicU64,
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

/// A 200 whose whole body arrived, or what happened instead.
async fn succeeded(res: reqwest::Result<reqwest::Response>) -> Result<(), String> {
    let r = res.map_err(|e| e.to_string())?;
    let status = r.status();
    let body = r.bytes().await.map_err(|e| e.to_string())?;
    if status == 200 {
        Ok(())
    } else {
        Err(format!("{status}: {}", String::from_utf8_lossy(&body[..body.len().min(200)])))
    }
}

/// A bag prediction (the shipped KITTI bag) every second; each must succeed.
async fn bagger(client: reqwest::Client, base: String, until: Instant, counts: Arc<Counts>) {
    let bag = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/kitti-0001.mcap")).unwrap();
    while Instant::now() < until {
        let res = client
            .post(format!("{base}/v1/predictions?odometry_topic=/odom"))
            .header("content-type", "application/octet-stream")
            .body(bag.clone())
            .send()
            .await;
        match succeeded(res).await {
            Ok(()) => {
                counts.bag_predictions.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => error(&counts, format!("bag prediction: {e}")),
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}

/// The longest shipped KITTI drive as a calibration's trajectory.
fn long_drive() -> Value {
    let read = |suffix: &str| {
        std::fs::read_to_string(format!(
            "{}/tests/data/kitti-oxts/2011_09_30_drive_0033_sync.{suffix}.txt",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap()
    };
    json!({"format": "kitti_oxts", "data": read("oxts"), "timestamps": read("timestamps")})
}

/// A calibration of the long drive with its default windows, one after another; each must succeed.
async fn calibrator(client: reqwest::Client, base: String, until: Instant, counts: Arc<Counts>) {
    let body = json!({"trajectories": [long_drive()]});
    while Instant::now() < until {
        match succeeded(client.post(format!("{base}/v1/calibrations")).json(&body).send().await).await {
            Ok(()) => {
                counts.calibrations.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => error(&counts, format!("calibration: {e}")),
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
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

/// One vehicle's session on `/v1/stream`: a step every 100 ms (10 Hz), a reply awaited for
/// each, and every 20 s a disconnect and a reconnect that resumes the session. Each reply must
/// carry the next seq (a gap is a lost step, a repeat a duplicate), and on resume the server's
/// `started.seq` must be the last seq it acknowledged.
async fn stream_session(base: String, vehicle: usize, until: Instant, counts: Arc<Counts>) {
    use tokio_tungstenite::tungstenite::Message;
    let url = format!("{}/v1/stream", base.replace("http://", "ws://"));
    let vehicle_id = format!("soak-{vehicle}");
    // The last seq the server acknowledged, and the last one sent: a step sent but not yet
    // acknowledged when the connection closed may or may not have been applied, and the
    // server's `started.seq` on resume says which (the logger resends from `seq + 1`).
    let (mut acked, mut sent) = (0u64, 0u64);
    let mut first = true;
    while Instant::now() < until {
        let Ok((mut ws, _)) = tokio_tungstenite::connect_async(&url).await else {
            error(&counts, "stream: no upgrade");
            tokio::time::sleep(Duration::from_millis(500)).await;
            continue;
        };
        let start = json!({"type": "start", "vehicle_id": vehicle_id, "report_every": 1});
        if ws.send(Message::text(start.to_string())).await.is_err() {
            continue;
        }
        let started = match ws.next().await {
            Some(Ok(Message::Text(t))) => serde_json::from_str::<Value>(&t).unwrap_or_default(),
            _ => continue,
        };
        let resumed_at = started["seq"].as_u64().unwrap_or(u64::MAX);
        let consistent = (acked..=sent).contains(&resumed_at);
        if started["type"] != "started" || !consistent || (!first && started["resumed"] != true) {
            counts.stream_lost.fetch_add(1, Ordering::Relaxed);
            error(&counts, format!("stream {vehicle_id}: acknowledged {acked}, resumed as {started}"));
            return;
        }
        if !first {
            counts.stream_resumes.fetch_add(1, Ordering::Relaxed);
            counts.stream_steps.fetch_add(resumed_at - acked, Ordering::Relaxed);
        }
        acked = resumed_at;
        first = false;
        let leg_end = (Instant::now() + Duration::from_secs(20)).min(until);
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        while Instant::now() < leg_end {
            tick.tick().await;
            let seq = acked + 1;
            let step = json!({"type": "step", "seq": seq, "v": 1.0, "theta": 0.001 * (seq % 7) as f64});
            if ws.send(Message::text(step.to_string())).await.is_err() {
                break;
            }
            sent = seq;
            let reply = loop {
                match tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
                    Ok(Some(Ok(Message::Text(t)))) => {
                        break Some(serde_json::from_str::<Value>(&t).unwrap_or_default())
                    }
                    // Keep-alive pings (answered by the library) and pongs are not replies.
                    Ok(Some(Ok(Message::Ping(_) | Message::Pong(_)))) => continue,
                    other => {
                        error(&counts, format!("stream {vehicle_id}: no reply to seq {seq}: {other:?}"));
                        break None;
                    }
                }
            };
            let Some(reply) = reply else { break };
            match reply["seq"].as_u64() {
                Some(s) if reply["type"] == "moments" && s == seq => {
                    acked = seq;
                    counts.stream_steps.fetch_add(1, Ordering::Relaxed);
                }
                Some(s) if s < seq => {
                    counts.stream_duplicated.fetch_add(1, Ordering::Relaxed);
                    error(&counts, format!("stream {vehicle_id}: seq {s} repeated after {acked}"));
                }
                _ => {
                    counts.stream_lost.fetch_add(1, Ordering::Relaxed);
                    error(&counts, format!("stream {vehicle_id}: sent {seq}, got {reply}"));
                }
            }
        }
        let _ = ws.close(None).await;
        while let Some(Ok(_)) = ws.next().await {}
    }
    counts.stream_sessions.fetch_add(1, Ordering::Relaxed);
}

/// The attacks of issue 12 at a bounded rate, once a second: held partial request heads
/// (slowloris), requests with random 1,000-character methods, an over-limit `Content-Length`
/// (413 before the body), a positional-array `noise` (422) and a stream socket sending garbage
/// (an error message, not a hang). Each must get its refusal; anything else counts as an error.
async fn attacker(client: reqwest::Client, base: String, until: Instant, counts: Arc<Counts>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio_tungstenite::tungstenite::Message;
    let addr = base.trim_start_matches("http://").to_owned();
    let from = std::net::IpAddr::from([127, 0, 0, 2]);
    let hostile = reqwest::Client::builder().local_address(from).build().unwrap();
    let bags: Vec<(&str, Vec<u8>)> = vec![
        ("2^40 record length", crafted::huge_record_length()),
        ("1.5 GiB record claim", crafted::large_record_claim()),
        ("2^40 record in a zstd chunk", crafted::huge_record_in_zstd_chunk()),
        ("zstd bomb of 10 M messages", crafted::zstd_bomb(10_000_000, true)),
        ("16 KiB schema name on 65,535 channels", crafted::shared_schema_name(u16::MAX, 16 << 10)),
    ];
    let drive = long_drive();
    let idle = tokio::spawn(idle_keepalive(from, addr.clone(), counts.clone()));
    let forecast =
        tokio::spawn(hostile_forecast(format!("{}/v1/stream", base.replace("http://", "ws://")), counts.clone()));
    let mut held = std::collections::VecDeque::new();
    let mut round = 0u64;
    while Instant::now() < until {
        round += 1;
        for _ in 0..20 {
            if let Ok(mut s) = connect_from(from, &addr).await {
                let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ").await;
                held.push_back(s);
            }
        }
        while held.len() > 400 {
            held.pop_front();
        }
        for i in 0..20u64 {
            let method: String = (0..1000).map(|k| (b'A' + ((round * 31 + i * 7 + k) % 26) as u8) as char).collect();
            if let Ok(mut s) = connect_from(from, &addr).await {
                let head = format!("{method} /v1/jobs HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
                let _ = s.write_all(head.as_bytes()).await;
                let mut reply = Vec::new();
                let _ = tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut reply)).await;
                if !reply.starts_with(b"HTTP/1.1 4") {
                    error(
                        &counts,
                        format!("random method: {}", String::from_utf8_lossy(&reply[..reply.len().min(40)])),
                    );
                }
            }
        }
        if let Ok(mut s) = connect_from(from, &addr).await {
            let head = "POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
                        Content-Length: 999999999999\r\nConnection: close\r\n\r\n{";
            let _ = s.write_all(head.as_bytes()).await;
            let mut reply = Vec::new();
            let _ = tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut reply)).await;
            if !reply.starts_with(b"HTTP/1.1 413") {
                error(&counts, format!("over-limit body: {}", String::from_utf8_lossy(&reply[..reply.len().min(40)])));
            }
        }
        let positional = json!({"trajectory": {"v": [1.0], "theta": [0.0]}, "noise": [0.5, 0.1]});
        match client.post(format!("{base}/v1/predictions")).json(&positional).send().await {
            Ok(r) if r.status() == 422 => {}
            other => error(&counts, format!("positional noise: {other:?}")),
        }
        let url = format!("{}/v1/stream", base.replace("http://", "ws://"));
        if let Ok((mut ws, _)) = tokio_tungstenite::connect_async(&url).await {
            let _ = ws.send(Message::text(r#"{"type":"start","vehicle_id":"x","alert":[5]}"#)).await;
            match tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
                Ok(Some(Ok(Message::Text(t)))) if t.contains("\"error\"") => {}
                other => error(&counts, format!("garbage stream start: {other:?}")),
            }
            let _ = ws.close(None).await;
        }
        // Issue 28: one crafted bag a round, to each bag route in turn; each must be a 4xx.
        let (bag_name, bag) = &bags[(round as usize) % bags.len()];
        let route = BAG_ROUTES[(round as usize / bags.len()) % BAG_ROUTES.len()];
        let res = hostile
            .post(format!("{base}{route}odometry_topic=/odom"))
            .header("content-type", "application/octet-stream")
            .body(bag.clone())
            .send()
            .await;
        // The topic listing of the many-channel bag is a capped 200 that counts the rest.
        let listing = route == "/v1/bags/topics?" && bag_name.contains("channels");
        match res {
            Ok(r) if r.status().is_client_error() && !listing => {}
            Ok(r) if r.status() == 200 && listing => {
                let topics: Value = r.json().await.unwrap_or_default();
                if topics["more_topics"].as_u64().unwrap_or(0) == 0 {
                    error(&counts, format!("many-channel topic listing not capped: {}", topics["more_topics"]));
                }
            }
            other => error(&counts, format!("crafted bag ({bag_name}) to {route}: {other:?}")),
        }
        // A calibration over the work cap every round (422, before any work) and, every tenth
        // round, one under it (about 1.4e9 work units estimated, ~0.2 CPU-s in fact) whose client
        // gives up after 100 ms.
        let mut endless = json!({"trajectories": [drive.clone()], "windows": {"stride_s": 0.1}});
        endless["window_lengths_s"] = json!((1..=15).map(|i| 10.0 * i as f64).collect::<Vec<_>>());
        match hostile.post(format!("{base}/v1/calibrations")).json(&endless).send().await {
            Ok(r) if r.status() == 422 => {}
            other => error(&counts, format!("calibration over the work cap: {other:?}")),
        }
        if round.is_multiple_of(10) {
            let heavy = json!({"trajectories": [drive.clone()], "windows": {"stride_s": 0.3},
                "window_lengths_s": [60.0, 120.0]});
            let sent = hostile.post(format!("{base}/v1/calibrations")).json(&heavy).timeout(Duration::from_millis(100));
            match sent.send().await {
                Err(e) if e.is_timeout() => {}
                Ok(r) if r.status() == 200 => {}
                other => error(&counts, format!("dropped calibration: {other:?}")),
            }
        }
        counts.attacks.fetch_add(1, Ordering::Relaxed);
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
    idle.abort();
    forecast.abort();
}

/// A TCP connection to `addr` from the attacker's own address, so that the server's per-client
/// connection budget counts the attacker apart from the honest clients on 127.0.0.1.
async fn connect_from(from: std::net::IpAddr, addr: &str) -> std::io::Result<tokio::net::TcpStream> {
    let socket = tokio::net::TcpSocket::new_v4()?;
    socket.bind(std::net::SocketAddr::new(from, 0))?;
    socket.connect(addr.parse().map_err(std::io::Error::other)?).await
}

/// The routes that read a bag, each with the query it needs beside the bag.
const BAG_ROUTES: [&str; 5] =
    ["/v1/predictions?", "/v1/jobs?runs=10&", "/v1/calibrations?", "/v1/evaluations?", "/v1/bags/topics?"];

/// 100 idle keep-alive connections from another address, each asking for `/v1/jobs` every 8 s
/// (issue 28, finding 8): they must neither be refused nor crowd out the honest clients.
async fn idle_keepalive(from: std::net::IpAddr, addr: String, counts: Arc<Counts>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tasks = Vec::new();
    for i in 0..100u64 {
        let (addr, counts) = (addr.clone(), counts.clone());
        tasks.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(i * 80)).await;
            let Ok(mut s) = connect_from(from, &addr).await else {
                return error(&counts, "keep-alive connect");
            };
            let mut buf = vec![0u8; 64 << 10];
            loop {
                if s.write_all(b"GET /v1/jobs HTTP/1.1\r\nHost: x\r\n\r\n").await.is_err() {
                    // Closed while idle (the server may evict idle keep-alive connections).
                    return;
                }
                match tokio::time::timeout(Duration::from_secs(5), s.read(&mut buf)).await {
                    Ok(Ok(n)) if buf[..n].starts_with(b"HTTP/1.1 200") => {}
                    Ok(Ok(0)) | Ok(Err(_)) => return,
                    other => {
                        return error(
                            &counts,
                            format!(
                                "keep-alive request: {:?}",
                                other.map(|r| r.map(|n| String::from_utf8_lossy(&buf[..n.min(40)]).into_owned()))
                            ),
                        )
                    }
                }
                tokio::time::sleep(Duration::from_secs(8)).await;
            }
        }));
    }
    for t in tasks {
        let _ = t.await;
    }
}

/// One stream socket whose alert radius is never reached, sending a step whenever the last was
/// answered (issue 28, finding 7): its replies must keep coming, and the honest vehicles' too.
async fn hostile_forecast(url: String, counts: Arc<Counts>) {
    use tokio_tungstenite::tungstenite::Message;
    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(&url).await else {
        return error(&counts, "hostile forecast: no upgrade");
    };
    let start = json!({"type": "start", "vehicle_id": format!("soak-hostile-{}", std::process::id()),
        "alert": {"radius_m": 1.0e6}});
    let _ = ws.send(Message::text(start.to_string())).await;
    let _ = ws.next().await;
    for seq in 1u64.. {
        let m = json!({"type": "step", "seq": seq, "v": 1.0 + 1e-6 * seq as f64, "theta": 1e-4 * (seq % 1000) as f64});
        if ws.send(Message::text(m.to_string())).await.is_err() {
            return error(&counts, "hostile forecast: send");
        }
        if ws.next().await.is_none() {
            return error(&counts, "hostile forecast: closed");
        }
    }
}

/// `/healthz` every 100 ms; its latencies in microseconds.
async fn prober(client: reqwest::Client, base: String, until: Instant, counts: Arc<Counts>) -> Vec<u64> {
    let mut latencies = Vec::new();
    while Instant::now() < until {
        let sent = Instant::now();
        match client.get(format!("{base}/healthz")).send().await {
            Ok(r) if r.status() == 200 => latencies.push(sent.elapsed().as_micros() as u64),
            other => error(&counts, format!("healthz: {other:?}")),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    latencies
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let secs: u64 = env("SOAK_SECS", 60);
    let predictors: usize = env("SOAK_PREDICTORS", 4);
    let jobbers: usize = env("SOAK_JOBBERS", 2);
    let streams: usize = env("SOAK_STREAMS", 20);
    let baggers: usize = env("SOAK_BAGGERS", 1);
    let calibrators: usize = env("SOAK_CALIBRATORS", 1);
    let attack = env("SOAK_ATTACK", 1) != 0;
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
    for _ in 0..baggers {
        tasks.push(tokio::spawn(bagger(client.clone(), base.clone(), until, counts.clone())));
    }
    for _ in 0..calibrators {
        tasks.push(tokio::spawn(calibrator(client.clone(), base.clone(), until, counts.clone())));
    }
    for v in 0..streams {
        tasks.push(tokio::spawn(stream_session(base.clone(), v, until, counts.clone())));
    }
    if attack {
        tasks.push(tokio::spawn(attacker(client.clone(), base.clone(), until, counts.clone())));
    }
    let probe = tokio::spawn(prober(reqwest::Client::new(), base.clone(), until, counts.clone()));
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
    let mut healthz = probe.await.unwrap_or_default();
    healthz.sort_unstable();
    let quantile =
        |q: f64| healthz.get(((healthz.len() as f64 * q) as usize).min(healthz.len().saturating_sub(1))).copied();
    let (p50, p99) = (quantile(0.5).unwrap_or(0), quantile(0.99).unwrap_or(u64::MAX));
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
    let load = |c: &AtomicU64| c.load(Ordering::Relaxed);
    println!(
        "soak {secs}s: {} predictions ({:.1}/s), {} bag predictions, {} calibrations, {} jobs, {} ws messages, {} queue-full; \
         stream: {} vehicles, {} steps acknowledged, {} resumes, {} lost, {} duplicated; {} attack rounds; \
         healthz p50 {:.1} ms, p99 {:.1} ms over {} probes; {errors} errors; \
         rss warm {warm} KiB, peak {peak} KiB, last {last} KiB; metrics {}",
        load(&counts.predictions),
        load(&counts.predictions) as f64 / secs as f64,
        load(&counts.bag_predictions),
        load(&counts.calibrations),
        load(&counts.jobs),
        load(&counts.ws_messages),
        load(&counts.busy),
        load(&counts.stream_sessions),
        load(&counts.stream_steps),
        load(&counts.stream_resumes),
        load(&counts.stream_lost),
        load(&counts.stream_duplicated),
        load(&counts.attacks),
        p50 as f64 / 1000.0,
        p99 as f64 / 1000.0,
        healthz.len(),
        if metrics_ok { "ok" } else { "MISSING" },
    );
    let streams_whole = load(&counts.stream_sessions) == streams as u64
        && load(&counts.stream_lost) == 0
        && load(&counts.stream_duplicated) == 0;
    let responsive = p99 < 100_000;
    if errors == 0 && bounded && metrics_ok && streams_whole && responsive {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    }
}
