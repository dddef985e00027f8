//! The README's examples as a new user runs them: its shell blocks through bash, curl and jq
//! against the real server.

use std::path::Path;

use serde_json::Value;

use crate::helpers::spawn_app;

fn readme() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap()
}

/// The first ```sh block after `marker` in the README.
fn sh_block_after(readme: &str, marker: &str) -> String {
    let from = readme.find(marker).unwrap_or_else(|| panic!("README has no {marker:?}"));
    let rest = &readme[from..];
    let start = rest.find("```sh\n").expect("a sh block after the marker") + "```sh\n".len();
    let len = rest[start..].find("```").expect("the block's end");
    rest[start..start + len].to_owned()
}

/// The calibrate block posts a 727 KB drive: as an argument (`-d "$BODY"`) Linux refuses it
/// ("Argument list too long", issue 27); from a file it runs, and each answer is JSON.
#[tokio::test]
async fn the_readme_calibrate_block_runs_as_written() {
    let app = spawn_app().await;
    let block =
        sh_block_after(&readme(), "**Calibrate and check honesty**").replace("http://127.0.0.1:8080", &app.url(""));
    // Run from a scratch folder (the block writes its files where it runs) that sees the
    // repository's test data at the path the README gives.
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests"), dir.path().join("tests")).unwrap();
    let cwd = dir.path().to_owned();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new("bash")
            .arg("-c")
            .arg(format!("set -euo pipefail\n{block}"))
            .current_dir(cwd)
            .output()
            .expect("bash (the README's blocks need bash, curl and jq)")
    })
    .await
    .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the README's calibrate block failed: {stderr}");
    assert!(stderr.is_empty(), "{stderr}");
    let calibration: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("calibration.json")).unwrap()).unwrap();
    assert!(calibration["noise"]["sigma_v"].as_f64().is_some_and(|s| s > 0.0), "{calibration}");
    // The evaluation's answer, then the prediction's.
    let answers: Vec<Value> =
        serde_json::Deserializer::from_slice(&out.stdout).into_iter().collect::<Result<_, _>>().unwrap();
    assert_eq!(answers.len(), 2, "{}", String::from_utf8_lossy(&out.stdout));
    assert!(answers[0]["models"]["exact"].is_array(), "{}", answers[0]);
    assert_eq!(answers[0]["settings"]["noise"], calibration["noise"]);
    assert_eq!(answers[1]["steps"], 3, "{}", answers[1]);
    assert_eq!(answers[1]["settings"]["noise"], calibration["noise"]);
    app.stop().await;
}

/// The vehicle ids the README streams as: `"vehicle_id": "ID"` and `--vehicle-id ID`.
fn vehicle_ids(text: &str, key: &str) -> Vec<String> {
    text.match_indices(key)
        .map(|(i, _)| {
            let rest = text[i + key.len()..].trim_start_matches([' ', '"', ':', '=']);
            rest.chars().take_while(|c| c.is_alphanumeric() || matches!(c, '-' | '_')).collect()
        })
        .collect()
}

/// A reader who runs the stream snippet and then the replay line must not meet a refusal:
/// the snippet's vehicle has a session of another configuration (issue 27).
#[test]
fn the_readmes_replay_streams_as_another_vehicle_than_its_stream_snippet() {
    let readme = readme();
    let snippet = vehicle_ids(&readme, "\"vehicle_id\"");
    let replayed = vehicle_ids(&readme, "--vehicle-id");
    assert!(!snippet.is_empty() && !replayed.is_empty(), "{snippet:?} {replayed:?}");
    for id in &replayed {
        assert!(!snippet.contains(id), "the README replays as {id}, which its stream snippet already started");
    }
}
