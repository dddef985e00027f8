//! Issue 28, finding 8: fair connection slots (one client cannot hold them all; probes are
//! answered at the cap), and finding 10: request framing and negotiation headers, all on raw
//! sockets so that the exact bytes reach the server. Distinct clients are distinct loopback
//! addresses (on Linux all of 127/8 is loopback).

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::helpers::{spawn_app_with, TestApp};

const PREDICTION: &str = r#"{"trajectory":{"v":[1,1,1,1],"theta":[0,0,0,0]}}"#;

/// A connection from `local` (e.g. 127.0.0.2) to the app.
async fn connect_from(local: &str, to: SocketAddr) -> TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(SocketAddr::new(local.parse().unwrap(), 0)).unwrap();
    socket.connect(to).await.unwrap()
}

/// One response read off `s`: its head and body (by `Content-Length`, or to EOF), `None` when
/// the connection is closed before a response head arrives.
async fn read_response(s: &mut TcpStream) -> Option<(String, String)> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        match tokio::time::timeout(Duration::from_secs(10), s.read(&mut chunk)).await.expect("no response") {
            Ok(0) | Err(_) => return None,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
        }
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let length = head.lines().find_map(|l| {
        l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().parse::<usize>().unwrap())
    });
    let chunked = head.to_ascii_lowercase().contains("transfer-encoding: chunked");
    let mut body = buf[head_end..].to_vec();
    let done = |body: &[u8]| match length {
        Some(n) => body.len() >= n,
        None => chunked && body.ends_with(b"0\r\n\r\n"),
    };
    while !done(&body) {
        match tokio::time::timeout(Duration::from_secs(10), s.read(&mut chunk)).await.expect("body stalled") {
            Ok(0) | Err(_) => break,
            Ok(n) => body.extend_from_slice(&chunk[..n]),
        }
    }
    Some((head, String::from_utf8_lossy(&body).into_owned()))
}

/// Send `request` on `s` and read the response (`None`: the server had closed the connection).
async fn exchange(s: &mut TcpStream, request: &str) -> Option<(String, String)> {
    s.write_all(request.as_bytes()).await.ok()?;
    read_response(s).await
}

fn healthz() -> String {
    "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n".to_owned()
}

fn prediction(extra_headers: &str) -> String {
    format!(
        "POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n{extra_headers}\
         Content-Length: {}\r\n\r\n{PREDICTION}",
        PREDICTION.len()
    )
}

/// How long the body of a [`stall`]ed prediction is.
const STALLED_BODY: usize = 1000;

/// Make `s` busy: send a prediction's head and none of its body, and wait for the server's
/// `100 Continue`, which proves the head was read and its handler is waiting for the body.
async fn stall(s: &mut TcpStream) {
    let head = format!(
        "POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
         Expect: 100-continue\r\nContent-Length: {STALLED_BODY}\r\n\r\n"
    );
    s.write_all(head.as_bytes()).await.unwrap();
    let mut got = Vec::new();
    let mut byte = [0u8; 1];
    while !got.ends_with(b"\r\n\r\n") {
        let n = tokio::time::timeout(Duration::from_secs(10), s.read(&mut byte)).await.expect("no 100").unwrap();
        assert_eq!(n, 1, "closed while stalled: {:?}", String::from_utf8_lossy(&got));
        got.push(byte[0]);
    }
    assert!(got.starts_with(b"HTTP/1.1 100"), "{:?}", String::from_utf8_lossy(&got));
}

/// Finish a [`stall`]ed prediction with a body that is not a trajectory: answered (a 4xx
/// problem), not closed, since a busy connection is never evicted.
async fn finish_stalled(s: &mut TcpStream) {
    s.write_all(&[b' '; STALLED_BODY]).await.unwrap();
    let response = read_response(s).await;
    assert!((400..500).contains(&status(&response)), "{response:?}");
}

fn status(response: &Option<(String, String)>) -> u16 {
    let (head, _) = response.as_ref().expect("the connection was closed without a response");
    head.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap_or(0)
}

/// A probe and a prediction from `from`, each on a new connection, through reqwest.
async fn probe_and_predict(app: &TestApp, from: &str) -> (u16, u16) {
    let client = reqwest::Client::builder()
        .local_address(from.parse::<IpAddr>().unwrap())
        .pool_max_idle_per_host(0)
        .build()
        .unwrap();
    let probe = client.get(app.url("/healthz")).send().await.unwrap().status().as_u16();
    let body: serde_json::Value = serde_json::from_str(PREDICTION).unwrap();
    let predicted = client.post(app.url("/v1/predictions")).json(&body).send().await.unwrap().status().as_u16();
    (probe, predicted)
}

/// Is `s` closed by the server (EOF or reset) within a short while?
async fn closed(s: &mut TcpStream) -> bool {
    let mut byte = [0u8; 1];
    matches!(tokio::time::timeout(Duration::from_millis(500), s.read(&mut byte)).await, Ok(Ok(0) | Err(_)))
}

/// Finding 8: keep-alive connections that send a request now and then held every slot, so
/// fresh probes and predictions got 503. Now a newcomer at the cap closes an idle connection
/// of the client holding the most slots (closing a keep-alive connection between requests
/// loses nothing), and the hog's busy connections are left alone.
#[tokio::test]
async fn a_client_holding_every_slot_with_keep_alive_leaves_room_for_others() {
    let app = spawn_app_with(|c| {
        c.max_connections = 16;
        // Let the one client hold everything: this is about what happens at the cap.
        c.max_connections_per_client = Some(16);
    })
    .await;
    let mut hog = Vec::new();
    for _ in 0..16 {
        let mut s = connect_from("127.0.0.2", app.addr).await;
        assert_eq!(status(&exchange(&mut s, &healthz()).await), 200);
        hog.push(s);
    }
    // Now and then a request: a round on every connection, all still served.
    for s in &mut hog {
        assert_eq!(status(&exchange(s, &healthz()).await), 200);
    }
    let (probe, predicted) = probe_and_predict(&app, "127.0.0.3").await;
    assert_eq!((probe, predicted), (200, 200), "a new client at the cap of idle keep-alive connections");
    // Each newcomer took one of the hog's idle connections; the others still serve.
    let mut open = 0;
    for s in &mut hog {
        if let Some(response) = exchange(s, &healthz()).await {
            assert_eq!(status(&Some(response)), 200);
            open += 1;
        }
    }
    assert!((14..16).contains(&open), "{open} of the hog's 16 connections still open");
    // A busy connection is never the one closed: with the hog's connections all mid-request
    // bar one idle, a newcomer takes the idle one (the stalled requests are unharmed).
    let mut busy = Vec::new();
    for _ in 0..15 {
        let mut s = connect_from("127.0.0.2", app.addr).await;
        stall(&mut s).await;
        busy.push(s);
    }
    assert_eq!(probe_and_predict(&app, "127.0.0.4").await, (200, 200));
    for s in &mut busy {
        finish_stalled(s).await;
    }
    app.stop().await;
}

/// Finding 8, per client: one address holds at most its budget (a quarter of the cap by
/// default): a new connection of its own replaces its oldest idle one, and when all of its
/// connections are busy it is told 503 while other clients are served.
#[tokio::test]
async fn one_address_holds_at_most_its_budget() {
    let app = spawn_app_with(|c| c.max_connections = 16).await;
    let mut hog = Vec::new();
    for _ in 0..8 {
        let mut s = connect_from("127.0.0.2", app.addr).await;
        assert_eq!(status(&exchange(&mut s, &healthz()).await), 200);
        hog.push(s);
    }
    // The first four were replaced, oldest first, by the next four.
    for (i, s) in hog.iter_mut().enumerate() {
        assert_eq!(closed(s).await, i < 4, "connection {i}");
    }
    let mut live = hog.split_off(4);
    for s in &mut live {
        stall(s).await;
    }
    let mut fifth = connect_from("127.0.0.2", app.addr).await;
    let refused = read_response(&mut fifth).await;
    assert_eq!(status(&refused), 503, "{refused:?}");
    let (head, body) = refused.unwrap();
    assert!(head.to_ascii_lowercase().contains("retry-after: 1"), "{head}");
    assert!(body.contains("this client holds its maximum of 4 connections"), "{body}");
    assert_eq!(probe_and_predict(&app, "127.0.0.3").await, (200, 200));
    for s in &mut live {
        finish_stalled(s).await;
    }
    app.stop().await;
}

/// Finding 8, probes: when every slot is busy, `/healthz` and `/readyz` are still answered
/// (from a few reserved slots, one request each), and anything else gets a 503 problem.
#[tokio::test]
async fn probes_are_answered_when_every_slot_is_busy() {
    let app = spawn_app_with(|c| {
        c.max_connections = 4;
        c.max_connections_per_client = Some(4);
    })
    .await;
    let mut busy = Vec::new();
    for _ in 0..4 {
        let mut s = connect_from("127.0.0.2", app.addr).await;
        stall(&mut s).await;
        busy.push(s);
    }
    for path in ["/healthz", "/readyz"] {
        let mut s = connect_from("127.0.0.3", app.addr).await;
        let response = exchange(&mut s, &format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n")).await;
        assert_eq!(status(&response), 200, "{path}: {response:?}");
        assert!(closed(&mut s).await, "a probe slot serves one request");
    }
    let mut s = connect_from("127.0.0.3", app.addr).await;
    let response = exchange(&mut s, &prediction("")).await;
    assert_eq!(status(&response), 503, "{response:?}");
    let (head, body) = response.unwrap();
    assert!(head.to_ascii_lowercase().contains("content-type: application/problem+json"), "{head}");
    assert!(body.contains("maximum of 4 connections"), "{body}");
    for s in &mut busy {
        finish_stalled(s).await;
    }
    assert_eq!(probe_and_predict(&app, "127.0.0.3").await, (200, 200));
    app.stop().await;
}

/// Finding 10: only the first `Content-Encoding` header was checked, so `identity` then
/// `gzip` had its body parsed as if uncompressed. Every header and every list element counts.
#[tokio::test]
async fn every_content_encoding_is_checked() {
    let app = spawn_app_with(|_| {}).await;
    for headers in [
        "Content-Encoding: identity\r\nContent-Encoding: gzip\r\n",
        "Content-Encoding: identity, gzip\r\n",
        "Content-Encoding: identity\r\nContent-Encoding: ,br\r\n",
    ] {
        let mut s = TcpStream::connect(app.addr).await.unwrap();
        let response = exchange(&mut s, &prediction(headers)).await;
        assert_eq!(status(&response), 415, "{headers:?}: {response:?}");
        assert!(response.unwrap().1.contains("Content-Encoding"), "{headers:?}");
    }
    let mut s = TcpStream::connect(app.addr).await.unwrap();
    let response = exchange(&mut s, &prediction("Content-Encoding: identity\r\nContent-Encoding: IDENTITY\r\n")).await;
    assert_eq!(status(&response), 200, "{response:?}");
    app.stop().await;
}

fn chunked_prediction(transfer_encoding: &str, extra: &str) -> String {
    format!(
        "POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n{transfer_encoding}{extra}\r\n\
         {:x}\r\n{PREDICTION}\r\n0\r\n\r\n",
        PREDICTION.len()
    )
}

/// Finding 10: `Transfer-Encoding: gzip, chunked` was accepted (hyper only checks that the
/// last coding is `chunked`), handing the handler a body still gzip-coded. Now anything but
/// `chunked` alone is a 400 naming the header, and the connection is closed.
#[tokio::test]
async fn transfer_codings_other_than_chunked_are_refused() {
    let app = spawn_app_with(|_| {}).await;
    for te in [
        "Transfer-Encoding: gzip, chunked\r\n",
        "Transfer-Encoding: gzip\r\nTransfer-Encoding: chunked\r\n",
        "Transfer-Encoding: chunked, chunked\r\n",
    ] {
        let mut s = TcpStream::connect(app.addr).await.unwrap();
        let response = exchange(&mut s, &chunked_prediction(te, "")).await;
        assert_eq!(status(&response), 400, "{te:?}: {response:?}");
        let (head, body) = response.unwrap();
        assert!(head.to_ascii_lowercase().contains("connection: close"), "{head}");
        assert!(head.contains("application/problem+json") && body.contains("Transfer-Encoding"), "{body}");
        assert!(closed(&mut s).await, "{te:?}: the connection was kept");
    }
    // Plain `chunked` (any case) is served.
    let mut s = TcpStream::connect(app.addr).await.unwrap();
    let response = exchange(&mut s, &chunked_prediction("Transfer-Encoding: Chunked\r\n", "")).await;
    assert_eq!(status(&response), 200, "{response:?}");
    app.stop().await;
}

/// Finding 10: `Transfer-Encoding` with `Content-Length`. hyper already frames such a request
/// by the transfer coding alone, drops the `Content-Length` and closes the connection after the
/// response (RFC 9112 §6.1), so a request smuggled behind the declared length is never read.
/// This pins that behaviour (the middleware cannot see the dropped header to refuse it).
#[tokio::test]
async fn transfer_encoding_with_content_length_closes_the_connection() {
    let app = spawn_app_with(|_| {}).await;
    for order in [true, false] {
        let (te, cl) = ("Transfer-Encoding: chunked\r\n", "Content-Length: 4\r\n");
        let framing = if order { format!("{te}{cl}") } else { format!("{cl}{te}") };
        let request = chunked_prediction(&framing, "") + &healthz();
        let mut s = TcpStream::connect(app.addr).await.unwrap();
        let response = exchange(&mut s, &request).await;
        assert_eq!(status(&response), 200, "{response:?}");
        // The pipelined `GET /healthz` behind it is not answered: the connection just closes.
        assert!(read_response(&mut s).await.is_none(), "a request behind TE + CL was served");
    }
    app.stop().await;
}

/// Finding 10: `Accept: text/csv;q=abc` was a 406 while `q=1.5` was taken as 1. A weight that
/// is not an RFC 9110 qvalue (0 to 1, at most three decimals) now makes its media range
/// malformed, and malformed ranges are ignored, as ranges that do not parse always were.
#[tokio::test]
async fn malformed_accept_weights_are_ignored() {
    let app = spawn_app_with(|_| {}).await;
    for (accept, csv) in [
        ("text/csv;q=abc", false),
        ("text/csv;q=1.5", false),
        ("text/csv;q=0.5555, application/json;q=0.1", false),
        ("text/csv;q=1.000, application/json;q=0.999", true),
        ("application/json;q=7, text/csv;q=0.2", true),
    ] {
        let mut s = TcpStream::connect(app.addr).await.unwrap();
        let response = exchange(&mut s, &prediction(&format!("Accept: {accept}\r\n"))).await;
        assert_eq!(status(&response), 200, "{accept}: {response:?}");
        let head = response.unwrap().0.to_ascii_lowercase();
        assert_eq!(head.contains("content-type: text/csv"), csv, "{accept}: {head}");
    }
    let mut s = TcpStream::connect(app.addr).await.unwrap();
    let response = exchange(&mut s, &prediction("Accept: text/csv;q=0, image/png;q=abc\r\n")).await;
    assert_eq!(status(&response), 406, "{response:?}");
    app.stop().await;
}
