//! Reading a ROS 2 bag from the command line (`driftcast predict bag.mcap --odometry-topic …`).

use std::io::Read;
use std::path::Path;

use clap::Args;

use crate::formats::mcap::{read_bag, BagError, BagLimits, BagOptions};
use crate::formats::Trajectory;

/// The bag's options on the command line (the query parameters of a bag request).
#[derive(Debug, Default, Args)]
pub struct BagArgs {
    /// Odometry topic (nav_msgs/Odometry, TwistWithCovarianceStamped or a pose type); optional
    /// when the bag has one.
    #[arg(long)]
    pub odometry_topic: Option<String>,
    /// Reference topic (sensor_msgs/NavSatFix or a pose type).
    #[arg(long)]
    pub reference_topic: Option<String>,
    /// sensor_msgs/Imu topic for the yaw rate.
    #[arg(long)]
    pub imu_topic: Option<String>,
    /// Per-step sds from the message covariances.
    #[arg(long)]
    pub noise_from_bag: bool,
}

impl BagArgs {
    pub fn options(&self, max_steps: usize) -> BagOptions {
        BagOptions {
            odometry_topic: self.odometry_topic.clone(),
            reference_topic: self.reference_topic.clone(),
            imu_topic: self.imu_topic.clone(),
            noise_from_bag: self.noise_from_bag,
            max_steps,
            limits: BagLimits::default(),
        }
    }

    /// Stream the bag from disk (one chunk in memory at a time).
    pub fn read(&self, path: &Path, max_steps: usize) -> Result<Trajectory, String> {
        let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let len = file.metadata().map_err(|e| format!("{}: {e}", path.display()))?.len();
        let reader = std::io::BufReader::with_capacity(1 << 20, file);
        // The file's size bounds its records as a body's does (formats::mcap, "Limits").
        let options = BagOptions { limits: BagLimits::for_source(len), ..self.options(max_steps) };
        let (trajectory, info) = read_bag(reader, &options).map_err(|e| match e {
            BagError::Topics { field, message, topics } => format!(
                "{}: --{}: {message}; the bag's topics: {}",
                path.display(),
                field.replace('_', "-"),
                crate::formats::mcap::describe_topics(&topics)
            ),
            other => format!("{}: {other}", path.display()),
        })?;
        if info.truncated {
            eprintln!("driftcast: {}: the bag is truncated; read up to its last whole record", path.display());
        }
        Ok(trajectory)
    }
}

/// Whether the file starts with the MCAP magic.
pub fn is_mcap_file(path: &Path) -> bool {
    let mut magic = [0u8; 8];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut magic)).is_ok() && magic[..] == *::mcap::MAGIC
}

// ---------------------------------------------------------------------------------------------
// `driftcast replay`: stream a trajectory to `/v1/stream` as a fleet logger would.
// ---------------------------------------------------------------------------------------------

use std::path::PathBuf;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use crate::model::ModelKind;
use crate::predict::NoiseSpec;

#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
        driftcast replay tests/data/kitti-0001.mcap --odometry-topic /odom --reference-topic /gps/fix --vehicle-id bag-1 --speed 5 --fix-every 20\n  \
        driftcast replay tests/data/kitti-oxts/2011_09_26_drive_0001_sync --vehicle-id kitti-1 --speed 0\n  \
        driftcast replay tests/data/tum-fr2_desk-groundtruth-repeated-time.txt --on-bad-time drop --vehicle-id tum-1")]
pub struct ReplayArgs {
    /// The input, read like the FILE of predict: a ROS 2 bag, a drive folder, a trajectory file
    /// in any format or a request JSON.
    pub file: PathBuf,
    #[command(flatten)]
    pub read: crate::cli::ReadArgs,
    /// The server's stream endpoint.
    #[arg(long, default_value = "ws://127.0.0.1:8080/v1/stream")]
    pub url: String,
    /// The vehicle to stream as; a vehicle with a live session of another configuration is
    /// refused (no retry): choose another id.
    #[arg(long, default_value = "replay-1")]
    pub vehicle_id: String,
    /// Steps per second at --speed 1 for a file without times (a bag, KITTI OXTS, TUM and
    /// EuRoC are paced by their own stamps; 10 Hz is most wheel odometry's).
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// Time factor: 1 real time, 10 ten times faster, 0 as fast as the server takes them.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Send a fix from the reference track after every k steps (0: none).
    #[arg(long, default_value_t = 0)]
    pub fix_every: usize,
    #[command(flatten)]
    pub noise: crate::cli::NoiseArgs,
    /// Comma-separated: exact, paper, linearized.
    #[arg(long, value_delimiter = ',', default_value = "exact")]
    pub models: Vec<ModelKind>,
    /// Most steps in one steps message.
    #[arg(long, default_value_t = 500)]
    pub batch: usize,
    /// Give up after this many reconnects in a row.
    #[arg(long, default_value_t = 20)]
    pub max_reconnects: u32,
    /// No progress line on stderr.
    #[arg(long)]
    pub quiet: bool,
}

/// One thing the logger sends: a step or a fix; item i has seq i + 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Item {
    /// `dt`: the step's duration (s) when the trajectory has times (a bag's stamps), sent so
    /// that the stream's time-based noise terms apply.
    Step {
        v: f64,
        theta: f64,
        beta: f64,
        sigmas: [Option<f64>; 3],
        dt: Option<f64>,
    },
    Fix {
        x: f64,
        y: f64,
        heading: f64,
        var: f64,
    },
}

/// The steps of `t` with a fix from its reference after every `fix_every` steps, where the
/// reference has one (no fix is sent from an outage's placeholder). The fix's heading is the
/// odometry's own (initial heading plus the increments): a GPS gives no heading.
pub fn items(t: &Trajectory, initial_heading: f64, fix_every: usize) -> Vec<Item> {
    let mut out = Vec::with_capacity(t.len() + t.len() / fix_every.max(1));
    let mut heading = initial_heading;
    let sd = |o: &Option<Vec<f64>>, i: usize| o.as_ref().map(|s| s[i]);
    for i in 0..t.len() {
        heading += t.theta[i];
        out.push(Item::Step {
            v: t.v[i],
            theta: t.theta[i],
            beta: t.beta[i],
            sigmas: [sd(&t.sigmas.sigma_v, i), sd(&t.sigmas.sigma_theta, i), sd(&t.sigmas.sigma_beta, i)],
            dt: t.t.as_ref().map(|t| t[i + 1] - t[i]),
        });
        let due = fix_every > 0 && (i + 1) % fix_every == 0 && i + 1 < t.len();
        if let Some(r) = t.reference.as_ref().filter(|r| due && r.has_fix(i + 1)) {
            let var = r.sd.as_ref().map_or(0.0, |s| s[i + 1] * s[i + 1]);
            out.push(Item::Fix { x: r.x[i + 1], y: r.y[i + 1], heading, var });
        }
    }
    out
}

/// When each item is due (s after the start): step i at `(t[i+1] − t[0]) / speed`, a fix with
/// the step it follows.
pub fn schedule(items: &[Item], t: &[f64], speed: f64) -> Vec<f64> {
    let mut step = 0;
    items
        .iter()
        .map(|item| match item {
            Item::Step { .. } => {
                step += 1;
                (t[step] - t[0]) / speed
            }
            Item::Fix { .. } => (t[step] - t[0]) / speed,
        })
        .collect()
}

/// How a replay went.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplaySummary {
    pub steps: u64,
    pub fixes: u64,
    pub reconnects: u32,
    /// Messages the server acknowledged as already applied (a resume race), none normally.
    pub duplicates: u64,
    pub alerts: u64,
    /// The server's last moments message.
    pub last_moments: Option<Value>,
    /// The server's last `fix_ack`: each model's coverage of the fixes (docs/math.md §8).
    pub last_fix_ack: Option<Value>,
    pub seconds: f64,
}

/// What a replay sends and how.
#[derive(Debug, Clone)]
pub struct ReplayConfig {
    pub url: String,
    pub vehicle_id: String,
    pub noise: NoiseSpec,
    pub models: Vec<ModelKind>,
    pub initial_heading: f64,
    /// Items per second (0: unpaced), when there is no `schedule`.
    pub items_per_second: f64,
    /// When each item is due (s after the start, non-decreasing): a bag's stamps over --speed.
    pub schedule: Option<Vec<f64>>,
    pub batch: usize,
    pub max_reconnects: u32,
    /// Testing: drop the connection without a close after this many items, once.
    pub drop_after: Option<usize>,
}

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// The JSON of `items[from..to]` (one fix, or consecutive steps) starting at seq `from + 1`.
fn message(items: &[Item], from: usize, to: usize) -> String {
    match items[from] {
        Item::Fix { x, y, heading, var } => json!({
            "type": "fix", "seq": from + 1, "x": x, "y": y, "heading": heading,
            "cov": [[var, 0.0], [0.0, var]],
        })
        .to_string(),
        Item::Step { .. } => {
            let steps: Vec<_> = items[from..to]
                .iter()
                .map(|i| match *i {
                    Item::Step { v, theta, beta, sigmas, dt } => (v, theta, beta, sigmas, dt),
                    Item::Fix { .. } => unreachable!("batches stop at fixes"),
                })
                .collect();
            let mut m = json!({
                "type": "steps", "first_seq": from + 1,
                "v": steps.iter().map(|s| s.0).collect::<Vec<_>>(),
                "theta": steps.iter().map(|s| s.1).collect::<Vec<_>>(),
                "beta": steps.iter().map(|s| s.2).collect::<Vec<_>>(),
            });
            for (k, name) in ["sigma_v", "sigma_theta", "sigma_beta"].into_iter().enumerate() {
                if steps.iter().all(|s| s.3[k].is_some()) {
                    m[name] = json!(steps.iter().map(|s| s.3[k]).collect::<Vec<_>>());
                }
            }
            if steps.iter().all(|s| s.4.is_some()) {
                m["dt"] = json!(steps.iter().map(|s| s.4).collect::<Vec<_>>());
            }
            m.to_string()
        }
    }
}

/// The end (exclusive) of the message that starts at `from`: a fix alone, else steps up to the
/// next fix, `batch`, and (when paced) those already due.
fn batch_end(items: &[Item], from: usize, batch: usize, due_until: usize) -> usize {
    if matches!(items[from], Item::Fix { .. }) {
        return from + 1;
    }
    let mut to = from + 1;
    while to < items.len() && to - from < batch && to < due_until && matches!(items[to], Item::Step { .. }) {
        to += 1;
    }
    to
}

/// Why a connect failed: worth another try (the network, a full or briefly unavailable
/// server), or not (the server refused this start for good: trying again would be refused
/// again).
#[derive(Debug)]
enum ConnectError {
    Transient(String),
    Refused(String),
}

/// The stream's `error` codes of a start that can succeed later; any other refusal is
/// permanent (`config_mismatch`: the vehicle has a session of another configuration;
/// `invalid_field`: the start itself is wrong).
const TRANSIENT_START_ERRORS: [&str; 2] = ["too_many_sessions", "store_unavailable"];

/// Connect, start (or resume) the vehicle's session; the seq to send next.
async fn connect(config: &ReplayConfig) -> Result<(Socket, u64), ConnectError> {
    let transient = ConnectError::Transient;
    let (mut ws, _) = tokio_tungstenite::connect_async(config.url.as_str())
        .await
        .map_err(|e| ConnectError::Transient(format!("{}: {e}", config.url)))?;
    let start = json!({
        "type": "start", "vehicle_id": config.vehicle_id, "noise": config.noise, "models": config.models,
        "initial_heading": config.initial_heading, "report_every": 1_000_000_000u64,
    });
    ws.send(Message::text(start.to_string())).await.map_err(|e| transient(e.to_string()))?;
    loop {
        match ws.next().await {
            Some(Ok(Message::Text(t))) => {
                let v: Value = serde_json::from_str(&t).map_err(|e| transient(e.to_string()))?;
                match v["type"].as_str() {
                    Some("started") => return Ok((ws, v["seq"].as_u64().unwrap_or(0) + 1)),
                    Some("error") => {
                        let code = v["code"].as_str().unwrap_or("");
                        let why = format!(
                            "the server refused the start of {} ({code}): {}",
                            config.vehicle_id,
                            v["detail"].as_str().unwrap_or("")
                        );
                        return Err(if TRANSIENT_START_ERRORS.contains(&code) {
                            ConnectError::Transient(why)
                        } else {
                            ConnectError::Refused(why)
                        });
                    }
                    _ => continue,
                }
            }
            Some(Ok(_)) => continue,
            Some(Err(e)) => return Err(transient(e.to_string())),
            None => return Err(transient("the server closed the connection".into())),
        }
    }
}

/// Stream `items` to the server, resuming after disconnects; `progress(sent, total)` is called
/// after each message.
pub async fn replay(
    items: &[Item],
    config: &ReplayConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<ReplaySummary, String> {
    let started = Instant::now();
    let mut summary = ReplaySummary::default();
    let mut dropped = false;
    let mut failures = 0u32;
    let total = items.len();
    'connection: loop {
        let (ws, next_seq) = match connect(config).await {
            Ok(c) => c,
            // Asking again would be refused again: say so now.
            Err(ConnectError::Refused(why)) => return Err(format!("{why} (not retried)")),
            Err(ConnectError::Transient(e)) => {
                failures += 1;
                if failures > config.max_reconnects {
                    return Err(format!("giving up after {failures} failed connects: {e}"));
                }
                tokio::time::sleep(Duration::from_millis(100 * u64::from(failures.min(20)))).await;
                continue;
            }
        };
        let (mut sink, mut source) = ws.split();
        let mut at = (next_seq - 1) as usize;
        // Replies confirm through `confirmed`; stop when the last item is confirmed.
        let mut confirmed = at;
        loop {
            if confirmed >= total {
                let _ = sink.send(Message::Close(None)).await;
                break 'connection;
            }
            if let Some(k) = config.drop_after.filter(|&k| !dropped && at >= k) {
                // A forced disconnect: no close frame, as when the radio link drops.
                let _ = k;
                dropped = true;
                drop(sink);
                drop(source);
                summary.reconnects += 1;
                continue 'connection;
            }
            let elapsed = started.elapsed().as_secs_f64();
            let pace = (config.items_per_second > 0.0).then_some(config.items_per_second);
            let due_until = match (&config.schedule, pace) {
                (Some(due), _) => due.partition_point(|&d| d <= elapsed),
                (None, Some(rate)) => (elapsed * rate) as usize + 1,
                (None, None) => usize::MAX,
            };
            let sendable = at < total && at < due_until;
            let wait = match (&config.schedule, pace) {
                _ if sendable || at >= total => Duration::from_secs(30),
                (Some(due), _) => Duration::from_secs_f64((due[at] - elapsed).max(0.0)),
                (None, Some(rate)) => Duration::from_secs_f64(((at as f64) / rate - elapsed).max(0.0)),
                (None, None) => Duration::from_secs(30),
            };
            tokio::select! {
                biased;
                frame = source.next() => match frame {
                    Some(Ok(Message::Text(t))) => {
                        let v: Value = serde_json::from_str(&t).map_err(|e| e.to_string())?;
                        match v["type"].as_str() {
                            Some("moments") => {
                                confirmed = confirmed.max(v["seq"].as_u64().unwrap_or(0) as usize);
                                summary.last_moments = Some(v);
                            }
                            Some("ack") => {
                                confirmed = confirmed.max(v["seq"].as_u64().unwrap_or(0) as usize);
                                if v["duplicate"] == true {
                                    summary.duplicates += 1;
                                }
                            }
                            Some("alert") | Some("localization_alert") | Some("miscalibrated") => summary.alerts += 1,
                            Some("fix_ack") => summary.last_fix_ack = Some(v),
                            Some("error") if v["code"] == "seq_gap" => {
                                // Resume where the server says.
                                at = v["expected"].as_u64().map_or(at, |s| (s - 1) as usize);
                            }
                            Some("error") => return Err(format!("the server refused a message: {}", v["detail"])),
                            _ => {}
                        }
                    }
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => {
                        summary.reconnects += 1;
                        failures += 1;
                        if failures > config.max_reconnects {
                            return Err(format!("giving up after {failures} disconnects"));
                        }
                        continue 'connection;
                    }
                    Some(Ok(_)) => {}
                },
                _ = tokio::time::sleep(wait), if !sendable => {}
                result = async {
                    let to = batch_end(items, at, config.batch.max(1), due_until);
                    sink.send(Message::text(message(items, at, to))).await.map(|_| to)
                }, if sendable => match result {
                    Ok(to) => {
                        at = to;
                        failures = 0;
                        progress(at, total);
                    }
                    Err(_) => {
                        summary.reconnects += 1;
                        continue 'connection;
                    }
                },
            }
        }
    }
    summary.steps = items.iter().filter(|i| matches!(i, Item::Step { .. })).count() as u64;
    summary.fixes = total as u64 - summary.steps;
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// `driftcast replay`.
pub fn run_replay(args: ReplayArgs) -> Result<(), String> {
    let trajectory = args.read.trajectory(&args.file)?;
    if args.fix_every > 0 && trajectory.reference.is_none() {
        return Err(format!("{}: --fix-every needs a reference track, and the file has none", args.file.display()));
    }
    if !(args.rate > 0.0 && args.rate.is_finite() && args.speed >= 0.0 && args.speed.is_finite()) {
        return Err("--rate must be above 0 and --speed at least 0".into());
    }
    let noise = args.noise.spec(NoiseSpec::default().distribution);
    let initial_heading = trajectory.initial_heading.unwrap_or(0.0);
    let items = items(&trajectory, initial_heading, args.fix_every);
    // A bag (or any file with times) is paced by its own clock: a step is due at its end time
    // over --speed, a fix with the step before it. Without times, at --rate; fixes take no time.
    let schedule = match (&trajectory.t, args.speed > 0.0) {
        (Some(t), true) => Some(schedule(&items, t, args.speed)),
        _ => None,
    };
    let config = ReplayConfig {
        url: args.url.clone(),
        vehicle_id: args.vehicle_id.clone(),
        noise,
        models: args.models.clone(),
        initial_heading,
        items_per_second: args.rate * args.speed,
        schedule,
        batch: args.batch,
        max_reconnects: args.max_reconnects,
        drop_after: None,
    };
    let runtime = tokio::runtime::Runtime::new().map_err(|e| e.to_string())?;
    let quiet = args.quiet;
    let mut last_print = Instant::now() - Duration::from_secs(1);
    let summary = runtime.block_on(replay(&items, &config, |sent, total| {
        if !quiet && (last_print.elapsed() >= Duration::from_millis(200) || sent == total) {
            last_print = Instant::now();
            let width = 30;
            let filled = sent * width / total.max(1);
            eprint!("\r[{}{}] {sent}/{total}", "#".repeat(filled), " ".repeat(width - filled));
        }
    }))?;
    if !quiet {
        eprintln!();
    }
    println!(
        "{}: {} steps and {} fixes as {} in {:.1} s; {} reconnects, {} duplicates, {} alerts",
        args.file.display(),
        summary.steps,
        summary.fixes,
        args.vehicle_id,
        summary.seconds,
        summary.reconnects,
        summary.duplicates,
        summary.alerts
    );
    if let Some(m) = &summary.last_moments {
        for (model, mm) in m["models"].as_object().into_iter().flatten() {
            println!(
                "  {model}: semi-major {} m at seq {}, long radius {} m, lateral {} m ({}, {})",
                mm["ellipse"]["semi_major"],
                m["seq"],
                mm["localization"]["long_radius"],
                mm["localization"]["lateral"],
                mm["localization"]["long_radius_level"],
                mm["localization"]["lateral_level"]
            );
        }
    }
    if let Some(ack) = &summary.last_fix_ack {
        for (model, score) in ack["models"].as_object().into_iter().flatten() {
            let c = &score["coverage"];
            println!(
                "  {model}: {} of {} scored fixes inside the {} ellipse (an honest model: {:.2}–{:.2} of them), \
                 mean NEES {} (honest: 2){}",
                c["inside"],
                c["fixes"],
                c["confidence"],
                c["honest_band"][0].as_f64().unwrap_or(0.0),
                c["honest_band"][1].as_f64().unwrap_or(1.0),
                c["mean_nees"],
                if c["miscalibrated"] == true { "; MISCALIBRATED" } else { "" }
            );
        }
    }
    Ok(())
}
