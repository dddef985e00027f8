//! Running behind a gateway: configuration, metrics, CORS, request ids in the logs, client
//! addresses, timeouts and optional bearer-key auth.

use std::io::{BufRead, Read, Write};
use std::time::Duration;

use futures_util::StreamExt;
use serde_json::{json, Value};

use crate::helpers::{kitti_trajectory, spawn_app, spawn_app_with, ServerProcess};

const PROBLEM: &str = "application/problem+json";

fn content_type(res: &reqwest::Response) -> String {
    res.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_owned()
}

#[test]
fn help_documents_every_environment_variable() {
    use clap::CommandFactory;
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_driftcast")).arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    let mut vars: Vec<String> = driftcast::cli::Cli::command()
        .get_arguments()
        .filter_map(|a| a.get_env().map(|e| e.to_string_lossy().into_owned()))
        .collect();
    for required in [
        "DRIFTCAST_ADDR",
        "DRIFTCAST_DATA_DIR",
        "DRIFTCAST_LOG_FORMAT",
        "DRIFTCAST_REQUEST_TIMEOUT_S",
        "DRIFTCAST_CORS_ORIGINS",
        "DRIFTCAST_TRUST_FORWARDED_FOR",
        "DRIFTCAST_API_KEYS",
        "DRIFTCAST_API_KEYS_FILE",
        "DRIFTCAST_SHUTDOWN_DEADLINE_S",
    ] {
        assert!(vars.iter().any(|v| v == required), "{required} is not a flag's env var");
    }
    vars.sort();
    for var in &vars {
        assert!(help.contains(&format!("[env: {var}")), "`driftcast --help` does not document {var}");
    }
    // Every one also has a doc line: clap prints `--flag <VALUE>` then the doc comment.
    for arg in driftcast::cli::Cli::command().get_arguments().filter(|a| a.get_env().is_some()) {
        assert!(arg.get_help().is_some(), "--{} has no doc comment", arg.get_long().unwrap_or("?"));
    }
}

#[test]
fn api_keys_are_hidden_from_help_and_debug() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_driftcast"))
        .arg("--help")
        .env("DRIFTCAST_API_KEYS", "very-secret-key")
        .output()
        .unwrap();
    assert!(!String::from_utf8_lossy(&out.stdout).contains("very-secret-key"));
    let mut config = driftcast::config::ServeConfig::defaults();
    config.api_keys = vec![driftcast::config::ApiKey("very-secret-key".into())];
    assert!(!format!("{config:?}").contains("very-secret-key"));
}

#[tokio::test]
async fn metrics_are_prometheus_text_by_route_template() {
    let app = spawn_app().await;
    let res = app.post_json("/v1/predictions", &json!({"trajectory": {"v": [1, 1, 1], "theta": [0, 0.1, 0.2]}})).await;
    assert_eq!(res.status(), 200);
    let missing = "no-such-job-4242";
    assert_eq!(app.client.get(app.url(&format!("/v1/jobs/{missing}"))).send().await.unwrap().status(), 404);
    let res = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(content_type(&res).starts_with("text/plain"), "{}", content_type(&res));
    let text = res.text().await.unwrap();
    for needle in [
        &format!("driftcast_build_info{{version=\"{}\"}} 1", env!("CARGO_PKG_VERSION")) as &str,
        r#"driftcast_http_requests_total{method="POST",route="/v1/predictions",status="200"}"#,
        r#"driftcast_http_requests_total{method="GET",route="/v1/jobs/{id}",status="404"}"#,
        r#"driftcast_http_request_duration_seconds_bucket{method="POST",route="/v1/predictions",status="200",le="0.005"}"#,
        "driftcast_steps_ingested_total{source=\"predictions\"}",
        "driftcast_ws_sessions_open",
        "driftcast_jobs_queued",
        "driftcast_jobs_running",
        "# TYPE driftcast_http_request_duration_seconds histogram",
    ] {
        assert!(text.contains(needle), "no {needle} in\n{text}");
    }
    assert!(!text.contains(missing), "a raw URI leaked into the labels");
    let steps: f64 = text
        .lines()
        .find(|l| l.starts_with("driftcast_steps_ingested_total{source=\"predictions\"}"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(steps >= 3.0, "{steps}");
    // /metrics is in the OpenAPI document, as text/plain.
    let doc = serde_json::to_value(driftcast::api::openapi()).unwrap();
    assert!(doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"]["text/plain"].is_object(), "{doc}");
    app.stop().await;
}

#[tokio::test]
async fn open_websockets_show_in_the_gauge_and_outlive_the_request_timeout() {
    let app = spawn_app_with(|c| c.request_timeout_s = 1).await;
    let body = json!({"trajectory": kitti_trajectory("2011_09_30_drive_0033_sync"), "runs": 1_000_000, "seed": 3});
    let job: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_owned();
    let (mut ws, _) =
        tokio_tungstenite::connect_async(format!("ws://{}/v1/jobs/{id}/events", app.addr)).await.expect("upgrade");
    let metrics = app.client.get(app.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let open: f64 = metrics
        .lines()
        .find(|l| l.starts_with("driftcast_ws_sessions_open "))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
        .unwrap();
    assert!(open >= 1.0, "{metrics}");
    // Still streaming progress well after the 1 s plain-request timeout.
    let started = std::time::Instant::now();
    let mut late = 0;
    while started.elapsed() < Duration::from_millis(2500) {
        let msg =
            tokio::time::timeout(Duration::from_secs(5), ws.next()).await.expect("socket quiet").unwrap().unwrap();
        if msg.is_text() && started.elapsed() > Duration::from_millis(1300) {
            late += 1;
        }
    }
    assert!(late > 0, "no progress after the request timeout");
    app.client.delete(app.url(&format!("/v1/jobs/{id}"))).send().await.unwrap();
    app.stop().await;
}

#[tokio::test]
async fn a_slow_plain_request_times_out_with_a_408_problem() {
    let app = spawn_app_with(|c| c.request_timeout_s = 1).await;
    let addr = app.addr;
    let started = std::time::Instant::now();
    let response = tokio::task::spawn_blocking(move || {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        // Promise 100 bytes, send 10, then stall.
        s.write_all(b"POST /v1/predictions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"traject")
            .unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    })
    .await
    .unwrap();
    let elapsed = started.elapsed();
    assert!(response.starts_with("HTTP/1.1 408"), "{response}");
    assert!(response.to_ascii_lowercase().contains("content-type: application/problem+json"), "{response}");
    assert!(response.contains("request-timeout"), "{response}");
    assert!(elapsed >= Duration::from_millis(900) && elapsed < Duration::from_secs(5), "{elapsed:?}");
    app.stop().await;
}

#[tokio::test]
async fn cors_is_off_by_default_and_follows_the_configured_origins() {
    let app = spawn_app().await;
    let res = app.client.get(app.url("/healthz")).header("origin", "https://ops.example.com").send().await.unwrap();
    assert!(res.headers().get("access-control-allow-origin").is_none());
    app.stop().await;

    let app = spawn_app_with(|c| {
        c.cors_origins = vec!["https://ops.example.com".into()];
        c.api_keys = vec![driftcast::config::ApiKey("k".into())];
    })
    .await;
    let res = app.client.get(app.url("/healthz")).header("origin", "https://ops.example.com").send().await.unwrap();
    assert_eq!(res.headers()["access-control-allow-origin"], "https://ops.example.com");
    let res = app.client.get(app.url("/healthz")).header("origin", "https://evil.example").send().await.unwrap();
    assert!(res.headers().get("access-control-allow-origin").is_none());
    // A preflight needs no key, even on a protected route.
    let res = app
        .client
        .request(reqwest::Method::OPTIONS, app.url("/v1/jobs"))
        .header("origin", "https://ops.example.com")
        .header("access-control-request-method", "POST")
        .header("access-control-request-headers", "authorization,content-type")
        .send()
        .await
        .unwrap();
    assert!(res.status().is_success(), "{}", res.status());
    assert_eq!(res.headers()["access-control-allow-origin"], "https://ops.example.com");
    let allowed = res.headers()["access-control-allow-headers"].to_str().unwrap().to_ascii_lowercase();
    assert!(allowed.contains("authorization"), "{allowed}");
    // Error responses carry CORS headers too, so a browser can read the problem.
    let res = app.client.get(app.url("/v1/jobs")).header("origin", "https://ops.example.com").send().await.unwrap();
    assert_eq!(res.status(), 401);
    assert_eq!(res.headers()["access-control-allow-origin"], "https://ops.example.com");
    app.stop().await;
}

#[tokio::test]
async fn request_ids_are_echoed_or_generated() {
    let app = spawn_app().await;
    let res = app.client.get(app.url("/healthz")).header("x-request-id", "abc-123").send().await.unwrap();
    assert_eq!(res.headers()["x-request-id"], "abc-123");
    let res = app.client.get(app.url("/nowhere")).send().await.unwrap();
    assert_eq!(res.status(), 404);
    let id = res.headers()["x-request-id"].to_str().unwrap();
    assert_eq!(id.len(), 36, "a UUID: {id}");
    app.stop().await;
}

#[tokio::test]
async fn api_keys_guard_jobs_and_streams_but_not_probes_docs_or_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("keys");
    std::fs::write(&file, "# ops team\nfile-key-2\n\n").unwrap();
    let app = spawn_app_with(|c| {
        c.api_keys = vec![driftcast::config::ApiKey("key-one".into())];
        c.api_keys_file = Some(file.clone());
    })
    .await;
    let get = |path: &str, auth: Option<&str>| {
        let mut req = app.client.get(app.url(path));
        if let Some(a) = auth {
            req = req.header("authorization", a);
        }
        req.send()
    };
    let res = get("/v1/jobs", None).await.unwrap();
    assert_eq!(res.status(), 401);
    assert_eq!(content_type(&res), PROBLEM);
    assert!(res.headers()["www-authenticate"].to_str().unwrap().starts_with("Bearer"));
    for wrong in ["Bearer key-on", "Bearer key-one-", "Basic a2V5LW9uZQ==", "Bearer file-key", "Bearer "] {
        let res = get("/v1/jobs", Some(wrong)).await.unwrap();
        assert!(matches!(res.status().as_u16(), 401 | 403), "{wrong}: {}", res.status());
        assert!(res.headers()["www-authenticate"].to_str().unwrap().starts_with("Bearer"));
        assert_eq!(content_type(&res), PROBLEM);
    }
    assert_eq!(get("/v1/jobs", Some("Bearer key-on")).await.unwrap().status(), 403);
    assert_eq!(get("/v1/jobs", Some("Bearer key-one")).await.unwrap().status(), 200);
    assert_eq!(get("/v1/jobs", Some("bearer file-key-2")).await.unwrap().status(), 200);
    assert_eq!(get("/v1/jobs/some-id", None).await.unwrap().status(), 401);
    assert_eq!(get("/v1/jobs/some-id", Some("Bearer key-one")).await.unwrap().status(), 404);
    // Future stream routes are covered by prefix, before they exist.
    assert_eq!(get("/v1/stream", None).await.unwrap().status(), 401);
    assert_eq!(get("/v1/vehicles/7", None).await.unwrap().status(), 401);
    let res = app
        .client
        .post(app.url("/v1/jobs"))
        .json(&json!({"trajectory": {"v": [1], "theta": [0]}, "runs": 100}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 401);
    // A WebSocket upgrade without a key is refused before the upgrade.
    match tokio_tungstenite::connect_async(format!("ws://{}/v1/jobs/x/events", app.addr)).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(res)) => assert_eq!(res.status(), 401),
        other => panic!("upgrade without a key: {other:?}"),
    }
    for open in ["/healthz", "/readyz", "/metrics", "/openapi.json", "/docs/"] {
        assert_eq!(get(open, None).await.unwrap().status(), 200, "{open}");
    }
    let res = app.post_json("/v1/predictions", &json!({"trajectory": {"v": [1], "theta": [0]}})).await;
    assert_eq!(res.status(), 200);
    app.stop().await;
}

/// The real binary with JSON logs: every line of a request's span has its request id and the
/// forwarded client address, the response line has the latency, and keys never appear.
#[tokio::test]
async fn json_logs_carry_the_request_id_and_never_a_key() {
    let dir = tempfile::tempdir().unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_driftcast"))
        .arg("serve")
        .env("DRIFTCAST_ADDR", format!("127.0.0.1:{port}"))
        .env("DRIFTCAST_DATA_DIR", dir.path())
        .env("DRIFTCAST_LOG_FORMAT", "json")
        .env("DRIFTCAST_TRUST_FORWARDED_FOR", "true")
        .env("DRIFTCAST_API_KEYS", "sekrit-key-123")
        .env("RUST_LOG", "debug,hyper=info,h2=info")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let lines =
        std::thread::spawn(move || std::io::BufReader::new(stdout).lines().map_while(Result::ok).collect::<Vec<_>>());
    let client = reqwest::Client::new();
    let base = format!("http://127.0.0.1:{port}");
    for _ in 0..200 {
        if client.get(format!("{base}/healthz")).send().await.is_ok() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let res = client
        .post(format!("{base}/v1/predictions"))
        .header("x-request-id", "req-abc-123")
        .header("x-forwarded-for", "203.0.113.9, 10.1.1.1")
        .json(&json!({"trajectory": {"v": [1, 1], "theta": [0, 0.1]}}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    for auth in ["Bearer sekrit-key-123", "Bearer sekrit-key-12"] {
        client
            .get(format!("{base}/v1/jobs"))
            .header("authorization", auth)
            .header("x-request-id", "req-auth")
            .send()
            .await
            .unwrap();
    }
    let mut server = ServerProcess { child, base };
    assert!(server.terminate().success());
    let lines = lines.join().unwrap();
    let parsed: Vec<Value> =
        lines.iter().map(|l| serde_json::from_str(l).unwrap_or_else(|_| panic!("not JSON: {l}"))).collect();
    let ours: Vec<&Value> = parsed.iter().filter(|v| v["span"]["request_id"] == "req-abc-123").collect();
    assert!(ours.len() >= 2, "request and response lines expected:\n{}", lines.join("\n"));
    for line in &ours {
        assert_eq!(line["span"]["client_ip"], "203.0.113.9", "{line}");
        assert_eq!(line["span"]["route"], "/v1/predictions", "{line}");
    }
    let response_line =
        ours.iter().find(|l| l["fields"]["message"] == "finished processing request").expect("response line");
    assert!(response_line["fields"]["latency"].is_string(), "{response_line}");
    assert_eq!(response_line["fields"]["status"], 200);
    // Every line logged inside a request span names its request.
    for line in parsed.iter().filter(|v| v["span"]["name"] == "request") {
        assert!(line["span"]["request_id"].as_str().is_some_and(|s| !s.is_empty()), "{line}");
    }
    assert!(!lines.iter().any(|l| l.contains("sekrit-key")), "a key reached the logs");
}
