//! A small WebSocket test client over `tokio-tungstenite`.

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::protocol::frame::coding::{Data, OpCode};
use tokio_tungstenite::tungstenite::protocol::frame::Frame;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use crate::helpers::TestApp;

pub type Socket = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// What the server sent next.
#[derive(Debug)]
pub enum Event {
    Json(Value),
    Close(u16, String),
    /// The connection ended without a close frame.
    Ended,
}

pub struct WsClient {
    pub ws: Socket,
}

impl WsClient {
    pub async fn connect(app: &TestApp, path: &str) -> Self {
        let url = format!("ws://{}{path}", app.addr);
        let (ws, _) = tokio_tungstenite::connect_async(url).await.expect("connect");
        Self { ws }
    }

    /// Connect to a `ws://` URL (a server process, a gateway).
    pub async fn connect_url(url: &str) -> Self {
        let (ws, _) = tokio_tungstenite::connect_async(url).await.expect("connect");
        Self { ws }
    }

    pub async fn stream(app: &TestApp) -> Self {
        Self::connect(app, "/v1/stream").await
    }

    pub async fn send(&mut self, v: &Value) {
        self.send_text(&v.to_string()).await;
    }

    pub async fn send_text(&mut self, s: &str) {
        self.ws.send(Message::text(s)).await.expect("send");
    }

    pub async fn send_binary(&mut self, b: Vec<u8>) {
        self.ws.send(Message::binary(b)).await.expect("send");
    }

    /// A text frame whose payload is not UTF-8 (tungstenite's `Message::Text` cannot hold one).
    pub async fn send_invalid_utf8(&mut self, bytes: Vec<u8>) {
        let frame = Frame::message(bytes, OpCode::Data(Data::Text), true);
        self.ws.send(Message::Frame(frame)).await.expect("send");
    }

    /// The next text message or close, skipping pings and pongs; at most 10 s.
    pub async fn next_event(&mut self) -> Event {
        loop {
            let next =
                tokio::time::timeout(Duration::from_secs(10), self.ws.next()).await.expect("no message within 10 s");
            match next {
                Some(Ok(Message::Text(t))) => {
                    return Event::Json(serde_json::from_str(&t).expect("server sent bad JSON"))
                }
                Some(Ok(Message::Close(Some(f)))) => return Event::Close(u16::from(f.code), f.reason.to_string()),
                Some(Ok(Message::Close(None))) | None | Some(Err(_)) => return Event::Ended,
                Some(Ok(_)) => continue,
            }
        }
    }

    pub async fn recv(&mut self) -> Value {
        match self.next_event().await {
            Event::Json(v) => v,
            other => panic!("expected a message, got {other:?}"),
        }
    }

    /// Skip messages until the close frame.
    pub async fn recv_close(&mut self) -> (u16, String) {
        loop {
            match self.next_event().await {
                Event::Json(_) => continue,
                Event::Close(code, reason) => return (code, reason),
                Event::Ended => panic!("the connection ended without a close frame"),
            }
        }
    }

    /// Send `start` with `vehicle_id` plus `extra` fields; returns `started`.
    pub async fn start(&mut self, vehicle_id: &str, extra: Value) -> Value {
        let mut start = serde_json::json!({"type": "start", "vehicle_id": vehicle_id});
        if let Value::Object(extra) = extra {
            start.as_object_mut().unwrap().extend(extra);
        }
        self.send(&start).await;
        let started = self.recv().await;
        assert_eq!(started["type"], "started", "{started}");
        started
    }
}
