//! The command line, through the real binary.

use std::process::Command;

use crate::helpers::test_data;

fn driftcast(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_driftcast")).args(args).output().expect("run driftcast")
}

#[test]
fn predict_prints_one_csv_row_per_reported_step_from_a_kitti_drive_folder() {
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let out = driftcast(&[
        "predict",
        drive.to_str().unwrap(),
        "--format",
        "kitti_oxts",
        "--models",
        "exact,paper",
        "--every",
        "10",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[..6], ["step", "x", "y", "heading", "ref_x", "ref_y"]);
    assert!(header.contains(&"exact_var_x") && header.contains(&"paper_var_x"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // 108 frames → 107 steps, reported at 10, 20, …, 100 and 107.
    assert_eq!(rows.len(), 11);
    assert_eq!(rows.last().unwrap()[0], "107");
    assert!(rows.iter().all(|r| r.len() == header.len()));
    let paper_cov = header.iter().position(|h| *h == "paper_cov_xy").unwrap();
    assert_eq!(rows[0][paper_cov], "", "the paper's model has no covariance");
    let exact_var: f64 = rows[10][header.iter().position(|h| *h == "exact_var_x").unwrap()].parse().unwrap();
    assert!(exact_var > 0.0 && exact_var.is_finite());
}

#[test]
fn predict_reads_the_other_formats_and_reports_bad_input_by_line() {
    for (file, format) in [
        ("tum-freiburg1_xyz-groundtruth-head.txt", "tum"),
        ("kitti-poses-00-head.txt", "kitti_poses"),
        ("euroc-V102_groundtruth-head.csv", "euroc"),
    ] {
        let out = driftcast(&["predict", test_data(file).to_str().unwrap(), "--format", format, "--every", "50"]);
        assert!(out.status.success(), "{format}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8(out.stdout).unwrap().lines().count() > 2);
    }
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.txt");
    std::fs::write(&bad, "0 0 0 0 0 0 0 1\n1 1 0 0 0 0 x 1\n").unwrap();
    let out = driftcast(&["predict", bad.to_str().unwrap(), "--format", "tum"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 2") && err.contains("qz"), "{err}");
    let out = driftcast(&["predict", bad.to_str().unwrap(), "--format", "tum", "--sigma-v=-1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("sigma_v"));
}

#[test]
fn the_log_written_to_a_pipe_has_no_colour_codes() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_driftcast"))
        .args(["serve", "--log-format", "pretty"])
        .current_dir(dir.path())
        .env("DRIFTCAST_ADDR", "127.0.0.1:0")
        .env("DRIFTCAST_DATA_DIR", dir.path())
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start driftcast");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let _ = child.kill();
    let _ = child.wait();
    assert!(line.contains("driftcast listening"), "{line:?}");
    assert!(!line.contains('\u{1b}'), "ANSI escape in a piped log: {line:?}");
}

#[test]
fn negative_numbers_are_values_not_flags() {
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let run = |heading: &str| {
        let out = driftcast(&[
            "predict",
            drive.to_str().unwrap(),
            "--format",
            "kitti_oxts",
            "--every",
            "1000",
            "--initial-heading",
            heading,
        ]);
        assert!(out.status.success(), "{heading}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let spaced = run("-1.57");
    let header: Vec<&str> = spaced.lines().next().unwrap().split(',').collect();
    let heading = header.iter().position(|h| *h == "heading").unwrap();
    let first_heading: f64 = spaced.lines().nth(1).unwrap().split(',').nth(heading).unwrap().parse().unwrap();
    // The drive turns by a few degrees only: the heading stays near the given start.
    assert!((first_heading + 1.57).abs() < 0.5, "{first_heading}");
    assert_eq!(spaced, run("-1.57e0"), "the same value in another spelling");
}

#[test]
fn calibrate_writes_noise_that_evaluate_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let out = driftcast(&["calibrate", drive.to_str().unwrap(), "--window-lengths", "2,5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let calibration: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(calibration["windows"].as_u64().unwrap() >= 5, "{calibration}");
    let path = dir.path().join("calibration.json");
    std::fs::write(&path, &out.stdout).unwrap();

    let out = driftcast(&[
        "evaluate",
        drive.to_str().unwrap(),
        "--noise",
        path.to_str().unwrap(),
        "--window-lengths",
        "2,5",
        "--markdown",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    // One header, one rule, and a row per model and length.
    assert_eq!(text.lines().filter(|l| l.starts_with("| exact |")).count(), 2, "{text}");
    assert_eq!(text.lines().filter(|l| l.starts_with("| paper |")).count(), 2);

    let out = driftcast(&["evaluate", drive.to_str().unwrap(), "--window-lengths=-1"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("window-lengths"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn calibrate_reads_a_bag_like_its_kitti_drive() {
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let bag = test_data("kitti-0001.mcap");
    let kitti = driftcast(&["calibrate", drive.to_str().unwrap(), "--window-lengths", "2,5"]);
    let topics = ["--odometry-topic", "/odom", "--reference-topic", "/gps/fix"];
    let mut args = vec!["calibrate", bag.to_str().unwrap(), "--window-lengths", "2,5"];
    args.extend(topics);
    let out = driftcast(&args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (a, b): (serde_json::Value, serde_json::Value) =
        (serde_json::from_slice(&out.stdout).unwrap(), serde_json::from_slice(&kitti.stdout).unwrap());
    assert_eq!(a["windows"], b["windows"]);
    for (name, x) in a["noise"].as_object().unwrap() {
        let (x, y) = (x.as_f64().unwrap_or(0.0), b["noise"][name].as_f64().unwrap_or(0.0));
        assert!((x - y).abs() <= 1e-6 * (1.0 + y.abs()), "{name}: {x} vs {y}");
    }
    // An unresolvable topic names the flag and lists the bag.
    let out = driftcast(&["evaluate", bag.to_str().unwrap(), "--odometry-topic", "/nope"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--odometry-topic") && err.contains("/wheel/twist"), "{err}");
}
