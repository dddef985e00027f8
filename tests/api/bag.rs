//! A ROS 2 bag (MCAP) as the body of `POST /v1/predictions`, against the real server.

use serde_json::Value;

use crate::helpers::{multipart, spawn_app, test_data};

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
    let options = driftcast::predict::PredictionOptions::try_from(driftcast::predict::RequestedOptions {
        models: vec![driftcast::model::ModelKind::Exact, driftcast::model::ModelKind::Paper],
        every: 10,
        noise: driftcast::predict::NoiseSpec { sigma_v: 0.02, ..Default::default() },
        ..Default::default()
    })
    .unwrap();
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

/// A `multipart/form-data` body, written by hand (the parts as a browser form sends them).
async fn post_multipart(app: &crate::helpers::TestApp, path: &str, parts: &[(&str, &str, &[u8])]) -> reqwest::Response {
    let (content_type, body) = multipart(parts);
    app.client.post(app.url(path)).header("content-type", content_type).body(body).send().await.unwrap()
}

async fn post_bag_to(app: &crate::helpers::TestApp, path: &str, name: &str, query: &str) -> reqwest::Response {
    let body = std::fs::read(test_data(name)).unwrap();
    let url = app.url(&format!("{path}?{query}"));
    app.client.post(url).header("content-type", "application/octet-stream").body(body).send().await.unwrap()
}

/// The bag's answer reads no file format, the KITTI route's reads `kitti_oxts`; nothing is
/// dropped from either. Takes the sources out, so that the rest can be compared.
fn assert_sources(from_bag: &mut Value, from_kitti: &mut Value) {
    let bag = from_bag["settings"].as_object_mut().unwrap().remove("sources").unwrap();
    let kitti = from_kitti["settings"].as_object_mut().unwrap().remove("sources").unwrap();
    assert_eq!(bag, serde_json::json!([{"dropped_records": 0, "merged_records": 0}]));
    assert_eq!(kitti, serde_json::json!([{"format": "kitti_oxts", "dropped_records": 0, "merged_records": 0}]));
}

fn assert_numbers_close(what: &str, a: &Value, b: &Value, rel: f64) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= rel * (1.0 + y.abs()), "{what}: {x} vs {y}");
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{what}: lengths");
            for (i, (u, v)) in x.iter().zip(y).enumerate() {
                assert_numbers_close(&format!("{what}/{i}"), u, v, rel);
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>(), "{what}: keys");
            for (k, u) in x {
                assert_numbers_close(&format!("{what}/{k}"), u, &y[k], rel);
            }
        }
        _ => assert_eq!(a, b, "{what}"),
    }
}

#[tokio::test]
async fn multipart_bag_prediction_equals_the_query_route() {
    let app = spawn_app().await;
    let bag = std::fs::read(test_data("kitti-0001.mcap")).unwrap();
    let query: Value =
        post_bag(&app, "kitti-0001.mcap", "odometry_topic=/odom&models=exact,paper&sigma_v=0.02&every=10")
            .await
            .json()
            .await
            .unwrap();
    let options =
        br#"{"odometry_topic": "/odom", "models": ["exact", "paper"], "noise": {"sigma_v": 0.02}, "every": 10}"#;
    let res = post_multipart(
        &app,
        "/v1/predictions",
        &[("options", "application/json", options), ("bag", "application/octet-stream", &bag)],
    )
    .await;
    assert_eq!(res.status(), 200);
    let got: Value = res.json().await.unwrap();
    assert_eq!(got, query);

    // The options part's pointers are the JSON request's; the parts are named.
    let res = post_multipart(
        &app,
        "/v1/predictions",
        &[("bag", "application/octet-stream", &bag), ("options", "application/json", br#"{"noise": {"sigma_v": -1}}"#)],
    )
    .await;
    assert_eq!(res.status(), 422);
    let p: Value = res.json().await.unwrap();
    // The bag is read after the options: the odometry is ambiguous or the noise is wrong, both named.
    assert!(["/odometry_topic", "/noise/sigma_v"].contains(&p["errors"][0]["pointer"].as_str().unwrap()), "{p}");
    let res = post_multipart(
        &app,
        "/v1/predictions",
        &[
            ("bag", "application/octet-stream", &bag),
            ("options", "application/json", br#"{"odometry_topic": "/odom", "noise": {"sigma_v": -1}}"#),
        ],
    )
    .await;
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/noise/sigma_v", "{p}");
    let res = post_multipart(&app, "/v1/predictions", &[("options", "application/json", b"{}")]).await;
    assert_eq!(res.status(), 422);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/bag", "{p}");
    let res = post_multipart(
        &app,
        "/v1/predictions",
        &[("bag", "application/octet-stream", &bag), ("colour", "text/plain", b"red")],
    )
    .await;
    let p: Value = res.json().await.unwrap();
    assert_eq!((p["status"].as_u64(), p["errors"][0]["pointer"].as_str()), (Some(422), Some("/colour")), "{p}");
    let res = post_multipart(
        &app,
        "/v1/predictions",
        &[
            ("bag", "application/octet-stream", &bag),
            ("options", "application/json", br#"{"odometry_topic": "/odom", "trajectory": {}}"#),
        ],
    )
    .await;
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/trajectory", "{p}");
    // A broken multipart body is a 4xx problem, not a 500.
    let res = app
        .client
        .post(app.url("/v1/predictions"))
        .header("content-type", "multipart/form-data; boundary=x")
        .body("--x\r\nnot a part")
        .send()
        .await
        .unwrap();
    assert!(res.status().is_client_error(), "{}", res.status());
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    app.stop().await;
}

#[tokio::test]
async fn a_job_from_a_bag_takes_its_options_from_the_query() {
    let app = spawn_app().await;
    let res = post_bag_to(
        &app,
        "/v1/jobs",
        "kitti-0001.mcap",
        "odometry_topic=/odom&runs=40&seed=7&sigma_v=0.02&models=exact",
    )
    .await;
    assert_eq!(res.status(), 202);
    let job: Value = res.json().await.unwrap();
    assert_eq!((job["steps"].as_u64(), job["runs"].as_u64(), job["seed"].as_u64()), (Some(107), Some(40), Some(7)));
    let done = crate::helpers::wait_for_job(&app.client, &app.url(job["links"]["self"].as_str().unwrap()), 60).await;
    assert_eq!(done["status"], "succeeded", "{done}");

    // The same job as JSON from the KITTI file: the same simulated moments, to the precision
    // the messages carry (the heading goes through a quaternion).
    let json = serde_json::json!({
        "trajectory": crate::helpers::kitti_trajectory("2011_09_26_drive_0001_sync"),
        "runs": 40, "seed": 7, "noise": {"sigma_v": 0.02}, "models": ["exact"]
    });
    let res = app.post_json("/v1/jobs", &json).await;
    assert_eq!(res.status(), 202);
    let other: Value = res.json().await.unwrap();
    let other = crate::helpers::wait_for_job(&app.client, &app.url(other["links"]["self"].as_str().unwrap()), 60).await;
    assert_numbers_close("result", &done["result"], &other["result"], 1e-6);

    for (query, pointer) in [
        ("odometry_topic=/odom&runs=1", "/runs"),
        ("odometry_topic=/odom&sigma_v=x", "/sigma_v"),
        ("odometry_topic=/odom&colour=red", "/colour"),
        ("odometry_topic=/nope", "/odometry_topic"),
    ] {
        let res = post_bag_to(&app, "/v1/jobs", "kitti-0001.mcap", query).await;
        assert_eq!(res.status(), 422, "{query}");
        let p: Value = res.json().await.unwrap();
        assert_eq!(p["errors"][0]["pointer"], pointer, "{query}: {p}");
        // The client wrote a query, not JSON: no position in a document it never saw.
        assert!(!p.to_string().contains(" at line "), "{query}: {p}");
    }
    app.stop().await;
}

#[tokio::test]
async fn calibration_and_evaluation_from_a_bag_equal_the_kitti_route() {
    let app = spawn_app().await;
    let kitti = crate::helpers::kitti_trajectory("2011_09_26_drive_0001_sync");
    let topics = "odometry_topic=/odom&reference_topic=/gps/fix";
    let res =
        post_bag_to(&app, "/v1/calibrations", "kitti-0001.mcap", &format!("{topics}&window_lengths_s=2,4&stride_s=1"))
            .await;
    assert_eq!(res.status(), 200);
    let mut got: Value = res.json().await.unwrap();
    let mut want: Value = app
        .post_json(
            "/v1/calibrations",
            &serde_json::json!({"trajectories": [kitti.clone()], "window_lengths_s": [2.0, 4.0], "windows": {"stride_s": 1.0}}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert!(got["windows"].as_u64().unwrap() > 0, "{got}");
    // The settings say what was read, which is where the two differ: a bag, a KITTI file.
    assert_sources(&mut got, &mut want);
    assert_numbers_close("calibration", &got, &want, 1e-6);

    // Evaluation as multipart, its options part in the JSON request's vocabulary.
    let bag = std::fs::read(test_data("kitti-0001.mcap")).unwrap();
    let options = serde_json::json!({
        "odometry_topic": "/odom", "reference_topic": "/gps/fix", "noise": got["noise"],
        "window_lengths_s": [2.0, 4.0], "windows": {"stride_s": 1.0}
    });
    let options = serde_json::to_vec(&options).unwrap();
    let res = post_multipart(
        &app,
        "/v1/evaluations",
        &[("bag", "application/octet-stream", &bag), ("options", "application/json", &options)],
    )
    .await;
    assert_eq!(res.status(), 200);
    let mut report: Value = res.json().await.unwrap();
    let mut want: Value = app
        .post_json(
            "/v1/evaluations",
            &serde_json::json!({"trajectories": [kitti], "noise": got["noise"], "window_lengths_s": [2.0, 4.0], "windows": {"stride_s": 1.0}}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert!(report["models"]["exact"][0]["count"].as_u64().unwrap() > 0, "{report}");
    assert_sources(&mut report, &mut want);
    assert_numbers_close("evaluation", &report, &want, 1e-6);

    // An IMU is no reference; a flat parameter names itself.
    let res =
        post_bag_to(&app, "/v1/calibrations", "kitti-0001.mcap", "odometry_topic=/odom&reference_topic=/imu").await;
    assert_eq!(res.status(), 422);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/reference_topic", "{p}");
    let res = post_bag_to(&app, "/v1/calibrations", "kitti-0001.mcap", &format!("{topics}&stride_s=-1")).await;
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/stride_s", "{p}");
    app.stop().await;
}

#[tokio::test]
async fn the_topics_endpoint_lists_a_bag() {
    let app = spawn_app().await;
    let res = post_bag_to(&app, "/v1/bags/topics", "kitti-0001.mcap", "").await;
    assert_eq!(res.status(), 200);
    let list: Value = res.json().await.unwrap();
    assert_eq!(list["truncated"], false);
    let topics: Vec<(&str, &str, u64, bool)> = list["topics"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["topic"].as_str().unwrap(),
                t["message_type"].as_str().unwrap(),
                t["message_count"].as_u64().unwrap(),
                t["supported"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        topics,
        vec![
            ("/gps/fix", "sensor_msgs/msg/NavSatFix", 108, true),
            ("/imu", "sensor_msgs/msg/Imu", 108, true),
            ("/odom", "nav_msgs/msg/Odometry", 108, true),
            ("/wheel/twist", "geometry_msgs/msg/TwistWithCovarianceStamped", 108, true),
        ]
    );
    let list: Value = post_bag_to(&app, "/v1/bags/topics", "kitti-0001-truncated.mcap", "").await.json().await.unwrap();
    assert_eq!(list["truncated"], true);
    let list: Value = post_bag_to(&app, "/v1/bags/topics", "unsupported.mcap", "").await.json().await.unwrap();
    assert!(list["topics"].as_array().unwrap().iter().all(|t| t["supported"] == false), "{list}");
    let res = app
        .client
        .post(app.url("/v1/bags/topics"))
        .header("content-type", "application/octet-stream")
        .body("junk")
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 422);
    let p: Value = res.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("not a readable MCAP file"), "{p}");
    // Not a bag, or no body at all: the problem names the type the route reads.
    for res in [
        app.post_json("/v1/bags/topics", &serde_json::json!({})).await,
        app.client.post(app.url("/v1/bags/topics")).send().await.unwrap(),
    ] {
        assert_eq!(res.status(), 415);
        let p: Value = res.json().await.unwrap();
        assert!(p["detail"].as_str().unwrap().contains("application/octet-stream"), "{p}");
    }
    app.stop().await;
}

/// The query carries a bag body's options only: with a JSON or multipart body a parameter
/// would be ignored, so it is refused (400, naming it), on every route that takes a bag.
#[tokio::test]
async fn a_query_parameter_with_a_json_or_multipart_body_is_refused_by_name() {
    let app = spawn_app().await;
    let trajectory = serde_json::json!({"v": [1.0, 1.0], "theta": [0.0, 0.0]});
    let routes = [
        ("/v1/predictions", serde_json::json!({"trajectory": trajectory})),
        ("/v1/jobs", serde_json::json!({"trajectory": trajectory, "runs": 10})),
        ("/v1/calibrations", serde_json::json!({"trajectories": [trajectory]})),
        ("/v1/evaluations", serde_json::json!({"trajectories": [trajectory]})),
    ];
    for (path, body) in &routes {
        for (query, name) in
            [("sigma_v=null", "/sigma_v"), ("every=2", "/every"), ("odometry_topic=%2Fodom", "/odometry_topic")]
        {
            let res = app.client.post(app.url(&format!("{path}?{query}"))).json(body).send().await.unwrap();
            assert_eq!(res.status(), 400, "{path}?{query}");
            assert_eq!(res.headers()["content-type"], "application/problem+json");
            let p: Value = res.json().await.unwrap();
            assert_eq!(p["errors"][0]["pointer"], name, "{p}");
            assert!(p["detail"].as_str().unwrap().contains("in the JSON body"), "{p}");
        }
    }
    // The same request without the query is served (predictions: at once).
    assert_eq!(app.post_json(routes[0].0, &routes[0].1).await.status(), 200);
    let bag = std::fs::read(test_data("kitti-0001.mcap")).unwrap();
    let (content_type, body) = multipart(&[("bag", "application/octet-stream", &bag)]);
    let res = app
        .client
        .post(app.url("/v1/predictions?every=2"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 400);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["pointer"], "/every", "{p}");
    assert!(p["detail"].as_str().unwrap().contains("`options` part"), "{p}");
    app.stop().await;
}
