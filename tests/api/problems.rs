//! Every client mistake gets a 4xx `application/problem+json` naming the field (table-driven).

use serde_json::Value;

use crate::helpers::{spawn_app, spawn_app_with};

/// (what, body, content type, expected status, expected pointer of the first error or None)
type Case = (&'static str, String, &'static str, u16, Option<&'static str>);

const JSON: &str = "application/json";

fn ok_traj() -> &'static str {
    r#""trajectory":{"v":[1,1],"theta":[0,0.1]}"#
}

fn cases() -> Vec<Case> {
    let t = ok_traj();
    let with = |rest: &str| format!("{{{t},{rest}}}");
    vec![
        ("empty body", String::new(), JSON, 400, Some("")),
        ("truncated JSON", r#"{"trajectory":{"v":[1,"#.into(), JSON, 400, Some("/trajectory/v")),
        ("not an object", "[1,2,3]".into(), JSON, 422, Some("")),
        ("trailing garbage", format!("{{{t}}} xyz"), JSON, 400, Some("")),
        ("NaN literal", r#"{"trajectory":{"v":[NaN],"theta":[0]}}"#.into(), JSON, 400, Some("/trajectory/v/0")),
        (
            "Infinity literal",
            r#"{"trajectory":{"v":[Infinity],"theta":[0]}}"#.into(),
            JSON,
            400,
            Some("/trajectory/v/0"),
        ),
        ("NaN as string", r#"{"trajectory":{"v":["NaN"],"theta":[0]}}"#.into(), JSON, 422, Some("/trajectory/v/0")),
        ("number overflow", r#"{"trajectory":{"v":[1e999],"theta":[0]}}"#.into(), JSON, 400, Some("/trajectory/v/0")),
        ("missing trajectory", r#"{"models":["exact"]}"#.into(), JSON, 422, Some("")),
        ("trajectory of wrong type", r#"{"trajectory":"abc"}"#.into(), JSON, 422, Some("/trajectory")),
        ("v of wrong type", r#"{"trajectory":{"v":"1,2","theta":[0]}}"#.into(), JSON, 422, Some("/trajectory/v")),
        ("string in theta", r#"{"trajectory":{"v":[1],"theta":["x"]}}"#.into(), JSON, 422, Some("/trajectory/theta/0")),
        ("null in v", r#"{"trajectory":{"v":[null],"theta":[0]}}"#.into(), JSON, 422, Some("/trajectory/v/0")),
        (
            "mismatched lengths",
            r#"{"trajectory":{"v":[1,2],"theta":[0]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/theta"),
        ),
        (
            "beta too short",
            r#"{"trajectory":{"v":[1,2],"theta":[0,0],"beta":[0]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/beta"),
        ),
        ("missing theta", r#"{"trajectory":{"v":[1,2]}}"#.into(), JSON, 422, Some("/trajectory/theta")),
        ("empty trajectory", r#"{"trajectory":{"v":[],"theta":[]}}"#.into(), JSON, 422, Some("/trajectory/v")),
        ("empty object trajectory", r#"{"trajectory":{}}"#.into(), JSON, 422, Some("/trajectory")),
        (
            "two forms at once",
            r#"{"trajectory":{"v":[1],"theta":[0],"steps":[{"v":1,"theta":0}]}}"#.into(),
            JSON,
            422,
            Some("/trajectory"),
        ),
        ("row missing theta", r#"{"trajectory":{"steps":[{"v":1}]}}"#.into(), JSON, 422, Some("/trajectory/steps/0")),
        (
            "unknown trajectory field",
            r#"{"trajectory":{"v":[1],"theta":[0],"speed":[1]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/speed"),
        ),
        ("unknown top-level field", with(r#""colour":"red""#), JSON, 422, Some("/colour")),
        ("negative sigma_v", with(r#""noise":{"sigma_v":-0.1}"#), JSON, 422, Some("/noise/sigma_v")),
        ("negative sigma_theta", with(r#""noise":{"sigma_theta":-1e-3}"#), JSON, 422, Some("/noise/sigma_theta")),
        ("sigma_beta as string", with(r#""noise":{"sigma_beta":"0.1"}"#), JSON, 422, Some("/noise/sigma_beta")),
        ("unknown distribution", with(r#""noise":{"distribution":"cauchy"}"#), JSON, 422, Some("/noise/distribution")),
        ("unknown noise field", with(r#""noise":{"sigma_x":1}"#), JSON, 422, Some("/noise/sigma_x")),
        (
            "negative per-step sigma",
            r#"{"trajectory":{"v":[1,1],"theta":[0,0],"sigma_theta":[0.1,-0.1]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/sigma_theta/1"),
        ),
        (
            "per-step sigma wrong length",
            r#"{"trajectory":{"v":[1,1],"theta":[0,0],"sigma_v":[0.1]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/sigma_v"),
        ),
        // Time and the noise terms that need it (docs/math.md §7.1).
        (
            "bias sd without time",
            with(r#""noise":{"yaw_rate_bias_sd":0.001}"#),
            JSON,
            422,
            Some("/noise/yaw_rate_bias_sd"),
        ),
        (
            "density without time",
            with(r#""noise":{"speed_noise_density":0.01}"#),
            JSON,
            422,
            Some("/noise/speed_noise_density"),
        ),
        ("negative scale sd", with(r#""noise":{"speed_scale_sd":-0.01}"#), JSON, 422, Some("/noise/speed_scale_sd")),
        ("scale of -1", with(r#""noise":{"speed_scale":-1}"#), JSON, 422, Some("/noise/speed_scale")),
        (
            "t of wrong length",
            r#"{"trajectory":{"v":[1,1],"theta":[0,0],"t":[0,1]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/t"),
        ),
        (
            "t not increasing",
            r#"{"trajectory":{"v":[1,1],"theta":[0,0],"t":[0,1,1]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/t/2"),
        ),
        (
            "dt not positive",
            r#"{"trajectory":{"v":[1,1],"theta":[0,0],"dt":[0.1,0]}}"#.into(),
            JSON,
            422,
            Some("/trajectory/dt/1"),
        ),
        (
            "rate_hz zero",
            r#"{"trajectory":{"v":[1,1],"theta":[0,0],"rate_hz":0}}"#.into(),
            JSON,
            422,
            Some("/trajectory/rate_hz"),
        ),
        (
            "t and rate_hz",
            r#"{"trajectory":{"v":[1],"theta":[0],"t":[0,1],"rate_hz":10}}"#.into(),
            JSON,
            422,
            Some("/trajectory/rate_hz"),
        ),
        (
            "time on a timed file",
            r#"{"trajectory":{"format":"tum","data":"0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n","rate_hz":10}}"#.into(),
            JSON,
            422,
            Some("/trajectory/rate_hz"),
        ),
        ("unknown model", with(r#""models":["exact","kalman"]"#), JSON, 422, Some("/models/1")),
        ("empty model list", with(r#""models":[]"#), JSON, 422, Some("/models")),
        ("duplicate model", with(r#""models":["paper","paper"]"#), JSON, 422, Some("/models/1")),
        ("models not a list", with(r#""models":"exact""#), JSON, 422, Some("/models")),
        ("unknown input kind", with(r#""input":"truth""#), JSON, 422, Some("/input")),
        ("every zero", with(r#""every":0"#), JSON, 422, Some("/every")),
        ("every negative", with(r#""every":-3"#), JSON, 422, Some("/every")),
        ("every fractional", with(r#""every":1.5"#), JSON, 422, Some("/every")),
        ("confidence one", with(r#""confidence":1.0"#), JSON, 422, Some("/confidence")),
        ("confidence negative", with(r#""confidence":-0.5"#), JSON, 422, Some("/confidence")),
        ("negative initial heading sd", with(r#""initial_heading_sd":-1"#), JSON, 422, Some("/initial_heading_sd")),
        ("initial heading as string", with(r#""initial_heading":"north""#), JSON, 422, Some("/initial_heading")),
        (
            "unknown format",
            r#"{"trajectory":{"format":"gpx","data":""}}"#.into(),
            JSON,
            422,
            Some("/trajectory/format"),
        ),
        (
            "format json inside",
            r#"{"trajectory":{"format":"json","data":"{}"}}"#.into(),
            JSON,
            422,
            Some("/trajectory/format"),
        ),
        ("format without data", r#"{"trajectory":{"format":"tum"}}"#.into(), JSON, 422, Some("/trajectory/data")),
        (
            "data without format",
            r#"{"trajectory":{"v":[1],"theta":[0],"data":"x"}}"#.into(),
            JSON,
            422,
            Some("/trajectory/data"),
        ),
        (
            "timestamps on tum",
            r#"{"trajectory":{"format":"tum","data":"","timestamps":""}}"#.into(),
            JSON,
            422,
            Some("/trajectory/timestamps"),
        ),
        (
            "bad kitti_oxts data",
            r#"{"trajectory":{"format":"kitti_oxts","data":"1 2 3","timestamps":"x"}}"#.into(),
            JSON,
            422,
            Some("/trajectory/data"),
        ),
        // Reading options (on_bad_time, plane) and format detection.
        ("unknown plane", with(r#""plane":"diagonal""#), JSON, 422, Some("/plane")),
        ("unknown on_bad_time", with(r#""on_bad_time":"ignore""#), JSON, 422, Some("/on_bad_time")),
        ("plane on columnar steps", with(r#""plane":"xy""#), JSON, 422, Some("/plane")),
        (
            "on_bad_time on kitti_poses",
            r#"{"trajectory":{"format":"kitti_poses","data":"1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 2\n"},"on_bad_time":"drop"}"#.into(),
            JSON,
            422,
            Some("/on_bad_time"),
        ),
        (
            "plane on kitti_oxts",
            r#"{"trajectory":{"format":"kitti_oxts","data":"1 2 3","timestamps":"x"},"plane":"xz"}"#.into(),
            JSON,
            422,
            Some("/plane"),
        ),
        (
            "repeated tum time",
            r#"{"trajectory":{"format":"tum","data":"0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n"}}"#.into(),
            JSON,
            422,
            Some("/trajectory/data"),
        ),
        ("undetectable data", r#"{"trajectory":{"data":"1 2 3\n"}}"#.into(), JSON, 422, Some("/trajectory/format")),
        ("deep nesting at the top", format!("{}{}", "[".repeat(10_000), "]".repeat(10_000)), JSON, 422, Some("")),
        (
            "deep nesting in a field",
            format!(r#"{{"trajectory":{{"v":{}{}}}}}"#, "[".repeat(10_000), "]".repeat(10_000)),
            JSON,
            422,
            Some("/trajectory/v/0"),
        ),
        ("text/plain content type", with(r#""every":1"#), "text/plain", 415, None),
        ("form content type", "a=b".into(), "application/x-www-form-urlencoded", 415, None),
        ("invalid UTF-8", "{\"trajectory\":\"\u{FFFD}\"}".replace('\u{FFFD}', "\u{0}"), JSON, 400, None),
    ]
}

async fn assert_problem(res: reqwest::Response, what: &str, status: u16, pointer: Option<&str>) {
    assert_eq!(res.status().as_u16(), status, "{what}");
    assert_eq!(res.headers()["content-type"], "application/problem+json", "{what}");
    let body: Value = res.json().await.unwrap_or_else(|e| panic!("{what}: body is not JSON: {e}"));
    assert_eq!(body["status"], status, "{what}");
    assert!(body["title"].is_string() && body["type"].is_string(), "{what}: {body}");
    assert!(!body["detail"].as_str().unwrap_or("").is_empty(), "{what}: no detail");
    if let Some(pointer) = pointer {
        assert_eq!(body["errors"][0]["pointer"], pointer, "{what}: {body}");
    }
}

#[tokio::test]
async fn every_bad_request_is_a_named_problem() {
    let app = spawn_app().await;
    let cases = cases();
    assert!(cases.len() >= 30);
    for (what, body, content_type, status, pointer) in cases {
        let res = app
            .client
            .post(app.url("/v1/predictions"))
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .unwrap();
        assert_problem(res, what, status, pointer).await;
    }
    app.stop().await;
}

#[tokio::test]
async fn invalid_utf8_bytes_are_rejected() {
    let app = spawn_app().await;
    let mut body = br#"{"trajectory":{"v":[1],"theta":[0]},"input":""#.to_vec();
    body.extend_from_slice(&[0xff, 0xfe, b'"', b'}']);
    let res = app.client.post(app.url("/v1/predictions")).header("content-type", JSON).body(body).send().await.unwrap();
    assert_problem(res, "invalid UTF-8", 400, None).await;
    let res = app.client.post(app.url("/v1/predictions")).body("{}").send().await.unwrap();
    assert_problem(res, "no content type", 415, None).await;
    app.stop().await;
}

#[tokio::test]
async fn limits_are_enforced_with_clear_statuses() {
    let app = spawn_app_with(|c| {
        c.max_body_bytes = 1024;
        c.max_steps = 10;
    })
    .await;
    let big = format!(r#"{{"trajectory":{{"v":[{}],"theta":[0]}}}}"#, vec!["1"; 2000].join(","));
    let res = app.client.post(app.url("/v1/predictions")).header("content-type", JSON).body(big).send().await.unwrap();
    assert_problem(res, "body over the limit", 413, None).await;
    let eleven = serde_json::json!({"trajectory": {"v": vec![1.0; 11], "theta": vec![0.0; 11]}});
    let res = app.post_json("/v1/predictions", &eleven).await;
    assert_problem(res, "too many steps", 422, Some("/trajectory/v")).await;
    let res = app.client.get(app.url("/v1/nothing-here")).send().await.unwrap();
    assert_problem(res, "unknown route", 404, None).await;
    let res = app.client.get(app.url("/v1/predictions")).send().await.unwrap();
    assert_problem(res, "wrong method", 405, None).await;
    app.stop().await;
}
