//! The command line: `serve` (the default), `predict`, `openapi`, `validate`.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::builder::TypedValueParser as _;
use clap::{Args, Parser, Subcommand};

pub mod replay;
pub mod validation_doc;

use crate::config::ServeConfig;
use crate::formats::json::TrajectoryInput;
use crate::formats::{self, Format, OnBadTime, Plane};
use crate::honesty::{CalibrationOptions, WindowOptions};
use crate::model::{Distribution, InputKind, ModelKind};
use crate::predict::{self, predict, NoiseSpec};
use crate::wire::PredictionRequest;

/// driftcast — exact dead-reckoning error moments.
#[derive(Debug, Parser)]
#[command(version, about, args_conflicts_with_subcommands = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// `serve`'s options, so that `driftcast --addr …` works without the subcommand.
    #[command(flatten)]
    pub serve: ServeConfig,
}

// Parsed once per process: the size of the `Serve` variant (the whole configuration) costs
// nothing worth a box.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP/WebSocket service (the default).
    Serve(ServeConfig),
    /// Predict the error moments of a trajectory file, drive folder, bag or request JSON; CSV
    /// (or JSON) to stdout.
    Predict(PredictArgs),
    /// Print the OpenAPI document.
    Openapi,
    /// Stream a bag or trajectory file to a running server's /v1/stream, as a fleet logger.
    Replay(crate::cli::replay::ReplayArgs),
    /// Reproduce the paper's experiment: Monte Carlo vs the models on drives or any trajectory.
    Validate(ValidateArgs),
    /// Fit the noise to drives with a reference track (maximum likelihood over outage windows);
    /// JSON to stdout, whose noise is accepted by predict and evaluate --noise.
    Calibrate(CalibrateArgs),
    /// The honesty report: how often each model's ellipses hold the real error of outage windows.
    Evaluate(EvaluateArgs),
    /// A recording's GPS outages (real, or synthetic with --mask/--every): each dead-reckoned
    /// from the fix before it and scored against the fix after it; JSON to stdout, as
    /// `POST /v1/outages` answers.
    Outages(OutagesArgs),
    /// Probe a running server's `/healthz` (exit 0 if it answers 200, else 1); for container
    /// `HEALTHCHECK`s, where there is no curl.
    Healthcheck(HealthcheckArgs),
}

/// The sensor noise, shared by `predict`, `validate` and `evaluate`; an option left out keeps
/// the request file's value, else the default (the paper's Table 2, no other term).
#[derive(Debug, Args)]
pub struct NoiseArgs {
    /// sd of the distance error per step (m) [default: 0.01].
    #[arg(long)]
    pub sigma_v: Option<f64>,
    /// sd of the heading-increment error per step (rad) [default: 0.0005].
    #[arg(long)]
    pub sigma_theta: Option<f64>,
    /// sd of the slip-angle error per step (rad) [default: 0.005].
    #[arg(long)]
    pub sigma_beta: Option<f64>,
    /// White speed-noise density (m/√s): σ_v = N·√dt per step (needs time) [default: 0].
    #[arg(long)]
    pub speed_noise_density: Option<f64>,
    /// White yaw-rate noise density (rad/√s): σ_θ = N·√dt per step (needs time) [default: 0].
    #[arg(long)]
    pub yaw_rate_noise_density: Option<f64>,
    /// Distance-proportional speed noise: σ_v = k·|v| per step (sd per metre) [default: 0].
    #[arg(long)]
    pub sigma_v_per_m: Option<f64>,
    /// sd of the per-run speed scale factor k (measured distance (1 + k)·v) [default: 0].
    #[arg(long)]
    pub speed_scale_sd: Option<f64>,
    /// sd of the per-run yaw-rate bias b (rad/s; heading drifts by b·t; needs time) [default: 0].
    #[arg(long)]
    pub yaw_rate_bias_sd: Option<f64>,
    /// Known speed scale error s: distances are divided by 1 + s [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    pub speed_scale: Option<f64>,
    /// Known yaw-rate bias c (rad/s): c·dt is subtracted from each heading increment (needs
    /// time) [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    pub yaw_rate_bias: Option<f64>,
}

impl NoiseArgs {
    /// The defaults with the given options over them.
    pub fn spec(&self, distribution: Distribution) -> NoiseSpec {
        self.over(NoiseSpec { distribution, ..NoiseSpec::default() })
    }

    /// `base` (a request file's noise) with the given options over it.
    pub fn over(&self, base: NoiseSpec) -> NoiseSpec {
        NoiseSpec {
            sigma_v: self.sigma_v.unwrap_or(base.sigma_v),
            sigma_theta: self.sigma_theta.unwrap_or(base.sigma_theta),
            sigma_beta: self.sigma_beta.unwrap_or(base.sigma_beta),
            distribution: base.distribution,
            speed_noise_density: self.speed_noise_density.unwrap_or(base.speed_noise_density),
            yaw_rate_noise_density: self.yaw_rate_noise_density.unwrap_or(base.yaw_rate_noise_density),
            sigma_v_per_m: self.sigma_v_per_m.unwrap_or(base.sigma_v_per_m),
            speed_scale_sd: self.speed_scale_sd.unwrap_or(base.speed_scale_sd),
            yaw_rate_bias_sd: self.yaw_rate_bias_sd.unwrap_or(base.yaw_rate_bias_sd),
            speed_scale: self.speed_scale.unwrap_or(base.speed_scale),
            yaw_rate_bias: self.yaw_rate_bias.unwrap_or(base.yaw_rate_bias),
        }
    }
}

/// How to read an input: what `POST /v1/predictions` takes, from disk. FILE is a trajectory
/// file in any format, a KITTI drive folder, a ROS 2 bag (MCAP), or a JSON request exactly as
/// the API takes it (an object with `trajectory`), or just its trajectory.
///
/// Every command that reads a trajectory (`predict`, `validate`, `calibrate`, `evaluate`,
/// `replay`) flattens this one struct and reads through [`ReadArgs::request`], so that a read
/// option added here reaches all of them at once.
#[derive(Debug, Args)]
pub struct ReadArgs {
    /// The input's format; detected from the content when left out (a folder is a KITTI OXTS
    /// drive; a file starting with { is JSON; otherwise by its columns).
    #[arg(long, value_parser = format_parser())]
    pub format: Option<Format>,
    /// kitti_oxts: the drive's timestamps.txt, when FILE is the concatenated frame lines;
    /// kitti_poses: the sequence's times.txt (optional).
    #[arg(long)]
    pub timestamps: Option<PathBuf>,
    /// tum, euroc: a record whose time is not after the previous one is an error (default),
    /// dropped, or merged with a record of the same time; the count is reported.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(["error", "drop", "merge"])
        .try_map(|s| s.parse::<OnBadTime>()))]
    pub on_bad_time: Option<OnBadTime>,
    /// tum, euroc, kitti_poses: the ground plane; auto (default) takes the plane of largest
    /// extent and reports it.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(["auto", "xy", "xz", "yz"])
        .try_map(|s| s.parse::<Plane>()))]
    pub plane: Option<Plane>,
    /// A constant step rate (Hz) for an input without times (kitti_poses without its
    /// times.txt, JSON v/theta): windows are cut in seconds, and the time-based noise terms
    /// need time.
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// Refuse inputs with more steps than this.
    #[arg(long, default_value_t = 5_000_000)]
    pub max_steps: usize,
    /// For a ROS 2 bag (MCAP, recognised by its magic; --format is then ignored).
    #[command(flatten)]
    pub bag: crate::cli::replay::BagArgs,
}

impl ReadArgs {
    /// `path` as the request `POST /v1/predictions` would get: a request file as it is, any
    /// other input as its `trajectory` with the defaults. The read options given here override
    /// the file's.
    pub fn request(&self, path: &Path) -> Result<PredictionRequest, String> {
        // Said before anything else: a missing path is not a format question.
        for p in std::iter::once(path).chain(self.timestamps.as_deref()) {
            if !p.exists() {
                return Err(format!("no such file: {}", p.display()));
            }
        }
        let at = |e: String| format!("{}: {e}", path.display());
        let mut request = if crate::cli::replay::is_mcap_file(path) {
            let t = self.bag.read(path, self.max_steps)?;
            PredictionRequest::new(TrajectoryInput { decoded: Some(Box::new(t)), ..Default::default() })
        } else if path.is_dir() {
            if self.format.is_some_and(|f| f != Format::KittiOxts) {
                return Err(at(
                    "a folder is read as a KITTI OXTS drive; --format must be kitti_oxts or left out".into()
                ));
            }
            let t = formats::kitti_oxts::read_drive_dir(path).map_err(|e| e.to_string())?;
            PredictionRequest::new(TrajectoryInput {
                decoded: Some(Box::new(t)),
                decoded_format: Some(Format::KittiOxts),
                ..Default::default()
            })
        } else {
            let text = std::fs::read_to_string(path).map_err(|e| at(e.to_string()))?;
            let format = match self.format {
                Some(f) => f,
                None => formats::detect(&text).map_err(|e| at(format!("{e} (--format)")))?,
            };
            if format == Format::Json {
                let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| at(e.to_string()))?;
                if value.get("trajectory").is_some() {
                    serde_json::from_value(value)
                        .map_err(|e| at(format!("as a request for POST /v1/predictions: {e}")))?
                } else {
                    let t: TrajectoryInput =
                        serde_json::from_value(value).map_err(|e| at(format!("as a trajectory: {e}")))?;
                    PredictionRequest::new(t)
                }
            } else {
                let companion = self
                    .timestamps
                    .as_deref()
                    .map(|p| std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display())))
                    .transpose()?;
                if format == Format::KittiOxts && companion.is_none() {
                    return Err(at("kitti_oxts frame lines need --timestamps (or give the drive folder)".into()));
                }
                let (timestamps, times) =
                    if format == Format::KittiPoses { (None, companion) } else { (companion, None) };
                PredictionRequest::new(TrajectoryInput {
                    format: Some(format),
                    data: Some(text),
                    timestamps,
                    times,
                    ..Default::default()
                })
            }
        };
        if let Some(on_bad_time) = self.on_bad_time {
            request.on_bad_time = on_bad_time;
        }
        if let Some(plane) = self.plane {
            request.plane = plane;
        }
        if let Some(rate_hz) = self.rate_hz {
            if request.trajectory.decoded.is_some() {
                return Err(at("--rate-hz: a bag or a drive folder carries its own times; leave it out".into()));
            }
            request.trajectory.rate_hz = Some(rate_hz);
        }
        Ok(request)
    }

    /// The input at `path` as a validated trajectory, what reading did said on stderr: the
    /// reader of the commands that take no prediction options (`calibrate`, `evaluate`,
    /// `replay`), through [`Self::request`] as `predict` and `validate` read.
    pub fn trajectory(&self, path: &Path) -> Result<crate::formats::Trajectory, String> {
        let (trajectory, options) =
            self.request(path)?.into_parts(self.max_steps).map_err(|e| request_error(path, &e))?;
        if let Some(line) = read_summary(options.source()) {
            eprintln!("{}: {line}", path.display());
        }
        Ok(trajectory)
    }
}

/// A request's error as a command line says it: the input's, or an option's.
fn request_error(path: &Path, e: &crate::formats::json::FieldError) -> String {
    if e.pointer.ends_with("/rate_hz") {
        format!("{}: --rate-hz: {}", path.display(), e.message)
    } else if e.pointer.starts_with("/trajectory") || e.pointer.is_empty() {
        // The core names the request field; on the command line it is an option.
        let message = e.message.replace("set on_bad_time to", "set on_bad_time (--on-bad-time) to");
        format!("{}: {message}", path.display())
    } else {
        format!("option {}: {}", e.pointer.trim_start_matches('/').replace('/', "."), e.message)
    }
}

#[derive(Debug, Args)]
#[command(
    allow_negative_numbers = true,
    after_help = "Examples:\n  \
        driftcast validate ../shared/data/kitti-oxts/2011_10_03_drive_0027_sync --runs 100000 --seed 1\n  \
        driftcast validate tests/data/tum-freiburg1_xyz-groundtruth-head.txt --runs 20000 --every 1\n  \
        driftcast validate examples/requests/kitti-2011_09_26_drive_0001.json --models exact,paper --distribution uniform"
)]
pub struct ValidateArgs {
    /// Inputs, each read like the FILE of predict: a drive folder, a trajectory file in any format
    /// or a request JSON.
    #[arg(required = true)]
    pub drives: Vec<PathBuf>,
    /// Monte Carlo runs per input.
    #[arg(long, default_value_t = 100_000)]
    pub runs: u64,
    /// Seed of the Monte Carlo (the engine is deterministic for a seed).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Report every k-th step (and the last).
    #[arg(long, default_value_t = 10)]
    pub every: usize,
    /// Noise distribution of the simulated errors: gaussian, uniform or laplace [default: the
    /// request file's, else gaussian].
    #[arg(long)]
    pub distribution: Option<Distribution>,
    /// Comma-separated models to compare: exact, paper, linearized.
    #[arg(long, value_delimiter = ',', default_value = "exact,paper,linearized")]
    pub models: Vec<ModelKind>,
    #[command(flatten)]
    pub noise: NoiseArgs,
    #[command(flatten)]
    pub read: ReadArgs,
    /// Folder for one CSV per drive (step-by-step moments); none when absent.
    #[arg(long)]
    pub csv_dir: Option<PathBuf>,
}

/// `driftcast validate`: prints the Markdown table to stdout.
pub fn run_validate(args: ValidateArgs, out: &mut impl Write) -> Result<(), String> {
    let reports = validate_reports(&args)?;
    write!(out, "{}", crate::validate::markdown_table(&reports)).map_err(|e| e.to_string())
}

/// What `driftcast validate` computes: one report per input (also what `docs/validation.md` is
/// made of, `cli::validation_doc`).
pub fn validate_reports(args: &ValidateArgs) -> Result<Vec<crate::validate::DriveReport>, String> {
    if args.runs < 2 || args.every == 0 {
        return Err("--runs must be at least 2 and --every at least 1".into());
    }
    predict::validate_models(&args.models).map_err(|e| format!("option models: {}", e.message))?;
    let mut reports = Vec::new();
    for drive in &args.drives {
        let mut request = args.read.request(drive)?;
        request.noise = args.noise.over(request.noise);
        if let Some(d) = args.distribution {
            request.noise.distribution = d;
        }
        let (trajectory, options) = request.into_parts(args.read.max_steps).map_err(|e| request_error(drive, &e))?;
        let name = drive.file_name().map_or_else(|| drive.display().to_string(), |n| n.to_string_lossy().into_owned());
        if let Some(line) = read_summary(options.source()) {
            eprintln!("{name}: {line}");
        }
        let report = crate::validate::validate_drive(
            &name,
            &trajectory,
            *options.noise(),
            args.runs,
            args.seed,
            args.every,
            &args.models,
        )?;
        eprintln!("{name}: {} steps × {} runs in {:.1} s", report.steps, args.runs, report.seconds);
        if let Some(dir) = &args.csv_dir {
            std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
            crate::validate::write_csv(&report, &dir.join(format!("{name}.csv"))).map_err(|e| e.to_string())?;
        }
        reports.push(report);
    }
    Ok(reports)
}

#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// The server's address (an unspecified address such as 0.0.0.0 means this host).
    #[arg(long, env = "DRIFTCAST_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: std::net::SocketAddr,
    /// The path to probe.
    #[arg(long, default_value = "/healthz")]
    pub path: String,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
}

/// What `predict` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OutputFormat {
    /// One row per reported step, the CSV of `POST /v1/predictions` with `Accept: text/csv`:
    /// time, distance, nominal pose, reference and each model's moments and ellipse, units in
    /// the header (README, "CSV columns").
    Csv,
    /// The response body of POST /v1/predictions.
    Json,
}

#[derive(Debug, Args)]
// Headings and corrections are signed: `--initial-heading -1.57` is a value, not a flag.
#[command(
    allow_negative_numbers = true,
    after_help = "Examples:\n  \
        driftcast predict examples/requests/kitti-2011_09_26_drive_0001.json --every 10\n  \
        driftcast predict ../shared/data/kitti-oxts/2011_09_26_drive_0001_sync --models exact,paper --output-format json\n  \
        driftcast predict tests/data/tum-fr2_desk-groundtruth-repeated-time.txt --on-bad-time drop --plane xy --sigma-theta 0.001"
)]
pub struct PredictArgs {
    /// The input: a trajectory file in any format (detected from its content), a KITTI drive
    /// folder, a ROS 2 bag, or a request JSON as POST /v1/predictions takes it (the options
    /// given here override the request's).
    pub file: PathBuf,
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub noise: NoiseArgs,
    /// Noise distribution: gaussian, uniform or laplace [default: gaussian].
    #[arg(long)]
    pub distribution: Option<Distribution>,
    /// Comma-separated models: exact, paper, linearized [default: exact].
    #[arg(long, value_delimiter = ',')]
    pub models: Option<Vec<ModelKind>>,
    /// Whether the steps are the true path (reference) or the noisy measurements (measured)
    /// [default: reference].
    #[arg(long)]
    pub input: Option<InputKind>,
    /// Initial heading (rad) [default: the file's own (KITTI yaw, first pose), else 0].
    #[arg(long)]
    pub initial_heading: Option<f64>,
    /// sd of the initial heading error (rad, Gaussian) [default: 0].
    #[arg(long)]
    pub initial_heading_sd: Option<f64>,
    /// Report every k-th step (and the last) [default: 1].
    #[arg(long)]
    pub every: Option<usize>,
    /// Confidence of the error ellipses, in (0, 1) [default: 0.95].
    #[arg(long)]
    pub confidence: Option<f64>,
    /// What to write to stdout.
    #[arg(long, value_enum, default_value_t = OutputFormat::Csv)]
    pub output_format: OutputFormat,
}

/// `--format` takes the formats' own names; the core stays free of clap (docs/architecture.md).
fn format_parser() -> impl clap::builder::TypedValueParser<Value = Format> {
    clap::builder::PossibleValuesParser::new(Format::ALL.map(Format::name)).try_map(|name| name.parse::<Format>())
}

/// `driftcast healthcheck`: a plain HTTP/1.0 GET over a `TcpStream`, no runtime needed.
pub fn run_healthcheck(args: &HealthcheckArgs) -> Result<(), String> {
    use std::io::Read;
    let mut addr = args.addr;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr {
            std::net::SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
            std::net::SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
        });
    }
    let timeout = std::time::Duration::from_secs_f64(args.timeout_s.clamp(0.1, 60.0));
    let mut stream =
        std::net::TcpStream::connect_timeout(&addr, timeout).map_err(|e| format!("cannot connect to {addr}: {e}"))?;
    stream.set_read_timeout(Some(timeout)).map_err(|e| e.to_string())?;
    stream.set_write_timeout(Some(timeout)).map_err(|e| e.to_string())?;
    write!(stream, "GET {} HTTP/1.0\r\nHost: {addr}\r\nConnection: close\r\n\r\n", args.path)
        .map_err(|e| e.to_string())?;
    let mut head = [0u8; 64];
    let mut n = 0;
    while n < 12 {
        match stream.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) => return Err(format!("no answer from {addr}: {e}")),
        }
    }
    let status_line = String::from_utf8_lossy(&head[..n]);
    match status_line.split_whitespace().nth(1) {
        Some("200") => Ok(()),
        Some(code) => Err(format!("{addr}{} answered {code}", args.path)),
        None => Err(format!("{addr}{} sent no HTTP status line", args.path)),
    }
}

/// `driftcast predict`: the request the input makes, with the options over it, through the
/// same validation as `POST /v1/predictions`.
pub fn run_predict(args: PredictArgs, out: &mut impl Write) -> Result<(), String> {
    let mut request = args.read.request(&args.file)?;
    request.noise = args.noise.over(request.noise);
    if let Some(d) = args.distribution {
        request.noise.distribution = d;
    }
    if let Some(models) = args.models {
        request.models = models;
    }
    if let Some(input) = args.input {
        request.input = input;
    }
    if args.initial_heading.is_some() {
        request.initial_heading = args.initial_heading;
    }
    if let Some(sd) = args.initial_heading_sd {
        request.initial_heading_sd = sd;
    }
    if let Some(every) = args.every {
        request.every = every;
    }
    if let Some(confidence) = args.confidence {
        request.confidence = confidence;
    }
    let (trajectory, options) = request.into_parts(args.read.max_steps).map_err(|e| request_error(&args.file, &e))?;
    if let Some(line) = read_summary(options.source()) {
        eprintln!("{}: {line}", args.file.display());
    }
    let prediction = predict(&trajectory, &options);
    match args.output_format {
        OutputFormat::Csv => crate::predict::write_csv(&prediction, out).map_err(|e| e.to_string()),
        OutputFormat::Json => {
            serde_json::to_writer(&mut *out, &prediction).map_err(|e| e.to_string())?;
            writeln!(out).map_err(|e| e.to_string())
        }
    }
}

/// What reading an input did, for stderr (the CSV has no room for it): the format, the plane
/// and the records dropped or merged. `None` when there is nothing to say.
fn read_summary(source: &formats::ReadReport) -> Option<String> {
    let mut parts = Vec::new();
    if let Some(format) = source.format {
        parts.push(format!("read as {}", format.name()));
    }
    if let Some(plane) = source.plane {
        parts.push(format!("ground plane {}", plane.name()));
    }
    if source.dropped_records > 0 {
        parts.push(format!("{} record(s) dropped (on_bad_time drop)", source.dropped_records));
    }
    if source.merged_records > 0 {
        parts.push(format!("{} record(s) merged (on_bad_time merge)", source.merged_records));
    }
    (!parts.is_empty()).then(|| parts.join(", "))
}

/// The drives and window cutting shared by `calibrate` and `evaluate`.
#[derive(Debug, Args)]
pub struct HonestyArgs {
    /// Inputs with a reference track, each read like the FILE of predict: a drive folder, a
    /// trajectory file in any format, a bag or a request JSON.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub read: ReadArgs,
    /// Time between window starts (s) [default: each window's own length].
    #[arg(long)]
    pub stride: Option<f64>,
    /// The reference filter, off unless given: skip windows whose reference sd at an end is
    /// above this (m). Without it every window with a fix at both ends is scored, the
    /// reference's sd in its covariance; the report counts what the filter removed.
    #[arg(long)]
    pub max_reference_sd: Option<f64>,
    /// Skip windows whose path is shorter than this (m).
    #[arg(long, default_value_t = WindowOptions::default().min_distance_m)]
    pub min_distance: f64,
}

/// The drives of `files`, each read like the FILE of predict, as `calibrate`, `evaluate` and
/// `outages` read them.
fn read_drives(files: &[PathBuf], read: &ReadArgs) -> Result<Vec<crate::honesty::Drive>, String> {
    files
        .iter()
        .map(|path| {
            let trajectory = read.trajectory(path)?;
            let name = path.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into());
            crate::honesty::Drive::from_trajectory(name, trajectory, None, "").map_err(|e| {
                // The core names the request field; here it is the option.
                format!("{}: {}", path.display(), e.message.replace("give rate_hz", "give --rate-hz"))
            })
        })
        .collect()
}

impl HonestyArgs {
    fn drives(&self) -> Result<Vec<crate::honesty::Drive>, String> {
        read_drives(&self.files, &self.read)
    }

    fn windows(&self, lengths_s: Vec<f64>, reference_sd_m: f64) -> WindowOptions {
        WindowOptions {
            lengths_s,
            stride_s: self.stride,
            max_reference_sd_m: self.max_reference_sd,
            min_distance_m: self.min_distance,
            reference_sd_m,
        }
    }
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
        driftcast calibrate tests/data/kitti-oxts/2011_09_26_drive_0001_sync --window-lengths 2,5 > calibration.json\n  \
        driftcast calibrate tests/data/kitti-0001.mcap --odometry-topic /odom --reference-topic /gps/fix --window-lengths 2,5\n  \
        driftcast calibrate tests/data/tum-fr2_desk-groundtruth-repeated-time.txt --on-bad-time drop --window-lengths 0.1,0.2")]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub drives: HonestyArgs,
    /// Comma-separated window lengths (s) to fit on.
    #[arg(long, value_delimiter = ',', default_values_t = CalibrationOptions::default().windows.lengths_s)]
    pub window_lengths: Vec<f64>,
    /// Comma-separated terms to fit (default: sigma_v,sigma_theta,sigma_beta; also
    /// speed_noise_density, yaw_rate_noise_density, sigma_v_per_m, speed_scale_sd, yaw_rate_bias_sd).
    #[arg(long, value_delimiter = ',')]
    pub fit: Vec<String>,
    /// Estimate each drive's speed scale and yaw-rate bias from its reference first, fit the
    /// noise on the corrected steps, and list them under corrections (docs/math.md §7.7).
    #[arg(long)]
    pub estimate_corrections: bool,
}

/// `driftcast calibrate`: the calibration JSON to stdout.
pub fn run_calibrate(args: CalibrateArgs, out: &mut impl Write) -> Result<(), String> {
    let drives = args.drives.drives()?;
    let defaults = CalibrationOptions::default();
    let options = CalibrationOptions {
        fit: if args.fit.is_empty() { defaults.fit.clone() } else { args.fit },
        windows: args.drives.windows(args.window_lengths, 0.0),
        estimate_corrections: args.estimate_corrections,
        ..defaults
    };
    let result = crate::honesty::calibrate(&drives, &options).map_err(|e| honesty_option_error(&e))?;
    warn(&crate::honesty::warnings::meaningless_results(&drives, &result.noise));
    serde_json::to_writer_pretty(&mut *out, &result).map_err(|e| e.to_string())?;
    writeln!(out).map_err(|e| e.to_string())
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
        driftcast evaluate tests/data/kitti-oxts/2011_09_26_drive_0001_sync --noise calibration.json --window-lengths 2,5 --markdown\n  \
        driftcast evaluate tests/data/kitti-0001.mcap --odometry-topic /odom --reference-topic /gps/fix --window-lengths 2,5\n  \
        driftcast evaluate tests/data/kitti-poses-00-head.txt --rate-hz 10 --sigma-v 0.05 --window-lengths 2 --reference-sd 0.01")]
pub struct EvaluateArgs {
    #[command(flatten)]
    pub drives: HonestyArgs,
    /// A JSON file holding a noise object, or a driftcast calibrate output (its noise);
    /// overrides the --sigma-* options.
    #[arg(long)]
    pub noise: Option<PathBuf>,
    #[command(flatten)]
    pub sigmas: NoiseArgs,
    /// Comma-separated window lengths (s).
    #[arg(long, value_delimiter = ',', default_values_t = WindowOptions::default().lengths_s)]
    pub window_lengths: Vec<f64>,
    /// Comma-separated: exact, paper, linearized.
    #[arg(long, value_delimiter = ',', default_value = "exact,paper,linearized")]
    pub models: Vec<ModelKind>,
    /// sd of each reference coordinate (m) for files that give none; a calibration's
    /// reference_sd estimate is used when --noise is a calibration output.
    #[arg(long)]
    pub reference_sd: Option<f64>,
    /// Comma-separated ellipse levels whose coverage is counted, each in (0, 1).
    #[arg(long, value_delimiter = ',', default_values_t = crate::honesty::evaluate::LEVELS.to_vec())]
    pub levels: Vec<f64>,
    /// Print a Markdown table instead of JSON.
    #[arg(long)]
    pub markdown: bool,
}

/// A noise JSON file: a calibration output (its `noise` and `reference_sd`) or a bare noise.
pub fn read_noise_file(path: &Path) -> Result<(NoiseSpec, Option<f64>), String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let reference_sd = value.pointer("/estimates/reference_sd/value").and_then(serde_json::Value::as_f64);
    let noise = value.get("noise").cloned().unwrap_or(value);
    let noise: NoiseSpec = serde_json::from_value(noise).map_err(|e| format!("{}: noise: {e}", path.display()))?;
    noise.validate().map_err(|e| format!("{}: noise{}: {}", path.display(), e.pointer, e.message))?;
    Ok((noise, reference_sd))
}

/// A result's warnings, on stderr (stdout holds the answer).
fn warn(warnings: &[String]) {
    for w in warnings {
        eprintln!("driftcast: warning: {w}");
    }
}

fn honesty_option_error(e: &crate::honesty::HonestyError) -> String {
    let option = e.field.trim_start_matches('/').replace('_', "-");
    format!("{}: {}", if option.is_empty() { "input".into() } else { format!("option {option}") }, e.message)
}

/// `driftcast evaluate`: the report as JSON (or Markdown) to stdout.
pub fn run_evaluate(args: EvaluateArgs, out: &mut impl Write) -> Result<(), String> {
    let (noise, fitted_reference_sd) = match &args.noise {
        Some(path) => read_noise_file(path)?,
        None => (args.sigmas.spec(Distribution::Gaussian), None),
    };
    noise.validate().map_err(|e| format!("option {}: {}", e.pointer.trim_start_matches('/'), e.message))?;
    predict::validate_models(&args.models).map_err(|e| format!("option models: {}", e.message))?;
    let reference_sd = args.reference_sd.or(fitted_reference_sd).unwrap_or(0.0);
    let windows = args.drives.windows(args.window_lengths, reference_sd);
    let drives = args.drives.drives()?;
    let set = crate::honesty::cut_windows(&drives, &windows).map_err(|e| honesty_option_error(&e))?;
    crate::honesty::evaluate::validate_levels(&args.levels).map_err(|e| honesty_option_error(&e))?;
    let never = crate::cancel::CancelToken::never();
    let report =
        crate::honesty::evaluate::evaluate_at_levels_with(&drives, &set, &args.models, &noise, &args.levels, &never)
            .map_err(|e| e.to_string())?;
    warn(&crate::honesty::warnings::meaningless_results(&drives, &noise));
    if args.markdown {
        write!(out, "{}", crate::honesty::evaluate::markdown_table(&report)).map_err(|e| e.to_string())
    } else {
        serde_json::to_writer_pretty(&mut *out, &report).map_err(|e| e.to_string())?;
        writeln!(out).map_err(|e| e.to_string())
    }
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
    driftcast outages tests/data/kitti-oxts/2011_09_26_drive_0093_sync.oxts.txt \
      --timestamps tests/data/kitti-oxts/2011_09_26_drive_0093_sync.timestamps.txt\n  \
    driftcast outages tests/data/kitti-oxts/2011_09_26_drive_0001_sync --mask 2:3,6:4 --min-s 2\n  \
    driftcast outages drive.mcap --every 60 --duration 10 --models exact")]
pub struct OutagesArgs {
    /// Recordings with a reference track, each read like the FILE of predict: a drive folder, a
    /// trajectory file in any format, a bag or a request JSON.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub read: ReadArgs,
    /// A JSON file holding a noise object, or a `driftcast calibrate` output (its `noise`);
    /// overrides the --sigma-* options.
    #[arg(long)]
    pub noise: Option<PathBuf>,
    #[command(flatten)]
    pub sigmas: NoiseArgs,
    /// Comma-separated: exact, paper, linearized.
    #[arg(long, value_delimiter = ',', default_value = "exact,paper,linearized")]
    pub models: Vec<ModelKind>,
    /// The shortest real outage reported (s).
    #[arg(long, default_value_t = crate::honesty::outages::DEFAULT_MIN_S, allow_negative_numbers = true)]
    pub min_s: f64,
    /// The ellipse level each re-acquisition error is checked against.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
    /// sd of each reference coordinate (m) for files that give none.
    #[arg(long)]
    pub reference_sd: Option<f64>,
    /// Synthetic outages, comma-separated START:DURATION in seconds from the start.
    #[arg(long, value_delimiter = ',', value_parser = mask_span, conflicts_with = "every")]
    pub mask: Vec<crate::wire::MaskSpanInput>,
    /// A synthetic outage of --duration every this many seconds.
    #[arg(long, requires = "duration")]
    pub every: Option<f64>,
    /// The length of each --every outage (s).
    #[arg(long, requires = "every")]
    pub duration: Option<f64>,
}

fn mask_span(text: &str) -> Result<crate::wire::MaskSpanInput, String> {
    let (start, duration) = text.split_once(':').ok_or("a span is START:DURATION (seconds)")?;
    let number = |s: &str| s.trim().parse::<f64>().map_err(|e| format!("{s:?}: {e}"));
    Ok(crate::wire::MaskSpanInput { start_s: number(start)?, duration_s: number(duration)? })
}

/// `driftcast outages`: the outage report as JSON to stdout, the request `POST /v1/outages`
/// would get made from the options.
pub fn run_outages(args: OutagesArgs, out: &mut impl Write) -> Result<(), String> {
    let (noise, fitted_reference_sd) = match &args.noise {
        Some(path) => read_noise_file(path)?,
        None => (args.sigmas.spec(Distribution::Gaussian), None),
    };
    noise.validate().map_err(|e| format!("option {}: {}", e.pointer.trim_start_matches('/'), e.message))?;
    predict::validate_models(&args.models).map_err(|e| format!("option models: {}", e.message))?;
    let request = crate::wire::OutageRequest {
        trajectories: Vec::new(),
        noise,
        models: args.models.clone(),
        min_s: args.min_s,
        confidence: args.confidence,
        reference_sd_m: args.reference_sd.or(fitted_reference_sd).unwrap_or(0.0),
        mask: (!args.mask.is_empty()).then(|| args.mask.clone()),
        every_s: args.every,
        duration_s: args.duration,
        rate_hz: None,
    };
    let options = request.options().map_err(|e| outage_option_error(&e))?;
    if args.read.timestamps.is_some() && args.files.len() > 1 {
        return Err("option --timestamps: goes with one FILE".into());
    }
    let drives = read_drives(&args.files, &args.read)?;
    let report =
        crate::honesty::outages(&drives, &options, &args.models, &noise).map_err(|e| outage_option_error(&e))?;
    serde_json::to_writer_pretty(&mut *out, &report).map_err(|e| e.to_string())?;
    writeln!(out).map_err(|e| e.to_string())
}

/// An outage option's error under its command-line name (`/mask/1/start_s` is --mask's second
/// span, `/every_s` is --every).
fn outage_option_error(e: &crate::honesty::HonestyError) -> String {
    let mut parts = e.field.trim_start_matches('/').split('/');
    let option = match parts.next().unwrap_or("") {
        "mask" => match parts.next() {
            Some(i) => format!("--mask (span {})", i.parse::<usize>().map_or(0, |i| i + 1)),
            None => "--mask".into(),
        },
        "every_s" => "--every".into(),
        "duration_s" => "--duration".into(),
        "min_s" => "--min-s".into(),
        "reference_sd_m" => "--reference-sd".into(),
        other => format!("--{}", other.replace('_', "-")),
    };
    format!("option {option}: {}", e.message)
}
