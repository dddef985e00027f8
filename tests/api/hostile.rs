//! Hostile input and faults: a corpus of malformed requests aimed at `/v1/jobs` and the query
//! and path parameters (every one a 4xx problem, never a 5xx); property tests that no parser
//! panics and finite input gives finite moments; kill -9 during a job loses nothing.

use proptest::prelude::*;
use serde_json::{json, Value};

use crate::helpers::{kitti_trajectory, spawn_app_with, wait_for_job, ServerProcess};

struct Case {
    what: String,
    method: &'static str,
    path: String,
    content_type: Option<&'static str>,
    body: Vec<u8>,
}

const JSON: Option<&str> = Some("application/json");
const TRAJ: &str = r#""trajectory":{"v":[1,1],"theta":[0,0.1]}"#;

fn post(what: &str, body: impl Into<Vec<u8>>) -> Case {
    Case { what: what.into(), method: "POST", path: "/v1/jobs".into(), content_type: JSON, body: body.into() }
}

fn post_as(what: &str, content_type: Option<&'static str>, body: &str) -> Case {
    Case { content_type, ..post(what, body) }
}

fn get(what: &str, method: &'static str, path: &str) -> Case {
    Case { what: what.into(), method, path: path.into(), content_type: None, body: Vec::new() }
}

/// A job body with `field` set to the raw JSON `value`.
fn with(field: &str, value: &str) -> String {
    format!(r#"{{{TRAJ},"runs":100,"{field}":{value}}}"#)
}

/// A job body whose `v` column is `values`.
fn v_is(values: &str) -> String {
    format!(r#"{{"trajectory":{{"v":[{values}],"theta":[0]}},"runs":100}}"#)
}

fn corpus() -> Vec<Case> {
    let big_array = {
        let mut s = String::with_capacity(20_000_100);
        s.push_str(r#"{"trajectory":{"v":["#);
        s.push_str(&"0,".repeat(9_999_999));
        s.push_str(r#"0],"theta":[0]},"runs":100}"#);
        s
    };
    let mut cases = vec![
        post("empty body", ""),
        post("whitespace only", " \n\t "),
        post("lone brace", "{"),
        post("truncated in an array", r#"{"trajectory":{"v":[1,"#),
        post("truncated after a key", r#"{"runs""#),
        post("truncated string", r#"{"trajectory":{"format":"tum","data":"1 2"#),
        post("top-level array", "[]"),
        post("top-level string", r#""runs""#),
        post("top-level number", "42"),
        post("top-level null", "null"),
        post("trailing garbage", format!("{{{TRAJ},\"runs\":100}} trailing")),
        post("two documents", format!("{{{TRAJ},\"runs\":100}}{{}}")),
        post("deep object nesting", format!("{}1{}", r#"{"a":"#.repeat(20_000), "}".repeat(20_000))),
        post(
            "deep array nesting in v",
            format!(r#"{{"trajectory":{{"v":{}1{}}}}}"#, "[".repeat(50_000), "]".repeat(50_000)),
        ),
        post("10^7-element v without theta", big_array),
        post("runs over the limit", with("seed", "1").replace("\"runs\":100", "\"runs\":10000000")),
        post("runs 1e999", format!(r#"{{{TRAJ},"runs":1e999}}"#)),
        post("runs u64 overflow", format!(r#"{{{TRAJ},"runs":18446744073709551616}}"#)),
        post("runs 10^400 digits", format!(r#"{{{TRAJ},"runs":1{}}}"#, "0".repeat(400))),
        post("runs negative", format!(r#"{{{TRAJ},"runs":-1}}"#)),
        post("runs float", format!(r#"{{{TRAJ},"runs":1.5}}"#)),
        post("runs as string", format!(r#"{{{TRAJ},"runs":"100"}}"#)),
        post("runs zero", format!(r#"{{{TRAJ},"runs":0}}"#)),
        post("runs null", format!(r#"{{{TRAJ},"runs":null}}"#)),
        post("runs NaN", format!(r#"{{{TRAJ},"runs":NaN}}"#)),
        post("runs true", format!(r#"{{{TRAJ},"runs":true}}"#)),
        post("v NaN", v_is("NaN")),
        post("v nan", v_is("nan")),
        post("v \"NaN\"", v_is(r#""NaN""#)),
        post("v Infinity", v_is("Infinity")),
        post("v -Infinity", v_is("-Infinity")),
        post("v inf", v_is("inf")),
        post("v 1e999", v_is("1e999")),
        post("v -1e999", v_is("-1e999")),
        post("v \"Infinity\"", v_is(r#""Infinity""#)),
        post("v hex", v_is("0x10")),
        post("v leading plus", v_is("+1")),
        post("v leading zeros", v_is("01")),
        post("v bare dot", v_is(".5")),
        post("seed negative", with("seed", "-1")),
        post("seed float", with("seed", "1.5")),
        post("seed string", with("seed", r#""abc""#)),
        post("seed 1e30", with("seed", "1e30")),
        post("every zero", with("every", "0")),
        post("every negative", with("every", "-5")),
        post("unknown model", with("models", r#"["kalman"]"#)),
        post("empty model list", with("models", "[]")),
        post("unknown field", with("runz", "10")),
        post("unknown nested field", r#"{"trajectory":{"v":[1],"theta":[0],"w":[1]}},"runs":100}"#),
        post("negative sigma", with("noise", r#"{"sigma_v":-0.1}"#)),
        post("sigma NaN string", with("noise", r#"{"sigma_v":"NaN"}"#)),
        post("unknown distribution", with("noise", r#"{"distribution":"cauchy"}"#)),
        post("callback to a host not allowed", with("callback_url", r#""http://127.0.0.1:9/hook""#)),
        post("callback not a URL", with("callback_url", r#""not a url""#)),
        post("callback file scheme", with("callback_url", r#""file:///etc/passwd""#)),
        post("duplicate key", format!(r#"{{{TRAJ},"runs":100,"runs":200}}"#)),
        post("missing trajectory", r#"{"runs":100}"#),
        post("trajectory null", r#"{"trajectory":null,"runs":100}"#),
        post(
            "garbage kitti_oxts",
            r#"{"trajectory":{"format":"kitti_oxts","data":"1 2 3","timestamps":"x"},"runs":10}"#,
        ),
        post(
            "tum with NaN lines",
            r#"{"trajectory":{"format":"tum","data":"0 nan nan 0 0 0 0 1\n1 1 1 0 0 0 0 1"},"runs":10}"#,
        ),
        post(
            "invalid UTF-8 in a string",
            b"{\"trajectory\":{\"format\":\"tum\",\"data\":\"\xff\xfe\"},\"runs\":10}".to_vec(),
        ),
        post("invalid UTF-8 in a key", b"{\"\xc3\x28\":1}".to_vec()),
        post("UTF-8 BOM", [b"\xEF\xBB\xBF".as_slice(), format!("{{{TRAJ},\"runs\":100}}").as_bytes()].concat()),
        post("NUL bytes", b"{\0\"runs\":1}".to_vec()),
        post(
            "raw control character in a string",
            "{\"trajectory\":{\"format\":\"tum\",\"data\":\"a\u{1}b\"},\"runs\":10}",
        ),
        post("lone surrogate escape", r#"{"trajectory":{"format":"tum","data":"\ud800"},"runs":10}"#),
        post("bad escape", r#"{"trajectory":{"format":"tum","data":"\q"},"runs":10}"#),
        post("UTF-16 body", "{\"runs\":1}".encode_utf16().flat_map(|u| u.to_le_bytes()).collect::<Vec<u8>>()),
        post_as("text/plain", Some("text/plain"), &format!("{{{TRAJ},\"runs\":100}}")),
        post_as("no content type", None, &format!("{{{TRAJ},\"runs\":100}}")),
        post_as("form urlencoded", Some("application/x-www-form-urlencoded"), "runs=100"),
        post_as("multipart", Some("multipart/form-data; boundary=x"), "--x--"),
        post_as("application/jsonx", Some("application/jsonx"), "{}"),
        post_as("xml", Some("application/xml"), "<job/>"),
        post_as("empty content type", Some(""), "{}"),
        post("oversized body", vec![b' '; 33 * 1024 * 1024]),
        // Query parameters.
        get("limit zero", "GET", "/v1/jobs?limit=0"),
        get("limit negative", "GET", "/v1/jobs?limit=-1"),
        get("limit text", "GET", "/v1/jobs?limit=abc"),
        get("limit over 100", "GET", "/v1/jobs?limit=101"),
        get("limit 1e999", "GET", "/v1/jobs?limit=1e999"),
        get("limit NaN", "GET", "/v1/jobs?limit=NaN"),
        get("limit float", "GET", "/v1/jobs?limit=2.5"),
        get("limit huge", "GET", &format!("/v1/jobs?limit=9{}", "9".repeat(40))),
        get("limit twice", "GET", "/v1/jobs?limit=1&limit=2"),
        get("before text", "GET", "/v1/jobs?before=yesterday"),
        get("before overflow", "GET", "/v1/jobs?before=99999999999999999999999"),
        get("unknown query parameter", "GET", "/v1/jobs?offset=10"),
        get("invalid UTF-8 in the query", "GET", "/v1/jobs?limit=%FF%FE"),
        // Path parameters and methods.
        get("no such job", "GET", "/v1/jobs/does-not-exist"),
        get("invalid UTF-8 in the id", "GET", "/v1/jobs/%FF%FE"),
        get("very long id", "GET", &format!("/v1/jobs/{}", "a".repeat(6000))),
        get("NUL in the id", "GET", "/v1/jobs/%00"),
        get("dot segments", "GET", "/v1/jobs/..%2F..%2Fetc%2Fpasswd"),
        get("delete no such job", "DELETE", "/v1/jobs/nope"),
        get("events of no such job", "GET", "/v1/jobs/nope/events"),
        get("events with invalid UTF-8 id", "GET", "/v1/jobs/%C3%28/events"),
        get("too deep a path", "GET", "/v1/jobs/a/b/c"),
        get("PUT on the collection", "PUT", "/v1/jobs"),
        get("PATCH on a job", "PATCH", "/v1/jobs/x"),
        get("POST on a job", "POST", "/v1/jobs/x"),
        get("DELETE on the collection", "DELETE", "/v1/jobs"),
    ];
    // A job id that exists but in the wrong shape: a cancel of an ended job is 409, tested in jobs.rs.
    cases.retain(|c| !c.what.is_empty());
    cases
}

#[tokio::test]
async fn malformed_job_requests_get_4xx_problems_never_5xx() {
    let app = spawn_app_with(|c| c.max_body_bytes = 32 * 1024 * 1024).await;
    let cases = corpus();
    assert!(cases.len() >= 100, "{} cases", cases.len());
    let mut failures = Vec::new();
    for case in cases {
        let method = reqwest::Method::from_bytes(case.method.as_bytes()).unwrap();
        let mut req = app.client.request(method, app.url(&case.path)).body(case.body);
        if let Some(ct) = case.content_type {
            req = req.header("content-type", ct);
        }
        let res = match req.send().await {
            Ok(r) => r,
            Err(e) => {
                failures.push(format!("{}: transport error {e}", case.what));
                continue;
            }
        };
        let status = res.status();
        let ct = res.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_owned();
        let body = res.bytes().await.unwrap_or_default();
        let problem: Option<Value> = serde_json::from_slice(&body).ok();
        let ok = status.is_client_error()
            && ct == "application/problem+json"
            && problem.as_ref().is_some_and(|p| p["status"] == status.as_u16() && p["title"].is_string());
        if !ok {
            failures.push(format!(
                "{}: {status} {ct} {}",
                case.what,
                String::from_utf8_lossy(&body[..body.len().min(200)])
            ));
        }
    }
    // The server is still healthy after all that.
    assert_eq!(app.client.get(app.url("/readyz")).send().await.unwrap().status(), 200);
    assert!(failures.is_empty(), "{} cases failed:\n{}", failures.len(), failures.join("\n"));
    app.stop().await;
}

// ---- property tests ----------------------------------------------------------------------

fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => any::<f64>().prop_map(|x| x.to_string()),
        4 => (-1e3f64..1e3).prop_map(|x| format!("{x:.6}")),
        2 => any::<i64>().prop_map(|x| x.to_string()),
        1 => prop::sample::select(vec![
            "nan", "NaN", "inf", "-inf", "Infinity", "1e999", "-1e999", "", "x", "--1", "0x10", "1,5", "1e", ".", "-",
            "\u{0}", "é", "1_000", "+", "1e-400", "2011-09-26 13:02:25.964389445", "2011-13-45 99:99:99.9",
        ])
        .prop_map(str::to_owned),
    ]
}

/// Lines of about `width` tokens (some short, some long), joined by `sep`.
fn near_valid(width: usize, sep: &'static str) -> impl Strategy<Value = String> {
    let line = prop::collection::vec(token(), width.saturating_sub(2)..=width + 2).prop_map(move |t| t.join(sep));
    prop::collection::vec(line, 0..12).prop_map(|lines| lines.join("\n"))
}

fn timestamps() -> impl Strategy<Value = String> {
    prop::collection::vec(
        prop_oneof![
            (0u32..60, 0u32..1_000_000_000).prop_map(|(s, ns)| format!("2011-09-26 13:02:{s:02}.{ns:09}")),
            token(),
        ],
        0..12,
    )
    .prop_map(|l| l.join("\n"))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn text_parsers_never_panic_on_arbitrary_strings(data in any::<String>(), ts in any::<String>()) {
        use driftcast::formats::{parse_text, Format};
        for format in [Format::KittiOxts, Format::KittiPoses, Format::Tum, Format::Euroc, Format::Json] {
            let _ = parse_text(format, &data, None);
            let _ = parse_text(format, &data, Some(&ts));
        }
    }

    #[test]
    fn text_parsers_never_panic_on_near_valid_lines(
        oxts in near_valid(30, " "),
        ts in timestamps(),
        poses in near_valid(12, " "),
        tum in near_valid(8, " "),
        euroc in near_valid(17, ","),
        euroc_header in any::<bool>(),
    ) {
        use driftcast::formats::{parse_text, Format};
        let euroc = if euroc_header { format!("#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z\n{euroc}") } else { euroc };
        for (format, data, ts) in [
            (Format::KittiOxts, &oxts, Some(ts.as_str())),
            (Format::KittiPoses, &poses, None),
            (Format::Tum, &tum, None),
            (Format::Euroc, &euroc, None),
        ] {
            if let Ok(t) = parse_text(format, data, ts) {
                // Whatever a parser accepts, validation and the models take without panicking.
                if driftcast::formats::json::validate(&t, 10_000).is_ok() {
                    let options = driftcast::predict::PredictionOptions::default();
                    let _ = driftcast::predict::predict(&t, &options);
                }
            }
        }
    }

    #[test]
    fn the_request_parser_never_panics_on_arbitrary_bytes(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let _ = driftcast::api::extract::parse_json::<driftcast::predict::PredictionRequest>(&bytes);
        let _ = driftcast::api::extract::parse_json::<driftcast::jobs::JobRequest>(&bytes);
    }

    #[test]
    fn the_request_parser_never_panics_on_mutated_requests(
        cut in 0usize..400, flip in 0usize..400, byte in any::<u8>(),
    ) {
        let valid = br#"{"trajectory":{"v":[1,2.5,1e3],"theta":[0,-0.1,3.14],"beta":[0,0,0]},"noise":{"sigma_v":0.1,"sigma_theta":0.01},"models":["exact","paper","linearized"],"every":2,"initial_heading":0.5}"#;
        let mut bytes = valid.to_vec();
        let i = flip % bytes.len();
        bytes[i] = byte;
        bytes.truncate(cut.max(1));
        let _ = driftcast::api::extract::parse_json::<driftcast::predict::PredictionRequest>(&bytes);
    }

    #[test]
    fn finite_input_gives_finite_moments(
        steps in prop::collection::vec((0.0f64..50.0, -0.5f64..0.5, -0.1f64..0.1), 1..300),
        sigma_v in 0.0f64..1.0,
        sigma_theta in 0.0f64..0.2,
        sigma_beta in 0.0f64..0.1,
        heading in -10.0f64..10.0,
        heading_sd in 0.0f64..1.0,
        measured in any::<bool>(),
        every in 1usize..10,
    ) {
        let (v, rest): (Vec<f64>, Vec<(f64, f64)>) = steps.iter().map(|&(v, t, b)| (v, (t, b))).unzip();
        let (theta, beta): (Vec<f64>, Vec<f64>) = rest.into_iter().unzip();
        let body = json!({
            "trajectory": {"v": v, "theta": theta, "beta": beta},
            "noise": {"sigma_v": sigma_v, "sigma_theta": sigma_theta, "sigma_beta": sigma_beta},
            "models": ["exact", "paper", "linearized"],
            "input": if measured { "measured" } else { "reference" },
            "initial_heading": heading,
            "initial_heading_sd": heading_sd,
            "every": every,
        });
        let request: driftcast::predict::PredictionRequest =
            driftcast::api::extract::parse_json(body.to_string().as_bytes()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let (trajectory, options) = request.into_parts(10_000).map_err(|e| TestCaseError::fail(e.message))?;
        let p = driftcast::predict::predict(&trajectory, &options);
        let finite = |name: &str, xs: &[f64]| -> Result<(), TestCaseError> {
            prop_assert!(xs.iter().all(|x| x.is_finite()), "{} has a non-finite value: {:?}", name, xs);
            Ok(())
        };
        finite("nominal.x", &p.nominal.x)?;
        finite("nominal.y", &p.nominal.y)?;
        finite("nominal.heading", &p.nominal.heading)?;
        for (kind, s) in &p.models {
            let k = kind.name();
            finite(&format!("{k}.mean_x"), &s.mean_x)?;
            finite(&format!("{k}.mean_y"), &s.mean_y)?;
            finite(&format!("{k}.var_x"), &s.var_x)?;
            finite(&format!("{k}.var_y"), &s.var_y)?;
            if let Some(c) = &s.cov_xy { finite(&format!("{k}.cov_xy"), c)?; }
            finite(&format!("{k}.semi_major"), &s.ellipse.semi_major)?;
            finite(&format!("{k}.semi_minor"), &s.ellipse.semi_minor)?;
            finite(&format!("{k}.orientation"), &s.ellipse.orientation)?;
        }
    }
}

// ---- kill -9 -----------------------------------------------------------------------------

/// kill -9 while a job runs: the store passes `PRAGMA integrity_check`, the job finished
/// before the kill is still there with its result, and the running one resumes and succeeds.
#[tokio::test]
async fn kill_9_mid_job_loses_no_finished_job_and_keeps_the_store_intact() {
    let client = reqwest::Client::new();
    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(dir.path(), &[]).await;
    let small = json!({"trajectory": {"v": vec![1.0; 50], "theta": vec![0.01; 50]}, "runs": 2000, "seed": 5});
    let res: Value = client.post(server.url("/v1/jobs")).json(&small).send().await.unwrap().json().await.unwrap();
    let done_path = format!("/v1/jobs/{}", res["id"].as_str().unwrap());
    let finished = wait_for_job(&client, &server.url(&done_path), 60).await;
    assert_eq!(finished["status"], "succeeded");

    let long =
        json!({"trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"), "runs": 60_000, "seed": 9, "every": 100});
    let res: Value = client.post(server.url("/v1/jobs")).json(&long).send().await.unwrap().json().await.unwrap();
    let long_path = format!("/v1/jobs/{}", res["id"].as_str().unwrap());
    let mut seen = false;
    for _ in 0..2000 {
        let j: Value = client.get(server.url(&long_path)).send().await.unwrap().json().await.unwrap();
        if j["status"] == "running" && j["progress"]["runs_done"].as_u64().unwrap() > 0 {
            seen = true;
            break;
        }
        assert_ne!(j["status"], "succeeded", "too quick to kill");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    assert!(seen, "no checkpoint seen");
    server.kill();

    {
        let conn = rusqlite::Connection::open(dir.path().join("jobs.sqlite3")).unwrap();
        let check: String = conn.query_row("PRAGMA integrity_check", [], |r| r.get(0)).unwrap();
        assert_eq!(check, "ok");
        let (status, has_result): (String, bool) = conn
            .query_row(
                "SELECT status, result IS NOT NULL FROM jobs WHERE id = ?1",
                [finished["id"].as_str().unwrap()],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .unwrap();
        assert_eq!((status.as_str(), has_result), ("succeeded", true));
    }

    let server = ServerProcess::start(dir.path(), &[]).await;
    let again: Value = client.get(server.url(&done_path)).send().await.unwrap().json().await.unwrap();
    assert_eq!(again["result"], finished["result"], "the finished job's result survived");
    let resumed = wait_for_job(&client, &server.url(&long_path), 240).await;
    assert_eq!(resumed["status"], "succeeded", "{resumed}");
}
