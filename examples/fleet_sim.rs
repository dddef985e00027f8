//! Fleet replay load generator for `GET /v1/stream`.
//!
//! Replays KITTI OXTS drives (or a synthetic path) as N vehicles, each on its own WebSocket,
//! and reports the steps acknowledged per second, the step-to-reply latency (HDR histogram:
//! p50/p99/max), errors and reconnects.
//!
//! ```text
//! cargo run --release --example fleet_sim -- --url ws://127.0.0.1:18090/v1/stream \
//!     --vehicles 1000 --rate 10 --batch 1 --duration 30 ../shared/data/kitti-oxts/*_sync
//! cargo run --release --example fleet_sim -- --url ws://127.0.0.1:18090/v1/stream \
//!     --vehicles 1 --rate 0 --batch 1000 --duration 20
//! ```
//!
//! `--rate 0` sends as fast as the server acknowledges, with `--window` messages in flight.
//! The OXTS reading here is deliberately minimal (v = ½(vf₍ᵢ₋₁₎ + vfᵢ)·dt, theta = wrapped yaw
//! difference, beta = 0): enough for load, not the library's parser.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Parser;
use futures_util::{SinkExt, StreamExt};
use hdrhistogram::Histogram;
use tokio_tungstenite::tungstenite::Message;

#[path = "support/cpu.rs"]
mod cpu;

/// CPU seconds of all of `pids` so far.
fn servers_cpu(pids: &[u32]) -> f64 {
    pids.iter().map(|p| cpu::cpu_seconds_of(&p.to_string())).sum()
}

#[derive(Parser, Debug, Clone)]
#[command(about = "Replay drives as a fleet of WebSocket loggers")]
struct Args {
    /// The stream endpoint.
    #[arg(long, default_value = "ws://127.0.0.1:18090/v1/stream")]
    url: String,
    /// Number of vehicles (one connection each).
    #[arg(long, default_value_t = 10)]
    vehicles: usize,
    /// Messages per second per vehicle; 0 = as fast as acknowledged.
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Steps per message (1 = `step` messages, more = `steps` batches).
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Seconds to run (after connecting).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Seconds at the start whose latencies are not recorded.
    #[arg(long, default_value_t = 2.0)]
    warmup: f64,
    /// Messages in flight per vehicle when `--rate 0`.
    #[arg(long, default_value_t = 8)]
    window: usize,
    /// Prefix of the vehicle ids (`<prefix>-<i>`).
    #[arg(long, default_value = "sim")]
    prefix: String,
    /// After the run, resume every vehicle once more and check it: the server holds every
    /// acknowledged step (none lost) and one more step gives the moments, bit for bit, of an
    /// uninterrupted session of the same steps in this process (none applied twice). Exits 1 on
    /// any difference.
    #[arg(long)]
    verify: bool,
    /// Start every session with an alert of this radius (m): with a radius never reached, each
    /// report carries a crossing forecast (the cost bounded by issue 28).
    #[arg(long)]
    alert_radius: Option<f64>,
    /// Server processes (repeat for replicas) whose CPU time over the measured window is
    /// reported per acknowledged message: the server's own cost, beside the load generator's.
    #[arg(long = "server-pid")]
    server_pids: Vec<u32>,
    /// KITTI OXTS drive folders (`<drive>/oxts/data/*.txt`, `<drive>/oxts/timestamps.txt`).
    drives: Vec<PathBuf>,
}

/// One drive's steps, columnar.
struct Drive {
    v: Vec<f64>,
    theta: Vec<f64>,
}

fn wrap(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f64::consts::PI {
        a -= two_pi;
    } else if a < -std::f64::consts::PI {
        a += two_pi;
    }
    a
}

/// Seconds since midnight of a `YYYY-MM-DD hh:mm:ss.fffffffff` line.
fn time_of_day(line: &str) -> Option<f64> {
    let t = line.split_whitespace().nth(1)?;
    let mut parts = t.split(':');
    let h: f64 = parts.next()?.parse().ok()?;
    let m: f64 = parts.next()?.parse().ok()?;
    let s: f64 = parts.next()?.parse().ok()?;
    Some(h * 3600.0 + m * 60.0 + s)
}

fn read_drive(dir: &Path) -> Result<Drive, String> {
    let oxts = dir.join("oxts");
    let stamps = std::fs::read_to_string(oxts.join("timestamps.txt"))
        .map_err(|e| format!("{}: {e}", oxts.join("timestamps.txt").display()))?;
    let times: Vec<f64> = stamps.lines().filter_map(time_of_day).collect();
    let mut files: Vec<PathBuf> = std::fs::read_dir(oxts.join("data"))
        .map_err(|e| format!("{}: {e}", oxts.join("data").display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "txt"))
        .collect();
    files.sort();
    let mut frames = Vec::with_capacity(files.len());
    for f in &files {
        let text = std::fs::read_to_string(f).map_err(|e| format!("{}: {e}", f.display()))?;
        let values: Vec<f64> = text.split_whitespace().filter_map(|x| x.parse().ok()).collect();
        if values.len() < 30 {
            return Err(format!("{}: expected 30 values", f.display()));
        }
        frames.push((values[5], values[8])); // yaw, vf
    }
    let n = frames.len().min(times.len());
    let (mut v, mut theta) = (Vec::new(), Vec::new());
    for i in 1..n {
        let dt = times[i] - times[i - 1];
        v.push(0.5 * (frames[i - 1].1 + frames[i].1) * dt);
        theta.push(wrap(frames[i].0 - frames[i - 1].0));
    }
    if v.is_empty() {
        return Err(format!("{}: no steps", dir.display()));
    }
    Ok(Drive { v, theta })
}

fn synthetic_drive() -> Drive {
    let n = 10_000;
    Drive {
        v: (0..n).map(|i| 1.0 + 0.3 * (i as f64 * 0.05).sin()).collect(),
        theta: (0..n).map(|i| 0.02 * (i as f64 * 0.013).cos()).collect(),
    }
}

#[derive(Default)]
struct Totals {
    replies: AtomicU64,
    errors: AtomicU64,
    reconnects: AtomicU64,
    connected: AtomicU64,
}

struct Shared {
    args: Args,
    /// Per vehicle, the highest seq the server acknowledged.
    acked: Vec<AtomicU64>,
    /// Times from a broken connection to the `started` of the next one (ms).
    resume_ms: Mutex<Vec<u64>>,
    drives: Vec<Drive>,
    totals: Totals,
    latency_us: Mutex<Histogram<u64>>,
    record_from: Instant,
    stop_at: Instant,
}

/// The JSON of the message carrying steps `seq..seq+len` of `drive` from index `at`.
fn message(drive: &Drive, at: usize, seq: u64, len: usize) -> String {
    let n = drive.v.len();
    if len == 1 {
        return format!(r#"{{"type":"step","seq":{seq},"v":{},"theta":{}}}"#, drive.v[at % n], drive.theta[at % n]);
    }
    let idx = (0..len).map(|k| (at + k) % n);
    let v: Vec<f64> = idx.clone().map(|i| drive.v[i]).collect();
    let theta: Vec<f64> = idx.map(|i| drive.theta[i]).collect();
    format!(
        r#"{{"type":"steps","first_seq":{seq},"v":{},"theta":{}}}"#,
        serde_json::to_string(&v).unwrap(),
        serde_json::to_string(&theta).unwrap()
    )
}

async fn run_vehicle(shared: Arc<Shared>, index: usize) {
    let args = &shared.args;
    let drive = &shared.drives[index % shared.drives.len()];
    let vehicle_id = format!("{}-{index}", args.prefix);
    let batch = args.batch.max(1);
    let report_every = if batch == 1 { 1 } else { 1_000_000_000 };
    // Batches repeat with the drive's period: cache their JSON bodies by start index.
    let mut cache: std::collections::HashMap<usize, String> = Default::default();
    let mut first_connect = true;
    let mut broken_at: Option<Instant> = None;
    let url = vehicle_url(&args.url, &vehicle_id);
    while Instant::now() < shared.stop_at {
        let ws = match tokio_tungstenite::connect_async(url.as_str()).await {
            Ok((ws, _)) => ws,
            Err(_) => {
                shared.totals.errors.fetch_add(1, Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        if !first_connect {
            shared.totals.reconnects.fetch_add(1, Ordering::Relaxed);
        }
        first_connect = false;
        let (mut sink, mut source) = ws.split();
        let start = start_message(&vehicle_id, report_every, args.alert_radius);
        if sink.send(Message::text(start)).await.is_err() {
            continue;
        }
        let mut next_seq = match source.next().await {
            Some(Ok(Message::Text(t))) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap_or_default();
                match v["seq"].as_u64() {
                    Some(s) if v["type"] == "started" => {
                        if let Some(at) = broken_at.take() {
                            shared.resume_ms.lock().unwrap().push(at.elapsed().as_millis() as u64);
                        }
                        s + 1
                    }
                    _ => {
                        shared.totals.errors.fetch_add(1, Ordering::Relaxed);
                        return;
                    }
                }
            }
            _ => continue,
        };
        shared.totals.connected.fetch_add(1, Ordering::Relaxed);
        // (last seq of the message, when it was sent)
        let mut in_flight: VecDeque<(u64, Instant)> = VecDeque::new();
        let period = (args.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / args.rate));
        // Spread the vehicles' sends over the period.
        let phase = period.map_or(Duration::ZERO, |p| p.mul_f64((index as f64 * 0.618) % 1.0));
        let mut tick =
            tokio::time::interval_at(tokio::time::Instant::now() + phase, period.unwrap_or(Duration::from_secs(3600)));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let broken = loop {
            if Instant::now() >= shared.stop_at {
                break false;
            }
            let can_send = period.is_none() && in_flight.len() < args.window;
            tokio::select! {
                biased;
                frame = source.next() => match frame {
                    Some(Ok(Message::Text(t))) => {
                        let now = Instant::now();
                        let v: serde_json::Value = match serde_json::from_str(&t) {
                            Ok(v) => v,
                            Err(_) => { shared.totals.errors.fetch_add(1, Ordering::Relaxed); continue }
                        };
                        match v["type"].as_str() {
                            Some("moments") | Some("ack") => {
                                let seq = v["seq"].as_u64().unwrap_or(0);
                                while let Some(&(last, sent)) = in_flight.front() {
                                    if last > seq { break; }
                                    in_flight.pop_front();
                                    if last == seq && now >= shared.record_from {
                                        let us = now.duration_since(sent).as_micros() as u64;
                                        let _ = shared.latency_us.lock().unwrap().record(us.max(1));
                                    }
                                }
                                shared.totals.replies.fetch_add(1, Ordering::Relaxed);
                                shared.acked[index].fetch_max(seq, Ordering::Relaxed);
                            }
                            // Durability notes (shared store) and alerts are not errors.
                            Some("checkpointed") | Some("alert") => {}
                            _ => { shared.totals.errors.fetch_add(1, Ordering::Relaxed); }
                        }
                    }
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break true,
                    Some(Ok(_)) => {}
                },
                _ = tick.tick(), if period.is_some() => {
                    if send(&mut sink, drive, &mut cache, &mut next_seq, batch, &mut in_flight).await.is_err() { break true }
                },
                _ = std::future::ready(()), if can_send => {
                    if send(&mut sink, drive, &mut cache, &mut next_seq, batch, &mut in_flight).await.is_err() { break true }
                },
            }
        };
        // Wait briefly for the last replies, then close.
        let _ = tokio::time::timeout(Duration::from_millis(500), async {
            while !in_flight.is_empty() {
                match source.next().await {
                    Some(Ok(Message::Text(t))) => {
                        let v: serde_json::Value = serde_json::from_str(&t).unwrap_or_default();
                        let seq = v["seq"].as_u64().unwrap_or(0);
                        while in_flight.front().is_some_and(|&(l, _)| l <= seq) {
                            in_flight.pop_front();
                        }
                    }
                    Some(Ok(_)) => {}
                    _ => break,
                }
            }
        })
        .await;
        shared.totals.connected.fetch_sub(1, Ordering::Relaxed);
        let _ = sink.send(Message::Close(None)).await;
        if !broken {
            return;
        }
        broken_at.get_or_insert_with(Instant::now);
    }
}

/// The next reply that is not a durability note or an alert, within 10 s.
async fn next_reply(
    source: &mut (impl StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin),
) -> Result<serde_json::Value, String> {
    loop {
        match tokio::time::timeout(Duration::from_secs(10), source.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                let v: serde_json::Value = serde_json::from_str(&t).map_err(|e| e.to_string())?;
                if v["type"] != "checkpointed" && v["type"] != "alert" {
                    return Ok(v);
                }
            }
            Ok(Some(Ok(_))) => {}
            other => return Err(format!("connection ended: {other:?}")),
        }
    }
}

fn vehicle_url(base: &str, vehicle_id: &str) -> String {
    let sep = if base.contains('?') { '&' } else { '?' };
    format!("{base}{sep}vehicle_id={vehicle_id}")
}

fn start_message(vehicle_id: &str, report_every: u64, alert_radius: Option<f64>) -> String {
    let alert = alert_radius.map_or(String::new(), |r| format!(r#","alert":{{"radius_m":{r:?}}}"#));
    format!(r#"{{"type":"start","vehicle_id":"{vehicle_id}","report_every":{report_every}{alert}}}"#)
}

/// Resume vehicle `index` and check it (see `--verify`); `Err` says what differs.
async fn verify_vehicle(shared: &Shared, index: usize) -> Result<(), String> {
    use driftcast::stream::{SessionConfig, StreamSession};
    use driftcast::wire::stream::{ServerMessage, StartMessage, StepMessage};
    let drive = &shared.drives[index % shared.drives.len()];
    let vehicle_id = format!("{}-{index}", shared.args.prefix);
    let report_every = if shared.args.batch.max(1) == 1 { 1 } else { 1_000_000_000 };
    let start = start_message(&vehicle_id, report_every, shared.args.alert_radius);
    let (ws, _) = tokio_tungstenite::connect_async(vehicle_url(&shared.args.url, &vehicle_id))
        .await
        .map_err(|e| format!("connect: {e}"))?;
    let (mut sink, mut source) = ws.split();
    sink.send(Message::text(start.clone())).await.map_err(|e| e.to_string())?;
    let started = next_reply(&mut source).await?;
    let held = started["seq"].as_u64().ok_or_else(|| format!("not started: {started}"))?;
    let acked = shared.acked[index].load(Ordering::Relaxed);
    if held < acked {
        return Err(format!("lost steps: the server holds seq {held}, {acked} was acknowledged"));
    }
    let probe = held + 1;
    let at = (probe - 1) as usize % drive.v.len();
    sink.send(Message::text(message(drive, at, probe, 1))).await.map_err(|e| e.to_string())?;
    let server = loop {
        let m = next_reply(&mut source).await?;
        if m["type"] == "moments" && m["seq"] == probe {
            break m;
        }
    };
    let _ = sink.send(Message::Close(None)).await;
    // The same steps, one session, uninterrupted.
    let start: StartMessage = serde_json::from_str(&start).map_err(|e| e.to_string())?;
    let config = SessionConfig::try_from(&start).map_err(|e| e.message)?;
    let mut session = StreamSession::new("local".into(), vehicle_id, config);
    let mut out = Vec::new();
    for seq in 1..=probe {
        let at = (seq - 1) as usize % drive.v.len();
        let step: StepMessage = serde_json::from_str(&message(drive, at, seq, 1)).map_err(|e| e.to_string())?;
        out.clear();
        session.step(&step, &mut out).map_err(|e| e.detail)?;
    }
    let local = out.iter().rev().find_map(|m| match m {
        ServerMessage::Moments(_) => serde_json::from_str::<serde_json::Value>(&m.to_json()).ok(),
        _ => None,
    });
    let local = local.ok_or("no local moments")?;
    if local["models"] != server["models"] || local["nominal"] != server["nominal"] {
        return Err(format!("moments differ at seq {probe}: server {} local {}", server["models"], local["models"]));
    }
    Ok(())
}

async fn send(
    sink: &mut (impl SinkExt<Message> + Unpin),
    drive: &Drive,
    cache: &mut std::collections::HashMap<usize, String>,
    next_seq: &mut u64,
    batch: usize,
    in_flight: &mut VecDeque<(u64, Instant)>,
) -> Result<(), ()> {
    let seq = *next_seq;
    let at = ((seq - 1) as usize) % drive.v.len();
    let text = if batch == 1 {
        message(drive, at, seq, 1)
    } else {
        let body = cache.entry(at).or_insert_with(|| message(drive, at, 0, batch));
        body.replacen(r#""first_seq":0"#, &format!(r#""first_seq":{seq}"#), 1)
    };
    let last = seq + batch as u64 - 1;
    in_flight.push_back((last, Instant::now()));
    sink.send(Message::text(text)).await.map_err(|_| ())?;
    *next_seq = last + 1;
    Ok(())
}

#[tokio::main]
async fn main() {
    let args = Args::parse();
    let drives: Vec<Drive> = if args.drives.is_empty() {
        vec![synthetic_drive()]
    } else {
        args.drives.iter().map(|d| read_drive(d).unwrap_or_else(|e| panic!("{e}"))).collect()
    };
    let steps: usize = drives.iter().map(|d| d.v.len()).sum();
    eprintln!(
        "fleet_sim: {} vehicles, {} msg/s each, {} steps/msg, {} s; {} drive(s), {steps} steps",
        args.vehicles,
        args.rate,
        args.batch,
        args.duration,
        drives.len()
    );
    let now = Instant::now();
    let shared = Arc::new(Shared {
        record_from: now + Duration::from_secs_f64(args.warmup),
        stop_at: now + Duration::from_secs_f64(args.duration),
        latency_us: Mutex::new(Histogram::new_with_bounds(1, 60_000_000, 3).unwrap()),
        totals: Totals::default(),
        acked: (0..args.vehicles).map(|_| AtomicU64::new(0)).collect(),
        resume_ms: Mutex::new(Vec::new()),
        drives,
        args: args.clone(),
    });
    let mut tasks = Vec::new();
    for i in 0..args.vehicles {
        tasks.push(tokio::spawn(run_vehicle(shared.clone(), i)));
        if i % 50 == 49 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
    // Acknowledged steps in the measured window: replies × steps per message.
    let replies_at_warmup = {
        tokio::time::sleep_until(shared.record_from.into()).await;
        shared.totals.replies.load(Ordering::Relaxed)
    };
    let connected_at_warmup = shared.totals.connected.load(Ordering::Relaxed);
    let cpu_at_warmup = servers_cpu(&args.server_pids);
    let server_cpu = tokio::spawn({
        let (pids, stop_at) = (args.server_pids.clone(), shared.stop_at);
        async move {
            tokio::time::sleep_until(stop_at.into()).await;
            servers_cpu(&pids)
        }
    });
    for t in tasks {
        let _ = t.await;
    }
    let server_cpu_s = server_cpu.await.unwrap_or(0.0) - cpu_at_warmup;
    let measured_s = (shared.stop_at - shared.record_from).as_secs_f64();
    let replies = shared.totals.replies.load(Ordering::Relaxed) - replies_at_warmup;
    let steps_acked = replies * args.batch.max(1) as u64;
    let mut failures = Vec::new();
    if args.verify {
        for i in 0..args.vehicles {
            if let Err(e) = verify_vehicle(&shared, i).await {
                failures.push(format!("{}-{i}: {e}", args.prefix));
            }
        }
        for f in failures.iter().take(10) {
            eprintln!("fleet_sim: verify: {f}");
        }
    }
    let mut resumes = shared.resume_ms.lock().unwrap().clone();
    resumes.sort_unstable();
    let h = shared.latency_us.lock().unwrap();
    let ms = |us: u64| us as f64 / 1000.0;
    println!(
        "{}",
        serde_json::json!({
            "vehicles": args.vehicles,
            "connected_at_warmup": connected_at_warmup,
            "rate_hz": args.rate,
            "batch": args.batch,
            "measured_s": measured_s,
            "replies": replies,
            "steps_acked": steps_acked,
            "steps_per_s": steps_acked as f64 / measured_s,
            "latency_ms": {
                "samples": h.len(),
                "p50": ms(h.value_at_quantile(0.5)),
                "p99": ms(h.value_at_quantile(0.99)),
                "p999": ms(h.value_at_quantile(0.999)),
                "max": ms(h.max()),
            },
            "server_cpu": (!args.server_pids.is_empty()).then(|| serde_json::json!({
                "seconds": server_cpu_s,
                "cores_busy": server_cpu_s / measured_s,
                "us_per_message": server_cpu_s * 1e6 / replies.max(1) as f64,
                "us_per_step": server_cpu_s * 1e6 / steps_acked.max(1) as f64,
            })),
            "errors": shared.totals.errors.load(Ordering::Relaxed),
            "reconnects": shared.totals.reconnects.load(Ordering::Relaxed),
            "resume_ms": {
                "count": resumes.len(),
                "p50": resumes.get(resumes.len() / 2),
                "max": resumes.last(),
            },
            "verify": args.verify.then(|| serde_json::json!({
                "vehicles": args.vehicles,
                "failed": failures.len(),
            })),
        })
    );
    if !failures.is_empty() {
        std::process::exit(1);
    }
}
