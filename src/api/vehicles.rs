//! The fleet view: `GET /v1/vehicles`, `GET /v1/vehicles/{id}`, and the
//! `GET /v1/vehicles/events` WebSocket that pushes changes.
//!
//! The events socket coalesces: it wakes on the registry's change counter, sends every vehicle
//! changed since it last looked, then waits [`FLEET_EVENT_INTERVAL`] before looking again, so a
//! vehicle streaming at 100 Hz costs a watcher four updates a second, and the last change is
//! never lost (it is sent on the next look).

use std::collections::HashMap;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use axum::extract::{Path, State};
use axum::response::{IntoResponse, Response};
use axum::Json;
use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use tokio::time::timeout;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::{ApiError, Problem};
use super::extract::WsUpgrade;
use super::stream::close_code;
use super::AppState;
use crate::stream::registry::{FleetEvent, FleetSnapshot, VehicleRemoved, VehicleUpdate};
use crate::stream::VehicleView;

/// The shortest interval between two updates of one vehicle on the events socket.
pub const FLEET_EVENT_INTERVAL: Duration = Duration::from_millis(250);

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list_vehicles)).routes(routes!(fleet_events)).routes(routes!(get_vehicle))
}

/// Every vehicle with a stream session.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct VehicleList {
    pub vehicles: Vec<VehicleView>,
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
    super::stream::socket_limits(ws, 64 * 1024).on_upgrade(move |socket| serve_fleet_events(socket, state))
}

async fn serve_fleet_events(socket: WebSocket, state: AppState) {
    let _guard = state.stream.track();
    let _metrics = crate::telemetry::WsSession::open();
    let registry = state.stream.registry.clone();
    let lag = Duration::from_millis(state.config.stream_max_lag_ms);
    let (mut sink, mut source) = socket.split();
    let mut changes = registry.subscribe();
    let shutdown = state.stream.shutdown_signal();
    tokio::pin!(shutdown);

    let send = |event: FleetEvent| Message::Text(serde_json::to_string(&event).unwrap_or_default().into());
    let mut seen: HashMap<String, u64> = HashMap::new();
    // Read the counter before listing: a change racing the listing is then sent again, never lost.
    let listed_at = *changes.borrow_and_update();
    let vehicles = registry.list();
    for v in &vehicles {
        seen.insert(v.vehicle_id.clone(), listed_at);
    }
    if sink.send(send(FleetEvent::Snapshot(FleetSnapshot { vehicles }))).await.is_err() {
        return;
    }
    let mut keep_alive = super::stream::KeepAlive::new(&state.config);
    let close = loop {
        let (due, idle) = keep_alive.due();
        tokio::select! {
            biased;
            () = &mut shutdown => break Some((close_code::GOING_AWAY, "server shutting down")),
            frame = source.next() => match frame {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break None,
                Some(Ok(_)) => { keep_alive.heard(); continue } // pongs; nothing else to say to us
            },
            () = tokio::time::sleep_until(due) => {
                if idle {
                    break Some((close_code::GOING_AWAY, "idle timeout"));
                }
                keep_alive.pinged();
                match timeout(lag, sink.send(Message::Ping(Default::default()))).await {
                    Ok(Ok(())) => continue,
                    Ok(Err(_)) | Err(_) => return,
                }
            }
            changed = changes.changed() => if changed.is_err() { break None },
        }
        changes.borrow_and_update();
        let mut events: Vec<FleetEvent> = Vec::new();
        registry.sweep();
        let present = registry.vehicle_ids();
        seen.retain(|id, _| {
            let keep = present.contains(id);
            if !keep {
                events.push(FleetEvent::VehicleRemoved(VehicleRemoved { vehicle_id: id.clone() }));
            }
            keep
        });
        for (version, vehicle) in registry.changed_since(&seen) {
            seen.insert(vehicle.vehicle_id.clone(), version);
            events.push(FleetEvent::Vehicle(VehicleUpdate { vehicle }));
        }
        for event in events {
            match timeout(lag, sink.send(send(event))).await {
                Ok(Ok(())) => {}
                // A watcher that does not read is dropped, not buffered for.
                Ok(Err(_)) | Err(_) => return,
            }
        }
        tokio::time::sleep(FLEET_EVENT_INTERVAL).await;
    };
    if let Some((code, reason)) = close {
        let frame = axum::extract::ws::CloseFrame { code, reason: reason.into() };
        let _ = timeout(Duration::from_secs(2), sink.send(Message::Close(Some(frame)))).await;
    }
}
