//! `POST /v1/predictions`: a trajectory in, the models' error moments out.

use axum::extract::State;
use axum::http::header;
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::TrajectoryBody;
use super::error::{ApiError, Problem};
use super::AppState;
use crate::predict::{predict, Prediction, PredictionRequest};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(create_prediction))
}

/// Predict the error moments of a trajectory.
///
/// Runs the requested models (`exact` by default) over the trajectory and returns, for every
/// reported step, the mean and covariance of the dead-reckoned position error, its error
/// ellipse, and the nominal dead-reckoned pose. Columnar: entry j of every array belongs to
/// step `step[j]`.
#[utoipa::path(
    post,
    path = "/v1/predictions",
    tag = "predictions",
    request_body(
        description = "A JSON request, or a ROS 2 bag (MCAP) as `application/octet-stream` with the options \
            as query parameters (the parameters below, flat: `sigma_v` for `noise.sigma_v`), or as \
            `multipart/form-data` with parts `bag` and `options` (src/api/bag.rs)",
        content(
            (PredictionRequest = "application/json", example = json!(super::examples::prediction_request())),
            ("application/octet-stream"),
            (super::bag::BagUpload = "multipart/form-data"),
        )
    ),
    params(super::bag::BagParams),
    responses(
        (status = 200, description = "Moments per reported step", body = Prediction,
            example = json!(super::examples::prediction())),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON, or a compressed body", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The memory budget for predictions is in use; retry after Retry-After", body = Problem,
            content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn create_prediction(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: TrajectoryBody,
) -> Result<Response, ApiError> {
    let max_steps = state.config.max_steps;
    let gzip = super::middleware::accepts_gzip(&headers);
    // Parsing a million-step body and running the models is CPU work: keep it off the runtime.
    let json = tokio::task::spawn_blocking(move || -> Result<(Vec<u8>, bool), ApiError> {
        let (trajectory, options) = body.handle(max_steps, |request: PredictionRequest| {
            request.into_parts(max_steps).map_err(ApiError::InvalidField)
        })?;
        crate::telemetry::steps_ingested("predictions", trajectory.len() as u64);
        let prediction = predict(&trajectory, &options);
        if let Some(pointer) = non_finite(&prediction) {
            // JSON has no infinity: the moments of absurd inputs (e.g. 1e308 m steps) overflow.
            return Err(ApiError::invalid(
                "/trajectory",
                format!("the prediction overflows ({pointer} is not finite): the steps or noise are too large"),
            ));
        }
        let json = serde_json::to_vec(&prediction).map_err(|e| ApiError::Internal(e.to_string()))?;
        drop(prediction);
        // Compress here, on the blocking thread: the compression layer would do it on the runtime.
        Ok(super::middleware::gzip_if_large(json, gzip))
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))??;
    let mut response = ([(header::CONTENT_TYPE, "application/json")], json.0).into_response();
    if json.1 {
        response.headers_mut().insert(header::CONTENT_ENCODING, axum::http::HeaderValue::from_static("gzip"));
        response.headers_mut().insert(header::VARY, axum::http::HeaderValue::from_static("accept-encoding"));
    }
    Ok(response)
}

/// The JSON pointer (into the response) of the first non-finite number of a prediction.
fn non_finite(p: &Prediction) -> Option<String> {
    fn first(name: &str, values: &[f64]) -> Option<String> {
        values.iter().position(|x| !x.is_finite()).map(|i| format!("{name}/{i}"))
    }
    let n = &p.nominal;
    first("/nominal/x", &n.x)
        .or_else(|| first("/nominal/y", &n.y))
        .or_else(|| first("/nominal/heading", &n.heading))
        .or_else(|| {
            p.models.iter().find_map(|(kind, s)| {
                let at = format!("/models/{}", kind.name());
                let e = &s.ellipse;
                first(&format!("{at}/mean_x"), &s.mean_x)
                    .or_else(|| first(&format!("{at}/mean_y"), &s.mean_y))
                    .or_else(|| first(&format!("{at}/var_x"), &s.var_x))
                    .or_else(|| first(&format!("{at}/var_y"), &s.var_y))
                    .or_else(|| s.cov_xy.as_deref().and_then(|c| first(&format!("{at}/cov_xy"), c)))
                    .or_else(|| first(&format!("{at}/ellipse/semi_major"), &e.semi_major))
                    .or_else(|| first(&format!("{at}/ellipse/semi_minor"), &e.semi_minor))
                    .or_else(|| first(&format!("{at}/ellipse/orientation"), &e.orientation))
            })
        })
}
