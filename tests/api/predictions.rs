//! `POST /v1/predictions` against the real server.

use serde_json::{json, Value};

use crate::helpers::spawn_app;

fn curvy_path(n: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let v = (0..n).map(|i| 1.0 + 0.3 * (i as f64 * 0.05).sin()).collect();
    let theta = (0..n).map(|i| 0.02 * (i as f64 * 0.013).cos()).collect();
    let beta = (0..n).map(|i| 0.01 * (i as f64 * 0.1).sin()).collect();
    (v, theta, beta)
}

#[tokio::test]
async fn columnar_prediction_matches_the_library() {
    let app = spawn_app().await;
    let (v, theta, beta) = curvy_path(500);
    let body = json!({
        "trajectory": {"v": v, "theta": theta, "beta": beta},
        "models": ["exact", "paper", "linearized"],
        "noise": {"sigma_v": 0.02, "sigma_theta": 0.001, "sigma_beta": 0.004, "distribution": "laplace"},
        "initial_heading": 0.3,
        "every": 7
    });
    let res = app.post_json("/v1/predictions", &body).await;
    assert_eq!(res.status(), 200);
    assert_eq!(res.headers()["content-type"], "application/json");
    let got: Value = res.json().await.unwrap();

    // The same computation through the library, serialised the same way.
    let request: driftcast::wire::PredictionRequest = serde_json::from_value(body).unwrap();
    let (t, o) = request.into_parts(usize::MAX).unwrap();
    let want = serde_json::to_value(driftcast::predict::predict(&t, &o)).unwrap();
    for key in ["steps", "step", "nominal", "reference"] {
        assert_eq!(got[key], want[key], "{key}");
    }
    for model in ["exact", "paper", "linearized"] {
        for field in ["mean_x", "mean_y", "var_x", "var_y", "cov_xy", "ellipse"].into_iter().chain(HEADING) {
            assert_eq!(got["models"][model][field], want["models"][model][field], "{model}.{field}");
        }
    }
    // The heading terms (docs/math.md §2.5): a column per reported step for the exact and
    // linearized models, null for the paper's, which has none.
    let reported = got["step"].as_array().unwrap().len();
    for field in HEADING {
        assert!(got["models"]["paper"][field].is_null(), "paper.{field}: {}", got["models"]["paper"][field]);
        for model in ["exact", "linearized"] {
            let column = got["models"][model][field].as_array().unwrap_or_else(|| panic!("{model}.{field}"));
            assert_eq!(column.len(), reported, "{model}.{field}");
            assert!(column.iter().all(Value::is_f64), "{model}.{field}");
        }
    }
    let last =
        |model: &str, field: &str| got["models"][model][field].as_array().unwrap().last().unwrap().as_f64().unwrap();
    // Var ψ after 500 steps of σθ = 0.001 rad: 500·10⁻⁶ rad², exactly the sum for both models.
    for model in ["exact", "linearized"] {
        assert!((last(model, "var_heading") - 5e-4).abs() <= 1e-15, "{model}: {}", last(model, "var_heading"));
    }
    assert!(last("exact", "cov_x_heading").abs() + last("exact", "cov_y_heading").abs() > 0.0);

    assert_eq!(got["steps"], 500);
    let steps: Vec<u64> = serde_json::from_value(got["step"].clone()).unwrap();
    assert_eq!(steps.first(), Some(&7));
    assert_eq!(steps.last(), Some(&500), "the last step is always reported");
    assert_eq!(steps.len(), 500 / 7 + 1);
    assert!(got["models"]["paper"]["cov_xy"].is_null());
    assert_eq!(got["models"]["exact"]["cov_xy"].as_array().unwrap().len(), steps.len());
    assert!(got["reference"].is_null());
    app.stop().await;
}

/// The four heading fields of every model's moments.
const HEADING: [&str; 4] = ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"];

#[tokio::test]
async fn rows_and_columns_give_the_same_answer() {
    let app = spawn_app().await;
    let (v, theta, beta) = curvy_path(50);
    let rows: Vec<Value> = (0..50).map(|i| json!({"v": v[i], "theta": theta[i], "beta": beta[i]})).collect();
    let a: Value = app
        .post_json("/v1/predictions", &json!({"trajectory": {"v": v, "theta": theta, "beta": beta}}))
        .await
        .json()
        .await
        .unwrap();
    let b: Value =
        app.post_json("/v1/predictions", &json!({"trajectory": {"steps": rows}})).await.json().await.unwrap();
    assert_eq!(a, b);
    assert_eq!(a["models"].as_object().unwrap().keys().collect::<Vec<_>>(), vec!["exact"], "exact is the default");
    app.stop().await;
}

#[tokio::test]
async fn straight_line_variance_is_n_sigma_v_squared() {
    let app = spawn_app().await;
    let n = 1000;
    let body = json!({
        "trajectory": {"v": vec![0.5; n], "theta": vec![0.0; n]},
        "noise": {"sigma_v": 0.1, "sigma_theta": 0.0, "sigma_beta": 0.0},
        "every": 100
    });
    let got: Value = app.post_json("/v1/predictions", &body).await.json().await.unwrap();
    let exact = &got["models"]["exact"];
    for (j, step) in got["step"].as_array().unwrap().iter().enumerate() {
        let k = step.as_f64().unwrap();
        let var_x = exact["var_x"][j].as_f64().unwrap();
        assert!((var_x - k * 0.01).abs() <= 1e-12 * k, "step {k}: {var_x}");
        assert_eq!(exact["var_y"][j].as_f64().unwrap(), 0.0);
        assert_eq!(exact["mean_x"][j].as_f64().unwrap(), 0.0);
    }
    app.stop().await;
}

#[tokio::test]
async fn per_step_sigmas_override_the_noise() {
    let app = spawn_app().await;
    let body = json!({
        "trajectory": {"v": [1.0, 1.0, 1.0], "theta": [0.0, 0.0, 0.0], "sigma_v": [0.1, 0.0, 0.2]},
        "noise": {"sigma_v": 5.0, "sigma_theta": 0.0, "sigma_beta": 0.0}
    });
    let got: Value = app.post_json("/v1/predictions", &body).await.json().await.unwrap();
    let var_x = got["models"]["exact"]["var_x"].as_array().unwrap();
    let expected = [0.01, 0.01, 0.05];
    for (g, e) in var_x.iter().zip(expected) {
        assert!((g.as_f64().unwrap() - e).abs() < 1e-15);
    }
    app.stop().await;
}

#[tokio::test]
async fn probes_answer() {
    let app = spawn_app().await;
    let res = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    let res = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    let res = app.client.get(app.url("/openapi.json")).send().await.unwrap();
    let doc: Value = res.json().await.unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    assert!(doc["paths"]["/v1/predictions"]["post"].is_object());
    app.stop().await;
}

/// The noise terms of docs/math.md §7 over HTTP: time from `rate_hz` gives the densities and the
/// bias their effect, the answer equals the library's, and the paper's model says what it ignores.
#[tokio::test]
async fn timed_trajectory_with_systematic_noise() {
    let app = spawn_app().await;
    let (v, theta, beta) = curvy_path(300);
    let noise = json!({
        "sigma_v": 0.01, "sigma_theta": 0.0005, "sigma_beta": 0.005,
        "speed_noise_density": 0.02, "yaw_rate_noise_density": 0.001, "sigma_v_per_m": 0.002,
        "speed_scale_sd": 0.01, "yaw_rate_bias_sd": 0.002, "speed_scale": 0.01, "yaw_rate_bias": 0.0005
    });
    let body = json!({
        "trajectory": {"v": v, "theta": theta, "beta": beta, "rate_hz": 10.0},
        "models": ["exact", "paper", "linearized"],
        "noise": noise,
        "every": 50
    });
    let res = app.post_json("/v1/predictions", &body).await;
    assert_eq!(res.status(), 200);
    let got: Value = res.json().await.unwrap();
    let request: driftcast::wire::PredictionRequest = serde_json::from_value(body.clone()).unwrap();
    let (t, o) = request.into_parts(usize::MAX).unwrap();
    let want = serde_json::to_value(driftcast::predict::predict(&t, &o)).unwrap();
    assert_eq!(got["models"], want["models"]);
    assert!(got["notes"][0].as_str().unwrap().starts_with("paper: ignores"), "{}", got["notes"]);

    // Without the systematic terms the exact variance is smaller at the end.
    let mut white = body.clone();
    white["noise"]["speed_scale_sd"] = json!(0.0);
    white["noise"]["yaw_rate_bias_sd"] = json!(0.0);
    let w: Value = app.post_json("/v1/predictions", &white).await.json().await.unwrap();
    let last = |v: &Value| v["models"]["exact"]["var_x"].as_array().unwrap().last().unwrap().as_f64().unwrap();
    assert!(last(&got) > last(&w), "{} vs {}", last(&got), last(&w));
    assert!(w.get("notes").is_none());
    app.stop().await;
}

#[tokio::test]
async fn read_options_are_applied_and_echoed_in_the_settings() {
    let app = spawn_app().await;
    // Lines 10843–10882 of TUM fr2_desk's ground truth: one time repeated (tests/data/README.md).
    let data =
        std::fs::read_to_string(crate::helpers::test_data("tum-fr2_desk-groundtruth-repeated-time.txt")).unwrap();
    let res = app.post_json("/v1/predictions", &json!({"trajectory": {"format": "tum", "data": data}})).await;
    assert_eq!(res.status(), 422);
    let problem: Value = res.json().await.unwrap();
    assert_eq!(problem["errors"][0]["pointer"], "/trajectory/data", "{problem}");
    assert!(problem["detail"].as_str().unwrap().contains("on_bad_time"), "{problem}");

    // Dropped, with the format detected from the content and the plane chosen and named: this
    // 0.13 s slice spreads least along x (0.010 m, against 0.029 in y and 0.016 in z).
    let body = json!({"trajectory": {"data": data}, "on_bad_time": "drop", "models": ["exact", "paper"], "every": 5});
    let res = app.post_json("/v1/predictions", &body).await;
    assert_eq!(res.status(), 200);
    let got: Value = res.json().await.unwrap();
    let settings = &got["settings"];
    assert_eq!(settings["source"], json!({"format": "tum", "plane": "yz", "dropped_records": 1, "merged_records": 0}));
    assert_eq!(settings["models"], json!(["exact", "paper"]));
    assert_eq!(settings["every"], 5);
    assert_eq!(settings["noise"]["sigma_v"], 0.01, "the default noise, resolved");
    assert_eq!(got["steps"], 38);

    // A named plane is used as given; merging counts what it merged.
    let body = json!({"trajectory": {"format": "tum", "data": data}, "on_bad_time": "merge", "plane": "xy"});
    let got: Value = app.post_json("/v1/predictions", &body).await.json().await.unwrap();
    assert_eq!(got["settings"]["source"]["plane"], "xy", "{got}");
    assert_eq!(got["settings"]["source"]["merged_records"], 1);
    assert_eq!(got["steps"], 38);

    // Columnar input has no format or plane to echo.
    let got: Value = app
        .post_json("/v1/predictions", &json!({"trajectory": {"v": [1, 1], "theta": [0, 0]}}))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(got["settings"]["source"], json!({"dropped_records": 0, "merged_records": 0}));
    app.stop().await;
}

/// `Accept: text/csv` answers the CSV `driftcast predict` writes for the same request, byte for
/// byte, with the settings in a header; JSON stays the default; an `Accept` allowing neither is
/// a 406 problem.
#[tokio::test]
async fn accept_text_csv_answers_the_clis_csv_with_units_and_settings() {
    let app = spawn_app().await;
    let file =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/requests/kitti-2011_09_26_drive_0001.json");
    let body: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    let post = |accept: Option<&str>| {
        let mut request = app.client.post(app.url("/v1/predictions")).json(&body);
        if let Some(accept) = accept {
            request = request.header("accept", accept);
        }
        request.send()
    };

    let res = post(Some("text/csv")).await.unwrap();
    assert_eq!(res.status(), 200);
    assert_eq!(res.headers()["content-type"], "text/csv; charset=utf-8; header=present");
    assert_eq!(res.headers()["vary"], "accept");
    let settings: Value = serde_json::from_str(res.headers()["driftcast-settings"].to_str().unwrap()).unwrap();
    let csv = res.text().await.unwrap();

    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_driftcast"))
        .args(["predict", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(cli.status.success(), "{}", String::from_utf8_lossy(&cli.stderr));
    assert_eq!(String::from_utf8(cli.stdout).unwrap(), csv, "the server's CSV is the CLI's");

    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert_eq!(header[..8], ["step", "t_s", "distance_m", "x_m", "y_m", "heading_rad", "ref_x_m", "ref_y_m"]);
    for model in ["exact", "paper", "linearized"] {
        for col in [
            "mean_x_m",
            "var_y_m2",
            "cov_xy_m2",
            "mean_heading_rad",
            "var_heading_rad2",
            "cov_x_heading_m_rad",
            "cov_y_heading_m_rad",
            "ellipse95_semi_major_m",
            "ellipse95_orientation_rad",
        ] {
            assert!(header.contains(&format!("{model}_{col}").as_str()), "{model}_{col} in {header:?}");
        }
    }

    // The JSON default carries the same numbers and settings, and the new time and distance.
    for accept in [None, Some("*/*"), Some("application/json, text/csv;q=0.5")] {
        let res = post(accept).await.unwrap();
        assert_eq!(res.status(), 200);
        assert_eq!(res.headers()["content-type"], "application/json", "{accept:?}");
        let json: Value = res.json().await.unwrap();
        assert_eq!(json["settings"], settings);
        assert_eq!(json["settings"]["source"]["format"], "kitti_oxts");
        let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), json["step"].as_array().unwrap().len());
        let last = rows.last().unwrap();
        let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
        for (name, pointer) in [
            ("t_s", "/t"),
            ("distance_m", "/distance"),
            ("x_m", "/nominal/x"),
            ("exact_var_x_m2", "/models/exact/var_x"),
            ("exact_cov_x_heading_m_rad", "/models/exact/cov_x_heading"),
            ("linearized_var_heading_rad2", "/models/linearized/var_heading"),
            ("linearized_ellipse95_semi_minor_m", "/models/linearized/ellipse/semi_minor"),
        ] {
            let values = json.pointer(pointer).unwrap().as_array().unwrap();
            let from_json = values.last().unwrap().as_f64().unwrap();
            assert_eq!(last[column(name)].parse::<f64>().unwrap(), from_json, "{name}");
        }
    }

    for accept in ["image/png", "text/csv;q=0, application/json;q=0"] {
        let res = post(Some(accept)).await.unwrap();
        assert_eq!(res.status(), 406, "{accept}");
        assert_eq!(res.headers()["content-type"], "application/problem+json");
        let problem: Value = res.json().await.unwrap();
        assert!(problem["detail"].as_str().unwrap().contains("text/csv"), "{problem}");
    }
    app.stop().await;
}

/// A large prediction is written in parts and streamed (no `Content-Length`: the whole body is
/// never held), and its bytes are still the library's, in JSON and CSV, plain and gzipped; a
/// small one is sent whole as before.
#[tokio::test]
async fn a_large_prediction_is_streamed_byte_for_byte_as_the_library_writes_it() {
    let app = spawn_app().await;
    let n = 30_000;
    let (v, theta, beta) = curvy_path(n);
    let t: Vec<f64> = (0..=n).map(|i| 0.1 * i as f64).collect();
    let body = json!({
        "trajectory": {"v": v, "theta": theta, "beta": beta, "t": t},
        "models": ["linearized", "exact", "paper"],
        "noise": {"speed_scale_sd": 0.01},
        "every": 3
    });
    let request: driftcast::wire::PredictionRequest = serde_json::from_value(body.clone()).unwrap();
    let (trajectory, options) = request.into_parts(usize::MAX).unwrap();
    let whole = driftcast::predict::predict(&trajectory, &options);
    let want_json = serde_json::to_vec(&whole).unwrap();
    let mut want_csv = Vec::new();
    driftcast::predict::write_csv(&whole, &mut want_csv).unwrap();
    for (accept, want) in [("application/json", &want_json), ("text/csv", &want_csv)] {
        for gzip in [false, true] {
            let mut request = app.client.post(app.url("/v1/predictions")).header("accept", accept).json(&body);
            if gzip {
                request = request.header("accept-encoding", "gzip");
            }
            let res = request.send().await.unwrap();
            assert_eq!(res.status(), 200);
            assert!(res.headers().get("content-length").is_none(), "{accept}, gzip {gzip}: streamed");
            assert_eq!(res.headers().get("content-encoding").is_some(), gzip, "{accept}");
            let bytes = res.bytes().await.unwrap();
            let got = if gzip {
                let mut out = Vec::new();
                std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&bytes[..]), &mut out).unwrap();
                out
            } else {
                bytes.to_vec()
            };
            assert!(got == *want, "{accept}, gzip {gzip}: {} bytes, the library's {}", got.len(), want.len());
        }
    }
    let small = app.post_json("/v1/predictions", &json!({"trajectory": {"v": [1.0], "theta": [0.0]}})).await;
    assert_eq!(small.status(), 200);
    assert!(small.headers().get("content-length").is_some(), "a small answer is sent whole");
    app.stop().await;
}
