//! What every WebSocket shares (`src/api/ws.rs`): shutdown closes each kind of socket with
//! 1001 and a reason, and a silent socket is closed as idle.

use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::spawn_app_with;
use crate::ws::{Event, WsClient};

/// A job long enough (10¹⁰ sample-steps, minutes) to be running when the test acts; shutdown
/// checkpoints it.
fn long_job() -> Value {
    let v = vec![1.0; 10_000];
    json!({
        "trajectory": {"v": v, "theta": vec![0.001; 10_000]},
        "noise": {"sigma_v": 0.01, "sigma_theta": 0.0005, "sigma_beta": 0.005},
        "runs": 1_000_000,
        "seed": 7,
        "every": 1000
    })
}

/// Submit `long_job` and open its events socket; returns the socket after its snapshot.
async fn watch_running_job(app: &crate::helpers::TestApp) -> WsClient {
    let res: Value = app.post_json("/v1/jobs", &long_job()).await.json().await.unwrap();
    let id = res["id"].as_str().expect("a job id").to_owned();
    let mut watcher = WsClient::connect(app, &format!("/v1/jobs/{id}/events")).await;
    let first = watcher.recv().await;
    assert_eq!(first["type"], "snapshot", "the job should still run: {first}");
    watcher
}

#[tokio::test]
async fn shutdown_closes_every_kind_of_socket_with_1001_and_a_reason() {
    let app = spawn_app_with(|_| {}).await;
    let mut job = watch_running_job(&app).await;
    let mut fleet = WsClient::connect(&app, "/v1/vehicles/events").await;
    assert_eq!(fleet.recv().await["type"], "snapshot");
    let mut stream = WsClient::stream(&app).await;
    stream.start("bye-all", json!({})).await;

    let stopping = tokio::spawn(app.stop());
    for (name, socket) in [("job", &mut job), ("fleet", &mut fleet), ("stream", &mut stream)] {
        let (code, reason) = socket.recv_close().await;
        assert_eq!(code, 1001, "{name}: {reason}");
        assert_eq!(reason, "server shutting down", "{name}");
    }
    tokio::time::timeout(Duration::from_secs(20), stopping).await.expect("the server stopped").unwrap();
}

/// Not reading means not answering pings: a watcher that stays silent past the idle timeout
/// is closed with 1001 "idle timeout", while one that reads (and so answers pings) stays open.
#[tokio::test]
async fn silent_watchers_are_closed_as_idle() {
    let app = spawn_app_with(|c| {
        c.stream_ping_interval_ms = 100;
        c.stream_idle_timeout_ms = 600;
    })
    .await;
    let mut alive = WsClient::connect(&app, "/v1/vehicles/events").await;
    assert_eq!(alive.recv().await["type"], "snapshot");
    let mut silent_fleet = WsClient::connect(&app, "/v1/vehicles/events").await;
    assert_eq!(silent_fleet.recv().await["type"], "snapshot");
    let mut silent_job = watch_running_job(&app).await;

    // `alive` reads through the pings for twice the idle timeout: nothing else arrives.
    let quiet = tokio::time::timeout(Duration::from_millis(1200), alive.next_event()).await;
    assert!(quiet.is_err(), "a reading watcher was closed: {quiet:?}");

    for (name, socket) in [("fleet", &mut silent_fleet), ("job", &mut silent_job)] {
        let close = loop {
            match socket.next_event().await {
                Event::Json(m) => assert_eq!(m["type"], "progress", "{name}: {m}"),
                Event::Close(code, reason) => break (code, reason),
                Event::Ended => panic!("{name}: ended without a close frame"),
            }
        };
        assert_eq!(close, (1001, "idle timeout".to_owned()), "{name}");
    }
    app.stop().await;
}

/// A stream message is read by its `type` in one pass when the tag comes first, and in two
/// when it comes later (`src/wire/stream.rs` `ClientSeed`): both read the same, and name
/// the same field when it is wrong.
#[tokio::test]
async fn the_tag_may_come_anywhere_in_a_stream_message() {
    let app = spawn_app_with(|_| {}).await;
    let mut c = WsClient::stream(&app).await;
    c.send_text(r#"{"seq":1,"v":1,"theta":0,"type":"step"}"#).await;
    assert_eq!(c.recv().await["code"], "not_started");
    c.send_text(r#"{"vehicle_id":"order","report_every":1,"type":"start"}"#).await;
    assert_eq!(c.recv().await["type"], "started");
    for (first, later) in [
        (r#"{"type":"step","seq":1,"v":"x","theta":0}"#, r#"{"seq":1,"v":"x","theta":0,"type":"step"}"#),
        (
            r#"{"type":"fix","seq":1,"x":0,"y":0,"heading":0,"cov":[[1,0.5],[0,1]]}"#,
            r#"{"seq":1,"x":0,"y":0,"heading":0,"cov":[[1,0.5],[0,1]],"type":"fix"}"#,
        ),
        (r#"{"type":"teleport","seq":1}"#, r#"{"seq":1,"type":"teleport"}"#),
        (r#"{"type":"step","seq":1,"v":1,"theta":0,"w":2}"#, r#"{"seq":1,"type":"step","v":1,"theta":0,"w":2}"#),
        (r#"{"type":"teleport","seq":1,"#, r#"{"seq":1,"type":"teleport","#),
    ] {
        c.send_text(first).await;
        let a = c.recv().await;
        c.send_text(later).await;
        let b = c.recv().await;
        assert_eq!(a["type"], "error", "{first}: {a}");
        assert_eq!((&a["code"], &a["field"]), (&b["code"], &b["field"]), "{first}: {a}\n{later}: {b}");
    }
    for (seq, text) in [
        (1, r#"{"type":"step","seq":1,"v":1,"theta":0.1}"#),
        (2, r#"{"seq":2,"v":1,"theta":0.1,"type":"step"}"#),
        (3, r#"{"first_seq":3,"v":[1],"type":"steps","theta":[0.1]}"#),
    ] {
        c.send_text(text).await;
        let m = c.recv().await;
        assert_eq!((m["type"].as_str(), m["seq"].as_u64()), (Some("moments"), Some(seq)), "{text}: {m}");
    }
    app.stop().await;
}

/// Finding 7: the fleet and job-event sockets had no cap (5,000 idle ones held 565 MB). Every
/// kind of socket counts against one `--max-sockets`; an upgrade beyond it is a 503 with
/// `Retry-After` (no socket is made), and a closed socket frees its place.
#[tokio::test]
async fn every_kind_of_socket_counts_against_one_cap() {
    let app = spawn_app_with(|c| c.max_sockets = 2).await;
    let mut fleet = WsClient::connect(&app, "/v1/vehicles/events").await;
    assert_eq!(fleet.recv().await["type"], "snapshot");
    let mut stream = WsClient::stream(&app).await;
    stream.start("capped", json!({})).await;
    let job: Value = app.post_json("/v1/jobs", &long_job()).await.json().await.unwrap();
    let job_events = format!("/v1/jobs/{}/events", job["id"].as_str().unwrap());
    for path in ["/v1/vehicles/events", "/v1/stream", job_events.as_str()] {
        let url = format!("ws://{}{path}", app.addr);
        match tokio_tungstenite::connect_async(url).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(res)) => {
                assert_eq!(res.status(), 503, "{path}");
                assert_eq!(res.headers()["retry-after"], "1", "{path}");
                let body: Value = serde_json::from_slice(res.body().as_deref().unwrap_or_default()).unwrap();
                assert!(body["detail"].as_str().unwrap().contains("maximum of 2 WebSockets"), "{body}");
            }
            other => panic!("{path}: an upgrade beyond the cap was not refused: {:?}", other.map(|_| ())),
        }
    }
    futures_util::SinkExt::close(&mut fleet.ws).await.unwrap();
    let _ = fleet.next_event().await;
    // Its place is free once the server has closed it.
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    let mut watcher = loop {
        match tokio_tungstenite::connect_async(format!("ws://{}{job_events}", app.addr)).await {
            Ok((ws, _)) => break WsClient { ws },
            Err(e) => assert!(std::time::Instant::now() < deadline, "the freed place was not reused: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(watcher.recv().await["type"], "snapshot");
    app.stop().await;
}
