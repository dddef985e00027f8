//! Issue 28, finding 7 (the alert forecast paid per message) and the stream part of finding 9
//! (huge fix covariances and far-apart fixes put `null` in numeric fields), on the real server.

use serde_json::{json, Value};

use crate::helpers::spawn_app;
use crate::ws::WsClient;

/// The moments reply of a step, skipping alerts.
async fn moments(c: &mut WsClient) -> Value {
    loop {
        let m = c.recv().await;
        match m["type"].as_str() {
            Some("moments") => return m,
            Some("alert") => continue,
            other => panic!("{other:?}: {m}"),
        }
    }
}

/// A never-reached radius made every step run the whole 100,000-step forecast (8.2 ms of CPU
/// against 67 µs without an alert). Now a message spends at most 1,000 model steps (of them 250
/// looking near its own seq once the steps differ): the first complete forecast comes after
/// 133 messages and says which seq it is for; until then the moments say there is none yet
/// (`forecast_seq` null).
#[tokio::test]
async fn a_far_forecast_is_spread_over_messages_and_names_its_seq() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("far-alert", json!({"alert": {"radius_m": 1.0e6}})).await;
    let mut first_complete = None;
    for seq in 1..=140u64 {
        // Distinct steps: no cache of a repeated step helps.
        c.send(&json!({"type": "step", "seq": seq, "v": 1.0 + 1e-3 * seq as f64, "theta": 1e-4 * seq as f64})).await;
        let m = moments(&mut c).await;
        assert!(m["forecast_step"].is_null(), "never reached: {m}");
        match m["forecast_seq"].as_u64() {
            None => assert!(m["forecast_seq"].is_null() && first_complete.is_none(), "{m}"),
            Some(at) => {
                first_complete.get_or_insert(seq);
                assert!(at < seq, "a 100,000-step look cannot be done in one message: {m}");
            }
        }
    }
    // 1,000 + 132 × 750 model steps ≥ 100,000.
    assert_eq!(first_complete, Some(133));
    app.stop().await;
}

/// A crossing within the per-message budget is forecast for the message's own seq, with
/// distinct steps, and the forecast made for seq 1 of constant steps is where it fires.
#[tokio::test]
async fn a_near_crossing_is_forecast_for_the_latest_seq() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("near-alert", json!({"noise": {"sigma_theta": 0.002}, "alert": {"radius_m": 1.0}})).await;
    let mut first = None;
    let mut fired = None;
    for seq in 1..=400u64 {
        c.send(&json!({"type": "step", "seq": seq, "v": 1.0, "theta": 0.01})).await;
        loop {
            let m = c.recv().await;
            if m["type"] == "alert" && m["exceeded"] == true {
                fired.get_or_insert(m["seq"].as_u64().unwrap());
                continue;
            }
            assert_eq!(m["type"], "moments", "{m}");
            assert_eq!(m["forecast_seq"], seq, "{m}");
            if seq == 1 {
                first = m["forecast_step"].as_u64();
            }
            break;
        }
    }
    assert!(first.is_some() && first == fired, "forecast {first:?}, fired {fired:?}");
    // Distinct steps after a fix: still forecast for each seq (the crossing is near).
    c.send(&json!({"type": "fix", "seq": 401, "x": 0.0, "y": 0.0, "heading": 0.0, "cov": [[0.01, 0.0], [0.0, 0.01]]}))
        .await;
    let mut seq = 402;
    while seq < 420 {
        let m = c.recv().await;
        if m["type"] != "moments" {
            continue;
        }
        if m["seq"] == seq - 1 {
            assert_eq!(m["forecast_seq"], m["seq"], "{m}");
            assert!(m["forecast_step"].as_u64().is_some_and(|s| s > seq - 1), "{m}");
        }
        c.send(&json!({"type": "step", "seq": seq, "v": 1.0 + 0.01 * (seq % 7) as f64, "theta": 0.01})).await;
        seq += 1;
    }
    app.stop().await;
}

/// The next message of type `kind`, skipping the alerts that may come before it.
async fn next_of(c: &mut WsClient, kind: &str) -> Value {
    loop {
        let m = c.recv().await;
        if m["type"] == kind {
            return m;
        }
        assert!(matches!(m["type"].as_str(), Some("alert" | "localization_alert" | "miscalibrated")), "{m}");
    }
}

fn fix(seq: u64, x: f64, cov: f64) -> Value {
    json!({"type": "fix", "seq": seq, "x": x, "y": 0.0, "heading": 0.0, "cov": [[cov, 0.0], [0.0, cov]]})
}

/// Finding 9: a fix with `cov` 1e308 put `null` in `semi_major` and `long_radius`, and fixes
/// far apart (±1.5e308) in the `fix_ack` error. Both are refused now, naming the field, and the
/// session goes on.
#[tokio::test]
async fn a_huge_fix_covariance_or_position_is_refused_naming_it() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("huge-fix", json!({"localization": {}})).await;
    for (m, field) in [
        (fix(1, 0.0, 1e308), "/cov/0/0"),
        (fix(1, 0.0, 1e13), "/cov/0/0"),
        (fix(1, 1.5e308, 0.01), "/x"),
        (json!({"type": "fix", "seq": 1, "x": 0.0, "y": -2e9, "heading": 0.0}), "/y"),
    ] {
        c.send(&m).await;
        let e = c.recv().await;
        assert_eq!((e["type"].as_str(), e["code"].as_str()), (Some("error"), Some("invalid_field")), "{e}");
        assert_eq!(e["field"], field, "{e}");
        assert!(e["detail"].as_str().unwrap().contains("at most") || e["detail"].as_str().unwrap().contains("within"));
    }
    // Nothing was applied: seq 1 is still expected, and the largest accepted fix reports numbers.
    c.send(&fix(1, 1e9, 1e12)).await;
    assert_eq!(c.recv().await["type"], "fix_ack");
    let m = next_of(&mut c, "moments").await;
    assert_eq!(m["seq"], 1, "{m}");
    let exact = &m["models"]["exact"];
    for v in [&exact["ellipse"]["semi_major"], &exact["localization"]["long_radius"], &exact["var_x"]] {
        assert!(v.is_number(), "{m}");
    }
    app.stop().await;
}

/// Far-apart fixes within the bounds: every number of the `fix_ack` is a number (the error, the
/// NEES, the running mean), where a sum of huge NEES used to overflow `mean_nees` to `null`.
#[tokio::test]
async fn far_apart_fixes_are_scored_with_numbers() {
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    c.start("far-fixes", json!({"noise": {"sigma_v": 0.0, "sigma_theta": 0.0, "sigma_beta": 0.0}})).await;
    let mut seq = 0;
    for k in 0..6 {
        seq += 1;
        let x = if k % 2 == 0 { 1e9 } else { -1e9 };
        c.send(&fix(seq, x, 1e-12)).await;
        let ack = c.recv().await;
        assert_eq!(ack["type"], "fix_ack", "{ack}");
        next_of(&mut c, "moments").await;
        if k > 0 {
            let exact = &ack["models"]["exact"];
            assert!(ack["error"][0].as_f64().is_some_and(|e| e.abs() > 1e9), "{ack}");
            // NEES (2e9)² / 2e-12 = 2e30: a number, outside; the mean is a number too.
            assert!(exact["score"]["nees"].as_f64().is_some_and(f64::is_finite), "{ack}");
            assert_eq!(exact["score"]["inside"], false);
            assert!(exact["coverage"]["mean_nees"].as_f64().is_some_and(f64::is_finite), "{ack}");
        }
        seq += 1;
        c.send(&json!({"type": "step", "seq": seq, "v": 1.0, "theta": 0.0})).await;
        next_of(&mut c, "moments").await;
    }
    app.stop().await;
}
