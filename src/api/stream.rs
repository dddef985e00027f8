//! `GET /v1/stream`: one vehicle's odometry in, its error moments out, over a WebSocket.
//!
//! Each connection is two tasks: this reader, which parses, applies to the session and queues
//! replies, and a writer that drains a **bounded** queue into the socket. A client that does not
//! read its replies fills the queue; the reader then waits (so the client's own sending slows
//! down too) and, after `stream_max_lag_ms`, closes it with 1008 — replies are never buffered
//! without bound. Protocol violations close with their RFC 6455 code: binary frame 1003, invalid
//! UTF-8 1007, message over the limit 1009; a bad *message* only gets an `error` reply.

use std::future::pending;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket};
use axum::extract::State;
use axum::response::Response;
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::{sleep_until, timeout, Instant};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::ApiError;
use super::error::Problem;
use super::extract::{parse_json, WsUpgrade};
use super::AppState;
use crate::config::ServeConfig;
use crate::stream::protocol::{ErrorMessage, FixMessage, StartMessage, StartedMessage, StepMessage, StepsMessage};
use crate::stream::registry::{lock, ClaimError, SharedSession};
use crate::stream::{ServerMessage, SessionConfig, SessionRegistry};

/// How long a closing connection may take to flush its last replies and the close frame.
const CLOSE_GRACE: Duration = Duration::from_secs(2);

/// WebSocket close codes (RFC 6455 §7.4.1, and 4000 of the private range).
pub mod close_code {
    pub const NORMAL: u16 = 1000;
    pub const GOING_AWAY: u16 = 1001;
    pub const UNSUPPORTED: u16 = 1003;
    pub const INVALID_PAYLOAD: u16 = 1007;
    pub const POLICY: u16 = 1008;
    pub const TOO_BIG: u16 = 1009;
    pub const TRY_AGAIN_LATER: u16 = 1013;
    /// A newer connection for the same vehicle took the session over.
    pub const TAKEN_OVER: u16 = 4000;
}

/// The stream's share of the application state.
#[derive(Clone)]
pub struct StreamState {
    pub registry: Arc<SessionRegistry>,
    /// Turns true when graceful shutdown begins; every connection closes with 1001.
    shutdown: watch::Sender<bool>,
    /// Number of open WebSocket connections (streams and fleet events).
    connections: watch::Sender<usize>,
    sweeper_started: Arc<AtomicBool>,
    /// Heavy stream messages handled at once (one per core).
    heavy: Arc<tokio::sync::Semaphore>,
}

impl StreamState {
    pub fn new(config: &ServeConfig) -> Self {
        Self {
            registry: Arc::new(SessionRegistry::new(
                config.stream_max_sessions,
                Duration::from_secs(config.stream_session_ttl_s),
            )),
            shutdown: watch::Sender::new(false),
            connections: watch::Sender::new(0),
            sweeper_started: Arc::new(AtomicBool::new(false)),
            heavy: Arc::new(tokio::sync::Semaphore::new(std::thread::available_parallelism().map_or(2, |n| n.get()))),
        }
    }

    /// Tell every connection to finish its replies and close with 1001.
    pub fn begin_shutdown(&self) {
        self.shutdown.send_replace(true);
    }

    /// Wait (at most `limit`) for every WebSocket connection to have closed.
    pub async fn wait_closed(&self, limit: Duration) {
        let mut rx = self.connections.subscribe();
        let _ = timeout(limit, rx.wait_for(|n| *n == 0)).await;
    }

    /// Completes when shutdown begins.
    pub(super) fn shutdown_signal(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.shutdown.subscribe();
        async move {
            let _ = rx.wait_for(|d| *d).await;
        }
    }

    /// Count a connection as open until the guard drops.
    pub(super) fn track(&self) -> ConnectionGuard {
        self.connections.send_modify(|n| *n += 1);
        ConnectionGuard(self.connections.clone())
    }

    /// Sweep expired sessions in the background, once per runtime, for as long as the registry
    /// lives (a sweep also runs on every `start` and fleet listing).
    fn start_sweeper(&self, ttl: Duration) {
        if self.sweeper_started.swap(true, Ordering::SeqCst) {
            return;
        }
        let registry = Arc::downgrade(&self.registry);
        let period = (ttl / 4).clamp(Duration::from_millis(100), Duration::from_secs(60));
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(period).await;
                match registry.upgrade() {
                    Some(r) => {
                        r.sweep();
                    }
                    None => return,
                }
            }
        });
    }
}

pub(super) struct ConnectionGuard(watch::Sender<usize>);

impl Drop for ConnectionGuard {
    fn drop(&mut self) {
        self.0.send_modify(|n| *n = n.saturating_sub(1));
    }
}

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(open_stream))
}

pub(super) fn unix_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Stream a vehicle's odometry and receive its error moments live (WebSocket).
///
/// Upgrade to a WebSocket speaking JSON text messages (`ClientMessage` in, `ServerMessage`
/// out). Start with `{"type":"start","vehicle_id":…}` (the noise, models and input fields of
/// `POST /v1/predictions`; input defaults to `measured`), then send `step`, `steps` and `fix`
/// messages with consecutive seq numbers from 1. Duplicates are acknowledged, gaps refused with
/// the expected seq; reconnecting with the same `vehicle_id` within the session TTL resumes,
/// and a second connection for a connected vehicle takes it over (the old one closes with
/// 4000). Close codes: 1003 binary frame, 1007 invalid UTF-8, 1009 message too big, 1008 slow
/// reader, 1013 too many sessions, 1001 idle or shutting down.
#[utoipa::path(
    get,
    path = "/v1/stream",
    tag = "stream",
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 426, description = "Not a WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn open_stream(State(state): State<AppState>, WsUpgrade(ws): WsUpgrade) -> Response {
    let limit = state.config.stream_max_message_bytes;
    socket_limits(ws, limit).on_upgrade(move |socket| serve_connection(socket, state))
}

/// The limits every WebSocket of the server has: messages and frames up to `max_message`,
/// and small buffers, so that a thousand idle sockets stay cheap (tungstenite's default is
/// 128 KiB each way); large messages still arrive.
pub(super) fn socket_limits(
    ws: axum::extract::ws::WebSocketUpgrade,
    max_message: usize,
) -> axum::extract::ws::WebSocketUpgrade {
    ws.max_message_size(max_message)
        .max_frame_size(max_message)
        .read_buffer_size(16 * 1024)
        .write_buffer_size(16 * 1024)
}

/// Keep-alive of a socket that mostly listens (fleet and job events): pings every
/// `stream_ping_interval_ms`, and the verdict that it is idle when nothing (not even a pong)
/// came for `stream_idle_timeout_ms` — the same as the stream's.
pub(super) struct KeepAlive {
    ping_every: Duration,
    idle_after: Duration,
    next_ping: Instant,
    last_heard: Instant,
}

impl KeepAlive {
    pub(super) fn new(config: &ServeConfig) -> Self {
        let now = Instant::now();
        let ping_every = Duration::from_millis(config.stream_ping_interval_ms.max(1));
        let idle_after = Duration::from_millis(config.stream_idle_timeout_ms.max(1));
        Self { ping_every, idle_after, next_ping: now + ping_every, last_heard: now }
    }

    /// Something came from the peer.
    pub(super) fn heard(&mut self) {
        self.last_heard = Instant::now();
    }

    /// When something is due, and whether it is the idle verdict (else a ping). Sleep until
    /// then with `sleep_until`; after sending a ping call [`pinged`](Self::pinged).
    pub(super) fn due(&self) -> (Instant, bool) {
        let idle_at = self.last_heard + self.idle_after;
        if self.next_ping < idle_at {
            (self.next_ping, false)
        } else {
            (idle_at, true)
        }
    }

    pub(super) fn pinged(&mut self) {
        self.next_ping = Instant::now() + self.ping_every;
    }
}

async fn serve_connection(socket: WebSocket, state: AppState) {
    let _guard = state.stream.track();
    let _metrics = crate::telemetry::WsSession::open();
    let config = state.config.clone();
    state.stream.start_sweeper(Duration::from_secs(config.stream_session_ttl_s));
    let (sink, source) = socket.split();
    let (queue, rx) = mpsc::channel(config.stream_queue_capacity.max(1));
    let (abort, abort_rx) = oneshot::channel();
    let writer = tokio::spawn(write_loop(sink, rx, abort_rx));

    let mut connection = Connection {
        registry: state.stream.registry.clone(),
        id: state.stream.registry.connection_id(),
        config: config.clone(),
        queue,
        lag: Duration::from_millis(config.stream_max_lag_ms),
        vehicle: None,
        out: Vec::new(),
        heavy: state.stream.heavy.clone(),
    };
    let mut source = source;
    let close = connection.read_loop(&mut source, state.stream.shutdown_signal()).await;
    if let Some((vehicle_id, _)) = &connection.vehicle {
        connection.registry.release(vehicle_id, connection.id, unix_ms());
    }
    // The close goes behind the pending replies; if the queue stays full, the writer drops
    // them and sends the close at once.
    let Connection { queue, lag, .. } = connection;
    // A message refused as too big is read (and dropped) only up to a few times the limit.
    let drain = match &close {
        Ended::Gone => false,
        Ended::TooBig(_, size) => *size <= 4 * config.stream_max_message_bytes,
        _ => true,
    };
    match close {
        Ended::Close(frame) | Ended::TooBig(frame, _) => {
            if queue.send_timeout(Message::Close(Some(frame.clone())), lag).await.is_err() {
                let _ = abort.send(frame);
            }
        }
        Ended::Abort(frame) => {
            let _ = abort.send(frame);
        }
        Ended::Gone => {}
    }
    drop(queue);
    // Meanwhile, read until the client's close reply: closing a socket with unread input makes
    // the kernel send a reset, which can destroy our close frame before the client reads it;
    // and a client blocked on sending would never read the close.
    let drained = async {
        if !drain {
            return;
        }
        let _ = timeout(CLOSE_GRACE, async {
            while let Some(frame) = source.next().await {
                match frame {
                    Ok(Message::Close(_)) => break,
                    Ok(_) => {}
                    Err(e) if too_big(&e).is_some() => {}
                    Err(_) => break,
                }
            }
        })
        .await;
    };
    let _ = tokio::join!(timeout(lag + CLOSE_GRACE, writer), drained);
}

/// The size of a message refused as too big.
fn too_big(e: &axum::Error) -> Option<usize> {
    let source = std::error::Error::source(e)?;
    match source.downcast_ref::<tungstenite::Error>() {
        Some(tungstenite::Error::Capacity(tungstenite::error::CapacityError::MessageTooLong { size, .. })) => {
            Some(*size)
        }
        _ => None,
    }
}

/// Drain the queue into the socket; on abort, drop what is queued and close at once.
async fn write_loop(
    mut sink: SplitSink<WebSocket, Message>,
    mut rx: mpsc::Receiver<Message>,
    mut abort: oneshot::Receiver<CloseFrame>,
) {
    let aborted = loop {
        let message = tokio::select! {
            biased;
            frame = &mut abort => break frame.ok(),
            m = rx.recv() => match m {
                Some(m) => m,
                None => break None,
            },
        };
        let is_close = matches!(message, Message::Close(_));
        tokio::select! {
            biased;
            frame = &mut abort => break frame.ok(),
            sent = sink.send(message) => if sent.is_err() { return },
        }
        if is_close {
            break None;
        }
    };
    if let Some(frame) = aborted {
        rx.close();
        while rx.try_recv().is_ok() {}
        let _ = timeout(CLOSE_GRACE, sink.send(Message::Close(Some(frame)))).await;
    }
    let _ = timeout(CLOSE_GRACE, sink.close()).await;
}

/// How the reader ended.
enum Ended {
    /// Close after the pending replies.
    Close(CloseFrame),
    /// Close now, dropping pending replies (the client does not read them).
    Abort(CloseFrame),
    /// The peer is gone or closed; nothing to send.
    Gone,
    /// A message of this many bytes was over the limit: close after the pending replies.
    TooBig(CloseFrame, usize),
}

fn close_frame(code: u16, reason: &str) -> CloseFrame {
    CloseFrame { code, reason: Utf8Bytes::from(reason) }
}

struct Connection {
    registry: Arc<SessionRegistry>,
    id: u64,
    config: Arc<ServeConfig>,
    queue: mpsc::Sender<Message>,
    lag: Duration,
    /// The vehicle id and session, once started.
    vehicle: Option<(String, SharedSession)>,
    /// Replies of the message being handled (reused).
    out: Vec<ServerMessage>,
    /// Permits for heavy messages, shared by every connection.
    heavy: Arc<tokio::sync::Semaphore>,
}

/// Messages larger than this are handled off the async workers.
const HEAVY_MESSAGE_BYTES: usize = 64 * 1024;

/// Run blocking work where it does not hold up the async workers: on a multi-threaded runtime
/// the worker hands its other tasks to another thread first; a current-thread runtime (tests)
/// has nowhere to hand them, so it runs in place.
fn off_runtime<T>(f: impl FnOnce() -> T) -> T {
    match tokio::runtime::Handle::try_current().map(|h| h.runtime_flavor()) {
        Ok(tokio::runtime::RuntimeFlavor::MultiThread) => tokio::task::block_in_place(f),
        _ => f(),
    }
}

/// What a message's handling asks of the connection besides its replies.
enum Then {
    Continue,
    Close(CloseFrame),
}

impl Connection {
    async fn read_loop(
        &mut self,
        source: &mut SplitStream<WebSocket>,
        shutdown: impl std::future::Future<Output = ()>,
    ) -> Ended {
        tokio::pin!(shutdown);
        let ping_every = Duration::from_millis(self.config.stream_ping_interval_ms.max(1));
        let idle_after = Duration::from_millis(self.config.stream_idle_timeout_ms.max(1));
        let mut next_ping = Instant::now() + ping_every;
        let idle = tokio::time::sleep(idle_after);
        tokio::pin!(idle);
        let mut takeover: Option<oneshot::Receiver<()>> = None;
        loop {
            let frame = tokio::select! {
                biased;
                () = &mut shutdown => {
                    return Ended::Close(close_frame(close_code::GOING_AWAY, "server shutting down"));
                }
                _ = async {
                    match takeover.as_mut() {
                        Some(rx) => rx.await,
                        None => pending().await,
                    }
                } => {
                    // The newer connection owns the session now; do not release it.
                    self.vehicle = None;
                    return Ended::Close(close_frame(
                        close_code::TAKEN_OVER,
                        "taken over by a newer connection for this vehicle",
                    ));
                }
                () = &mut idle => {
                    return Ended::Close(close_frame(close_code::GOING_AWAY, "idle timeout"));
                }
                () = sleep_until(next_ping) => {
                    next_ping = Instant::now() + ping_every;
                    // A full queue already means traffic; skipping the ping is fine.
                    let _ = self.queue.try_send(Message::Ping(Default::default()));
                    continue;
                }
                frame = source.next() => frame,
            };
            idle.as_mut().reset(Instant::now() + idle_after);
            let message = match frame {
                None => return Ended::Gone,
                Some(Err(e)) => return read_error(e),
                Some(Ok(m)) => m,
            };
            let then = match message {
                Message::Text(text) => {
                    if self.is_heavy(&text) {
                        // Heavy work (a forecast, a long batch) leaves the async workers: at most
                        // `heavy` messages at once, each on a thread of its own.
                        let _permit = self.heavy.clone().acquire_owned().await;
                        off_runtime(|| self.handle_text(&text, &mut takeover))
                    } else {
                        self.handle_text(&text, &mut takeover)
                    }
                }
                Message::Binary(_) => Then::Close(close_frame(
                    close_code::UNSUPPORTED,
                    "binary frames are not supported: send JSON text messages",
                )),
                Message::Ping(_) | Message::Pong(_) => continue,
                Message::Close(_) => return Ended::Gone,
            };
            // Replies first, then the close (if any) behind them.
            let replies = std::mem::take(&mut self.out);
            for reply in &replies {
                let text = Message::Text(reply.to_json().into());
                match self.queue.send_timeout(text, self.lag).await {
                    Ok(()) => {}
                    Err(mpsc::error::SendTimeoutError::Timeout(_)) => {
                        return Ended::Abort(close_frame(
                            close_code::POLICY,
                            "slow reader: the outgoing queue stayed full past the lag limit",
                        ));
                    }
                    Err(mpsc::error::SendTimeoutError::Closed(_)) => return Ended::Gone,
                }
            }
            self.out = replies;
            self.out.clear();
            if let Then::Close(frame) = then {
                return Ended::Close(frame);
            }
        }
    }

    /// Could handling this message take long: a batch of many steps, or any step of a session
    /// with an alert (whose forecast costs up to its horizon in model steps)?
    fn is_heavy(&self, text: &str) -> bool {
        text.len() > HEAVY_MESSAGE_BYTES || self.vehicle.as_ref().is_some_and(|(_, s)| lock(s).config().alert.is_some())
    }

    fn handle_text(&mut self, text: &str, takeover: &mut Option<oneshot::Receiver<()>>) -> Then {
        match self.dispatch(text, takeover) {
            Ok(then) => then,
            Err(Refusal::Reply(e)) => {
                self.out.push(ServerMessage::Error(e));
                Then::Continue
            }
            Err(Refusal::Close(refused)) => {
                let (e, frame) = *refused;
                self.out.push(ServerMessage::Error(e));
                Then::Close(frame)
            }
        }
    }

    fn dispatch(&mut self, text: &str, takeover: &mut Option<oneshot::Receiver<()>>) -> Result<Then, Refusal> {
        let kind = parse_json::<Peek>(text.as_bytes())?.kind;
        let Some(kind) = kind else {
            return Err(invalid("/type", "missing: expected start, step, steps or fix").into());
        };
        let now = unix_ms();
        if kind == "start" {
            let start: StartMessage = parse_json(text.as_bytes())?;
            return self.start(start, now, takeover);
        }
        let Some((_, session)) = &self.vehicle else {
            return match kind.as_str() {
                "step" | "steps" | "fix" => {
                    Err(ErrorMessage::new("not_started", "/type", "send a start message first").into())
                }
                _ => Err(unknown_type(&kind).into()),
            };
        };
        let session = session.clone();
        let max_batch = self.config.stream_max_batch;
        match kind.as_str() {
            "step" => {
                let m: StepMessage = parse_json(text.as_bytes())?;
                let mut s = lock(&session);
                let before = s.last_seq();
                s.step(&m, &mut self.out)?;
                crate::telemetry::steps_ingested("stream", s.last_seq() - before);
                self.registry.touch(&mut s, now);
            }
            "steps" => {
                let m: StepsMessage = parse_json(text.as_bytes())?;
                let mut s = lock(&session);
                let before = s.last_seq();
                s.steps(m, max_batch, &mut self.out)?;
                crate::telemetry::steps_ingested("stream", s.last_seq() - before);
                self.registry.touch(&mut s, now);
            }
            "fix" => {
                let m: FixMessage = parse_json(text.as_bytes())?;
                let mut s = lock(&session);
                s.fix(&m, &mut self.out)?;
                self.registry.touch(&mut s, now);
            }
            other => return Err(unknown_type(other).into()),
        }
        Ok(Then::Continue)
    }

    fn start(
        &mut self,
        start: StartMessage,
        now: u64,
        takeover: &mut Option<oneshot::Receiver<()>>,
    ) -> Result<Then, Refusal> {
        if self.vehicle.is_some() {
            return Err(ErrorMessage::new(
                "already_started",
                "/type",
                "this connection already streams a vehicle; open another connection",
            )
            .into());
        }
        let config =
            SessionConfig::from_start(&start).map_err(|e| ErrorMessage::new("invalid_field", e.pointer, e.message))?;
        match self.registry.claim(&start.vehicle_id, config, self.id, now) {
            Ok(claim) => {
                let s = lock(&claim.session);
                self.out.push(ServerMessage::Started(StartedMessage {
                    session: s.id().to_owned(),
                    vehicle_id: start.vehicle_id.clone(),
                    seq: s.last_seq(),
                    resumed: claim.resumed,
                }));
                drop(s);
                *takeover = Some(claim.takeover);
                self.vehicle = Some((start.vehicle_id, claim.session));
                Ok(Then::Continue)
            }
            Err(ClaimError::ConfigMismatch) => Err(ErrorMessage::new(
                "config_mismatch",
                "",
                "this vehicle has a session with a different configuration; resume it with the \
                 same start fields, or use another vehicle_id",
            )
            .into()),
            Err(ClaimError::Full { max }) => Err(Refusal::Close(Box::new((
                ErrorMessage::new(
                    "too_many_sessions",
                    "",
                    format!("the server holds its maximum of {max} sessions; try again later"),
                ),
                close_frame(close_code::TRY_AGAIN_LATER, "too many sessions; try again later"),
            )))),
        }
    }
}

/// Only the `type` of a message, to choose the struct that parses (and checks) the rest.
#[derive(Deserialize)]
struct Peek {
    #[serde(rename = "type", default)]
    kind: Option<String>,
}

/// A refused message: an error reply, and possibly the end of the connection.
enum Refusal {
    Reply(ErrorMessage),
    Close(Box<(ErrorMessage, CloseFrame)>),
}

impl From<ErrorMessage> for Refusal {
    fn from(e: ErrorMessage) -> Self {
        Self::Reply(e)
    }
}

/// The HTTP API's parse errors, in the stream's vocabulary.
impl From<ApiError> for Refusal {
    fn from(e: ApiError) -> Self {
        let (code, field) = match e {
            ApiError::MalformedJson(f) => ("malformed_json", f),
            ApiError::InvalidField(f) => ("invalid_field", f),
            other => ("invalid_field", crate::formats::json::FieldError::new("", other.to_string())),
        };
        Self::Reply(ErrorMessage::new(code, field.pointer, field.message))
    }
}

fn invalid(pointer: &str, detail: &str) -> ErrorMessage {
    ErrorMessage::new("invalid_field", pointer, detail)
}

fn unknown_type(kind: &str) -> ErrorMessage {
    invalid("/type", &format!("unknown message type {kind:?}: expected start, step, steps or fix"))
}

/// Close codes for what the WebSocket layer refuses before we see a message.
fn read_error(e: axum::Error) -> Ended {
    if let Some(size) = too_big(&e) {
        return Ended::TooBig(
            close_frame(close_code::TOO_BIG, &format!("a message of {size} bytes is over the limit")),
            size,
        );
    }
    let inner = e.into_inner();
    match inner.downcast_ref::<tungstenite::Error>() {
        Some(tungstenite::Error::Utf8(_)) => {
            Ended::Close(close_frame(close_code::INVALID_PAYLOAD, "a text message is not valid UTF-8"))
        }
        Some(tungstenite::Error::Protocol(p)) => Ended::Close(close_frame(1002, &format!("protocol error: {p}"))),
        _ => Ended::Gone,
    }
}
