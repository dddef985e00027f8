//! The web page served at `/`, below every API route: the `static/` folder as it was when the
//! binary was built (embedded, so `driftcast` serves its page from any working directory and in
//! a container without files beside it), or a folder on disk given by `--static-dir`.
//!
//! Unknown `/v1/...` paths, non-GET requests and missing files all answer with the API's
//! problem+json 404, so a client never gets an HTML page (or an empty body) where it expects JSON.

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use tower::ServiceExt;
use tower_http::services::ServeDir;

use super::error::ApiError;
use super::AppState;

/// `Cache-Control` for the vendored libraries: their URLs carry the pinned version (`?v=`), so
/// a browser may keep them; everything else is revalidated on each load (ETag/Last-Modified).
const VENDOR_CACHE: &str = "public, max-age=31536000, immutable";
const PAGE_CACHE: &str = "no-cache";

/// The router's fallback: a static file, or the problem+json 404.
pub async fn fallback(State(state): State<AppState>, request: Request) -> Response {
    let path = request.uri().path().to_owned();
    let is_api = path == "/v1" || path.starts_with("/v1/");
    if is_api || !matches!(*request.method(), Method::GET | Method::HEAD) {
        return ApiError::NotFound(format!("no resource at {path}")).into_response();
    }
    let Some(dir) = &state.config.static_dir else {
        return embedded(&path, &request);
    };
    // ServeDir is a cheap value (a path and flags); it guards against `..` and symlink escapes.
    let Ok(response) = ServeDir::new(dir).oneshot(request).await;
    if response.status() == StatusCode::NOT_FOUND {
        let detail = if dir.is_dir() {
            format!("no resource at {path}")
        } else {
            format!(
                "no resource at {path}: the web page is not installed (static folder {} does not exist; \
                 set --static-dir or DRIFTCAST_STATIC_DIR)",
                dir.display()
            )
        };
        return ApiError::NotFound(detail).into_response();
    }
    let mut response = response.map(axum::body::Body::new);
    response.headers_mut().insert(header::CACHE_CONTROL, cache_control(&path));
    response
}

fn cache_control(path: &str) -> HeaderValue {
    HeaderValue::from_static(if path.starts_with("/vendor/") { VENDOR_CACHE } else { PAGE_CACHE })
}

/// The page's files, compiled into the binary, debug builds too (`debug-embed`), so the tests
/// see what ships; `--static-dir static` serves the folder live while editing the page.
#[derive(rust_embed::Embed)]
#[folder = "static/"]
struct Page;

/// Serve `path` from the embedded page: `/` and folders mean their `index.html`; the ETag is
/// the file's SHA-256, so a browser revalidates with `If-None-Match` and gets a 304.
fn embedded(path: &str, request: &Request) -> Response {
    let mut name = path.trim_start_matches('/').to_owned();
    if name.is_empty() || name.ends_with('/') {
        name.push_str("index.html");
    }
    let Some(file) = Page::get(&name) else {
        return ApiError::NotFound(format!("no resource at {path}")).into_response();
    };
    let etag = format!("\"{}\"", hex(&file.metadata.sha256_hash()));
    let etag = HeaderValue::from_str(&etag).expect("hex digits are a valid header value");
    let fresh = request.headers().get(header::IF_NONE_MATCH).is_some_and(|tag| tag == etag);
    let mime = file.metadata.mimetype().to_owned();
    let mime = HeaderValue::from_str(&mime).unwrap_or(HeaderValue::from_static("application/octet-stream"));
    // hyper drops the body of a HEAD answer itself (keeping its length).
    let body = if fresh { axum::body::Body::empty() } else { axum::body::Body::from(file.data.into_owned()) };
    let status = if fresh { StatusCode::NOT_MODIFIED } else { StatusCode::OK };
    let headers = [(header::CONTENT_TYPE, mime), (header::ETAG, etag), (header::CACHE_CONTROL, cache_control(path))];
    (status, headers, body).into_response()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
