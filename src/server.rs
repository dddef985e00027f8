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
            let ttl = Duration::from_secs(config.stream_session_ttl_s);
            let sessions = SharedSessions::connect(store.pool(), ttl).await.map_err(std::io::Error::other)?;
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
    let max_connections = state.config.max_connections.max(1);
    let limits = ConnectionLimits {
        header_read_timeout: Duration::from_secs(state.config.header_read_timeout_s.max(1)),
        max_connections,
        per_client: admission::per_client_budget(
            max_connections,
            state.config.max_connections_per_client,
            state.config.trust_forwarded_for,
        ),
    };
    let keys = crate::api::middleware::ApiKeys::new(&state.config.api_keys);
    let serve = serve_connections(listener, router, limits, keys, async move {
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
    /// Connections one client (peer address) may hold (`admission.rs`).
    per_client: usize,
}

/// The header-read timeout of a connection admitted to a probe slot at the cap: a probe's
/// head is small and sent at once; a slow one must not hold the few probe slots.
const PROBE_HEADER_TIMEOUT: Duration = Duration::from_secs(2);

/// Accept and serve HTTP/1.1 connections until `shutdown` completes, then close idle
/// connections at once and wait for the busy ones to finish their request.
///
/// Instead of `axum::serve` (no timer, so a partial or never-sent request head holds its
/// connection forever, and no cap): hyper's header-read timeout bounds the request head and,
/// since hyper waits for the next head the same way, the keep-alive idle time; the
/// connections are capped in total and per client (`admission.rs`: at the cap a newcomer
/// evicts an unproven or idle connection of the client holding the most slots), a probe that
/// finds no slot is still answered from a few reserved ones, and any other connection that
/// finds none gets a bare 503 and is closed rather than left in the accept backlog, where it
/// would hide the overload from the client.
async fn serve_connections(
    listener: TcpListener,
    router: axum::Router,
    limits: ConnectionLimits,
    keys: crate::api::middleware::ApiKeys,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use tower::ServiceExt;

    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout).keep_alive(true);
    let mut probe_http = http.clone();
    probe_http.keep_alive(false).header_read_timeout(PROBE_HEADER_TIMEOUT.min(limits.header_read_timeout));
    let admission = admission::Admission::new(limits.max_connections, limits.per_client);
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
        let (probe_http, keys) = (probe_http.clone(), keys.clone());
        // Admission may wait for an evicted connection's slot: not on the accept loop.
        tokio::spawn(async move {
            let admitted = match admission.admit(peer.ip()).await {
                Ok(admitted) => Arc::new(admitted),
                Err(admission::Refused::Full) => match admission.probe_slot() {
                    Some(slot) => return serve_probe(stream, peer, router, probe_http, slot, limits).await,
                    None => return refuse_over_capacity(stream, Refused::Full, limits).await,
                },
                Err(refused) => return refuse_over_capacity(stream, refused, limits).await,
            };
            let _ = stream.set_nodelay(true);
            let tracked = admitted.clone();
            let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
                let authenticated = !keys.is_empty() && presents_valid_key(&keys, req.headers());
                // Busy (not evictable) until the response body is sent or dropped.
                let in_flight = tracked.request_started(authenticated);
                req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
                let response = router.clone().oneshot(req.map(axum::body::Body::new));
                async move {
                    let response = response.await?;
                    Ok::<_, std::convert::Infallible>(response.map(|body| {
                        axum::body::Body::new(crate::api::middleware::HoldWhileSending { body, guard: in_flight })
                    }))
                }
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
                // Evicted for a newcomer: it was unproven or idle, so this closes it at once
                // (a request that began since is finished first).
                () = admitted.evicted.notified() => {}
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
    admission.wait_all_closed().await;
    Ok(())
}

use admission::Refused;

/// Does the request carry `Authorization: Bearer <a configured key>`?
fn presents_valid_key(keys: &crate::api::middleware::ApiKeys, headers: &hyper::HeaderMap) -> bool {
    headers
        .get(hyper::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' '))
        .is_some_and(|(scheme, key)| scheme.eq_ignore_ascii_case("bearer") && keys.accepts(key.trim()))
}

/// Why a connection is refused, as the detail of its 503.
fn refusal_detail(refused: Refused, limits: ConnectionLimits) -> String {
    match refused {
        Refused::Full => {
            format!("the server holds its maximum of {} connections, all busy; try again later", limits.max_connections)
        }
        Refused::ClientBudget => format!(
            "this client holds its maximum of {} connections, all busy; reuse them or try again later",
            limits.per_client
        ),
    }
}

/// The 503 problem for a refused connection (also sent on a probe slot to non-probes).
fn refusal_problem(refused: Refused, limits: ConnectionLimits) -> String {
    let detail = refusal_detail(refused, limits);
    format!(
        r#"{{"type":"https://driftcast.dev/problems/unavailable","title":"Service unavailable","status":503,"detail":"{detail}"}}"#
    )
}

/// Tell a connection that gets no slot why it is refused, then close it.
async fn refuse_over_capacity(mut stream: tokio::net::TcpStream, refused: Refused, limits: ConnectionLimits) {
    use tokio::io::AsyncWriteExt;
    tracing::warn!(
        max_connections = limits.max_connections,
        per_client = limits.per_client,
        reason = ?refused,
        "connection refused"
    );
    let body = refusal_problem(refused, limits);
    let reply = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\n\
         connection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(1), stream.write_all(reply.as_bytes())).await;
    let _ = stream.shutdown().await;
}

/// Routes a probe slot serves (`GET` or `HEAD`): the orchestrator's probes.
const PROBE_PATHS: &[&str] = &["/healthz", "/readyz"];

/// Serve one request on a probe slot (a connection that found every regular slot busy): a
/// probe gets its real answer, so that a full server is not restarted as dead, and anything
/// else the 503 it would have had. No keep-alive and a short header timeout keep the slot's
/// hold short.
async fn serve_probe(
    stream: tokio::net::TcpStream,
    peer: std::net::SocketAddr,
    router: axum::Router,
    http: hyper::server::conn::http1::Builder,
    _slot: tokio::sync::OwnedSemaphorePermit,
    limits: ConnectionLimits,
) {
    use axum::response::IntoResponse;
    use tower::ServiceExt;
    let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
        let probe = matches!(*req.method(), hyper::Method::GET | hyper::Method::HEAD)
            && PROBE_PATHS.contains(&req.uri().path());
        req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
        let router = router.clone();
        async move {
            if probe {
                return router.oneshot(req.map(axum::body::Body::new)).await;
            }
            let mut response = (
                hyper::StatusCode::SERVICE_UNAVAILABLE,
                [(hyper::header::CONTENT_TYPE, "application/problem+json"), (hyper::header::RETRY_AFTER, "1")],
                refusal_problem(Refused::Full, limits),
            )
                .into_response();
            response.headers_mut().insert(hyper::header::CONNECTION, hyper::header::HeaderValue::from_static("close"));
            Ok(response)
        }
    });
    let conn = http.serve_connection(hyper_util::rt::TokioIo::new(stream), service);
    if let Err(e) = conn.await {
        tracing::debug!(error = %e, "probe connection ended with an error");
    }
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
