//! The OpenAPI examples (`openapi/examples/*.json`) are a real KITTI drive and the server's real
//! answers: the requests are the first steps of the drive, converted to columnar form by the
//! library, and the responses what the server returns for them. `DRIFTCAST_BLESS=1` rewrites them
//! (then regenerate `openapi/openapi.json`).

use driftcast::formats::json::TrajectoryInput;
use serde_json::{json, Value};

use crate::helpers::{spawn_app, wait_for_job};

/// Steps of the excerpt.
const STEPS: usize = 5;

fn path(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/examples").join(name)
}

fn bless() -> bool {
    std::env::var_os("DRIFTCAST_BLESS").is_some_and(|v| v == "1")
}

/// Write the example (bless) or check it against `actual` on the given JSON pointers.
fn compare(name: &str, actual: &Value, pointers: &[&str]) {
    if bless() {
        std::fs::write(path(name), serde_json::to_string_pretty(actual).unwrap() + "\n").unwrap();
        return;
    }
    let committed: Value = serde_json::from_str(&std::fs::read_to_string(path(name)).unwrap()).unwrap();
    for p in pointers {
        assert_eq!(
            committed.pointer(p),
            actual.pointer(p),
            "openapi/examples/{name}{p} is out of date; regenerate with DRIFTCAST_BLESS=1 cargo test --test api examples"
        );
    }
}

/// The excerpt of the KITTI drive the examples use, as columnar request fields.
fn excerpt() -> Value {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/requests/kitti-2011_09_26_drive_0001.json");
    let request: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let input: TrajectoryInput = serde_json::from_value(request["trajectory"].clone()).unwrap();
    let t = input.into_trajectory(usize::MAX).unwrap();
    json!({
        "trajectory": {"v": t.v[..STEPS], "theta": t.theta[..STEPS], "beta": t.beta[..STEPS]},
        "initial_heading": t.initial_heading.unwrap(),
        "noise": request["noise"],
    })
}

#[tokio::test]
async fn the_examples_are_a_real_drive_and_the_servers_answers() {
    let app = spawn_app().await;
    let mut prediction_request = excerpt();
    prediction_request["models"] = json!(["exact", "paper", "linearized"]);
    prediction_request["every"] = json!(1);
    compare("prediction-request.json", &prediction_request, &[""]);
    let res = app.post_json("/v1/predictions", &prediction_request).await;
    assert_eq!(res.status(), 200);
    let prediction: Value = res.json().await.unwrap();
    compare("prediction.json", &prediction, &[""]);
    let res = app
        .client
        .post(app.url("/v1/predictions"))
        .header("accept", "text/csv")
        .json(&prediction_request)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let csv = res.text().await.unwrap();
    if bless() {
        std::fs::write(path("prediction.csv"), &csv).unwrap();
    } else {
        let committed = std::fs::read_to_string(path("prediction.csv")).unwrap();
        assert_eq!(
            committed, csv,
            "openapi/examples/prediction.csv is out of date; regenerate with DRIFTCAST_BLESS=1 cargo test --test api examples"
        );
    }

    let mut job_request = excerpt();
    job_request["runs"] = json!(10_000);
    job_request["seed"] = json!(7);
    job_request["every"] = json!(1);
    compare("job-request.json", &job_request, &[""]);
    let res = app.post_json("/v1/jobs", &job_request).await;
    assert_eq!(res.status(), 202);
    let accepted: Value = res.json().await.unwrap();
    compare("job-accepted.json", &accepted, &["/seed", "/runs", "/steps", "/progress/runs_total"]);
    let url = app.url(accepted["links"]["self"].as_str().unwrap());
    let job = wait_for_job(&app.client, &url, 60).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    // The result is reproducible from the seed; ids, times and speeds are not.
    compare("job.json", &job, &["/status", "/seed", "/result"]);
    let list: Value = app.client.get(app.url("/v1/jobs?limit=1")).send().await.unwrap().json().await.unwrap();
    compare("job-list.json", &list, &["/jobs/0/status", "/jobs/0/seed", "/next_before"]);
    app.stop().await;
}

#[test]
fn the_examples_are_in_the_openapi_document() {
    let doc = serde_json::to_value(driftcast::api::openapi()).unwrap();
    let read = |name: &str| -> Value { serde_json::from_str(&std::fs::read_to_string(path(name)).unwrap()).unwrap() };
    let op = &doc["paths"]["/v1/predictions"]["post"];
    assert_eq!(op["requestBody"]["content"]["application/json"]["example"], read("prediction-request.json"));
    assert_eq!(op["responses"]["200"]["content"]["application/json"]["example"], read("prediction.json"));
    let csv = std::fs::read_to_string(path("prediction.csv")).unwrap();
    assert_eq!(op["responses"]["200"]["content"]["text/csv"]["example"], Value::String(csv));
    let op = &doc["paths"]["/v1/jobs"]["post"];
    assert_eq!(op["requestBody"]["content"]["application/json"]["example"], read("job-request.json"));
    assert_eq!(op["responses"]["202"]["content"]["application/json"]["example"], read("job-accepted.json"));
}
