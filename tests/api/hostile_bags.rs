//! Issue 28, findings 1–4, against the real server: the hostile bags (built by
//! `core/tests/support/crafted.rs`) on all eight bag entry points — raw and multipart on
//! predictions, jobs, calibrations and evaluations, and `POST /v1/bags/topics` — are each a 422
//! problem naming no trajectory field, and the server stays up; topic lists are capped; the CLI
//! refuses the same file with a message and an exit code, not an abort.

#[path = "../../core/tests/support/crafted.rs"]
mod crafted;

use serde_json::Value;

use crate::helpers::{multipart, spawn_app};

/// The routes that take a bag, with the query each needs beside the bag.
const ROUTES: [(&str, &str); 4] =
    [("/v1/predictions", ""), ("/v1/jobs", "runs=10"), ("/v1/calibrations", ""), ("/v1/evaluations", "")];

/// A 4xx problem+json; its `detail`.
async fn problem(res: reqwest::Response, what: &str) -> String {
    let status = res.status();
    let content_type = res.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_owned();
    let body = res.bytes().await.unwrap();
    assert!(status.is_client_error(), "{what}: {status} {}", String::from_utf8_lossy(&body[..body.len().min(300)]));
    assert!(content_type.starts_with("application/problem+json"), "{what}: {content_type}");
    assert!(body.len() < 64 << 10, "{what}: a {} byte problem", body.len());
    let problem: Value = serde_json::from_slice(&body).unwrap();
    problem["detail"].as_str().unwrap_or("").to_owned()
}

#[tokio::test]
async fn hostile_bags_on_every_entry_point_are_refused_and_the_server_stays_up() {
    let app = spawn_app().await;
    let bags: [(&str, Vec<u8>, &str); 5] = [
        ("2^40 record length", crafted::huge_record_length(), "limit"),
        ("1.5 GiB record claim", crafted::large_record_claim(), "limit"),
        ("2^40 record in a zstd chunk", crafted::huge_record_in_zstd_chunk(), "limit"),
        ("zstd bomb", crafted::zstd_bomb(2_000_000, true), "reduced"),
        ("schema name shared by 65,535 channels", crafted::shared_schema_name(u16::MAX, 4096), "more topics"),
    ];
    for (what, bag, says) in &bags {
        for (path, query) in ROUTES {
            let res = app
                .client
                .post(app.url(&format!("{path}?odometry_topic=/odom&{query}")))
                .header("content-type", "application/octet-stream")
                .body(bag.clone())
                .send()
                .await
                .unwrap();
            let detail = problem(res, &format!("{what} raw to {path}")).await;
            assert!(detail.contains(says), "{what} raw to {path}: {detail}");

            let options = if query.is_empty() { "{}" } else { r#"{"runs": 10}"# };
            let (content_type, body) = multipart(&[
                ("bag", "application/octet-stream", bag),
                ("options", "application/json", options.as_bytes()),
            ]);
            let res =
                app.client.post(app.url(path)).header("content-type", content_type).body(body).send().await.unwrap();
            problem(res, &format!("{what} multipart to {path}")).await;
        }
        let res = app
            .client
            .post(app.url("/v1/bags/topics"))
            .header("content-type", "application/octet-stream")
            .body(bag.clone())
            .send()
            .await
            .unwrap();
        if *says == "more topics" {
            // Readable: listed, capped.
            assert_eq!(res.status(), 200, "{what} to /v1/bags/topics");
            let body = res.bytes().await.unwrap();
            assert!(body.len() < 8 << 20, "a {} byte topic list", body.len());
            let list: Value = serde_json::from_slice(&body).unwrap();
            let listed = list["topics"].as_array().unwrap().len();
            assert!(listed > 0 && listed <= 1000, "{listed}");
            assert_eq!(listed as u64 + list["more_topics"].as_u64().unwrap(), u64::from(u16::MAX));
        } else {
            problem(res, &format!("{what} to /v1/bags/topics")).await;
        }
        assert_eq!(app.client.get(app.url("/healthz")).send().await.unwrap().status(), 200, "after {what}");
    }
    app.stop().await;
}

#[test]
fn the_cli_refuses_a_hostile_bag_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    for (name, bag) in [
        ("huge.mcap", crafted::huge_record_length()),
        ("claim.mcap", crafted::large_record_claim()),
        ("bomb.mcap", crafted::zstd_bomb(2_000_000, true)),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, bag).unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_driftcast"))
            .args(["predict", path.to_str().unwrap(), "--odometry-topic", "/odom"])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        // An exit code (not a signal: an abort has none) and a message naming the file.
        assert!(matches!(out.status.code(), Some(c) if c != 0), "{name}: {:?} {stderr}", out.status);
        assert!(stderr.contains(name) && stderr.contains("limit"), "{name}: {stderr}");
    }
}
