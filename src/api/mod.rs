//! The HTTP edge: one shared state, one error type, one router per resource, merged here.

pub mod bag;
mod calibrations;
pub mod compute;
pub mod error;
mod evaluations;
mod examples;
pub mod extract;
mod health;
mod jobs;
mod metrics;
mod outages;
pub use jobs::job_url;
pub mod middleware;
mod predictions;
pub mod stream;
mod vehicles;
mod web;
pub mod ws;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::http::{Method, Uri};
use axum::Router;
use tower_http::compression::CompressionLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnResponse, TraceLayer};
use tower_http::LatencyUnit;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_swagger_ui::SwaggerUi;

use crate::config::ServeConfig;
use crate::jobs::JobManager;
use error::ApiError;

/// State shared by every handler; cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<ServeConfig>,
    pub jobs: Arc<JobManager>,
    draining: Arc<AtomicBool>,
    /// Every open WebSocket and their shutdown signal.
    pub sockets: ws::Sockets,
    /// Stream sessions and the fleet change signal.
    pub stream: stream::StreamState,
}

impl AppState {
    /// `shared` holds the vehicle sessions in PostgreSQL, for replicas behind a gateway.
    pub fn new(
        config: ServeConfig,
        jobs: Arc<JobManager>,
        shared: Option<crate::stream::shared::SharedSessions>,
    ) -> Self {
        Self {
            stream: stream::StreamState::new(&config, shared),
            config: Arc::new(config),
            jobs,
            draining: Arc::new(AtomicBool::new(false)),
            sockets: ws::Sockets::default(),
        }
    }

    /// Begin shutdown: readiness goes 503, sockets close, jobs checkpoint and stop. Sockets go
    /// first so that a job's watcher says "shutting down" (1001), not that the job ended.
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.sockets.begin_shutdown();
        self.jobs.stop();
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "driftcast",
        description = "Exact mean and covariance of dead-reckoning position error while GPS is denied, \
                       with the paper's model (Zhang et al. 2022) and the linearized (EKF) model for comparison.",
        license(name = "MIT OR Apache-2.0"),
    ),
    tags(
        (name = "predictions", description = "Error moments of a whole trajectory"),
        (name = "jobs", description = "Monte Carlo validation jobs"),
        (name = "honesty", description = "Noise calibration and honesty reports on drives with a reference track"),
        (name = "operations", description = "Probes"),
        (name = "stream", description = "Live error moments over a WebSocket, and the fleet view"),
    ),
    components(schemas(
        crate::wire::Problem,
        crate::wire::ProblemField,
        crate::wire::ClientMessage,
        crate::wire::ServerMessage,
        crate::wire::FleetEvent,
        crate::wire::JobEvent,
    ))
)]
struct ApiDoc;

/// Every resource's routes, with their OpenAPI paths.
fn resources() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(health::router())
        .merge(predictions::router())
        .merge(calibrations::router())
        .merge(evaluations::router())
        .merge(outages::router())
        .merge(bag::router())
        .merge(jobs::router())
        .merge(stream::router())
        .merge(vehicles::router())
        .merge(metrics::router())
}

/// The OpenAPI document the code describes (what `driftcast openapi` prints).
pub fn openapi() -> utoipa::openapi::OpenApi {
    with_trajectory_forms(resources().into_openapi())
}

/// The trajectory document has three forms, exactly one per request (`formats::json`): columnar
/// (`v` and `theta`), rows (`steps`) or a file (`data`, its `format` given or detected). The
/// derived schema lists the fields; this adds the one-of that `{}` or two forms at once fail.
/// A form's fields are given with their type, not null: the server reads a null field as an
/// absent one, so `{"data": null}` is no file.
fn with_trajectory_forms(mut api: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    use utoipa::openapi::schema::{AllOfBuilder, ObjectBuilder, OneOfBuilder, Schema, Type};
    use utoipa::openapi::RefOr;
    let Some(components) = api.components.as_mut() else { return api };
    let Some(fields) = components.schemas.remove("TrajectoryInput") else { return api };
    let form = |title: &str, required: &[(&str, Type)]| {
        required
            .iter()
            .fold(ObjectBuilder::new().title(Some(title)), |o, (name, kind)| {
                o.required(*name).property(*name, ObjectBuilder::new().schema_type(kind.clone()))
            })
            .build()
    };
    let forms = OneOfBuilder::new()
        .item(form("columnar", &[("v", Type::Array), ("theta", Type::Array)]))
        .item(form("rows", &[("steps", Type::Array)]))
        .item(form("file", &[("data", Type::String)]))
        .build();
    let schema = AllOfBuilder::new()
        .description(Some("The JSON trajectory document: exactly one of its three forms, columnar (`v`, `theta`), rows (`steps`) or a file (`data`)."))
        .item(fields)
        .item(Schema::OneOf(forms))
        .build();
    components.schemas.insert("TrajectoryInput".to_owned(), RefOr::T(Schema::AllOf(schema)));
    api
}

/// The whole application: routes, docs and middleware.
pub fn app(state: AppState) -> Router {
    let (routes, api) = resources().split_for_parts();
    let api = with_trajectory_forms(api);
    let body_limit = state.config.max_body_bytes;
    let config = state.config.clone();
    let timeout = std::time::Duration::from_secs(config.request_timeout_s.max(1));
    let keys = middleware::ApiKeys::new(&config.api_keys);
    crate::telemetry::init();
    routes
        .fallback(web::fallback)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
        .merge(SwaggerUi::new("/docs").url("/openapi.json", api))
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn(middleware::problem_for_bare_errors))
        .layer(CompressionLayer::new())
        .layer(axum::middleware::from_fn_with_state(timeout, middleware::timeout))
        .layer(axum::middleware::from_fn_with_state(
            middleware::MemoryBudget::new(config.memory_budget_bytes(), body_limit),
            middleware::memory_budget,
        ))
        .layer(axum::middleware::from_fn_with_state(body_limit, middleware::refuse_early))
        .layer(axum::middleware::from_fn_with_state(keys, middleware::require_key))
        .layer(axum::middleware::from_fn(crate::telemetry::track_http))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(middleware::make_span(config.trust_forwarded_for))
                .on_response(DefaultOnResponse::new().level(tracing::Level::INFO).latency_unit(LatencyUnit::Millis)),
        )
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .layer(tower::util::option_layer(middleware::cors(&config.cors_origins)))
}

async fn method_not_allowed(method: Method, uri: Uri) -> ApiError {
    ApiError::MethodNotAllowed(format!("{method} is not allowed on {}", uri.path()))
}
