//! A ROS 2 bag (MCAP) as the body of `POST /v1/predictions`: `Content-Type:
//! application/octet-stream` (or `application/x-mcap`), the options as query parameters with the
//! names of the JSON request's fields (`sigma_v`, `models=exact,paper`, `every`, …) plus the
//! bag's own (`odometry_topic`, `reference_topic`, `imu_topic`, `noise_from_bag`).
//!
//! The bag's rules are those of [`crate::formats::mcap`]; a topic that cannot be resolved is a
//! 422 naming the query parameter and listing the bag's topics, types and message counts.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderMap, StatusCode};
use serde::de::DeserializeOwned;

use super::error::ApiError;
use super::AppState;
use crate::formats::json::FieldError;
use crate::formats::mcap::{read_bag, BagError, BagOptions, TopicInfo};
use crate::formats::Trajectory;
use crate::model::ModelKind;
use crate::predict::{options_from_fields, NoiseSpec, PredictionOptions};

/// The query parameters of a bag request (documented in the OpenAPI document).
#[derive(Debug, Default, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // The fields document the parameters; they are parsed by `parse_query`.
pub struct BagParams {
    /// Topic with the odometry (`nav_msgs/msg/Odometry`, `geometry_msgs/msg/TwistWithCovarianceStamped`
    /// or a pose type); optional when the bag has one such topic.
    odometry_topic: Option<String>,
    /// Topic with the reference (`sensor_msgs/msg/NavSatFix` or a pose type); optional.
    reference_topic: Option<String>,
    /// `sensor_msgs/msg/Imu` topic whose yaw rate gives the heading increments.
    imu_topic: Option<String>,
    /// Per-step sds from the message covariances.
    noise_from_bag: Option<bool>,
    sigma_v: Option<f64>,
    sigma_theta: Option<f64>,
    sigma_beta: Option<f64>,
    /// `gaussian`, `uniform` or `laplace`.
    distribution: Option<String>,
    /// Comma-separated: `exact,paper,linearized`.
    models: Option<String>,
    /// `reference` or `measured`.
    input: Option<String>,
    initial_heading: Option<f64>,
    initial_heading_sd: Option<f64>,
    every: Option<usize>,
    confidence: Option<f64>,
}

/// Whether the request carries a bag rather than JSON.
pub fn is_bag(headers: &HeaderMap) -> bool {
    let Some(value) = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let essence = value.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    essence == "application/octet-stream" || essence == "application/x-mcap"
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

/// Read the bag and the options (CPU work: call on a blocking thread).
pub fn trajectory_and_options(
    query: Option<&str>,
    bag: &[u8],
    max_steps: usize,
) -> Result<(Trajectory, PredictionOptions), ApiError> {
    let (bag_options, options) = parse_query(query.unwrap_or(""), max_steps).map_err(ApiError::InvalidField)?;
    let (trajectory, _info) = read_bag(bag, &bag_options).map_err(bag_error)?;
    Ok((trajectory, options))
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
    }
}

/// `/odom (nav_msgs/msg/Odometry, 108 messages), …`
pub fn describe(topics: &[TopicInfo]) -> String {
    crate::formats::mcap::describe_topics(topics)
}

/// Parse `a=b&c=d` (percent-decoded) into the bag's and the prediction's options; pointers are
/// the parameter names (`/sigma_v`).
pub fn parse_query(query: &str, max_steps: usize) -> Result<(BagOptions, PredictionOptions), FieldError> {
    let mut bag = BagOptions { max_steps, ..Default::default() };
    let mut noise = NoiseSpec::default();
    let mut models = vec![ModelKind::Exact];
    let mut input = crate::model::InputKind::default();
    let (mut initial_heading, mut initial_heading_sd, mut every, mut confidence) = (None, 0.0, 1, 0.95);
    let mut seen: Vec<String> = Vec::new();
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        let key = percent_decode(key).map_err(|e| FieldError::new("", e))?;
        let value = percent_decode(value).map_err(|e| FieldError::new(format!("/{key}"), e))?;
        let pointer = format!("/{key}");
        if seen.contains(&key) {
            return Err(FieldError::new(pointer, "is given twice"));
        }
        seen.push(key.clone());
        let number = |v: &str| -> Result<f64, FieldError> {
            v.parse::<f64>().map_err(|_| FieldError::new(&pointer, format!("{v:?} is not a number")))
        };
        match key.as_str() {
            "odometry_topic" => bag.odometry_topic = Some(value),
            "reference_topic" => bag.reference_topic = Some(value),
            "imu_topic" => bag.imu_topic = Some(value),
            "noise_from_bag" => {
                bag.noise_from_bag = match value.as_str() {
                    "true" | "1" | "" => true,
                    "false" | "0" => false,
                    v => return Err(FieldError::new(pointer, format!("{v:?} is not true or false"))),
                }
            }
            "sigma_v" => noise.sigma_v = number(&value)?,
            "sigma_theta" => noise.sigma_theta = number(&value)?,
            "sigma_beta" => noise.sigma_beta = number(&value)?,
            "distribution" => noise.distribution = enum_value(&pointer, &value)?,
            "input" => input = enum_value(&pointer, &value)?,
            "models" => {
                models = value.split(',').map(|m| enum_value(&pointer, m.trim())).collect::<Result<_, _>>()?;
            }
            "initial_heading" => initial_heading = Some(number(&value)?),
            "initial_heading_sd" => initial_heading_sd = number(&value)?,
            "every" => {
                every =
                    value.parse().map_err(|_| FieldError::new(&pointer, format!("{value:?} is not a whole number")))?
            }
            "confidence" => confidence = number(&value)?,
            other => {
                return Err(FieldError::new(pointer, format!("unknown query parameter {other:?} for a bag request")))
            }
        }
    }
    let options = options_from_fields(noise, models, input, initial_heading, initial_heading_sd, every, confidence)
        .map_err(|mut e| {
            // Query parameters are flat: `/noise/sigma_v` is `sigma_v`, `/models/1` is `models`.
            e.pointer = flat_pointer(&e.pointer);
            e
        })?;
    Ok((bag, options))
}

fn flat_pointer(pointer: &str) -> String {
    match pointer.strip_prefix("/noise") {
        Some(rest) if !rest.is_empty() => rest.to_owned(),
        _ if pointer.starts_with("/models") => "/models".to_owned(),
        _ => pointer.to_owned(),
    }
}

/// A serde enum from its wire name, with the JSON request's error text.
fn enum_value<T: DeserializeOwned>(pointer: &str, value: &str) -> Result<T, FieldError> {
    serde_json::from_value(serde_json::Value::String(value.to_owned()))
        .map_err(|e| FieldError::new(pointer, e.to_string()))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_parameters_have_the_json_names() {
        let (bag, o) =
            parse_query("odometry_topic=%2Fodom&models=exact,paper&sigma_v=0.02&every=5&noise_from_bag", 9).unwrap();
        assert_eq!(bag.odometry_topic.as_deref(), Some("/odom"));
        assert!(bag.noise_from_bag);
        assert_eq!(o.models, vec![ModelKind::Exact, ModelKind::Paper]);
        assert_eq!((o.noise.sigma_v, o.every), (0.02, 5));
        assert_eq!(parse_query("sigma_v=-1", 9).unwrap_err().pointer, "/sigma_v");
        assert_eq!(parse_query("models=exact,exact", 9).unwrap_err().pointer, "/models");
        assert_eq!(parse_query("sigma_v=x", 9).unwrap_err().pointer, "/sigma_v");
        assert_eq!(parse_query("distribution=cauchy", 9).unwrap_err().pointer, "/distribution");
        assert_eq!(parse_query("colour=red", 9).unwrap_err().pointer, "/colour");
        assert_eq!(parse_query("every=1&every=2", 9).unwrap_err().pointer, "/every");
        assert_eq!(parse_query("every=0", 9).unwrap_err().pointer, "/every");
    }
}
