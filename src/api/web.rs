//! The web page served at `/`, below every API route: the `static/` folder as it was when the
//! binary was built (embedded, so `driftcast` serves its page from any working directory and in
//! a container without files beside it), or a folder on disk given by `--static-dir`.
//!
//! Unknown `/v1/...` paths, non-GET requests and missing files all answer with the API's
//! problem+json 404, so a client never gets an HTML page (or an empty body) where it expects JSON.

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::Digest as _;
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
    if path == SAMPLE_INDEX {
        return sample_index(state.config.static_dir.as_deref());
    }
    if let Some(file) = build_option_sample(&path) {
        return file.respond(&path, &request);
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

/// Serve `path` from the embedded page: `/` and folders mean their `index.html`.
fn embedded(path: &str, request: &Request) -> Response {
    let mut name = path.trim_start_matches('/').to_owned();
    if name.is_empty() || name.ends_with('/') {
        name.push_str("index.html");
    }
    let Some(file) = Page::get(&name) else {
        return ApiError::NotFound(format!("no resource at {path}")).into_response();
    };
    let mime = file.metadata.mimetype().to_owned();
    PageFile { data: file.data.into_owned(), sha256: file.metadata.sha256_hash(), mime }.respond(path, request)
}

/// One file of the page, in memory.
struct PageFile {
    data: Vec<u8>,
    sha256: [u8; 32],
    mime: String,
}

impl PageFile {
    /// The file's answer: the ETag is its SHA-256, so a browser revalidates with
    /// `If-None-Match` and gets a 304.
    fn respond(self, path: &str, request: &Request) -> Response {
        let etag = format!("\"{}\"", hex(&self.sha256));
        let etag = HeaderValue::from_str(&etag).expect("hex digits are a valid header value");
        let fresh = request.headers().get(header::IF_NONE_MATCH).is_some_and(|tag| tag == etag);
        let mime = HeaderValue::from_str(&self.mime).unwrap_or(HeaderValue::from_static("application/octet-stream"));
        // hyper drops the body of a HEAD answer itself (keeping its length).
        let body = if fresh { axum::body::Body::empty() } else { axum::body::Body::from(self.data) };
        let status = if fresh { StatusCode::NOT_MODIFIED } else { StatusCode::OK };
        let headers =
            [(header::CONTENT_TYPE, mime), (header::ETAG, etag), (header::CACHE_CONTROL, cache_control(path))];
        (status, headers, body).into_response()
    }
}

/// The list of the page's samples, made by the server because it depends on the build (the
/// `kitti-sample` feature) and, with `--static-dir`, on the folder.
const SAMPLE_INDEX: &str = "/samples/index.json";

/// The KITTI sample is CC BY-NC-SA (non-commercial): it is in the binary only when built with
/// `--features kitti-sample` (see docs/deploy.md), from the copy in `examples/requests/`.
#[cfg(feature = "kitti-sample")]
const KITTI_SAMPLE: (&str, &[u8]) = (
    "samples/kitti-2011_09_26_drive_0001.json",
    include_bytes!("../../examples/requests/kitti-2011_09_26_drive_0001.json"),
);

/// The samples that come with a build option rather than with `static/`.
fn build_option_samples() -> Vec<(&'static str, &'static [u8])> {
    #[cfg(feature = "kitti-sample")]
    return vec![KITTI_SAMPLE];
    #[cfg(not(feature = "kitti-sample"))]
    Vec::new()
}

fn build_option_sample(path: &str) -> Option<PageFile> {
    let name = path.trim_start_matches('/');
    build_option_samples().into_iter().find(|(n, _)| *n == name).map(|(_, data)| PageFile {
        data: data.to_vec(),
        sha256: sha2::Sha256::digest(data).into(),
        mime: "application/json".to_owned(),
    })
}

/// `{"samples": ["samples/NAME", ...]}`: the sample files this server has (its page's or the
/// `--static-dir` folder's `samples/`, and the build option's), sorted, without the README.
fn sample_index(static_dir: Option<&std::path::Path>) -> Response {
    let mut names: Vec<String> = match static_dir {
        None => Page::iter().filter(|n| n.starts_with("samples/")).map(|n| n.into_owned()).collect(),
        Some(dir) => std::fs::read_dir(dir.join("samples"))
            .map(|entries| {
                entries.filter_map(|e| e.ok()?.file_name().into_string().ok()).map(|n| format!("samples/{n}")).collect()
            })
            .unwrap_or_default(),
    };
    names.extend(build_option_samples().into_iter().map(|(n, _)| n.to_owned()));
    names.retain(|n| !n.ends_with(".md"));
    names.sort();
    names.dedup();
    let headers = [(header::CACHE_CONTROL, HeaderValue::from_static(PAGE_CACHE))];
    (headers, axum::Json(serde_json::json!({ "samples": names }))).into_response()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
