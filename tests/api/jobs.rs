//! `/v1/jobs` against the real server: results, progress over WebSocket, cancel, limits — on
//! the SQLite store and on PostgreSQL — and jobs shared by two replicas of one database.

use futures_util::StreamExt;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use crate::helpers::{kitti_trajectory, spawn_app_on, spawn_app_with, wait_for_job, Backend};

/// Every test here runs against both job stores: the embedded SQLite file and PostgreSQL.
macro_rules! on_both_stores {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            use crate::helpers::Backend;
            $(#[tokio::test]
            async fn $name() {
                super::$name(Backend::Sqlite).await
            })*
        }
        mod postgres {
            use crate::helpers::Backend;
            $(#[tokio::test]
            async fn $name() {
                super::$name(Backend::Postgres).await
            })*
        }
    };
}

on_both_stores!(
    a_job_reproduces_the_exact_model_on_a_real_drive,
    the_same_seed_gives_the_same_bits_and_a_missing_seed_is_returned,
    progress_streams_over_websocket_and_a_late_watcher_gets_the_end,
    cancelling_stops_a_running_job_within_a_second,
    queue_and_budget_limits_answer_429_and_422,
    listing_is_newest_first_and_paginated,
    a_callback_is_posted_to_an_allowed_host_when_the_job_ends,
    a_job_with_systematic_errors_simulates_them_too,
    a_large_request_is_stored_compactly,
);

fn job(runs: u64, seed: u64) -> Value {
    json!({
        "trajectory": kitti_trajectory("2011_09_26_drive_0001_sync"),
        "noise": {"sigma_v": 0.01, "sigma_theta": 0.0005, "sigma_beta": 0.005},
        "runs": runs,
        "seed": seed,
        "every": 5
    })
}

async fn a_job_reproduces_the_exact_model_on_a_real_drive(backend: Backend) {
    let Some(app) = spawn_app_on(backend, |_| {}).await else { return };
    let res = app.post_json("/v1/jobs", &job(20_000, 7)).await;
    assert_eq!(res.status(), 202);
    let location = res.headers()["location"].to_str().unwrap().to_owned();
    let accepted: Value = res.json().await.unwrap();
    assert_eq!(accepted["seed"], 7);
    assert_eq!(format!("/v1/jobs/{}", accepted["id"].as_str().unwrap()), location);

    let done = wait_for_job(&app.client, &app.url(&location), 60).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let result = &done["result"];
    assert_eq!(result["runs"], 20_000);
    let steps = result["step"].as_array().unwrap().len();
    assert_eq!(result["monte_carlo"]["var_x"].as_array().unwrap().len(), steps);
    // The simulation estimates the heading terms too, and they agree with the exact model's
    // within 5 standard errors at every reported step.
    for field in ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"] {
        assert_eq!(result["monte_carlo"][field].as_array().map(Vec::len), Some(steps), "monte_carlo.{field}");
        assert!(result["models"]["paper"][field].is_null(), "paper.{field}");
    }
    let compared = &result["comparison"]["exact"];
    for field in ["z_cov_x_heading", "z_cov_y_heading"] {
        for z in compared[field].as_array().unwrap() {
            assert!(z.as_f64().unwrap().abs() < 5.0, "{field}: {}", compared[field]);
        }
    }
    // The tolerance is the verdict's own: every mean within 5 standard errors of the MC mean,
    // every variance within 5 sampling standard errors (sqrt(2/(R−1)) relative).
    let exact = &result["comparison"]["exact"]["summary"];
    assert_eq!(exact["verdict"], "consistent with Monte Carlo", "{exact}");
    assert!(exact["max_abs_z_mean"].as_f64().unwrap() < 5.0);
    // The paper's bound is far above the truth on this drive (docs/math.md §3: 70×–800× on long drives).
    let paper = &result["comparison"]["paper"]["summary"];
    assert!(paper["mean_var_ratio"].as_f64().unwrap() > 10.0, "{paper}");
    assert!(paper["verdict"].as_str().unwrap().starts_with("overestimates variance by"));
    assert!(result["models"]["linearized"]["var_x"].is_array());
    app.stop().await;
}

async fn the_same_seed_gives_the_same_bits_and_a_missing_seed_is_returned(backend: Backend) {
    let Some(app) = spawn_app_on(backend, |_| {}).await else { return };
    let mut results = Vec::new();
    for _ in 0..2 {
        let res: Value = app.post_json("/v1/jobs", &job(3_000, 99)).await.json().await.unwrap();
        let done = wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{}", res["id"].as_str().unwrap())), 60).await;
        results.push(done["result"]["monte_carlo"].clone());
    }
    assert_eq!(results[0], results[1]);
    let mut body = job(100, 0);
    body.as_object_mut().unwrap().remove("seed");
    let res: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    assert!(res["seed"].as_u64().is_some(), "{res}");
    app.stop().await;
}

async fn next_json(
    ws: &mut (impl StreamExt<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin),
) -> Option<Value> {
    loop {
        match ws.next().await? {
            Ok(Message::Text(t)) => return Some(serde_json::from_str(&t).unwrap()),
            Ok(Message::Close(frame)) => {
                let code = frame.map(|f| u16::from(f.code));
                assert_eq!(code, Some(1000), "normal close");
                return None;
            }
            Ok(_) => continue,
            Err(e) => panic!("socket error: {e}"),
        }
    }
}

/// The sequence asyncapi.yaml and the README give: `snapshot`, `progress`…, one final message,
/// a normal close — and a watcher of an ended job gets only the final message. Ended jobs
/// report their duration and mean speed (runs × steps / duration) in the event and in GET.
async fn progress_streams_over_websocket_and_a_late_watcher_gets_the_end(backend: Backend) {
    let Some(app) = spawn_app_on(backend, |_| {}).await else { return };
    // 1594 steps × 100 000 runs: seconds of work, so the watcher connects while it runs.
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "noise": {"sigma_v": 0.01, "sigma_theta": 0.0005, "sigma_beta": 0.005},
        "runs": 100_000, "seed": 3, "every": 100
    });
    let res: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let id = res["id"].as_str().unwrap().to_owned();
    let steps = res["steps"].as_u64().unwrap();
    let ws_url = format!("ws://{}/v1/jobs/{id}/events", app.addr);
    let (mut ws, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
    let mut messages = Vec::new();
    while let Some(msg) = next_json(&mut ws).await {
        messages.push(msg);
    }
    let kinds: Vec<&str> = messages.iter().map(|m| m["type"].as_str().unwrap()).collect();
    assert_eq!(kinds.first(), Some(&"snapshot"), "{kinds:?}");
    assert_eq!(kinds.last(), Some(&"succeeded"), "{kinds:?}");
    assert!(kinds.len() >= 3 && kinds[1..kinds.len() - 1].iter().all(|k| *k == "progress"), "{kinds:?}");
    let runs: Vec<u64> = messages.iter().map(|m| m["runs_done"].as_u64().unwrap()).collect();
    assert!(runs.windows(2).all(|w| w[0] <= w[1]), "progress is monotone: {runs:?}");
    let progress = &messages[1];
    assert!(progress["runs_total"] == 100_000 && progress["duration_s"].is_null(), "{progress}");
    let last = messages.last().unwrap();
    assert_eq!(last["runs_done"], 100_000);
    assert_eq!(last["result_url"], format!("/v1/jobs/{id}"));
    let ended_with_timing = |m: &Value| {
        let duration = m["duration_s"].as_f64().unwrap_or_else(|| panic!("no duration: {m}"));
        let rate = m["sample_steps_per_s"].as_f64().unwrap();
        assert!(duration > 0.0, "{m}");
        // The mean speed is the job's work over its duration (within the ms rounding of both).
        let expected = (100_000 * steps) as f64 / duration;
        assert!((rate / expected - 1.0).abs() < 1e-9, "{rate} against {expected}: {m}");
        duration
    };
    let live_duration = ended_with_timing(last);

    // After the end: only the final message, with the stored duration, then a normal close.
    let (mut late, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
    let msg = next_json(&mut late).await.unwrap();
    assert_eq!(msg["type"], "succeeded");
    let stored_duration = ended_with_timing(&msg);
    assert!((stored_duration - live_duration).abs() < 1.0, "{stored_duration} against {live_duration}");
    assert!(next_json(&mut late).await.is_none());
    let job: Value = app.client.get(app.url(&format!("/v1/jobs/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(ended_with_timing(&job["progress"]), stored_duration);
    app.stop().await;
}

async fn cancelling_stops_a_running_job_within_a_second(backend: Backend) {
    let Some(app) = spawn_app_on(backend, |_| {}).await else { return };
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "runs": 1_000_000, "seed": 1, "every": 100
    });
    let res: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let url = app.url(&format!("/v1/jobs/{}", res["id"].as_str().unwrap()));
    // Wait until it is running.
    for _ in 0..100 {
        let j: Value = app.client.get(&url).send().await.unwrap().json().await.unwrap();
        if j["status"] == "running" {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let asked = std::time::Instant::now();
    let res = app.client.delete(&url).send().await.unwrap();
    assert_eq!(res.status(), 202);
    let done = wait_for_job(&app.client, &url, 5).await;
    assert!(asked.elapsed() < std::time::Duration::from_secs(1), "took {:?}", asked.elapsed());
    assert_eq!(done["status"], "cancelled");
    assert!(done["progress"]["runs_done"].as_u64().unwrap() < 1_000_000);
    // Cancelling an ended job is a conflict (DELETE would now delete it: issue 12, finding 6).
    let again = app.client.post(format!("{url}/cancel")).send().await.unwrap();
    assert_eq!(again.status(), 409);
    assert_eq!(again.headers()["content-type"], "application/problem+json");
    app.stop().await;
}

async fn queue_and_budget_limits_answer_429_and_422(backend: Backend) {
    let Some(app) = spawn_app_on(backend, |c| {
        c.job_queue = 1;
        c.max_runs = 2_000_000;
        c.max_sample_steps = 2_000_000_000;
    })
    .await
    else {
        return;
    };
    let long = json!({"trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"), "runs": 1_000_000, "seed": 1});
    let mut statuses = Vec::new();
    let mut retry_after = None;
    for _ in 0..4 {
        let res = app.post_json("/v1/jobs", &long).await;
        if res.status() == 429 {
            retry_after = res.headers().get("retry-after").map(|v| v.to_str().unwrap().to_owned());
            assert_eq!(res.headers()["content-type"], "application/problem+json");
        }
        statuses.push(res.status().as_u16());
    }
    // One runs, one waits in the queue of length 1, the rest are refused.
    assert!(statuses.contains(&429), "{statuses:?}");
    assert!(retry_after.is_some());

    let over = json!({"trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"), "runs": 1_500_000});
    let res = app.post_json("/v1/jobs", &over).await;
    assert_eq!(res.status(), 422);
    let problem: Value = res.json().await.unwrap();
    assert_eq!(problem["errors"][0]["pointer"], "/runs");
    assert!(problem["detail"].as_str().unwrap().contains("budget"), "{problem}");

    for (body, pointer) in [
        (json!({"trajectory": {"v": [1], "theta": [0]}, "runs": 3_000_000}), "/runs"),
        (json!({"trajectory": {"v": [1], "theta": [0]}, "runs": 1}), "/runs"),
        (json!({"trajectory": {"v": [1], "theta": [0]}, "seed": -1}), "/seed"),
        (json!({"trajectory": {"v": [1], "theta": [0]}, "callback_url": "http://example.com/x"}), "/callback_url"),
        (json!({"trajectory": {"v": [1], "theta": [0]}, "input": "measured"}), "/input"),
        (json!({"runs": 10}), ""),
        // The reading options, as for predictions.
        (json!({"trajectory": {"v": [1], "theta": [0]}, "plane": "xz"}), "/plane"),
        (json!({"trajectory": {"v": [1], "theta": [0]}, "on_bad_time": "skip"}), "/on_bad_time"),
        (json!({"trajectory": {"format": "tum", "data": "0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n"}}), "/trajectory/data"),
    ] {
        let res = app.post_json("/v1/jobs", &body).await;
        assert_eq!(res.status(), 422, "{body}");
        let problem: Value = res.json().await.unwrap();
        assert_eq!(problem["errors"][0]["pointer"], pointer, "{problem}");
    }
    let res = app.client.get(app.url("/v1/jobs/nope")).send().await.unwrap();
    assert_eq!(res.status(), 404);
    let res = app.client.get(app.url("/v1/jobs?limit=0")).send().await.unwrap();
    assert_eq!(res.status(), 422);
    let res = app.client.get(app.url("/v1/jobs?limit=abc")).send().await.unwrap();
    assert_eq!(res.status(), 400);
    let res = app.client.get(app.url("/v1/jobs/nope/events")).send().await.unwrap();
    assert_eq!(res.status(), 404);
    app.stop().await;
}

async fn listing_is_newest_first_and_paginated(backend: Backend) {
    let Some(app) = spawn_app_on(backend, |_| {}).await else { return };
    let mut ids = Vec::new();
    for seed in 0..3 {
        let res: Value = app.post_json("/v1/jobs", &job(10, seed)).await.json().await.unwrap();
        ids.push(res["id"].as_str().unwrap().to_owned());
    }
    let page: Value = app.client.get(app.url("/v1/jobs?limit=2")).send().await.unwrap().json().await.unwrap();
    let got: Vec<&str> = page["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap()).collect();
    assert_eq!(got, [ids[2].as_str(), ids[1].as_str()]);
    let before = page["next_before"].as_i64().unwrap();
    let page: Value = app
        .client
        .get(app.url(&format!("/v1/jobs?limit=2&before={before}")))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(page["jobs"][0]["id"], ids[0].as_str());
    assert!(page["next_before"].is_null());
    app.stop().await;
}

async fn a_callback_is_posted_to_an_allowed_host_when_the_job_ends(backend: Backend) {
    use axum::routing::post;
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Value>(4);
    let receiver = axum::Router::new().route(
        "/hook",
        post(move |axum::Json(body): axum::Json<Value>| {
            let tx = tx.clone();
            async move {
                let _ = tx.send(body).await;
                "ok"
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let hook = format!("http://{}/hook", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, receiver).await });

    let Some(app) = spawn_app_on(backend, |c| c.callback_allow_hosts = vec!["127.0.0.1".into()]).await else {
        return;
    };
    let mut body = job(100, 5);
    body["callback_url"] = json!(hook);
    let res: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let got = tokio::time::timeout(std::time::Duration::from_secs(20), rx.recv()).await.unwrap().unwrap();
    assert_eq!(got["id"], res["id"]);
    assert_eq!(got["status"], "succeeded");
    assert_eq!(got["result_url"], format!("/v1/jobs/{}", res["id"].as_str().unwrap()));
    app.stop().await;
}

async fn a_job_with_systematic_errors_simulates_them_too(backend: Backend) {
    // A per-run speed scale and yaw-rate bias (docs/math.md §7) on the timed KITTI drive: the
    // exact model includes them, so the Monte Carlo must draw one k and one b per run as well,
    // or the comparison would find the model's variance hundreds of times too large.
    let Some(app) = spawn_app_on(backend, |_| {}).await else { return };
    let mut body = job(20_000, 11);
    body["noise"] = json!({"sigma_v": 0.01, "sigma_theta": 0.0005, "sigma_beta": 0.005,
                           "speed_scale_sd": 0.02, "yaw_rate_bias_sd": 0.005});
    let res = app.post_json("/v1/jobs", &body).await;
    assert_eq!(res.status(), 202, "{}", res.text().await.unwrap());
    let location = res.headers()["location"].to_str().unwrap().to_owned();
    let done = wait_for_job(&app.client, &app.url(&location), 120).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let exact = &done["result"]["comparison"]["exact"]["summary"];
    assert_eq!(exact["verdict"], "consistent with Monte Carlo", "{exact}");
    // The systematic part dominates: the MC sd at the end is far above the white-noise one.
    let mc_var = done["result"]["monte_carlo"]["var_x"].as_array().unwrap().last().unwrap().as_f64().unwrap();
    let white = app.post_json("/v1/jobs", &job(2_000, 11)).await;
    let white_loc = white.headers()["location"].to_str().unwrap().to_owned();
    let white = wait_for_job(&app.client, &app.url(&white_loc), 60).await;
    let white_var = white["result"]["monte_carlo"]["var_x"].as_array().unwrap().last().unwrap().as_f64().unwrap();
    assert!(mc_var > 10.0 * white_var, "systematic {mc_var} vs white {white_var}");
    app.stop().await;
}

/// Two replicas on one PostgreSQL database (`None` when PostgreSQL is not available).
async fn two_replicas() -> Option<(crate::helpers::TestApp, crate::helpers::TestApp)> {
    let url = tokio::task::spawn_blocking(crate::pg::fresh_database).await.unwrap()?;
    let a = spawn_app_with(|c| c.database_url = Some(url.clone())).await;
    let b = spawn_app_with(|c| c.database_url = Some(url.clone())).await;
    Some((a, b))
}

#[tokio::test]
async fn two_replicas_share_a_job_and_its_result_is_the_single_process_bits() {
    let Some((a, b)) = two_replicas().await else { return };
    // 60 000 runs are 235 blocks: several chunks, claimed by both replicas' workers.
    let body = job(60_000, 4242);
    let res = a.post_json("/v1/jobs", &body).await;
    assert_eq!(res.status(), 202);
    let location = res.headers()["location"].to_str().unwrap().to_owned();
    let shared = wait_for_job(&b.client, &b.url(&location), 120).await;
    assert_eq!(shared["status"], "succeeded", "{shared}");

    let single = crate::helpers::spawn_app().await;
    let res = single.post_json("/v1/jobs", &body).await;
    let location = res.headers()["location"].to_str().unwrap().to_owned();
    let alone = wait_for_job(&single.client, &single.url(&location), 120).await;
    assert_eq!(alone["status"], "succeeded", "{alone}");
    assert_eq!(shared["result"], alone["result"], "bit-identical to one process with the SQLite store");
    single.stop().await;
    a.stop().await;
    b.stop().await;
}

#[tokio::test]
async fn a_job_submitted_on_one_replica_is_watched_and_cancelled_on_another() {
    let Some((a, b)) = two_replicas().await else { return };
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"),
        "runs": 1_000_000, "seed": 8, "every": 100
    });
    let res: Value = a.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let id = res["id"].as_str().unwrap().to_owned();
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{}/v1/jobs/{id}/events", b.addr)).await.unwrap();
    let first = next_json(&mut ws).await.unwrap();
    assert_eq!(first["type"], "snapshot", "{first}");
    // Progress made by either replica's workers reaches the watcher on b.
    let mut progress = None;
    while progress.is_none() {
        let msg = tokio::time::timeout(std::time::Duration::from_secs(30), next_json(&mut ws)).await.unwrap().unwrap();
        if msg["type"] == "progress" && msg["runs_done"].as_u64().unwrap() > 0 {
            progress = Some(msg);
        }
    }
    let res = b.client.post(b.url(&format!("/v1/jobs/{id}/cancel"))).send().await.unwrap();
    assert_eq!(res.status(), 202);
    let asked = std::time::Instant::now();
    let mut last = progress.unwrap();
    while let Some(msg) = next_json(&mut ws).await {
        last = msg;
    }
    assert_eq!(last["type"], "cancelled", "{last}");
    assert!(asked.elapsed() < std::time::Duration::from_secs(2), "the final event took {:?}", asked.elapsed());
    // Both replicas' workers stop: the job's runs stay where the cancel left them.
    let on_a = wait_for_job(&a.client, &a.url(&format!("/v1/jobs/{id}")), 5).await;
    assert_eq!(on_a["status"], "cancelled");
    let runs = on_a["progress"]["runs_done"].as_u64().unwrap();
    assert!(runs < 1_000_000);
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    let later: Value = a.client.get(a.url(&format!("/v1/jobs/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!((later["status"].clone(), later["progress"]["runs_done"].as_u64().unwrap()), (json!("cancelled"), runs));
    a.stop().await;
    b.stop().await;
}

/// A job echoes the settings it runs with as a prediction of the same request does (one type,
/// one function): in its 202, its resource and the cancel answer, not in listings.
#[tokio::test]
async fn a_job_echoes_its_resolved_settings_as_a_prediction_does() {
    let app = spawn_app_with(|_| {}).await;
    // Lines 10843–10882 of TUM fr2_desk's ground truth: one time repeated (tests/data/README.md).
    let data =
        std::fs::read_to_string(crate::helpers::test_data("tum-fr2_desk-groundtruth-repeated-time.txt")).unwrap();
    let common = json!({
        "trajectory": {"data": data},
        "on_bad_time": "drop",
        "models": ["exact", "paper"],
        "every": 5,
        "confidence": 0.9,
        "initial_heading_sd": 0.01,
        "noise": {"sigma_v": 0.02},
    });
    let prediction: Value = app.post_json("/v1/predictions", &common).await.json().await.unwrap();
    let expected = &prediction["settings"];
    assert_eq!(expected["source"]["dropped_records"], 1, "{expected}");
    assert_eq!(expected["input"], "reference", "the job's trajectory is the simulation's true path");

    let mut job = common.clone();
    job["runs"] = json!(20);
    let res = app.post_json("/v1/jobs", &job).await;
    assert_eq!(res.status(), 202);
    let accepted: Value = res.json().await.unwrap();
    assert_eq!(&accepted["settings"], expected, "the 202");
    let url = app.url(accepted["links"]["self"].as_str().unwrap());
    let done = wait_for_job(&app.client, &url, 60).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(&done["settings"], expected, "GET /v1/jobs/{{id}}");
    let list: Value = app.client.get(app.url("/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert!(list["jobs"][0].get("settings").is_none(), "listings are light: {}", list["jobs"][0]);

    // The defaults resolved, and the cancel answer of a job that has not run yet.
    let long = json!({"trajectory": {"v": vec![1.0; 20_000], "theta": vec![0.0; 20_000]}, "runs": 500});
    let accepted: Value = app.post_json("/v1/jobs", &long).await.json().await.unwrap();
    let settings = &accepted["settings"];
    assert_eq!(settings["models"], json!(["exact", "paper", "linearized"]), "{settings}");
    assert_eq!((settings["every"].clone(), settings["confidence"].clone()), (json!(1), json!(0.95)));
    assert_eq!(settings["noise"]["sigma_v"], 0.01);
    assert_eq!(settings["source"], json!({"dropped_records": 0, "merged_records": 0}));
    let id = accepted["id"].as_str().unwrap();
    let res = app.client.post(app.url(&format!("/v1/jobs/{id}/cancel"))).send().await.unwrap();
    if res.status() == 202 {
        let cancelled: Value = res.json().await.unwrap();
        assert_eq!(&cancelled["settings"], settings);
    } else {
        assert_eq!(res.status(), 409, "it may have ended already");
    }
    app.stop().await;
}

/// A job's view reads its settings from the stored spec without its columns; a spec stored
/// before `source` was kept still gives them, with nothing reported for the reading.
#[test]
fn settings_are_read_from_a_stored_spec_old_or_new() {
    use driftcast::jobs::request::stored_settings;
    let request: driftcast::wire::JobRequest = serde_json::from_value(json!({
        "trajectory": {"v": [1.0, 1.0, 1.0], "theta": [0.0, 0.1, 0.0]},
        "runs": 10, "every": 2, "models": ["paper"], "initial_heading": 0.5,
    }))
    .unwrap();
    let limits = driftcast::jobs::JobLimits {
        max_steps: 10,
        max_runs: 100,
        max_sample_steps: 1000,
        callback_allow_hosts: Vec::new(),
    };
    let spec = request.into_spec(&limits).unwrap();
    let stored = serde_json::to_value(&spec).unwrap();
    assert_eq!(stored_settings(&stored.to_string()).unwrap(), spec.settings().unwrap());
    assert_eq!(spec.settings().unwrap().initial_heading, 0.5);
    let mut old = stored;
    old.as_object_mut().unwrap().remove("source");
    assert_eq!(stored_settings(&old.to_string()).unwrap(), spec.settings().unwrap(), "a columnar spec reports nothing");
}

/// A stored spec is checked again as it is read back: options out of range (a row another
/// build wrote, or a damaged one) are refused naming the field, for the view's settings and for
/// the worker alike, instead of run.
#[test]
fn a_stored_spec_whose_options_fail_their_check_is_refused_naming_the_field() {
    use driftcast::jobs::request::stored_settings;
    let request: driftcast::wire::JobRequest = serde_json::from_value(json!({
        "trajectory": {"v": [1.0, 1.0, 1.0], "theta": [0.0, 0.1, 0.0]}, "runs": 10,
    }))
    .unwrap();
    let limits = driftcast::jobs::JobLimits {
        max_steps: 10,
        max_runs: 100,
        max_sample_steps: 1000,
        callback_allow_hosts: Vec::new(),
    };
    let stored = serde_json::to_value(request.into_spec(&limits).unwrap()).unwrap();
    assert!(stored_settings(&stored.to_string()).is_ok());
    for (field, bad) in [("confidence", json!(1.5)), ("every", json!(0)), ("models", json!([]))] {
        let mut damaged = stored.clone();
        damaged[field] = bad;
        let refused = stored_settings(&damaged.to_string()).unwrap_err();
        assert!(refused.contains(&format!("/{field}")), "{field}: {refused}");
        let spec: driftcast::jobs::JobSpec = serde_json::from_value(damaged).unwrap();
        let refused = spec.options().unwrap_err();
        assert!(refused.contains(&format!("/{field}")), "{field}: {refused}");
    }
}

/// Issue 12, finding 6: a job's request was stored as the JSON of the validated job, every
/// column spelled out in full (a 4.8 MB request took about 184 MB a row). Now it is stored
/// zstd-compressed: no larger than the body that was posted, and the job still runs from it.
async fn a_large_request_is_stored_compactly(backend: Backend) {
    let mut database_url = None;
    let Some(app) = spawn_app_on(backend, |c| database_url = c.database_url.clone()).await else { return };
    let n = 200_000;
    let v: Vec<f64> = (0..n).map(|i| 1.0 + 0.3 * (i as f64 * 0.05).sin()).collect();
    let theta: Vec<f64> = (0..n).map(|i| 0.02 * (i as f64 * 0.013).cos()).collect();
    let body = serde_json::to_vec(&json!({
        "trajectory": {"v": v, "theta": theta}, "runs": 2, "seed": 7, "every": n, "models": ["exact"]
    }))
    .unwrap();
    let res = app
        .client
        .post(app.url("/v1/jobs"))
        .header("content-type", "application/json")
        .body(body.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 202);
    let id = res.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned();
    let sql = "SELECT length(request) + length(request_zstd) FROM jobs WHERE id = ";
    let stored: i64 = match database_url {
        None => {
            let conn = rusqlite::Connection::open(app.data_path().join("jobs.sqlite3")).unwrap();
            conn.query_row(&format!("{sql}?1"), [&id], |r| r.get(0)).unwrap()
        }
        Some(url) => {
            let (client, connection) = tokio_postgres::connect(&url, tokio_postgres::NoTls).await.unwrap();
            tokio::spawn(connection);
            let sql = sql.replace("length(", "octet_length(");
            client.query_one(&format!("{sql}$1"), &[&id]).await.unwrap().get::<_, i32>(0).into()
        }
    };
    eprintln!("{backend:?}: {stored} bytes stored for a request of {} bytes", body.len());
    assert!(stored as usize <= body.len(), "{stored} bytes stored for a {} byte request", body.len());
    let done = wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{id}")), 120).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    app.stop().await;
}

/// What the store reserves for a job at submission (issue 12, finding 10) is checked against
/// what real jobs write: for each shape (reported steps, models, the measured-input phase) the
/// stored checkpoint and result, read back from the SQLite file, fit in one copy of the
/// estimate (which counts them twice: file and write-ahead log), and the estimate is not more
/// than 3 times what they take, so a refusal is not far-fetched either.
#[tokio::test]
async fn a_jobs_storage_estimate_covers_what_it_writes() {
    let app = spawn_app_with(|_| {}).await;
    let drive = kitti_trajectory("2011_09_30_drive_0033_sync");
    let steps = 1_594u64;
    let shapes: [(u64, &[&str], bool); 5] = [
        (1, &["exact", "paper", "linearized"], true),
        (1, &["exact"], false),
        (10, &["exact", "paper", "linearized"], false),
        (100, &["paper"], true),
        (1_594, &["linearized"], false),
    ];
    for (every, models, measured) in shapes {
        let body = json!({
            "trajectory": drive, "runs": 512, "seed": 5, "every": every,
            "models": models, "evaluate_measured": measured
        });
        let res = app.post_json("/v1/jobs", &body).await;
        assert_eq!(res.status(), 202, "{}", res.text().await.unwrap());
        let location = res.headers()["location"].to_str().unwrap().to_owned();
        let done = wait_for_job(&app.client, &app.url(&location), 300).await;
        assert_eq!(done["status"], "succeeded", "{done}");
        let id = done["id"].as_str().unwrap().to_owned();
        let conn = rusqlite::Connection::open_with_flags(
            app.data_path().join("jobs.sqlite3"),
            rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
        )
        .unwrap();
        let (checkpoint, result): (i64, i64) = conn
            // The checkpoint itself is dropped at the job's end (issue 28); its size is kept.
            .query_row("SELECT checkpoint_bytes, length(result) FROM jobs WHERE id = ?1", [&id], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .unwrap();
        let written = (checkpoint + result) as u64;
        let reported = steps.div_ceil(every);
        let estimate = driftcast::jobs::request::storage_needed(reported, models.len() as u64, measured);
        eprintln!(
            "every {every}, {} models, measured {measured}: checkpoint {checkpoint} B, result {result} B, estimate {estimate} B (2 copies)",
            models.len()
        );
        assert!(written <= estimate / 2, "wrote {written} B, more than the estimate's one copy {}", estimate / 2);
        assert!(
            estimate / 2 <= 3 * written,
            "estimate {} B for {written} B written: far too pessimistic",
            estimate / 2
        );
    }
    app.stop().await;
}

/// A job every reported step of drive 0033 with three models and the measured-input phase:
/// about 7 MB to write after it is accepted.
fn a_job_with_a_large_result(runs: u64) -> Value {
    json!({
        "trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"), "runs": runs, "seed": 3, "every": 1,
        "models": ["exact", "paper", "linearized"], "evaluate_measured": true
    })
}

/// The same drive reported every 100 steps, one model: tens of kB.
fn a_job_with_a_small_result() -> Value {
    json!({"trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"), "runs": 512, "seed": 3, "every": 100, "models": ["exact"]})
}

async fn refused_for_room(res: reqwest::Response) -> Value {
    assert_eq!(res.status(), 507);
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    let problem: Value = res.json().await.unwrap();
    let detail = problem["detail"].as_str().unwrap().to_owned();
    assert!(detail.contains("checkpoints and result") && detail.contains("room for"), "{problem}");
    problem
}

/// Issue 12, finding 10: a job is accepted only if the store can hold what it will still write
/// (its checkpoints and result), beside what the accepted unfinished jobs have reserved. Here
/// the store's limit (`--store-max-bytes`, 10 MB) holds one large job: a second is refused with
/// 507 while the first runs (naming the bytes and the one reserving job), and accepted once
/// the first is cancelled and its reservation freed; a job too large for the whole store is
/// refused outright and leaves no row.
#[tokio::test]
async fn a_job_the_store_cannot_hold_is_refused_with_507() {
    let app = spawn_app_with(|c| c.store_max_bytes = Some(10_000_000)).await;
    let first = app.post_json("/v1/jobs", &a_job_with_a_large_result(1_000_000)).await;
    assert_eq!(first.status(), 202, "{}", first.text().await.unwrap());
    let first: Value = first.json().await.unwrap();
    let second = refused_for_room(app.post_json("/v1/jobs", &a_job_with_a_large_result(512)).await).await;
    assert!(second["detail"].as_str().unwrap().contains("reserved by 1 accepted unfinished jobs"), "{second}");
    let ready = || async { app.client.get(app.url("/readyz")).send().await.unwrap().status() };
    // Issue 28, finding 6: a refusal for want of room beside the reservations leaves the
    // store ready (it can write; reservations are clients' to make).
    assert_eq!(ready().await, 200, "ready: nothing failed to write");
    let small = app.post_json("/v1/jobs", &a_job_with_a_small_result()).await;
    assert_eq!(small.status(), 202, "a small job still fits: {}", small.text().await.unwrap());
    let cancel = app.client.post(app.url(&format!("/v1/jobs/{}/cancel", first["id"].as_str().unwrap()))).send().await;
    assert_eq!(cancel.unwrap().status(), 202);
    wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{}", first["id"].as_str().unwrap())), 30).await;
    assert_eq!(ready().await, 200, "ready again once the refused job would fit");
    let again = app.post_json("/v1/jobs", &a_job_with_a_large_result(512)).await;
    assert_eq!(again.status(), 202, "the cancelled job's reservation is freed: {}", again.text().await.unwrap());
    let listed: Value = app.client.get(app.url("/v1/jobs")).send().await.unwrap().json().await.unwrap();
    assert_eq!(listed["jobs"].as_array().unwrap().len(), 3, "the refused job left no row: {listed}");
    assert_eq!(ready().await, 200, "an accepted job of the refused size ends the refusal");
    app.stop().await;

    let tiny = spawn_app_with(|c| c.store_max_bytes = Some(2_000_000)).await;
    refused_for_room(tiny.post_json("/v1/jobs", &a_job_with_a_large_result(512)).await).await;
    tiny.stop().await;
}

/// The same rule on a real small file system: the store on a 4 MiB tmpfs (mounting needs root;
/// without it the test says so and does nothing) refuses the large job with 507 from the file
/// system's free space, and runs the small one.
#[tokio::test]
async fn a_job_larger_than_the_free_disk_is_refused_with_507() {
    let mount = tempfile::tempdir().unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs"])
        .arg(mount.path())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("cannot mount a tmpfs here (needs root): skipping the small-file-system test");
        return;
    }
    let dir = mount.path().to_path_buf();
    let app = spawn_app_with(|c| c.data_dir = dir).await;
    refused_for_room(app.post_json("/v1/jobs", &a_job_with_a_large_result(512)).await).await;
    let small = app.post_json("/v1/jobs", &a_job_with_a_small_result()).await;
    assert_eq!(small.status(), 202, "{}", small.text().await.unwrap());
    let location = small.headers()["location"].to_str().unwrap().to_owned();
    assert_eq!(wait_for_job(&app.client, &app.url(&location), 120).await["status"], "succeeded");
    app.stop().await;
    // Lazily: the stopped server's last workers may still hold the file for a moment.
    let unmounted = std::process::Command::new("umount").arg("-l").arg(mount.path()).status();
    assert!(unmounted.is_ok_and(|s| s.success()), "umount {}", mount.path().display());
}
