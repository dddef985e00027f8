//! A ROS 2 bag (MCAP) as the body of `POST /v1/predictions`, against the real server.

use serde_json::Value;

use crate::helpers::{spawn_app, test_data};

async fn post_bag(app: &crate::helpers::TestApp, name: &str, query: &str) -> reqwest::Response {
    let body = std::fs::read(test_data(name)).unwrap();
    app.client
        .post(app.url(&format!("/v1/predictions?{query}")))
        .header("content-type", "application/octet-stream")
        .body(body)
        .send()
        .await
        .unwrap()
}

#[tokio::test]
async fn bag_prediction_equals_the_kitti_route() {
    let app = spawn_app().await;
    let res = post_bag(&app, "kitti-0001.mcap", "odometry_topic=/odom&models=exact,paper&sigma_v=0.02&every=10").await;
    assert_eq!(res.status(), 200);
    let got: Value = res.json().await.unwrap();

    // The same drive through the KITTI reader and the library.
    let dir = test_data("kitti-oxts");
    let read = |n: &str| std::fs::read_to_string(dir.join(n)).unwrap();
    let t = driftcast::formats::parse_text(
        driftcast::formats::Format::KittiOxts,
        &read("2011_09_26_drive_0001_sync.oxts.txt"),
        Some(&read("2011_09_26_drive_0001_sync.timestamps.txt")),
    )
    .unwrap();
    let mut options = driftcast::predict::PredictionOptions {
        models: vec![driftcast::model::ModelKind::Exact, driftcast::model::ModelKind::Paper],
        every: 10,
        ..Default::default()
    };
    options.noise.sigma_v = 0.02;
    let want = serde_json::to_value(driftcast::predict::predict(&t, &options)).unwrap();
    assert_eq!(got["step"], want["step"]);
    assert_eq!(got["reference"]["x"], want["reference"]["x"], "the GPS track, bit for bit");
    for model in ["exact", "paper"] {
        for field in ["var_x", "var_y", "mean_x"] {
            let (a, b) =
                (got["models"][model][field].as_array().unwrap(), want["models"][model][field].as_array().unwrap());
            for (x, y) in a.iter().zip(b) {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                assert!((x - y).abs() <= 1e-12 * (1.0 + y.abs()), "{model}.{field}: {x} vs {y}");
            }
        }
        let l = &got["models"][model]["localization"];
        assert_eq!(l["scale"], 3.0);
        assert_eq!(l["long_radius"].as_array().unwrap().len(), a_len(&got));
    }
    app.stop().await;
}

fn a_len(v: &Value) -> usize {
    v["step"].as_array().unwrap().len()
}

#[tokio::test]
async fn ambiguous_topics_get_a_422_listing_the_bag() {
    let app = spawn_app().await;
    let res = post_bag(&app, "kitti-0001.mcap", "").await;
    assert_eq!(res.status(), 422);
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/odometry_topic");
    let detail = p["detail"].as_str().unwrap();
    for needle in ["/odom (nav_msgs/msg/Odometry, 108 messages)", "/wheel/twist", "/gps/fix (sensor_msgs/msg/NavSatFix"]
    {
        assert!(detail.contains(needle), "{needle} not in {detail}");
    }

    let res = post_bag(&app, "unsupported.mcap", "").await;
    assert_eq!(res.status(), 422);
    let p: Value = res.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("/scan (sensor_msgs/msg/LaserScan)"), "{p}");

    let res = post_bag(&app, "kitti-0001.mcap", "odometry_topic=/odom&sigma_v=-1").await;
    assert_eq!(res.status(), 422);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/sigma_v");

    // Not a bag at all: a 422 on the body, never a 500.
    let res = app
        .client
        .post(app.url("/v1/predictions"))
        .header("content-type", "application/octet-stream")
        .body("hello")
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 422);
    app.stop().await;
}
