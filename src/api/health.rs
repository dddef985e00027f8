//! Liveness and readiness probes.

use axum::extract::State;
use axum::Json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::ApiError;
use super::AppState;
use crate::wire::{Health, Problem};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(healthz)).routes(routes!(readyz))
}

/// Liveness: the process is up and serving.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, description = "Alive", body = Health)))]
async fn healthz() -> Json<Health> {
    Json(Health { status: "ok", version: env!("CARGO_PKG_VERSION") })
}

/// Readiness: the service accepts work (503 while shutting down, and while the job store
/// fails a committed write probe: a full disk or a damaged file).
#[utoipa::path(
    get,
    path = "/readyz",
    tag = "operations",
    responses(
        (status = 200, description = "Ready", body = Health),
        (status = 503, description = "Draining or store unavailable", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn readyz(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    if state.is_draining() {
        return Err(ApiError::Unavailable("shutting down".into()));
    }
    let store = state.jobs.store.clone();
    let health = tokio::task::spawn_blocking(move || store.health()).await.unwrap_or_else(|e| Err(e.to_string()));
    if let Err(reason) = health {
        return Err(ApiError::Unavailable(format!("the job store is not writable: {reason}")));
    }
    Ok(Json(Health { status: "ready", version: env!("CARGO_PKG_VERSION") }))
}
