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
    malformed_job_requests(crate::helpers::Backend::Sqlite).await;
}

/// The same corpus on the PostgreSQL store, whose text cannot hold the NUL of `/v1/jobs/%00`.
#[tokio::test]
async fn malformed_job_requests_get_4xx_problems_never_5xx_on_postgres() {
    malformed_job_requests(crate::helpers::Backend::Postgres).await;
}

async fn malformed_job_requests(backend: crate::helpers::Backend) {
    let Some(app) = crate::helpers::spawn_app_on(backend, |c| c.max_body_bytes = 32 * 1024 * 1024).await else {
        return;
    };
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
        let _ = driftcast::api::extract::parse_json::<driftcast::wire::PredictionRequest>(&bytes);
        let _ = driftcast::api::extract::parse_json::<driftcast::wire::JobRequest>(&bytes);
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
        let _ = driftcast::api::extract::parse_json::<driftcast::wire::PredictionRequest>(&bytes);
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
        let request: driftcast::wire::PredictionRequest =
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

// ---- issue 12: denial of service, SSRF, bounded resources (one test per finding) ----

/// The latency of one `/healthz` (panics if it fails).
async fn healthz_latency(client: &reqwest::Client, base: &str) -> std::time::Duration {
    let t0 = std::time::Instant::now();
    let r = client.get(format!("{base}/healthz")).send().await.expect("healthz");
    assert_eq!(r.status(), 200);
    t0.elapsed()
}

/// Finding 1: a batch of distinct steps with an alert that never fires paid one full-horizon
/// forecast per report (1,000 × 100,000 model steps on the runtime). Now only the batch's last
/// moments carry the forecast (one forecast per message), and it is the same forecast a single
/// step message gives.
#[tokio::test]
async fn a_batch_with_an_alert_pays_for_one_forecast_not_one_per_report() {
    let app = spawn_app_with(|_| {}).await;
    let mut c = crate::ws::WsClient::stream(&app).await;
    c.start("forecast-dos", json!({"report_every": 1, "alert": {"radius_m": 1.0e6}})).await;
    let n = 3000;
    let theta: Vec<f64> = (0..n).map(|i| 1e-4 * i as f64).collect();
    let batch = json!({"type": "steps", "first_seq": 1, "v": vec![1.0; n], "theta": theta});
    let base = format!("http://{}", app.addr);
    let client = reqwest::Client::new();
    c.send(&batch).await;
    let mut moments = Vec::new();
    while moments.len() < n {
        let m = c.recv().await;
        assert_eq!(m["type"], "moments", "{m}");
        moments.push(m);
    }
    // The health probe answers promptly right after (it queued behind the batch before).
    let latency = healthz_latency(&client, &base).await;
    assert!(latency < std::time::Duration::from_secs(2), "healthz took {latency:?}");
    for m in &moments[..n - 1] {
        assert!(m.get("forecast_step").is_none(), "an intermediate report carries a forecast: {m}");
    }
    let last = &moments[n - 1];
    assert_eq!(last["seq"], n as u64);
    assert!(last.get("forecast_step").is_some_and(Value::is_null), "radius never reached: {last}");
    // A single step message still carries the forecast.
    c.send(&json!({"type": "step", "seq": n + 1, "v": 1.0, "theta": 0.0})).await;
    let m = c.recv().await;
    assert!(m.get("forecast_step").is_some_and(Value::is_null), "{m}");
    app.stop().await;
}

/// Send raw bytes on a fresh TCP connection and read what comes back within `wait` (the
/// bytes read so far if the server does not close).
async fn raw_exchange(addr: std::net::SocketAddr, head: &[u8], wait: std::time::Duration) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(head).await.unwrap();
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(wait, async {
        let mut chunk = [0u8; 4096];
        loop {
            match s.read(&mut chunk).await {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    buf.extend_from_slice(&chunk[..n]);
                    if buf.windows(4).any(|w| w == b"\r\n\r\n") {
                        break;
                    }
                }
            }
        }
    })
    .await;
    String::from_utf8_lossy(&buf).into_owned()
}

/// Finding 3: an `Upgrade: websocket` header on a plain POST skipped the request timeout,
/// so a trickled body held the request forever. Now it times out like any other.
#[tokio::test]
async fn an_upgrade_header_on_a_plain_post_does_not_skip_the_timeout() {
    let app = spawn_app_with(|c| c.request_timeout_s = 1).await;
    let head = b"POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
        Connection: Upgrade\r\nUpgrade: websocket\r\nContent-Length: 1000\r\n\r\n{\"trajectory\":";
    let reply = raw_exchange(app.addr, head, std::time::Duration::from_secs(8)).await;
    assert!(reply.starts_with("HTTP/1.1 408"), "no timeout: {reply:?}");
    app.stop().await;
}

/// Finding 8: every distinct HTTP method became a metric label (5,000 random methods grew
/// `/metrics` to 104 MB). Unknown methods are `method="other"` now.
#[tokio::test]
async fn random_http_methods_do_not_grow_the_metric_labels() {
    let app = spawn_app_with(|_| {}).await;
    for i in 0..20 {
        let name = format!("X{i}{}", "Q".repeat(300));
        let method = reqwest::Method::from_bytes(name.as_bytes()).unwrap();
        let r = app.client.request(method, app.url("/v1/predictions")).send().await.unwrap();
        assert!(r.status().is_client_error(), "{}", r.status());
    }
    let text = app.client.get(app.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(!text.contains("QQQQ"), "a raw method is a label");
    assert!(text.contains(r#"method="other""#), "unknown methods are counted as other");
    app.stop().await;
}

/// A local HTTP server answering every request with `reply`; counts the requests it got.
async fn counting_server(reply: String) -> (std::net::SocketAddr, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let hits = std::sync::Arc::new(AtomicUsize::new(0));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let counter = hits.clone();
    tokio::spawn(async move {
        while let Ok((mut s, _)) = listener.accept().await {
            counter.fetch_add(1, Ordering::SeqCst);
            let reply = reply.clone();
            tokio::spawn(async move {
                let mut buf = vec![0u8; 65536];
                let _ = tokio::time::timeout(std::time::Duration::from_millis(500), s.read(&mut buf)).await;
                let _ = s.write_all(reply.as_bytes()).await;
                let _ = s.shutdown().await;
            });
        }
    });
    (addr, hits)
}

fn small_job() -> Value {
    json!({"trajectory": {"v": [1.0, 1.0, 1.0], "theta": [0.0, 0.01, 0.02]}, "runs": 100, "seed": 1})
}

/// Finding 4: an allowed host answering 302/307 made the server call another (here: a
/// `localhost` port); and a name resolving to loopback was reached. Neither happens now.
#[tokio::test]
async fn callbacks_follow_no_redirect_and_reach_no_private_name() {
    use std::sync::atomic::Ordering;
    let ok = "HTTP/1.1 200 OK\r\ncontent-length: 0\r\nconnection: close\r\n\r\n".to_owned();
    let (inner, inner_hits) = counting_server(ok.clone()).await;
    let redirect = format!(
        "HTTP/1.1 307 Temporary Redirect\r\nlocation: http://localhost:{}/stolen\r\ncontent-length: 0\r\nconnection: close\r\n\r\n",
        inner.port()
    );
    let (outer, outer_hits) = counting_server(redirect).await;
    let app = spawn_app_with(|c| c.callback_allow_hosts = vec!["127.0.0.1".into(), "localhost".into()]).await;
    for url in [format!("http://127.0.0.1:{}/hook", outer.port()), format!("http://localhost:{}/hook", inner.port())] {
        let mut body = small_job();
        body["callback_url"] = json!(url);
        let res = app.post_json("/v1/jobs", &body).await;
        assert_eq!(res.status(), 202);
        let id = res.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned();
        wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{id}")), 30).await;
    }
    // The allowed IP literal got its callback (once: a redirect is not retried)...
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while outer_hits.load(Ordering::SeqCst) == 0 && std::time::Instant::now() < deadline {
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    tokio::time::sleep(std::time::Duration::from_secs(2)).await;
    assert_eq!(outer_hits.load(Ordering::SeqCst), 1, "the allowed host is called once");
    // ...and neither the redirect target nor the loopback name was reached.
    assert_eq!(inner_hits.load(Ordering::SeqCst), 0, "a redirect or a private name was followed");
    app.stop().await;
}

/// Finding 12: of concurrent submissions refused with 429, some left `failed` rows ("the job
/// queue was full") the client never learned of. A refused job leaves no row.
#[tokio::test]
async fn refused_submissions_leave_no_rows() {
    let app = spawn_app_with(|c| {
        c.job_queue = 2;
        c.job_concurrency = 1;
    })
    .await;
    let mut big = small_job();
    big["runs"] = json!(200_000);
    big["trajectory"] = json!({"v": vec![1.0; 2000], "theta": vec![0.001; 2000]});
    let mut tasks = Vec::new();
    for _ in 0..40 {
        let (client, url, body) = (app.client.clone(), app.url("/v1/jobs"), big.clone());
        tasks.push(tokio::spawn(async move {
            let res = client.post(url).json(&body).send().await.unwrap();
            let status = res.status().as_u16();
            let v: Value = res.json().await.unwrap();
            (status, v["id"].as_str().map(str::to_owned))
        }));
    }
    let mut accepted = std::collections::HashSet::new();
    let mut refused = 0;
    for t in tasks {
        match t.await.unwrap() {
            (202, Some(id)) => {
                accepted.insert(id);
            }
            (429, _) => refused += 1,
            other => panic!("unexpected {other:?}"),
        }
    }
    assert!(refused > 0, "the queue of 2 refused none of 40");
    let page: Value = app.client.get(app.url("/v1/jobs?limit=100")).send().await.unwrap().json().await.unwrap();
    let listed: std::collections::HashSet<String> =
        page["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_owned()).collect();
    assert_eq!(listed, accepted, "rows the clients were never told of");
    app.stop().await;
}

/// A job whose stored request is about `steps` × 40 bytes.
fn job_of(steps: usize) -> Value {
    let theta: Vec<f64> = (0..steps).map(|i| 1e-3 * (i % 97) as f64 + 1e-9 * i as f64).collect();
    json!({"trajectory": {"v": vec![1.2345678901; steps], "theta": theta}, "runs": 100, "seed": 3})
}

async fn server_result(dir: &std::path::Path) -> Result<(), String> {
    let mut config = driftcast::config::ServeConfig::defaults();
    config.data_dir = dir.to_path_buf();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    // A healthy store starts and serves: stop it at once.
    driftcast::server::run(listener, config, async {}).await.map_err(|e| e.to_string())
}

/// Finding 9: a store truncated to 0 bytes came up empty and ready (every job gone, nothing
/// logged); one with garbage in the middle came up ready and failed every read. Both are
/// refused at start now, with what to do.
#[tokio::test]
async fn a_damaged_store_is_refused_at_start() {
    for damage in ["truncate", "garbage"] {
        let app = spawn_app_with(|_| {}).await;
        for _ in 0..6 {
            let res = app.post_json("/v1/jobs", &job_of(3000)).await;
            assert_eq!(res.status(), 202);
            let id = res.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned();
            wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{id}")), 60).await;
        }
        let dir = app.data_path().to_path_buf();
        let keep = tempfile::tempdir().unwrap();
        let copy = keep.path().join("data");
        // Copied while the server idles (every job ended): its folder goes with it on stop.
        std::fs::create_dir(&copy).unwrap();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), copy.join(entry.file_name())).unwrap();
        }
        app.stop().await;
        let file = copy.join("jobs.sqlite3");
        // Fold the write-ahead log into the file, so that the damage below hits the only copy.
        let conn = rusqlite::Connection::open(&file).unwrap();
        conn.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(())).unwrap();
        conn.pragma_update(None, "journal_mode", "DELETE").unwrap();
        drop(conn);
        // Intact, it starts (on a second copy: a started server keeps its file open).
        let intact = keep.path().join("intact");
        std::fs::create_dir(&intact).unwrap();
        for name in ["jobs.sqlite3", "jobs.sqlite3.held"] {
            std::fs::copy(copy.join(name), intact.join(name)).unwrap();
        }
        assert_eq!(server_result(&intact).await, Ok(()), "the intact store starts");
        let len = std::fs::metadata(&file).unwrap().len();
        assert!(len > 8 * 4096, "{len} bytes");
        match damage {
            "truncate" => std::fs::write(&file, b"").unwrap(),
            _ => {
                use std::io::{Seek, SeekFrom, Write};
                let mut f = std::fs::OpenOptions::new().write(true).open(&file).unwrap();
                f.seek(SeekFrom::Start(4096)).unwrap();
                f.write_all(&[0xA5u8; 3 * 4096]).unwrap();
            }
        }
        let err = server_result(&copy).await.expect_err(damage);
        assert!(err.contains("damaged") && err.contains("backup"), "{damage}: {err}");
    }
}

/// Finding 10: on a full disk submissions got a generic 500 and `/readyz` stayed 200. Now a
/// job that cannot be stored is a 507 problem (and leaves no row), and readiness turns 503.
/// The full disk is SQLite's page limit (`--store-max-bytes`), which fails writes the same way.
#[tokio::test]
async fn a_full_store_answers_507_and_turns_unready() {
    let app = spawn_app_with(|c| {
        c.store_max_bytes = Some(600 * 1024);
        c.job_queue = 64;
        c.job_concurrency = 1;
    })
    .await;
    assert_eq!(app.client.get(app.url("/readyz")).send().await.unwrap().status(), 200);
    // One long job holds the only worker, so the accepted jobs stay queued: a job finishing
    // would drop its checkpoint and free pages, and readiness would rightly come back.
    let blocker = json!({
        "trajectory": {"v": vec![1.0; 10_000], "theta": vec![0.001; 10_000]},
        "runs": 1_000_000, "seed": 7, "every": 1000
    });
    let blocker = app.post_json("/v1/jobs", &blocker).await;
    assert_eq!(blocker.status(), 202);
    let blocker = blocker.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned();
    let mut accepted = Vec::new();
    let mut full = None;
    // Requests are stored compressed: large ones, so that a few of them fill the store.
    for _ in 0..40 {
        let res = app.post_json("/v1/jobs", &job_of(30_000)).await;
        match res.status().as_u16() {
            202 => accepted.push(res.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_owned()),
            507 => {
                assert_eq!(res.headers()["content-type"], "application/problem+json");
                full = Some(res.json::<Value>().await.unwrap());
                break;
            }
            other => panic!("{other}: {}", res.text().await.unwrap()),
        }
    }
    let full = full.expect("the store never filled");
    assert_eq!(full["status"], 507, "{full}");
    // Issue 28, finding 6: refused beside the reservations, not by a failed write, so the
    // store is still ready (a store that really cannot write is unready: `store.rs`'s
    // readiness test).
    let ready = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 200, "readiness while the store can write");
    // Every accepted job is there, and the refused one left nothing.
    let page: Value = app.client.get(app.url("/v1/jobs?limit=100")).send().await.unwrap().json().await.unwrap();
    assert_eq!(page["jobs"].as_array().unwrap().len(), accepted.len() + 1);
    for id in &accepted {
        let r = app.client.get(app.url(&format!("/v1/jobs/{id}"))).send().await.unwrap();
        assert_eq!(r.status(), 200);
    }
    app.client.post(app.url(&format!("/v1/jobs/{blocker}/cancel"))).send().await.unwrap();
    app.stop().await;
}

/// Finding 13: a stream step whose moments overflow (`v = 1e308`) was applied, and replies
/// carried `var_x: null`. It is refused now, naming the field, and nothing of it applies.
#[tokio::test]
async fn stream_steps_whose_moments_overflow_are_refused() {
    let app = spawn_app_with(|_| {}).await;
    let mut c = crate::ws::WsClient::stream(&app).await;
    c.start("overflow", json!({"alert": {"radius_m": 5.0}})).await;
    c.send(&json!({"type": "step", "seq": 1, "v": 1e308, "theta": 0.0})).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/v")), "{e}");
    c.send(&json!({"type": "steps", "first_seq": 1, "v": [1.0, 1e308], "theta": [0.0, 0.0]})).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/v/1")), "{e}");
    // Nothing applied: seq 1 is still next, and the moments are numbers.
    c.send(&json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0})).await;
    let m = c.recv().await;
    assert_eq!(m["seq"], 1, "{m}");
    assert!(m["models"]["exact"]["var_x"].is_f64(), "{m}");
    app.stop().await;
}

/// Finding 15 (the smaller ones): a 256-byte path segment was a 500; a gzip body was parsed
/// as plain JSON; an over-limit Content-Length was read before the 413; bad `/v1/jobs` query
/// parameters were titled "Malformed JSON".
#[tokio::test]
async fn smaller_refusals_are_the_right_4xx() {
    let app = spawn_app_with(|c| c.max_body_bytes = 1024).await;
    let long = format!("/{}", "a".repeat(300));
    let r = app.client.get(app.url(&long)).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = app
        .client
        .post(app.url("/v1/predictions"))
        .header("content-type", "application/json")
        .header("content-encoding", "gzip")
        .body(vec![0x1f, 0x8b, 8, 0, 0, 0, 0, 0])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
    // 413 before the body: the server answers though not a byte of the body is sent.
    let head =
        b"POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 999999\r\n\r\n";
    let reply = raw_exchange(app.addr, head, std::time::Duration::from_secs(5)).await;
    assert!(reply.starts_with("HTTP/1.1 413"), "{reply:?}");
    let r = app.client.get(app.url("/v1/jobs?limit=abc")).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["title"], "Bad query parameter", "{p}");
    assert_eq!(p["errors"][0]["pointer"], "/limit", "{p}");
    app.stop().await;
}

/// Finding 2: a connection that never completes its request head, or idles after a request,
/// was held forever. Both are closed after the header-read timeout now. At the connection cap
/// a new connection evicts the oldest one that has not sent a request (slowloris), and when
/// every slot has served a request it is told 503 instead of waiting in the backlog.
#[tokio::test]
async fn slow_or_idle_connections_are_closed_and_connections_capped() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let app = spawn_app_with(|c| {
        c.header_read_timeout_s = 1;
        c.max_connections = 4;
        // One client (this test's one address) may hold every slot: see fairness.rs for the
        // per-client budget.
        c.max_connections_per_client = Some(4);
    })
    .await;
    // Partial head: closed (hyper answers 408 or just closes) within the timeout.
    let mut partial = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    partial.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n").await.unwrap();
    let mut buf = Vec::new();
    let read = tokio::time::timeout(std::time::Duration::from_secs(5), partial.read_to_end(&mut buf)).await;
    assert!(read.is_ok(), "a partial request head was held open");
    // Idle keep-alive after a request: closed too.
    let mut idle = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut buf = Vec::new();
    let read = tokio::time::timeout(std::time::Duration::from_secs(5), idle.read_to_end(&mut buf)).await;
    assert!(read.is_ok(), "an idle keep-alive connection was held open");
    assert!(String::from_utf8_lossy(&buf).starts_with("HTTP/1.1 200"));
    // The cap: 4 silent connections hold every slot. A fifth evicts the oldest of them (held
    // partial heads must not lock real clients out: the slowloris attack) and is served.
    let mut silent = Vec::new();
    for _ in 0..4 {
        silent.push(tokio::net::TcpStream::connect(app.addr).await.unwrap());
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let reply =
        raw_exchange(app.addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", std::time::Duration::from_secs(3)).await;
    assert!(reply.starts_with("HTTP/1.1 200"), "a newcomer at the cap of silent connections: {reply:?}");
    let mut buf = Vec::new();
    let closed = tokio::time::timeout(std::time::Duration::from_millis(500), silent[0].read_to_end(&mut buf)).await;
    assert!(closed.is_ok(), "the oldest silent connection was not the one evicted");
    drop(silent);
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    // 4 connections that have each been served a request and stay open idle: a fifth closes
    // the least recently used of them (issue 28, finding 8; closing a keep-alive connection
    // between requests loses nothing). Busy connections are never closed, and a newcomer that
    // finds every slot busy is told 503 (fairness.rs).
    let mut served = Vec::new();
    for _ in 0..4 {
        let mut c = tokio::net::TcpStream::connect(app.addr).await.unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
        let mut head = [0u8; 12];
        c.read_exact(&mut head).await.unwrap();
        assert_eq!(&head, b"HTTP/1.1 200");
        served.push(c);
    }
    let reply =
        raw_exchange(app.addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", std::time::Duration::from_secs(3)).await;
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply:?}");
    let mut buf = Vec::new();
    let closed = tokio::time::timeout(std::time::Duration::from_millis(500), served[0].read_to_end(&mut buf)).await;
    assert!(closed.is_ok(), "the least recently used idle connection was not the one closed");
    drop(served);
    // Freed by the timeout, the server serves again.
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    assert_eq!(app.client.get(app.url("/healthz")).send().await.unwrap().status(), 200);
    app.stop().await;
}

/// Finding 15: start-then-disconnect connections filled `--stream-max-sessions` for the whole
/// session TTL (600 s). Sessions that never received a step expire after 10 s now, while a
/// session with steps keeps its TTL.
#[tokio::test]
async fn sessions_without_steps_expire_quickly() {
    let app = spawn_app_with(|c| c.stream_max_sessions = 3).await;
    let mut kept = crate::ws::WsClient::stream(&app).await;
    kept.start("kept", json!({})).await;
    kept.send(&json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0})).await;
    kept.recv().await;
    drop(kept);
    for i in 0..2 {
        let mut c = crate::ws::WsClient::stream(&app).await;
        c.start(&format!("empty-{i}"), json!({})).await;
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let mut real = crate::ws::WsClient::stream(&app).await;
    real.send(&json!({"type": "start", "vehicle_id": "real"})).await;
    assert_eq!(real.recv().await["code"], "too_many_sessions");
    tokio::time::sleep(driftcast::stream::registry::EMPTY_SESSION_TTL + std::time::Duration::from_millis(500)).await;
    let mut real = crate::ws::WsClient::stream(&app).await;
    real.start("real", json!({})).await;
    // The session with a step is still resumable.
    let mut again = crate::ws::WsClient::stream(&app).await;
    let started = again.start("kept", json!({})).await;
    assert_eq!((started["resumed"].as_bool(), started["seq"].as_u64()), (Some(true), Some(1)));
    app.stop().await;
}

/// Finding 14: serde read positional arrays as structs: `"noise": [0.5, 0.1]` acted as
/// `{"sigma_v": 0.5, "sigma_theta": 0.1}`, `"trajectory": [[1], [0], …]` was a prediction, a
/// stream `start` took `"alert": [5]`. Only JSON objects are objects now, at every level.
#[tokio::test]
async fn positional_arrays_are_not_objects() {
    let app = spawn_app_with(|_| {}).await;
    let traj = json!({"v": [1.0, 1.0], "theta": [0.0, 0.1]});
    for (body, pointer) in [
        (json!({"trajectory": traj, "noise": [0.5, 0.1]}), "/noise"),
        (json!({"trajectory": [[1], [0], null, null, null, null, null, null, null, null]}), "/trajectory"),
        (json!({"trajectory": {"steps": [[1, 0]]}}), "/trajectory/steps/0"),
    ] {
        for path in ["/v1/predictions", "/v1/jobs"] {
            let res = app.post_json(path, &body).await;
            assert!(res.status().is_client_error(), "{path} {body}: {}", res.status());
            let p: Value = res.json().await.unwrap();
            assert_eq!(p["errors"][0]["pointer"], pointer, "{path} {body}: {p}");
        }
    }
    let mut c = crate::ws::WsClient::stream(&app).await;
    c.send(&json!({"type": "start", "vehicle_id": "arr", "alert": [5]})).await;
    let e = c.recv().await;
    assert_eq!((e["type"].as_str(), e["field"].as_str()), (Some("error"), Some("/alert")), "{e}");
    app.stop().await;
}

/// Finding 6: nothing was ever deleted, and a listing read every row's request, checkpoint and
/// result. An ended job can be deleted now (a running one is cancelled by `DELETE`, or by
/// `POST …/cancel`), ended jobs expire after `--job-retention`, and `/metrics` has the store's
/// size.
#[tokio::test]
async fn ended_jobs_can_be_deleted_and_expire() {
    let app = spawn_app_with(|c| c.job_retention_s = 2).await;
    let mut ids = Vec::new();
    for _ in 0..2 {
        let res: Value = app.post_json("/v1/jobs", &small_job()).await.json().await.unwrap();
        let id = res["id"].as_str().unwrap().to_owned();
        wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{id}")), 30).await;
        ids.push(id);
    }
    let r = app.client.post(app.url(&format!("/v1/jobs/{}/cancel", ids[0]))).send().await.unwrap();
    assert_eq!(r.status(), 409, "an ended job cannot be cancelled");
    let r = app.client.delete(app.url(&format!("/v1/jobs/{}", ids[0]))).send().await.unwrap();
    assert_eq!(r.status(), 204);
    let r = app.client.get(app.url(&format!("/v1/jobs/{}", ids[0]))).send().await.unwrap();
    assert_eq!(r.status(), 404);
    let metrics = app.client.get(app.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("driftcast_job_store_bytes "), "store size in /metrics");
    // The retention (2 s) removes the other one.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(15);
    loop {
        let r = app.client.get(app.url(&format!("/v1/jobs/{}", ids[1]))).send().await.unwrap();
        if r.status() == 404 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the ended job outlived its retention");
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    }
    app.stop().await;
}

/// Finding 5: predictions amplify memory ~50× (a 6.5 MB body peaked at 344 MB) with no bound
/// on how many run at once, and their responses were compressed on the runtime. Each now
/// reserves 32 × its body from `--prediction-memory-budget-bytes` before its body is read
/// (503 + Retry-After when spent, released once the response is sent), and large responses
/// are gzipped by the handler off the runtime.
#[tokio::test]
async fn predictions_reserve_memory_and_compress_off_the_runtime() {
    use tokio::io::AsyncWriteExt;
    let app = spawn_app_with(|c| c.prediction_memory_budget_bytes = 64 << 20).await;
    // A trickled 2 MiB body reserves the 64 MiB budget less the small requests' eighth while
    // it is in flight: a second large request is refused, a small one is not (the attack run
    // had 72 of 100 small predictions refused beside four heavy ones).
    let trickle = || async {
        let mut slow = tokio::net::TcpStream::connect(app.addr).await.unwrap();
        slow.write_all(b"POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 2097152\r\n\r\n{\"trajectory\":").await.unwrap();
        slow
    };
    let slow = trickle().await;
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let small = json!({"trajectory": {"v": [1.0, 1.0], "theta": [0.0, 0.1]}});
    let r = app.post_json("/v1/predictions", &small).await;
    assert_eq!(r.status(), 200, "a small prediction beside a heavy one");
    let large = "x".repeat(600 << 10);
    let r = app
        .client
        .post(app.url("/v1/predictions"))
        .header("content-type", "application/json")
        .body(large.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503, "the budget for large requests is spent");
    assert_eq!(r.headers()["retry-after"], "1");
    drop(slow);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let r = app
        .client
        .post(app.url("/v1/predictions"))
        .header("content-type", "application/json")
        .body(large)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422, "released when the request ended: read (and refused as not a trajectory)");
    // A large response comes gzipped (by the handler), and decodes to the prediction.
    let n = 20_000;
    let big = json!({"trajectory": {"v": vec![1.0; n], "theta": vec![0.001; n]}});
    let r =
        app.client.post(app.url("/v1/predictions")).header("accept-encoding", "gzip").json(&big).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-encoding"], "gzip");
    let bytes = r.bytes().await.unwrap();
    let mut text = String::new();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(&bytes[..]), &mut text).unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["step"].as_array().unwrap().len(), n);
    app.stop().await;
}

/// Finding 15: a vehicle named `events` could not be fetched (the fleet socket's route).
#[tokio::test]
async fn a_vehicle_named_events_can_be_fetched() {
    let app = spawn_app_with(|_| {}).await;
    let r = app.client.get(app.url("/v1/vehicles/events")).send().await.unwrap();
    assert_eq!(r.status(), 426, "no such vehicle: still the socket's route");
    let mut c = crate::ws::WsClient::stream(&app).await;
    c.start("events", json!({})).await;
    let r = app.client.get(app.url("/v1/vehicles/events")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["vehicle_id"], "events", "{v}");
    app.stop().await;
}

/// Finding 15: replies were lost when a client sent close right after its last message: the
/// reader took the close while the writer still had replies queued, and a socket that has
/// received a close can send nothing but its own. Every reply to a message read before the
/// close now goes out before the close.
#[tokio::test]
async fn replies_are_flushed_before_a_client_close() {
    let app = spawn_app_with(|_| {}).await;
    for round in 0..3 {
        let mut c = crate::ws::WsClient::stream(&app).await;
        c.start(&format!("flush-{round}"), json!({"report_every": 1})).await;
        let n = 2_000;
        c.send(&json!({"type": "steps", "first_seq": 1, "v": vec![1.0; n], "theta": vec![0.001; n]})).await;
        futures_util::SinkExt::close(&mut c.ws).await.expect("send close");
        let mut last = 0;
        let end = loop {
            match c.next_event().await {
                crate::ws::Event::Json(m) => {
                    assert_eq!(m["type"], "moments", "{m}");
                    last = m["seq"].as_u64().unwrap();
                }
                other => break other,
            }
        };
        assert_eq!(last, n as u64, "round {round}: replies lost before {end:?}");
    }
    app.stop().await;
}

/// This process's resident memory, in bytes (Linux).
fn rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

/// A job request of `steps` steps, written as text (a `serde_json::Value` of millions of
/// numbers would itself take hundreds of MB in the test).
fn big_job_body(steps: usize) -> String {
    let ones = vec!["1.0"; steps].join(",");
    let turns = vec!["0.001"; steps].join(",");
    format!(
        r#"{{"trajectory":{{"v":[{ones}],"theta":[{turns}]}},"noise":{{"sigma_v":0.01,"sigma_theta":0.0005}},"runs":2,"seed":1,"every":100000}}"#
    )
}

/// Issue 12, job queue memory: each waiting job held its whole parsed spec in memory (a
/// 2 M-step job is 48 MB of vectors; a queue of 16 at 5 M steps is GBs). The queue holds ids
/// now and a worker reads the spec from the store when it takes the job up: queueing six
/// 2 M-step jobs (288 MB of specs) behind a running one leaves the process's memory about
/// where it was, and they still run.
#[tokio::test]
async fn queued_jobs_do_not_hold_their_specs_in_memory() {
    let app = spawn_app_with(|_| {}).await;
    let v = vec![1.0; 10_000];
    let blocker = json!({
        "trajectory": {"v": v, "theta": vec![0.001; 10_000]},
        "noise": {"sigma_v": 0.01, "sigma_theta": 0.0005},
        "runs": 1_000_000, "seed": 7, "every": 1000
    });
    let blocker: Value = app.post_json("/v1/jobs", &blocker).await.json().await.unwrap();
    let body = big_job_body(2_000_000);
    let post = |body: String| {
        app.client.post(app.url("/v1/jobs")).header("content-type", "application/json").body(body).send()
    };
    // Warm up the allocator with one submission of the same size, then measure.
    let warm: Value = post(body.clone()).await.unwrap().json().await.unwrap();
    let before = rss_bytes();
    let mut ids = vec![warm["id"].as_str().unwrap().to_owned()];
    for _ in 0..6 {
        let r = post(body.clone()).await.unwrap();
        assert_eq!(r.status(), 202);
        let v: Value = r.json().await.unwrap();
        ids.push(v["id"].as_str().unwrap().to_owned());
    }
    let grown = rss_bytes().saturating_sub(before);
    assert!(grown < 120 << 20, "six queued 2 M-step jobs grew the process by {} MB", grown >> 20);
    // Still runnable: stop the blocker, and the queued jobs run from what the store holds.
    let id = blocker["id"].as_str().unwrap();
    app.client.post(app.url(&format!("/v1/jobs/{id}/cancel"))).send().await.unwrap();
    let done = wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{}", ids[0])), 120).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    app.stop().await;
}
