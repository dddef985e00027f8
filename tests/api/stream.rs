//! `GET /v1/stream` against the real server: the protocol, exactness against
//! `POST /v1/predictions` and the library, loss-free resume, limits and close codes.

use std::time::Duration;

use driftcast::model::{
    DeadReckoner, Distribution, InputKind, ModelConfig, ModelKind, MomentModel, Origin, Propagator, Step, StepNoise,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use crate::helpers::{spawn_app, spawn_app_with};
use crate::ws::{Event, WsClient};

fn curvy_path(n: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let v = (0..n).map(|i| 1.0 + 0.3 * (i as f64 * 0.05).sin()).collect();
    let theta = (0..n).map(|i| 0.02 * (i as f64 * 0.013).cos()).collect();
    let beta = (0..n).map(|i| 0.01 * (i as f64 * 0.1).sin()).collect();
    (v, theta, beta)
}

fn step_msg(seq: u64, v: f64, theta: f64, beta: f64) -> Value {
    json!({"type": "step", "seq": seq, "v": v, "theta": theta, "beta": beta})
}

/// Steps `first..=last` (1-based seqs) of the path as one batch.
fn batch(path: &(Vec<f64>, Vec<f64>, Vec<f64>), first: u64, last: u64) -> Value {
    let r = (first - 1) as usize..last as usize;
    json!({"type": "steps", "first_seq": first,
           "v": path.0[r.clone()], "theta": path.1[r.clone()], "beta": path.2[r]})
}

fn close_to(a: &Value, b: &Value, what: &str) {
    let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
    assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{what}: {a} vs {b}");
}

const NOISE: &str = r#"{"sigma_v": 0.02, "sigma_theta": 0.001, "sigma_beta": 0.004, "distribution": "laplace"}"#;

#[tokio::test]
async fn protocol_round_trip() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    let started = c.start("rt-1", json!({})).await;
    assert_eq!(started["vehicle_id"], "rt-1");
    assert_eq!(started["seq"], 0);
    assert_eq!(started["resumed"], false);
    assert!(started["session"].as_str().unwrap().len() > 1);

    c.send(&step_msg(1, 1.0, 0.01, 0.0)).await;
    let m = c.recv().await;
    assert_eq!(m["type"], "moments");
    assert_eq!(m["seq"], 1);
    let exact = &m["models"]["exact"];
    for key in ["mean_x", "mean_y", "var_x", "var_y", "cov_xy"] {
        assert!(exact[key].is_number(), "{key}: {m}");
    }
    // The heading terms (docs/math.md §2.5): one step with the default noise.
    for key in ["mean_heading", "var_heading", "cov_x_heading", "cov_y_heading"] {
        assert!(exact[key].is_number(), "{key}: {m}");
    }
    for key in ["semi_major", "semi_minor", "orientation"] {
        assert!(exact["ellipse"][key].is_number(), "{key}: {m}");
    }
    assert!((m["nominal"]["heading"].as_f64().unwrap() - 0.01).abs() < 1e-15);
    assert!(m.get("forecast_step").is_none(), "no alert, no forecast");

    // A batch replies once, at its end; a duplicate is acknowledged.
    c.send(&json!({"type": "steps", "first_seq": 2, "v": [1.0, 1.0, 1.0], "theta": [0.0, 0.0, 0.0]})).await;
    // report_every 1: a reply per step of the batch.
    for seq in 2..=4 {
        let m = c.recv().await;
        assert_eq!((m["type"].as_str(), m["seq"].as_u64()), (Some("moments"), Some(seq)));
    }
    c.send(&step_msg(3, 1.0, 0.0, 0.0)).await;
    assert_eq!(c.recv().await, json!({"type": "ack", "seq": 4, "duplicate": true}));
    app.stop().await;
}

#[tokio::test]
async fn stream_equals_a_prediction_of_the_same_steps() {
    let app = spawn_app().await;
    let n = 500u64;
    let path = curvy_path(n as usize);
    let noise: Value = serde_json::from_str(NOISE).unwrap();
    let mut c = WsClient::stream(&app).await;
    c.start("eq-1", json!({"noise": noise, "models": ["exact", "paper", "linearized"], "initial_heading": 0.3})).await;
    let mut got = Vec::new();
    for seq in 1..=200 {
        let i = seq as usize - 1;
        c.send(&step_msg(seq, path.0[i], path.1[i], path.2[i])).await;
        got.push(c.recv().await);
    }
    // The rest in uneven batches: report_every 1 gives a reply per step.
    for (first, last) in [(201, 201), (202, 350), (351, 500)] {
        c.send(&batch(&path, first, last)).await;
        for _ in first..=last {
            got.push(c.recv().await);
        }
    }

    let res = app
        .post_json(
            "/v1/predictions",
            &json!({"trajectory": {"v": path.0, "theta": path.1, "beta": path.2},
                    "noise": noise, "models": ["exact", "paper", "linearized"],
                    "input": "measured", "initial_heading": 0.3, "every": 1}),
        )
        .await;
    assert_eq!(res.status(), 200);
    let want: Value = res.json().await.unwrap();
    for m in &got {
        assert_eq!(m["type"], "moments", "{m}");
        let seq = m["seq"].as_u64().unwrap();
        let j = seq as usize - 1;
        for model in ["exact", "paper", "linearized"] {
            let (g, w) = (&m["models"][model], &want["models"][model]);
            for key in ["mean_x", "mean_y", "var_x", "var_y"] {
                close_to(&g[key], &w[key][j], &format!("{model}.{key}@{seq}"));
            }
            if model == "paper" {
                assert!(g["cov_xy"].is_null());
            } else {
                close_to(&g["cov_xy"], &w["cov_xy"][j], &format!("{model}.cov_xy@{seq}"));
            }
            for key in ["semi_major", "semi_minor"] {
                close_to(&g["ellipse"][key], &w["ellipse"][key][j], &format!("{model}.{key}@{seq}"));
            }
        }
        for key in ["x", "y", "heading"] {
            close_to(&m["nominal"][key], &want["nominal"][key][j], &format!("nominal.{key}@{seq}"));
        }
    }
    assert_eq!(got.last().unwrap()["seq"], n);
    app.stop().await;
}

/// The library's exact model started at a fix, fed the steps after it.
fn library_after_fix(
    path: &(Vec<f64>, Vec<f64>, Vec<f64>),
    from: usize,
    to: usize,
    origin: Origin,
) -> (Propagator, DeadReckoner) {
    let config =
        ModelConfig { distribution: Distribution::Laplace, input: InputKind::Measured, origin, ..Default::default() };
    let noise = StepNoise { sigma_v: 0.02, sigma_theta: 0.001, sigma_beta: 0.004 };
    let mut model = Propagator::new(ModelKind::Exact, &config);
    let mut nominal = DeadReckoner::new(0.0, 0.0, origin.heading);
    for i in from..to {
        let step = Step { v: path.0[i], theta: path.1[i], beta: path.2[i], dt: 0.0 };
        model.push(&step, &noise);
        nominal.push(&step);
    }
    (model, nominal)
}

#[tokio::test]
async fn a_fix_restarts_the_error_from_its_covariance_exactly() {
    let app = spawn_app().await;
    let path = curvy_path(300);
    let noise: Value = serde_json::from_str(NOISE).unwrap();
    let mut c = WsClient::stream(&app).await;
    c.start("fix-1", json!({"noise": noise, "report_every": 1000})).await;
    c.send(&batch(&path, 1, 100)).await;
    assert_eq!(c.recv().await["seq"], 100);
    // The fix consumes seq 101: step index 100 of the path is not sent.
    let cov = [[0.04, 0.01], [0.01, 0.09]];
    c.send(&json!({"type": "fix", "seq": 101, "x": 10.0, "y": -3.0, "heading": 0.7,
                   "cov": cov, "heading_sd": 0.01}))
        .await;
    // The session's first fix places the nominal pose: acknowledged, nothing scored.
    let ack = c.recv().await;
    assert_eq!((ack["type"].as_str(), ack["seq"].as_u64()), (Some("fix_ack"), Some(101)));
    assert!(ack["error"].is_null() && ack["models"]["exact"]["score"].is_null(), "{ack}");
    let at_fix = c.recv().await;
    assert_eq!(at_fix["seq"], 101);
    let e = &at_fix["models"]["exact"];
    assert_eq!((e["mean_x"].as_f64(), e["var_x"].as_f64()), (Some(0.0), Some(0.04)));
    assert_eq!((e["var_y"].as_f64(), e["cov_xy"].as_f64()), (Some(0.09), Some(0.01)));
    assert_eq!(at_fix["nominal"], json!({"x": 10.0, "y": -3.0, "heading": 0.7}));

    let mut steps_after = batch(&path, 102, 300);
    c.send(&steps_after).await;
    let end = c.recv().await;
    assert_eq!(end["seq"], 300);
    let origin = Origin { heading: 0.7, heading_sd: 0.01, position_cov: cov };
    let (model, nominal) = library_after_fix(&path, 101, 300, origin);
    let want = model.moments();
    let g = &end["models"]["exact"];
    // To 1e-12 like the other stream-vs-library checks: the two sides run the same code, but the
    // fast sin/cos is inlined into different callers and the last bit has been seen to differ.
    close_to(&g["mean_x"], &json!(want.mean_x), "mean_x");
    close_to(&g["mean_y"], &json!(want.mean_y), "mean_y");
    close_to(&g["var_x"], &json!(want.var_x), "var_x");
    close_to(&g["var_y"], &json!(want.var_y), "var_y");
    close_to(&g["cov_xy"], &json!(want.cov_xy.unwrap()), "cov_xy");
    close_to(&end["nominal"]["x"], &json!(10.0 + nominal.x), "nominal.x");
    close_to(&end["nominal"]["y"], &json!(-3.0 + nominal.y), "nominal.y");

    // A perfect fix (zero covariance and heading sd) is a fresh prediction from its heading.
    c.send(&json!({"type": "fix", "seq": 301, "x": 0.0, "y": 0.0, "heading": -0.4})).await;
    // This fix measures the truth: its ack scores the dead-reckoned error against the moments.
    let ack = c.recv().await;
    assert_eq!(ack["type"], "fix_ack");
    let error = [10.0 + nominal.x, -3.0 + nominal.y];
    close_to(&ack["error"][0], &json!(error[0]), "error x");
    close_to(&ack["error"][1], &json!(error[1]), "error y");
    let nees = driftcast::honesty::evaluate::nees_with_covariance(error, &want, &[[0.0; 2]; 2]);
    let score = &ack["models"]["exact"]["score"];
    close_to(&score["nees"], &json!(nees), "nees");
    assert_eq!(score["inside"], nees <= -2.0 * (-0.95f64).ln_1p());
    assert_eq!(ack["models"]["exact"]["coverage"]["fixes"], 1);
    assert_eq!(c.recv().await["type"], "moments");
    steps_after = batch(&path, 1, 200);
    steps_after["first_seq"] = json!(302);
    c.send(&steps_after).await;
    let end = c.recv().await;
    assert_eq!(end["seq"], 501);
    let res = app
        .post_json(
            "/v1/predictions",
            &json!({"trajectory": {"v": &path.0[..200], "theta": &path.1[..200], "beta": &path.2[..200]},
                    "noise": noise, "input": "measured", "initial_heading": -0.4, "every": 200}),
        )
        .await;
    let want: Value = res.json().await.unwrap();
    for key in ["mean_x", "mean_y", "var_x", "var_y", "cov_xy"] {
        close_to(&end["models"]["exact"][key], &want["models"]["exact"][key][0], key);
    }
    close_to(&end["nominal"]["x"], &want["nominal"]["x"][0], "nominal.x");
    app.stop().await;
}

#[tokio::test]
async fn duplicates_are_skipped_and_gaps_refused() {
    let app = spawn_app().await;
    let path = curvy_path(50);
    let mut c = WsClient::stream(&app).await;
    c.start("dup-1", json!({"report_every": 1000})).await;
    c.send(&batch(&path, 1, 10)).await;
    let first = c.recv().await;
    assert_eq!(first["seq"], 10);

    // A gap applies nothing and names the expected seq.
    c.send(&step_msg(12, 1.0, 0.0, 0.0)).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["code"].as_str()), (Some("error"), Some("seq_gap")));
    assert_eq!(e["expected"], 11);
    assert_eq!(e["field"], "/seq");
    c.send(&batch(&path, 13, 20)).await;
    let e = c.recv().await;
    assert_eq!((e["code"].as_str(), e["field"].as_str()), (Some("seq_gap"), Some("/first_seq")));

    // A wholly duplicate batch is acknowledged; an overlapping one applies only its new tail.
    c.send(&batch(&path, 1, 10)).await;
    assert_eq!(c.recv().await, json!({"type": "ack", "seq": 10, "duplicate": true}));
    c.send(&batch(&path, 5, 20)).await;
    let overlapped = c.recv().await;
    assert_eq!(overlapped["seq"], 20);

    // Same as sending 1..=20 once.
    let mut fresh = WsClient::stream(&app).await;
    fresh.start("dup-2", json!({"report_every": 1000})).await;
    fresh.send(&batch(&path, 1, 20)).await;
    let once = fresh.recv().await;
    assert_eq!(once["models"], overlapped["models"]);
    assert_eq!(once["nominal"], overlapped["nominal"]);
    app.stop().await;
}

#[tokio::test]
async fn a_hundred_disconnects_lose_nothing() {
    let app = spawn_app().await;
    let n = 3000u64;
    let path = curvy_path(n as usize);
    let start = json!({"noise": {"sigma_theta": 0.002}, "models": ["exact", "linearized"]});

    // The uninterrupted stream.
    let mut reference = WsClient::stream(&app).await;
    reference.start("steady", start.clone()).await;
    reference.send(&batch(&path, 1, n)).await;
    let want = loop {
        let m = reference.recv().await;
        if m["seq"] == n {
            break m;
        }
    };
    assert_eq!(want["seq"], n);

    // The same steps over a hundred connections cut at random points. The cut connections
    // stop short of the last step, so that the final one always applies something.
    let mut rng = StdRng::seed_from_u64(0x5eed);
    let mut cuts = 0;
    let mut resent = 0;
    let last = loop {
        let mut c = WsClient::stream(&app).await;
        let started = c.start("flaky", start.clone()).await;
        assert_eq!(started["resumed"], cuts > 0);
        let applied = started["seq"].as_u64().unwrap();
        // Sometimes go back a little: resending applied steps must be harmless.
        let back = if rng.random_bool(0.3) { rng.random_range(1..=20) } else { 0 };
        let mut next = applied.saturating_sub(back).max(1);
        resent += applied + 1 - next;
        if cuts == 100 {
            c.send(&batch(&path, next, n)).await;
            break loop {
                let m = c.recv().await;
                if m["type"] == "moments" && m["seq"] == n {
                    break m;
                }
            };
        }
        for _ in 0..rng.random_range(1..=6) {
            if next >= n {
                break;
            }
            let len = rng.random_range(1..=40).min(n - next);
            if len == 1 && rng.random_bool(0.5) {
                let i = next as usize - 1;
                c.send(&step_msg(next, path.0[i], path.1[i], path.2[i])).await;
            } else {
                c.send(&batch(&path, next, next + len - 1)).await;
            }
            next += len;
            if rng.random_bool(0.3) {
                let _ = c.next_event().await; // sometimes read a reply before the cut
            }
        }
        // Cut: drop the socket without a close handshake.
        drop(c);
        cuts += 1;
        if rng.random_bool(0.2) {
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    };
    assert!(resent > 0);
    assert_eq!(last["models"], want["models"], "bitwise equal moments");
    assert_eq!(last["nominal"], want["nominal"]);
    app.stop().await;
}

/// (message, expected code, expected field or None when not pinned down)
fn malformed_before_start() -> Vec<(String, &'static str, Option<&'static str>)> {
    let long = "x".repeat(129);
    vec![
        (step_msg(1, 1.0, 0.0, 0.0).to_string(), "not_started", Some("/type")),
        (r#"{"type":"steps","first_seq":1,"v":[1],"theta":[0]}"#.into(), "not_started", Some("/type")),
        (r#"{"type":"fix","seq":1,"x":0,"y":0,"heading":0}"#.into(), "not_started", Some("/type")),
        (r#"{"type":"start","vehicle_id":""}"#.into(), "invalid_field", Some("/vehicle_id")),
        (json!({"type":"start","vehicle_id":long}).to_string(), "invalid_field", Some("/vehicle_id")),
        (json!({"type":"start","vehicle_id":"a\u{1}b"}).to_string(), "invalid_field", Some("/vehicle_id")),
        (r#"{"type":"start","vehicle_id":17}"#.into(), "invalid_field", Some("/vehicle_id")),
        (r#"{"type":"start"}"#.into(), "invalid_field", None),
        (r#"{"type":"start","vehicle_id":"a","noise":{"sigma_v":-1}}"#.into(), "invalid_field", Some("/noise/sigma_v")),
        (
            r#"{"type":"start","vehicle_id":"a","noise":{"sigma_v":"NaN"}}"#.into(),
            "invalid_field",
            Some("/noise/sigma_v"),
        ),
        (r#"{"type":"start","vehicle_id":"a","models":["kalman"]}"#.into(), "invalid_field", Some("/models/0")),
        (r#"{"type":"start","vehicle_id":"a","models":["exact","exact"]}"#.into(), "invalid_field", Some("/models/1")),
        (r#"{"type":"start","vehicle_id":"a","models":[]}"#.into(), "invalid_field", Some("/models")),
        (r#"{"type":"start","vehicle_id":"a","report_every":0}"#.into(), "invalid_field", Some("/report_every")),
        (r#"{"type":"start","vehicle_id":"a","confidence":1.5}"#.into(), "invalid_field", Some("/confidence")),
        (r#"{"type":"start","vehicle_id":"a","input":"bogus"}"#.into(), "invalid_field", Some("/input")),
        (
            r#"{"type":"start","vehicle_id":"a","alert":{"radius_m":-1}}"#.into(),
            "invalid_field",
            Some("/alert/radius_m"),
        ),
        (
            r#"{"type":"start","vehicle_id":"a","initial_heading_sd":-0.1}"#.into(),
            "invalid_field",
            Some("/initial_heading_sd"),
        ),
        (r#"{"type":"start","vehicle_id":"a","colour":"red"}"#.into(), "invalid_field", None),
    ]
}

fn malformed_after_start() -> Vec<(String, &'static str, Option<&'static str>)> {
    let huge = vec![0.5; 100_001];
    vec![
        (r#"{"type":"start","vehicle_id":"m-1"}"#.into(), "already_started", Some("/type")),
        (r#"{"type":"step","seq":1,"#.into(), "malformed_json", None),
        // As in the HTTP API: a document that is not an object is refused as such.
        ("hello".into(), "invalid_field", Some("")),
        ("".into(), "malformed_json", None),
        ("[1,2]".into(), "invalid_field", Some("")),
        (r#"{"type":"teleport"}"#.into(), "invalid_field", Some("/type")),
        (r#"{"seq":1,"v":1,"theta":0}"#.into(), "invalid_field", Some("/type")),
        (r#"{"type":5}"#.into(), "invalid_field", Some("/type")),
        (r#"{"type":"step","seq":1,"theta":0}"#.into(), "invalid_field", None),
        (r#"{"type":"step","seq":1,"v":"NaN","theta":0}"#.into(), "invalid_field", Some("/v")),
        (r#"{"type":"step","seq":1,"v":1,"theta":null}"#.into(), "invalid_field", Some("/theta")),
        (r#"{"type":"step","seq":1,"v":1,"theta":0,"sigma_v":-0.1}"#.into(), "invalid_field", Some("/sigma_v")),
        (r#"{"type":"step","seq":0,"v":1,"theta":0}"#.into(), "invalid_field", Some("/seq")),
        (r#"{"type":"step","seq":-1,"v":1,"theta":0}"#.into(), "invalid_field", Some("/seq")),
        (r#"{"type":"step","seq":1.5,"v":1,"theta":0}"#.into(), "invalid_field", Some("/seq")),
        (r#"{"type":"step","seq":5,"v":1,"theta":0}"#.into(), "seq_gap", Some("/seq")),
        (r#"{"type":"step","seq":1,"v":1e999,"theta":0}"#.into(), "malformed_json", None),
        (r#"{"type":"step","seq":1,"v":1,"theta":0,"w":2}"#.into(), "invalid_field", None),
        (r#"{"type":"step","seq":1,"v":1,"theta":0} x"#.into(), "malformed_json", None),
        (r#"{"type":"steps","first_seq":1,"v":[1,2],"theta":[0]}"#.into(), "invalid_field", Some("/theta")),
        (r#"{"type":"steps","first_seq":1,"v":[],"theta":[]}"#.into(), "invalid_field", Some("/v")),
        (json!({"type":"steps","first_seq":1,"v":huge,"theta":huge}).to_string(), "invalid_field", Some("/v")),
        (
            r#"{"type":"steps","first_seq":1,"v":[1,1,1],"theta":[0,0,0],"sigma_theta":[0,0,-1]}"#.into(),
            "invalid_field",
            Some("/sigma_theta/2"),
        ),
        (r#"{"type":"steps","first_seq":1,"v":[1],"theta":[0],"beta":["x"]}"#.into(), "invalid_field", Some("/beta/0")),
        (
            r#"{"type":"steps","first_seq":1,"v":[1],"theta":[0],"sigma_v":[1,2]}"#.into(),
            "invalid_field",
            Some("/sigma_v"),
        ),
        (r#"{"type":"steps","v":[1],"theta":[0]}"#.into(), "invalid_field", None),
        (r#"{"type":"fix","seq":1,"x":0,"y":0}"#.into(), "invalid_field", None),
        (
            r#"{"type":"fix","seq":1,"x":0,"y":0,"heading":0,"cov":[[1,0.5],[0,1]]}"#.into(),
            "invalid_field",
            Some("/cov/1/0"),
        ),
        (
            r#"{"type":"fix","seq":1,"x":0,"y":0,"heading":0,"cov":[[-1,0],[0,1]]}"#.into(),
            "invalid_field",
            Some("/cov"),
        ),
        (r#"{"type":"fix","seq":1,"x":0,"y":0,"heading":0,"cov":[[1,0]]}"#.into(), "invalid_field", None),
        (
            r#"{"type":"fix","seq":1,"x":0,"y":0,"heading":0,"heading_sd":-1}"#.into(),
            "invalid_field",
            Some("/heading_sd"),
        ),
        (r#"{"type":"fix","seq":1,"x":"here","y":0,"heading":0}"#.into(), "invalid_field", Some("/x")),
    ]
}

#[tokio::test]
async fn every_malformed_message_gets_an_error_naming_its_field() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    let mut failures = Vec::new();
    let mut count = 0;
    for (phase, cases) in [(0, malformed_before_start()), (1, malformed_after_start())] {
        if phase == 1 {
            c.start("m-1", json!({})).await;
        }
        for (text, code, field) in cases {
            count += 1;
            c.send_text(&text).await;
            let reply = c.recv().await;
            let shown: String = text.chars().take(80).collect();
            if reply["type"] != "error"
                || reply["code"] != code
                || field.is_some_and(|f| reply["field"] != f)
                || reply["detail"].as_str().is_none_or(|d| d.is_empty())
            {
                failures.push(format!("{shown}\n  want {code} {field:?}\n  got  {reply}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(count >= 30);
    // The session survived all of it, and nothing was applied.
    c.send(&step_msg(1, 1.0, 0.0, 0.0)).await;
    let m = c.recv().await;
    assert_eq!((m["type"].as_str(), m["seq"].as_u64()), (Some("moments"), Some(1)));
    app.stop().await;
}

#[tokio::test]
async fn protocol_violations_close_with_their_codes() {
    let app = spawn_app_with(|c| c.stream_max_message_bytes = 64 * 1024).await;

    let mut c = WsClient::stream(&app).await;
    c.start("bin", json!({})).await;
    c.send_binary(vec![1, 2, 3]).await;
    let (code, reason) = c.recv_close().await;
    assert_eq!(code, 1003, "{reason}");
    assert!(reason.contains("binary"));

    let mut c = WsClient::stream(&app).await;
    c.send_invalid_utf8(vec![b'{', 0xff, 0xfe, b'}']).await;
    assert_eq!(c.recv_close().await.0, 1007);

    let mut c = WsClient::stream(&app).await;
    c.start("big", json!({})).await;
    let big = format!(r#"{{"type":"step","pad":"{}"}}"#, "x".repeat(100_000));
    c.send_text(&big).await;
    let (code, reason) = c.recv_close().await;
    assert_eq!(code, 1009, "{reason}");
    app.stop().await;
}

#[tokio::test]
async fn the_alert_fires_once_and_clears_after_a_fix() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("alert-1", json!({"noise": {"sigma_theta": 0.002}, "alert": {"radius_m": 1.0, "confidence": 0.95}})).await;
    let mut alerts = Vec::new();
    let mut first_forecast = None;
    let mut crossed_at = None;
    for seq in 1..=400u64 {
        c.send(&step_msg(seq, 1.0, 0.01, 0.0)).await;
        loop {
            let m = c.recv().await;
            match m["type"].as_str() {
                Some("alert") => {
                    crossed_at.get_or_insert(m["seq"].as_u64().unwrap());
                    alerts.push(m);
                }
                Some("moments") => {
                    assert!(m.get("forecast_step").is_some(), "an alert is configured: {m}");
                    if seq == 1 {
                        first_forecast = m["forecast_step"].as_u64();
                    }
                    break;
                }
                other => panic!("{other:?}: {m}"),
            }
        }
    }
    assert_eq!(alerts.len(), 1, "{alerts:?}");
    assert_eq!(alerts[0]["exceeded"], true);
    assert!(alerts[0]["semi_major"].as_f64().unwrap() > 1.0);
    // Constant steps: the forecast made at step 1 is exactly where it crossed.
    assert_eq!(first_forecast, crossed_at, "forecast vs actual crossing");

    c.send(&json!({"type": "fix", "seq": 401, "x": 0.0, "y": 0.0, "heading": 0.0, "cov": [[0.01, 0.0], [0.0, 0.01]]}))
        .await;
    assert_eq!(c.recv().await["type"], "fix_ack");
    let cleared = c.recv().await;
    assert_eq!((cleared["type"].as_str(), cleared["exceeded"].as_bool()), (Some("alert"), Some(false)));
    assert!(cleared["forecast_step"].as_u64().unwrap() > 401);
    let m = c.recv().await;
    assert_eq!(m["type"], "moments");
    assert!(m["forecast_step"].as_u64().unwrap() > 401);
    app.stop().await;
}

#[tokio::test]
async fn a_slow_reader_is_closed_with_1008() {
    let app = spawn_app_with(|c| c.stream_max_lag_ms = 200).await;
    // A small receive buffer makes the server's writes block early.
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let tcp = socket.connect(app.addr).await.unwrap();
    let url = format!("ws://{}/v1/stream", app.addr);
    let (ws, _) = tokio_tungstenite::client_async(url, tokio_tungstenite::MaybeTlsStream::Plain(tcp)).await.unwrap();
    let mut c = WsClient { ws };
    c.start("slow", json!({})).await;
    let (mut sink, mut source) = futures_util::StreamExt::split(c.ws);
    // Send lots (each step gets a reply) while reading nothing.
    let sender = tokio::spawn(async move {
        use futures_util::SinkExt;
        let v = vec![1.0; 5000];
        for b in 0..20u64 {
            let m = json!({"type": "steps", "first_seq": 1 + b * 5000, "v": v, "theta": v});
            let text = tokio_tungstenite::tungstenite::Message::text(m.to_string());
            if sink.send(text).await.is_err() {
                break;
            }
        }
    });
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let mut close = None;
    while let Ok(Some(frame)) =
        tokio::time::timeout(Duration::from_secs(10), futures_util::StreamExt::next(&mut source)).await
    {
        match frame {
            Ok(tokio_tungstenite::tungstenite::Message::Close(Some(f))) => {
                close = Some((u16::from(f.code), f.reason.to_string()));
                break;
            }
            Ok(_) => continue,
            Err(e) => panic!("no close frame: {e}"),
        }
    }
    let (code, reason) = close.expect("a close frame");
    assert_eq!(code, 1008, "{reason}");
    assert!(reason.contains("slow reader"), "{reason}");
    sender.abort();
    app.stop().await;
}

#[tokio::test]
async fn sessions_beyond_the_maximum_are_refused_with_1013() {
    let app = spawn_app_with(|c| c.stream_max_sessions = 2).await;
    let mut a = WsClient::stream(&app).await;
    a.start("max-a", json!({})).await;
    let mut b = WsClient::stream(&app).await;
    b.start("max-b", json!({})).await;
    let mut c = WsClient::stream(&app).await;
    c.send(&json!({"type": "start", "vehicle_id": "max-c"})).await;
    let e = c.recv().await;
    assert_eq!(e["code"], "too_many_sessions");
    let (code, reason) = c.recv_close().await;
    assert_eq!(code, 1013, "{reason}");
    // A known vehicle still gets in (it takes its session over).
    let mut a2 = WsClient::stream(&app).await;
    assert_eq!(a2.start("max-a", json!({})).await["resumed"], true);
    app.stop().await;
}

#[tokio::test]
async fn a_second_connection_takes_the_vehicle_over() {
    let app = spawn_app().await;
    let mut old = WsClient::stream(&app).await;
    old.start("twin", json!({})).await;
    old.send(&step_msg(1, 1.0, 0.0, 0.0)).await;
    old.recv().await;
    let mut new = WsClient::stream(&app).await;
    let started = new.start("twin", json!({})).await;
    assert_eq!((started["resumed"].as_bool(), started["seq"].as_u64()), (Some(true), Some(1)));
    let (code, reason) = old.recv_close().await;
    assert_eq!(code, 4000, "{reason}");
    // A resume with another configuration is refused.
    let mut other = WsClient::stream(&app).await;
    other.send(&json!({"type": "start", "vehicle_id": "twin", "models": ["paper"]})).await;
    assert_eq!(other.recv().await["code"], "config_mismatch");
    app.stop().await;
}

#[tokio::test]
async fn idle_connections_close_and_pongs_keep_them_alive() {
    let app = spawn_app_with(|c| {
        c.stream_ping_interval_ms = 100;
        c.stream_idle_timeout_ms = 1000;
    })
    .await;
    // Reading answers the pings, so the connection stays open past the idle timeout.
    let mut alive = WsClient::stream(&app).await;
    alive.start("alive", json!({})).await;
    let quiet = tokio::time::timeout(Duration::from_millis(2500), alive.next_event()).await;
    assert!(quiet.is_err(), "nothing but pings: {quiet:?}");
    alive.send(&step_msg(1, 1.0, 0.0, 0.0)).await;
    assert_eq!(alive.recv().await["seq"], 1);

    // Not reading means not answering pings: closed as idle.
    let mut idle = WsClient::stream(&app).await;
    idle.start("idle", json!({})).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let (code, reason) = idle.recv_close().await;
    assert_eq!(code, 1001, "{reason}");
    assert!(reason.contains("idle"));
    app.stop().await;
}

#[tokio::test]
async fn shutdown_sends_pending_replies_then_1001() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("bye", json!({"report_every": 1})).await;
    let v = vec![1.0; 2000];
    c.send(&json!({"type": "steps", "first_seq": 1, "v": v, "theta": v})).await;
    assert_eq!(c.recv().await["seq"], 1);
    let stopping = tokio::spawn(app.stop());
    let mut replies = 1;
    let close = loop {
        match c.next_event().await {
            Event::Json(m) => {
                assert_eq!(m["type"], "moments");
                replies += 1;
            }
            Event::Close(code, reason) => break (code, reason),
            Event::Ended => panic!("ended without a close frame"),
        }
    };
    assert_eq!(replies, 2000, "every pending reply before the close");
    assert_eq!(close.0, 1001, "{}", close.1);
    stopping.await.unwrap();
}

/// Time on the stream (docs/math.md §7.1): a time-needing noise term without time is refused
/// naming the field; with `dt` per step, `t` per batch or `rate_hz` in start, the moments equal
/// `POST /v1/predictions` on the same timed trajectory.
#[tokio::test]
async fn stream_time_and_systematic_noise_match_predictions() {
    let app = spawn_app().await;
    let path = curvy_path(40);
    let noise = json!({"sigma_v": 0.02, "sigma_theta": 0.001, "sigma_beta": 0.004,
                       "yaw_rate_noise_density": 0.002, "speed_scale_sd": 0.02, "yaw_rate_bias_sd": 0.01});

    // No time anywhere: the step is refused, naming dt and the term.
    let mut c = WsClient::stream(&app).await;
    c.send(&json!({"type": "start", "vehicle_id": "timed-0", "noise": noise, "input": "reference"})).await;
    assert_eq!(c.recv().await["type"], "started");
    c.send(&step_msg(1, 1.0, 0.0, 0.0)).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/dt")), "{e}");
    assert!(e["detail"].as_str().unwrap().contains("yaw_rate_noise_density"), "{e}");

    // The prediction on the trajectory at 10 Hz.
    let body = json!({"trajectory": {"v": path.0, "theta": path.1, "beta": path.2, "rate_hz": 10.0},
                      "noise": noise, "models": ["exact", "linearized"]});
    let want: Value = app.post_json("/v1/predictions", &body).await.json().await.unwrap();
    let last = |key: &str, model: &str| want["models"][model][key].as_array().unwrap().last().unwrap().clone();

    for (id, start_extra, timing) in
        [("timed-1", json!(null), "dt"), ("timed-2", json!(null), "t"), ("timed-3", json!(10.0), "rate")]
    {
        let mut c = WsClient::stream(&app).await;
        let mut start = json!({"type": "start", "vehicle_id": id, "noise": noise, "input": "reference",
                               "models": ["exact", "linearized"], "report_every": 40});
        if !start_extra.is_null() {
            start["rate_hz"] = start_extra;
        }
        c.send(&start).await;
        assert_eq!(c.recv().await["type"], "started");
        let mut msg = batch(&path, 1, 40);
        match timing {
            "dt" => msg["dt"] = json!(vec![0.1; 40]),
            "t" => msg["t"] = json!((0..=40).map(|i| 100.0 + i as f64 * 0.1).collect::<Vec<_>>()),
            _ => {}
        }
        c.send(&msg).await;
        let m = c.recv().await;
        assert_eq!((m["type"].as_str(), m["seq"].as_u64()), (Some("moments"), Some(40)), "{id}: {m}");
        for model in ["exact", "linearized"] {
            for key in ["mean_x", "var_x", "var_y", "cov_xy"] {
                let got = &m["models"][model][key];
                let (a, b) = (got.as_f64().unwrap(), last(key, model).as_f64().unwrap());
                // t from 100 s differs from i/10 in the last bits of each dt.
                assert!((a - b).abs() <= 1e-9 * a.abs().max(1e-12), "{id} {model}.{key}: {a} vs {b}");
            }
        }
    }
    app.stop().await;
}
