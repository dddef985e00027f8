//! `POST /v1/predictions`: a trajectory in, the models' error moments out.

use axum::extract::State;
use axum::http::header;
use axum::http::{HeaderMap, HeaderName, HeaderValue};
use axum::response::{IntoResponse, Response};
use std::io::Write as _;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::bag::TrajectoryBody;
use super::error::ApiError;
use super::middleware::{COMPRESS_IN_HANDLER_BYTES, PREDICTION_AMPLIFICATION};
use super::AppState;
use crate::predict::{settings, stream_csv, write_json, Prediction, WriteError};
use crate::wire::PredictionRequest;
use crate::wire::Problem;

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
            (crate::wire::BagUpload = "multipart/form-data"),
        )
    ),
    params(crate::wire::BagParams),
    responses(
        (status = 200, description = "Moments per reported step, as JSON (the default) or, when `Accept` prefers \
            `text/csv`, as CSV: one row per reported step, the units in the header's names (`step`, `t_s` when the \
            input has time, `distance_m`, `x_m`, `y_m`, `heading_rad`, `ref_x_m`, `ref_y_m` when it has a reference, \
            then per model `<model>_mean_x_m`, `_mean_y_m`, `_var_x_m2`, `_var_y_m2`, `_cov_xy_m2`, `_mean_heading_rad`, \
            `_var_heading_rad2`, `_cov_x_heading_m_rad`, `_cov_y_heading_m_rad` (the last five empty for the \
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
        (status = 408, description = "The request's deadline (`--request-timeout-s`) passed; its work was stopped", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON, or a compressed body", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A field is invalid", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The memory budget (`--memory-budget-bytes`) is in use by other requests; retry after Retry-After", body = Problem,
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
    let (head_tx, head_rx) = tokio::sync::oneshot::channel();
    let (chunks_tx, chunks_rx) = tokio::sync::mpsc::channel(CHUNKS_IN_FLIGHT);
    // Parsing a million-step body, running the models, writing and compressing the answer is
    // CPU work: all of it runs on a blocking thread, which hands the body over in chunks.
    tokio::task::spawn_blocking(move || {
        let body_bytes = body.byte_len() as u64;
        let prepared = (|| {
            let (trajectory, options) = body.handle(max_steps, |request: PredictionRequest| {
                request.into_parts(max_steps).map_err(ApiError::InvalidField)
            })?;
            crate::telemetry::steps_ingested("predictions", trajectory.len() as u64);
            let settings = match representation {
                Representation::Json => None,
                Representation::Csv => Some(
                    serde_json::to_string(&settings(&trajectory, &options))
                        .map_err(|e| ApiError::Internal(e.to_string()))?,
                ),
            };
            Ok((trajectory, options, settings))
        })();
        let (trajectory, options, settings) = match prepared {
            Ok(prepared) => prepared,
            Err(e) => {
                let _ = head_tx.send(Err(e));
                return;
            }
        };
        // What the request reserved of the memory budget, less its trajectory (24 B a step): the
        // whole prediction is held, and its models run once, when it fits there (any body but
        // the tersest, docs/architecture.md); else the writers go a part at a time.
        let hold_bytes =
            PREDICTION_AMPLIFICATION.saturating_mul(body_bytes).saturating_sub(24 * trajectory.len() as u64);
        let mut out = BodyWriter::Pending { start: Vec::new(), head: head_tx, settings, chunks: chunks_tx, gzip };
        let written = match representation {
            Representation::Json => write_json(&trajectory, &options, hold_bytes, &mut out),
            Representation::Csv => stream_csv(&trajectory, &options, hold_bytes, &mut out),
        };
        let sent = match written {
            // Found before the first byte was written: the head is still ours to send.
            Err(WriteError::NonFinite(pointer)) => out.refuse(ApiError::invalid(
                "/trajectory",
                // JSON has no infinity: the moments of absurd inputs (e.g. 1e308 m steps) overflow.
                format!("the prediction overflows ({pointer} is not finite): the steps or noise are too large"),
            )),
            Err(WriteError::Io(e)) => Err(e),
            Ok(()) => out.finish(),
        };
        if let Err(e) = sent {
            tracing::info!(error = %e, "the prediction's response was not sent whole");
        }
    });
    let head = head_rx.await.map_err(|_| ApiError::Internal("the prediction stopped before its answer".into()))??;
    let mut response = match head.body {
        StartOfBody::Whole(body) => ([(header::CONTENT_TYPE, representation.content_type())], body).into_response(),
        StartOfBody::Streamed => {
            let mut chunks_rx = chunks_rx;
            let chunks = futures_util::stream::poll_fn(move |cx| chunks_rx.poll_recv(cx));
            ([(header::CONTENT_TYPE, representation.content_type())], axum::body::Body::from_stream(chunks))
                .into_response()
        }
    };
    let headers = response.headers_mut();
    if let Some(settings) = head.settings {
        // serde_json writes the settings (numbers and ASCII names) as visible ASCII, which a header can hold.
        let value = HeaderValue::from_str(&settings).map_err(|e| ApiError::Internal(e.to_string()))?;
        headers.insert(HeaderName::from_static("driftcast-settings"), value);
    }
    if head.compressed {
        headers.insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
        headers.insert(header::VARY, HeaderValue::from_static("accept, accept-encoding"));
    } else {
        headers.insert(header::VARY, HeaderValue::from_static("accept"));
    }
    Ok(response)
}

/// Bytes handed from the writing thread to the socket at a time, and how many chunks may wait
/// for it: at most 512 KiB of a response is buffered, whatever its size (a 5 M-step answer is
/// 1.4 GB of JSON).
const CHUNK_BYTES: usize = 64 * 1024;
const CHUNKS_IN_FLIGHT: usize = 8;

/// How a response starts: what the writing thread tells the handler once it knows.
struct Head {
    body: StartOfBody,
    /// Gzip-encoded (by the writing thread).
    compressed: bool,
    /// `Driftcast-Settings`, for CSV.
    settings: Option<String>,
}

enum StartOfBody {
    /// The whole body: under [`COMPRESS_IN_HANDLER_BYTES`], sent as is (the compression layer
    /// may still compress it).
    Whole(Vec<u8>),
    /// The body follows in chunks.
    Streamed,
}

type Chunk = std::io::Result<axum::body::Bytes>;

/// The response body as written: its start is held until it is known to be large, then it
/// goes out in chunks (gzipped, at the fast level, when the client takes gzip), as the handler
/// used to send the whole body.
enum BodyWriter {
    Pending {
        start: Vec<u8>,
        head: tokio::sync::oneshot::Sender<Result<Head, ApiError>>,
        settings: Option<String>,
        chunks: tokio::sync::mpsc::Sender<Chunk>,
        gzip: bool,
    },
    Plain(ChunkSender),
    Gzip(std::io::BufWriter<flate2::write::GzEncoder<ChunkSender>>),
    /// Between states, and after an error.
    Closed,
}

fn client_gone() -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the client is gone")
}

impl BodyWriter {
    /// Send the head and go on in chunks.
    fn stream(&mut self) -> std::io::Result<()> {
        let Self::Pending { start, head, settings, chunks, gzip } = std::mem::replace(self, Self::Closed) else {
            return Ok(());
        };
        head.send(Ok(Head { body: StartOfBody::Streamed, compressed: gzip, settings })).map_err(|_| client_gone())?;
        let sender = ChunkSender { chunks, buf: Vec::with_capacity(CHUNK_BYTES), finished: false };
        let mut next = if gzip {
            let encoder = flate2::write::GzEncoder::new(sender, flate2::Compression::fast());
            // serde_json writes a number at a time: deflate works on whole buffers.
            Self::Gzip(std::io::BufWriter::with_capacity(CHUNK_BYTES, encoder))
        } else {
            Self::Plain(sender)
        };
        next.write_all(&start)?;
        *self = next;
        Ok(())
    }

    /// Answer with `error` instead of a body: only before any of the body was sent, which the
    /// writers make sure of (they check before they write); after, the body is cut short.
    fn refuse(self, error: ApiError) -> std::io::Result<()> {
        match self {
            Self::Pending { head, .. } => head.send(Err(error)).map_err(|_| client_gone()),
            _ => Err(std::io::Error::other(format!("refused after the head was sent: {error:?}"))),
        }
    }

    /// End the body: a small one is sent whole; a streamed one is flushed (with the gzip trailer).
    fn finish(self) -> std::io::Result<()> {
        match self {
            Self::Pending { start, head, settings, gzip: _, chunks: _ } => head
                .send(Ok(Head { body: StartOfBody::Whole(start), compressed: false, settings }))
                .map_err(|_| client_gone()),
            Self::Plain(sender) => sender.finish(),
            Self::Gzip(encoder) => encoder.into_inner().map_err(|e| e.into_error())?.finish()?.finish(),
            Self::Closed => Err(client_gone()),
        }
    }
}

impl std::io::Write for BodyWriter {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        match self {
            Self::Pending { start, .. } => {
                start.extend_from_slice(data);
                if start.len() >= COMPRESS_IN_HANDLER_BYTES {
                    self.stream()?;
                }
                Ok(data.len())
            }
            Self::Plain(sender) => sender.write(data),
            Self::Gzip(encoder) => encoder.write(data),
            Self::Closed => Err(client_gone()),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Self::Plain(sender) => sender.flush(),
            Self::Gzip(encoder) => encoder.flush(),
            Self::Pending { .. } | Self::Closed => Ok(()),
        }
    }
}

/// Sends what is written to the response body in chunks of [`CHUNK_BYTES`], waiting while
/// [`CHUNKS_IN_FLIGHT`] are unsent; fails once the client is gone, which stops the writer.
struct ChunkSender {
    chunks: tokio::sync::mpsc::Sender<Chunk>,
    buf: Vec<u8>,
    finished: bool,
}

impl ChunkSender {
    fn send(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK_BYTES));
        self.chunks.blocking_send(Ok(chunk.into())).map_err(|_| client_gone())
    }

    fn finish(mut self) -> std::io::Result<()> {
        self.send()?;
        self.finished = true;
        Ok(())
    }
}

impl std::io::Write for ChunkSender {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= CHUNK_BYTES {
            self.send()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.send()
    }
}

impl Drop for ChunkSender {
    /// A body that stops before its end (an error, a panic) must not look whole to the client:
    /// end it with an error, which aborts the response instead of ending it cleanly.
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.chunks.blocking_send(Err(std::io::Error::other("the prediction stopped before its end")));
        }
    }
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
/// when there is no `Accept`). Ranges that do not parse are ignored, and so is a range whose
/// weight is not an RFC 9110 qvalue (`q=abc`, `q=1.5`: 0 to 1, at most three decimals) — as if
/// it were not there, so `Accept: text/csv;q=abc` alone is JSON, like no `Accept`. (Ignoring
/// rather than a 400: RFC 9110 §12.5.1 lets a server disregard an `Accept` it cannot use, and a
/// response is more use to a client than an error over a header it may not control.)
/// A 406 when both qualities are 0.
fn negotiate(headers: &HeaderMap) -> Result<Representation, ApiError> {
    let ranges: Vec<(mime::Mime, f32)> = headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .filter_map(|range| range.trim().parse::<mime::Mime>().ok())
        .filter_map(|range| {
            let q = super::middleware::element_weight(range.params().map(|(n, v)| (n.as_str(), v.as_str())))?;
            Some((range, q))
        })
        .collect();
    if ranges.is_empty() {
        return Ok(Representation::Json);
    }
    let quality = |target: &mime::Mime| {
        ranges
            .iter()
            .filter_map(|(range, q)| {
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
                Some((specificity, f64::from(*q)))
            })
            .max_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)))
            .map_or((0.0, 0), |(specificity, q)| (q, specificity))
    };
    let (json, csv) = (quality(&mime::APPLICATION_JSON), quality(&mime::TEXT_CSV));
    if json.0 == 0.0 && csv.0 == 0.0 {
        let asked: Vec<String> = ranges.iter().map(|(range, _)| range.to_string()).collect();
        return Err(ApiError::NotAcceptable(format!(
            "Accept: {} allows neither application/json nor text/csv",
            asked.join(", ")
        )));
    }
    let csv_first = csv.0.total_cmp(&json.0).then(csv.1.cmp(&json.1)).is_gt();
    Ok(if csv_first { Representation::Csv } else { Representation::Json })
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
        // Malformed weights (RFC 9110 §12.4.2) make their range malformed: ignored.
        assert_eq!(negotiated(&["text/csv;q=abc"]), Some(Json));
        assert_eq!(negotiated(&["text/csv;q=1.5"]), Some(Json));
        assert_eq!(negotiated(&["text/csv;q=1.5, application/json;q=0.5"]), Some(Json));
        assert_eq!(negotiated(&["application/json;q=2, text/csv;q=0.001"]), Some(Csv));
        assert_eq!(negotiated(&["text/csv;Q=0.9, application/json;q=0.8"]), Some(Csv));
        assert_eq!(negotiated(&["image/png, text/csv;q=0.0001"]), None);
    }
}
