//! Attacks of issues 12 and 28 against a running driftcast, with `/healthz` latency and valid
//! requests measured alongside, in three phases: `ATTACK_WARM` seconds of valid traffic alone
//! (its last RSS is the warm plateau), `ATTACK_SECS` of the attack beside it, and `ATTACK_AFTER`
//! seconds of valid traffic alone again (RSS must come back within 10 % of the plateau). Prints
//! per phase `/healthz` p50/p99/max, the valid requests' outcomes, and (with `ATTACK_PID`) the
//! server's RSS and CPU time.
//!
//! ```text
//! DRIFTCAST_DATA_DIR=$(mktemp -d) DRIFTCAST_ADDR=127.0.0.1:18182 target/release/driftcast &
//! ATTACK_URL=http://127.0.0.1:18182 ATTACK_PID=$! ATTACK=bags cargo run --release --example attack
//! ```
//!
//! The attacker's sockets come from `ATTACK_FROM` (127.0.0.2), the valid client's from 127.0.0.1,
//! so the server's per-client connection budget tells them apart as it would two hosts.
//!
//! `ATTACK` (`ATTACK_N` is the number of concurrent attackers):
//! - `slowloris`: partial request heads (N sockets, default 2000).
//! - `keepalive` (issue 28, finding 8): N keep-alive connections (default 800), each sending one
//!   `GET /v1/jobs` every 8 s.
//! - `forecast`: stream batches of 3,000 distinct steps with an alert that never fires (N, 4).
//! - `forecast-steps` (finding 7): single `step` messages with an alert that never fires, each
//!   sent when the last was answered (N, 4), at most `ATTACK_RATE` a second each if set.
//! - `methods`: random 1,000-character methods.
//! - `predictions`: N concurrent predictions of `ATTACK_STEPS` steps (4, 5,000,000).
//! - `bags` (findings 1–4): the crafted bags of `core/tests/support/crafted.rs` (a 2⁴⁰ record
//!   length, a 1.5 GiB claim, the same in a zstd chunk, a zstd bomb of 10 M messages, one 16 KiB
//!   schema name shared by 65,535 channels), each to the five bag routes in turn (N, 4).
//! - `calibrations` (finding 5): N (24) concurrent calibrations of 60 s and 120 s windows every
//!   `ATTACK_STRIDE_S` (0.3 s: about 1.4·10⁹ work units, under the default cap; the finding's
//!   0.1 s is now refused before any work) on the longest shipped drive, each sent again when
//!   answered; start the server with `--request-timeout-s 10` to see the 408s free the cores.
//! - `topics-large` (finding 5): N (8) concurrent 200 MiB bodies to `/v1/bags/topics`.
//!
//! `ATTACK_SECS` (20), `ATTACK_WARM` (10), `ATTACK_AFTER` (60).

#[path = "../core/tests/support/crafted.rs"]
mod crafted;

use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::json;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::Message;

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn rss_kib(pid: u32) -> u64 {
    status_kib(pid, "VmRSS:")
}

/// One `kB` line of `/proc/PID/status` (`VmRSS:`, `RssAnon:`, …); 0 if there is none.
fn status_kib(pid: u32, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with(key)).map(str::to_owned))
        .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

/// The server's user + system CPU time so far, in seconds.
fn cpu_s(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return 0.0 };
    let fields: Vec<&str> = stat.rsplit_once(')').map(|(_, r)| r.split_whitespace().collect()).unwrap_or_default();
    let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// A TCP connection to the server from the attacker's own address.
async fn connect_from(from: IpAddr, addr: &str) -> std::io::Result<tokio::net::TcpStream> {
    let target: SocketAddr =
        tokio::net::lookup_host(addr).await?.next().ok_or_else(|| std::io::Error::other("no address"))?;
    let socket = tokio::net::TcpSocket::new_v4()?;
    socket.bind(SocketAddr::new(from, 0))?;
    socket.connect(target).await
}

/// Statuses the attack got back, by class: how it was refused.
#[derive(Default)]
struct Outcomes {
    by_status: std::sync::Mutex<std::collections::BTreeMap<u16, u64>>,
    failed: AtomicU64,
}

impl Outcomes {
    fn record(&self, status: Result<u16, ()>) {
        match status {
            Ok(s) => *self.by_status.lock().unwrap().entry(s).or_default() += 1,
            Err(()) => {
                self.failed.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Records a response's status (its body read and dropped) or that none came.
    async fn answered(&self, response: reqwest::Result<reqwest::Response>) {
        match response {
            Ok(r) => {
                self.record(Ok(r.status().as_u16()));
                let _ = r.bytes().await;
            }
            Err(_) => self.record(Err(())),
        }
    }

    fn summary(&self) -> String {
        let map = self.by_status.lock().unwrap();
        let mut parts: Vec<String> = map.iter().map(|(s, n)| format!("{s}×{n}")).collect();
        parts.push(format!("no answer×{}", self.failed.load(Ordering::Relaxed)));
        parts.join(" ")
    }
}

/// Starts the attack; its tasks stop by themselves at `until`.
fn start_attack(kind: &str, base: &str, from: IpAddr, until: Instant, outcomes: Arc<Outcomes>) {
    let addr = base.trim_start_matches("http://").to_owned();
    let client = reqwest::Client::builder().local_address(from).build().unwrap();
    match kind {
        "slowloris" => {
            let n: usize = env("ATTACK_N", 2000);
            tokio::spawn(async move {
                let mut held = Vec::new();
                while Instant::now() < until {
                    for _ in 0..n.saturating_sub(held.len()) {
                        if let Ok(mut s) = connect_from(from, &addr).await {
                            let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n").await;
                            held.push(s);
                        }
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    held.retain(|s| s.peer_addr().is_ok());
                }
            });
        }
        "keepalive" => {
            for i in 0..env::<usize>("ATTACK_N", 800) {
                let (addr, outcomes) = (addr.clone(), outcomes.clone());
                tokio::spawn(async move {
                    // Spread the first requests over the 8 s period.
                    tokio::time::sleep(Duration::from_millis((i as u64 * 10) % 8000)).await;
                    let Ok(mut s) = connect_from(from, &addr).await else {
                        outcomes.record(Err(()));
                        return;
                    };
                    let mut buf = vec![0u8; 64 << 10];
                    while Instant::now() < until {
                        let head = "GET /v1/jobs HTTP/1.1\r\nHost: x\r\n\r\n";
                        if s.write_all(head.as_bytes()).await.is_err() {
                            outcomes.record(Err(()));
                            return;
                        }
                        match tokio::time::timeout(Duration::from_secs(5), s.read(&mut buf)).await {
                            Ok(Ok(n)) if n > 12 => {
                                let status = std::str::from_utf8(&buf[9..12]).ok().and_then(|v| v.parse().ok());
                                outcomes.record(status.ok_or(()));
                            }
                            _ => {
                                outcomes.record(Err(()));
                                return;
                            }
                        }
                        tokio::time::sleep(Duration::from_secs(8)).await;
                    }
                });
            }
        }
        "forecast" => {
            for i in 0..env::<usize>("ATTACK_N", 4) {
                let url = format!("ws://{addr}/v1/stream");
                tokio::spawn(async move {
                    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(url).await else { return };
                    let start = json!({"type": "start", "vehicle_id": format!("attack-{i}"), "report_every": 1,
                        "alert": {"radius_m": 1.0e6}});
                    let _ = ws.send(Message::text(start.to_string())).await;
                    let mut seq = 1u64;
                    while Instant::now() < until {
                        let theta: Vec<f64> = (0..3000).map(|k| 1e-4 * k as f64).collect();
                        let m = json!({"type": "steps", "first_seq": seq, "v": vec![1.0; 3000], "theta": theta});
                        if ws.send(Message::text(m.to_string())).await.is_err() {
                            return;
                        }
                        seq += 3000;
                        // Drain replies without parsing.
                        let _ = tokio::time::timeout(Duration::from_millis(50), ws.next()).await;
                    }
                });
            }
        }
        "forecast-steps" => {
            let rate: f64 = env("ATTACK_RATE", 0.0);
            for i in 0..env::<usize>("ATTACK_N", 4) {
                let url = format!("ws://{addr}/v1/stream");
                tokio::spawn(async move {
                    let period = (rate > 0.0).then(|| Duration::from_secs_f64(1.0 / rate));
                    let mut next = Instant::now();
                    let Ok((mut ws, _)) = tokio_tungstenite::connect_async(url).await else { return };
                    let start = json!({"type": "start", "vehicle_id": format!("attack-steps-{i}"),
                        "alert": {"radius_m": 1.0e6}});
                    let _ = ws.send(Message::text(start.to_string())).await;
                    let _ = ws.next().await; // started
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
                        if ws.next().await.is_none() {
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
            let base = base.to_owned();
            tokio::spawn(async move {
                let mut i = 0u64;
                while Instant::now() < until {
                    let name = format!("M{i}{}", "X".repeat(1000));
                    if let Ok(m) = reqwest::Method::from_bytes(name.as_bytes()) {
                        let r = client.request(m, format!("{base}/v1/predictions")).send().await;
                        outcomes.record(r.map(|r| r.status().as_u16()).map_err(|_| ()));
                    }
                    i += 1;
                }
            });
        }
        "predictions" => {
            let steps: usize = env("ATTACK_STEPS", 5_000_000);
            let body = bytes::Bytes::from(
                json!({"trajectory": {"v": vec![1.0; steps], "theta": vec![0.001; steps]}}).to_string().into_bytes(),
            );
            for _ in 0..env::<usize>("ATTACK_N", 4) {
                let (body, base, client, outcomes) = (body.clone(), base.to_owned(), client.clone(), outcomes.clone());
                tokio::spawn(async move {
                    while Instant::now() < until {
                        let r = client
                            .post(format!("{base}/v1/predictions"))
                            .header("content-type", "application/json")
                            .header("accept-encoding", "gzip")
                            .body(body.clone())
                            .send()
                            .await;
                        outcomes.answered(r).await;
                    }
                });
            }
        }
        "bags" => {
            let bags: Arc<Vec<bytes::Bytes>> = Arc::new(
                [
                    crafted::huge_record_length(),
                    crafted::large_record_claim(),
                    crafted::huge_record_in_zstd_chunk(),
                    crafted::zstd_bomb(10_000_000, true),
                    crafted::shared_schema_name(u16::MAX, 16 << 10),
                ]
                .into_iter()
                .map(bytes::Bytes::from)
                .collect(),
            );
            let routes =
                ["/v1/predictions?", "/v1/jobs?runs=10&", "/v1/calibrations?", "/v1/evaluations?", "/v1/bags/topics?"];
            for worker in 0..env::<usize>("ATTACK_N", 4) {
                let (bags, base, client, outcomes) = (bags.clone(), base.to_owned(), client.clone(), outcomes.clone());
                tokio::spawn(async move {
                    let mut k = worker;
                    while Instant::now() < until {
                        let (bag, route) = (&bags[k % bags.len()], routes[(k / bags.len()) % routes.len()]);
                        let r = client
                            .post(format!("{base}{route}odometry_topic=/odom"))
                            .header("content-type", "application/octet-stream")
                            .body(bag.clone())
                            .send()
                            .await;
                        outcomes.answered(r).await;
                        k += 1;
                    }
                });
            }
        }
        "calibrations" => {
            let read = |suffix: &str| {
                std::fs::read_to_string(
                    concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/kitti-oxts/").to_owned()
                        + &format!("2011_09_30_drive_0033_sync.{suffix}.txt"),
                )
                .expect("shipped drive")
            };
            let body = bytes::Bytes::from(
                json!({
                    "trajectories": [{"format": "kitti_oxts", "data": read("oxts"), "timestamps": read("timestamps")}],
                    "window_lengths_s": [60.0, 120.0],
                    "windows": {"stride_s": env::<f64>("ATTACK_STRIDE_S", 0.3)},
                })
                .to_string(),
            );
            for _ in 0..env::<usize>("ATTACK_N", 24) {
                let (body, base, client, outcomes) = (body.clone(), base.to_owned(), client.clone(), outcomes.clone());
                tokio::spawn(async move {
                    while Instant::now() < until {
                        let r = client
                            .post(format!("{base}/v1/calibrations"))
                            .header("content-type", "application/json")
                            .body(body.clone())
                            .timeout(until.saturating_duration_since(Instant::now()) + Duration::from_secs(1))
                            .send()
                            .await;
                        outcomes.answered(r).await;
                    }
                });
            }
        }
        "topics-large" => {
            let mut bag = crafted::start();
            bag.resize(200 << 20, 0);
            let body = bytes::Bytes::from(bag);
            for _ in 0..env::<usize>("ATTACK_N", 8) {
                let (body, base, client, outcomes) = (body.clone(), base.to_owned(), client.clone(), outcomes.clone());
                tokio::spawn(async move {
                    while Instant::now() < until {
                        let r = client
                            .post(format!("{base}/v1/bags/topics"))
                            .header("content-type", "application/octet-stream")
                            .body(body.clone())
                            .send()
                            .await;
                        outcomes.answered(r).await;
                    }
                });
            }
        }
        other => panic!("unknown ATTACK {other}"),
    }
}

/// What the valid client saw in one phase.
struct Phase {
    healthz: hdrhistogram::Histogram<u64>,
    healthz_failed: u64,
    valid: u64,
    busy: u64,
    errors: u64,
    last_rss_kib: u64,
    /// The anonymous part of that RSS (the heap, stacks): RSS less the binary's code pages,
    /// which grow once as an attack runs code the valid traffic never reached.
    last_anon_kib: u64,
    cpu_s: f64,
}

impl Phase {
    fn print(&self, name: &str, secs: u64) {
        println!(
            "{name:>6} ({secs:>3} s): healthz n={} p50={:.1} ms p99={:.1} ms max={:.1} ms failed={}; \
             valid requests {} (503 busy {}, errors {}); RSS at end {} MiB (anonymous {} MiB); server CPU {:.1} s",
            self.healthz.len(),
            self.healthz.value_at_quantile(0.5) as f64 / 1000.0,
            self.healthz.value_at_quantile(0.99) as f64 / 1000.0,
            self.healthz.max() as f64 / 1000.0,
            self.healthz_failed,
            self.valid,
            self.busy,
            self.errors,
            self.last_rss_kib / 1024,
            self.last_anon_kib / 1024,
            self.cpu_s,
        );
    }
}

/// Valid traffic until `until`: `/healthz` every 20 ms, a small prediction every 200 ms and a
/// small bag prediction (the shipped KITTI bag) every second, each expected to succeed.
async fn valid_traffic(base: &str, pid: u32, until: Instant) -> Phase {
    let client = reqwest::Client::builder()
        .local_address(IpAddr::from([127, 0, 0, 1]))
        .pool_max_idle_per_host(0)
        .build()
        .unwrap();
    let bag = bytes::Bytes::from(
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/kitti-0001.mcap")).expect("shipped bag"),
    );
    let small = json!({"trajectory": {"v": [1.0, 1.0], "theta": [0.0, 0.1]}});
    let cpu0 = cpu_s(pid);
    let mut phase = Phase {
        healthz: hdrhistogram::Histogram::new(3).unwrap(),
        healthz_failed: 0,
        valid: 0,
        busy: 0,
        errors: 0,
        last_rss_kib: 0,
        last_anon_kib: 0,
        cpu_s: 0.0,
    };
    let (mut next_valid, mut next_bag) = (Instant::now(), Instant::now());
    while Instant::now() < until {
        let t0 = Instant::now();
        match client.get(format!("{base}/healthz")).timeout(Duration::from_secs(30)).send().await {
            Ok(r) if r.status().is_success() => {
                phase.healthz.record(t0.elapsed().as_micros() as u64).ok();
            }
            _ => phase.healthz_failed += 1,
        }
        let mut outcome = |r: reqwest::Result<reqwest::Response>| match r {
            Ok(r) if r.status().is_success() => {}
            Ok(r) if r.status() == 503 => phase.busy += 1,
            Ok(_) | Err(_) => phase.errors += 1,
        };
        if Instant::now() >= next_valid {
            next_valid += Duration::from_millis(200);
            phase.valid += 1;
            outcome(client.post(format!("{base}/v1/predictions")).json(&small).send().await);
        }
        if Instant::now() >= next_bag {
            next_bag += Duration::from_secs(1);
            phase.valid += 1;
            let r = client
                .post(format!("{base}/v1/predictions?odometry_topic=/odom"))
                .header("content-type", "application/octet-stream")
                .body(bag.clone())
                .send()
                .await;
            outcome(r);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    phase.last_rss_kib = rss_kib(pid);
    phase.last_anon_kib = status_kib(pid, "RssAnon:");
    phase.cpu_s = cpu_s(pid) - cpu0;
    phase
}

#[tokio::main]
async fn main() {
    let base: String = env("ATTACK_URL", "http://127.0.0.1:18182".to_owned());
    let kind: String = env("ATTACK", "slowloris".to_owned());
    let from: IpAddr = env("ATTACK_FROM", IpAddr::from([127, 0, 0, 2]));
    let (warm, secs, after): (u64, u64, u64) =
        (env("ATTACK_WARM", 10), env("ATTACK_SECS", 20), env("ATTACK_AFTER", 60));
    let pid: u32 = env("ATTACK_PID", 0);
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
    let warm_phase = valid_traffic(&base, pid, Instant::now() + Duration::from_secs(warm)).await;
    let outcomes = Arc::new(Outcomes::default());
    peak.store(0, Ordering::Relaxed);
    let until = Instant::now() + Duration::from_secs(secs);
    start_attack(&kind, &base, from, until, outcomes.clone());
    let attack_phase = valid_traffic(&base, pid, until).await;
    let attack_peak = peak.load(Ordering::Relaxed);
    let after_phase = valid_traffic(&base, pid, Instant::now() + Duration::from_secs(after)).await;
    println!("attack={kind} (attacker from {from}); the attack's answers: {}", outcomes.summary());
    warm_phase.print("warm", warm);
    attack_phase.print("attack", secs);
    after_phase.print("after", after);
    let plateau = warm_phase.last_rss_kib.max(1);
    println!(
        "RSS: warm plateau {} MiB, peak under attack {} MiB, {} s after {} MiB ({:+.1} % of the plateau)",
        plateau / 1024,
        attack_peak / 1024,
        after,
        after_phase.last_rss_kib / 1024,
        100.0 * (after_phase.last_rss_kib as f64 / plateau as f64 - 1.0)
    );
    let anon_plateau = warm_phase.last_anon_kib.max(1);
    println!(
        "anonymous RSS: warm plateau {} MiB, {} s after {} MiB ({:+.1} % of the plateau)",
        anon_plateau / 1024,
        after,
        after_phase.last_anon_kib / 1024,
        100.0 * (after_phase.last_anon_kib as f64 / anon_plateau as f64 - 1.0)
    );
}
