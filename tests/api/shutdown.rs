//! Graceful shutdown with the real binary: SIGTERM checkpoints a running job (exit 0 within the
//! deadline) and a restart finishes it bit-identical; an in-flight request still completes;
//! a request that never completes cannot hold the process past the deadline.

use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::helpers::{kitti_trajectory, wait_for_job, ServerProcess};

#[tokio::test]
async fn sigterm_checkpoints_a_running_job_and_the_restart_finishes_it_identically() {
    let client = reqwest::Client::new();
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "runs": 60_000,
        "seed": 77,
        "every": 50,
        "models": ["exact"]
    });
    let env = [("DRIFTCAST_SHUTDOWN_DEADLINE_S", "10")];

    let ref_dir = tempfile::tempdir().unwrap();
    let reference = ServerProcess::start(ref_dir.path(), &env).await;
    let res: Value = client.post(reference.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let want = wait_for_job(&client, &reference.url(&format!("/v1/jobs/{}", res["id"].as_str().unwrap())), 240).await;
    drop(reference);
    assert_eq!(want["status"], "succeeded", "{want}");

    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(dir.path(), &env).await;
    let res: Value = client.post(server.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let path = format!("/v1/jobs/{}", res["id"].as_str().unwrap());
    let mut stopped_at = 0;
    for _ in 0..2000 {
        let j: Value = client.get(server.url(&path)).send().await.unwrap().json().await.unwrap();
        let done = j["progress"]["runs_done"].as_u64().unwrap();
        if j["status"] == "running" && done > 0 {
            stopped_at = done;
            break;
        }
        assert_ne!(j["status"], "succeeded", "the job finished before SIGTERM; make it longer");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(stopped_at > 0, "no checkpoint seen");
    let started = Instant::now();
    let status = server.terminate_within(Duration::from_secs(15)).expect("still running 15 s after SIGTERM");
    let took = started.elapsed();
    assert_eq!(status.code(), Some(0), "{status:?}");
    assert!(took < Duration::from_secs(10), "exit took {took:?}, over the 10 s deadline");

    // The store says running (to resume), with a checkpoint at least as far as we saw.
    {
        let conn = rusqlite::Connection::open(dir.path().join("jobs.sqlite3")).unwrap();
        let (status, runs_done): (String, i64) = conn
            .query_row("SELECT status, runs_done FROM jobs WHERE id = ?1", [res["id"].as_str().unwrap()], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .unwrap();
        assert_eq!(status, "running");
        assert!(runs_done as u64 >= stopped_at && (runs_done as u64) < 60_000, "{runs_done}");
    }

    let server = ServerProcess::start(dir.path(), &env).await;
    let got = wait_for_job(&client, &server.url(&path), 240).await;
    assert_eq!(got["status"], "succeeded", "{got}");
    assert_eq!(
        got["result"]["monte_carlo"], want["result"]["monte_carlo"],
        "bit-identical after SIGTERM at {stopped_at}"
    );
    assert_eq!(got["result"]["comparison"], want["result"]["comparison"]);
    eprintln!("SIGTERM with a running job: exit 0 in {took:?} (job stopped at >= {stopped_at} runs)");
}

/// A big prediction whose upload is under way when SIGTERM arrives: the listener closes at
/// once, but the request completes with 200 and the process then exits 0.
#[tokio::test]
async fn an_inflight_prediction_completes_after_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(dir.path(), &[("DRIFTCAST_SHUTDOWN_DEADLINE_S", "60")]).await;
    let n = 1_000_000;
    let mut body = String::with_capacity(n * 12);
    body.push_str(r#"{"trajectory":{"v":["#);
    for i in 0..n {
        body.push_str(if i == 0 { "1.0" } else { ",1.0" });
    }
    body.push_str(r#"],"theta":["#);
    for i in 0..n {
        body.push_str(if i == 0 { "0.001" } else { ",0.001" });
    }
    body.push_str(r#"]},"every":1000}"#);
    let addr = server.base.trim_start_matches("http://").to_owned();
    let mut stream = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let head = format!(
        "POST /v1/predictions HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    let (first, rest) = body.as_bytes().split_at(body.len() / 2);
    stream.write_all(first).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;

    let pid = server.child.id().to_string();
    let started = Instant::now();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    // New connections are refused once the drain has begun.
    let mut refused = false;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(20)).await;
        if tokio::net::TcpStream::connect(&addr).await.is_err() {
            refused = true;
            break;
        }
    }
    assert!(refused, "the listener still accepts after SIGTERM");
    stream.write_all(rest).await.unwrap();
    let mut response = Vec::new();
    tokio::time::timeout(Duration::from_secs(60), stream.read_to_end(&mut response)).await.unwrap().unwrap();
    let text = String::from_utf8_lossy(&response);
    assert!(text.starts_with("HTTP/1.1 200"), "{}", &text[..text.len().min(400)]);
    assert!(text.contains("\"step\""), "a prediction body");
    let mut status = None;
    for _ in 0..3000 {
        status = server.child.try_wait().unwrap();
        if status.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let status = status.expect("still running 30 s after the response");
    assert_eq!(status.code(), Some(0), "{status:?}");
    eprintln!("in-flight prediction finished, process exited {:?} after SIGTERM", started.elapsed());
}

/// A client that never finishes its upload cannot keep the process past the deadline.
#[tokio::test]
async fn a_stuck_request_cannot_hold_the_process_past_the_deadline() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(
        dir.path(),
        &[("DRIFTCAST_SHUTDOWN_DEADLINE_S", "3"), ("DRIFTCAST_REQUEST_TIMEOUT_S", "600")],
    )
    .await;
    let addr = server.base.trim_start_matches("http://").to_owned();
    let mut stream = tokio::net::TcpStream::connect(&addr).await.unwrap();
    stream
        .write_all(b"POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{")
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    let status = server.terminate_within(Duration::from_secs(10)).expect("still running 10 s after SIGTERM");
    let took = started.elapsed();
    assert_eq!(status.code(), Some(0), "{status:?}");
    assert!(took >= Duration::from_millis(1500) && took < Duration::from_millis(3500), "exit after {took:?}");
    drop(stream);
}
