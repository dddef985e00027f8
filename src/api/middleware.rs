//! Middleware for running behind a gateway: request spans (with the request id and client
//! address in every log line), timeouts for plain requests, optional bearer-key auth, CORS.
//!
//! Everything here is keyed on the request, never on a route list, so routes added later
//! (the `/v1/stream` and `/v1/vehicles` WebSockets) get the same treatment: WebSocket
//! upgrades are exempt from the timeout, and auth covers the protected path prefixes.

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{ConnectInfo, MatchedPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::request_id::RequestId;

use super::error::ApiError;
use crate::config::ApiKey;

/// Path prefixes that need a key when keys are configured (each also matches its subpaths).
pub const PROTECTED_PREFIXES: &[&str] = &["/v1/jobs", "/v1/stream", "/v1/vehicles"];

/// Is this a WebSocket upgrade request (`Upgrade: websocket`)?
pub fn is_websocket_upgrade(headers: &HeaderMap) -> bool {
    headers
        .get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|p| p.trim().eq_ignore_ascii_case("websocket")))
}

/// The span every request's log lines are in: method, route template, path (no query: it may
/// carry secrets), request id and client address.
pub fn make_span(trust_forwarded_for: bool) -> impl Fn(&Request) -> tracing::Span + Clone {
    move |req: &Request| {
        let request_id =
            req.extensions().get::<RequestId>().and_then(|id| id.header_value().to_str().ok()).unwrap_or("");
        let route = req.extensions().get::<MatchedPath>().map(MatchedPath::as_str).unwrap_or("unmatched");
        let peer = req.extensions().get::<ConnectInfo<SocketAddr>>().map(|c| c.0.ip());
        let client = client_ip(req.headers(), peer, trust_forwarded_for).map(|ip| ip.to_string()).unwrap_or_default();
        tracing::info_span!(
            "request",
            method = %req.method(),
            route,
            path = req.uri().path(),
            request_id,
            client_ip = client,
        )
    }
}

/// The client's address: the TCP peer, or (when the gateway is trusted) the first address of
/// `X-Forwarded-For`, else the first `for=` of `Forwarded` (RFC 7239).
pub fn client_ip(headers: &HeaderMap, peer: Option<IpAddr>, trust_forwarded_for: bool) -> Option<IpAddr> {
    if trust_forwarded_for {
        if let Some(ip) = forwarded_client(headers) {
            return Some(ip);
        }
    }
    peer
}

fn forwarded_client(headers: &HeaderMap) -> Option<IpAddr> {
    let xff = headers.get_all("x-forwarded-for").iter().filter_map(|v| v.to_str().ok()).flat_map(|v| v.split(','));
    if let Some(ip) = xff.map(str::trim).find_map(parse_node) {
        return Some(ip);
    }
    headers
        .get_all(header::FORWARDED)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split([',', ';']))
        .filter_map(|pair| {
            let (k, v) = pair.trim().split_once('=')?;
            k.trim().eq_ignore_ascii_case("for").then(|| v.trim().trim_matches('"'))
        })
        .find_map(parse_node)
}

/// `1.2.3.4`, `1.2.3.4:5678`, `[::1]`, `[::1]:5678` or `::1`.
fn parse_node(s: &str) -> Option<IpAddr> {
    if let Ok(ip) = s.parse::<IpAddr>() {
        return Some(ip);
    }
    if let Ok(sa) = s.parse::<SocketAddr>() {
        return Some(sa.ip());
    }
    s.strip_prefix('[').and_then(|r| r.split(']').next()).and_then(|r| r.parse().ok())
}

/// The routes that are WebSockets (route templates).
pub const WEBSOCKET_ROUTES: &[&str] = &["/v1/stream", "/v1/vehicles/events", "/v1/jobs/{id}/events"];

/// Is this a WebSocket upgrade of a WebSocket route? Only those may outlive the request
/// timeout: an `Upgrade: websocket` header on anything else (a trickled `POST`) is ignored.
fn is_websocket_route_upgrade(req: &Request) -> bool {
    req.method() == Method::GET
        && is_websocket_upgrade(req.headers())
        && req.extensions().get::<MatchedPath>().is_some_and(|m| WEBSOCKET_ROUTES.contains(&m.as_str()))
}

/// Timeout for plain requests (WebSocket upgrades of WebSocket routes pass untouched: a
/// socket lives long).
pub async fn timeout(State(limit): State<Duration>, req: Request, next: Next) -> Response {
    if is_websocket_route_upgrade(&req) {
        return next.run(req).await;
    }
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(response) => response,
        Err(_) => {
            tracing::warn!(timeout_s = limit.as_secs_f64(), "request timed out");
            ApiError::RequestTimeout(format!("the request took longer than {} s", limit.as_secs_f64())).into_response()
        }
    }
}

/// The longest path segment any route or file can have (a file name's limit, 255 bytes).
const MAX_SEGMENT_BYTES: usize = 255;

/// Refusals that need no body: a path segment no resource can have (404, where the static
/// files would fail with ENAMETOOLONG), a compressed body (415: bodies are read as they are,
/// so a gzip body would be parsed as JSON), a transfer coding other than `chunked` (400, see
/// [`unsupported_transfer_coding`]), and a `Content-Length` over the limit (413 at once,
/// before any of the body is read).
pub async fn refuse_early(State(max_body): State<usize>, req: Request, next: Next) -> Response {
    let path = req.uri().path();
    if path.split('/').any(|segment| segment.len() > MAX_SEGMENT_BYTES) {
        return ApiError::NotFound(format!(
            "no resource at this path: a path segment is over {MAX_SEGMENT_BYTES} bytes"
        ))
        .into_response();
    }
    if let Some(encoding) = unsupported_content_coding(req.headers()) {
        return ApiError::UnsupportedEncoding(encoding).into_response();
    }
    if let Some(response) = unsupported_transfer_coding(req.headers()) {
        return response;
    }
    let declared =
        req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > max_body as u64) {
        let mut response = ApiError::PayloadTooLarge { limit: max_body }.into_response();
        // The body stays unread: the connection cannot be reused.
        response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
        return response;
    }
    next.run(req).await
}

/// The elements of every `name` header, each comma list split (RFC 9110 §5.6.1: empty
/// elements do not count), trimmed.
fn list_elements<'a>(headers: &'a HeaderMap, name: header::HeaderName) -> impl Iterator<Item = String> + 'a {
    headers
        .get_all(name)
        .iter()
        .flat_map(|v| String::from_utf8_lossy(v.as_bytes()).split(',').map(|e| e.trim().to_owned()).collect::<Vec<_>>())
        .filter(|e| !e.is_empty())
}

/// The first content coding other than `identity`, in any `Content-Encoding` header (all of
/// them, each a comma list: checking only the first line let `identity` hide a `gzip` after it).
fn unsupported_content_coding(headers: &HeaderMap) -> Option<String> {
    list_elements(headers, header::CONTENT_ENCODING).find(|coding| !coding.eq_ignore_ascii_case("identity"))
}

/// A 400 (with `Connection: close`) for a `Transfer-Encoding` that is not exactly `chunked`.
/// hyper refuses one whose last coding is not `chunked`, but takes `gzip, chunked` and would
/// hand the handler the still gzip-coded body; no other coding is implemented here (RFC 9112
/// §6.1). The body's framing is then in doubt, so the connection is not reused.
///
/// `Transfer-Encoding` together with `Content-Length` never reaches here: hyper drops the
/// `Content-Length`, frames the body by the transfer coding alone and closes the connection
/// after the response (RFC 9112 §6.1 allows exactly that), so nothing can be smuggled behind it.
fn unsupported_transfer_coding(headers: &HeaderMap) -> Option<Response> {
    let codings: Vec<String> = list_elements(headers, header::TRANSFER_ENCODING).collect();
    if codings.is_empty() || (codings.len() == 1 && codings[0].eq_ignore_ascii_case("chunked")) {
        return None;
    }
    let problem = crate::wire::Problem {
        kind: "https://driftcast.dev/problems/unsupported-transfer-coding".into(),
        title: "Unsupported transfer coding".into(),
        status: 400,
        detail: format!(
            "Transfer-Encoding: {} is not supported: send the body with Content-Length or as `chunked` alone",
            codings.join(", ")
        ),
        errors: Vec::new(),
    };
    let mut response =
        (axum::http::StatusCode::BAD_REQUEST, serde_json::to_vec(&problem).unwrap_or_default()).into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
    headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
    Some(response)
}

/// A quality value (RFC 9110 §12.4.2): `0`, `1`, or `0.` / `1.` with at most three decimals
/// (`1.` only followed by zeros). `None` for anything else (`abc`, `1.5`, `0.1234`, `-0`):
/// the caller then treats its whole element as malformed and ignores it.
pub fn qvalue(s: &str) -> Option<f32> {
    let (int, frac) = s.split_once('.').unwrap_or((s, ""));
    let ok = frac.len() <= 3
        && frac.bytes().all(|b| b.is_ascii_digit())
        && match int {
            "0" => true,
            "1" => frac.bytes().all(|b| b == b'0'),
            _ => false,
        };
    ok.then(|| s.parse().ok()).flatten()
}

/// The weight of a list element's parameters (`;q=…`, name case-insensitive): 1 without one,
/// `None` when it is malformed (see [`qvalue`]).
pub fn element_weight<'a>(params: impl Iterator<Item = (&'a str, &'a str)>) -> Option<f32> {
    let mut weight = 1.0;
    for (name, value) in params {
        if name.trim().eq_ignore_ascii_case("q") {
            weight = qvalue(value.trim())?;
        }
    }
    Some(weight)
}

/// Memory for the requests in flight that read a large body into memory (the routes of
/// [`amplification`]), in MiB permits. A request's working set is at most its route's
/// amplification times its body, so each request reserves that much of the budget before it
/// is read, holds it until its response body is sent, and gets a 503 with `Retry-After` when
/// the budget is spent. A large request (one needing more than [`SMALL_RESERVE`] of the
/// budget) takes at most the rest, so that heavy requests cannot lock out the small ones: one
/// larger than the whole budget runs alone among the large.
pub struct MemoryBudget {
    permits: Arc<tokio::sync::Semaphore>,
    total_mib: u32,
    max_body: usize,
}

/// Bytes of memory per byte of prediction request body (see [`MemoryBudget`]). The response
/// is streamed (its serialised body is never held whole). Its columns are: when they fit in
/// this many bytes per body byte beside the trajectory (v, θ, β: 24 B a step), the whole
/// prediction is computed in one pass, every model run once (`predict::prediction_bytes`: the
/// shared columns, 40 to 65 B a reported step, and 82 B per model); otherwise it is written a
/// part at a time, at most the trajectory beside one model's columns (10 f64 and 2 levels: 82 B
/// a reported step), 106 B a step, where the tersest body (`"v":[1,1,…],"theta":[0,0,…]`)
/// spends 4 B: 26.5×, rounded up for the allocator. (A body of ordinary numbers, 15 B or more
/// a value, holds the whole prediction of three models at every step.) Measured: a 5 M-step
/// request of 50 MB (`examples/attack.rs`, one model) peaked at 486 MiB RSS, 10×
/// (docs/deploy.md).
pub const PREDICTION_AMPLIFICATION: u64 = 32;

/// Bytes of memory per byte of body for calibrations and evaluations. A drive keeps v, θ, β,
/// its times twice (the trajectory's and the drive's) and its reference x, y, heading and sd:
/// 72 B a step, where the tersest body spends 2 B on each of its 6 columns (`1,`): 6×; its
/// windows (80 B each, one per step and length at the most overlapping stride, which the work
/// cap bounds) and, per likelihood evaluation, their moments (56 B) and log-likelihoods come
/// on top; 32× covers a drive with a few window lengths at that stride. (A bag body: its steps
/// are CDR messages of 100+ B each, so the drive is a fraction of the bag, held beside it.)
pub const HONESTY_AMPLIFICATION: u64 = 32;

/// Bytes of memory per byte of a job's body: it is parsed into the job's spec exactly as a
/// prediction's trajectory (24 B a step from ≥ 4 B of body: 6×, plus the serialised spec it
/// stores, about the body again); the simulation that follows runs on the job workers, whose
/// memory `--job-concurrency` bounds, not in the request.
pub const JOB_AMPLIFICATION: u64 = 8;

/// Bytes of memory per byte of a `POST /v1/bags/topics` body: the bag is held while its
/// records are scanned, and the answer keeps one line per channel (less than the channel
/// record it comes from): 2×. Compressed chunks are decompressed one at a time, within the
/// bag reader's own bounds (`formats::mcap`), not this budget.
pub const BAG_TOPICS_AMPLIFICATION: u64 = 2;

/// The routes that reserve memory from the [`MemoryBudget`], with their amplification
/// (bytes of working set per byte of body); `None` for every other request. One table keyed
/// by route, so a route added later gets a budget by a line here.
pub fn amplification(method: &Method, path: &str) -> Option<u64> {
    if method != Method::POST {
        return None;
    }
    match path {
        "/v1/predictions" => Some(PREDICTION_AMPLIFICATION),
        "/v1/calibrations" | "/v1/evaluations" | "/v1/outages" => Some(HONESTY_AMPLIFICATION),
        "/v1/jobs" => Some(JOB_AMPLIFICATION),
        "/v1/bags/topics" => Some(BAG_TOPICS_AMPLIFICATION),
        _ => None,
    }
}

/// The share of the budget only small requests can use (1/8; 128 MiB of the default 1 GiB,
/// enough for twenty 100 kB trajectories at once).
pub const SMALL_RESERVE: u32 = 8;

impl MemoryBudget {
    pub fn new(budget_bytes: u64, max_body: usize) -> Arc<Self> {
        let total_mib = (budget_bytes >> 20).clamp(1, u64::from(u32::MAX >> 4)) as u32;
        Arc::new(Self { permits: Arc::new(tokio::sync::Semaphore::new(total_mib as usize)), total_mib, max_body })
    }

    /// MiB to reserve for a body of `body_bytes` on a route amplifying it `factor` times: a
    /// small request what it needs, a large one at most the budget less the small requests'
    /// reserve.
    fn reservation_mib(&self, body_bytes: u64, factor: u64) -> u32 {
        let need = (body_bytes.saturating_mul(factor) >> 20).max(1);
        let reserve = u64::from((self.total_mib / SMALL_RESERVE).max(1));
        let cap = if need <= reserve { u64::from(self.total_mib) } else { u64::from(self.total_mib) - reserve };
        need.min(cap.max(1)) as u32
    }
}

/// Middleware: reserve a request's memory from the [`MemoryBudget`] by its route (see there).
pub async fn memory_budget(State(budget): State<Arc<MemoryBudget>>, req: Request, next: Next) -> Response {
    let Some(factor) = amplification(req.method(), req.uri().path()) else {
        return next.run(req).await;
    };
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(budget.max_body as u64);
    let need = budget.reservation_mib(declared, factor);
    let Ok(permit) = budget.permits.clone().try_acquire_many_owned(need) else {
        let path = req.uri().path();
        tracing::warn!(need_mib = need, route = path, "request refused: the memory budget is in use");
        let mut response = ApiError::Unavailable(format!(
            "the server's memory budget (--memory-budget-bytes) is in use by other requests; this {path} request \
             needs {need} MiB of it; retry shortly"
        ))
        .into_response();
        response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        return response;
    };
    next.run(req).await.map(|body| axum::body::Body::new(HoldWhileSending { body, guard: permit }))
}

/// A response body that holds `guard` (a memory reservation, a connection's busy mark) until
/// the body is sent or dropped.
pub struct HoldWhileSending<G> {
    pub body: axum::body::Body,
    pub guard: G,
}

impl<G: Unpin> hyper::body::Body for HoldWhileSending<G> {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<hyper::body::Frame<Self::Data>, Self::Error>>> {
        hyper::body::Body::poll_frame(std::pin::Pin::new(&mut self.body), cx)
    }

    fn is_end_stream(&self) -> bool {
        hyper::body::Body::is_end_stream(&self.body)
    }

    fn size_hint(&self) -> hyper::body::SizeHint {
        hyper::body::Body::size_hint(&self.body)
    }
}

/// Does the client take gzip (`Accept-Encoding: gzip` or `*` with a weight above 0)? An
/// element with a malformed weight (`gzip;q=abc`) is ignored, as in `Accept`.
pub fn accepts_gzip(headers: &HeaderMap) -> bool {
    headers.get_all(header::ACCEPT_ENCODING).iter().filter_map(|v| v.to_str().ok()).flat_map(|v| v.split(',')).any(
        |p| {
            let mut parts = p.split(';');
            let name = parts.next().unwrap_or("").trim();
            let weight = element_weight(parts.map(|param| param.split_once('=').unwrap_or((param, ""))));
            (name.eq_ignore_ascii_case("gzip") || name == "*") && weight.is_some_and(|q| q > 0.0)
        },
    )
}

/// Bodies at least this large are compressed by their handler, on a blocking thread (and
/// streamed: `POST /v1/predictions`).
pub const COMPRESS_IN_HANDLER_BYTES: usize = 64 * 1024;

/// The configured keys, kept only as SHA-256 digests and compared in constant time.
#[derive(Clone, Default)]
pub struct ApiKeys(Arc<Vec<[u8; 32]>>);

impl ApiKeys {
    pub fn new(keys: &[ApiKey]) -> Self {
        Self(Arc::new(keys.iter().filter(|k| !k.expose().is_empty()).map(|k| digest(k.expose().as_bytes())).collect()))
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Does `presented` equal one of the keys? Looks at every key whatever matches, and
    /// compares equal-length digests, so the time taken tells neither which key nor its length.
    pub fn accepts(&self, presented: &str) -> bool {
        let candidate = digest(presented.as_bytes());
        let mut found = subtle::Choice::from(0u8);
        for key in self.0.iter() {
            found |= key.ct_eq(&candidate);
        }
        found.into()
    }
}

fn digest(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

fn is_protected(path: &str) -> bool {
    PROTECTED_PREFIXES.iter().any(|p| path.strip_prefix(p).is_some_and(|rest| rest.is_empty() || rest.starts_with('/')))
}

/// Bearer-key auth on [`PROTECTED_PREFIXES`]: 401 without a key, 403 with a wrong one (both
/// problem+json with `WWW-Authenticate: Bearer`). Keys are never logged.
pub async fn require_key(State(keys): State<ApiKeys>, req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map(|m| m.as_str().to_owned());
    let protected = is_protected(req.uri().path()) || route.as_deref().is_some_and(is_protected);
    if keys.is_empty() || !protected || req.method() == Method::OPTIONS {
        return next.run(req).await;
    }
    let presented = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, key)| key.trim());
    let (error, challenge) = match presented {
        Some(key) if keys.accepts(key) => return next.run(req).await,
        Some(_) => (
            ApiError::Forbidden("the API key is not valid".into()),
            r#"Bearer realm="driftcast", error="invalid_token""#,
        ),
        None => (
            ApiError::Unauthorized("this endpoint needs an API key: send `Authorization: Bearer <key>`".into()),
            r#"Bearer realm="driftcast""#,
        ),
    };
    let mut response = error.into_response();
    response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(challenge));
    response
}

/// Any error response that is not yet `application/problem+json` (axum's own rejections, such
/// as an undecodable path parameter, or a layer's bare status) becomes one, keeping the status
/// and, for short plain-text bodies, the text as `detail`. Handlers' own errors pass untouched.
pub async fn problem_for_bare_errors(req: Request, next: Next) -> Response {
    let response = next.run(req).await;
    let status = response.status();
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/problem+json"));
    if !(status.is_client_error() || status.is_server_error()) || is_problem {
        return response;
    }
    let (parts, body) = response.into_parts();
    let plain = parts
        .headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("text/plain"));
    let text = if plain { axum::body::to_bytes(body, 2048).await.ok() } else { None };
    let detail = text
        .map(|b| String::from_utf8_lossy(&b).trim().to_owned())
        .filter(|t| !t.is_empty())
        .unwrap_or_else(|| status.canonical_reason().unwrap_or("error").to_owned());
    let title = status.canonical_reason().unwrap_or("Error");
    let slug = title.to_ascii_lowercase().replace(' ', "-");
    let problem = crate::wire::Problem {
        kind: format!("https://driftcast.dev/problems/{slug}"),
        title: title.to_owned(),
        status: status.as_u16(),
        detail,
        errors: Vec::new(),
    };
    let mut out = (status, serde_json::to_vec(&problem).unwrap_or_default()).into_response();
    for (name, value) in parts.headers.iter() {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            out.headers_mut().append(name.clone(), value.clone());
        }
    }
    out.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
    out
}

/// CORS for the configured origins (`*` = any); `None` when none are configured.
pub fn cors(origins: &[String]) -> Option<CorsLayer> {
    let origins: Vec<&str> = origins.iter().map(|o| o.trim()).filter(|o| !o.is_empty()).collect();
    if origins.is_empty() {
        return None;
    }
    let allow = if origins.contains(&"*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST, Method::DELETE, Method::OPTIONS])
            .allow_headers([
                header::CONTENT_TYPE,
                header::AUTHORIZATION,
                header::HeaderName::from_static("x-request-id"),
            ])
            .expose_headers([
                header::LOCATION,
                header::RETRY_AFTER,
                header::WWW_AUTHENTICATE,
                header::HeaderName::from_static("x-request-id"),
            ])
            .max_age(Duration::from_secs(600)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forwarded_addresses() {
        let mut h = HeaderMap::new();
        let peer: IpAddr = "10.0.0.9".parse().unwrap();
        h.insert("x-forwarded-for", HeaderValue::from_static("203.0.113.7, 10.0.0.1"));
        assert_eq!(client_ip(&h, Some(peer), false), Some(peer));
        assert_eq!(client_ip(&h, Some(peer), true), Some("203.0.113.7".parse().unwrap()));
        let mut h = HeaderMap::new();
        h.insert(header::FORWARDED, HeaderValue::from_static(r#"for="[2001:db8::1]:4711";proto=https"#));
        assert_eq!(client_ip(&h, Some(peer), true), Some("2001:db8::1".parse().unwrap()));
        let mut h = HeaderMap::new();
        h.insert("x-forwarded-for", HeaderValue::from_static("garbage"));
        assert_eq!(client_ip(&h, Some(peer), true), Some(peer));
    }

    #[test]
    fn quality_values_follow_rfc_9110() {
        for (s, q) in [("0", 0.0), ("1", 1.0), ("0.5", 0.5), ("0.125", 0.125), ("1.000", 1.0), ("0.", 0.0), ("1.", 1.0)]
        {
            assert_eq!(qvalue(s), Some(q), "{s}");
        }
        for s in ["abc", "1.5", "1.001", "0.1234", "-0", "2", "", ".5", "0.5e0", "+1", "0x1", "NaN", " 1"] {
            assert_eq!(qvalue(s), None, "{s:?}");
        }
        let mut h = HeaderMap::new();
        for (value, gzip) in [
            ("gzip", true),
            ("gzip;q=0", false),
            ("gzip;q=0.000", false),
            ("gzip; Q=0", false),
            ("gzip;q=abc", false),
            ("gzip;q=1.5", false),
            ("deflate, *;q=0.5", true),
        ] {
            h.insert(header::ACCEPT_ENCODING, HeaderValue::from_static(value));
            assert_eq!(accepts_gzip(&h), gzip, "{value}");
        }
    }

    #[test]
    fn every_coding_header_is_checked() {
        let mut h = HeaderMap::new();
        h.append(header::CONTENT_ENCODING, HeaderValue::from_static("identity"));
        assert_eq!(unsupported_content_coding(&h), None);
        h.append(header::CONTENT_ENCODING, HeaderValue::from_static(" , identity, gzip"));
        assert_eq!(unsupported_content_coding(&h).as_deref(), Some("gzip"));
        let mut h = HeaderMap::new();
        h.insert(header::TRANSFER_ENCODING, HeaderValue::from_static("Chunked"));
        assert!(unsupported_transfer_coding(&h).is_none());
        h.insert(header::TRANSFER_ENCODING, HeaderValue::from_static("gzip, chunked"));
        assert_eq!(unsupported_transfer_coding(&h).map(|r| r.status().as_u16()), Some(400));
        let mut h = HeaderMap::new();
        h.append(header::TRANSFER_ENCODING, HeaderValue::from_static("chunked"));
        h.append(header::TRANSFER_ENCODING, HeaderValue::from_static("chunked"));
        assert!(unsupported_transfer_coding(&h).is_some(), "chunked twice");
    }

    #[test]
    fn keys_and_paths() {
        let keys = ApiKeys::new(&[ApiKey("alpha".into()), ApiKey("beta-key".into())]);
        assert!(keys.accepts("alpha") && keys.accepts("beta-key"));
        assert!(!keys.accepts("alph") && !keys.accepts("") && !keys.accepts("alphaa"));
        assert!(ApiKeys::new(&[ApiKey(String::new())]).is_empty());
        assert!(is_protected("/v1/jobs") && is_protected("/v1/jobs/x/events") && is_protected("/v1/stream"));
        assert!(is_protected("/v1/vehicles/7"));
        assert!(!is_protected("/v1/jobsx") && !is_protected("/v1/predictions") && !is_protected("/metrics"));
        let debug = format!("{:?}", ApiKey("secret".into()));
        assert!(!debug.contains("secret"));
    }
}
