//! A ROS 2 bag (MCAP) as the body of the routes that take trajectories — predictions, jobs,
//! calibrations, evaluations — through one extractor, [`TrajectoryBody`]:
//!
//! * `Content-Type: application/octet-stream` (or `application/x-mcap`): the bag is the body,
//!   the options are query parameters named as the JSON request's fields, flat (`sigma_v` for
//!   `noise.sigma_v`, `stride_s` for `windows.stride_s`, `scale` for `localization.scale`;
//!   lists comma-separated: `models=exact,paper`, `window_lengths_s=10,30`);
//! * `multipart/form-data`: a part `bag` (the file) and an optional part `options`, a JSON
//!   object that is the JSON request without its `trajectory`/`trajectories` (errors point into
//!   it as into the JSON request);
//! * anything else is the JSON request itself.
//!
//! Either way the bag's own options are `odometry_topic`, `reference_topic`, `imu_topic` and
//! `noise_from_bag`, and the bag becomes the request's trajectory (the only one, for the routes
//! that take several). The bag's rules are those of [`crate::formats::mcap`]; a topic that cannot
//! be resolved is a 422 naming the parameter and listing the bag's topics, types and message
//! counts, which `POST /v1/bags/topics` also lists.

use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::Json;
use serde::de::DeserializeOwned;
use serde_json::{Map, Value};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::ApiError;
use super::extract::{parse_json, JsonBody};
use super::AppState;
use crate::formats::json::{FieldError, TrajectoryInput};
use crate::formats::mcap::{read_bag_until, scan_topics, BagError, BagLimits, BagOptions, Topics};
use crate::formats::Trajectory;
use crate::wire::{BagTopic, BagTopics, Problem};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(bag_topics))
}

/// A request whose trajectory may come from a bag.
pub trait BagRequest: DeserializeOwned {
    /// The field holding the trajectory (`trajectory`) or trajectories (`trajectories`).
    const TRAJECTORY_FIELD: &'static str;
    /// The nested objects whose fields are flat query parameters.
    const GROUPS: &'static [Group];
    /// Put the bag's trajectory in the (placeholder) trajectory field.
    fn put_trajectory(&mut self, t: Trajectory);
}

/// A nested object of a request and its fields.
pub struct Group {
    pub field: &'static str,
    pub members: &'static [&'static str],
}

pub const NOISE: Group = Group {
    field: "noise",
    members: &[
        "sigma_v",
        "sigma_theta",
        "sigma_beta",
        "distribution",
        "speed_noise_density",
        "yaw_rate_noise_density",
        "sigma_v_per_m",
        "speed_scale_sd",
        "yaw_rate_bias_sd",
        "speed_scale",
        "yaw_rate_bias",
    ],
};
pub const WINDOWS: Group =
    Group { field: "windows", members: &["stride_s", "max_reference_sd_m", "min_distance_m", "rate_hz"] };
pub const LOCALIZATION: Group = Group {
    field: "localization",
    members: &["scale", "warn_long_radius_m", "error_long_radius_m", "warn_lateral_m", "error_lateral_m"],
};

/// Query parameters whose JSON field is a list (comma-separated in the query).
const LISTS: [&str; 4] = ["models", "fit", "window_lengths_s", "levels"];
/// The bag's own options, not fields of the JSON request.
const BAG_FIELDS: [&str; 4] = ["odometry_topic", "reference_topic", "imu_topic", "noise_from_bag"];

/// The body of a route that takes trajectories: its JSON request, or a bag with options.
pub enum TrajectoryBody {
    Json(Bytes),
    Bag { bag: Bytes, options: BagOptionsSource },
}

/// Where a bag request's options are.
pub enum BagOptionsSource {
    /// The raw query string (flat names).
    Query(String),
    /// The multipart `options` part (the JSON request without its trajectory).
    Json(Bytes),
}

impl FromRequest<AppState> for TrajectoryBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let query = req.uri().query().unwrap_or("").to_owned();
        match body_kind(req.headers()) {
            BodyKind::Bag => Ok(Self::Bag { bag: body(req, state).await?, options: BagOptionsSource::Query(query) }),
            BodyKind::Multipart => {
                refuse_query(&query, "its `options` part")?;
                multipart(req, state).await
            }
            BodyKind::Json => {
                refuse_query(&query, "the JSON body")?;
                Ok(Self::Json(JsonBody::from_request(req, state).await?.0))
            }
        }
    }
}

/// The query carries the options of a bag body only: with any other body its parameters would
/// be ignored, so the first one is refused (400, named), saying where the option goes instead.
fn refuse_query(query: &str, options_go_in: &str) -> Result<(), ApiError> {
    let Some(pair) = query.split('&').find(|p| !p.is_empty()) else { return Ok(()) };
    let raw = pair.split_once('=').map_or(pair, |(name, _)| name);
    let name = percent_decode(raw).unwrap_or_else(|_| raw.to_owned());
    Err(ApiError::BadQuery(FieldError::new(
        format!("/{name}"),
        format!(
            "query parameters are the options of a bag body (application/octet-stream); with this body give \
             `{name}` in {options_go_in}"
        ),
    )))
}

enum BodyKind {
    Json,
    Bag,
    Multipart,
}

fn body_kind(headers: &HeaderMap) -> BodyKind {
    let Some(value) = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()) else {
        return BodyKind::Json;
    };
    match value.split(';').next().unwrap_or("").trim().to_ascii_lowercase().as_str() {
        "application/octet-stream" | "application/x-mcap" => BodyKind::Bag,
        "multipart/form-data" => BodyKind::Multipart,
        _ => BodyKind::Json,
    }
}

/// The parts `bag` and `options` of a multipart body (the body limit holds for the whole body).
async fn multipart(req: Request, state: &AppState) -> Result<TrajectoryBody, ApiError> {
    let limit = state.config.max_body_bytes;
    let failed = |e: axum::extract::multipart::MultipartError| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge { limit }
        } else {
            ApiError::invalid("", format!("the multipart body cannot be read: {}", e.body_text()))
        }
    };
    let mut parts = Multipart::from_request(req, state)
        .await
        .map_err(|e| ApiError::invalid("", format!("the multipart body cannot be read: {}", e.body_text())))?;
    let (mut bag, mut options) = (None, None);
    while let Some(field) = parts.next_field().await.map_err(failed)? {
        let name = field.name().unwrap_or("").to_owned();
        let slot = match name.as_str() {
            "bag" => &mut bag,
            "options" => &mut options,
            other => {
                return Err(ApiError::invalid(
                    format!("/{other}"),
                    format!("unknown multipart part {other:?}: give a part `bag` and optionally `options`"),
                ))
            }
        };
        if slot.is_some() {
            return Err(ApiError::invalid(format!("/{name}"), "this multipart part is given twice"));
        }
        *slot = Some(field.bytes().await.map_err(failed)?);
    }
    let bag = bag.ok_or_else(|| ApiError::invalid("/bag", "the multipart body has no part `bag` (the MCAP file)"))?;
    let options = options.unwrap_or_else(|| Bytes::from_static(b"{}"));
    Ok(TrajectoryBody::Bag { bag, options: BagOptionsSource::Json(options) })
}

/// The body's bytes, with the body limit as a 413.
pub async fn body(req: Request, state: &AppState) -> Result<Bytes, ApiError> {
    let limit = state.config.max_body_bytes;
    match Bytes::from_request(req, state).await {
        Ok(bytes) => Ok(bytes),
        Err(rejection) if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE => {
            Err(ApiError::PayloadTooLarge { limit })
        }
        Err(rejection) => Err(ApiError::invalid("", rejection.body_text())),
    }
}

impl TrajectoryBody {
    /// Bytes of the body as received (a multipart body: its two parts).
    pub fn byte_len(&self) -> usize {
        match self {
            Self::Json(bytes) => bytes.len(),
            Self::Bag { bag, options: BagOptionsSource::Query(query) } => bag.len() + query.len(),
            Self::Bag { bag, options: BagOptionsSource::Json(options) } => bag.len() + options.len(),
        }
    }

    /// Parse the request (CPU work: call on a blocking thread) and hand it to `then`, whose
    /// field errors are reported against the query parameters when the options came from
    /// the query (`/noise/sigma_v` is `/sigma_v`, `/models/1` is `/models`).
    pub fn handle<T: BagRequest, R>(
        self,
        max_steps: usize,
        then: impl FnOnce(T) -> Result<R, ApiError>,
    ) -> Result<R, ApiError> {
        self.handle_until(max_steps, &|| false, then)
    }

    /// [`Self::handle`], with a bag read that ends (as a 408) once `stop()` says so: the
    /// request's cancellation token, so that a bag still being read when its client's
    /// deadline passes stops within milliseconds.
    pub fn handle_until<T: BagRequest, R>(
        self,
        max_steps: usize,
        stop: &dyn Fn() -> bool,
        then: impl FnOnce(T) -> Result<R, ApiError>,
    ) -> Result<R, ApiError> {
        let (bag, source) = match self {
            Self::Json(bytes) => return then(parse_json(&bytes)?),
            Self::Bag { bag, options } => (bag, options),
        };
        let from_query = matches!(source, BagOptionsSource::Query(_));
        let flat = |e: ApiError| if from_query { flatten_error::<T>(e) } else { e };
        let mut options = match source {
            BagOptionsSource::Query(q) => query_to_json(&q, T::GROUPS).map_err(ApiError::InvalidField)?,
            BagOptionsSource::Json(json) => parse_json::<Map<String, Value>>(&json)?,
        };
        let mut bag_options = take_bag_options(&mut options, max_steps)?;
        bag_options.limits = BagLimits::for_source(bag.len() as u64);
        if options.contains_key(T::TRAJECTORY_FIELD) {
            return Err(ApiError::invalid(
                format!("/{}", T::TRAJECTORY_FIELD),
                "the bag is the trajectory: leave this out of the options",
            ));
        }
        let (trajectory, _info) = read_bag_until(&bag[..], &bag_options, stop).map_err(bag_error)?;
        drop(bag);
        let placeholder = Value::Object(Map::new());
        let placeholder =
            if T::TRAJECTORY_FIELD == "trajectories" { Value::Array(vec![placeholder]) } else { placeholder };
        options.insert(T::TRAJECTORY_FIELD.to_owned(), placeholder);
        let json = serde_json::to_vec(&options).map_err(|e| ApiError::Internal(e.to_string()))?;
        let mut request: T = parse_json(&json).map_err(flat)?;
        request.put_trajectory(trajectory);
        then(request).map_err(flat)
    }
}

/// A trajectory input that is the bag's trajectory.
pub fn decoded(t: Trajectory) -> TrajectoryInput {
    TrajectoryInput { decoded: Some(Box::new(t)), ..Default::default() }
}

/// Remove the bag's own options from the request's.
fn take_bag_options(options: &mut Map<String, Value>, max_steps: usize) -> Result<BagOptions, ApiError> {
    let mut bag = BagOptions { max_steps, ..Default::default() };
    for field in BAG_FIELDS {
        let Some(value) = options.remove(field) else { continue };
        let pointer = format!("/{field}");
        if field == "noise_from_bag" {
            bag.noise_from_bag = value.as_bool().ok_or_else(|| ApiError::invalid(&pointer, "must be true or false"))?;
            continue;
        }
        let Value::String(topic) = value else { return Err(ApiError::invalid(pointer, "must be a topic name")) };
        match field {
            "odometry_topic" => bag.odometry_topic = Some(topic),
            "reference_topic" => bag.reference_topic = Some(topic),
            _ => bag.imu_topic = Some(topic),
        }
    }
    Ok(bag)
}

/// The query parameter of a request pointer: the group is dropped, and so is what is inside
/// a list or below a field (`/noise/sigma_v` → `/sigma_v`, `/window_lengths_s/2` →
/// `/window_lengths_s`); the trajectory's own pointers are the body's.
fn flatten_error<T: BagRequest>(e: ApiError) -> ApiError {
    let flatten = |f: FieldError| {
        let mut segments = f.pointer.split('/').skip(1);
        let first = segments.next().unwrap_or("");
        let pointer = if first == T::TRAJECTORY_FIELD || first.is_empty() {
            String::new()
        } else if T::GROUPS.iter().any(|g| g.field == first) {
            segments.next().map_or_else(|| format!("/{first}"), |s| format!("/{s}"))
        } else {
            format!("/{first}")
        };
        FieldError { pointer, message: without_json_position(&f.message).to_owned() }
    };
    match e {
        ApiError::InvalidField(f) => ApiError::InvalidField(flatten(f)),
        ApiError::MalformedJson(f) => ApiError::InvalidField(flatten(f)),
        other => other,
    }
}

/// A serde_json message without its " at line L column C": the position is in the JSON this
/// module built from the query, which the client never saw; the pointer names the parameter.
fn without_json_position(message: &str) -> &str {
    let Some(at) = message.rfind(" at line ") else { return message };
    let rest = &message[at + " at line ".len()..];
    let position = rest.split_once(" column ").is_some_and(|(line, column)| {
        !line.is_empty()
            && !column.is_empty()
            && line.bytes().all(|b| b.is_ascii_digit())
            && column.bytes().all(|b| b.is_ascii_digit())
    });
    if position {
        &message[..at]
    } else {
        message
    }
}

/// Query parameters as the JSON request's options: `a=b&c=d` percent-decoded, a parameter of a
/// group put under it, numbers and `true`/`false` as such, lists split at commas, the bag's
/// own options kept as given (`noise_from_bag` alone is `true`).
pub fn query_to_json(query: &str, groups: &[Group]) -> Result<Map<String, Value>, FieldError> {
    let mut out = Map::new();
    let mut seen: Vec<String> = Vec::new();
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        let key = percent_decode(key).map_err(|e| FieldError::new("", e))?;
        let value = percent_decode(value).map_err(|e| FieldError::new(format!("/{key}"), e))?;
        if seen.contains(&key) {
            return Err(FieldError::new(format!("/{key}"), "is given twice"));
        }
        seen.push(key.clone());
        let json = if BAG_FIELDS[..3].contains(&key.as_str()) {
            Value::String(value)
        } else if key == "noise_from_bag" && value.is_empty() {
            Value::Bool(true)
        } else if LISTS.contains(&key.as_str()) {
            Value::Array(value.split(',').map(|v| scalar(v.trim())).collect())
        } else {
            scalar(&value)
        };
        match groups.iter().find(|g| g.members.contains(&key.as_str())) {
            Some(g) => {
                let group = out.entry(g.field).or_insert_with(|| Value::Object(Map::new()));
                group.as_object_mut().expect("groups are objects").insert(key, json);
            }
            None => {
                out.insert(key, json);
            }
        }
    }
    Ok(out)
}

/// A query value as JSON: a number or boolean when it reads as one, else a string (serde then
/// says what the field expected).
fn scalar(value: &str) -> Value {
    match serde_json::from_str::<Value>(value) {
        Ok(v @ (Value::Number(_) | Value::Bool(_))) => v,
        _ => Value::String(value.to_owned()),
    }
}

/// A bag error as a 422 naming the query parameter (or the body) at fault.
pub fn bag_error(e: BagError) -> ApiError {
    match e {
        BagError::Mcap(message) => ApiError::invalid("", format!("the body is not a readable MCAP file: {message}")),
        BagError::Topics { field, message, topics } => {
            ApiError::invalid(format!("/{field}"), format!("{message}; the bag's topics: {}", describe(&topics)))
        }
        BagError::Message { field, topic, index, message } => {
            ApiError::invalid(format!("/{field}"), format!("topic {topic:?}, message {index}: {message}"))
        }
        BagError::Limit { limit, message } => {
            ApiError::invalid("", format!("the bag is over the `{limit}` limit of one request: {message}"))
        }
        BagError::Stopped => ApiError::RequestTimeout("the request's deadline passed while its bag was read".into()),
    }
}

/// `/odom (nav_msgs/msg/Odometry, 108 messages), …`
pub fn describe(topics: &Topics) -> String {
    crate::formats::mcap::describe_topics(topics)
}

/// List a ROS 2 bag's topics.
///
/// The topics of the bag in the body (MCAP, `application/octet-stream`), with their message
/// types and counts, and whether driftcast reads them: what to pass as `odometry_topic`,
/// `reference_topic` and `imu_topic` to the routes that take a bag.
#[utoipa::path(
    post,
    path = "/v1/bags/topics",
    tag = "predictions",
    request_body(description = "A ROS 2 bag (MCAP)", content((String = "application/octet-stream"))),
    responses(
        (status = 200, description = "The bag's topics", body = BagTopics),
        (status = 408, description = "The request's deadline (`--request-timeout-s`) passed; its work was stopped", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not an octet-stream", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Not a readable MCAP file", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The memory budget (`--memory-budget-bytes`) is in use by other requests; retry after Retry-After", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn bag_topics(State(state): State<AppState>, req: Request) -> Result<Json<BagTopics>, ApiError> {
    if !matches!(body_kind(req.headers()), BodyKind::Bag) {
        return Err(ApiError::UnsupportedMediaType("application/octet-stream (or application/x-mcap)"));
    }
    let bag = body(req, &state).await?;
    let limits = BagLimits::for_source(bag.len() as u64);
    let (topics, truncated) = tokio::task::spawn_blocking(move || scan_topics(&bag[..], limits, &|| false))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(bag_error)?;
    Ok(Json(BagTopics {
        truncated,
        more_topics: topics.more,
        topics: topics
            .listed
            .into_iter()
            .map(|t| BagTopic {
                topic: t.topic,
                message_type: t.message_type.to_string(),
                message_encoding: t.message_encoding,
                message_count: t.message_count,
                supported: t.supported,
            })
            .collect(),
    }))
}

/// `application/x-www-form-urlencoded` decoding: `+` is a space, `%XX` a byte, UTF-8 required.
fn percent_decode(s: &str) -> Result<String, String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'+' => out.push(b' '),
            b'%' => {
                let hex = bytes.get(i + 1..i + 3).and_then(|h| std::str::from_utf8(h).ok());
                let byte = hex.and_then(|h| u8::from_str_radix(h, 16).ok()).ok_or("a bad %-escape")?;
                out.push(byte);
                i += 2;
            }
            b => out.push(b),
        }
        i += 1;
    }
    String::from_utf8(out).map_err(|_| "not UTF-8 after %-decoding".to_owned())
}

impl BagRequest for crate::wire::PredictionRequest {
    const TRAJECTORY_FIELD: &'static str = "trajectory";
    const GROUPS: &'static [Group] = &[NOISE, LOCALIZATION];
    fn put_trajectory(&mut self, t: Trajectory) {
        self.trajectory = decoded(t);
    }
}

impl BagRequest for crate::wire::JobRequest {
    const TRAJECTORY_FIELD: &'static str = "trajectory";
    const GROUPS: &'static [Group] = &[NOISE];
    fn put_trajectory(&mut self, t: Trajectory) {
        self.trajectory = decoded(t);
    }
}

impl BagRequest for crate::wire::CalibrationRequest {
    const TRAJECTORY_FIELD: &'static str = "trajectories";
    const GROUPS: &'static [Group] = &[NOISE, WINDOWS];
    fn put_trajectory(&mut self, t: Trajectory) {
        self.trajectories = vec![decoded(t)];
    }
}

impl BagRequest for crate::wire::OutageRequest {
    const TRAJECTORY_FIELD: &'static str = "trajectories";
    const GROUPS: &'static [Group] = &[NOISE];
    fn put_trajectory(&mut self, t: Trajectory) {
        self.trajectories = vec![decoded(t)];
    }
}

impl BagRequest for crate::wire::EvaluationRequest {
    const TRAJECTORY_FIELD: &'static str = "trajectories";
    const GROUPS: &'static [Group] = &[NOISE, WINDOWS];
    fn put_trajectory(&mut self, t: Trajectory) {
        self.trajectories = vec![decoded(t)];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_parameters_have_the_json_names() {
        let q = query_to_json(
            "odometry_topic=%2Fodom&models=exact,paper&sigma_v=0.02&every=5&noise_from_bag&stride_s=3&callback_url=x",
            &[NOISE, LOCALIZATION],
        )
        .unwrap();
        assert_eq!(
            Value::Object(q),
            serde_json::json!({
                "odometry_topic": "/odom", "models": ["exact", "paper"], "noise": {"sigma_v": 0.02},
                "every": 5, "noise_from_bag": true, "stride_s": 3, "callback_url": "x"
            })
        );
        let q = query_to_json("stride_s=3&window_lengths_s=10,30", &[NOISE, WINDOWS]).unwrap();
        assert_eq!(Value::Object(q), serde_json::json!({"windows": {"stride_s": 3}, "window_lengths_s": [10, 30]}));
        assert_eq!(query_to_json("every=1&every=2", &[]).unwrap_err().pointer, "/every");
        assert_eq!(query_to_json("sigma_v=%zz", &[]).unwrap_err().pointer, "/sigma_v");
    }
}
