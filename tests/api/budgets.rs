//! Issue 28, finding 5: every route that reads a large body has a memory budget, calibrations and
//! evaluations a work cap estimated before the work, and their work stops when its request
//! times out.

use std::time::Duration;

use serde_json::{json, Value};
use tokio::io::AsyncWriteExt;

use crate::helpers::{kitti_trajectory, spawn_app_with, TestApp};

/// The longest shipped drive (1,594 steps, 159 s).
const LONG_DRIVE: &str = "2011_09_30_drive_0033_sync";

/// `driftcast_cancelled_total{route=...}` as `/metrics` shows it (0 before any).
async fn cancelled_total(app: &TestApp, route: &str) -> u64 {
    let text = app.client.get(app.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let prefix = format!("driftcast_cancelled_total{{route=\"{route}\"}} ");
    text.lines().find_map(|l| l.strip_prefix(&prefix)).map_or(0, |v| v.trim().parse().unwrap())
}

/// The pointer and detail of a 422.
async fn refused(response: reqwest::Response) -> (String, String) {
    assert_eq!(response.status(), 422);
    assert_eq!(response.headers()["content-type"], "application/problem+json");
    let problem: Value = response.json().await.unwrap();
    let pointer = problem["errors"][0]["pointer"].as_str().unwrap_or_default().to_owned();
    (pointer, problem["detail"].as_str().unwrap_or_default().to_owned())
}

/// Windows starting at every step (0.1 s) of the long drive: ~1.1 M model steps per likelihood
/// evaluation. The finding: a 64 KB body cost 15.7 CPU-s, a 197 KB one 205 CPU-s after its 408.
fn overlapping_calibration() -> Value {
    json!({
        "trajectories": [kitti_trajectory(LONG_DRIVE)],
        "window_lengths_s": [60.0, 120.0],
        "windows": {"stride_s": 0.1},
    })
}

/// A calibration that cannot end within seconds on any machine: fifteen overlapping lengths at
/// every step of the long drive, 8.3·10⁹ work units (what `--max-work-units` refuses by default).
fn endless_calibration() -> Value {
    let mut calibration = overlapping_calibration();
    calibration["window_lengths_s"] = json!((1..=15).map(|i| 10.0 * i as f64).collect::<Vec<_>>());
    calibration
}

/// Over `--max-work-units` (its default here), a calibration is refused before any work with a
/// 422 naming the limit and the field that drives the cost; under a lower cap the other drivers
/// are named; the existing requests pass under the default.
#[tokio::test]
async fn work_over_the_cap_is_refused_naming_the_field() {
    let app = spawn_app_with(|_| {}).await;
    let mut calibration = overlapping_calibration();
    calibration["window_lengths_s"] = json!((1..=15).map(|i| 10.0 * i as f64).collect::<Vec<_>>());
    let (pointer, detail) = refused(app.post_json("/v1/calibrations", &calibration).await).await;
    assert_eq!(pointer, "/windows/stride_s", "{detail}");
    assert!(detail.contains("--max-work-units"), "{detail}");
    // An evaluation is one pass per model: it takes thousands of overlapping lengths to pass.
    let mut evaluation = overlapping_calibration();
    evaluation["window_lengths_s"] = json!((1..=7900).map(|i| 0.02 * i as f64).collect::<Vec<_>>());
    let (pointer, detail) = refused(app.post_json("/v1/evaluations", &evaluation).await).await;
    assert_eq!(pointer, "/windows/stride_s", "{detail}");
    // The default request on the same drive is well under it.
    let plain = json!({"trajectories": [kitti_trajectory(LONG_DRIVE)]});
    assert_eq!(app.post_json("/v1/evaluations", &plain).await.status(), 200);
    app.stop().await;

    let app = spawn_app_with(|c| c.max_work_units = 10_000).await;
    let (pointer, _) = refused(app.post_json("/v1/calibrations", &plain).await).await;
    assert_eq!(pointer, "/trajectories");
    let many = json!({"trajectories": [kitti_trajectory(LONG_DRIVE)], "window_lengths_s": [5, 10, 15, 20, 25, 30]});
    let (pointer, _) = refused(app.post_json("/v1/evaluations", &many).await).await;
    assert_eq!(pointer, "/window_lengths_s");
    app.stop().await;
}

/// A calibration that would take minutes gets its 408 at the request timeout (1 s here), and its
/// blocking work then stops (it counts itself in `driftcast_cancelled_total`) instead of running
/// on after the client had its answer.
#[tokio::test]
async fn a_timed_out_calibration_stops_its_work() {
    let app = spawn_app_with(|c| {
        c.request_timeout_s = 1;
        c.max_work_units = u64::MAX;
    })
    .await;
    let before = cancelled_total(&app, "/v1/calibrations").await;
    let response = app.post_json("/v1/calibrations", &endless_calibration()).await;
    assert_eq!(response.status(), 408);
    // The work notices within milliseconds; the poll is bounded generously for a loaded machine.
    let mut after = before;
    for _ in 0..100 {
        after = cancelled_total(&app, "/v1/calibrations").await;
        if after > before {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(after, before + 1, "the timed-out calibration's work did not stop");
    app.stop().await;
}

/// A client that gives up (closes its connection) stops the work too, long before the
/// server's own timeout (120 s by default).
#[tokio::test]
async fn a_client_that_leaves_stops_its_calibration() {
    let app = spawn_app_with(|c| c.max_work_units = u64::MAX).await;
    let before = cancelled_total(&app, "/v1/calibrations").await;
    let impatient = reqwest::Client::builder().timeout(Duration::from_millis(1500)).build().unwrap();
    let sent = impatient.post(app.url("/v1/calibrations")).json(&endless_calibration()).send().await;
    match sent {
        Err(e) => assert!(e.is_timeout(), "{e}"),
        Ok(r) => panic!("the calibration should take longer than the client waits: {}", r.status()),
    }
    let mut after = before;
    for _ in 0..100 {
        after = cancelled_total(&app, "/v1/calibrations").await;
        if after > before {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(after, before + 1, "the abandoned calibration's work did not stop");
    app.stop().await;
}

/// The memory budget that predictions had now covers calibrations, evaluations, jobs and
/// `/v1/bags/topics` (the finding: four bag calibrations reached 2.8 GB, eight 200 MiB bag
/// listings 1.7 GB): while a trickled large calibration holds the budget, a large request to any
/// of them is 503 with `Retry-After`, and once it ends they are read again. The old flag's name
/// still sets the budget.
#[tokio::test]
async fn every_heavy_route_reserves_memory() {
    let app = spawn_app_with(|c| c.prediction_memory_budget_bytes = 64 << 20).await;
    // 2 MiB × 32 takes the budget less the small requests' eighth.
    let mut slow = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    slow.write_all(
        b"POST /v1/calibrations HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 2097152\r\n\r\n{\"trajectories\":",
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    // 5 MiB is a large request on each route (over 8 MiB at its amplification, even bag topics' 2×).
    let body = vec![b'x'; 5 << 20];
    let routes = [
        ("/v1/predictions", "application/json"),
        ("/v1/calibrations", "application/json"),
        ("/v1/evaluations", "application/octet-stream"),
        ("/v1/jobs", "application/json"),
        ("/v1/bags/topics", "application/octet-stream"),
    ];
    for (route, kind) in routes {
        let r = app.client.post(app.url(route)).header("content-type", kind).body(body.clone()).send().await.unwrap();
        assert_eq!(r.status(), 503, "{route} while the budget is spent");
        assert_eq!(r.headers()["retry-after"], "1", "{route}");
        let problem: Value = r.json().await.unwrap();
        assert!(problem["detail"].as_str().unwrap().contains("--memory-budget-bytes"), "{problem}");
    }
    drop(slow);
    tokio::time::sleep(Duration::from_millis(300)).await;
    for (route, kind) in routes {
        let r = app.client.post(app.url(route)).header("content-type", kind).body(body.clone()).send().await.unwrap();
        assert!(
            r.status() == 400 || r.status() == 422,
            "{route}: read (and refused) once the budget is free: {}",
            r.status()
        );
    }
    app.stop().await;
}
