//! Reading JSON request bodies so that every mistake becomes a problem naming its field.
//!
//! axum's `Json` extractor reports errors as plain text without a field path, so we take the
//! raw bytes ([`JsonBody`]) and deserialise with `serde_path_to_error` ([`parse_json`]), which
//! knows where in the document serde was when it failed. Parsing is left to the handler so
//! that large bodies are parsed on a blocking thread, not on the async runtime.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, StatusCode};
use serde::de::{DeserializeOwned, DeserializeSeed};
use serde_path_to_error::Segment;

use super::error::ApiError;
use super::AppState;
use crate::formats::json::FieldError;

/// A request body declared as JSON, not yet parsed.
pub struct JsonBody(pub Bytes);

impl FromRequest<AppState> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        if !is_json(req.headers().get(header::CONTENT_TYPE)) {
            return Err(ApiError::UnsupportedMediaType("application/json"));
        }
        let limit = state.config.max_body_bytes;
        match Bytes::from_request(req, state).await {
            Ok(bytes) => Ok(Self(bytes)),
            Err(rejection) if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                Err(ApiError::PayloadTooLarge { limit })
            }
            Err(rejection) => Err(ApiError::MalformedJson(FieldError::new("", rejection.body_text()))),
        }
    }
}

fn is_json(content_type: Option<&header::HeaderValue>) -> bool {
    let Some(value) = content_type.and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let essence = value.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    essence == "application/json" || (essence.starts_with("application/") && essence.ends_with("+json"))
}

/// Deserialise `bytes`, turning syntax errors into 400 and type/value errors into 422, both
/// with the JSON pointer of the place serde was at.
///
/// Every request body of this API is an object; serde would otherwise accept an array for a
/// struct, field by position, which no client means.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    parse_json_seed(bytes, std::marker::PhantomData::<T>)
}

/// [`parse_json`] with a seed: a deserialiser that knows its context (the stream's dispatch).
pub fn parse_json_seed<'de, S: DeserializeSeed<'de>>(bytes: &'de [u8], seed: S) -> Result<S::Value, ApiError> {
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        None => return Err(ApiError::MalformedJson(FieldError::new("", "the body is empty; expected a JSON object"))),
        Some(b'{') => {}
        Some(_) => {
            let kind = if bytes.trim_ascii_start().starts_with(b"[") { "an array" } else { "not an object" };
            return Err(ApiError::InvalidField(FieldError::new(
                "",
                format!("the body is {kind}; expected a JSON object"),
            )));
        }
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let mut track = serde_path_to_error::Track::new();
    let value = seed.deserialize(serde_path_to_error::Deserializer::new(&mut de, &mut track)).map_err(|inner| {
        let pointer = json_pointer(&track.path());
        let field = FieldError::new(pointer, inner.to_string());
        match inner.classify() {
            serde_json::error::Category::Data => ApiError::InvalidField(field),
            _ => ApiError::MalformedJson(field),
        }
    })?;
    // Trailing garbage after the document is a syntax error too.
    de.end().map_err(|e| ApiError::MalformedJson(FieldError::new("", e.to_string())))?;
    Ok(value)
}

/// RFC 6901 pointer of a serde path (`trajectory.v[3]` → `/trajectory/v/3`).
fn json_pointer(path: &serde_path_to_error::Path) -> String {
    let mut out = String::new();
    for segment in path.iter() {
        out.push('/');
        match segment {
            Segment::Seq { index } => out.push_str(&index.to_string()),
            Segment::Map { key } | Segment::Enum { variant: key } => {
                out.push_str(&key.replace('~', "~0").replace('/', "~1"))
            }
            Segment::Unknown => out.push('-'),
        }
    }
    out
}

/// A WebSocket upgrade; a plain request gets a 426 problem instead of axum's text rejection.
pub struct WsUpgrade(pub axum::extract::ws::WebSocketUpgrade);

impl<S: Send + Sync> axum::extract::FromRequestParts<S> for WsUpgrade {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut axum::http::request::Parts, state: &S) -> Result<Self, Self::Rejection> {
        axum::extract::ws::WebSocketUpgrade::from_request_parts(parts, state)
            .await
            .map(Self)
            .map_err(|e| ApiError::UpgradeRequired(e.body_text()))
    }
}

/// A refused query string as a problem naming the parameter: serde names it first
/// ("limit: invalid digit found in string"); `known` are the parameters the route takes.
pub fn query_problem(e: &axum::extract::rejection::QueryRejection, known: &[&str]) -> ApiError {
    let text = e.body_text();
    let detail = text.strip_prefix("Failed to deserialize query string: ").unwrap_or(&text).to_owned();
    let name = detail.split_once(':').map(|(n, _)| n.trim()).filter(|n| known.contains(n));
    ApiError::BadQuery(FieldError::new(name.map(|n| format!("/{n}")).unwrap_or_default(), detail))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Doc {
        a: Vec<f64>,
    }

    #[test]
    fn pointers_and_categories() {
        match parse_json::<Doc>(br#"{"a":[1,"x"]}"#) {
            Err(ApiError::InvalidField(f)) => assert_eq!(f.pointer, "/a/1"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(parse_json::<Doc>(br#"{"a":[1,"#), Err(ApiError::MalformedJson(_))));
        assert!(matches!(parse_json::<Doc>(br#"{"a":[1]} x"#), Err(ApiError::MalformedJson(_))));
        assert!(matches!(parse_json::<Doc>(br#"{"a":[NaN]}"#), Err(ApiError::MalformedJson(_))));
        assert!(is_json(Some(&header::HeaderValue::from_static("application/json; charset=utf-8"))));
        assert!(!is_json(Some(&header::HeaderValue::from_static("text/plain"))));
    }
}
