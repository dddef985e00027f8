//! Service configuration: one struct, every field a flag with an environment variable.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Args, ValueEnum};

/// How logs are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable text lines, coloured only when stdout is a terminal (plain in a file or pipe).
    Pretty,
    /// One JSON object per line, for log shippers.
    Json,
}

/// Configuration of `driftcast serve`. The embedded defaults start a working service.
#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// Address to listen on.
    #[arg(long, env = "DRIFTCAST_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,

    /// Folder for the job store (SQLite) and other state.
    #[arg(long, env = "DRIFTCAST_DATA_DIR", default_value = "./driftcast-data")]
    pub data_dir: PathBuf,

    /// Keep jobs in PostgreSQL instead of the embedded SQLite file (`postgres://user@host/db`):
    /// replicas given the same database share the jobs (any replica's workers take any job's
    /// blocks). Unset by default: the SQLite file in `--data-dir`, nothing else needed.
    #[arg(long, env = "DRIFTCAST_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,

    /// With `--database-url`: how long a replica's claim on a chunk of a job's blocks lasts
    /// without a heartbeat, in milliseconds; a dead replica's chunks are claimed again after it.
    #[arg(long, env = "DRIFTCAST_JOB_LEASE_MS", default_value_t = 3_000)]
    pub job_lease_ms: u64,

    /// Largest request body accepted, in bytes.
    #[arg(long, env = "DRIFTCAST_MAX_BODY_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_body_bytes: usize,

    /// Most steps in one trajectory.
    #[arg(long, env = "DRIFTCAST_MAX_STEPS", default_value_t = 5_000_000)]
    pub max_steps: usize,

    /// Timeout for plain HTTP requests (not WebSockets), in seconds.
    #[arg(long, env = "DRIFTCAST_REQUEST_TIMEOUT_S", default_value_t = 120)]
    pub request_timeout_s: u64,

    /// A connection must send a complete request head (request line and headers) within this
    /// many seconds, also while it idles between requests: a keep-alive connection that sends
    /// nothing for this long is closed.
    #[arg(long, env = "DRIFTCAST_HEADER_READ_TIMEOUT_S", default_value_t = 10)]
    pub header_read_timeout_s: u64,

    /// Most TCP connections served at once (WebSockets count after their upgrade only against
    /// their own caps); beyond it, a new connection is answered 503 and closed. Keep it below
    /// the process's open-file limit (`ulimit -n`).
    #[arg(long, env = "DRIFTCAST_MAX_CONNECTIONS", default_value_t = 768)]
    pub max_connections: usize,

    /// Most of those connections one client (one peer IP address; one /64 for IPv6) may hold;
    /// beyond it, its new connection replaces its own oldest idle one, or is answered 503.
    /// Default: a quarter of `--max-connections`, or all of it with `--trust-forwarded-for`
    /// (the peer is then the gateway, which must apply its own per-client limits).
    #[arg(long, env = "DRIFTCAST_MAX_CONNECTIONS_PER_CLIENT")]
    pub max_connections_per_client: Option<usize>,

    /// Most bytes the job store (SQLite) may take; past it, writes fail as on a full disk:
    /// submissions get 507 and `/readyz` turns 503. None by default (the disk is the limit).
    #[arg(long, env = "DRIFTCAST_STORE_MAX_BYTES")]
    pub store_max_bytes: Option<u64>,

    /// Ended jobs (succeeded, failed, cancelled) are deleted this many seconds after they
    /// ended; 0 keeps them until `DELETE /v1/jobs/{id}`.
    #[arg(long = "job-retention", env = "DRIFTCAST_JOB_RETENTION_S", default_value_t = 7 * 24 * 3600)]
    pub job_retention_s: u64,

    /// Memory that requests in flight with a large body may take, in bytes (1 GiB when unset):
    /// each `POST` to predictions, calibrations, evaluations, jobs and `/v1/bags/topics`
    /// reserves its route's multiple of its body size (at most what its working set takes:
    /// 32 × for predictions, calibrations and evaluations, 8 × for jobs, 2 × for bag topics)
    /// before it is read; a request that finds the budget spent gets 503 with
    /// `Retry-After: 1`. A single request larger than the whole budget runs alone.
    /// `--prediction-memory-budget-bytes` (`DRIFTCAST_PREDICTION_MEMORY_BUDGET_BYTES`), its
    /// name when it covered predictions only, is still read when this is not given.
    #[arg(long, env = "DRIFTCAST_MEMORY_BUDGET_BYTES")]
    pub memory_budget_bytes: Option<u64>,

    /// Deprecated: the old name of `--memory-budget-bytes`, read when that is not given (0:
    /// not given), so that existing deployments keep their budget.
    #[arg(long, env = "DRIFTCAST_PREDICTION_MEMORY_BUDGET_BYTES", default_value_t = 0)]
    pub prediction_memory_budget_bytes: u64,

    /// Most work one calibration or evaluation may take, in model steps (each outage window's
    /// steps, once per likelihood evaluation of a calibration's fit, or per model of an
    /// evaluation): estimated from the request before any work, and refused over this with 422
    /// naming the field that drives it (`/trajectories`, `/window_lengths_s`,
    /// `/windows/stride_s`). At some tens of nanoseconds a step, the default is about a minute
    /// of one core in the worst case the fit can take (it usually converges well before), and
    /// lets a calibration of a hundred 160 s drives at the default windows through.
    #[arg(long, env = "DRIFTCAST_MAX_WORK_UNITS", default_value_t = DEFAULT_MAX_WORK_UNITS)]
    pub max_work_units: u64,

    /// Log format: text lines (coloured only on a terminal) or JSON.
    #[arg(long, env = "DRIFTCAST_LOG_FORMAT", value_enum, default_value = "pretty")]
    pub log_format: LogFormat,

    /// Most Monte Carlo runs in one job.
    #[arg(long, env = "DRIFTCAST_MAX_RUNS", default_value_t = 1_000_000)]
    pub max_runs: u64,

    /// Most sample-steps (runs × steps) in one job.
    #[arg(long, env = "DRIFTCAST_MAX_SAMPLE_STEPS", default_value_t = 100_000_000_000)]
    pub max_sample_steps: u64,

    /// Jobs that may wait in the queue; beyond it, submissions get 429.
    #[arg(long, env = "DRIFTCAST_JOB_QUEUE", default_value_t = 16)]
    pub job_queue: usize,

    /// Jobs run at once (each already uses every core).
    #[arg(long, env = "DRIFTCAST_JOB_CONCURRENCY", default_value_t = 1)]
    pub job_concurrency: usize,

    /// Hosts a job's `callback_url` may point at (comma-separated); none by default, so the
    /// server cannot be made to reach arbitrary addresses.
    #[arg(long, env = "DRIFTCAST_CALLBACK_ALLOW_HOSTS", value_delimiter = ',')]
    pub callback_allow_hosts: Vec<String>,

    /// Let allow-listed host *names* resolve to private, loopback or link-local addresses
    /// (off: such a callback is not sent). An allow-listed IP literal is always reached as
    /// written. Callbacks never follow redirects.
    #[arg(long, env = "DRIFTCAST_CALLBACK_ALLOW_PRIVATE_ADDRESSES")]
    pub callback_allow_private_addresses: bool,

    /// WebSockets open at once, of every kind together (`/v1/stream`, `/v1/vehicles/events`,
    /// `/v1/jobs/{id}/events`); an upgrade beyond it gets 503 with `Retry-After: 1`. Each takes
    /// a file descriptor (and about 40 KiB): keep `ulimit -n` above this plus
    /// `--max-connections`.
    #[arg(long, env = "DRIFTCAST_MAX_SOCKETS", default_value_t = 4096)]
    pub max_sockets: usize,

    /// WebSocket streams: largest message (and frame) accepted, in bytes; larger closes 1009.
    #[arg(long, env = "DRIFTCAST_STREAM_MAX_MESSAGE_BYTES", default_value_t = 4 * 1024 * 1024)]
    pub stream_max_message_bytes: usize,

    /// WebSocket streams: most steps in one `steps` batch.
    #[arg(long, env = "DRIFTCAST_STREAM_MAX_BATCH", default_value_t = 100_000)]
    pub stream_max_batch: usize,

    /// WebSocket streams: most vehicle sessions (connected or resumable) at once; a `start`
    /// beyond it is refused and closed with 1013.
    #[arg(long, env = "DRIFTCAST_STREAM_MAX_SESSIONS", default_value_t = 10_000)]
    pub stream_max_sessions: usize,

    /// WebSocket streams: how long a disconnected vehicle's session stays resumable, in seconds.
    #[arg(long, env = "DRIFTCAST_STREAM_SESSION_TTL_S", default_value_t = 600)]
    pub stream_session_ttl_s: u64,

    /// WebSocket streams with `--database-url`: how often each replica checkpoints its changed
    /// vehicle sessions to PostgreSQL, in milliseconds; a logger keeps what it sent since the
    /// last `checkpointed` message (docs/deploy.md, "Vehicle sessions").
    #[arg(long, env = "DRIFTCAST_STREAM_CHECKPOINT_MS", default_value_t = 500,
          value_parser = clap::value_parser!(u64).range(10..=60_000))]
    pub stream_checkpoint_ms: u64,

    /// WebSockets: how long a client may leave its replies unread before it is closed with
    /// 1008 as a slow reader, in milliseconds.
    #[arg(long, env = "DRIFTCAST_STREAM_MAX_LAG_MS", default_value_t = 5_000)]
    pub stream_max_lag_ms: u64,

    /// WebSocket streams: interval between server pings, in milliseconds.
    #[arg(long, env = "DRIFTCAST_STREAM_PING_INTERVAL_MS", default_value_t = 20_000)]
    pub stream_ping_interval_ms: u64,

    /// WebSocket streams: a connection that sends nothing (not even a pong) for this long is
    /// closed with 1001, in milliseconds.
    #[arg(long, env = "DRIFTCAST_STREAM_IDLE_TIMEOUT_MS", default_value_t = 60_000)]
    pub stream_idle_timeout_ms: u64,

    /// Serve the web page at `/` from this folder instead of the copy built into the binary
    /// (for developing the page: edits show on reload).
    #[arg(long, env = "DRIFTCAST_STATIC_DIR")]
    pub static_dir: Option<PathBuf>,

    /// Origins allowed to call the API from a browser (comma-separated, e.g.
    /// `https://ops.example.com`; `*` allows any). None by default: no CORS headers are sent.
    #[arg(long, env = "DRIFTCAST_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,

    /// Behind a trusted gateway: take the client address for logs from `X-Forwarded-For`
    /// (or `Forwarded: for=`) instead of the TCP peer. Leave off when clients connect directly,
    /// since they can write those headers themselves.
    #[arg(long, env = "DRIFTCAST_TRUST_FORWARDED_FOR")]
    pub trust_forwarded_for: bool,

    /// API keys (comma-separated). When any are set (here or in `--api-keys-file`), the job and
    /// stream endpoints require `Authorization: Bearer <key>`. None by default: no auth.
    #[arg(long, env = "DRIFTCAST_API_KEYS", value_delimiter = ',', hide_env_values = true)]
    pub api_keys: Vec<ApiKey>,

    /// File with API keys, one per line (blank lines and `#` comments ignored), e.g. a mounted
    /// secret. Added to `--api-keys`.
    #[arg(long, env = "DRIFTCAST_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,

    /// Seconds a SIGTERM/SIGINT shutdown may take: in-flight requests finish and running jobs
    /// checkpoint within it, then the process exits regardless.
    #[arg(long, env = "DRIFTCAST_SHUTDOWN_DEADLINE_S", default_value_t = 20)]
    pub shutdown_deadline_s: u64,
}

/// An API key; its `Debug` output is redacted so that a logged configuration never shows it.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(pub String);

impl ApiKey {
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

impl std::str::FromStr for ApiKey {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self(s.trim().to_owned()))
    }
}

/// The memory budget when neither its flag nor its old name is given (1 GiB).
pub const DEFAULT_MEMORY_BUDGET_BYTES: u64 = 1 << 30;

/// The default `--max-work-units`.
pub const DEFAULT_MAX_WORK_UNITS: u64 = 2_000_000_000;

impl ServeConfig {
    /// The memory budget in bytes: `--memory-budget-bytes`, else its old name
    /// `--prediction-memory-budget-bytes`, else 1 GiB.
    pub fn memory_budget_bytes(&self) -> u64 {
        match (self.memory_budget_bytes, self.prediction_memory_budget_bytes) {
            (Some(bytes), _) => bytes,
            (None, 0) => DEFAULT_MEMORY_BUDGET_BYTES,
            (None, old) => old,
        }
    }

    /// The defaults, as `driftcast serve` with no flags and no environment would have them.
    pub fn defaults() -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            config: ServeConfig,
        }
        Wrapper::parse_from(["driftcast"]).config
    }

    /// Every configured API key: `--api-keys` plus the lines of `--api-keys-file`, blanks dropped.
    pub fn load_api_keys(&self) -> std::io::Result<Vec<ApiKey>> {
        let mut keys: Vec<ApiKey> = self.api_keys.iter().filter(|k| !k.0.is_empty()).cloned().collect();
        if let Some(path) = &self.api_keys_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
            keys.extend(
                text.lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !l.starts_with('#'))
                    .map(|l| ApiKey(l.to_owned())),
            );
        }
        Ok(keys)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> ServeConfig {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            config: ServeConfig,
        }
        Wrapper::parse_from(std::iter::once("driftcast").chain(args.iter().copied())).config
    }

    /// The memory budget covers every heavy route now, under a name that says so; the old,
    /// predictions-only name still sets it (deployments keep their budget), the new one wins.
    #[test]
    fn the_memory_budget_keeps_its_old_name() {
        assert_eq!(parse(&[]).memory_budget_bytes(), DEFAULT_MEMORY_BUDGET_BYTES);
        assert_eq!(parse(&["--prediction-memory-budget-bytes", "1234"]).memory_budget_bytes(), 1234);
        assert_eq!(parse(&["--memory-budget-bytes", "99"]).memory_budget_bytes(), 99);
        let both = parse(&["--memory-budget-bytes", "99", "--prediction-memory-budget-bytes", "1234"]);
        assert_eq!(both.memory_budget_bytes(), 99);
    }
}
