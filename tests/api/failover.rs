//! Vehicle sessions shared by replicas through PostgreSQL (issue 13, `src/stream/shared.rs`):
//! a logger whose replica dies (kill -9) resumes on another from the last checkpoint, loses no
//! step and applies none twice, and ends with the bits of an uninterrupted session.

use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::{spawn_app, spawn_app_with, ServerProcess};
use crate::pg::fresh_database;
use crate::ws::{Event, WsClient};

/// The session's configuration: every model, systematic terms, an alert (its state is in the
/// checkpoint too).
fn start_fields() -> Value {
    json!({
        "models": ["exact", "paper", "linearized"],
        "noise": {"sigma_v": 0.05, "sigma_theta": 0.004, "speed_scale_sd": 0.01, "yaw_rate_bias_sd": 0.0005},
        "rate_hz": 10.0,
        "alert": {"radius_m": 50.0}
    })
}

/// Steps `first..=last` of a curvy drive, as one `steps` message.
fn steps(first: u64, last: u64) -> Value {
    let seqs = first..=last;
    let v: Vec<f64> = seqs.clone().map(|k| 1.0 + 0.3 * (k as f64 * 0.05).sin()).collect();
    let theta: Vec<f64> = seqs.clone().map(|k| 0.02 * (k as f64 * 0.013).cos()).collect();
    let beta: Vec<f64> = seqs.map(|k| 0.001 * (k as f64 * 0.2).sin()).collect();
    json!({"type": "steps", "first_seq": first, "v": v, "theta": theta, "beta": beta})
}

/// Read until the moments of `seq`, keeping the highest `checkpointed` seq seen.
async fn moments_of(c: &mut WsClient, seq: u64, durable: &mut u64) -> Value {
    loop {
        let m = c.recv().await;
        match m["type"].as_str() {
            Some("checkpointed") => *durable = (*durable).max(m["seq"].as_u64().unwrap()),
            Some("moments") if m["seq"] == seq => return m,
            Some("moments" | "alert") => {}
            _ => panic!("unexpected {m}"),
        }
    }
}

/// What an uninterrupted session on one node answers after `n` steps.
async fn uninterrupted(n: u64) -> Value {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("reference", start_fields()).await;
    c.send(&steps(1, n)).await;
    let m = moments_of(&mut c, n, &mut 0).await;
    app.stop().await;
    m
}

#[tokio::test]
async fn a_vehicle_resumes_on_another_replica_after_kill_9_with_the_same_bits() {
    let Some(db) = fresh_database() else { return };
    let env = [("DRIFTCAST_DATABASE_URL", db.as_str()), ("DRIFTCAST_STREAM_CHECKPOINT_MS", "50")];
    let (dir_a, dir_b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut a = ServerProcess::start(dir_a.path(), &env).await;
    let b = ServerProcess::start(dir_b.path(), &env).await;
    let ws = |p: &ServerProcess| p.url("/v1/stream?vehicle_id=truck-9").replacen("http://", "ws://", 1);
    let n = 3000;

    let mut logger = WsClient::connect_url(&ws(&a)).await;
    let started = logger.start("truck-9", start_fields()).await;
    assert_eq!(started["resumed"], false);
    let mut durable = 0;
    logger.send(&steps(1, 1200)).await;
    moments_of(&mut logger, 1200, &mut durable).await;
    // Wait for a checkpoint at 1200, then send more that no checkpoint may have covered.
    while durable < 1200 {
        match logger.next_event().await {
            Event::Json(m) if m["type"] == "checkpointed" => durable = m["seq"].as_u64().unwrap(),
            Event::Json(_) => {}
            other => panic!("{other:?}"),
        }
    }
    // The other replica's fleet view shows the vehicle from its checkpoint.
    let client = reqwest::Client::new();
    let mut seen = Value::Null;
    for _ in 0..100 {
        seen = client.get(b.url("/v1/vehicles/truck-9")).send().await.unwrap().json().await.unwrap();
        if seen["last_seq"] == 1200 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!((seen["last_seq"].as_u64(), seen["connected"].as_bool()), (Some(1200), Some(true)), "{seen}");
    logger.send(&steps(1201, 1300)).await;
    moments_of(&mut logger, 1300, &mut durable).await;
    a.kill();

    let mut logger = WsClient::connect_url(&ws(&b)).await;
    let started = logger.start("truck-9", start_fields()).await;
    let resumed_at = started["seq"].as_u64().unwrap();
    assert_eq!(started["resumed"], true, "{started}");
    assert!((1200..=1300).contains(&resumed_at), "resumed at {resumed_at}, durable {durable}");
    // The logger resends from an earlier point than needed: the overlap is skipped.
    logger.send(&steps(resumed_at.saturating_sub(50).max(1), n)).await;
    let last = moments_of(&mut logger, n, &mut durable).await;
    let want = uninterrupted(n).await;
    assert_eq!(last["models"], want["models"], "bitwise equal moments after the failover");
    assert_eq!(last["nominal"], want["nominal"]);
    // The alert forecast spends a bounded budget per message (issue 28), so how far it got
    // depends on how the steps were cut into messages: equal when it is for the same seq.
    if last["forecast_seq"] == want["forecast_seq"] {
        assert_eq!(last["forecast_step"], want["forecast_step"]);
    }
    assert!(last.get("forecast_seq").is_some() && want.get("forecast_seq").is_some(), "{last} {want}");
}

#[tokio::test]
async fn a_vehicle_claimed_on_another_replica_closes_its_old_connection_with_4000() {
    let Some(db) = fresh_database() else { return };
    let shared = |c: &mut driftcast::config::ServeConfig| {
        c.database_url = Some(db.clone());
        c.stream_checkpoint_ms = 50;
    };
    let a = spawn_app_with(shared).await;
    let b = spawn_app_with(shared).await;
    let mut old = WsClient::stream(&a).await;
    old.start("van-2", start_fields()).await;
    old.send(&steps(1, 100)).await;
    let mut durable = 0;
    moments_of(&mut old, 100, &mut durable).await;
    while durable < 100 {
        if let Event::Json(m) = old.next_event().await {
            if m["type"] == "checkpointed" {
                durable = m["seq"].as_u64().unwrap();
            }
        }
    }
    let mut new = WsClient::stream(&b).await;
    let started = new.start("van-2", start_fields()).await;
    assert_eq!((started["resumed"].as_bool(), started["seq"].as_u64()), (Some(true), Some(100)), "{started}");
    // A's next checkpoint finds the newer generation: its connection is taken over.
    let (code, reason) = old.recv_close().await;
    assert_eq!(code, 4000, "{reason}");
    // Another configuration for the same vehicle is refused on any replica.
    let mut other = WsClient::stream(&a).await;
    other.send(&json!({"type": "start", "vehicle_id": "van-2", "models": ["paper"]})).await;
    assert_eq!(other.recv().await["code"], "config_mismatch");
    // Back on A: A's copy is stale (B moved the vehicle on), so A resumes from B's checkpoint.
    new.send(&steps(101, 150)).await;
    moments_of(&mut new, 150, &mut durable).await;
    while durable < 150 {
        if let Event::Json(m) = new.next_event().await {
            if m["type"] == "checkpointed" {
                durable = m["seq"].as_u64().unwrap();
            }
        }
    }
    let mut back = WsClient::stream(&a).await;
    let started = back.start("van-2", start_fields()).await;
    assert_eq!(started["seq"], 150, "{started}");
    a.stop().await;
    b.stop().await;
}

/// Issue 26: the stream creates its own `stream_sessions` table at start (`IF NOT EXISTS`),
/// where the jobs store's migration 3 created it before (that migration is a no-op now, its
/// number kept). A replica started on a database that already has the table, the schema at
/// version 3 and a vehicle's checkpoint in it (what a replica of an earlier build left: the
/// same table, the same version) starts, and resumes the vehicle from that checkpoint.
#[tokio::test]
async fn a_replica_started_on_a_database_that_has_the_sessions_table_resumes_its_vehicles() {
    let Some(db) = fresh_database() else { return };
    let shared = |c: &mut driftcast::config::ServeConfig| {
        c.database_url = Some(db.clone());
        c.stream_checkpoint_ms = 50;
    };
    let a = spawn_app_with(shared).await;
    let mut logger = WsClient::stream(&a).await;
    logger.start("bus-7", start_fields()).await;
    logger.send(&steps(1, 80)).await;
    let mut durable = 0;
    moments_of(&mut logger, 80, &mut durable).await;
    while durable < 80 {
        if let Event::Json(m) = logger.next_event().await {
            if m["type"] == "checkpointed" {
                durable = m["seq"].as_u64().unwrap();
            }
        }
    }
    drop(logger);
    a.stop().await;

    let (client, connection) = tokio_postgres::connect(&db, tokio_postgres::NoTls).await.unwrap();
    tokio::spawn(connection);
    let version: i32 = client.query_one("SELECT version FROM driftcast_schema", &[]).await.unwrap().get(0);
    assert_eq!(version, 3, "the jobs schema keeps its numbering");
    let rows: i64 = client.query_one("SELECT count(*) FROM stream_sessions", &[]).await.unwrap().get(0);
    assert_eq!(rows, 1);

    let b = spawn_app_with(shared).await;
    let mut logger = WsClient::stream(&b).await;
    let started = logger.start("bus-7", start_fields()).await;
    assert_eq!((started["resumed"].as_bool(), started["seq"].as_u64()), (Some(true), Some(80)), "{started}");
    let version: i32 = client.query_one("SELECT version FROM driftcast_schema", &[]).await.unwrap().get(0);
    assert_eq!(version, 3);
    b.stop().await;
}

#[tokio::test]
async fn the_vehicle_id_query_parameter_must_name_the_started_vehicle() {
    let app = spawn_app().await;
    let mut c = WsClient::connect(&app, "/v1/stream?vehicle_id=alpha").await;
    c.send(&json!({"type": "start", "vehicle_id": "beta"})).await;
    let e = c.recv().await;
    assert_eq!((e["code"].as_str(), e["field"].as_str()), (Some("invalid_field"), Some("/vehicle_id")), "{e}");
    let started = c.start("alpha", json!({})).await;
    assert_eq!(started["vehicle_id"], "alpha");
    // A misspelt parameter is refused before the upgrade, with a problem naming it.
    let url = format!("ws://{}/v1/stream?vehicle_id=a&vehicel=b", app.addr);
    match tokio_tungstenite::connect_async(url).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), 400);
            assert_eq!(response.headers()["content-type"], "application/problem+json");
            let body = String::from_utf8(response.body().clone().unwrap_or_default()).unwrap();
            assert!(body.contains("vehicel"), "{body}");
        }
        other => panic!("expected a 400 refusal, got {:?}", other.map(|_| "an upgrade")),
    }
    app.stop().await;
}
