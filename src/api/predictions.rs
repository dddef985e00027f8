//! `POST /v1/predictions`: a trajectory in, the models' error moments out.

use axum::extract::State;
use axum::http::header;
use axum::http::{HeaderMap, HeaderName, HeaderValue};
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
            `multipart/form-data` with parts `bag` and `options` (src/api/bag.rs). \
            Query parameters go with a bag body only: with a JSON or multipart body they are refused (400, \
            naming the parameter)",
        content(
            (PredictionRequest = "application/json", example = json!(super::examples::prediction_request())),
            ("application/octet-stream"),
            (super::bag::BagUpload = "multipart/form-data"),
        )
    ),
    params(super::bag::BagParams),
    responses(
        (status = 200, description = "Moments per reported step, as JSON (the default) or, when `Accept` prefers \
            `text/csv`, as CSV: one row per reported step, the units in the header's names (`step`, `t_s` when the \
            input has time, `distance_m`, `x_m`, `y_m`, `heading_rad`, `ref_x_m`, `ref_y_m` when it has a reference, \
            then per model `<model>_mean_x_m`, `_mean_y_m`, `_var_x_m2`, `_var_y_m2`, `_cov_xy_m2` (empty for the \
            paper's model), `_ellipse95_semi_major_m`, `_ellipse95_semi_minor_m`, `_ellipse95_orientation_rad` (95: \
            the confidence in %), `_long_radius_m`, `_lateral_m`). The CSV's `Driftcast-Settings` header holds the \
            JSON's `settings`.",
            content(
                (Prediction = "application/json", example = json!(super::examples::prediction())),
                (String = "text/csv", example = json!(super::examples::prediction_csv())),
            ),
            headers(
                ("Driftcast-Settings" = String, description = "With `text/csv`: the settings used (the JSON's `settings`), as JSON"),
                ("Vary" = String, description = "`accept` (and `accept-encoding` when compressed)"),
            )),
        (status = 400, description = "Malformed JSON, or a query parameter with a JSON or multipart body", body = Problem, content_type = "application/problem+json"),
        (status = 406, description = "`Accept` allows neither `application/json` nor `text/csv`", body = Problem,
            content_type = "application/problem+json"),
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
    let representation = negotiate(&headers)?;
    let gzip = super::middleware::accepts_gzip(&headers);
    // Parsing a million-step body and running the models is CPU work: keep it off the runtime.
    let answer = tokio::task::spawn_blocking(move || -> Result<(Vec<u8>, bool, Option<String>), ApiError> {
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
        let internal = |e: &dyn std::fmt::Display| ApiError::Internal(e.to_string());
        let (body, settings) = match representation {
            Representation::Json => (serde_json::to_vec(&prediction).map_err(|e| internal(&e))?, None),
            Representation::Csv => {
                let mut csv = Vec::new();
                crate::predict::write_csv(&prediction, &mut csv).map_err(|e| internal(&e))?;
                (csv, Some(serde_json::to_string(&prediction.settings).map_err(|e| internal(&e))?))
            }
        };
        drop(prediction);
        // Compress here, on the blocking thread: the compression layer would do it on the runtime.
        let (body, compressed) = super::middleware::gzip_if_large(body, gzip);
        Ok((body, compressed, settings))
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))??;
    let (body, compressed, settings) = answer;
    let mut response = ([(header::CONTENT_TYPE, representation.content_type())], body).into_response();
    let headers = response.headers_mut();
    if let Some(settings) = settings {
        // serde_json writes the settings (numbers and ASCII names) as visible ASCII, which a header can hold.
        let value = HeaderValue::from_str(&settings).map_err(|e| ApiError::Internal(e.to_string()))?;
        headers.insert(HeaderName::from_static("driftcast-settings"), value);
    }
    if compressed {
        headers.insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
        headers.insert(header::VARY, HeaderValue::from_static("accept, accept-encoding"));
    } else {
        headers.insert(header::VARY, HeaderValue::from_static("accept"));
    }
    Ok(response)
}

/// The representations of a prediction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Representation {
    Json,
    Csv,
}

impl Representation {
    fn content_type(self) -> &'static str {
        match self {
            Self::Json => "application/json",
            Self::Csv => "text/csv; charset=utf-8; header=present",
        }
    }
}

/// Content negotiation on `Accept` (RFC 9110 §12.5.1): each representation gets the quality of
/// the most specific media range that matches it (`text/csv` over `text/*` over `*/*`); the
/// higher quality wins, then the more specific match (`text/csv, */*` is CSV), then JSON (also
/// when there is no `Accept`). Ranges that do not parse are ignored. A 406 when both qualities are 0.
fn negotiate(headers: &HeaderMap) -> Result<Representation, ApiError> {
    let ranges: Vec<mime::Mime> = headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .filter_map(|range| range.trim().parse().ok())
        .collect();
    if ranges.is_empty() {
        return Ok(Representation::Json);
    }
    let quality = |target: &mime::Mime| {
        ranges
            .iter()
            .filter_map(|range| {
                let specificity = if range.type_() == mime::STAR {
                    0
                } else if range.type_() != target.type_() {
                    return None;
                } else if range.subtype() == mime::STAR {
                    1
                } else if range.subtype() == target.subtype() {
                    2
                } else {
                    return None;
                };
                let q = range.get_param("q").map_or(Some(1.0), |q| q.as_str().parse::<f64>().ok())?;
                Some((specificity, q.clamp(0.0, 1.0)))
            })
            .max_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)))
            .map_or((0.0, 0), |(specificity, q)| (q, specificity))
    };
    let (json, csv) = (quality(&mime::APPLICATION_JSON), quality(&mime::TEXT_CSV));
    if json.0 == 0.0 && csv.0 == 0.0 {
        let asked: Vec<String> = ranges.iter().map(ToString::to_string).collect();
        return Err(ApiError::NotAcceptable(format!(
            "Accept: {} allows neither application/json nor text/csv",
            asked.join(", ")
        )));
    }
    let csv_first = csv.0.total_cmp(&json.0).then(csv.1.cmp(&json.1)).is_gt();
    Ok(if csv_first { Representation::Csv } else { Representation::Json })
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

#[cfg(test)]
mod tests {
    use super::*;

    fn negotiated(accept: &[&str]) -> Option<Representation> {
        let mut headers = HeaderMap::new();
        for a in accept {
            headers.append(header::ACCEPT, HeaderValue::from_str(a).unwrap());
        }
        negotiate(&headers).ok()
    }

    #[test]
    fn accept_picks_the_representation_json_by_default() {
        use Representation::{Csv, Json};
        assert_eq!(negotiated(&[]), Some(Json));
        assert_eq!(negotiated(&["*/*"]), Some(Json));
        assert_eq!(negotiated(&["text/csv"]), Some(Csv));
        assert_eq!(negotiated(&["text/*"]), Some(Csv));
        assert_eq!(negotiated(&["application/json;q=0.5, text/csv"]), Some(Csv));
        assert_eq!(negotiated(&["text/csv;q=0.2", "application/json"]), Some(Json));
        assert_eq!(negotiated(&["text/csv, */*"]), Some(Csv), "the more specific match");
        assert_eq!(negotiated(&["text/csv, application/json"]), Some(Json), "a tie goes to JSON");
        assert_eq!(negotiated(&["*/*;q=0.1, text/csv;q=0"]), Some(Json));
        assert_eq!(negotiated(&["not a range"]), Some(Json));
        assert_eq!(negotiated(&["image/png"]), None);
        assert_eq!(negotiated(&["application/problem+json"]), None);
        assert_eq!(negotiated(&["text/csv;q=0, application/json;q=0"]), None);
    }
}
