//! The driftcast binary: parse the command line, then serve (or run a one-shot command).

use clap::Parser;
use driftcast::cli::{run_healthcheck, run_predict, run_validate, Cli, Command};
use driftcast::config::{LogFormat, ServeConfig};

/// mimalloc returns the pages a burst of large requests freed to the system within seconds;
/// glibc's malloc kept them (RSS stayed at ~280 MB after the hostile-bag attack, against an 18 MB
/// plateau: docs/deploy.md, "Measured under attack (issue 28)").
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        None => serve(cli.serve),
        Some(Command::Serve(config)) => serve(config),
        Some(Command::Predict(args)) => run_predict(args, &mut std::io::stdout().lock()),
        Some(Command::Validate(args)) => run_validate(args, &mut std::io::stdout().lock()),
        Some(Command::Calibrate(args)) => driftcast::cli::run_calibrate(args, &mut std::io::stdout().lock()),
        Some(Command::Evaluate(args)) => driftcast::cli::run_evaluate(args, &mut std::io::stdout().lock()),
        Some(Command::Outages(args)) => driftcast::cli::run_outages(args, &mut std::io::stdout().lock()),
        Some(Command::Healthcheck(args)) => run_healthcheck(&args),
        Some(Command::Replay(args)) => driftcast::cli::replay::run_replay(args),
        Some(Command::Openapi) => {
            serde_json::to_string_pretty(&driftcast::api::openapi()).map(|s| println!("{s}")).map_err(|e| e.to_string())
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("driftcast: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn serve(config: ServeConfig) -> Result<(), String> {
    init_logging(config.log_format);
    let runtime = tokio::runtime::Runtime::new().map_err(|e| e.to_string())?;
    // `run` drains within the deadline less a second; the runtime gets the rest to wind down
    // (it would otherwise wait for blocking tasks, such as a job mid-segment, indefinitely).
    let deadline = std::time::Duration::from_secs(config.shutdown_deadline_s);
    let wind_down = deadline.saturating_sub(driftcast::server::drain_budget(config.shutdown_deadline_s));
    let result = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .map_err(|e| format!("cannot listen on {}: {e}", config.addr))?;
        tracing::info!(addr = %listener.local_addr().map_err(|e| e.to_string())?, "driftcast listening");
        driftcast::server::run(listener, config, driftcast::server::shutdown_signal()).await.map_err(|e| e.to_string())
    });
    runtime.shutdown_timeout(wind_down);
    result
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=info"));
    // Colour codes only for a terminal: a log written to a file or a pipe stays plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stdout());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_ansi(ansi);
    match format {
        LogFormat::Json => builder.json().init(),
        LogFormat::Pretty => builder.init(),
    }
}
