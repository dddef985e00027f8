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
    /// Send a fix from the reference track after every k steps (0: none). Only where the
    /// recording has a usable fix: none is made up across its outages.
    #[arg(long, default_value_t = 0)]
    pub fix_every: usize,
    /// sd (rad) of the heading each fix sends. A fix carries the odometry's own heading (a GPS
    /// gives none), whose error is what the odometry accumulated; by default its sd is that
    /// dead-reckoned sd, from the noise (docs/math.md, "Replay's fixes"). Give a value when the
    /// vehicle's heading is known better at a fix (a dual-antenna GPS, a compass).
    #[arg(long)]
    pub fix_heading_sd: Option<f64>,
    /// Alert when the exact model's 95 % ellipse grows past this radius (m).
    #[arg(long)]
    pub alert_radius: Option<f64>,
    /// Alert when the vehicle drives this far (m) on dead reckoning alone since its last fix.
    #[arg(long)]
    pub alert_distance: Option<f64>,
    /// Ask for the Autoware-style localization alerts (long radius 1.2/1.5 m, lateral
    /// 0.25/0.3 m at 3 sd), and report the time spent at warn and error.
    #[arg(long)]
    pub localization: bool,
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
    Step { v: f64, theta: f64, beta: f64, sigmas: [Option<f64>; 3], dt: Option<f64> },
    Fix {
        x: f64,
        y: f64,
        heading: f64,
        /// sd of the heading (rad).
        heading_sd: f64,
        var: f64,
    },
}

/// The sd of the heading each fix sends.
#[derive(Debug, Clone, PartialEq)]
pub enum FixHeadingSd {
    /// One value for every fix.
    Given(f64),
    /// Entry i after step i: the odometry's own heading's sd ([`dead_reckoned_heading_sd`]).
    DeadReckoned(Vec<f64>),
}

/// The sd (rad) of the odometry's own heading after each step: the heading error is the sum of
/// the increments' errors (docs/math.md §2), so its variance is the initial heading's plus every
/// step's σ_θ² (with the yaw-rate noise density over the step's time), plus (σ_b·t)² for a
/// yaw-rate bias of sd σ_b. A fix that sends this heading does not correct it: the error the
/// odometry has accumulated stays, and the fix says how large it is.
pub fn dead_reckoned_heading_sd(t: &Trajectory, noise: &NoiseSpec, initial_sd: f64) -> Result<Vec<f64>, String> {
    let model = noise.resolve(t.has_time()).map_err(|e| format!("{}: {}", e.pointer, e.message))?;
    let bias_sd = noise.systematic().yaw_rate_bias_sd;
    let mut var = initial_sd * initial_sd;
    let mut elapsed = 0.0;
    Ok((0..t.len())
        .map(|i| {
            let raw = t.step(i);
            let (step, sd) = model.step(&raw, &t.noise(i, &model.base));
            var += sd.sigma_theta * sd.sigma_theta;
            elapsed += step.dt;
            (var + (bias_sd * elapsed).powi(2)).sqrt()
        })
        .collect())
}

/// The steps of `t` with a fix from its reference after every `fix_every` steps, where the
/// reference has one (no fix is sent from an outage's placeholder), with the fix's own
/// position covariance. The fix's heading is the odometry's own (initial heading plus the
/// increments): a GPS gives no heading; its sd is `heading_sd`'s.
pub fn items(t: &Trajectory, initial_heading: f64, fix_every: usize, heading_sd: &FixHeadingSd) -> Vec<Item> {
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
            let heading_sd = match heading_sd {
                FixHeadingSd::Given(sd) => *sd,
                FixHeadingSd::DeadReckoned(sd) => sd[i],
            };
            out.push(Item::Fix { x: r.x[i + 1], y: r.y[i + 1], heading, heading_sd, var });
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

/// How a replay went (as far as it went, when it gave up).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplaySummary {
    /// Steps and fixes sent, and the server confirmed.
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
    /// The largest semi-major axis (m) of the lead model's ellipse the server reported (in
    /// moments and alerts; moments come at least before every fix, where the ellipse peaks).
    pub peak_semi_major: Option<f64>,
    /// The lead model's localization level changes (`localization_alert`s), in order: the seq
    /// and the worse of its long-radius and lateral levels.
    pub level_changes: Vec<(u64, String)>,
    pub seconds: f64,
}

impl ReplaySummary {
    /// Seconds spent at each level other than ok, by the clock `time_of_seq` (the time at the
    /// end of the item of that seq), up to `end` s: `(warn, error)`.
    pub fn time_at_levels(&self, time_of_seq: impl Fn(u64) -> f64, end: f64) -> (f64, f64) {
        let (mut warn, mut error) = (0.0, 0.0);
        for (k, (seq, level)) in self.level_changes.iter().enumerate() {
            let until = self.level_changes.get(k + 1).map_or(end, |(next, _)| time_of_seq(*next));
            let span = (until - time_of_seq(*seq)).max(0.0);
            match level.as_str() {
                "warn" => warn += span,
                "error" => error += span,
                _ => {}
            }
        }
        (warn, error)
    }
}

/// A replay that stopped before its end: why, and what it had done.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayFailure {
    pub why: String,
    pub summary: ReplaySummary,
}

impl std::fmt::Display for ReplayFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.why)
    }
}

/// What a replay sends and how.
#[derive(Debug, Clone)]
pub struct ReplayConfig {
    pub url: String,
    pub vehicle_id: String,
    pub noise: NoiseSpec,
    pub models: Vec<ModelKind>,
    pub initial_heading: f64,
    /// The start's `alert` (radius, distance since the last fix), if any.
    pub alert: Option<Value>,
    /// Whether the start asks for the localization alerts.
    pub localization: bool,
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
        Item::Fix { x, y, heading, heading_sd, var } => json!({
            "type": "fix", "seq": from + 1, "x": x, "y": y, "heading": heading, "heading_sd": heading_sd,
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
    let mut start = json!({
        "type": "start", "vehicle_id": config.vehicle_id, "noise": config.noise, "models": config.models,
        "initial_heading": config.initial_heading, "report_every": 1_000_000_000u64,
    });
    if let Some(alert) = &config.alert {
        start["alert"] = alert.clone();
    }
    if config.localization {
        start["localization"] = json!({});
    }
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
) -> Result<ReplaySummary, ReplayFailure> {
    let started = Instant::now();
    let mut summary = ReplaySummary::default();
    let mut dropped = false;
    let mut failures = 0u32;
    let total = items.len();
    // The model alerts and the fleet view follow (the session's lead: exact if running).
    let lead = config.models.iter().find(|&&m| m == ModelKind::Exact).or(config.models.first()).copied();
    let lead = lead.map_or("", ModelKind::name);
    // Items the server confirmed, for the summary of a replay that gives up.
    let mut confirmed = 0usize;
    let fail = |why: String, summary: ReplaySummary, confirmed: usize| ReplayFailure {
        why,
        summary: finish(summary, &items[..confirmed.min(total)], started),
    };
    'connection: loop {
        let (ws, next_seq) = match connect(config).await {
            Ok(c) => c,
            // Asking again would be refused again: say so now.
            Err(ConnectError::Refused(why)) => return Err(fail(format!("{why} (not retried)"), summary, confirmed)),
            Err(ConnectError::Transient(e)) => {
                failures += 1;
                if failures > config.max_reconnects {
                    return Err(fail(format!("giving up after {failures} failed connects: {e}"), summary, confirmed));
                }
                tokio::time::sleep(Duration::from_millis(100 * u64::from(failures.min(20)))).await;
                continue;
            }
        };
        let (mut sink, mut source) = ws.split();
        let mut at = (next_seq - 1) as usize;
        // Replies confirm through `confirmed`; stop when the last item is confirmed.
        confirmed = at;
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
                        let v: Value = match serde_json::from_str(&t) {
                            Ok(v) => v,
                            Err(e) => return Err(fail(format!("the server sent what is not JSON: {e}"), summary, confirmed)),
                        };
                        match v["type"].as_str() {
                            Some("moments") => {
                                confirmed = confirmed.max(v["seq"].as_u64().unwrap_or(0) as usize);
                                peak(&mut summary, v["models"][lead]["ellipse"]["semi_major"].as_f64());
                                summary.last_moments = Some(v);
                            }
                            Some("ack") => {
                                confirmed = confirmed.max(v["seq"].as_u64().unwrap_or(0) as usize);
                                if v["duplicate"] == true {
                                    summary.duplicates += 1;
                                }
                            }
                            Some("alert") => {
                                summary.alerts += 1;
                                peak(&mut summary, v["semi_major"].as_f64());
                            }
                            Some("localization_alert") => {
                                summary.alerts += 1;
                                let worst = ["error", "warn"]
                                    .into_iter()
                                    .find(|l| v["long_radius_level"] == *l || v["lateral_level"] == *l)
                                    .unwrap_or("ok");
                                summary.level_changes.push((v["seq"].as_u64().unwrap_or(0), worst.to_owned()));
                            }
                            Some("distance_alert") | Some("miscalibrated") => summary.alerts += 1,
                            Some("fix_ack") => summary.last_fix_ack = Some(v),
                            Some("error") if v["code"] == "seq_gap" => {
                                // Resume where the server says.
                                at = v["expected"].as_u64().map_or(at, |s| (s - 1) as usize);
                            }
                            Some("error") => {
                                let why = format!("the server refused a message: {}", v["detail"]);
                                return Err(fail(why, summary, confirmed));
                            }
                            _ => {}
                        }
                    }
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => {
                        summary.reconnects += 1;
                        failures += 1;
                        if failures > config.max_reconnects {
                            return Err(fail(format!("giving up after {failures} disconnects"), summary, confirmed));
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
    Ok(finish(summary, items, started))
}

/// The counts and time of a summary whose replay confirmed `done`.
fn finish(mut summary: ReplaySummary, done: &[Item], started: Instant) -> ReplaySummary {
    summary.steps = done.iter().filter(|i| matches!(i, Item::Step { .. })).count() as u64;
    summary.fixes = done.len() as u64 - summary.steps;
    summary.seconds = started.elapsed().as_secs_f64();
    summary
}

/// Keep the largest semi-major axis seen.
fn peak(summary: &mut ReplaySummary, semi_major: Option<f64>) {
    if let Some(a) = semi_major {
        summary.peak_semi_major = Some(summary.peak_semi_major.map_or(a, |p| p.max(a)));
    }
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
    for (flag, value) in [
        ("--fix-heading-sd", args.fix_heading_sd),
        ("--alert-radius", args.alert_radius),
        ("--alert-distance", args.alert_distance),
    ] {
        if value.is_some_and(|v| !(v.is_finite() && v >= 0.0) || (flag != "--fix-heading-sd" && v == 0.0)) {
            return Err(format!("{flag} must be a finite number above 0 (an sd may be 0)"));
        }
    }
    let noise = args.noise.spec(NoiseSpec::default().distribution);
    let initial_heading = trajectory.initial_heading.unwrap_or(0.0);
    let heading_sd = match args.fix_heading_sd {
        Some(sd) => FixHeadingSd::Given(sd),
        None => FixHeadingSd::DeadReckoned(
            dead_reckoned_heading_sd(&trajectory, &noise, 0.0).map_err(|e| format!("the noise: {e}"))?,
        ),
    };
    let items = items(&trajectory, initial_heading, args.fix_every, &heading_sd);
    // A bag (or any file with times) is paced by its own clock: a step is due at its end time
    // over --speed, a fix with the step before it. Without times, at --rate; fixes take no time.
    let schedule = match (&trajectory.t, args.speed > 0.0) {
        (Some(t), true) => Some(schedule(&items, t, args.speed)),
        _ => None,
    };
    let alert = (args.alert_radius.is_some() || args.alert_distance.is_some()).then(|| {
        let mut alert = json!({});
        if let Some(r) = args.alert_radius {
            alert["radius_m"] = json!(r);
        }
        if let Some(d) = args.alert_distance {
            alert["max_distance_m"] = json!(d);
        }
        alert
    });
    let config = ReplayConfig {
        url: args.url.clone(),
        vehicle_id: args.vehicle_id.clone(),
        noise,
        models: args.models.clone(),
        initial_heading,
        alert,
        localization: args.localization,
        items_per_second: args.rate * args.speed,
        schedule,
        batch: args.batch,
        max_reconnects: args.max_reconnects,
        drop_after: None,
    };
    let runtime = tokio::runtime::Runtime::new().map_err(|e| e.to_string())?;
    let quiet = args.quiet;
    let mut last_print = Instant::now() - Duration::from_secs(1);
    let outcome = runtime.block_on(replay(&items, &config, |sent, total| {
        if !quiet && (last_print.elapsed() >= Duration::from_millis(200) || sent == total) {
            last_print = Instant::now();
            let width = 30;
            let filled = sent * width / total.max(1);
            eprint!("\r[{}{}] {sent}/{total}", "#".repeat(filled), " ".repeat(width - filled));
        }
    }));
    if !quiet {
        eprintln!();
    }
    let (summary, failure) = match outcome {
        Ok(summary) => (summary, None),
        Err(ReplayFailure { why, summary }) => (summary, Some(why)),
    };
    // The summary is written also when the replay gave up: what was scored still counts. A
    // closed stdout (`| head`) ends the summary, not the process.
    let mut text = String::new();
    write_summary(&mut text, &args, &trajectory, &items, &summary, &heading_sd, failure.is_some());
    {
        use std::io::Write;
        let _ = std::io::stdout().lock().write_all(text.as_bytes());
    }
    match failure {
        Some(why) => Err(why),
        None => Ok(()),
    }
}

/// The time (s from the start of the recording, or at `--rate`) at the end of the item of each
/// seq: a fix at the time of the step before it.
fn item_times(items: &[Item], trajectory: &Trajectory, rate: f64) -> Vec<f64> {
    let mut steps = 0usize;
    items
        .iter()
        .map(|item| {
            if matches!(item, Item::Step { .. }) {
                steps += 1;
            }
            match &trajectory.t {
                Some(t) => t[steps] - t[0],
                None => steps as f64 / rate,
            }
        })
        .collect()
}

/// The summary `driftcast replay` prints on stdout.
fn write_summary(
    out: &mut String,
    args: &ReplayArgs,
    trajectory: &Trajectory,
    items: &[Item],
    summary: &ReplaySummary,
    heading_sd: &FixHeadingSd,
    gave_up: bool,
) {
    use std::fmt::Write;
    let _ = writeln!(
        out,
        "{}: {} steps and {} fixes as {} in {:.1} s{}; {} reconnects, {} duplicates, {} alerts",
        args.file.display(),
        summary.steps,
        summary.fixes,
        args.vehicle_id,
        summary.seconds,
        if gave_up { " before it gave up" } else { "" },
        summary.reconnects,
        summary.duplicates,
        summary.alerts
    );
    if let Some(r) = trajectory.reference.as_ref().filter(|_| args.fix_every > 0) {
        let heading = match heading_sd {
            FixHeadingSd::Given(sd) => format!("heading sd {sd} rad (--fix-heading-sd)"),
            FixHeadingSd::DeadReckoned(_) => "heading sd the odometry's own, dead-reckoned".to_owned(),
        };
        let _ = writeln!(
            out,
            "  fixes: one every {} steps where the recording has one ({} of {} points have none), {heading}",
            args.fix_every,
            r.no_fix_count(),
            r.x.len()
        );
    }
    if let Some(peak) = summary.peak_semi_major {
        let _ = writeln!(out, "  peak semi-major axis of the lead model's ellipse: {peak:.3} m");
    }
    if args.localization {
        let times = item_times(items, trajectory, args.rate);
        let done = (summary.steps + summary.fixes) as usize;
        let end = done.checked_sub(1).map_or(0.0, |k| times[k.min(times.len() - 1)]);
        let at = |seq: u64| times[(seq as usize).clamp(1, times.len()) - 1];
        let (warn, error) = summary.time_at_levels(at, end);
        let _ = writeln!(out, "  localization level: {warn:.1} s at warn, {error:.1} s at error (of {end:.1} s)");
    }
    if let Some(m) = &summary.last_moments {
        for (model, mm) in m["models"].as_object().into_iter().flatten() {
            let _ = writeln!(
                out,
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
            let _ = writeln!(
                out,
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
}
