//! `POST /v1/outages` through the real server: bags whose GPS fails (NaN fixes, missing fixes)
//! and the same drive as KITTI OXTS frames without a fix give the same outage, and bad options
//! are a 422 naming the field.

use serde_json::{json, Value};

use crate::helpers::{kitti_trajectory, spawn_app, test_data, TestApp};

const DRIVE: &str = "2011_09_26_drive_0001_sync";

async fn post_bag(app: &TestApp, path: &str, name: &str, query: &str) -> reqwest::Response {
    let body = std::fs::read(test_data(name)).unwrap();
    app.client
        .post(app.url(&format!("{path}?{query}")))
        .header("content-type", "application/octet-stream")
        .body(body)
        .send()
        .await
        .unwrap()
}

/// Seconds of each frame of the drive from its first (`timestamps.txt`: only the seconds of the
/// minute differ within this drive's minute).
fn frame_offsets() -> Vec<f64> {
    let text = std::fs::read_to_string(test_data(&format!("kitti-oxts/{DRIVE}.timestamps.txt"))).unwrap();
    let seconds: Vec<f64> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (hms, frac) = l.rsplit_once(' ').unwrap().1.split_once('.').unwrap();
            let parts: Vec<f64> = hms.split(':').map(|p| p.parse().unwrap()).collect();
            parts[0] * 3600.0 + parts[1] * 60.0 + parts[2] + format!("0.{frac}").parse::<f64>().unwrap()
        })
        .collect();
    seconds.iter().map(|s| s - seconds[0]).collect()
}

fn close(what: &str, a: &Value, b: &Value, tolerance: f64) {
    let (a, b) = (a.as_f64().unwrap_or(f64::NAN), b.as_f64().unwrap_or(f64::NAN));
    assert!((a - b).abs() <= tolerance * (1.0 + b.abs()), "{what}: {a} vs {b}");
}

#[tokio::test]
async fn bags_with_nan_or_missing_fixes_have_exactly_the_gap_written_and_one_outage() {
    let app = spawn_app().await;
    let topics = "odometry_topic=/odom&reference_topic=/gps/fix";
    // The bags' GPS fails from 3 s to 9 s after the first stamp (scripts/make-test-bags.py).
    let offsets = frame_offsets();
    let written: Vec<usize> = (0..offsets.len()).filter(|&i| (3.0..=9.0).contains(&offsets[i])).collect();
    let (first, last) = (written[0], *written.last().unwrap());
    let mut reports = Vec::new();
    for bag in ["kitti-0001-nan-fix.mcap", "kitti-0001-missing-fix.mcap"] {
        let res = post_bag(&app, "/v1/outages", bag, topics).await;
        assert_eq!(res.status(), 200, "{bag}: {}", res.text().await.unwrap());
        let report: Value = res.json().await.unwrap();
        let reference = &report["references"][0];
        assert_eq!(reference["no_fix_points"], written.len(), "{bag}: {reference}");
        let gaps = reference["gaps_s"].as_array().unwrap();
        assert_eq!(gaps.len(), 1, "{bag}: {reference}");
        close("gap start", &gaps[0][0], &json!(offsets[first]), 1e-9);
        close("gap end", &gaps[0][1], &json!(offsets[last]), 1e-9);
        let outages = report["outages"].as_array().unwrap();
        assert_eq!(outages.len(), 1, "{bag}: {report}");
        let o = &outages[0];
        assert_eq!((o["start_step"].as_u64(), o["end_step"].as_u64()), (Some(first as u64 - 1), Some(last as u64 + 1)));
        assert_eq!(o["synthetic"], false);
        assert!(o.get("unscored").is_none(), "{o}");
        for model in ["exact", "paper", "linearized"] {
            let score = &o["models"][model];
            assert!(score["nees"].as_f64().unwrap() >= 0.0, "{model}: {score}");
            assert!(score["inside"].is_boolean() && score["moments"]["var_x"].as_f64().unwrap() > 0.0);
        }
        let summary = &report["summary"];
        assert_eq!((summary["outages"].as_u64(), summary["scored"].as_u64()), (Some(1), Some(1)), "{summary}");
        let exact = &summary["models"]["exact"];
        let ci = [exact["coverage_ci95"][0].as_f64().unwrap(), exact["coverage_ci95"][1].as_f64().unwrap()];
        // One outage (Clopper–Pearson): inside gives [0.025, 1], outside [0, 0.975].
        if o["models"]["exact"]["inside"] == true {
            assert!((ci[0] - 0.025).abs() < 1e-9 && ci[1] == 1.0, "{ci:?}");
        } else {
            assert!(ci[0] == 0.0 && (ci[1] - 0.975).abs() < 1e-9, "{ci:?}");
        }
        reports.push(report);
    }
    // Both bags: the same outage, the same numbers.
    assert_eq!(reports[0]["outages"], reports[1]["outages"]);

    // The same drive as KITTI frames without a fix over the same span: the same outage.
    let mut kitti = kitti_trajectory(DRIVE);
    let data: Vec<String> = kitti["data"]
        .as_str()
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, line)| {
            let mut fields: Vec<&str> = line.split_whitespace().collect();
            if written.contains(&i) {
                fields[27] = "0"; // posmode: no solution
            }
            fields.join(" ")
        })
        .collect();
    kitti["data"] = json!(data.join("\n"));
    let res = app.post_json("/v1/outages", &json!({"trajectories": [kitti]})).await;
    assert_eq!(res.status(), 200);
    let from_kitti: Value = res.json().await.unwrap();
    let (a, b) = (&reports[0]["outages"][0], &from_kitti["outages"][0]);
    assert_eq!((&a["start_step"], &a["end_step"]), (&b["start_step"], &b["end_step"]));
    for field in ["duration_s", "distance_m", "error_m"] {
        close(field, &a[field], &b[field], 1e-9);
    }
    close("exact nees", &a["models"]["exact"]["nees"], &b["models"]["exact"]["nees"], 1e-6);

    // An evaluation of the NaN bag is answered (not refused), scores no window across the
    // gap, and lists it.
    let res =
        post_bag(&app, "/v1/evaluations", "kitti-0001-nan-fix.mcap", &format!("{topics}&window_lengths_s=2")).await;
    assert_eq!(res.status(), 200);
    let evaluation: Value = res.json().await.unwrap();
    assert_eq!(evaluation["references"][0]["no_fix_points"], written.len());
    assert!(evaluation["skipped"][0]["reasons"]["no_fix"].as_u64().unwrap() >= 1, "{evaluation}");
    app.stop().await;
}

#[tokio::test]
async fn synthetic_outages_are_marked_and_bad_options_are_422_naming_the_field() {
    let app = spawn_app().await;
    let drive = kitti_trajectory(DRIVE);
    let body = json!({"trajectories": [drive.clone()], "mask": [{"start_s": 1.0, "duration_s": 3.0}, {"start_s": 5.0, "duration_s": 4.0}], "models": ["exact"]});
    let res = app.post_json("/v1/outages", &body).await;
    assert_eq!(res.status(), 200);
    let report: Value = res.json().await.unwrap();
    let outages = report["outages"].as_array().unwrap();
    assert_eq!(outages.len(), 2, "{report}");
    assert!(outages.iter().all(|o| o["synthetic"] == true && o["models"]["exact"]["nees"].is_number()));
    assert_eq!(report["summary"]["synthetic"], 2);
    assert_eq!(report["references"][0]["no_fix_points"], 0, "the drive's own fixes are all there");
    assert_eq!(report["settings"]["mask"], body["mask"]);

    let every = app
        .post_json("/v1/outages", &json!({"trajectories": [drive.clone()], "every_s": 3.0, "duration_s": 2.0}))
        .await;
    assert_eq!(every.status(), 200);
    let every: Value = every.json().await.unwrap();
    assert_eq!(every["summary"]["synthetic"], every["summary"]["outages"]);
    assert!(every["summary"]["outages"].as_u64().unwrap() >= 3, "{}", every["summary"]);

    let cases = [
        (json!({"trajectories": [drive.clone()], "min_s": -1.0}), "/min_s"),
        (json!({"trajectories": [drive.clone()], "mask": [{"start_s": 8.0, "duration_s": 30.0}]}), "/mask/0"),
        (json!({"trajectories": [drive.clone()], "mask": [{"start_s": -1.0, "duration_s": 1.0}]}), "/mask/0/start_s"),
        (json!({"trajectories": [drive.clone()], "every_s": 3.0}), "/duration_s"),
        (json!({"trajectories": [drive.clone()], "every_s": 3.0, "duration_s": 1.0, "mask": []}), "/every_s"),
        (json!({"trajectories": [drive.clone()], "confidence": 1.5}), "/confidence"),
        (json!({"trajectories": [drive.clone()], "models": ["exact", "exact"]}), "/models/1"),
        (json!({"trajectories": [{"v": [1.0], "theta": [0.0]}]}), "/trajectories/0"),
    ];
    for (body, pointer) in cases {
        let res = app.post_json("/v1/outages", &body).await;
        assert_eq!(res.status(), 422, "{pointer}");
        assert_eq!(res.headers()["content-type"], "application/problem+json");
        let problem: Value = res.json().await.unwrap();
        assert_eq!(problem["errors"][0]["pointer"], pointer, "{problem}");
    }
    app.stop().await;
}
