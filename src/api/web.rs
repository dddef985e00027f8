//! The web page: files of the static folder (`--static-dir`) served at `/`, below every API route.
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
    let dir = &state.config.static_dir;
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
    let cache = if path.starts_with("/vendor/") { VENDOR_CACHE } else { PAGE_CACHE };
    response.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    response
}
