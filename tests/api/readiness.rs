//! Issue 28: readiness a client cannot switch off (finding 6), and from finding 9 the measured
//! phase's progress and the request fields that only a JSON object may fill. (The store's row
//! sizes and listing are tested on the store itself, in `src/jobs/store.rs`.)

use serde_json::{json, Value};

use crate::helpers::{spawn_app_with, TestApp};
use crate::ws::WsClient;

/// A job of `steps` steps, every one reported, with three models and the measured-input
/// phase: about 4.5 kB of the store's room per step, all reserved when it is accepted.
fn job_reserving(steps: usize) -> Value {
    json!({
        "trajectory": {"v": vec![1.0; steps], "theta": vec![0.001; steps]},
        "runs": 512, "seed": 5, "every": 1, "models": ["exact", "paper", "linearized"], "evaluate_measured": true
    })
}

async fn ready(app: &TestApp) -> u16 {
    app.client.get(app.url("/readyz")).send().await.unwrap().status().as_u16()
}

/// The runs of digits in `text` at least 4 long: a figure to the byte (or kB) would show one.
fn fine_figures(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_ascii_digit()).filter(|d| d.len() >= 4).map(str::to_owned).collect()
}

/// Finding 6: a long job, jobs that take the rest of the room, then one oversized job made
/// `/readyz` 503 "store is not writable" for as long as the jobs lasted, while small jobs were
/// still accepted (the refusal set readiness's probe to the refused size beside the
/// reservations). Reservations now play no part in readiness, and the 507 answer gives no
/// figure of the free room.
#[tokio::test]
async fn reservations_cannot_switch_readiness_off() {
    let app = spawn_app_with(|c| {
        c.store_max_bytes = Some(10_000_000);
        c.job_concurrency = 1;
        c.job_queue = 64;
    })
    .await;
    assert_eq!(ready(&app).await, 200);
    // 1. A long job holds the only worker, so every later job stays queued with its reservation.
    let long = json!({
        "trajectory": {"v": vec![1.0; 10_000], "theta": vec![0.001; 10_000]},
        "runs": 1_000_000, "seed": 7, "every": 100
    });
    let long = app.post_json("/v1/jobs", &long).await;
    assert_eq!(long.status(), 202, "{}", long.text().await.unwrap());
    let long_id = long.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned();
    let small = || json!({"trajectory": {"v": vec![1.0; 10], "theta": vec![0.0; 10]}, "runs": 100, "every": 10, "models": ["exact"]});
    // 2. Jobs of about 1.1 MB each take the room until one is refused.
    let mut refused = None;
    for _ in 0..20 {
        let res = app.post_json("/v1/jobs", &job_reserving(250)).await;
        match res.status().as_u16() {
            202 => continue,
            507 => {
                refused = Some(res.json::<Value>().await.unwrap());
                break;
            }
            other => panic!("{other}: {}", res.text().await.unwrap()),
        }
    }
    let refused = refused.expect("the room was never taken");
    let detail = refused["detail"].as_str().unwrap();
    assert!(detail.contains("MiB") && fine_figures(detail).is_empty(), "no figure to the byte: {detail}");
    assert_eq!(ready(&app).await, 200, "the store can write: reservations are not a failure");
    // 3. One oversized job (about 45 MB): refused, and readiness stays.
    let res = app.post_json("/v1/jobs", &job_reserving(10_000)).await;
    assert_eq!(res.status(), 507);
    let detail = res.json::<Value>().await.unwrap()["detail"].as_str().unwrap().to_owned();
    assert!(fine_figures(&detail).is_empty(), "{detail}");
    for _ in 0..3 {
        assert_eq!(ready(&app).await, 200, "readiness after the refusal");
    }
    // Small jobs are accepted, and readiness agrees.
    let res = app.post_json("/v1/jobs", &small()).await;
    assert_eq!(res.status(), 202, "{}", res.text().await.unwrap());
    assert_eq!(ready(&app).await, 200);
    app.client.post(app.url(&format!("/v1/jobs/{long_id}/cancel"))).send().await.unwrap();
    app.stop().await;
}

/// Finding 9: in the measured-input phase `runs_done` stayed at the total and nothing else
/// moved. The phase's own runs are reported (`measured_runs_done`), going forward to the total,
/// beside the simulation's `runs_done` at its total, with an estimate to go.
#[tokio::test]
async fn the_measured_phase_reports_its_runs() {
    let app = spawn_app_with(|c| c.job_concurrency = 1).await;
    // 16 blocks of 256 runs: long enough (a few seconds) for the watcher to see the second
    // phase's chunks merged one after another.
    let runs = 16 * 256;
    let body = json!({
        "trajectory": {"v": vec![1.0; 2_000], "theta": vec![0.001; 2_000]},
        "runs": runs, "seed": 11, "every": 10, "models": ["exact", "paper", "linearized"], "evaluate_measured": true
    });
    let res = app.post_json("/v1/jobs", &body).await;
    assert_eq!(res.status(), 202, "{}", res.text().await.unwrap());
    let id = res.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned();
    let mut ws = WsClient::connect(&app, &format!("/v1/jobs/{id}/events")).await;
    let mut measured = Vec::new();
    let last = loop {
        let event = ws.recv().await;
        if event["type"] == "succeeded" || event["type"] == "failed" || event["type"] == "cancelled" {
            break event;
        }
        if let Some(m) = event["measured_runs_done"].as_u64() {
            assert_eq!(event["runs_done"], runs, "the simulation is done in the second phase: {event}");
            measured.push((m, event["eta_s"].as_f64()));
        }
    };
    assert_eq!(last["type"], "succeeded", "{last}");
    assert!(measured.windows(2).all(|w| w[0].0 <= w[1].0), "{measured:?}");
    assert!(
        measured.iter().any(|(m, eta)| (1..runs).contains(m) && eta.is_some_and(|e| e > 0.0)),
        "the second phase's runs move, with an estimate: {measured:?}"
    );
    assert!(last.get("measured_runs_done").is_none(), "an ended job's progress is the simulation's: {last}");
    app.stop().await;
}

/// Finding 9: serde's derived structs also read a JSON array by position, so
/// `"noise": [0.1, 0.01]` was `{"sigma_v": 0.1, "sigma_theta": 0.01}` on calibrations and
/// evaluations, and `"windows": [5]`, `"localization": [5]` likewise. Each is now a 422 naming
/// the field, on every route that takes it.
#[tokio::test]
async fn request_structs_are_json_objects_only() {
    let app = spawn_app_with(|_| {}).await;
    let drive = crate::helpers::kitti_trajectory("2011_09_26_drive_0001_sync");
    let trajectory = json!({"v": [1.0, 1.0], "theta": [0.0, 0.0]});
    let cases = [
        ("/v1/calibrations", json!({"trajectories": [drive.clone()], "noise": [0.1, 0.01]}), "/noise"),
        ("/v1/calibrations", json!({"trajectories": [drive.clone()], "windows": [5]}), "/windows"),
        ("/v1/evaluations", json!({"trajectories": [drive.clone()], "noise": [0.1, 0.01]}), "/noise"),
        ("/v1/evaluations", json!({"trajectories": [drive.clone()], "windows": [5]}), "/windows"),
        ("/v1/predictions", json!({"trajectory": trajectory.clone(), "localization": [5]}), "/localization"),
        ("/v1/predictions", json!({"trajectory": trajectory.clone(), "noise": [0.1]}), "/noise"),
        ("/v1/jobs", json!({"trajectory": trajectory.clone(), "noise": [0.1]}), "/noise"),
    ];
    for (path, body, pointer) in cases {
        let res = app.post_json(path, &body).await;
        assert_eq!(res.status(), 422, "{path} {body}");
        assert_eq!(res.headers()["content-type"], "application/problem+json");
        let problem: Value = res.json().await.unwrap();
        assert_eq!(problem["errors"][0]["pointer"], pointer, "{path}: {problem}");
    }
    // The stream's `start`.
    let mut c = WsClient::stream(&app).await;
    c.send(&json!({"type": "start", "vehicle_id": "v1", "localization": [5]})).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/localization")), "{e}");
    app.stop().await;
}

/// Finding 9: `sigma_v = 1e200` passed the noise's checks, its variance overflowed, and the
/// overflow was blamed on the steps (`/v`, `/trajectory`). A standard deviation above 1e9 is
/// refused, naming it, wherever it is given.
#[tokio::test]
async fn an_absurd_sd_is_blamed_on_the_sd() {
    let app = spawn_app_with(|_| {}).await;
    let trajectory = json!({"v": [1.0, 1.0], "theta": [0.0, 0.0]});
    let drive = crate::helpers::kitti_trajectory("2011_09_26_drive_0001_sync");
    let cases = [
        ("/v1/predictions", json!({"trajectory": trajectory.clone(), "noise": {"sigma_v": 1e200}}), "/noise/sigma_v"),
        (
            "/v1/jobs",
            json!({"trajectory": trajectory.clone(), "noise": {"sigma_v": 1e200}, "runs": 10}),
            "/noise/sigma_v",
        ),
        (
            "/v1/predictions",
            json!({"trajectory": {"v": [1.0, 1.0], "theta": [0.0, 0.0], "sigma_v": [0.1, 1e200]}}),
            "/trajectory/sigma_v/1",
        ),
        ("/v1/evaluations", json!({"trajectories": [drive], "noise": {"sigma_theta": 1e200}}), "/noise/sigma_theta"),
    ];
    for (path, body, pointer) in cases {
        let res = app.post_json(path, &body).await;
        assert_eq!(res.status(), 422, "{path} {body}");
        let problem: Value = res.json().await.unwrap();
        assert_eq!(problem["errors"][0]["pointer"], pointer, "{path}: {problem}");
    }
    let mut c = WsClient::stream(&app).await;
    c.send(&json!({"type": "start", "vehicle_id": "v1", "noise": {"sigma_v": 1e200}})).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/noise/sigma_v")), "{e}");
    let mut c = WsClient::stream(&app).await;
    c.start("v2", json!({})).await;
    c.send(&json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0, "sigma_v": 1e200})).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/sigma_v")), "{e}");
    app.stop().await;
}
