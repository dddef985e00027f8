//! RFC 9457 problem documents: what every 4xx and 5xx of the HTTP API answers.

use serde::Serialize;

/// An RFC 9457 problem document.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
#[schema(example = json!({
    "type": "https://driftcast.dev/problems/invalid-field",
    "title": "Invalid field",
    "status": 422,
    "detail": "/noise/sigma_v: a standard deviation cannot be negative",
    "errors": [{"pointer": "/noise/sigma_v", "detail": "a standard deviation cannot be negative"}]
}))]
pub struct Problem {
    /// A URI naming the kind of problem.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the kind of problem.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// What went wrong this time.
    pub detail: String,
    /// The fields at fault, when the problem is in the request body.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub errors: Vec<ProblemField>,
}

/// One field at fault.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ProblemField {
    /// JSON pointer (RFC 6901) into the request body; "" is the whole body.
    pub pointer: String,
    pub detail: String,
}
