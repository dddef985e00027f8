//! The command line, through the real binary.

use std::process::Command;

use crate::helpers::{spawn_app, test_data};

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
    // KITTI OXTS has time: t_s, then the distance travelled, the pose and the reference.
    assert_eq!(&header[..8], ["step", "t_s", "distance_m", "x_m", "y_m", "heading_rad", "ref_x_m", "ref_y_m"]);
    assert!(header.contains(&"exact_var_x_m2") && header.contains(&"paper_var_x_m2"));
    assert!(header.contains(&"exact_ellipse95_semi_major_m") && header.contains(&"exact_ellipse95_orientation_rad"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // 108 frames → 107 steps, reported at 10, 20, …, 100 and 107.
    assert_eq!(rows.len(), 11);
    assert_eq!(rows.last().unwrap()[0], "107");
    assert!(rows.iter().all(|r| r.len() == header.len()));
    let paper_cov = header.iter().position(|h| *h == "paper_cov_xy_m2").unwrap();
    assert_eq!(rows[0][paper_cov], "", "the paper's model has no covariance");
    for col in ["mean_heading_rad", "var_heading_rad2", "cov_x_heading_m_rad", "cov_y_heading_m_rad"] {
        let at = |model: &str| header.iter().position(|h| *h == format!("{model}_{col}")).unwrap();
        assert_eq!(rows[0][at("paper")], "", "the paper's model has no heading terms: {col}");
        let exact: f64 = rows[10][at("exact")].parse().unwrap();
        assert!(exact.is_finite(), "exact_{col}");
    }
    let exact_var: f64 = rows[10][header.iter().position(|h| *h == "exact_var_x_m2").unwrap()].parse().unwrap();
    assert!(exact_var > 0.0 && exact_var.is_finite());
    // Time and distance only grow; the drive lasts about 10 s at 10 Hz.
    let numbers = |col: usize| rows.iter().map(|r| r[col].parse::<f64>().unwrap()).collect::<Vec<_>>();
    for col in [1, 2] {
        assert!(numbers(col).windows(2).all(|w| w[0] < w[1]), "{}", header[col]);
    }
    let t_end = numbers(1)[10];
    assert!((9.0..12.0).contains(&t_end), "{t_end}");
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

/// The first log line of `driftcast serve` with `args`, its stdout going to `stdout`.
fn first_log_line(args: &[&str], stdout: impl FnOnce(&std::path::Path) -> std::process::Stdio) -> String {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("driftcast.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_driftcast"))
        .arg("serve")
        .args(args)
        .current_dir(dir.path())
        .env("DRIFTCAST_ADDR", "127.0.0.1:0")
        .env("DRIFTCAST_DATA_DIR", dir.path())
        .env("RUST_LOG", "info")
        .env_remove("DRIFTCAST_LOG_FORMAT")
        .stdout(stdout(&log))
        .spawn()
        .expect("start driftcast");
    let mut line = String::new();
    if let Some(pipe) = child.stdout.take() {
        BufReader::new(pipe).read_line(&mut line).unwrap();
    } else {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while !line.contains('\n') && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(50));
            line = std::fs::read_to_string(&log).unwrap_or_default();
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    line.lines().next().unwrap_or_default().to_owned()
}

#[test]
fn the_log_written_to_a_pipe_or_a_file_is_plain_text_by_default() {
    let to_file = |log: &std::path::Path| std::fs::File::create(log).unwrap().into();
    let piped = |_: &std::path::Path| std::process::Stdio::piped();
    for (args, line) in [
        (&[][..], first_log_line(&[], to_file)),
        (&[][..], first_log_line(&[], piped)),
        (&["--log-format", "pretty"][..], first_log_line(&["--log-format", "pretty"], piped)),
    ] {
        assert!(line.contains("driftcast listening"), "{args:?}: {line:?}");
        assert!(!line.contains('\u{1b}'), "ANSI escape in the log ({args:?}): {line:?}");
        // Text, not JSON: the default is for people reading it.
        assert!(!line.starts_with('{') && line.contains(" INFO "), "{args:?}: {line:?}");
    }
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
    let heading = header.iter().position(|h| *h == "heading_rad").unwrap();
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

/// The `--output-format json` body of `predict`.
fn predict_json(args: &[&str]) -> serde_json::Value {
    let mut all = vec!["predict"];
    all.extend(args);
    all.extend(["--output-format", "json"]);
    let out = driftcast(&all);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn predict_takes_the_repositorys_example_request_as_the_api_does() {
    let request = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/requests/kitti-2011_09_26_drive_0001.json");
    let body: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(request).unwrap()).unwrap();
    let p = predict_json(&[request]);
    // The request's own options are used, and echoed.
    assert_eq!(p["settings"]["models"], body["models"], "{}", p["settings"]);
    assert_eq!(p["settings"]["source"]["format"], "kitti_oxts");
    assert_eq!(p["steps"], 107);
    // An option on the command line overrides the request's.
    let p = predict_json(&[request, "--models", "paper", "--every", "50", "--sigma-v", "0.02"]);
    assert_eq!(p["settings"]["models"], serde_json::json!(["paper"]));
    assert_eq!(p["step"], serde_json::json!([50, 100, 107]));
    assert_eq!(p["settings"]["noise"]["sigma_v"], 0.02);
    assert_eq!(p["settings"]["noise"]["sigma_theta"], body["noise"]["sigma_theta"]);
}

#[test]
fn predict_detects_every_format_from_the_content() {
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let oxts = test_data("kitti-oxts/2011_09_26_drive_0017_sync.oxts.txt");
    let stamps = test_data("kitti-oxts/2011_09_26_drive_0017_sync.timestamps.txt");
    let cases: [(Vec<&str>, &str); 5] = [
        (vec![drive.to_str().unwrap()], "kitti_oxts"),
        (vec![oxts.to_str().unwrap(), "--timestamps", stamps.to_str().unwrap()], "kitti_oxts"),
        (vec![test_data("tum-freiburg1_xyz-groundtruth-head.txt").to_str().unwrap().to_owned().leak()], "tum"),
        (vec![test_data("kitti-poses-00-head.txt").to_str().unwrap().to_owned().leak()], "kitti_poses"),
        (vec![test_data("euroc-V102_groundtruth-head.csv").to_str().unwrap().to_owned().leak()], "euroc"),
    ];
    for (args, format) in cases {
        let p = predict_json(&args);
        assert_eq!(p["settings"]["source"]["format"], format, "{args:?}");
    }
    // A file of no format: the message names what each format looks like and the option.
    let dir = tempfile::tempdir().unwrap();
    let odd = dir.path().join("odd.txt");
    std::fs::write(&odd, "# three columns\n1 2 3\n4 5 6\n").unwrap();
    let out = driftcast(&["predict", odd.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    for word in ["cannot tell the format", "line 2", "tum 8", "kitti_poses 12", "euroc", "--format"] {
        assert!(err.contains(word), "{word}: {err}");
    }
    // Frame lines without their time file say which option is missing.
    let out = driftcast(&["predict", oxts.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--timestamps"));
}

#[test]
fn a_repeated_timestamp_is_refused_by_name_then_dropped_or_merged_on_request() {
    // Lines 10843–10882 of TUM fr2_desk's ground truth (tests/data/README.md): line 24 here
    // repeats the time of line 23.
    let file = test_data("tum-fr2_desk-groundtruth-repeated-time.txt");
    let file = file.to_str().unwrap();
    let out = driftcast(&["predict", file]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 24") && err.contains("--on-bad-time") && err.contains("drop"), "{err}");
    let dropped = predict_json(&[file, "--on-bad-time", "drop"]);
    assert_eq!(dropped["settings"]["source"]["dropped_records"], 1);
    assert_eq!(dropped["steps"], 38, "40 poses, one dropped: 38 steps");
    let merged = predict_json(&[file, "--on-bad-time", "merge"]);
    assert_eq!(merged["settings"]["source"]["merged_records"], 1);
    assert_eq!(merged["steps"], 38);
    // Merging averages the two poses (x 1.4054 and 1.4044): the paths differ.
    assert_ne!(dropped["reference"], merged["reference"]);
    // With the CSV, the count is reported on stderr.
    let out = driftcast(&["predict", file, "--on-bad-time", "drop"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("read as tum") && err.contains("1 record(s) dropped"), "{err}");
    assert_eq!(String::from_utf8(out.stdout).unwrap().lines().count(), 1 + 38, "a header and one row per step");
}

#[test]
fn the_ground_plane_is_chosen_by_extent_and_can_be_named() {
    // The freiburg1_xyz head moves 0.34 m in x, 0.03 m in y and 0.44 m in z: auto takes x–z.
    let file = test_data("tum-freiburg1_xyz-groundtruth-head.txt");
    let file = file.to_str().unwrap();
    let auto = predict_json(&[file]);
    assert_eq!(auto["settings"]["source"]["plane"], "xz");
    let xy = predict_json(&[file, "--plane", "xy"]);
    assert_eq!(xy["settings"]["source"]["plane"], "xy");
    // evo's x–y path length of the same file (tests/formats.rs), from the reference track
    // (relative to the first pose; every step reported).
    let (rx, ry) = (xy["reference"]["x"].as_array().unwrap(), xy["reference"]["y"].as_array().unwrap());
    let mut previous = (0.0, 0.0);
    let mut length = 0.0;
    for (x, y) in rx.iter().zip(ry) {
        let point = (x.as_f64().unwrap(), y.as_f64().unwrap());
        length += (point.0 - previous.0).hypot(point.1 - previous.1);
        previous = point;
    }
    assert!((length - 0.628985056956).abs() < 1e-9, "{length}");
    // On x–z the same file is another path.
    assert_ne!(auto["reference"], xy["reference"]);
    // The KITTI camera poses lie in x–z.
    let kitti = predict_json(&[test_data("kitti-poses-00-head.txt").to_str().unwrap()]);
    assert_eq!(kitti["settings"]["source"]["plane"], "xz");
    // A plane for a format without one is refused by name.
    let out = driftcast(&["predict", examples_request(), "--plane", "xy"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("plane applies to the pose formats"), "{err}");
}

fn examples_request() -> &'static str {
    concat!(env!("CARGO_MANIFEST_DIR"), "/examples/requests/kitti-2011_09_26_drive_0001.json")
}

#[test]
fn validate_reads_any_format_with_its_distribution_and_models() {
    let file = test_data("tum-freiburg1_xyz-groundtruth-head.txt");
    let out = driftcast(&[
        "validate",
        file.to_str().unwrap(),
        "--format",
        "tum",
        "--runs",
        "300",
        "--every",
        "100",
        "--models",
        "exact,paper",
        "--distribution",
        "uniform",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8(out.stdout).unwrap();
    assert_eq!(table.lines().filter(|l| l.contains("| exact |")).count(), 1, "{table}");
    assert_eq!(table.lines().filter(|l| l.contains("| paper |")).count(), 1, "{table}");
    assert!(!table.contains("| linearized |"), "{table}");
    // The request file and a drive folder are inputs too.
    let out = driftcast(&["validate", examples_request(), "--runs", "100", "--every", "50", "--models", "exact"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8(out.stdout).unwrap().contains("| kitti-2011_09_26_drive_0001.json | 107 |"));
}

#[test]
fn every_option_has_help_and_each_command_ends_with_examples() {
    for command in ["predict", "validate", "calibrate", "evaluate", "replay"] {
        let out = driftcast(&[command, "-h"]);
        let help = String::from_utf8(out.stdout).unwrap();
        let lines: Vec<&str> = help.lines().collect();
        for (i, line) in lines.iter().enumerate().filter(|(_, l)| l.trim_start().starts_with('-')) {
            // The help is beside the flag, or on the next line, indented deeper (when the
            // flags are too wide for the two to share a line).
            let beside = line.trim_start().split("  ").filter(|s| !s.trim().is_empty()).count() >= 2;
            let next = lines.get(i + 1).copied().unwrap_or("");
            let below = !next.trim_start().starts_with('-')
                && !next.trim().is_empty()
                && next.len() - next.trim_start().len() > line.len() - line.trim_start().len();
            assert!(beside || below, "{command}: no help for {line:?}");
            let text = if beside { *line } else { next };
            assert!(!text.contains('`'), "{command}: rustdoc markup in {text:?}");
        }
        let tail: Vec<&str> = help.trim_end().lines().rev().take_while(|l| !l.starts_with("Examples:")).collect();
        assert!((2..=3).contains(&tail.len()), "{command}: {tail:?}");
        assert!(tail.iter().all(|l| l.trim_start().starts_with("driftcast ")), "{command}: {tail:?}");
    }
}

/// docs/validation.md is what its first line's command writes: its test excerpt, regenerated
/// here from the drive in tests/data through the same `driftcast validate` command lines, is
/// the committed one, byte for byte.
#[test]
fn docs_validation_excerpt_regenerates_from_the_shipped_drive() {
    use driftcast::cli::validation_doc::{test_excerpt, COMMAND};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc = std::fs::read_to_string(root.join("docs/validation.md")).unwrap();
    assert!(doc.starts_with(&format!("<!-- Generated by: {COMMAND} -->\n")), "the command is the first line");
    let regenerated = test_excerpt(&root.join("tests/data/kitti-oxts")).unwrap();
    assert_eq!(
        driftcast::excerpt::committed(&doc).expect("excerpt markers"),
        regenerated,
        "docs/validation.md is stale: rerun the command at its top"
    );
}

/// `driftcast` with `args`, off the async runtime (the server under test runs on it).
async fn driftcast_async(args: Vec<String>) -> std::process::Output {
    tokio::task::spawn_blocking(move || Command::new(env!("CARGO_BIN_EXE_driftcast")).args(&args).output().unwrap())
        .await
        .unwrap()
}

/// The bundled samples with the read options each needs, and the format reading reports
/// (none for a bag).
fn bundled_samples() -> Vec<(Vec<String>, Option<&'static str>)> {
    let data = |p: &str| test_data(p).to_str().unwrap().to_owned();
    let owned = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    vec![
        (vec![data("kitti-oxts/2011_09_26_drive_0001_sync")], Some("kitti_oxts")),
        (
            vec![
                data("kitti-oxts/2011_09_26_drive_0017_sync.oxts.txt"),
                "--timestamps".into(),
                data("kitti-oxts/2011_09_26_drive_0017_sync.timestamps.txt"),
            ],
            Some("kitti_oxts"),
        ),
        (
            [vec![data("kitti-0001.mcap")], owned(&["--odometry-topic", "/odom", "--reference-topic", "/gps/fix"])]
                .concat(),
            None,
        ),
        (vec![data("tum-freiburg1_xyz-groundtruth-head.txt")], Some("tum")),
        (
            [
                vec![data("tum-fr2_desk-groundtruth-repeated-time.txt")],
                owned(&["--on-bad-time", "drop", "--plane", "xy"]),
            ]
            .concat(),
            Some("tum"),
        ),
        (vec![data("euroc-V102_groundtruth-head.csv")], Some("euroc")),
        ([vec![data("kitti-poses-00-head.txt")], owned(&["--rate-hz", "10"])].concat(), Some("kitti_poses")),
    ]
}

/// `validate`, `calibrate` and `evaluate` read every bundled sample as `predict` does, with
/// the same options (issue 27: they took drive folders only, and no --on-bad-time).
#[test]
fn every_command_reads_the_bundled_samples_as_predict_does() {
    // Windows short enough for the short samples, and no minimum path (a desk scene moves a
    // few centimetres).
    let windows = ["--window-lengths", "0.05,1", "--min-distance", "0"];
    for (input, format) in bundled_samples() {
        let input: Vec<&str> = input.iter().map(String::as_str).collect();
        let runs: [Vec<&str>; 4] = [
            [&["predict"][..], &input, &["--every", "1000"]].concat(),
            [&["validate"][..], &input, &["--runs", "50", "--every", "1000", "--models", "exact"]].concat(),
            [&["calibrate"][..], &input, &windows].concat(),
            [&["evaluate"][..], &input, &windows, &["--markdown"]].concat(),
        ];
        for args in runs {
            let out = driftcast(&args);
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert!(out.status.success(), "{args:?}: {stderr}");
            if let Some(format) = format {
                assert!(stderr.contains(&format!("read as {format}")), "{args:?}: {stderr}");
            }
            assert!(!out.stdout.is_empty(), "{args:?}");
        }
    }
}

/// `replay` reads them too, and streams each to the real server.
#[tokio::test]
async fn replay_streams_every_bundled_sample() {
    let app = spawn_app().await;
    let url = format!("ws://{}/v1/stream", app.addr);
    for (i, (input, format)) in bundled_samples().into_iter().enumerate() {
        let vehicle = format!("sample-{i}");
        let mut args = vec!["replay".to_owned()];
        args.extend(input.clone());
        args.extend(["--url", &url, "--vehicle-id", &vehicle, "--speed", "0", "--quiet"].map(String::from));
        let out = driftcast_async(args).await;
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{input:?}: {stderr}");
        if let Some(format) = format {
            assert!(stderr.contains(&format!("read as {format}")), "{input:?}: {stderr}");
        }
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.contains(&format!(" as {vehicle} in ")) && stdout.contains(" steps and "), "{stdout}");
        let state: serde_json::Value =
            app.client.get(app.url(&format!("/v1/vehicles/{vehicle}"))).send().await.unwrap().json().await.unwrap();
        assert!(state["last_seq"].as_u64().unwrap() > 10, "{input:?}: {state}");
    }
    app.stop().await;
}

/// A path that does not exist is said so, by every command that reads one.
#[test]
fn a_missing_path_is_said_so_by_every_command() {
    let missing = "/nonexistent/drive_0027_sync";
    for args in [
        vec!["predict", missing],
        vec!["validate", missing],
        vec!["calibrate", missing],
        vec!["evaluate", missing],
        vec!["replay", missing, "--url", "ws://127.0.0.1:9/v1/stream"],
        vec![
            "predict",
            test_data("kitti-oxts/2011_09_26_drive_0017_sync.oxts.txt").to_str().unwrap().to_owned().leak(),
            "--timestamps",
            missing,
        ],
    ] {
        let out = driftcast(&args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim_end(), format!("driftcast: no such file: {missing}"), "{args:?}");
    }
}

/// A permanent refusal (the vehicle has a live session of another configuration) ends the
/// replay at once with the server's reason, instead of 20 retries (issue 27).
#[tokio::test]
async fn replay_stops_at_a_permanent_refusal_without_retrying() {
    let app = spawn_app().await;
    let url = format!("ws://{}/v1/stream", app.addr);
    let bag = test_data("kitti-oxts/2011_09_26_drive_0001_sync").to_str().unwrap().to_owned();
    let run = |extra: &[&str]| {
        let mut args: Vec<String> =
            [&bag, "--url", &url, "--vehicle-id", "truck-7", "--speed", "0", "--quiet"].map(String::from).to_vec();
        args.insert(0, "replay".into());
        args.extend(extra.iter().map(|s| s.to_string()));
        driftcast_async(args)
    };
    let first = run(&[]).await;
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let second = run(&["--sigma-v", "0.5"]).await;
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("config_mismatch") && err.contains("different configuration") && err.contains("not retried"),
        "{err}"
    );
    assert!(!err.contains("giving up"), "{err}");
    // The summary is printed also when the replay stops early.
    let summary = String::from_utf8_lossy(&second.stdout);
    assert!(
        summary.contains("0 steps and 0 fixes as truck-7 in") && summary.contains("before it gave up"),
        "{summary}"
    );
    app.stop().await;
}

/// `replay` on a bag with a real outage, with the distance alert and the Autoware levels: the
/// summary says how many points have no fix, the peak ellipse and the time at each level.
#[tokio::test]
async fn replay_summarises_alerts_levels_and_the_recordings_outage() {
    let app = spawn_app().await;
    let url = format!("ws://{}/v1/stream", app.addr);
    let bag = test_data("kitti-0001-missing-fix.mcap").to_str().unwrap().to_owned();
    let args = [
        "replay",
        &bag,
        "--odometry-topic",
        "/odom",
        "--reference-topic",
        "/gps/fix",
        "--url",
        &url,
        "--vehicle-id",
        "tunnel-1",
        "--speed",
        "0",
        "--quiet",
        "--fix-every",
        "5",
        "--sigma-theta",
        "0.002",
        "--alert-distance",
        "20",
        "--alert-radius",
        "0.5",
        "--localization",
    ];
    let out = driftcast_async(args.map(String::from).to_vec()).await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("fixes: one every 5 steps where the recording has one ("), "{stdout}");
    assert!(!stdout.contains("(0 of"), "the bag has an outage: {stdout}");
    assert!(stdout.contains("heading sd the odometry's own, dead-reckoned"), "{stdout}");
    assert!(stdout.contains("peak semi-major axis of the lead model's ellipse:"), "{stdout}");
    assert!(stdout.contains("s at warn,") && stdout.contains("s at error (of"), "{stdout}");
    let alerts: u64 = stdout.split(" alerts").next().unwrap().rsplit(' ').next().unwrap().parse().unwrap();
    assert!(alerts >= 2, "a distance alert raised and cleared at least: {stdout}");
    app.stop().await;
}

/// `evaluate --markdown` with a window length no window has: a dash, not `NaN %`.
#[test]
fn evaluate_markdown_shows_a_dash_where_no_window_was_kept() {
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let out = driftcast(&["evaluate", drive.to_str().unwrap(), "--window-lengths", "2,1000", "--markdown"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(!table.contains("NaN"), "{table}");
    let empty = table.lines().find(|l| l.starts_with("| exact | 1000 |")).expect("a row for 1000 s");
    assert_eq!(empty, "| exact | 1000 | 0 | 0 | – | – | – | – | – | – | – | – |", "{table}");
    let full = table.lines().find(|l| l.starts_with("| exact | 2 |")).expect("a row for 2 s");
    assert!(full.contains(" %"), "{full}");
    // Every window is scored (no reference filter by default), and the skips say so.
    assert!(table.contains("Skipped windows"), "{table}");
    assert!(!table.contains("reference accuracy"), "{table}");
    // `--levels` counts the coverage at the levels asked for.
    let out =
        driftcast(&["evaluate", drive.to_str().unwrap(), "--window-lengths", "2", "--levels", "0.9", "--markdown"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(table.contains("in 90 % (cluster 95 % CI)") && !table.contains("in 95 %"), "{table}");
}

/// `predict … | head`: the reader leaving is no error (exit 0, nothing on stderr).
#[test]
fn predict_into_a_closed_pipe_ends_quietly() {
    use std::io::{BufRead, BufReader};
    // 4,543 rows of CSV: far more than a pipe holds, so the writer meets the closed pipe.
    let drive = test_data("kitti-oxts/2011_09_30_drive_0033_sync.oxts.txt");
    let stamps = test_data("kitti-oxts/2011_09_30_drive_0033_sync.timestamps.txt");
    let mut child = Command::new(env!("CARGO_BIN_EXE_driftcast"))
        .args(["predict", drive.to_str().unwrap(), "--timestamps", stamps.to_str().unwrap(), "--models", "exact,paper"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut first).unwrap();
    assert!(first.starts_with("step,"), "{first}");
    // The reader is dropped here: the pipe is closed.
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {stderr}", out.status);
    assert!(!stderr.contains("Broken pipe") && !stderr.contains("driftcast:"), "{stderr}");
}

/// calibrate and evaluate say on stderr why a result means nothing (the JSON stays on stdout).
#[test]
fn calibrate_and_evaluate_warn_on_stderr_about_ground_truth_only_files() {
    let poses = test_data("kitti-poses-00-head.txt");
    for command in ["calibrate", "evaluate"] {
        let out = driftcast(&[command, poses.to_str().unwrap(), "--rate-hz", "10", "--window-lengths", "2"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{command}: {err}");
        assert!(
            err.contains("driftcast: warning: kitti-poses-00-head.txt: its steps are its reference's own increments"),
            "{command}: {err}"
        );
        serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("the answer is JSON still");
    }
    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let out = driftcast(&["evaluate", drive.to_str().unwrap(), "--window-lengths", "2"]);
    assert!(out.status.success() && !String::from_utf8_lossy(&out.stderr).contains("warning"));
}

#[test]
fn outages_reports_a_real_outage_and_synthetic_ones_and_names_a_bad_option() {
    // Drive 0093 loses its GPS solution (posmode 0) twice; the second is reacquired.
    let base = test_data("kitti-oxts/2011_09_26_drive_0093_sync");
    let (data, timestamps) = (format!("{}.oxts.txt", base.display()), format!("{}.timestamps.txt", base.display()));
    let out = driftcast(&["outages", &data, "--timestamps", &timestamps, "--models", "exact"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let outages = report["outages"].as_array().unwrap();
    assert!(outages.iter().all(|o| o["synthetic"] == false && o["duration_s"].as_f64().unwrap() >= 5.0), "{report}");
    assert!(outages.iter().any(|o| o["models"]["exact"]["nees"].is_number()), "{report}");
    assert!(report["references"][0]["no_fix_points"].as_u64().unwrap() > 0);

    let drive = test_data("kitti-oxts/2011_09_26_drive_0001_sync");
    let out = driftcast(&["outages", drive.to_str().unwrap(), "--mask", "2:3,6:4"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["summary"]["synthetic"], 2, "{}", report["summary"]);
    assert_eq!(report["summary"]["models"]["paper"]["count"], 2);

    let out = driftcast(&["outages", drive.to_str().unwrap(), "--mask", "2:3,8:40"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("option --mask (span 2)") && stderr.contains("outside the recording"), "{stderr}");
    let out = driftcast(&["outages", drive.to_str().unwrap(), "--min-s", "-1"]);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("option --min-s"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
