//! `POST /v1/calibrations` and `POST /v1/evaluations` through the real server.

use serde_json::{json, Value};

use crate::helpers::{kitti_trajectory, spawn_app};

#[tokio::test]
async fn calibrate_then_evaluate_then_predict_on_a_shipped_drive() {
    let app = spawn_app().await;
    let drive = kitti_trajectory("2011_09_30_drive_0033_sync");
    let body = json!({"trajectories": [drive.clone()], "window_lengths_s": [10.0, 30.0]});
    let response = app.post_json("/v1/calibrations", &body).await;
    assert_eq!(response.status(), 200);
    let calibration: Value = response.json().await.unwrap();
    assert!(calibration["windows"].as_u64().unwrap() >= 5, "{calibration}");
    assert!(calibration["log_likelihood"].as_f64().unwrap().is_finite());
    for (name, e) in calibration["estimates"].as_object().unwrap() {
        let (v, lo, hi) =
            (e["value"].as_f64().unwrap(), e["ci95"][0].as_f64().unwrap(), e["ci95"][1].as_f64().unwrap());
        assert!(lo <= v && v <= hi && v > 0.0, "{name}: {e}");
    }
    let noise = calibration["noise"].clone();

    // The fitted noise, verbatim, in an evaluation and a prediction.
    let report: Value = app
        .post_json(
            "/v1/evaluations",
            &json!({"trajectories": [drive], "noise": noise, "window_lengths_s": [10.0, 30.0]}),
        )
        .await
        .json()
        .await
        .unwrap();
    let exact = &report["models"]["exact"];
    assert_eq!(exact.as_array().unwrap().len(), 2);
    assert_eq!(exact[0]["coverage"][1]["level"], 0.95);
    let count = exact[0]["count"].as_u64().unwrap();
    let inside = exact[0]["coverage"][1]["inside"].as_u64().unwrap();
    assert!(count > 0 && inside <= count);
    assert!(report["models"]["paper"].is_array() && report["models"]["linearized"].is_array());
    let prediction = app
        .post_json("/v1/predictions", &json!({"trajectory": {"v": [1.0, 1.0], "theta": [0.0, 0.0]}, "noise": noise}))
        .await;
    assert_eq!(prediction.status(), 200);

    // Both answers echo what they were computed with, every default filled in.
    let c = &calibration["settings"];
    assert_eq!(c["fit"], json!(["sigma_v", "sigma_theta", "sigma_beta"]), "{c}");
    assert_eq!(
        (c["estimate_corrections"].as_bool(), c["window_lengths_s"].clone()),
        (Some(false), json!([10.0, 30.0]))
    );
    // The reference filter is off by default: every window with a fix at both ends is fitted.
    assert_eq!((c["max_reference_sd_m"].clone(), c["min_distance_m"].as_f64()), (Value::Null, Some(1.0)), "{c}");
    assert_eq!(c["sources"], json!([{"format": "kitti_oxts", "dropped_records": 0, "merged_records": 0}]), "{c}");
    assert!(c.get("models").is_none(), "a calibration judges no models: {c}");
    let e = &report["settings"];
    assert_eq!(e["models"], json!(["exact", "paper", "linearized"]), "{e}");
    assert_eq!(e["noise"], noise, "the evaluation's noise is the calibration's");
    assert_eq!((e["reference_sd_m"].as_f64(), e["stride_s"].clone()), (Some(0.0), Value::Null), "{e}");
    assert!(e.get("fit").is_none(), "{e}");
    app.stop().await;
}

/// Issue 23: a drive whose GPS reports a poor accuracy everywhere (`pos_accuracy` 2.5 m) is
/// scored by default, its accuracy in the covariance; the reference filter, asked for, removes
/// every window and the report says how many and from how many drives. The answer carries the
/// statistics that cannot flatter: drive counts, effective counts, drive-cluster intervals and
/// the KS test, at the requested levels.
#[tokio::test]
async fn evaluations_score_every_window_and_carry_the_robust_statistics() {
    let app = spawn_app().await;
    let mut drive = kitti_trajectory("2011_09_30_drive_0033_sync");
    // pos_accuracy is the 24th of the 30 OXTS columns.
    let poor: Vec<String> = drive["data"]
        .as_str()
        .unwrap()
        .lines()
        .map(|line| {
            let mut columns: Vec<&str> = line.split_whitespace().collect();
            columns[23] = "2.5";
            columns.join(" ")
        })
        .collect();
    drive["data"] = json!(poor.join("\n"));
    let body = json!({"trajectories": [drive], "models": ["exact"], "window_lengths_s": [10.0, 30.0],
        "windows": {"stride_s": 5.0}, "levels": [0.5, 0.68, 0.95]});
    let response = app.post_json("/v1/evaluations", &body).await;
    assert_eq!(response.status(), 200);
    let report: Value = response.json().await.unwrap();
    assert_eq!(report["settings"]["max_reference_sd_m"], Value::Null, "{}", report["settings"]);
    assert_eq!(report["settings"]["levels"], json!([0.5, 0.68, 0.95]));
    let ten = &report["models"]["exact"][0];
    let count = ten["count"].as_u64().unwrap();
    // The filter is checked before the distance: a standing window it removes counts as its.
    let standing = report["skipped"][0]["reasons"]["standing_still"].as_u64().unwrap_or(0);
    assert!(count >= 5, "the poor-reference windows are scored: {ten}");
    assert_eq!(ten["drives"], 1);
    assert!((ten["effective_drives"].as_f64().unwrap() - 1.0).abs() < 1e-12, "{ten}");
    // 10 s windows every 5 s overlap by half: about half as many effective windows.
    let effective = ten["effective_windows"].as_f64().unwrap();
    assert!(effective < 0.6 * count as f64 && effective > 0.4 * count as f64, "{ten}");
    let levels: Vec<f64> = ten["coverage"].as_array().unwrap().iter().map(|c| c["level"].as_f64().unwrap()).collect();
    assert_eq!(levels, [0.5, 0.68, 0.95]);
    for c in ten["coverage"].as_array().unwrap() {
        let ci = (c["cluster_ci95"][0].as_f64().unwrap(), c["cluster_ci95"][1].as_f64().unwrap());
        // One drive: every resample is that drive, so the interval is its fraction.
        assert!((ci.0 - c["fraction"].as_f64().unwrap()).abs() < 1e-12 && ci.0 == ci.1, "{c}");
    }
    let p = ten["ks_p"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&p) && ten["ks_statistic"].as_f64().unwrap() > 0.0, "{ten}");
    assert!(ten["mean_nees_cluster_ci95"][0].as_f64().unwrap() <= ten["mean_nees"].as_f64().unwrap() + 1e-12);
    // The same windows with the filter on: all removed, and counted with their drive.
    let mut filtered = body.clone();
    filtered["windows"]["max_reference_sd_m"] = json!(0.1);
    let report: Value = app.post_json("/v1/evaluations", &filtered).await.json().await.unwrap();
    assert_eq!(report["models"]["exact"][0]["count"], 0, "{report}");
    let skipped = &report["skipped"][0];
    assert_eq!(skipped["reasons"]["reference_accuracy"].as_u64(), Some(count + standing), "{skipped}");
    assert_eq!(skipped["drives"]["reference_accuracy"], 1, "{skipped}");
    app.stop().await;
}

#[tokio::test]
async fn bad_honesty_requests_are_422_naming_the_field() {
    let app = spawn_app().await;
    let drive = kitti_trajectory("2011_09_26_drive_0001_sync");
    let no_reference = json!({"v": [1.0, 1.0], "theta": [0.0, 0.0]});
    let cases = [
        ("/v1/calibrations", json!({"trajectories": []}), "/trajectories"),
        ("/v1/calibrations", json!({"trajectories": [no_reference.clone()]}), "/trajectories/0"),
        ("/v1/calibrations", json!({"trajectories": [drive.clone()], "fit": ["sigma_x"]}), "/fit/0"),
        (
            "/v1/calibrations",
            json!({"trajectories": [drive.clone()], "window_lengths_s": [0.0]}),
            "/window_lengths_s/0",
        ),
        ("/v1/evaluations", json!({"trajectories": [drive.clone()], "noise": {"sigma_v": -1.0}}), "/noise/sigma_v"),
        (
            "/v1/evaluations",
            json!({"trajectories": [drive.clone()], "windows": {"stride_s": -2.0}}),
            "/windows/stride_s",
        ),
        ("/v1/evaluations", json!({"trajectories": [no_reference]}), "/trajectories/0"),
        ("/v1/evaluations", json!({"trajectories": [drive.clone()], "levels": [0.5, 1.5]}), "/levels/1"),
        ("/v1/evaluations", json!({"trajectories": [drive.clone()], "levels": []}), "/levels"),
        (
            "/v1/evaluations",
            json!({"trajectories": [drive.clone()], "windows": {"max_reference_sd_m": -0.1}}),
            "/windows/max_reference_sd_m",
        ),
    ];
    for (path, body, pointer) in cases {
        let response = app.post_json(path, &body).await;
        assert_eq!(response.status(), 422, "{path} {body}");
        assert_eq!(response.headers()["content-type"], "application/problem+json");
        let problem: Value = response.json().await.unwrap();
        assert_eq!(problem["errors"][0]["pointer"], pointer, "{path} {body}: {problem}");
    }
    // A drive too short for the windows: no window is kept, and the answer says so.
    let response =
        app.post_json("/v1/calibrations", &json!({"trajectories": [drive], "window_lengths_s": [60.0]})).await;
    assert_eq!(response.status(), 422);
    app.stop().await;
}

/// `estimate_corrections`: the drive's speed scale and yaw-rate bias come back by drive, small
/// for an OXTS drive (its yaw increments and speeds come from the same INS as its reference),
/// and they go into that trajectory's `noise` for a prediction as they are.
#[tokio::test]
async fn calibration_reports_per_drive_corrections_on_request() {
    let app = spawn_app().await;
    let drive = kitti_trajectory("2011_09_30_drive_0033_sync");
    let body = json!({"trajectories": [drive.clone()], "window_lengths_s": [10.0, 30.0]});
    let plain: Value = app.post_json("/v1/calibrations", &body).await.json().await.unwrap();
    assert_eq!(plain["corrections"], json!({}), "not asked for: {plain}");
    let mut asked = body.clone();
    asked["estimate_corrections"] = json!(true);
    let response = app.post_json("/v1/calibrations", &asked).await;
    assert_eq!(response.status(), 200);
    let fit: Value = response.json().await.unwrap();
    let corrections = fit["corrections"].as_object().unwrap();
    assert_eq!(corrections.len(), 1, "{fit}");
    let c = corrections.values().next().unwrap();
    let (scale, bias) = (c["speed_scale"].as_f64().unwrap(), c["yaw_rate_bias"].as_f64().unwrap());
    assert!(scale.abs() < 0.05 && bias.abs() < 0.01, "{c}");
    let mut noise = fit["noise"].clone();
    noise["speed_scale"] = json!(scale);
    noise["yaw_rate_bias"] = json!(bias);
    let prediction = app.post_json("/v1/predictions", &json!({"trajectory": drive, "noise": noise})).await;
    assert_eq!(prediction.status(), 200, "{}", prediction.text().await.unwrap());
    let mut bad = body;
    bad["estimate_corrections"] = json!("yes");
    let response = app.post_json("/v1/calibrations", &bad).await;
    assert_eq!(response.status(), 422);
    let problem: Value = response.json().await.unwrap();
    assert_eq!(problem["errors"][0]["pointer"], "/estimate_corrections", "{problem}");
    app.stop().await;
}

/// A result computed correctly that means nothing says so (issue 27, finding 6): a pose file
/// is ground truth only (its steps are its reference's increments), and the paper's 10 Hz
/// per-step σ_v is larger than a 100 Hz file's steps. A GPS drive has no warnings.
#[tokio::test]
async fn meaningless_calibrations_and_evaluations_carry_warnings() {
    let app = spawn_app().await;
    let tum = std::fs::read_to_string(crate::helpers::test_data("kitti-poses-00-head.txt")).unwrap();
    let poses = json!({"format": "kitti_poses", "data": tum});
    let windows = json!({"rate_hz": 10.0, "min_distance_m": 0.0});
    let calibration: Value = app
        .post_json("/v1/calibrations", &json!({"trajectories": [poses], "window_lengths_s": [2.0], "windows": windows}))
        .await
        .json()
        .await
        .unwrap();
    let warnings = calibration["warnings"].as_array().unwrap_or_else(|| panic!("{calibration}"));
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(warnings[0].as_str().unwrap().starts_with("trajectory 0: its steps are its reference's own increments"));

    let tum = std::fs::read_to_string(crate::helpers::test_data("tum-freiburg1_xyz-groundtruth-head.txt")).unwrap();
    let body = json!({"trajectories": [{"format": "tum", "data": tum}], "window_lengths_s": [1.0],
                      "windows": {"min_distance_m": 0.0}, "noise": {"sigma_v": 0.01}});
    let evaluation: Value = app.post_json("/v1/evaluations", &body).await.json().await.unwrap();
    let warnings: Vec<&str> = evaluation["warnings"]
        .as_array()
        .unwrap_or_else(|| panic!("{evaluation}"))
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(warnings.len(), 2, "{warnings:?}");
    assert!(warnings[1].starts_with("sigma_v is 0.01 m per step, more than the median step of"), "{warnings:?}");

    let drive = kitti_trajectory("2011_09_26_drive_0001_sync");
    let evaluation: Value = app
        .post_json("/v1/evaluations", &json!({"trajectories": [drive], "window_lengths_s": [2.0]}))
        .await
        .json()
        .await
        .unwrap();
    assert!(evaluation["models"].is_object() && evaluation.get("warnings").is_none(), "{evaluation}");
    app.stop().await;
}
