//! `driftcast replay`'s client against the real server: a bag streamed with fixes, once
//! straight through and once with a forced disconnect; the server must end in the same state.

use driftcast::cli::replay::{items, replay, Item, ReplayConfig};
use driftcast::formats::mcap::{read_bag, BagOptions};
use driftcast::predict::NoiseSpec;
use serde_json::Value;

use crate::helpers::{spawn_app, test_data};

#[tokio::test]
async fn replay_resumes_after_a_disconnect_without_losing_or_repeating_steps() {
    let app = spawn_app().await;
    let bag = std::fs::read(test_data("kitti-0001.mcap")).unwrap();
    let options = BagOptions {
        odometry_topic: Some("/odom".into()),
        reference_topic: Some("/gps/fix".into()),
        max_steps: 10_000,
        ..Default::default()
    };
    let (t, _) = read_bag(&bag[..], &options).unwrap();
    let heading = t.initial_heading.unwrap();
    let list = items(&t, heading, 25);
    let fixes = list.iter().filter(|i| matches!(i, Item::Fix { .. })).count();
    assert_eq!((list.len() - fixes, fixes), (107, 4));

    let url = format!("ws://{}/v1/stream", app.addr);
    let config = |vehicle: &str, drop_after| ReplayConfig {
        url: url.clone(),
        vehicle_id: vehicle.into(),
        noise: NoiseSpec::default(),
        models: vec![driftcast::model::ModelKind::Exact],
        initial_heading: heading,
        items_per_second: 0.0,
        batch: 10,
        max_reconnects: 5,
        drop_after,
    };
    let mut calls = 0;
    let straight = replay(&list, &config("straight", None), |_, _| calls += 1).await.unwrap();
    assert_eq!((straight.reconnects, straight.duplicates, straight.steps, straight.fixes), (0, 0, 107, 4));
    assert!(calls >= 111 / 10);
    let resumed = replay(&list, &config("resumed", Some(37)), |_, _| {}).await.unwrap();
    assert_eq!(resumed.reconnects, 1);

    let vehicle = |id: &str| {
        let url = app.url(&format!("/v1/vehicles/{id}"));
        let client = app.client.clone();
        async move { client.get(url).send().await.unwrap().json::<Value>().await.unwrap() }
    };
    let (a, b) = (vehicle("straight").await, vehicle("resumed").await);
    assert_eq!(a["last_seq"], list.len());
    assert_eq!(b["last_seq"], list.len());
    // Every step applied exactly once, in order: the same numbers to the last bit.
    assert_eq!(a["moments"], b["moments"]);
    assert_eq!(straight.last_moments.as_ref().unwrap()["models"], resumed.last_moments.as_ref().unwrap()["models"]);
    app.stop().await;
}

#[tokio::test]
async fn paced_replay_takes_the_time_it_should() {
    let app = spawn_app().await;
    let t = driftcast::formats::Trajectory {
        v: vec![1.0; 20],
        theta: vec![0.01; 20],
        beta: vec![0.0; 20],
        ..Default::default()
    };
    let list = items(&t, 0.0, 0);
    let config = ReplayConfig {
        url: format!("ws://{}/v1/stream", app.addr),
        vehicle_id: "paced".into(),
        noise: NoiseSpec::default(),
        models: vec![driftcast::model::ModelKind::Exact],
        initial_heading: 0.0,
        items_per_second: 40.0,
        batch: 100,
        max_reconnects: 0,
        drop_after: None,
    };
    let s = replay(&list, &config, |_, _| {}).await.unwrap();
    // 20 items at 40 per second: the last is due after 0.475 s.
    assert!(s.seconds >= 0.45, "{}", s.seconds);
    assert_eq!(s.steps, 20);
    app.stop().await;
}
