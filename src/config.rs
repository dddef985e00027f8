//! Service configuration: one struct, every field a flag with an environment variable.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Args, ValueEnum};

/// How logs are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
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

    /// Largest request body accepted, in bytes.
    #[arg(long, env = "DRIFTCAST_MAX_BODY_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_body_bytes: usize,

    /// Most steps in one trajectory.
    #[arg(long, env = "DRIFTCAST_MAX_STEPS", default_value_t = 5_000_000)]
    pub max_steps: usize,

    /// Timeout for plain HTTP requests (not WebSockets), in seconds.
    #[arg(long, env = "DRIFTCAST_REQUEST_TIMEOUT_S", default_value_t = 120)]
    pub request_timeout_s: u64,

    /// Log format.
    #[arg(long, env = "DRIFTCAST_LOG_FORMAT", value_enum, default_value = "pretty")]
    pub log_format: LogFormat,
}

impl ServeConfig {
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
}
