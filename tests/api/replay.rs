//! `driftcast replay`'s client against the real server: a bag streamed with fixes, once
//! straight through and once with a forced disconnect; the server must end in the same state.

use driftcast::cli::replay::{dead_reckoned_heading_sd, items, replay, FixHeadingSd, Item, ReplayConfig};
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
    let list = items(&t, heading, 25, &FixHeadingSd::Given(0.0));
    let fixes = list.iter().filter(|i| matches!(i, Item::Fix { .. })).count();
    assert_eq!((list.len() - fixes, fixes), (107, 4));

    let url = format!("ws://{}/v1/stream", app.addr);
    let config = |vehicle: &str, drop_after| ReplayConfig {
        url: url.clone(),
        vehicle_id: vehicle.into(),
        noise: NoiseSpec::default(),
        models: vec![driftcast::model::ModelKind::Exact],
        initial_heading: heading,
        alert: None,
        localization: false,
        items_per_second: 0.0,
        schedule: None,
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
    let list = items(&t, 0.0, 0, &FixHeadingSd::Given(0.0));
    let config = ReplayConfig {
        url: format!("ws://{}/v1/stream", app.addr),
        vehicle_id: "paced".into(),
        noise: NoiseSpec::default(),
        models: vec![driftcast::model::ModelKind::Exact],
        initial_heading: 0.0,
        alert: None,
        localization: false,
        items_per_second: 40.0,
        schedule: None,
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

#[tokio::test]
async fn a_bag_replays_on_its_own_clock_and_sends_its_step_durations() {
    let app = spawn_app().await;
    let bag = std::fs::read(test_data("kitti-0001.mcap")).unwrap();
    let options = BagOptions { odometry_topic: Some("/odom".into()), max_steps: 10_000, ..Default::default() };
    let (mut t, _) = read_bag(&bag[..], &options).unwrap();
    // The first 12 steps of the drive (about 1.2 s of stamps) at 4× speed.
    let n = 12;
    t.v.truncate(n);
    t.theta.truncate(n);
    t.beta.truncate(n);
    let times = t.t.as_mut().unwrap();
    times.truncate(n + 1);
    let span = times[n] - times[0];
    assert!(span > 1.0 && span < 1.3, "{span}");
    let list = items(&t, 0.0, 0, &FixHeadingSd::Given(0.0));
    assert!(list.iter().all(|i| matches!(i, Item::Step { dt: Some(dt), .. } if *dt > 0.05 && *dt < 0.2)), "{list:?}");
    let due = driftcast::cli::replay::schedule(&list, t.t.as_ref().unwrap(), 4.0);
    assert!((due[n - 1] - span / 4.0).abs() < 1e-12);
    let config = ReplayConfig {
        url: format!("ws://{}/v1/stream", app.addr),
        vehicle_id: "clocked".into(),
        // A speed noise density needs the step durations: the server has them or refuses.
        noise: NoiseSpec { speed_noise_density: 0.05, ..Default::default() },
        models: vec![driftcast::model::ModelKind::Exact],
        initial_heading: 0.0,
        alert: None,
        localization: false,
        items_per_second: 0.0,
        schedule: Some(due),
        batch: 100,
        max_reconnects: 0,
        drop_after: None,
    };
    let s = replay(&list, &config, |_, _| {}).await.unwrap();
    assert!(s.seconds >= span / 4.0 - 0.01 && s.seconds < span, "{} s for {span} s at 4×", s.seconds);
    assert_eq!(s.steps, n as u64);
    // The server's variance grew by the density over the stamps' time: var_x > 0 with no other noise.
    let m = s.last_moments.unwrap();
    assert!(m["models"]["exact"]["var_x"].as_f64().unwrap() > 0.0, "{m}");
    app.stop().await;
}

/// Issue 24: across a recording's outage replay sends no fix; each fix it sends carries the
/// recording's own covariance and the odometry's heading with its dead-reckoned sd; and the
/// distance alert of the stream fires inside the outage and clears at the fix after it.
#[tokio::test]
async fn replay_sends_only_the_recordings_fixes_with_their_own_uncertainty() {
    let app = spawn_app().await;
    let bag = std::fs::read(test_data("kitti-0001-missing-fix.mcap")).unwrap();
    let options = BagOptions {
        odometry_topic: Some("/odom".into()),
        reference_topic: Some("/gps/fix".into()),
        max_steps: 10_000,
        ..Default::default()
    };
    let (t, _) = read_bag(&bag[..], &options).unwrap();
    let reference = t.reference.as_ref().unwrap();
    let times = t.t.as_ref().unwrap();
    let noise = NoiseSpec { sigma_theta: 0.002, ..Default::default() };
    let sd = dead_reckoned_heading_sd(&t, &noise, 0.0).unwrap();
    // No time terms: the sd after step i is σ_θ √(i + 1).
    for (i, s) in sd.iter().enumerate() {
        assert!((s - 0.002 * ((i + 1) as f64).sqrt()).abs() < 1e-15, "step {i}: {s}");
    }
    let every = 2;
    let list = items(&t, t.initial_heading.unwrap(), every, &FixHeadingSd::DeadReckoned(sd.clone()));
    let mut step = 0;
    let mut fixes = 0;
    let mut sent_in_outage = 0;
    for item in &list {
        match *item {
            Item::Step { .. } => step += 1,
            Item::Fix { x, heading_sd, var, .. } => {
                fixes += 1;
                assert!(reference.has_fix(step), "a fix sent at point {step}, where the recording has none");
                assert_eq!(x, reference.x[step]);
                assert_eq!(var, reference.sd.as_ref().unwrap()[step].powi(2));
                assert_eq!(heading_sd, sd[step - 1]);
                let since = times[step] - times[0];
                if (3.0..9.0).contains(&since) {
                    sent_in_outage += 1;
                }
            }
        }
    }
    let due = (1..t.len()).filter(|i| i % every == 0).count();
    let due_with_fix = (1..t.len()).filter(|i| i % every == 0 && reference.has_fix(*i)).count();
    assert!(due_with_fix < due - 20, "the 6 s outage removes about 30 due fixes: {due_with_fix} of {due}");
    assert_eq!((fixes, sent_in_outage), (due_with_fix, 0));

    let config = ReplayConfig {
        url: format!("ws://{}/v1/stream", app.addr),
        vehicle_id: "outage".into(),
        noise,
        models: vec![driftcast::model::ModelKind::Exact],
        initial_heading: t.initial_heading.unwrap(),
        alert: Some(serde_json::json!({"max_distance_m": 20.0})),
        localization: false,
        items_per_second: 0.0,
        schedule: None,
        batch: 500,
        max_reconnects: 0,
        drop_after: None,
    };
    let s = replay(&list, &config, |_, _| {}).await.unwrap();
    assert_eq!((s.steps, s.fixes), (t.len() as u64, fixes as u64));
    // The outage (6 s at about 10 m/s) is the only stretch without a fix over 20 m: one alert
    // raised and one cleared.
    assert_eq!(s.alerts, 2, "{s:?}");
    assert!(s.peak_semi_major.unwrap() > 0.0);
    let scored = &s.last_fix_ack.unwrap()["models"]["exact"]["coverage"]["fixes"];
    assert_eq!(scored.as_u64().unwrap(), fixes as u64 - 1, "every fix but the first is scored");
    app.stop().await;
}
