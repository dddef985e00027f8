//! Persistence with the real binary: a job killed with SIGKILL mid-run resumes from its
//! checkpoint, and its result is bit-identical to an uninterrupted run with the same seed — on
//! the SQLite store, and on PostgreSQL (where the restarted process re-claims the dead one's
//! chunks once their leases run out).

use serde_json::{json, Value};

use crate::helpers::{kitti_trajectory, wait_for_job, ServerProcess};

#[tokio::test]
async fn a_job_survives_kill_9_and_finishes_bit_identical() {
    survives_kill_9(None).await;
}

#[tokio::test]
async fn a_job_survives_kill_9_and_finishes_bit_identical_on_postgres() {
    let Some(url) = tokio::task::spawn_blocking(crate::pg::fresh_database).await.unwrap() else { return };
    survives_kill_9(Some(url)).await;
}

/// The reference always runs uninterrupted on SQLite; the interrupted run on `database_url`.
async fn survives_kill_9(database_url: Option<String>) {
    let env: Vec<(&str, &str)> = database_url.as_deref().map(|u| ("DRIFTCAST_DATABASE_URL", u)).into_iter().collect();
    let client = reqwest::Client::new();
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "runs": 120_000,
        "seed": 2024,
        "every": 50,
        "models": ["exact"]
    });

    // Uninterrupted reference run.
    let ref_dir = tempfile::tempdir().unwrap();
    let reference = ServerProcess::start(ref_dir.path(), &[]).await;
    let res: Value = client.post(reference.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let want = wait_for_job(&client, &reference.url(&format!("/v1/jobs/{}", res["id"].as_str().unwrap())), 240).await;
    drop(reference);
    assert_eq!(want["status"], "succeeded", "{want}");

    // Interrupted run: kill -9 once a checkpoint is stored, then restart on the same data dir.
    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(dir.path(), &env).await;
    let res: Value = client.post(server.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let path = format!("/v1/jobs/{}", res["id"].as_str().unwrap());
    let mut killed_at = 0;
    for _ in 0..2000 {
        let j: Value = client.get(server.url(&path)).send().await.unwrap().json().await.unwrap();
        let done = j["progress"]["runs_done"].as_u64().unwrap();
        if j["status"] == "running" && done > 0 {
            killed_at = done;
            break;
        }
        assert_ne!(j["status"], "succeeded", "the job finished before it could be killed; make it longer");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    assert!(killed_at > 0, "no checkpoint seen");
    server.kill();

    let server = ServerProcess::start(dir.path(), &env).await;
    let got = wait_for_job(&client, &server.url(&path), 240).await;
    assert_eq!(got["status"], "succeeded", "{got}");
    assert!(killed_at < 120_000, "killed mid-run at {killed_at} runs");
    assert_eq!(
        got["result"]["monte_carlo"], want["result"]["monte_carlo"],
        "bit-identical after kill -9 at {killed_at} runs"
    );
    assert_eq!(got["result"]["comparison"], want["result"]["comparison"]);
}

/// The job's stored checkpoint, read from the real SQLite file beside the server.
fn stored_checkpoint(dir: &std::path::Path, id: &str) -> Option<Value> {
    let conn = rusqlite::Connection::open_with_flags(
        dir.join("jobs.sqlite3"),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .ok()?;
    let text: Option<String> =
        conn.query_row("SELECT checkpoint FROM jobs WHERE id = ?1", [id], |row| row.get(0)).ok()?;
    serde_json::from_str(&text?).ok()
}

/// Issue 12, finding 11: the measured-input evaluation (a job's second phase) was never
/// checkpointed, so a restart in it started that phase from zero. Now a checkpoint taken in
/// that phase carries its merged blocks: killed there with SIGKILL, the restarted server goes
/// on from them (no checkpoint after the restart holds fewer measured blocks, or none), and
/// the result is bit-identical to an uninterrupted run.
#[tokio::test]
async fn a_restart_in_the_measured_input_phase_resumes_it() {
    let client = reqwest::Client::new();
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "runs": 64 * 256,
        "seed": 77,
        "every": 50,
        "models": ["exact"],
        "evaluate_measured": true
    });
    let ref_dir = tempfile::tempdir().unwrap();
    let reference = ServerProcess::start(ref_dir.path(), &[]).await;
    let res: Value = client.post(reference.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let want = wait_for_job(&client, &reference.url(&format!("/v1/jobs/{}", res["id"].as_str().unwrap())), 600).await;
    drop(reference);
    assert_eq!(want["status"], "succeeded", "{want}");
    assert!(want["result"]["measured"].is_object(), "{want}");

    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(dir.path(), &[]).await;
    let res: Value = client.post(server.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let id = res["id"].as_str().unwrap().to_owned();
    let mut killed_at = None;
    for _ in 0..30_000 {
        if let Some(blocks) = stored_checkpoint(dir.path(), &id).and_then(|c| c["measured"]["blocks_done"].as_u64()) {
            if blocks > 0 {
                killed_at = Some(blocks);
                break;
            }
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    let killed_at = killed_at.expect("no checkpoint of the measured-input phase was seen");
    server.kill();
    assert!(killed_at < 64, "the phase ended before the kill ({killed_at} of 64 blocks); make the job longer");

    let server = ServerProcess::start(dir.path(), &[]).await;
    let path = format!("/v1/jobs/{id}");
    let mut fewest_after = u64::MAX;
    loop {
        let checkpoint = stored_checkpoint(dir.path(), &id);
        let job: Value = client.get(server.url(&path)).send().await.unwrap().json().await.unwrap();
        if let Some(c) = checkpoint {
            let blocks = c["measured"]["blocks_done"].as_u64();
            assert!(blocks.is_some(), "after the restart, a checkpoint without the measured phase: started over");
            fewest_after = fewest_after.min(blocks.unwrap());
        }
        if job["status"] != "running" && job["status"] != "queued" {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    let got = wait_for_job(&client, &server.url(&path), 60).await;
    assert_eq!(got["status"], "succeeded", "{got}");
    assert!(fewest_after >= killed_at, "measured blocks went from {killed_at} back to {fewest_after}");
    assert_eq!(
        got["result"]["measured"], want["result"]["measured"],
        "bit-identical after the kill at {killed_at} blocks"
    );
    assert_eq!(got["result"]["monte_carlo"], want["result"]["monte_carlo"]);
}

/// Issue 12, finding 11, on the shared path: with two replicas on PostgreSQL, the measured-input
/// evaluation is cut into chunks claimed by either replica and merged in block order into the
/// job's checkpoint, like the simulation. Replica A is killed with SIGKILL while it holds the
/// lease of one of that phase's chunks, after some of the phase is merged: replica B re-claims
/// the chunk once its lease runs out and finishes the job, the phase's merged blocks never go
/// back, the progress B reports never runs backwards, and the result is bit-identical to an
/// uninterrupted single-process run on SQLite.
#[tokio::test]
async fn a_replica_killed_in_the_measured_input_phase_on_postgres_leaves_it_to_another_with_the_same_bits() {
    let Some(url) = tokio::task::spawn_blocking(crate::pg::fresh_database).await.unwrap() else { return };
    let client = reqwest::Client::new();
    let blocks = 128u64;
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "runs": blocks * 256,
        "seed": 78,
        "every": 50,
        "models": ["exact"],
        "evaluate_measured": true
    });
    let ref_dir = tempfile::tempdir().unwrap();
    let reference = ServerProcess::start(ref_dir.path(), &[]).await;
    let res: Value = client.post(reference.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let want = wait_for_job(&client, &reference.url(&format!("/v1/jobs/{}", res["id"].as_str().unwrap())), 600).await;
    drop(reference);
    assert_eq!(want["status"], "succeeded", "{want}");
    assert!(want["result"]["measured"].is_object(), "{want}");

    let env = [("DRIFTCAST_DATABASE_URL", url.as_str()), ("DRIFTCAST_JOB_LEASE_MS", "1000")];
    let (dir_a, dir_b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut a = ServerProcess::start(dir_a.path(), &env).await;
    let b = ServerProcess::start(dir_b.path(), &env).await;
    let (db, connection) = tokio_postgres::connect(&url, tokio_postgres::NoTls).await.unwrap();
    tokio::spawn(connection);
    let res: Value = client.post(a.url("/v1/jobs")).json(&body).send().await.unwrap().json().await.unwrap();
    let id = res["id"].as_str().unwrap().to_owned();
    let path = format!("/v1/jobs/{id}");
    // A's leases are named after its process id.
    let owner_a = format!("%-{}-%", a.child.id());
    let merged = |row: tokio_postgres::Row| (row.get::<_, i64>(0) as u64, row.get::<_, i64>(1) as u64);
    let mut runs_seen = Vec::new();
    let mut killed_at = None;
    for _ in 0..30_000 {
        let job: Value = client.get(b.url(&path)).send().await.unwrap().json().await.unwrap();
        runs_seen.push(job["progress"]["runs_done"].as_u64().unwrap());
        assert_ne!(job["status"], "succeeded", "the job ended before A could be killed; make it longer");
        let row = db.query_one("SELECT blocks_done, blocks_total FROM jobs WHERE id = $1", &[&id]).await.unwrap();
        let (done, total) = merged(row);
        let held_by_a = db
            .query_opt(
                "SELECT first_block FROM job_chunks WHERE job_id = $1 AND state = 'open' AND first_block >= $2
                 AND lease_owner LIKE $3 AND lease_until_ms > (extract(epoch from clock_timestamp()) * 1000)::bigint",
                &[&id, &(blocks as i64), &owner_a],
            )
            .await
            .unwrap();
        if total == 2 * blocks && done > blocks && held_by_a.is_some() {
            killed_at = Some(done);
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    let killed_at = killed_at.expect("A never held a chunk of the measured-input phase after part of it was merged");
    a.kill();
    assert!(killed_at < 2 * blocks, "the phase was merged before the kill");

    let mut fewest_after = u64::MAX;
    let got = loop {
        if let Some(row) =
            db.query_opt("SELECT blocks_done, blocks_total FROM jobs WHERE id = $1", &[&id]).await.unwrap()
        {
            let (done, total) = merged(row);
            if total == 2 * blocks {
                fewest_after = fewest_after.min(done);
            }
        }
        let job: Value = client.get(b.url(&path)).send().await.unwrap().json().await.unwrap();
        runs_seen.push(job["progress"]["runs_done"].as_u64().unwrap());
        if job["status"] != "running" && job["status"] != "queued" {
            break job;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    assert_eq!(got["status"], "succeeded", "{got}");
    assert!(fewest_after >= killed_at, "merged blocks went from {killed_at} back to {fewest_after}");
    assert!(runs_seen.windows(2).all(|w| w[0] <= w[1]), "runs_done ran backwards: {runs_seen:?}");
    assert_eq!(runs_seen.last(), Some(&(blocks * 256)));
    assert_eq!(got["result"]["measured"], want["result"]["measured"], "bit-identical after the kill at {killed_at}");
    assert_eq!(got["result"], want["result"]);
}
