//! The MCAP reader on bags written by an independent writer (PyPI `mcap` + `mcap-ros2-support`,
//! `scripts/make-test-bags.py`) from the shipped KITTI excerpt: the bag route must give the
//! KITTI route's steps and moments.

use std::fs;
use std::path::{Path, PathBuf};

use driftcast::formats::mcap::{list_topics, read_bag, BagError, BagOptions};
use driftcast::formats::{self, Format, Trajectory};
use driftcast::predict::{predict, PredictionOptions, RequestedOptions};

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

fn kitti() -> Trajectory {
    let dir = data_dir().join("kitti-oxts");
    let read = |name: &str| fs::read_to_string(dir.join(name)).unwrap();
    formats::parse_text(
        Format::KittiOxts,
        &read("2011_09_26_drive_0001_sync.oxts.txt"),
        Some(&read("2011_09_26_drive_0001_sync.timestamps.txt")),
    )
    .unwrap()
}

fn bag(name: &str) -> Vec<u8> {
    fs::read(data_dir().join(name)).unwrap()
}

fn options(odometry: &str, reference: Option<&str>) -> BagOptions {
    BagOptions {
        odometry_topic: Some(odometry.into()),
        reference_topic: reference.map(Into::into),
        max_steps: 1_000_000,
        ..Default::default()
    }
}

fn assert_close(what: &str, a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}

#[test]
fn odometry_bag_gives_the_kitti_steps_and_moments() {
    let k = kitti();
    for name in ["kitti-0001.mcap", "kitti-0001-lz4.mcap"] {
        let (t, info) = read_bag(&bag(name)[..], &options("/odom", Some("/gps/fix"))).unwrap();
        assert!(!info.truncated, "{name}");
        assert_eq!(t.len(), 107, "{name}");
        // Distance and slip use the same numbers in the same formulas: bit for bit. The heading
        // increments go through a quaternion and back (z-y-x yaw of a float64 quaternion).
        assert_eq!(t.v, k.v, "{name}: v");
        assert_eq!(t.beta, k.beta, "{name}: beta");
        assert_close("theta", &t.theta, &k.theta, 1e-12);
        assert!((t.initial_heading.unwrap() - k.initial_heading.unwrap()).abs() < 1e-12);
        let (r, kr) = (t.reference.as_ref().unwrap(), k.reference.as_ref().unwrap());
        assert_eq!((&r.x, &r.y), (&kr.x, &kr.y), "{name}: GPS track");
        // KITTI posacc² as the fix covariance: the reference sd is posacc back.
        let sd = r.sd.as_ref().unwrap();
        assert!(sd.iter().all(|s| *s > 0.0 && *s < 1.0), "{sd:?}");

        let requested = RequestedOptions { models: driftcast::model::ModelKind::ALL.to_vec(), ..Default::default() };
        let opts = PredictionOptions::try_from(requested).unwrap();
        let (p, pk) = (predict(&t, &opts), predict(&k, &opts));
        for (kind, series) in &p.models {
            let ks = &pk.models[kind];
            assert_close("var_x", &series.var_x, &ks.var_x, 1e-12);
            assert_close("var_y", &series.var_y, &ks.var_y, 1e-12);
            assert_close("lateral", &series.localization.lateral, &ks.localization.lateral, 1e-9);
        }
        assert_close("nominal x", &p.nominal.x, &pk.nominal.x, 1e-9);
    }
}

#[test]
fn twist_with_imu_yaw_rate_tracks_the_orientation() {
    // /wheel/twist has no orientation: the heading comes from the bag's one IMU topic.
    let (t, info) = read_bag(&bag("kitti-0001.mcap")[..], &options("/wheel/twist", None)).unwrap();
    assert_eq!(info.imu_topic.as_deref(), Some("/imu"));
    let k = kitti();
    assert_eq!(t.v, k.v);
    // The IMU's wz (about its own z axis, the car pitches and rolls a little) against the
    // navigation solution's yaw differences: close per step and over the drive.
    assert_close("theta", &t.theta, &k.theta, 2e-3);
    let (total, total_k): (f64, f64) = (t.theta.iter().sum(), k.theta.iter().sum());
    assert!((total - total_k).abs() < 0.02, "{total} vs {total_k}");
}

#[test]
fn per_step_noise_comes_from_the_covariances() {
    let mut o = options("/odom", None);
    o.noise_from_bag = true;
    let (t, _) = read_bag(&bag("kitti-0001.mcap")[..], &o).unwrap();
    let sv = t.sigmas.sigma_v.as_ref().unwrap();
    let st = t.sigmas.sigma_theta.as_ref().unwrap();
    // The writer put velacc² on vx and 1e-6 rad² on the yaw: σ_θ = sqrt(2e-6) every step.
    assert!(st.iter().all(|s| (s - 2e-6f64.sqrt()).abs() < 1e-15), "{st:?}");
    let velacc: Vec<f64> = fs::read_to_string(data_dir().join("kitti-oxts/2011_09_26_drive_0001_sync.oxts.txt"))
        .unwrap()
        .lines()
        .map(|l| l.split_whitespace().nth(24).unwrap().parse().unwrap())
        .collect();
    // Time of day (ns) of each frame; the drive does not cross midnight.
    let stamps: Vec<i64> = fs::read_to_string(data_dir().join("kitti-oxts/2011_09_26_drive_0001_sync.timestamps.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (hms, frac) = l.split_whitespace().nth(1).unwrap().split_once('.').unwrap();
            let s: i64 = hms.split(':').fold(0, |acc, p| acc * 60 + p.parse::<i64>().unwrap());
            s * 1_000_000_000 + format!("{frac:0<9}")[..9].parse::<i64>().unwrap()
        })
        .collect();
    for i in 0..sv.len() {
        let dt = (stamps[i + 1] - stamps[i]) as f64 * 1e-9;
        let want = 0.5 * dt * (velacc[i].powi(2) + velacc[i + 1].powi(2)).sqrt();
        assert!((sv[i] - want).abs() <= 1e-12 * want && want > 0.0, "step {i}: {} vs {want}", sv[i]);
    }
}

#[test]
fn truncated_bag_without_index_reads_its_whole_records() {
    let (t, info) = read_bag(&bag("kitti-0001-truncated.mcap")[..], &options("/odom", Some("/gps/fix"))).unwrap();
    assert!(info.truncated);
    let k = kitti();
    let n = t.len();
    assert!(n > 20 && n < 107, "{n} steps");
    assert_eq!(t.v[..], k.v[..n]);
    let r = t.reference.unwrap();
    assert_eq!(r.x.len(), n + 1);
}

#[test]
fn ambiguous_unknown_and_unsupported_topics_are_named() {
    let all = list_topics(&bag("kitti-0001.mcap")[..]).unwrap();
    assert_eq!(all.more, 0);
    let names: Vec<(&str, u64)> = all.listed.iter().map(|t| (t.topic.as_str(), t.message_count)).collect();
    assert_eq!(names, vec![("/gps/fix", 108), ("/imu", 108), ("/odom", 108), ("/wheel/twist", 108)]);

    let auto = BagOptions { max_steps: 1000, ..Default::default() };
    match read_bag(&bag("kitti-0001.mcap")[..], &auto) {
        Err(BagError::Topics { field, message, topics }) => {
            assert_eq!(field, "odometry_topic");
            assert!(message.contains("/odom") && message.contains("/wheel/twist"), "{message}");
            assert_eq!((topics.listed.len(), topics.more), (4, 0));
        }
        other => panic!("{other:?}"),
    }
    match read_bag(&bag("kitti-0001.mcap")[..], &options("/nope", None)) {
        Err(BagError::Topics { field: "odometry_topic", message, .. }) => assert!(message.contains("/nope")),
        other => panic!("{other:?}"),
    }
    match read_bag(&bag("unsupported.mcap")[..], &auto) {
        Err(BagError::Topics { message, .. }) => {
            assert!(message.contains("/scan (sensor_msgs/msg/LaserScan)"), "{message}")
        }
        other => panic!("{other:?}"),
    }
    match read_bag(&bag("unsupported.mcap")[..], &options("/scan", None)) {
        Err(BagError::Topics { message, .. }) => {
            assert!(message.contains("sensor_msgs/msg/LaserScan") && message.contains("cannot read"), "{message}")
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(read_bag(&b"not a bag at all"[..], &auto), Err(BagError::Mcap(_))));
}

#[test]
fn bag_trajectories_carry_the_stamps_and_the_reference_heading() {
    let k = kitti();
    let (t, _) = read_bag(&bag("kitti-0001.mcap")[..], &options("/odom", Some("/gps/fix"))).unwrap();
    // The stamps are the KITTI timestamps in integer ns; KITTI's reader takes them as decimals.
    let (times, kt) = (t.t.as_ref().expect("bag times"), k.t.as_ref().unwrap());
    assert_close("t", times, kt, 1e-9);
    assert_eq!(times[0], 0.0);
    let (r, kr) = (t.reference.as_ref().unwrap(), k.reference.as_ref().unwrap());
    // A fix has no heading: the odometry orientation (the OXTS yaw the writer put there).
    assert_close("reference heading", r.heading.as_ref().expect("heading"), kr.heading.as_ref().unwrap(), 1e-12);
    assert_eq!(r.t.as_ref(), Some(times));

    // A pose reference gives its own orientation: /odom as the reference of the twist.
    let (t, _) = read_bag(&bag("kitti-0001.mcap")[..], &options("/wheel/twist", Some("/odom"))).unwrap();
    let r = t.reference.unwrap();
    assert_close("pose reference heading", r.heading.as_ref().unwrap(), kr.heading.as_ref().unwrap(), 1e-12);
    assert_close("twist t", t.t.as_ref().unwrap(), kt, 1e-9);
}
