//! The fleet view's messages: `GET /v1/vehicles` and `GET /v1/vehicles/events`.

use serde::{Deserialize, Serialize};

use crate::honesty::CoverageSummary;
use crate::model::{ModelKind, Moments};
use crate::predict::LocalizationMoments;

/// One vehicle as the fleet view shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct VehicleView {
    pub vehicle_id: String,
    pub session: String,
    /// The last applied seq.
    pub last_seq: u64,
    /// Time of the last change, Unix milliseconds.
    pub updated_unix_ms: u64,
    /// Whether a connection currently streams for it.
    pub connected: bool,
    pub moments: VehicleMoments,
    /// Present when the session has an alert: whether the radius is exceeded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alert_exceeded: Option<bool>,
    /// The lead model's coverage of the vehicle's fixes (docs/math.md §8).
    pub honesty: CoverageSummary,
}

/// The lead model's moments (exact, or the first model listed).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct VehicleMoments {
    pub model: ModelKind,
    #[serde(flatten)]
    pub moments: Moments,
    /// Semi-major axis (m) of the error ellipse at `confidence`.
    pub semi_major: f64,
    pub confidence: f64,
    /// Autoware-style sizes at the nominal heading.
    pub localization: LocalizationMoments,
}

/// What `GET /v1/vehicles/events` pushes.
// Nearly every event is a `Vehicle` update, so boxing it would allocate for the common case.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum FleetEvent {
    /// Every vehicle, once, on connect.
    Snapshot(FleetSnapshot),
    /// One vehicle changed (at most every 250 ms per vehicle).
    Vehicle(VehicleUpdate),
    /// A detached session expired.
    VehicleRemoved(VehicleRemoved),
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct FleetSnapshot {
    pub vehicles: Vec<VehicleView>,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct VehicleUpdate {
    pub vehicle: VehicleView,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct VehicleRemoved {
    pub vehicle_id: String,
}

/// Every vehicle with a stream session.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct VehicleList {
    pub vehicles: Vec<VehicleView>,
}
