//! The web page under `/`: static files with content types and caching, problem+json elsewhere.

use serde_json::Value;

use crate::helpers::{spawn_app, spawn_app_with, ServerProcess};

fn header<'a>(res: &'a reqwest::Response, name: &str) -> &'a str {
    res.headers().get(name).and_then(|v| v.to_str().ok()).unwrap_or("")
}

async fn problem_404(res: reqwest::Response) -> Value {
    assert_eq!(res.status(), 404);
    assert_eq!(header(&res, "content-type"), "application/problem+json");
    let body: Value = res.json().await.unwrap();
    assert_eq!(body["status"], 404);
    body
}

#[tokio::test]
async fn the_page_and_its_files_are_served_with_types_and_caching() {
    let app = spawn_app().await;
    let res = app.client.get(app.url("/")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(header(&res, "content-type").starts_with("text/html"), "{:?}", res.headers());
    assert_eq!(header(&res, "cache-control"), "no-cache");
    assert!(res.text().await.unwrap().contains("driftcast"));

    for (path, kind) in
        [("/app.js", "javascript"), ("/style.css", "text/css"), ("/samples/synthetic-route.json", "application/json")]
    {
        let res = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(res.status(), 200, "{path}");
        assert!(header(&res, "content-type").contains(kind), "{path}: {:?}", res.headers());
        assert_eq!(header(&res, "cache-control"), "no-cache", "{path}");
    }
    let res = app.client.get(app.url("/vendor/uplot/uPlot.iife.min.js")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(header(&res, "content-type").contains("javascript"));
    assert!(header(&res, "cache-control").contains("max-age=31536000"));
    app.stop().await;
}

#[tokio::test]
async fn unknown_paths_stay_problem_json() {
    let app = spawn_app().await;
    for path in ["/v1/nothing-here", "/v1", "/no-such-file.html", "/../Cargo.toml", "/%2e%2e/Cargo.toml"] {
        let body = problem_404(app.client.get(app.url(path)).send().await.unwrap()).await;
        assert!(body["detail"].as_str().unwrap().contains("no resource"), "{path}: {body}");
    }
    // The page is GET-only; other methods get the same 404 problem as before.
    problem_404(app.client.post(app.url("/")).send().await.unwrap()).await;
    app.stop().await;
}

#[tokio::test]
async fn a_missing_static_folder_is_a_clear_404() {
    let app = spawn_app_with(|c| c.static_dir = Some("/nonexistent/driftcast-static".into())).await;
    let body = problem_404(app.client.get(app.url("/")).send().await.unwrap()).await;
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains("static folder") && detail.contains("DRIFTCAST_STATIC_DIR"), "{detail}");
    // The API is unaffected.
    let res = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn the_binary_serves_its_built_in_page_from_any_folder() {
    // The server process runs in an empty temporary folder: no `static/` beside it.
    let dir = tempfile::tempdir().unwrap();
    let mut server = ServerProcess::start(dir.path(), &[]).await;
    let client = reqwest::Client::new();
    let res = client.get(server.url("/")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(header(&res, "content-type").starts_with("text/html"), "{:?}", res.headers());
    let etag = header(&res, "etag").to_owned();
    assert!(etag.len() == 66 && etag.starts_with('"'), "a quoted SHA-256: {etag}");
    let page = res.text().await.unwrap();
    assert_eq!(page, std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/static/index.html")).unwrap());

    let res = client.get(server.url("/")).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(res.status(), 304, "a revalidation with the same ETag");
    let res = client.get(server.url("/js/api.js")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(header(&res, "content-type").contains("javascript"));
    let res = client.get(server.url("/vendor/uplot/uPlot.iife.min.js")).send().await.unwrap();
    assert!(header(&res, "cache-control").contains("immutable"));
    problem_404(client.get(server.url("/no-such-file.js")).send().await.unwrap()).await;
    server.kill();
}

const KITTI_SAMPLE: &str = "samples/kitti-2011_09_26_drive_0001.json";

/// `/samples/index.json` lists what the build has: the permissive samples always, the
/// non-commercial KITTI drive only with `--features kitti-sample` (and then serves it).
#[tokio::test]
async fn the_sample_index_lists_the_builds_samples_and_kitti_only_with_its_feature() {
    let app = spawn_app().await;
    let res = app.client.get(app.url("/samples/index.json")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(header(&res, "content-type").starts_with("application/json"));
    let index: Value = res.json().await.unwrap();
    let names: Vec<&str> = index["samples"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    let kitti = cfg!(feature = "kitti-sample");
    let mut want = vec!["samples/synthetic-route.json", "samples/tum-freiburg1_xyz-groundtruth-head.txt"];
    if kitti {
        want.insert(0, KITTI_SAMPLE);
    }
    assert_eq!(names, want);
    for name in &names {
        let res = app.client.get(app.url(&format!("/{name}"))).send().await.unwrap();
        assert_eq!(res.status(), 200, "{name}");
    }
    let res = app.client.get(app.url(&format!("/{KITTI_SAMPLE}"))).send().await.unwrap();
    if kitti {
        assert_eq!(res.status(), 200);
        let etag = header(&res, "etag").to_owned();
        let body = res.bytes().await.unwrap();
        let shipped =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/requests/kitti-2011_09_26_drive_0001.json"));
        assert_eq!(body.as_ref(), shipped.unwrap().as_slice());
        let again = app.client.get(app.url(&format!("/{KITTI_SAMPLE}"))).header("if-none-match", &etag).send();
        assert_eq!(again.await.unwrap().status(), 304);
    } else {
        problem_404(res).await;
    }
    app.stop().await;
}

/// With `--static-dir` the index lists that folder's samples.
#[tokio::test]
async fn the_sample_index_follows_the_static_dir() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("samples")).unwrap();
    std::fs::write(dir.path().join("samples/mine.txt"), "0 0 0 0 0 0 0 1\n").unwrap();
    std::fs::write(dir.path().join("samples/README.md"), "notes").unwrap();
    let path = dir.path().to_owned();
    let app = spawn_app_with(move |c| c.static_dir = Some(path)).await;
    let index: Value = app.client.get(app.url("/samples/index.json")).send().await.unwrap().json().await.unwrap();
    let mut want = vec![serde_json::json!("samples/mine.txt")];
    if cfg!(feature = "kitti-sample") {
        want.insert(0, serde_json::json!(KITTI_SAMPLE));
    }
    assert_eq!(index["samples"], Value::Array(want));
    app.stop().await;
}
