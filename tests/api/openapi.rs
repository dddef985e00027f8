//! The committed OpenAPI document is the one the code generates.

#[test]
fn committed_openapi_matches_the_code() {
    let generated = serde_json::to_string_pretty(&driftcast::api::openapi()).unwrap() + "\n";
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "openapi/openapi.json is out of date with the code; regenerate it with:\n    cargo run -- openapi > openapi/openapi.json"
    );
}

#[test]
fn every_operation_documents_its_errors_as_problems() {
    let doc = serde_json::to_value(driftcast::api::openapi()).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    let mut operations = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            operations += 1;
            let responses = op["responses"].as_object().unwrap();
            assert!(!responses.is_empty(), "{method} {path}");
            for (status, response) in responses {
                if status.starts_with('4') || status.starts_with('5') {
                    let problem = &response["content"]["application/problem+json"];
                    assert!(problem.is_object(), "{method} {path} {status} is not documented as problem+json");
                }
            }
        }
    }
    assert!(operations >= 7, "{operations}");
}

#[tokio::test]
async fn swagger_ui_is_served_offline_with_its_assets() {
    let app = crate::helpers::spawn_app().await;
    let res = app.client.get(app.url("/docs/")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(res.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let html = res.text().await.unwrap();
    assert!(!html.contains("http://") && !html.contains("https://"), "the UI must not load from elsewhere: {html}");
    // Every stylesheet, icon and script the page names, relative to /docs/.
    let mut assets = Vec::new();
    for attr in ["href=\"", "src=\""] {
        for (i, _) in html.match_indices(attr) {
            let rest = &html[i + attr.len()..];
            assets.push(rest[..rest.find('"').unwrap()].trim_start_matches("./").to_owned());
        }
    }
    assert!(
        assets.iter().any(|a| a == "swagger-ui-bundle.js") && assets.iter().any(|a| a == "swagger-ui.css"),
        "{assets:?}"
    );
    for asset in &assets {
        let res = app.client.get(app.url(&format!("/docs/{asset}"))).send().await.unwrap();
        assert_eq!(res.status(), 200, "/docs/{asset}");
        let kind = res.headers()["content-type"].to_str().unwrap().to_owned();
        let body = res.bytes().await.unwrap();
        assert!(!body.is_empty(), "/docs/{asset}");
        if asset.ends_with(".js") {
            assert!(kind.contains("javascript"), "/docs/{asset}: {kind}");
        } else if asset.ends_with(".css") {
            assert!(kind.starts_with("text/css"), "/docs/{asset}: {kind}");
        }
        if asset == "swagger-initializer.js" {
            assert!(String::from_utf8_lossy(&body).contains("\"/openapi.json\""), "the UI loads our document");
        }
    }
    let served: serde_json::Value =
        app.client.get(app.url("/openapi.json")).send().await.unwrap().json().await.unwrap();
    assert_eq!(served, serde_json::to_value(driftcast::api::openapi()).unwrap());
    app.stop().await;
}

/// JSON has no infinity: numbers too large for the moments are refused, never answered as null.
#[tokio::test]
async fn overflowing_numbers_are_refused_not_answered_with_null() {
    let app = crate::helpers::spawn_app().await;
    let body = serde_json::json!({"trajectory": {"v": [1e308, 1e308], "theta": [0.0, 0.0]}, "models": ["exact", "paper", "linearized"]});
    let res = app.post_json("/v1/predictions", &body).await;
    assert_eq!(res.status(), 422);
    let problem: serde_json::Value = res.json().await.unwrap();
    assert_eq!(problem["errors"][0]["pointer"], "/trajectory", "{problem}");
    let body = serde_json::json!({"trajectory": {"v": [1.0, 1e300], "theta": [0.0, 0.0]}, "runs": 10});
    let res = app.post_json("/v1/jobs", &body).await;
    assert_eq!(res.status(), 422);
    let problem: serde_json::Value = res.json().await.unwrap();
    assert_eq!(problem["errors"][0]["pointer"], "/trajectory/v/1", "{problem}");
    let body = serde_json::json!({"trajectory": {"v": [1.0, 1.0], "theta": [0.0, 0.0]}, "noise": {"sigma_v": 1e200}, "runs": 10});
    assert_eq!(app.post_json("/v1/jobs", &body).await.status(), 422);
    app.stop().await;
}
