//! The WebSocket messages against their published schemas: every message a real session sends
//! or accepts validates against its named schema in the OpenAPI components and against its
//! message in `openapi/asyncapi.yaml`, and every schema the AsyncAPI document names exists.

use std::collections::BTreeSet;
use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::{kitti_trajectory, spawn_app, spawn_app_with, wait_for_job};
use crate::ws::{Event, WsClient};

/// The generated OpenAPI document.
fn openapi() -> Value {
    serde_json::to_value(driftcast::api::openapi()).unwrap()
}

/// `openapi/asyncapi.yaml` as JSON.
fn asyncapi() -> Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/asyncapi.yaml");
    let text = std::fs::read_to_string(path).expect("openapi/asyncapi.yaml");
    serde_norway::from_str(&text).expect("asyncapi.yaml is YAML")
}

const OPENAPI_REF: &str = "./openapi.json#/components/schemas/";

/// Rewrite the AsyncAPI document's references into the OpenAPI document to local ones.
fn localize(schema: &mut Value) {
    match schema {
        Value::Object(map) => {
            if let Some(Value::String(r)) = map.get_mut("$ref") {
                if let Some(name) = r.strip_prefix(OPENAPI_REF) {
                    *r = format!("#/components/schemas/{name}");
                }
            }
            map.values_mut().for_each(localize);
        }
        Value::Array(items) => items.iter_mut().for_each(localize),
        _ => {}
    }
}

/// Validates instances against schemas that may refer to the OpenAPI components.
struct Schemas {
    openapi: Value,
    asyncapi: Value,
}

impl Schemas {
    fn new() -> Self {
        Self { openapi: openapi(), asyncapi: asyncapi() }
    }

    /// `schema`, with the OpenAPI components beside it so that `#/components/schemas/…` resolves.
    fn validator(&self, schema: &Value) -> jsonschema::Validator {
        let mut root = schema.clone();
        localize(&mut root);
        let root = match root {
            Value::Object(mut map) => {
                map.insert("components".into(), self.openapi["components"].clone());
                Value::Object(map)
            }
            other => panic!("a schema must be an object: {other}"),
        };
        jsonschema::draft202012::new(&root).unwrap_or_else(|e| panic!("bad schema {schema}: {e}"))
    }

    fn assert_valid(&self, schema: &Value, instance: &Value, what: &str) {
        let validator = self.validator(schema);
        let errors: Vec<String> =
            validator.iter_errors(instance).map(|e| format!("{} at {}", e, e.instance_path)).collect();
        assert!(errors.is_empty(), "{what}: {instance}\ndoes not validate against {schema}:\n{}", errors.join("\n"));
    }

    fn assert_invalid(&self, schema: &Value, instance: &Value, what: &str) {
        assert!(!self.validator(schema).is_valid(instance), "{what}: {instance} should not validate");
    }

    /// Check `message` against the named component and against the one message of `channel`
    /// in the AsyncAPI document whose `type` tag is the message's.
    fn check(&self, component: &str, channel: &str, message: &Value) {
        let what = format!("{channel} message {}", message["type"]);
        self.assert_valid(&json!({"$ref": format!("#/components/schemas/{component}")}), message, &what);
        let payloads = self.channel_payloads(channel);
        let tag = message["type"].as_str().unwrap_or_else(|| panic!("untagged message {message}"));
        let (_, payload) = payloads
            .iter()
            .find(|(t, _)| t == tag)
            .unwrap_or_else(|| panic!("asyncapi.yaml has no message {tag:?} on channel {channel}"));
        self.assert_valid(payload, message, &what);
    }

    /// The (tag, payload) of every message of a channel.
    fn channel_payloads(&self, channel: &str) -> Vec<(String, Value)> {
        let messages = self.asyncapi["channels"][channel]["messages"].as_object().expect("channel messages");
        messages
            .values()
            .map(|m| {
                let r = m["$ref"].as_str().expect("a message $ref");
                let name = r.strip_prefix("#/components/messages/").expect("a components message");
                let message = &self.asyncapi["components"]["messages"][name];
                let payload = message["payload"].clone();
                let tag = payload["allOf"][1]["properties"]["type"]["const"].as_str().expect("a type const").to_owned();
                (tag, payload)
            })
            .collect()
    }
}

/// Every `$ref` of a document.
fn refs(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(map) => {
            if let Some(Value::String(r)) = map.get("$ref") {
                out.push(r.clone());
            }
            map.values().for_each(|v| refs(v, out));
        }
        Value::Array(items) => items.iter().for_each(|v| refs(v, out)),
        _ => {}
    }
}

/// Resolve a local JSON pointer reference within `doc`.
fn resolve<'a>(doc: &'a Value, reference: &str) -> Option<&'a Value> {
    doc.pointer(reference.strip_prefix('#')?)
}

#[test]
fn every_asyncapi_reference_resolves_and_every_message_type_is_a_named_schema() {
    let s = Schemas::new();
    assert_eq!(s.asyncapi["asyncapi"], "3.0.0");
    let components = s.openapi["components"]["schemas"].as_object().unwrap();
    // Every message type of the three sockets is a named schema.
    for name in [
        "ClientMessage",
        "StartMessage",
        "StepMessage",
        "StepsMessage",
        "FixMessage",
        "ServerMessage",
        "StartedMessage",
        "MomentsMessage",
        "AckMessage",
        "AlertMessage",
        "FixAckMessage",
        "MiscalibratedMessage",
        "ErrorMessage",
        "JobEvent",
        "JobEventKind",
        "PartialMoments",
        "FleetEvent",
        "FleetSnapshot",
        "VehicleUpdate",
        "VehicleRemoved",
    ] {
        assert!(components.contains_key(name), "{name} is not in the OpenAPI components");
    }
    let mut all = Vec::new();
    refs(&s.asyncapi, &mut all);
    let mut named = BTreeSet::new();
    for r in &all {
        if let Some(name) = r.strip_prefix(OPENAPI_REF) {
            assert!(components.contains_key(name), "asyncapi.yaml refers to {name}, not in the OpenAPI components");
            named.insert(name.to_owned());
        } else {
            assert!(resolve(&s.asyncapi, r).is_some(), "asyncapi.yaml: {r} does not resolve");
        }
    }
    // The channels carry every variant of the tagged unions.
    let channel_tags =
        |channel: &str| -> BTreeSet<String> { s.channel_payloads(channel).into_iter().map(|(t, _)| t).collect() };
    let variant_tags = |union: &str| -> BTreeSet<String> {
        components[union]["oneOf"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v["allOf"][1]["properties"]["type"]["enum"][0].as_str().unwrap().to_owned())
            .collect()
    };
    let stream: BTreeSet<String> =
        variant_tags("ClientMessage").union(&variant_tags("ServerMessage")).cloned().collect();
    assert_eq!(channel_tags("stream"), stream);
    assert_eq!(channel_tags("fleetEvents"), variant_tags("FleetEvent"));
    let kinds: BTreeSet<String> =
        components["JobEventKind"]["enum"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_owned()).collect();
    assert_eq!(channel_tags("jobEvents"), kinds);
    // Every payload schema compiles.
    for channel in ["stream", "jobEvents", "fleetEvents"] {
        for (_, payload) in s.channel_payloads(channel) {
            s.validator(&payload);
        }
    }
    assert!(named.len() >= 12, "{named:?}");
}

#[test]
fn a_client_message_schema_refuses_what_the_server_refuses() {
    let s = Schemas::new();
    let client = json!({"$ref": "#/components/schemas/ClientMessage"});
    s.assert_valid(&client, &json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0}), "step");
    s.assert_invalid(&client, &json!({"type": "step", "seq": 1, "v": 1.0, "theta": 0.0, "x": 1}), "unknown field");
    s.assert_invalid(&client, &json!({"type": "step", "seq": 1, "v": 1.0}), "missing theta");
    s.assert_invalid(&client, &json!({"type": "jump", "seq": 1}), "unknown type");
    s.assert_invalid(&client, &json!({"type": "start", "vehicle_id": "a", "models": ["exakt"]}), "unknown model");
}

/// Send a client message after checking it against its schemas.
async fn send(s: &Schemas, c: &mut WsClient, message: Value) {
    s.check("ClientMessage", "stream", &message);
    c.send(&message).await;
}

/// Receive a server message and check it against its schemas.
async fn recv(s: &Schemas, c: &mut WsClient, seen: &mut BTreeSet<String>) -> Value {
    let m = c.recv().await;
    s.check("ServerMessage", "stream", &m);
    seen.insert(m["type"].as_str().unwrap().to_owned());
    m
}

#[tokio::test]
async fn a_stream_session_speaks_its_published_schemas() {
    let s = Schemas::new();
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    let mut seen = BTreeSet::new();
    // A bad message before start, and a start with every field.
    c.send_text(r#"{"type":"step","seq":1,"v":1.0,"theta":0.0}"#).await;
    assert_eq!(recv(&s, &mut c, &mut seen).await["code"], "not_started");
    let start = json!({
        "type": "start", "vehicle_id": "schema-1",
        "noise": {"sigma_v": 0.05, "sigma_theta": 0.002, "sigma_beta": 0.005, "distribution": "gaussian"},
        "models": ["exact", "paper", "linearized"], "input": "measured",
        "initial_heading": 0.0357, "initial_heading_sd": 0.001, "report_every": 1, "confidence": 0.95,
        "alert": {"radius_m": 0.5, "confidence": 0.95, "forecast_horizon": 1000}
    });
    send(&s, &mut c, start).await;
    let started = recv(&s, &mut c, &mut seen).await;
    assert_eq!(started["type"], "started");
    send(&s, &mut c, json!({"type": "step", "seq": 1, "v": 1.02, "theta": 0.0004, "beta": 0.001})).await;
    assert_eq!(recv(&s, &mut c, &mut seen).await["type"], "moments");
    send(
        &s,
        &mut c,
        json!({"type": "steps", "first_seq": 2, "v": vec![1.0; 40], "theta": vec![0.01; 40], "sigma_v": vec![0.06; 40]}),
    )
    .await;
    // 40 moments, and an alert when the ellipse crosses 0.5 m.
    let mut moments = 0;
    while moments < 40 {
        let m = recv(&s, &mut c, &mut seen).await;
        moments += usize::from(m["type"] == "moments");
    }
    send(
        &s,
        &mut c,
        json!({"type": "fix", "seq": 42, "x": 40.0, "y": 8.0, "heading": 0.4,
                            "cov": [[0.01, 0.0], [0.0, 0.01]], "heading_sd": 0.001}),
    )
    .await;
    // The fix brings the ellipse back inside: moments, and an alert with exceeded false.
    loop {
        let m = recv(&s, &mut c, &mut seen).await;
        if m["type"] == "moments" && m["seq"] == 42 {
            break;
        }
    }
    send(&s, &mut c, json!({"type": "step", "seq": 5, "v": 1.0, "theta": 0.0})).await;
    assert_eq!(recv(&s, &mut c, &mut seen).await["type"], "ack");
    send(&s, &mut c, json!({"type": "step", "seq": 50, "v": 1.0, "theta": 0.0})).await;
    let gap = recv(&s, &mut c, &mut seen).await;
    assert_eq!((gap["code"].as_str(), gap["expected"].as_u64()), (Some("seq_gap"), Some(43)));
    c.send_text(r#"{"type":"step","seq":43,"v":"far","theta":0.0}"#).await;
    assert_eq!(recv(&s, &mut c, &mut seen).await["code"], "invalid_field");
    c.send_text("{not json").await;
    assert_eq!(recv(&s, &mut c, &mut seen).await["code"], "malformed_json");
    // Drain until the last alert, if it is still on its way.
    if !seen.contains("alert") {
        send(&s, &mut c, json!({"type": "step", "seq": 43, "v": 1.0, "theta": 0.0})).await;
        while let Event::Json(m) = tokio::time::timeout(Duration::from_secs(2), c.next_event()).await.unwrap() {
            s.check("ServerMessage", "stream", &m);
            seen.insert(m["type"].as_str().unwrap().to_owned());
            if m["seq"] == 43 {
                break;
            }
        }
    }
    let expected: BTreeSet<String> =
        ["started", "moments", "ack", "alert", "fix_ack", "error"].into_iter().map(String::from).collect();
    assert_eq!(seen, expected);
    app.stop().await;
}

/// Live honesty over the wire (docs/math.md §8): a vehicle whose odometry is three times
/// noisier than its declared noise gets scored `fix_ack`s and a `miscalibrated` alert, all in
/// their published schemas, and the fleet view and `/metrics` show it.
#[tokio::test]
async fn fixes_score_the_prediction_and_an_overconfident_vehicle_is_flagged() {
    use driftcast::model::{DeadReckoner, Step};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let s = Schemas::new();
    let app = spawn_app().await;
    let mut c = WsClient::stream(&app).await;
    let (sigma_v, sigma_theta, fix_sd) = (0.02, 0.002, 0.05);
    let noise = json!({"sigma_v": sigma_v, "sigma_theta": sigma_theta, "sigma_beta": 0.0});
    c.start("honesty-1", json!({"noise": noise, "report_every": 1000})).await;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let n01 = Normal::new(0.0, 1.0).unwrap();
    let mut truth = DeadReckoner::new(0.0, 0.0, 0.0);
    let (mut seq, mut seen, mut last_ack) = (0u64, BTreeSet::new(), Value::Null);
    for interval in 0..40 {
        seq += 1;
        let (fx, fy) = (truth.x + fix_sd * n01.sample(&mut rng), truth.y + fix_sd * n01.sample(&mut rng));
        let var = fix_sd * fix_sd;
        send(
            &s,
            &mut c,
            json!({"type": "fix", "seq": seq, "x": fx, "y": fy, "heading": truth.heading,
                                "cov": [[var, 0.0], [0.0, var]]}),
        )
        .await;
        loop {
            let m = recv(&s, &mut c, &mut seen).await;
            if m["type"] == "fix_ack" {
                assert_eq!(m["seq"], seq);
                assert_eq!(m["error"].is_null(), interval == 0, "{m}");
                last_ack = m;
            } else if m["type"] == "moments" {
                break;
            }
        }
        let (mut v, mut theta) = (Vec::new(), Vec::new());
        for _ in 0..20 {
            truth.push(&Step { v: 1.0, theta: 0.01, beta: 0.0, dt: 0.0 });
            v.push(1.0 + 3.0 * sigma_v * n01.sample(&mut rng));
            theta.push(0.01 + 3.0 * sigma_theta * n01.sample(&mut rng));
        }
        send(&s, &mut c, json!({"type": "steps", "first_seq": seq + 1, "v": v, "theta": theta})).await;
        seq += 20;
        assert_eq!(recv(&s, &mut c, &mut seen).await["seq"], seq);
    }
    assert!(seen.contains("miscalibrated"), "{seen:?}");
    let coverage = &last_ack["models"]["exact"]["coverage"];
    assert_eq!((coverage["fixes"].as_u64(), coverage["miscalibrated"].as_bool()), (Some(39), Some(true)), "{last_ack}");
    let view: Value = app.client.get(app.url("/v1/vehicles/honesty-1")).send().await.unwrap().json().await.unwrap();
    assert_eq!(view["honesty"], *coverage, "{view}");
    let metrics = app.client.get(app.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("driftcast_stream_fixes_scored_total{inside=\"false\"}"), "{metrics}");
    assert!(metrics.contains("driftcast_stream_miscalibrated_total{state=\"raised\"}"), "{metrics}");
    app.stop().await;
}

#[tokio::test]
async fn job_events_speak_their_published_schema() {
    let s = Schemas::new();
    let app = spawn_app().await;
    let body = json!({
        "trajectory": kitti_trajectory("2011_09_26_drive_0001_sync"),
        "runs": 60_000, "seed": 11, "every": 10
    });
    let res: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let id = res["id"].as_str().unwrap().to_owned();
    let mut ws = WsClient::connect(&app, &format!("/v1/jobs/{id}/events")).await;
    let mut seen = BTreeSet::new();
    loop {
        match ws.next_event().await {
            Event::Json(m) => {
                s.check("JobEvent", "jobEvents", &m);
                seen.insert(m["type"].as_str().unwrap().to_owned());
            }
            Event::Close(code, _) => {
                assert_eq!(code, 1000);
                break;
            }
            Event::Ended => panic!("no close frame"),
        }
    }
    assert!(seen.contains("succeeded"), "{seen:?}");
    assert!(seen.contains("snapshot") || seen.len() == 1, "{seen:?}");
    let done = wait_for_job(&app.client, &app.url(&format!("/v1/jobs/{id}")), 60).await;
    s.assert_valid(&json!({"$ref": "#/components/schemas/JobView"}), &done, "GET /v1/jobs/{id}");

    // A cancelled job.
    let body = json!({"trajectory": kitti_trajectory("2011_09_26_drive_0001_sync"), "runs": 1_000_000, "seed": 1});
    let res: Value = app.post_json("/v1/jobs", &body).await.json().await.unwrap();
    let id = res["id"].as_str().unwrap().to_owned();
    let mut ws = WsClient::connect(&app, &format!("/v1/jobs/{id}/events")).await;
    let first = ws.recv().await;
    s.check("JobEvent", "jobEvents", &first);
    app.client.delete(app.url(&format!("/v1/jobs/{id}"))).send().await.unwrap();
    while let Event::Json(m) = ws.next_event().await {
        s.check("JobEvent", "jobEvents", &m);
        seen.insert(m["type"].as_str().unwrap().to_owned());
    }
    assert!(seen.contains("cancelled"), "{seen:?}");

    // What the server sends but a short test cannot provoke: a failure, and progress with
    // partial moments (built as the runner builds them).
    for kind in [driftcast::wire::JobEventKind::Failed, driftcast::wire::JobEventKind::Progress] {
        let failed = kind == driftcast::wire::JobEventKind::Failed;
        let event = driftcast::wire::JobEvent {
            kind,
            id: id.clone(),
            status: if failed { driftcast::wire::JobStatus::Failed } else { driftcast::wire::JobStatus::Running },
            progress: driftcast::wire::JobProgress {
                runs_done: 4096,
                runs_total: 10_000,
                sample_steps_per_s: 3.1e7,
                eta_s: if failed { None } else { Some(0.2) },
                duration_s: failed.then_some(1.3),
                measured_runs_done: None,
            },
            partial: Some(driftcast::wire::PartialMoments {
                step: 107,
                runs: 4096,
                moments: driftcast::model::Moments {
                    mean_x: 1e-4,
                    mean_y: -2e-4,
                    var_x: 0.01,
                    var_y: 0.02,
                    cov_xy: Some(0.001),
                    mean_heading: Some(1e-5),
                    var_heading: Some(4e-4),
                    cov_x_heading: Some(-2e-4),
                    cov_y_heading: Some(3e-4),
                },
            }),
            error: failed.then(|| "internal error".to_owned()),
            result_url: None,
        };
        s.check("JobEvent", "jobEvents", &serde_json::to_value(&event).unwrap());
    }
    app.stop().await;
}

#[tokio::test]
async fn fleet_events_speak_their_published_schema() {
    let s = Schemas::new();
    let app = spawn_app_with(|c| c.stream_session_ttl_s = 1).await;
    let mut fleet = WsClient::connect(&app, "/v1/vehicles/events").await;
    let mut seen = BTreeSet::new();
    let snapshot = fleet.recv().await;
    s.check("FleetEvent", "fleetEvents", &snapshot);
    seen.insert(snapshot["type"].as_str().unwrap().to_owned());

    let mut c = WsClient::stream(&app).await;
    c.start("fleet-schema", json!({"alert": {"radius_m": 100.0}})).await;
    c.send(&json!({"type": "steps", "first_seq": 1, "v": [1.0, 1.0], "theta": [0.0, 0.1]})).await;
    c.recv().await;
    c.recv().await;
    drop(c);
    // A vehicle update; then, once the detached session has expired (1 s), the next change of the
    // registry (another vehicle starting) makes the socket report the removal.
    let m = fleet.recv().await;
    s.check("FleetEvent", "fleetEvents", &m);
    seen.insert(m["type"].as_str().unwrap().to_owned());
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let mut other = WsClient::stream(&app).await;
    other.start("fleet-schema-2", json!({})).await;
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while !seen.contains("vehicle_removed") {
        assert!(std::time::Instant::now() < deadline, "{seen:?}");
        let m = fleet.recv().await;
        s.check("FleetEvent", "fleetEvents", &m);
        seen.insert(m["type"].as_str().unwrap().to_owned());
    }
    assert!(seen.contains("vehicle"), "{seen:?}");
    let list: Value = app.client.get(app.url("/v1/vehicles")).send().await.unwrap().json().await.unwrap();
    s.assert_valid(&json!({"$ref": "#/components/schemas/VehicleList"}), &list, "GET /v1/vehicles");
    app.stop().await;
}

/// The published request schemas refuse what the server refuses and take what it takes: the
/// trajectory is exactly one of its three forms (issue 14: `"trajectory": {}` was valid by the
/// schema), and a seed is any u64 (the schema said int64).
#[tokio::test]
async fn the_trajectory_and_seed_schemas_say_what_the_server_does() {
    let s = Schemas::new();
    let app = crate::helpers::spawn_app().await;
    let trajectory = json!({"$ref": "#/components/schemas/TrajectoryInput"});
    for (instance, accepted) in [
        (json!({}), false),
        (json!({"beta": [0.0]}), false),
        (json!({"v": [1.0]}), false),
        (json!({"v": [1.0], "theta": [0.0], "steps": [{"v": 1.0, "theta": 0.0}]}), false),
        (json!({"v": [1.0], "theta": [0.0], "data": "0 0 0 0 0 0 0 1\n"}), false),
        (json!({"v": [1.0], "theta": [0.0]}), true),
        (json!({"steps": [{"v": 1.0, "theta": 0.0}]}), true),
        // null is absent: it makes no form, and spoils none.
        (json!({"data": null}), false),
        (json!({"v": null, "theta": null}), false),
        (json!({"v": [1.0], "theta": [0.0], "data": null, "format": null}), true),
        (json!({"v": null, "steps": [{"v": 1.0, "theta": 0.0}]}), true),
    ] {
        if accepted {
            s.assert_valid(&trajectory, &instance, "trajectory");
        } else {
            s.assert_invalid(&trajectory, &instance, "trajectory");
        }
        let res = app.post_json("/v1/predictions", &json!({"trajectory": instance})).await;
        assert_eq!(res.status().is_success(), accepted, "{instance}: {}", res.text().await.unwrap());
    }

    let seed = &s.openapi["components"]["schemas"]["JobRequest"]["properties"]["seed"];
    assert_eq!(seed["maximum"], json!(u64::MAX), "{seed}");
    assert_eq!(seed["format"], "uint64", "{seed}");
    let job = |seed: &str| format!(r#"{{"trajectory": {{"v": [1, 1], "theta": [0, 0]}}, "runs": 10, "seed": {seed}}}"#);
    let post = |body: String| {
        app.client.post(app.url("/v1/jobs")).header("content-type", "application/json").body(body).send()
    };
    let res = post(job(&u64::MAX.to_string())).await.unwrap();
    assert_eq!(res.status(), 202);
    assert_eq!(res.json::<Value>().await.unwrap()["seed"], json!(u64::MAX));
    let res = post(job("18446744073709551616")).await.unwrap();
    assert!(res.status().is_client_error(), "{}", res.status());
    let problem: Value = res.json().await.unwrap();
    assert!(problem.to_string().contains("/seed"), "{problem}");
    app.stop().await;
}

/// `on_bad_time` and `plane` change only the formats they apply to; given for another input
/// they are refused, naming the field, and both request schemas say so.
#[tokio::test]
async fn read_options_for_an_input_they_do_not_apply_to_are_refused_as_documented() {
    let s = Schemas::new();
    for request in ["PredictionRequest", "JobRequest"] {
        for (field, default) in [("on_bad_time", "`error`"), ("plane", "`auto`")] {
            let doc = &s.openapi["components"]["schemas"][request]["properties"][field];
            let text = doc.to_string();
            assert!(
                text.contains(&format!("Any value but {default}")) && text.contains("refused (422)"),
                "{request}.{field}: {doc}"
            );
        }
    }
    let app = spawn_app().await;
    let columnar = json!({"v": [1.0, 1.0], "theta": [0.0, 0.0]});
    for (path, extra) in [("/v1/predictions", json!({})), ("/v1/jobs", json!({"runs": 10}))] {
        for (field, value, default) in [("on_bad_time", "drop", "error"), ("plane", "xz", "auto")] {
            let mut body = json!({"trajectory": columnar});
            body.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
            body[field] = json!(default);
            let res = app.post_json(path, &body).await;
            assert!(res.status().is_success(), "{path} {field}={default}: {}", res.status());
            body[field] = json!(value);
            let res = app.post_json(path, &body).await;
            assert_eq!(res.status(), 422, "{path} {field}={value}");
            let problem: Value = res.json().await.unwrap();
            assert_eq!(problem["errors"][0]["pointer"], format!("/{field}"), "{problem}");
        }
    }
    app.stop().await;
}
