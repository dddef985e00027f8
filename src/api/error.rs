//! The one error type of the HTTP API, rendered as RFC 9457 `application/problem+json`.
//!
//! Every client mistake names the offending field as a JSON pointer (RFC 6901) in `errors`,
//! so a client can put the message next to the field that caused it.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use crate::formats::json::FieldError;
use crate::wire::{Problem, ProblemField};

/// Everything an API handler can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The body is not well-formed JSON.
    #[error("malformed JSON: {0}")]
    MalformedJson(FieldError),
    /// Well-formed, but a field has the wrong type or value.
    #[error("{0}")]
    InvalidField(FieldError),
    /// The body's `Content-Type` is not one the route reads (those it reads are named).
    #[error("expected Content-Type: {0}")]
    UnsupportedMediaType(&'static str),
    #[error("Content-Encoding {0:?} is not supported: send the body uncompressed")]
    UnsupportedEncoding(String),
    /// A query parameter is missing its type or value.
    #[error("{0}")]
    BadQuery(FieldError),
    #[error("request body is over the limit of {limit} bytes")]
    PayloadTooLarge { limit: usize },
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    MethodNotAllowed(String),
    /// `Accept` allows none of the representations the resource has.
    #[error("{0}")]
    NotAcceptable(String),
    #[error("{detail}")]
    TooManyRequests { detail: String, retry_after_s: u64 },
    #[error("{0}")]
    Unauthorized(String),
    #[error("{0}")]
    Forbidden(String),
    #[error("{0}")]
    Unavailable(String),
    #[error("{0}")]
    Conflict(String),
    #[error("expected a WebSocket upgrade: {0}")]
    UpgradeRequired(String),
    /// The job store has no room (disk full); nothing was stored.
    #[error("{0}")]
    InsufficientStorage(String),
    /// A plain request took longer than the configured timeout.
    #[error("{0}")]
    RequestTimeout(String),
    /// A fault of ours; logged, and reported without internals.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    pub fn invalid(pointer: impl Into<String>, message: impl Into<String>) -> Self {
        Self::InvalidField(FieldError::new(pointer, message))
    }

    pub fn status(&self) -> StatusCode {
        match self {
            Self::MalformedJson(_) => StatusCode::BAD_REQUEST,
            Self::InvalidField(_) => StatusCode::UNPROCESSABLE_ENTITY,
            Self::UnsupportedMediaType(_) | Self::UnsupportedEncoding(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Self::BadQuery(_) => StatusCode::BAD_REQUEST,
            Self::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            Self::NotFound(_) => StatusCode::NOT_FOUND,
            Self::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
            Self::NotAcceptable(_) => StatusCode::NOT_ACCEPTABLE,
            Self::TooManyRequests { .. } => StatusCode::TOO_MANY_REQUESTS,
            Self::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            Self::Forbidden(_) => StatusCode::FORBIDDEN,
            Self::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            Self::Conflict(_) => StatusCode::CONFLICT,
            Self::UpgradeRequired(_) => StatusCode::UPGRADE_REQUIRED,
            Self::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            Self::InsufficientStorage(_) => StatusCode::INSUFFICIENT_STORAGE,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn slug_and_title(&self) -> (&'static str, &'static str) {
        match self {
            Self::MalformedJson(_) => ("malformed-json", "Malformed JSON"),
            Self::InvalidField(_) => ("invalid-field", "Invalid field"),
            Self::UnsupportedMediaType(_) => ("unsupported-media-type", "Unsupported media type"),
            Self::UnsupportedEncoding(_) => ("unsupported-encoding", "Unsupported content encoding"),
            Self::BadQuery(_) => ("bad-query", "Bad query parameter"),
            Self::PayloadTooLarge { .. } => ("payload-too-large", "Payload too large"),
            Self::NotFound(_) => ("not-found", "Not found"),
            Self::MethodNotAllowed(_) => ("method-not-allowed", "Method not allowed"),
            Self::NotAcceptable(_) => ("not-acceptable", "Not acceptable"),
            Self::TooManyRequests { .. } => ("too-many-requests", "Too many requests"),
            Self::Unauthorized(_) => ("unauthorized", "Unauthorized"),
            Self::Forbidden(_) => ("forbidden", "Forbidden"),
            Self::Unavailable(_) => ("unavailable", "Service unavailable"),
            Self::Conflict(_) => ("conflict", "Conflict"),
            Self::UpgradeRequired(_) => ("upgrade-required", "Upgrade required"),
            Self::RequestTimeout(_) => ("request-timeout", "Request timeout"),
            Self::InsufficientStorage(_) => ("insufficient-storage", "Insufficient storage"),
            Self::Internal(_) => ("internal", "Internal error"),
        }
    }

    pub fn problem(&self) -> Problem {
        let (slug, title) = self.slug_and_title();
        let errors = match self {
            Self::MalformedJson(f) | Self::InvalidField(f) | Self::BadQuery(f) => {
                vec![ProblemField { pointer: f.pointer.clone(), detail: f.message.clone() }]
            }
            _ => Vec::new(),
        };
        let detail = match self {
            Self::Internal(_) => "the server failed to handle the request; it has been logged".to_owned(),
            other => other.to_string(),
        };
        Problem {
            kind: format!("https://driftcast.dev/problems/{slug}"),
            title: title.to_owned(),
            status: self.status().as_u16(),
            detail,
            errors,
        }
    }
}

/// The jobs layer's errors, converted here once.
impl From<crate::jobs::JobError> for ApiError {
    fn from(e: crate::jobs::JobError) -> Self {
        use crate::jobs::JobError;
        match e {
            JobError::QueueFull(_) => Self::TooManyRequests { detail: e.to_string(), retry_after_s: 10 },
            JobError::ShuttingDown => Self::Unavailable(e.to_string()),
            JobError::StoreUnavailable(_) => Self::Unavailable(e.to_string()),
            e if e.is_full() => Self::InsufficientStorage(format!(
                "the job store has no room, so nothing was stored ({e}); free disk space or raise --store-max-bytes"
            )),
            e => Self::Internal(e.to_string()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let Self::Internal(msg) = &self {
            tracing::error!(error = %msg, "internal error");
        }
        let status = self.status();
        let body = serde_json::to_vec(&self.problem()).unwrap_or_default();
        let mut response = (status, body).into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
        if let Self::TooManyRequests { retry_after_s, .. } = &self {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_s));
        }
        if let Self::RequestTimeout(_) = &self {
            // The body may be half read; don't reuse the connection.
            headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        response
    }
}
