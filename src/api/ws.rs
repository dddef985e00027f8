//! The one WebSocket skeleton every socket of the server runs on (`/v1/stream`,
//! `/v1/vehicles/events`, `/v1/jobs/{id}/events`); a socket only says what it does with a
//! client message and with its own events ([`Handler`]).
//!
//! Each connection is one task that owns the socket: it reads a client message, lets the
//! handler answer it, and writes the answers itself before it reads the next message (RFC 6455
//! §5.5.1: once the client's close is read, nothing but our own close may be sent, so replies
//! still unwritten then would be lost). Writing in the same task costs no hand-over between
//! tasks per message (docs/deploy.md, "Stream cost"); a client that does not read makes a
//! write wait and, after `stream_max_lag_ms`, the connection is closed with 1008 — what is
//! buffered is bounded by the socket's write buffer, never by the client. Every open socket is
//! counted in [`Sockets`], whose one shutdown signal closes them all with 1001, and shutdown
//! waits for the count to reach zero. Pings go out every `stream_ping_interval_ms`; a peer
//! silent (not even a pong) for `stream_idle_timeout_ms` is closed with 1001. Protocol
//! violations close with their RFC 6455 code: invalid UTF-8 1007, message over the limit 1009,
//! others 1002.

use std::future::{pending, Future};
use std::time::Duration;

pub use axum::extract::ws::close_code;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use tokio::sync::watch;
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
    /// Tell every socket to close with 1001 after the messages written so far.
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
    /// Close after the messages written so far.
    Close(CloseFrame),
    /// The client does not read: close, waiting only briefly for it to take what is written.
    Abort(CloseFrame),
    /// The peer is gone or closed; nothing to send.
    Gone,
    /// A message of this many bytes was over the limit: close after the messages written so far.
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

/// The way to the client: the socket itself, written by the connection's one task.
pub struct Outbox {
    socket: WebSocket,
    lag: Duration,
    /// Messages written to the socket's buffer but not yet flushed to the kernel.
    unflushed: bool,
}

impl Outbox {
    /// Write a text message, waiting at most the lag limit for the client to make room. It
    /// reaches the client when the handler's turn ends (one flush for all its replies).
    pub async fn send(&mut self, text: String) -> Flow {
        self.write(Message::Text(text.into())).await
    }

    /// Queue `message` as JSON. Our wire types serialise infallibly (no non-string map keys).
    pub async fn send_json(&mut self, message: &impl Serialize) -> Flow {
        self.send(serde_json::to_string(message).unwrap_or_default()).await
    }

    async fn write(&mut self, message: Message) -> Flow {
        match timeout(self.lag, self.socket.feed(message)).await {
            Ok(Ok(())) => {
                self.unflushed = true;
                Ok(())
            }
            Ok(Err(_)) => Err(End::Gone),
            Err(_) => Err(slow_reader()),
        }
    }

    /// Send what is written, waiting at most the lag limit.
    async fn flush(&mut self) -> Flow {
        if !self.unflushed {
            return Ok(());
        }
        match timeout(self.lag, self.socket.flush()).await {
            Ok(Ok(())) => {
                self.unflushed = false;
                Ok(())
            }
            Ok(Err(_)) => Err(End::Gone),
            Err(_) => Err(slow_reader()),
        }
    }
}

fn slow_reader() -> End {
    End::Abort(CloseFrame {
        code: close_code::POLICY,
        reason: "slow reader: the client took none of its replies for the lag limit".into(),
    })
}

/// The per-socket limits, from the configuration.
struct Limits {
    max_message: usize,
    lag: Duration,
    ping_every: Duration,
    idle_after: Duration,
}

/// Upgrade to a socket run by `handler`, accepting messages (and frames) up to `max_message`
/// bytes. The buffers are small so that a thousand idle sockets stay cheap (tungstenite's
/// default is 128 KiB each way), and the read buffer smaller still: tungstenite zero-fills it
/// before every read, twice per message; large messages still arrive, in more reads. Every kind of socket gets the
/// same buffers, lag limit, keep-alive and idle timeout, and counts against one cap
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
        .read_buffer_size(4 * 1024)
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
    let mut out = Outbox { socket, lag: limits.lag, unflushed: false };
    let opened = match handler.open(&mut out).await {
        Ok(()) => out.flush().await,
        Err(end) => Err(end),
    };
    let end = match opened {
        Ok(()) => read_loop(&mut handler, &mut out, &sockets, &limits).await,
        Err(end) => end,
    };
    handler.closed();
    // A message refused as too big is read (and dropped) only up to a few times the limit.
    let drain = match &end {
        End::Gone => false,
        End::TooBig(_, size) => *size <= 4 * limits.max_message,
        _ => true,
    };
    let close = match end {
        // Behind the replies written so far, which the client still gets.
        End::Close(frame) | End::TooBig(frame, _) => Some((frame, limits.lag + CLOSE_GRACE)),
        // The client does not read: what it has not taken by now is not waited for long.
        End::Abort(frame) => Some((frame, CLOSE_GRACE)),
        End::Gone => None,
    };
    let (mut sink, mut source) = out.socket.split();
    // Send the close while reading until the client's close reply: closing a socket with
    // unread input makes the kernel send a reset, which can destroy our close frame before the
    // client reads it; and a client blocked on sending would never read the close.
    let closed = async {
        if let Some((frame, within)) = close {
            let _ = timeout(within, sink.send(Message::Close(Some(frame)))).await;
        }
        let _ = timeout(CLOSE_GRACE, sink.close()).await;
    };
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
    tokio::join!(closed, drained);
}

/// What woke the connection.
enum Event {
    Shutdown,
    Handler,
    Timer,
    Frame(Option<Result<Message, axum::Error>>),
}

async fn read_loop(handler: &mut impl Handler, out: &mut Outbox, sockets: &Sockets, limits: &Limits) -> End {
    let mut shutdown = sockets.shutdown.subscribe();
    let shutdown = async move {
        let _ = shutdown.wait_for(|s| *s).await;
    };
    tokio::pin!(shutdown);
    let mut next_ping = Instant::now() + limits.ping_every;
    let mut last_heard = Instant::now();
    // One timer, re-armed only when it fires: arming a timer per message costs a lock of the
    // runtime's timer wheel twice (docs/deploy.md, "Stream cost").
    let timer = sleep_until(next_ping.min(last_heard + limits.idle_after));
    tokio::pin!(timer);
    loop {
        let event = tokio::select! {
            biased;
            () = &mut shutdown => Event::Shutdown,
            () = handler.ready() => Event::Handler,
            () = &mut timer => Event::Timer,
            frame = out.socket.next() => Event::Frame(frame),
        };
        let turn = Instant::now();
        let flow = match event {
            Event::Shutdown => return End::close(close_code::AWAY, "server shutting down"),
            Event::Handler => handler.wake(out).await,
            Event::Timer => {
                let idle_at = last_heard + limits.idle_after;
                if turn >= idle_at {
                    return End::close(close_code::AWAY, "idle timeout");
                }
                let pinged = if turn >= next_ping {
                    next_ping = turn + limits.ping_every;
                    out.write(Message::Ping(Default::default())).await
                } else {
                    Ok(())
                };
                timer.as_mut().reset(next_ping.min(idle_at));
                pinged
            }
            Event::Frame(frame) => {
                last_heard = turn;
                match frame {
                    None | Some(Ok(Message::Close(_))) => return End::Gone,
                    Some(Err(e)) => return read_error(e),
                    Some(Ok(Message::Text(text))) => handler.text(text, out).await,
                    Some(Ok(Message::Binary(_))) => handler.binary(),
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => Ok(()),
                }
            }
        };
        // Every reply goes out before the next message is read (one flush for all of them); a
        // message that ends the connection has its replies sent behind it, with the close.
        if let Err(end) = flow {
            return end;
        }
        if let Err(end) = out.flush().await {
            return end;
        }
        // The idle clock runs only while the connection listens: time spent writing to a
        // client is not the client's silence.
        last_heard += turn.elapsed();
    }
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
