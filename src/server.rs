//! Serving the application on a listener until a shutdown signal (mini-redis style: the caller
//! owns the listener and the signal, so tests bind port 0 and stop the server when they like).

use std::future::{Future, IntoFuture};
use std::net::SocketAddr;
use std::time::Duration;

use tokio::sync::watch;
use tokio::time::Instant;

use tokio::net::TcpListener;

use crate::api::{app, AppState};
use crate::config::ServeConfig;
use crate::jobs::{JobManager, JobStore};

/// Serve on `listener` until `shutdown` completes, then drain: readiness turns 503, the
/// listener closes, in-flight requests finish and running jobs checkpoint — all within the
/// shutdown deadline (less a second left for the runtime to wind down), after which this
/// returns regardless.
pub async fn run(
    listener: TcpListener,
    mut config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    config.api_keys = config.load_api_keys()?;
    let drain_budget = drain_budget(config.shutdown_deadline_s);
    let store = JobStore::open(&config.data_dir).map_err(std::io::Error::other)?;
    let jobs = JobManager::start(store, config.job_queue, config.job_concurrency, config.max_steps)
        .map_err(std::io::Error::other)?;
    let state = AppState::new(config, jobs);
    let router = app(state.clone());
    let drain_state = state.clone();
    let (began, mut began_rx) = watch::channel(None::<Instant>);
    let serve = axum::serve(listener, router.into_make_service_with_connect_info::<SocketAddr>())
        .with_graceful_shutdown(async move {
            shutdown.await;
            began.send_replace(Some(Instant::now()));
            drain_state.start_draining();
            tracing::info!(deadline_s = drain_budget.as_secs_f64(), "shutting down: draining in-flight requests");
        })
        .into_future();
    let mut began_at = began_rx.clone();
    // Completes when the budget, counted from the signal, has passed.
    let deadline = async move {
        let began = began_rx.wait_for(Option::is_some).await.ok().and_then(|t| *t);
        match began {
            Some(t0) => tokio::time::sleep_until(t0 + drain_budget).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        result = serve => result?,
        () = deadline => {
            tracing::warn!("shutdown deadline reached with requests in flight; dropping them");
            return Ok(());
        }
    }
    // Connections drained; running jobs get what is left of the budget to checkpoint.
    let began = *began_at.borrow_and_update();
    let at = began.unwrap_or_else(Instant::now) + drain_budget;
    // Upgraded WebSockets outlive the HTTP connections: let them send their 1001 close.
    let _ = tokio::time::timeout_at(at, state.stream.wait_closed(STREAM_CLOSE_LIMIT)).await;
    if tokio::time::timeout_at(at, state.jobs.wait_idle()).await.is_err() {
        tracing::warn!("shutdown deadline reached before every running job checkpointed");
    } else {
        tracing::info!("drained");
    }
    Ok(())
}

/// What `run` may spend draining: the deadline less a second for the runtime's own shutdown.
pub fn drain_budget(deadline_s: u64) -> Duration {
    let deadline = Duration::from_secs(deadline_s);
    if deadline > Duration::from_secs(2) {
        deadline - Duration::from_secs(1)
    } else {
        deadline / 2
    }
}

/// How long shutdown waits for WebSocket clients to get their last replies and the close.
const STREAM_CLOSE_LIMIT: std::time::Duration = std::time::Duration::from_secs(10);

/// Completes on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = terminate => {},
    }
}
