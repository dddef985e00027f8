//! The JSON messages of `GET /v1/stream`, one named struct per message type so that the
//! OpenAPI document can publish them, and the two tagged enums that carry them on the wire.
//!
//! The noise, model and input fields of [`StartMessage`] are the ones of `POST /v1/predictions`
//! ([`NoiseSpec`], [`ModelKind`], [`InputKind`]) with the same defaults — except `input`, which
//! defaults to `measured` here: a fleet logger has only its own odometry, never the truth.

use std::collections::BTreeMap;

use serde::de::value::MapAccessDeserializer;
use serde::de::{DeserializeSeed, Deserializer, IgnoredAny, MapAccess, Visitor};
use serde::{Deserialize, Serialize};

use crate::honesty::{CoverageSummary, FixScore};
use crate::model::{Ellipse, InputKind, LocalizationThresholds, ModelKind, Moments};
use crate::predict::{
    default_confidence, default_every, default_models, DiagnosticLevel, LocalizationMoments, LocalizationSpec,
    NoiseSpec,
};

/// What a client sends.
// (Parsed with [`ClientSeed`], which reads the tag and then its struct in one pass.)
#[derive(Debug, Clone, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    Start(StartMessage),
    Step(StepMessage),
    Steps(StepsMessage),
    Fix(FixMessage),
}

/// A client message read by its `type` tag, or why its tag is refused.
// One lives per message on the hot path: boxing the large variant would cost an allocation each.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Parsed {
    Message(ClientMessage),
    /// The tag is missing or unknown, or the message needs a started session.
    Refused(ErrorMessage),
    /// The tag came after other fields: parse again with the tag as the seed.
    Again(Tag),
}

/// Reads a client message in one pass when its `type` comes first (as every documented
/// example has it): the tag picks the struct that reads the rest of the same object, so errors
/// keep their JSON pointers. A tag after other fields costs a second pass (serde could buffer
/// the fields before it, but errors in buffered fields lose their pointers).
#[derive(Debug, Clone, Copy)]
pub struct ClientSeed {
    /// Whether the connection has started a session: before, steps and fixes are refused unread.
    pub started: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tag {
    Start,
    Step,
    Steps,
    Fix,
}

impl ClientSeed {
    /// The tag's variant, or the error reply it gets.
    fn resolve(&self, tag: Option<&str>) -> Result<Tag, ErrorMessage> {
        let tag = match tag {
            None => return Err(invalid("/type", "missing: expected start, step, steps or fix")),
            Some("start") => return Ok(Tag::Start),
            Some("step") => Tag::Step,
            Some("steps") => Tag::Steps,
            Some("fix") => Tag::Fix,
            Some(other) => {
                return Err(invalid(
                    "/type",
                    &format!("unknown message type {other:?}: expected start, step, steps or fix"),
                ))
            }
        };
        if !self.started {
            return Err(ErrorMessage::new("not_started", "/type", "send a start message first"));
        }
        Ok(tag)
    }
}

fn invalid(pointer: &str, detail: &str) -> ErrorMessage {
    ErrorMessage::new("invalid_field", pointer, detail)
}

impl Tag {
    /// Read `tag`'s struct from `d`, a whole message or the rest of one after its tag.
    fn read<'de, D: Deserializer<'de>>(self, d: D) -> Result<ClientMessage, D::Error> {
        Ok(match self {
            Tag::Start => ClientMessage::Start(StartMessage::deserialize(d)?),
            Tag::Step => ClientMessage::Step(StepMessage::deserialize(d)?),
            Tag::Steps => ClientMessage::Steps(StepsMessage::deserialize(d)?),
            Tag::Fix => ClientMessage::Fix(FixMessage::deserialize(d)?),
        })
    }
}

impl<'de> DeserializeSeed<'de> for ClientSeed {
    type Value = Parsed;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Parsed, D::Error> {
        d.deserialize_map(self)
    }
}

/// The second pass, knowing the tag: the structs read the `type` field as their (ignored) tag.
impl<'de> DeserializeSeed<'de> for Tag {
    type Value = ClientMessage;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<ClientMessage, D::Error> {
        self.read(d)
    }
}

impl<'de> Visitor<'de> for ClientSeed {
    type Value = Parsed;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a JSON object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Parsed, A::Error> {
        let mut first = true;
        let mut tag: Option<Option<String>> = None;
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            if key != "type" {
                map.next_value::<IgnoredAny>()?;
            } else if first {
                let value: Option<String> = map.next_value()?;
                return match self.resolve(value.as_deref()) {
                    Ok(tag) => tag.read(MapAccessDeserializer::new(map)).map(Parsed::Message),
                    Err(refused) => {
                        // Read the rest: a syntax error anywhere is reported as such.
                        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
                        Ok(Parsed::Refused(refused))
                    }
                };
            } else {
                tag = Some(map.next_value()?);
            }
            first = false;
        }
        Ok(match self.resolve(tag.flatten().as_deref()) {
            Ok(tag) => Parsed::Again(tag),
            Err(refused) => Parsed::Refused(refused),
        })
    }
}

/// What the server sends.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Started(StartedMessage),
    Moments(MomentsMessage),
    Ack(AckMessage),
    Alert(AlertMessage),
    DistanceAlert(DistanceAlertMessage),
    LocalizationAlert(LocalizationAlertMessage),
    FixAck(FixAckMessage),
    Miscalibrated(MiscalibratedMessage),
    Checkpointed(CheckpointedMessage),
    Error(ErrorMessage),
}

/// Open (or resume) the session of one vehicle. Must be the first message of a connection.
#[derive(Debug, Clone, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StartMessage {
    /// The `type` tag, read by [`ClientSeed`]; declared so that unknown fields are refused.
    #[serde(rename = "type", default)]
    #[schema(schema_with = tag_start)]
    tag: IgnoredAny,
    /// Names the vehicle; a reconnect with the same id within the session TTL resumes its state.
    /// 1–128 characters, no control characters.
    #[schema(example = "truck-17")]
    pub vehicle_id: String,
    #[serde(default, deserialize_with = "crate::formats::object::object")]
    pub noise: NoiseSpec,
    /// Models to run, each at most once; default `["exact"]`.
    #[serde(default = "default_models")]
    #[schema(min_items = 1, max_items = 3)]
    pub models: Vec<ModelKind>,
    /// What the steps are; default `measured` (a logger has no truth, docs/math.md §4).
    #[serde(default = "default_stream_input")]
    pub input: InputKind,
    /// Initial heading psi0 (rad); default 0.
    #[serde(default)]
    pub initial_heading: Option<f64>,
    /// sd of the initial heading error (rad, Gaussian).
    #[serde(default)]
    #[schema(minimum = 0.0)]
    pub initial_heading_sd: f64,
    /// Send moments every k-th step (seq divisible by k), and always at the end of a batch.
    #[serde(default = "default_every")]
    #[schema(minimum = 1)]
    pub report_every: usize,
    /// Confidence of the error ellipses.
    #[serde(default = "default_confidence")]
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub confidence: f64,
    /// Warn when the error ellipse grows past a radius.
    #[serde(default, deserialize_with = "crate::formats::object::object_opt")]
    pub alert: Option<AlertSpec>,
    /// Scale and thresholds of the Autoware-style localization sizes in every moments message
    /// (default Autoware's). When given, a `localization_alert` is sent whenever the lead
    /// model's long-radius or lateral level changes.
    #[serde(default)]
    pub localization: Option<LocalizationSpec>,
    /// Constant step rate (steps per second): the duration of every step that carries no `dt`
    /// or `t` of its own. The time-based noise terms need it or per-step times.
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0, example = 10.0)]
    pub rate_hz: Option<f64>,
    /// Longest time (s) expected between fixes (or from the start to the first): the exact
    /// model sizes its quadrature of the yaw-rate bias for it (docs/math.md §7.4). Default one
    /// hour; a shorter horizon makes each step cheaper when `yaw_rate_bias_sd` is set.
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0, maximum = 604800.0, example = 60.0)]
    pub horizon_s: Option<f64>,
}

/// The schema of a client message's `type` tag: the one value it may have. The struct's schema
/// refuses unknown fields, so the tag must be one of its properties.
fn tag_schema(tag: &str) -> utoipa::openapi::Object {
    utoipa::openapi::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some([tag]))
        .build()
}

fn tag_start() -> utoipa::openapi::Object {
    tag_schema("start")
}

fn tag_step() -> utoipa::openapi::Object {
    tag_schema("step")
}

fn tag_steps() -> utoipa::openapi::Object {
    tag_schema("steps")
}

fn tag_fix() -> utoipa::openapi::Object {
    tag_schema("fix")
}

pub fn default_stream_input() -> InputKind {
    InputKind::Measured
}

/// Alerts on the dead reckoning: the error ellipse of the exact model (or the first model
/// listed) past a radius, the distance driven since the last fix past a limit, or both. At
/// least one of `radius_m` and `max_distance_m`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AlertSpec {
    /// Radius (m) the semi-major axis must not exceed: an `alert` message when it crosses it.
    #[serde(default)]
    #[schema(example = 5.0, exclusive_minimum = 0.0)]
    pub radius_m: Option<f64>,
    /// Distance (m) the vehicle may drive on dead reckoning alone: a `distance_alert` message
    /// when the distance since the last fix (or the start; the sum of the steps' |v|) passes it,
    /// and another at the next fix. The rule GNSS-denied monitors use (Eagleye's
    /// `th_dr_distance`); it needs no noise model, so it holds when the model is miscalibrated.
    #[serde(default)]
    #[schema(example = 200.0, exclusive_minimum = 0.0)]
    pub max_distance_m: Option<f64>,
    /// Confidence of the ellipse compared with the radius; default 0.95.
    #[serde(default = "default_confidence")]
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub confidence: f64,
    /// How many steps ahead the crossing forecast looks (default and maximum 100 000). A
    /// message spends at most 1,000 model steps on it, so a longer look is spread over
    /// messages (the moments' `forecast_seq` says which seq a forecast is for).
    #[serde(default = "default_forecast_horizon")]
    pub forecast_horizon: u64,
}

pub fn default_forecast_horizon() -> u64 {
    100_000
}

/// One odometry step. `seq` numbers start at 1 and count steps and fixes alike.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepMessage {
    /// The `type` tag, read by [`ClientSeed`]; declared so that unknown fields are refused.
    #[serde(rename = "type", default)]
    #[schema(schema_with = tag_step)]
    tag: IgnoredAny,
    #[schema(minimum = 1)]
    pub seq: u64,
    /// Distance travelled (m).
    pub v: f64,
    /// Heading increment (rad).
    pub theta: f64,
    /// Slip angle (rad); default 0.
    #[serde(default)]
    pub beta: f64,
    /// Per-step sd overrides of the session's noise.
    #[serde(default)]
    pub sigma_v: Option<f64>,
    #[serde(default)]
    pub sigma_theta: Option<f64>,
    #[serde(default)]
    pub sigma_beta: Option<f64>,
    /// Duration of the step (s); default 1/`rate_hz` of the session when it has one.
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub dt: Option<f64>,
}

/// Consecutive steps `first_seq, first_seq + 1, …`, columnar like the JSON trajectory.
#[derive(Debug, Clone, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepsMessage {
    /// The `type` tag, read by [`ClientSeed`]; declared so that unknown fields are refused.
    #[serde(rename = "type", default)]
    #[schema(schema_with = tag_steps)]
    tag: IgnoredAny,
    #[schema(minimum = 1)]
    pub first_seq: u64,
    pub v: Vec<f64>,
    pub theta: Vec<f64>,
    /// All zero when absent.
    #[serde(default)]
    pub beta: Option<Vec<f64>>,
    #[serde(default)]
    pub sigma_v: Option<Vec<f64>>,
    #[serde(default)]
    pub sigma_theta: Option<Vec<f64>>,
    #[serde(default)]
    pub sigma_beta: Option<Vec<f64>>,
    /// Pose times (s) of the batch, like a trajectory's `t`: `len(v) + 1` increasing values,
    /// the start of the first step first. At most one of `t`, `dt`.
    #[serde(default)]
    pub t: Option<Vec<f64>>,
    /// Durations (s) of the batch's steps, like a trajectory's `dt`.
    #[serde(default)]
    pub dt: Option<Vec<f64>>,
}

/// A position fix (GPS, landmark) taking effect after step `seq − 1`; it consumes `seq`.
/// The error restarts from the fix's own uncertainty and the nominal pose jumps to it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FixMessage {
    /// The `type` tag, read by [`ClientSeed`]; declared so that unknown fields are refused.
    #[serde(rename = "type", default)]
    #[schema(schema_with = tag_fix)]
    tag: IgnoredAny,
    #[schema(minimum = 1)]
    pub seq: u64,
    pub x: f64,
    pub y: f64,
    /// Heading at the fix (rad).
    pub heading: f64,
    /// Covariance of the fix's position error `[[xx, xy], [xy, yy]]` (m²); default zero.
    #[serde(default)]
    pub cov: [[f64; 2]; 2],
    /// sd of the fix's heading error (rad, Gaussian); default 0.
    #[serde(default)]
    pub heading_sd: f64,
}

/// The session is open.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct StartedMessage {
    /// Server-side id of the session (stable across resumes).
    pub session: String,
    pub vehicle_id: String,
    /// The last applied seq (0 if none): resend from `seq + 1`.
    pub seq: u64,
    /// Whether an earlier session of this vehicle was resumed.
    pub resumed: bool,
}

/// Everything up to `seq` is durable: it is in the shared session store (replicas behind a
/// gateway, `--database-url`), so a replica's death loses none of it. A logger keeps the steps
/// after the last `checkpointed` seq and, after a reconnect, resends from the `started` seq + 1.
/// A single node (no shared store) never sends it: its sessions outlive connections, not the
/// process.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CheckpointedMessage {
    pub seq: u64,
}

/// Moments after step (or fix) `seq`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct MomentsMessage {
    pub seq: u64,
    pub models: BTreeMap<ModelKind, ModelMoments>,
    pub nominal: NominalPose,
    /// Present when an alert is configured: the seq at which the alert ellipse is forecast to
    /// cross the radius if the speed, turn and noise of step `forecast_seq` continue from
    /// there; null when it is already past the radius, does not cross within the forecast
    /// horizon, or no forecast is complete yet (`forecast_seq` null). Inside a `steps` batch
    /// only the last moments carry it. A message spends at most 1,000 model steps on the
    /// forecast, so one that needs more (a radius far away) is completed by later messages,
    /// and is `forecast_seq` behind `seq` meanwhile (it can then be ≤ `seq`).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<u64>)]
    pub forecast_step: Option<Option<u64>>,
    /// Present with `forecast_step`: the seq the forecast is for, `seq` itself when it is up to
    /// date (always so for a crossing within 250 steps, or within 1,000 when no older forecast
    /// is being completed, and once one is complete while the steps repeat exactly); null
    /// before the first complete forecast after the start or a fix.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<u64>)]
    pub forecast_seq: Option<Option<u64>>,
    /// Present when `alert.max_distance_m` is set: the distance (m) driven since the last fix
    /// (or the start), the sum of the steps' |v|.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distance_since_fix_m: Option<f64>,
}

/// One model's moments at one step: the scalar counterpart of [`crate::predict::ModelSeries`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ModelMoments {
    #[serde(flatten)]
    pub moments: Moments,
    pub ellipse: Ellipse,
    /// Autoware-style sizes at the nominal heading.
    pub localization: LocalizationMoments,
}

impl ModelMoments {
    pub fn new(m: &Moments, confidence: f64, heading: f64, localization: &LocalizationThresholds) -> Self {
        Self {
            moments: *m,
            ellipse: m.ellipse(confidence),
            localization: LocalizationMoments::new(m, heading, localization),
        }
    }
}

/// The nominal dead-reckoned pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct NominalPose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

/// A message that changed nothing: a duplicate (`seq` ≤ last applied) was skipped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct AckMessage {
    /// The last applied seq.
    pub seq: u64,
    pub duplicate: bool,
}

/// The alert ellipse crossed the radius (`exceeded: true`) or came back inside it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct AlertMessage {
    /// The step (or fix) at which it crossed.
    pub seq: u64,
    pub model: ModelKind,
    pub radius_m: f64,
    pub confidence: f64,
    pub semi_major: f64,
    pub exceeded: bool,
    /// The forecast crossing seq, when back below the radius (null otherwise, and inside a
    /// `steps` batch, whose last moments carry the forecast); as in the moments, for step
    /// `forecast_seq`.
    pub forecast_step: Option<u64>,
    /// The seq the forecast is for (see the moments' `forecast_seq`); null when there is none.
    pub forecast_seq: Option<u64>,
}

/// The distance driven since the last fix (or the start) passed `max_distance_m`
/// (`exceeded: true`), or a fix ended the run (`exceeded: false`, `distance_m` the run's length).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct DistanceAlertMessage {
    /// The step at which the distance passed the limit, or the fix that ended the run.
    pub seq: u64,
    pub max_distance_m: f64,
    /// Distance (m) driven since the last fix, at `seq`.
    pub distance_m: f64,
    pub exceeded: bool,
}

/// The lead model's localization level changed (Autoware's `localization_error_monitor` check:
/// the long radius and the lateral size of the error ellipse at `scale` sds against thresholds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct LocalizationAlertMessage {
    /// The step (or fix) after which the level changed.
    pub seq: u64,
    pub model: ModelKind,
    pub scale: f64,
    /// Long radius (m) and its level.
    pub long_radius: f64,
    pub long_radius_level: DiagnosticLevel,
    /// Size lateral to the nominal heading (m) and its level.
    pub lateral: f64,
    pub lateral_level: DiagnosticLevel,
}

/// What a fix revealed, sent before the moments that restart from it: a fix measures the truth,
/// so the dead-reckoned error it shows scores the prediction each model made (docs/math.md §8).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct FixAckMessage {
    /// The fix's seq.
    pub seq: u64,
    /// Dead-reckoned minus fixed position (m). Null, and nothing scored, for the session's first
    /// fix (it places the nominal pose, which starts at an arbitrary origin) and for a fix with
    /// no step since the last one.
    pub error: Option<[f64; 2]>,
    pub models: BTreeMap<ModelKind, FixModelScore>,
}

/// One model's score at a fix and its running coverage over the vehicle's fixes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct FixModelScore {
    /// Null when the fix was not scored (see `error`).
    pub score: Option<FixScore>,
    pub coverage: CoverageSummary,
}

/// The lead model's coverage of the fixes left the band an honest model stays in with 95 %
/// probability (`miscalibrated: true`), or came back into it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct MiscalibratedMessage {
    /// The fix at which it changed.
    pub seq: u64,
    pub model: ModelKind,
    pub miscalibrated: bool,
    pub coverage: CoverageSummary,
}

/// A message was refused; nothing of it was applied and the session goes on.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ErrorMessage {
    /// `malformed_json`, `invalid_field`, `not_started`, `already_started`, `seq_gap`,
    /// `config_mismatch`, `too_many_sessions`.
    pub code: String,
    pub detail: String,
    /// JSON pointer (RFC 6901) of the field at fault; "" is the whole message.
    pub field: String,
    /// For `seq_gap`: the seq the server expects next.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected: Option<u64>,
}

impl ErrorMessage {
    pub fn new(code: &str, field: impl Into<String>, detail: impl Into<String>) -> Self {
        Self { code: code.to_owned(), detail: detail.into(), field: field.into(), expected: None }
    }
}

impl ServerMessage {
    /// The wire form. Serialising these types cannot fail (no maps with non-string keys).
    pub fn to_json(&self) -> String {
        // Sized for a moments message of three models, so it is written without regrowing.
        let mut buf = Vec::with_capacity(1536);
        serde_json::to_writer(&mut buf, self)
            .map_err(|e| e.to_string())
            .and_then(|()| String::from_utf8(buf).map_err(|e| e.to_string()))
            .unwrap_or_else(|e| {
                serde_json::json!({"type": "error", "code": "internal", "detail": e, "field": ""}).to_string()
            })
    }
}

/// The query of `GET /v1/stream`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StreamParams {
    /// The vehicle this connection will start, for a gateway that routes each vehicle to one
    /// replica by it (deploy/nginx.conf hashes on it). When given, the `start` message's
    /// `vehicle_id` must equal it.
    pub vehicle_id: Option<String>,
}
