//! `GET /v1/stream`: one vehicle's odometry in, its error moments out, over a WebSocket.
//!
//! The connection runs on the skeleton of [`super::ws`] (replies written in turn, keep-alive, shutdown,
//! close codes); this is what the stream does with a message: parse it once, apply it to the
//! vehicle's session and queue the replies. A bad *message* only gets an `error` reply; a binary
//! frame closes with 1003, a full session table with 1013, a takeover with 4000.

use std::future::pending;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::rejection::QueryRejection;
use axum::extract::ws::{CloseFrame, Utf8Bytes};
use axum::extract::{Query, State};
use axum::response::Response;
use tokio::sync::{oneshot, watch};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::ApiError;
use super::extract::{parse_json_seed, WsUpgrade};
use super::ws::{close_code, End, Flow, Handler, Outbox};
use super::AppState;
use crate::config::ServeConfig;
use crate::stream::registry::{lock, Claim, ClaimError, SharedSession};
use crate::stream::shared::{SharedClaim, SharedSessions};
use crate::stream::{SessionConfig, SessionRegistry};
use crate::wire::stream::{
    CheckpointedMessage, ClientMessage, ClientSeed, ErrorMessage, Parsed, ServerMessage, StartMessage, StartedMessage,
    StreamParams,
};
use crate::wire::Problem;

/// The stream's share of the application state.
#[derive(Clone)]
pub struct StreamState {
    pub registry: Arc<SessionRegistry>,
    /// Sessions shared with the other replicas (`--database-url`), checkpointed by a sync task.
    shared: Option<SharedSessions>,
    sweeper_started: Arc<AtomicBool>,
    /// Heavy stream messages handled at once (one per core).
    heavy: Arc<tokio::sync::Semaphore>,
}

impl StreamState {
    pub fn new(config: &ServeConfig, shared: Option<SharedSessions>) -> Self {
        let registry = Arc::new(SessionRegistry::new(
            config.stream_max_sessions,
            Duration::from_secs(config.stream_session_ttl_s),
        ));
        if let Some(store) = &shared {
            crate::stream::shared::spawn_sync(
                registry.clone(),
                store.clone(),
                Duration::from_millis(config.stream_checkpoint_ms),
            );
        }
        Self {
            registry,
            shared,
            sweeper_started: Arc::new(AtomicBool::new(false)),
            heavy: Arc::new(tokio::sync::Semaphore::new(std::thread::available_parallelism().map_or(2, |n| n.get()))),
        }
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
    params(StreamParams),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 400, description = "Bad query parameter (unknown, or an invalid `vehicle_id`)", body = Problem,
            content_type = "application/problem+json"),
        (status = 426, description = "Not a WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The server holds its maximum of WebSockets (`--max-sockets`); retry after Retry-After",
            body = Problem, content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn open_stream(
    State(state): State<AppState>,
    params: Result<Query<StreamParams>, QueryRejection>,
    WsUpgrade(ws): WsUpgrade,
) -> Result<Response, ApiError> {
    let Query(params) = params.map_err(|e| super::extract::query_problem(&e, &["vehicle_id"]))?;
    if let Some(id) = &params.vehicle_id {
        crate::stream::session::validate_vehicle_id(id)
            .map_err(|e| ApiError::BadQuery(crate::formats::json::FieldError::new("/vehicle_id", e.message)))?;
    }
    let config = state.config.clone();
    state.stream.start_sweeper(Duration::from_secs(config.stream_session_ttl_s));
    let registry = state.stream.registry.clone();
    let connection = Connection {
        id: registry.connection_id(),
        registry,
        config: config.clone(),
        vehicle: None,
        takeover: None,
        durable: None,
        shared: state.stream.shared.clone(),
        out: Vec::new(),
        heavy: state.stream.heavy.clone(),
        taken_over: false,
        routed_as: params.vehicle_id,
    };
    Ok(super::ws::upgrade(ws, &state.sockets, &config, config.stream_max_message_bytes, connection))
}

fn close_frame(code: u16, reason: &str) -> CloseFrame {
    CloseFrame { code, reason: Utf8Bytes::from(reason) }
}

struct Connection {
    registry: Arc<SessionRegistry>,
    id: u64,
    config: Arc<ServeConfig>,
    /// The vehicle id and session, once started.
    vehicle: Option<(String, SharedSession)>,
    /// Fires when a newer connection takes the vehicle over.
    takeover: Option<oneshot::Receiver<()>>,
    /// The session's last durable seq (shared store only), announced as `checkpointed`.
    durable: Option<watch::Receiver<u64>>,
    shared: Option<SharedSessions>,
    /// Replies of the message being handled (reused).
    out: Vec<ServerMessage>,
    /// Permits for heavy messages, shared by every connection.
    heavy: Arc<tokio::sync::Semaphore>,
    /// Set by `ready` when a newer connection took the vehicle over.
    taken_over: bool,
    /// The `vehicle_id` query parameter: the vehicle the gateway routed this connection for.
    routed_as: Option<String>,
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
    /// A `start` to claim in the shared store (an await, so outside the message's lock).
    Claim(Box<(StartMessage, SessionConfig)>),
}

impl Handler for Connection {
    async fn ready(&mut self) {
        let takeover = async {
            match self.takeover.as_mut() {
                // A dropped sender (the session is gone) ends the connection's claim all the same.
                Some(rx) => {
                    let _ = rx.await;
                }
                None => pending().await,
            }
        };
        let durable = async {
            match self.durable.as_mut() {
                Some(rx) => {
                    if rx.changed().await.is_err() {
                        pending::<()>().await; // the session is gone: the takeover says so
                    }
                }
                None => pending().await,
            }
        };
        tokio::select! {
            () = takeover => self.taken_over = true,
            () = durable => {}
        }
    }

    async fn wake(&mut self, out: &mut Outbox) -> Flow {
        if !self.taken_over {
            let seq = self.durable.as_mut().map_or(0, |rx| *rx.borrow_and_update());
            return out.send(ServerMessage::Checkpointed(CheckpointedMessage { seq }).to_json()).await;
        }
        // The newer connection owns the session now; do not release it.
        self.vehicle = None;
        Err(End::close(super::ws::TAKEN_OVER, "taken over by a newer connection for this vehicle"))
    }

    async fn text(&mut self, text: Utf8Bytes, out: &mut Outbox) -> Flow {
        let then = if self.is_heavy(&text) {
            // Heavy work (a long batch) leaves the async workers: at most `heavy`
            // messages at once, each on a thread of its own.
            let _permit = self.heavy.clone().acquire_owned().await;
            off_runtime(|| self.handle_text(&text))
        } else {
            self.handle_text(&text)
        };
        let then = match then {
            Then::Claim(start) => self.claim_shared(*start).await,
            other => other,
        };
        // Replies first, then the close (if any) behind them.
        let replies = std::mem::take(&mut self.out);
        for reply in &replies {
            out.send(reply.to_json()).await?;
        }
        self.out = replies;
        self.out.clear();
        match then {
            Then::Continue | Then::Claim(_) => Ok(()),
            Then::Close(frame) => Err(End::Close(frame)),
        }
    }

    fn binary(&mut self) -> Flow {
        Err(End::close(close_code::UNSUPPORTED, "binary frames are not supported: send JSON text messages"))
    }

    fn closed(&mut self) {
        if let Some((vehicle_id, _)) = &self.vehicle {
            self.registry.release(vehicle_id, self.id, unix_ms());
        }
    }
}

impl Connection {
    /// Could handling this message take long: a batch of many steps? (An alert's forecast no
    /// longer makes a message heavy: it spends at most
    /// [`crate::stream::session::FORECAST_STEPS_PER_MESSAGE`] model steps per message.)
    fn is_heavy(&self, text: &str) -> bool {
        text.len() > HEAVY_MESSAGE_BYTES
    }

    /// Queue a refusal's error reply; close behind it when the refusal ends the connection.
    fn refuse(&mut self, refused: Refusal) -> Then {
        match refused {
            Refusal::Reply(e) => {
                self.out.push(ServerMessage::Error(e));
                Then::Continue
            }
            Refusal::Close(refused) => {
                let (e, frame) = *refused;
                self.out.push(ServerMessage::Error(e));
                Then::Close(frame)
            }
        }
    }

    fn handle_text(&mut self, text: &str) -> Then {
        match self.dispatch(text) {
            Ok(then) => then,
            Err(refused) => self.refuse(refused),
        }
    }

    fn dispatch(&mut self, text: &str) -> Result<Then, Refusal> {
        let seed = ClientSeed { started: self.vehicle.is_some() };
        let message = match parse_json_seed(text.as_bytes(), seed)? {
            Parsed::Message(m) => m,
            Parsed::Refused(e) => return Err(e.into()),
            Parsed::Again(tag) => parse_json_seed(text.as_bytes(), tag)?,
        };
        let now = unix_ms();
        let message = match message {
            ClientMessage::Start(start) => return self.start(start, now),
            other => other,
        };
        // (The seed refuses steps and fixes before a start.)
        let Some((_, session)) = &self.vehicle else {
            return Err(ErrorMessage::new("not_started", "/type", "send a start message first").into());
        };
        let session = session.clone();
        let mut s = lock(&session);
        let (before, forecast_before) = (s.last_seq(), s.forecast_steps());
        let steps = match message {
            ClientMessage::Step(m) => s.step(&m, &mut self.out).map(|()| true)?,
            ClientMessage::Steps(m) => s.steps(m, self.config.stream_max_batch, &mut self.out).map(|()| true)?,
            ClientMessage::Fix(m) => {
                let replies = self.out.len();
                s.fix(&m, &mut self.out)?;
                for reply in &self.out[replies..] {
                    match reply {
                        ServerMessage::FixAck(ack) => {
                            let lead = s.lead_moments().0;
                            if let Some(score) = ack.models.get(&lead).and_then(|m| m.score) {
                                crate::telemetry::fix_scored(score.inside);
                            }
                        }
                        ServerMessage::Miscalibrated(m) => crate::telemetry::miscalibration(m.miscalibrated),
                        _ => {}
                    }
                }
                false
            }
            ClientMessage::Start(_) => false, // answered above
        };
        if steps {
            crate::telemetry::steps_ingested("stream", s.last_seq() - before);
        }
        crate::telemetry::forecast_steps(s.forecast_steps() - forecast_before);
        self.registry.touch(&mut s, now);
        Ok(Then::Continue)
    }

    fn start(&mut self, start: StartMessage, now: u64) -> Result<Then, Refusal> {
        if self.vehicle.is_some() {
            return Err(ErrorMessage::new(
                "already_started",
                "/type",
                "this connection already streams a vehicle; open another connection",
            )
            .into());
        }
        let config =
            SessionConfig::try_from(&start).map_err(|e| ErrorMessage::new("invalid_field", e.pointer, e.message))?;
        if let Some(routed) = self.routed_as.as_deref().filter(|r| *r != start.vehicle_id) {
            return Err(ErrorMessage::new(
                "invalid_field",
                "/vehicle_id",
                format!(
                    "the connection was opened for vehicle {routed:?} (its vehicle_id query parameter, which the \
                     gateway routes by); start that vehicle, or reconnect with this one's id"
                ),
            )
            .into());
        }
        if self.shared.is_some() {
            self.registry.has_room(&start.vehicle_id).map_err(refusal)?;
            return Ok(Then::Claim(Box::new((start, config))));
        }
        let claim = self.registry.claim(&start.vehicle_id, config, self.id, now).map_err(refusal)?;
        self.started(start.vehicle_id, claim);
        Ok(Then::Continue)
    }

    /// Claim the vehicle in the shared store, then take its session (`stream/shared.rs`).
    async fn claim_shared(&mut self, (start, config): (StartMessage, SessionConfig)) -> Then {
        let Some(store) = self.shared.clone() else { return Then::Continue };
        let vehicle_id = start.vehicle_id;
        // Session ids count per process: the replica's tag keeps them apart across replicas.
        let session = format!("{}-{}", store.tag(), self.registry.new_session_id());
        let claimed = store.claim(&vehicle_id, &config.fingerprint(), &session).await;
        let result = match claimed {
            Ok(SharedClaim::ConfigMismatch) => Err(refusal(ClaimError::ConfigMismatch)),
            Ok(SharedClaim::Claimed { generation, previous }) => {
                let ours = previous.as_ref().is_some_and(|p| p.owner == store.replica());
                self.registry
                    .claim_shared(&vehicle_id, config, self.id, unix_ms(), generation, previous, ours)
                    .map_err(refusal)
            }
            Err(e) => {
                tracing::warn!(error = %e, vehicle_id, "cannot claim the vehicle in the shared store");
                Err(Refusal::Close(Box::new((
                    ErrorMessage::new("store_unavailable", "", "the shared session store cannot be reached; reconnect"),
                    close_frame(close_code::AGAIN, "the shared session store cannot be reached; reconnect"),
                ))))
            }
        };
        match result {
            Ok(claim) => {
                self.started(vehicle_id, claim);
                Then::Continue
            }
            Err(refused) => self.refuse(refused),
        }
    }

    /// The session is this connection's: say so.
    fn started(&mut self, vehicle_id: String, claim: Claim) {
        let s = lock(&claim.session);
        self.out.push(ServerMessage::Started(StartedMessage {
            session: s.id().to_owned(),
            vehicle_id: vehicle_id.clone(),
            seq: s.last_seq(),
            resumed: claim.resumed,
        }));
        drop(s);
        self.takeover = Some(claim.takeover);
        self.durable = self.shared.is_some().then_some(claim.durable);
        self.vehicle = Some((vehicle_id, claim.session));
    }
}

/// A claim's refusal as the client hears it.
fn refusal(e: ClaimError) -> Refusal {
    match e {
        ClaimError::ConfigMismatch => ErrorMessage::new(
            "config_mismatch",
            "",
            "this vehicle has a session with a different configuration; resume it with the \
             same start fields, or use another vehicle_id",
        )
        .into(),
        ClaimError::Full { max } => Refusal::Close(Box::new((
            ErrorMessage::new(
                "too_many_sessions",
                "",
                format!("the server holds its maximum of {max} sessions; try again later"),
            ),
            close_frame(close_code::AGAIN, "too many sessions; try again later"),
        ))),
        ClaimError::Restore(why) => Refusal::Close(Box::new((
            ErrorMessage::new("store_unavailable", "", why),
            close_frame(close_code::ERROR, "the vehicle's stored session cannot be restored"),
        ))),
    }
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
