//! The fleet view: `GET /v1/vehicles`, `GET /v1/vehicles/{id}`, and the
//! `GET /v1/vehicles/events` WebSocket that pushes changes.
//!
//! The events socket (on the skeleton of [`super::ws`]) coalesces: it wakes on the registry's
//! change counter, sends every vehicle changed since it last looked, and looks again no sooner
//! than [`FLEET_EVENT_INTERVAL`] later, so a vehicle streaming at 100 Hz costs a watcher four
//! updates a second, and the last change is never lost (it is sent on the next look).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::response::{IntoResponse, Response};
use axum::Json;
use tokio::sync::watch;
use tokio::time::{sleep_until, Instant};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::ApiError;
use super::extract::WsUpgrade;
use super::ws::{Flow, Handler, Outbox};
use super::AppState;
use crate::stream::SessionRegistry;
use crate::wire::fleet::{FleetEvent, FleetSnapshot, VehicleList, VehicleRemoved, VehicleUpdate, VehicleView};
use crate::wire::Problem;

/// The shortest interval between two updates of one vehicle on the events socket.
pub const FLEET_EVENT_INTERVAL: Duration = Duration::from_millis(250);

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list_vehicles)).routes(routes!(fleet_events)).routes(routes!(get_vehicle))
}

/// List the vehicles with a live or resumable stream session.
#[utoipa::path(
    get,
    path = "/v1/vehicles",
    tag = "stream",
    responses((status = 200, description = "Every vehicle, sorted by id", body = VehicleList))
)]
async fn list_vehicles(State(state): State<AppState>) -> Json<VehicleList> {
    Json(VehicleList { vehicles: state.stream.registry.list() })
}

/// One vehicle's stream session.
#[utoipa::path(
    get,
    path = "/v1/vehicles/{id}",
    tag = "stream",
    params(("id" = String, Path, description = "The vehicle id of its stream")),
    responses(
        (status = 200, description = "The vehicle", body = VehicleView),
        (status = 404, description = "No such vehicle", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn get_vehicle(State(state): State<AppState>, Path(id): Path<String>) -> Result<Json<VehicleView>, ApiError> {
    state
        .stream
        .registry
        .get(&id)
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("no vehicle {id:?} has a stream session")))
}

/// Follow the fleet live (WebSocket).
///
/// Sends a `snapshot` of every vehicle on connect, then a `vehicle` message whenever one
/// changes (at most every 250 ms per vehicle) and `vehicle_removed` when a session expires.
#[utoipa::path(
    get,
    path = "/v1/vehicles/events",
    tag = "stream",
    responses(
        (status = 101, description = "Switching to the WebSocket protocol; messages are FleetEvent"),
        (status = 200, description = "Not an upgrade: the vehicle named `events`, when one has a session", body = VehicleView),
        (status = 426, description = "Not a WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The server holds its maximum of WebSockets (`--max-sockets`); retry after Retry-After",
            body = Problem, content_type = "application/problem+json", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    )
)]
async fn fleet_events(State(state): State<AppState>, ws: Result<WsUpgrade, ApiError>) -> Response {
    let ws = match ws {
        Ok(WsUpgrade(ws)) => ws,
        // A plain GET of `/v1/vehicles/events` is the vehicle named `events`, when there is one
        // (the route shadows `/v1/vehicles/{id}` for that one name).
        Err(e) => {
            return match state.stream.registry.get("events") {
                Some(view) => Json(view).into_response(),
                None => e.into_response(),
            }
        }
    };
    let registry = state.stream.registry.clone();
    let watcher = FleetWatcher {
        changes: registry.subscribe(),
        looked_at: 0,
        registry,
        seen: HashMap::new(),
        changed: false,
        next_look: Instant::now(),
    };
    super::ws::upgrade(ws, &state.sockets, &state.config, 64 * 1024, watcher)
}

/// One events socket: what it has sent of each vehicle, and whether the fleet changed since.
struct FleetWatcher {
    registry: Arc<SessionRegistry>,
    changes: watch::Receiver<()>,
    /// The change counter when the fleet was last looked at.
    looked_at: u64,
    /// The change counter at which each vehicle was last sent.
    seen: HashMap<String, u64>,
    /// A change was seen and is not yet sent (kept here: `ready` may be cancelled).
    changed: bool,
    /// Not before: [`FLEET_EVENT_INTERVAL`] after the last look.
    next_look: Instant,
}

impl Handler for FleetWatcher {
    async fn open(&mut self, out: &mut Outbox) -> Flow {
        // Read the counter before listing: a change racing the listing is then sent again, never lost.
        let listed_at = self.registry.change_counter();
        self.looked_at = listed_at;
        let vehicles = self.registry.list();
        for v in &vehicles {
            self.seen.insert(v.vehicle_id.clone(), listed_at);
        }
        out.send_json(&FleetEvent::Snapshot(FleetSnapshot { vehicles })).await
    }

    async fn ready(&mut self) {
        while !self.changed {
            self.registry.arm_changes();
            if self.registry.change_counter() != self.looked_at {
                self.changed = true;
            } else if self.changes.changed().await.is_err() {
                return std::future::pending().await; // the registry lives as long as the server
            }
        }
        sleep_until(self.next_look).await;
    }

    async fn wake(&mut self, out: &mut Outbox) -> Flow {
        self.changed = false;
        // Read before listing: a change racing the listing is then sent again, never lost.
        self.looked_at = self.registry.change_counter();
        let mut events: Vec<FleetEvent> = Vec::new();
        self.registry.sweep();
        let present = self.registry.vehicle_ids();
        self.seen.retain(|id, _| {
            let keep = present.contains(id);
            if !keep {
                events.push(FleetEvent::VehicleRemoved(VehicleRemoved { vehicle_id: id.clone() }));
            }
            keep
        });
        for (version, vehicle) in self.registry.changed_since(&self.seen) {
            self.seen.insert(vehicle.vehicle_id.clone(), version);
            events.push(FleetEvent::Vehicle(VehicleUpdate { vehicle }));
        }
        for event in &events {
            out.send_json(event).await?;
        }
        self.next_look = Instant::now() + FLEET_EVENT_INTERVAL;
        Ok(())
    }
}
