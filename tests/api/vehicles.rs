//! The fleet view while a client streams: `GET /v1/vehicles`, `/v1/vehicles/{id}` and the
//! events socket.

use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::helpers::spawn_app;
use crate::ws::{Event, WsClient};

#[tokio::test]
async fn the_fleet_list_shows_a_streaming_vehicle() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("fleet-1", json!({"alert": {"radius_m": 100.0}})).await;
    c.send(&json!({"type": "steps", "first_seq": 1, "v": [1.0, 1.0, 1.0], "theta": [0.0, 0.1, 0.0]})).await;
    let m = loop {
        let m = c.recv().await;
        if m["seq"] == 3 {
            break m;
        }
    };

    let list: Value = app.client.get(app.url("/v1/vehicles")).send().await.unwrap().json().await.unwrap();
    let vehicles = list["vehicles"].as_array().unwrap();
    assert_eq!(vehicles.len(), 1, "{list}");
    let v = &vehicles[0];
    assert_eq!(v["vehicle_id"], "fleet-1");
    assert_eq!(v["last_seq"], 3);
    assert_eq!(v["connected"], true);
    assert_eq!(v["alert_exceeded"], false);
    assert_eq!(v["moments"]["model"], "exact");
    assert_eq!(v["moments"]["var_x"], m["models"]["exact"]["var_x"]);
    assert_eq!(v["moments"]["semi_major"], m["models"]["exact"]["ellipse"]["semi_major"]);
    let now_ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64;
    assert!(now_ms - v["updated_unix_ms"].as_u64().unwrap() < 10_000);

    let one = app.client.get(app.url("/v1/vehicles/fleet-1")).send().await.unwrap();
    assert_eq!(one.status(), 200);
    assert_eq!(one.json::<Value>().await.unwrap(), *v);

    let missing = app.client.get(app.url("/v1/vehicles/nobody")).send().await.unwrap();
    assert_eq!(missing.status(), 404);
    assert_eq!(missing.headers()["content-type"], "application/problem+json");

    // After the connection drops, the session stays (resumable) but is not connected.
    drop(c);
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let v: Value = app.client.get(app.url("/v1/vehicles/fleet-1")).send().await.unwrap().json().await.unwrap();
        if v["connected"] == false {
            break;
        }
        assert!(Instant::now() < deadline, "still connected: {v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.stop().await;
}

#[tokio::test]
async fn the_events_socket_pushes_coalesced_updates() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("ev-1", json!({"report_every": 1000})).await;
    c.send(&json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0})).await;

    let mut events = WsClient::connect(&app, "/v1/vehicles/events").await;
    let snapshot = events.recv().await;
    assert_eq!(snapshot["type"], "snapshot");
    assert_eq!(snapshot["vehicles"][0]["vehicle_id"], "ev-1");

    // Stream 200 steps over about a second; the watcher sees far fewer, throttled updates
    // and, in the end, the last seq.
    let started = Instant::now();
    let streaming = tokio::spawn(async move {
        for seq in 2..=201u64 {
            c.send(&json!({"type": "step", "seq": seq, "v": 1.0, "theta": 0.0})).await;
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        c
    });
    let mut updates = Vec::new();
    loop {
        match events.next_event().await {
            Event::Json(m) => {
                assert_eq!(m["type"], "vehicle", "{m}");
                assert_eq!(m["vehicle"]["vehicle_id"], "ev-1");
                let seq = m["vehicle"]["last_seq"].as_u64().unwrap();
                updates.push((started.elapsed(), seq));
                if seq == 201 {
                    break;
                }
            }
            other => panic!("{other:?}"),
        }
    }
    let _c = streaming.await.unwrap();
    let elapsed = started.elapsed().as_millis() as usize;
    assert!(updates.len() <= elapsed / 250 + 2, "{} updates in {elapsed} ms", updates.len());
    // (Arrival gaps are not checked: a busy client can read two throttled updates together.)
    for pair in updates.windows(2) {
        assert!(pair[1].1 > pair[0].1, "{updates:?}");
    }
    app.stop().await;
}

#[tokio::test]
async fn detached_sessions_expire_after_the_ttl() {
    let app = crate::helpers::spawn_app_with(|c| c.stream_session_ttl_s = 1).await;
    let mut c = WsClient::stream(&app).await;
    c.start("ttl-1", json!({})).await;
    c.send(&json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0})).await;
    c.recv().await;
    drop(c);
    // Within the TTL it resumes …
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut c = WsClient::stream(&app).await;
    let started = c.start("ttl-1", json!({})).await;
    assert_eq!((started["resumed"].as_bool(), started["seq"].as_u64()), (Some(true), Some(1)));
    drop(c);
    // … after it, the sweeper has removed it.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let res = app.client.get(app.url("/v1/vehicles/ttl-1")).send().await.unwrap();
        if res.status() == 404 {
            break;
        }
        assert!(Instant::now() < deadline, "not swept");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut c = WsClient::stream(&app).await;
    let started = c.start("ttl-1", json!({})).await;
    assert_eq!((started["resumed"].as_bool(), started["seq"].as_u64()), (Some(false), Some(0)));
    app.stop().await;
}
