//! Serving the application on a listener until a shutdown signal (mini-redis style: the caller
//! owns the listener and the signal, so tests bind port 0 and stop the server when they like).

use std::future::Future;

use tokio::net::TcpListener;

use crate::api::{app, AppState};
use crate::config::ServeConfig;
use crate::jobs::{JobManager, JobStore};

/// Serve on `listener` until `shutdown` completes, then drain: readiness turns 503 and
/// in-flight requests finish before this returns.
pub async fn run(
    listener: TcpListener,
    config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let store = JobStore::open(&config.data_dir).map_err(std::io::Error::other)?;
    let jobs = JobManager::start(store, config.job_queue, config.job_concurrency, config.max_steps)
        .map_err(std::io::Error::other)?;
    let state = AppState::new(config, jobs);
    let router = app(state.clone());
    let drain_state = state.clone();
    let served = axum::serve(listener, router)
        .with_graceful_shutdown(async move {
            shutdown.await;
            drain_state.start_draining();
            tracing::info!("shutting down: draining in-flight requests");
        })
        .await;
    // Upgraded WebSockets outlive the HTTP connections: let them send their 1001 close.
    state.stream.wait_closed(STREAM_CLOSE_LIMIT).await;
    served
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
