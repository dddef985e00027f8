//! The one WebSocket skeleton every socket of the server runs on (`/v1/stream`,
//! `/v1/vehicles/events`, `/v1/jobs/{id}/events`); a socket only says what it does with a
//! client message and with its own events ([`Handler`]).
//!
//! Each connection is two tasks: the reader here, which also wakes the handler and keeps the
//! connection alive, and a writer that drains a **bounded** queue into the socket. A client
//! that does not read fills the queue; a send then waits (so a streaming client's own sending
//! slows down too) and, after `stream_max_lag_ms`, the connection is closed with 1008 and the
//! queue dropped — nothing is buffered without bound. Every open socket is counted in
//! [`Sockets`], whose one shutdown signal closes them all with 1001, and shutdown waits for the
//! count to reach zero. Pings go out every `stream_ping_interval_ms`; a peer silent (not even a
//! pong) for `stream_idle_timeout_ms` is closed with 1001. Protocol violations close with their
//! RFC 6455 code: invalid UTF-8 1007, message over the limit 1009, others 1002.
//!
//! The reader takes the next client frame only once the writer has sent every reply queued so
//! far: a socket that has read the client's close can send nothing but its own close (RFC 6455
//! §5.5.1, and tungstenite refuses), so replies still queued then would be lost. Waiting for
//! that flush is bounded by the same lag limit (1008).

use std::future::{pending, Future};
use std::time::Duration;

pub use axum::extract::ws::close_code;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::{sleep_until, timeout, Instant};

use crate::config::ServeConfig;

/// A newer connection for the same vehicle took the session over (private range, RFC 6455 §7.4.2).
pub const TAKEN_OVER: u16 = 4000;

/// How long a closing connection may take to flush its last messages and the close frame.
const CLOSE_GRACE: Duration = Duration::from_secs(2);

/// Every open socket and their one shutdown signal; cheap to clone.
#[derive(Clone)]
pub struct Sockets {
    /// Turns true when graceful shutdown begins.
    shutdown: watch::Sender<bool>,
    /// Number of open sockets.
    open: watch::Sender<usize>,
}

impl Default for Sockets {
    fn default() -> Self {
        Self { shutdown: watch::Sender::new(false), open: watch::Sender::new(0) }
    }
}

impl Sockets {
    /// Tell every socket to finish its queued messages and close with 1001.
    pub fn begin_shutdown(&self) {
        self.shutdown.send_replace(true);
    }

    /// Wait (at most `limit`) for every socket to have closed.
    pub async fn wait_closed(&self, limit: Duration) {
        let mut rx = self.open.subscribe();
        let _ = timeout(limit, rx.wait_for(|n| *n == 0)).await;
    }

    /// Count a socket as open, unless `max` are open already.
    fn reserve(&self, max: usize) -> Option<Tracked> {
        let reserved = self.open.send_if_modified(|n| {
            let room = *n < max;
            if room {
                *n += 1;
            }
            room
        });
        reserved.then(|| Tracked(self.open.clone(), crate::telemetry::WsSession::open()))
    }
}

/// Counts a socket as open (here and in the metrics) until dropped.
struct Tracked(watch::Sender<usize>, #[allow(dead_code)] crate::telemetry::WsSession);

impl Drop for Tracked {
    fn drop(&mut self) {
        self.0.send_modify(|n| *n = n.saturating_sub(1));
    }
}

/// How a connection ends.
pub enum End {
    /// Close after the queued messages.
    Close(CloseFrame),
    /// Close now, dropping the queued messages (the client does not read them).
    Abort(CloseFrame),
    /// The peer is gone or closed; nothing to send.
    Gone,
    /// A message of this many bytes was over the limit: close after the queued messages.
    TooBig(CloseFrame, usize),
}

impl End {
    pub fn close(code: u16, reason: &str) -> Self {
        Self::Close(CloseFrame { code, reason: Utf8Bytes::from(reason) })
    }
}

/// `Err` ends the connection.
pub type Flow = Result<(), End>;

/// What one kind of socket does; the skeleton does the rest. `ready` runs inside the reader's
/// `select!`, so it must be cancel-safe (keep what it has waited for in `self`); the other
/// methods run to completion, with the reader waiting.
pub trait Handler: Send + 'static {
    /// Before the first client message: greet (a snapshot), or end at once.
    fn open(&mut self, _out: &mut Outbox) -> impl Future<Output = Flow> + Send {
        async { Ok(()) }
    }

    /// Completes when the handler has something to do in [`wake`](Self::wake); never by default.
    fn ready(&mut self) -> impl Future<Output = ()> + Send {
        pending()
    }

    /// Act on what `ready` waited for (send a fleet change or job progress, or end).
    fn wake(&mut self, _out: &mut Outbox) -> impl Future<Output = Flow> + Send {
        async { Ok(()) }
    }

    /// A text message from the client; ignored by default (watchers have nothing to say).
    fn text(&mut self, _text: Utf8Bytes, _out: &mut Outbox) -> impl Future<Output = Flow> + Send {
        async { Ok(()) }
    }

    /// A binary message from the client; ignored by default.
    fn binary(&mut self) -> Flow {
        Ok(())
    }

    /// The connection is ending, whatever the reason.
    fn closed(&mut self) {}
}

/// The bounded queue to the client.
pub struct Outbox {
    queue: mpsc::Sender<Message>,
    lag: Duration,
    /// Messages queued so far (the writer counts those it has sent).
    queued: u64,
}

impl Outbox {
    /// Queue a text message, waiting at most the lag limit for room.
    pub async fn send(&mut self, text: String) -> Flow {
        match self.queue.send_timeout(Message::Text(text.into()), self.lag).await {
            Ok(()) => {
                self.queued += 1;
                Ok(())
            }
            Err(mpsc::error::SendTimeoutError::Timeout(_)) => Err(slow_reader()),
            Err(mpsc::error::SendTimeoutError::Closed(_)) => Err(End::Gone),
        }
    }

    /// Queue `message` as JSON. Our wire types serialise infallibly (no non-string map keys).
    pub async fn send_json(&mut self, message: &impl Serialize) -> Flow {
        self.send(serde_json::to_string(message).unwrap_or_default()).await
    }
}

fn slow_reader() -> End {
    End::Abort(CloseFrame {
        code: close_code::POLICY,
        reason: "slow reader: the outgoing queue stayed full past the lag limit".into(),
    })
}

/// The per-socket limits, from the configuration.
struct Limits {
    max_message: usize,
    queue: usize,
    lag: Duration,
    ping_every: Duration,
    idle_after: Duration,
}

/// Upgrade to a socket run by `handler`, accepting messages (and frames) up to `max_message`
/// bytes. The buffers are small so that a thousand idle sockets stay cheap (tungstenite's
/// default is 128 KiB each way); large messages still arrive. Every kind of socket gets the
/// same buffers, queue, keep-alive and idle timeout, and counts against one cap
/// (`max_sockets`): beyond it the upgrade is answered 503 with `Retry-After`, before any
/// socket exists. The count is taken here, so a socket being upgraded already counts (an
/// upgrade that never completes drops it with the closure).
pub fn upgrade(
    ws: WebSocketUpgrade,
    sockets: &Sockets,
    config: &ServeConfig,
    max_message: usize,
    handler: impl Handler,
) -> Response {
    let limits = Limits {
        max_message,
        queue: config.stream_queue_capacity.max(1),
        lag: Duration::from_millis(config.stream_max_lag_ms),
        ping_every: Duration::from_millis(config.stream_ping_interval_ms.max(1)),
        idle_after: Duration::from_millis(config.stream_idle_timeout_ms.max(1)),
    };
    let Some(tracked) = sockets.reserve(config.max_sockets) else {
        return too_many_sockets(config.max_sockets);
    };
    let sockets = sockets.clone();
    ws.max_message_size(max_message)
        .max_frame_size(max_message)
        .read_buffer_size(16 * 1024)
        .write_buffer_size(16 * 1024)
        .on_upgrade(move |socket| serve(socket, sockets, limits, handler, tracked))
}

/// 503 for an upgrade beyond `max_sockets`.
fn too_many_sockets(max: usize) -> Response {
    use axum::response::IntoResponse;
    tracing::warn!(max_sockets = max, "WebSocket refused: at the socket cap");
    let mut response = crate::api::error::ApiError::Unavailable(format!(
        "the server holds its maximum of {max} WebSockets; try again later"
    ))
    .into_response();
    response.headers_mut().insert(axum::http::header::RETRY_AFTER, axum::http::HeaderValue::from_static("1"));
    response
}

async fn serve(socket: WebSocket, sockets: Sockets, limits: Limits, mut handler: impl Handler, tracked: Tracked) {
    let _tracked = tracked;
    let (sink, mut source) = socket.split();
    let (queue, rx) = mpsc::channel(limits.queue);
    let (abort, abort_rx) = oneshot::channel();
    let (written_tx, written) = watch::channel(0);
    let writer = tokio::spawn(write_loop(sink, rx, abort_rx, written_tx));
    let mut out = Outbox { queue, lag: limits.lag, queued: 0 };
    let end = match handler.open(&mut out).await {
        Ok(()) => read_loop(&mut handler, &mut source, &mut out, written, &sockets, &limits).await,
        Err(end) => end,
    };
    handler.closed();
    // A message refused as too big is read (and dropped) only up to a few times the limit.
    let drain = match &end {
        End::Gone => false,
        End::TooBig(_, size) => *size <= 4 * limits.max_message,
        _ => true,
    };
    // The close goes behind the queued messages; if the queue stays full, the writer drops
    // them and sends the close at once.
    match end {
        End::Close(frame) | End::TooBig(frame, _) => {
            if out.queue.send_timeout(Message::Close(Some(frame.clone())), limits.lag).await.is_err() {
                let _ = abort.send(frame);
            }
        }
        End::Abort(frame) => {
            let _ = abort.send(frame);
        }
        End::Gone => {}
    }
    drop(out);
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
    let _ = tokio::join!(timeout(limits.lag + CLOSE_GRACE, writer), drained);
}

async fn read_loop(
    handler: &mut impl Handler,
    source: &mut SplitStream<WebSocket>,
    out: &mut Outbox,
    mut written: watch::Receiver<u64>,
    sockets: &Sockets,
    limits: &Limits,
) -> End {
    let mut shutdown = sockets.shutdown.subscribe();
    let shutdown = async move {
        let _ = shutdown.wait_for(|s| *s).await;
    };
    tokio::pin!(shutdown);
    let mut next_ping = Instant::now() + limits.ping_every;
    let mut last_heard = Instant::now();
    // Since when the reader waits for the writer to send what is queued.
    let mut flushing_since: Option<Instant> = None;
    loop {
        let flushed = *written.borrow_and_update() >= out.queued;
        if flushed {
            // The idle clock runs only while the reader listens.
            if let Some(since) = flushing_since.take() {
                last_heard += since.elapsed();
            }
        } else {
            flushing_since.get_or_insert_with(Instant::now);
        }
        let idle_at = last_heard + limits.idle_after;
        let flush_by = flushing_since.map(|since| since + limits.lag);
        let deadline = flush_by.unwrap_or(idle_at).min(next_ping);
        let flow = tokio::select! {
            biased;
            () = &mut shutdown => return End::close(close_code::AWAY, "server shutting down"),
            () = handler.ready() => handler.wake(out).await,
            () = sleep_until(deadline) => {
                if flush_by.is_some_and(|by| by <= Instant::now()) {
                    return slow_reader();
                }
                if flush_by.is_none() && next_ping >= idle_at {
                    return End::close(close_code::AWAY, "idle timeout");
                }
                next_ping = Instant::now() + limits.ping_every;
                // A full queue already means traffic; skipping the ping is fine.
                if out.queue.try_send(Message::Ping(Default::default())).is_ok() {
                    out.queued += 1;
                }
                Ok(())
            }
            sent = written.changed(), if !flushed => match sent {
                Ok(()) => Ok(()),
                Err(_) => return End::Gone, // the writer ended: the peer is gone
            },
            frame = source.next(), if flushed => {
                last_heard = Instant::now();
                match frame {
                    None | Some(Ok(Message::Close(_))) => return End::Gone,
                    Some(Err(e)) => return read_error(e),
                    Some(Ok(Message::Text(text))) => handler.text(text, out).await,
                    Some(Ok(Message::Binary(_))) => handler.binary(),
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => Ok(()),
                }
            }
        };
        if let Err(end) = flow {
            return end;
        }
    }
}

/// Drain the queue into the socket; on abort, drop what is queued and close at once.
async fn write_loop(
    mut sink: SplitSink<WebSocket, Message>,
    mut rx: mpsc::Receiver<Message>,
    mut abort: oneshot::Receiver<CloseFrame>,
    written: watch::Sender<u64>,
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
        // `send` flushed it to the socket.
        written.send_modify(|n| *n += 1);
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

/// Close codes for what the WebSocket layer refuses before a handler sees a message.
fn read_error(e: axum::Error) -> End {
    if let Some(size) = too_big(&e) {
        let reason = format!("a message of {size} bytes is over the limit");
        return End::TooBig(CloseFrame { code: close_code::SIZE, reason: reason.into() }, size);
    }
    match e.into_inner().downcast_ref::<tungstenite::Error>() {
        Some(tungstenite::Error::Utf8(_)) => End::close(close_code::INVALID, "a text message is not valid UTF-8"),
        Some(tungstenite::Error::Protocol(p)) => End::close(close_code::PROTOCOL, &format!("protocol error: {p}")),
        _ => End::Gone,
    }
}
