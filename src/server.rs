//! Serving the application on a listener until a shutdown signal (mini-redis style: the caller
//! owns the listener and the signal, so tests bind port 0 and stop the server when they like).

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tokio::time::Instant;

use tokio::net::TcpListener;

use crate::api::{app, AppState};
use crate::config::ServeConfig;
use crate::jobs::{CallbackPolicy, JobManager, PgStore, SqliteStore, StoreBackend};
use crate::stream::shared::SharedSessions;

mod admission;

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
    let mut shared_sessions = None;
    let backend = match config.database_url.clone() {
        Some(url) if url.starts_with("postgres://") || url.starts_with("postgresql://") => {
            let store = PgStore::connect(&url, Duration::from_secs(30)).await.map_err(std::io::Error::other)?;
            tracing::info!("jobs shared through PostgreSQL");
            let sessions = SharedSessions::new(store.pool(), Duration::from_secs(config.stream_session_ttl_s));
            shared_sessions = Some(sessions);
            StoreBackend::Postgres { store, lease: Duration::from_millis(config.job_lease_ms) }
        }
        Some(_) => {
            return Err(std::io::Error::other("--database-url must be a postgres:// or postgresql:// URL"));
        }
        None => {
            let (dir, max_bytes) = (config.data_dir.clone(), config.store_max_bytes);
            // Opening checks the whole file (quick_check): a blocking thread's work.
            let store = tokio::task::spawn_blocking(move || {
                let store = SqliteStore::open(&dir)?;
                if let Some(bytes) = max_bytes {
                    store.set_max_bytes(bytes)?;
                }
                Ok::<_, crate::jobs::JobError>(store)
            })
            .await
            .map_err(std::io::Error::other)?
            .map_err(std::io::Error::other)?;
            StoreBackend::Sqlite(store)
        }
    };
    let callbacks = CallbackPolicy {
        allow_hosts: config.callback_allow_hosts.clone(),
        allow_private: config.callback_allow_private_addresses,
    };
    let jobs = JobManager::start(backend, config.job_queue, config.job_concurrency, callbacks, crate::api::job_url)
        .await
        .map_err(std::io::Error::other)?;
    if config.job_retention_s > 0 {
        jobs.start_retention(Duration::from_secs(config.job_retention_s));
    }
    let state = AppState::new(config, jobs, shared_sessions);
    let router = app(state.clone());
    let drain_state = state.clone();
    let (began, mut began_rx) = watch::channel(None::<Instant>);
    let limits = ConnectionLimits {
        header_read_timeout: Duration::from_secs(state.config.header_read_timeout_s.max(1)),
        max_connections: state.config.max_connections.max(1),
    };
    let serve = serve_connections(listener, router, limits, async move {
        shutdown.await;
        began.send_replace(Some(Instant::now()));
        drain_state.start_draining();
        tracing::info!(deadline_s = drain_budget.as_secs_f64(), "shutting down: draining in-flight requests");
    });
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
    let _ = tokio::time::timeout_at(at, state.sockets.wait_closed(STREAM_CLOSE_LIMIT)).await;
    if tokio::time::timeout_at(at, state.jobs.wait_idle()).await.is_err() {
        tracing::warn!("shutdown deadline reached before every running job checkpointed");
    } else {
        tracing::info!("drained");
    }
    Ok(())
}

/// Per-connection limits of the HTTP server.
#[derive(Debug, Clone, Copy)]
struct ConnectionLimits {
    header_read_timeout: Duration,
    max_connections: usize,
}

/// Accept and serve HTTP/1.1 connections until `shutdown` completes, then close idle
/// connections at once and wait for the busy ones to finish their request.
///
/// Instead of `axum::serve` (no timer, so a partial or never-sent request head holds its
/// connection forever, and no cap): hyper's header-read timeout bounds the request head and,
/// since hyper waits for the next head the same way, the keep-alive idle time; the
/// connections are capped, a new one at the cap evicts the oldest that has not yet sent a
/// request (`admission.rs`: held partial heads cannot lock real clients out), and one that
/// finds every slot serving requests gets a bare 503 and is closed rather than left in the
/// accept backlog, where it would hide the overload from the client.
async fn serve_connections(
    listener: TcpListener,
    router: axum::Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use tower::ServiceExt;

    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout).keep_alive(true);
    let admission = admission::Admission::new(limits.max_connections);
    let (stop_tx, stop_rx) = watch::channel(false);
    tokio::pin!(shutdown);
    loop {
        let (stream, peer) = tokio::select! {
            biased;
            () = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok(pair) => pair,
                Err(e) => {
                    // EMFILE and friends: back off briefly instead of spinning, keep serving.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                }
            },
        };
        let (router, http, admission, mut stop) = (router.clone(), http.clone(), admission.clone(), stop_rx.clone());
        // Admission may wait for an evicted connection's slot: not on the accept loop.
        tokio::spawn(async move {
            let Some(admitted) = admission.admit().await else {
                return refuse_over_capacity(stream, limits.max_connections).await;
            };
            let admitted = Arc::new(admitted);
            let _ = stream.set_nodelay(true);
            let proven = admitted.clone();
            let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
                proven.proven();
                req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
                router.clone().oneshot(req.map(axum::body::Body::new))
            });
            let conn = http.serve_connection(TokioIo::new(stream), service).with_upgrades();
            tokio::pin!(conn);
            tokio::select! {
                result = conn.as_mut() => {
                    if let Err(e) = result {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                    return;
                }
                // Evicted before its first request: close it now.
                () = admitted.evicted.notified() => return,
                _ = stop.wait_for(|s| *s) => {}
            }
            // Idle: closes now. Busy: finishes its request, then closes.
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        });
    }
    drop(listener);
    stop_tx.send_replace(true);
    // Every connection holds its slot until it ends.
    admission.wait_all_closed(limits.max_connections).await;
    Ok(())
}

/// Tell a connection beyond the cap why it is refused, then close it.
async fn refuse_over_capacity(mut stream: tokio::net::TcpStream, max: usize) {
    use tokio::io::AsyncWriteExt;
    tracing::warn!(max_connections = max, "connection refused: at the connection cap");
    let body = format!(
        r#"{{"type":"https://driftcast.dev/problems/unavailable","title":"Service unavailable","status":503,"detail":"the server holds its maximum of {max} connections; try again later"}}"#
    );
    let reply = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\n\
         connection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(1), stream.write_all(reply.as_bytes())).await;
    let _ = stream.shutdown().await;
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
