//! Where the sessions live between connections, and what the fleet view reads.
//!
//! A session belongs to a vehicle, not to a connection: a logger whose link drops reconnects
//! with the same `vehicle_id` and resumes the same state within the TTL. A second connection
//! for a vehicle that is still connected **takes over** (the logger that reconnects after a
//! half-open TCP link is the newer one and must not be locked out by its own ghost); the old
//! connection is told through its takeover channel and closes with 4000.
//!
//! Locks: the registry map, then a session. Connections lock only their own session per
//! message; nothing awaits while holding either.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{oneshot, watch};

use super::session::{SessionConfig, StreamSession};
use crate::honesty::CoverageSummary;
use crate::model::ModelKind;
use crate::predict::LocalizationMoments;

/// A session shared between the registry and the connection that owns it.
pub type SharedSession = Arc<Mutex<StreamSession>>;

/// Lock a session, recovering from a poisoned lock (the state is plain numbers).
pub fn lock(session: &SharedSession) -> MutexGuard<'_, StreamSession> {
    session.lock().unwrap_or_else(|p| p.into_inner())
}

/// How long a session that never received a step stays resumable (at most the TTL).
pub const EMPTY_SESSION_TTL: Duration = Duration::from_secs(10);

struct Slot {
    session: SharedSession,
    owner: Option<Owner>,
    /// When the last connection left; the slot expires `ttl` later.
    detached_at: Option<Instant>,
}

struct Owner {
    connection: u64,
    takeover: oneshot::Sender<()>,
}

/// Why a `start` cannot have a session.
#[derive(Debug, Clone, PartialEq)]
pub enum ClaimError {
    /// At the configured maximum of sessions.
    Full { max: usize },
    /// The vehicle has a live session with a different configuration.
    ConfigMismatch,
}

/// A claimed session.
pub struct Claim {
    pub session: SharedSession,
    pub resumed: bool,
    /// Completes when a newer connection takes the vehicle over.
    pub takeover: oneshot::Receiver<()>,
}

/// All sessions, by vehicle id, with the fleet-change signal.
pub struct SessionRegistry {
    slots: Mutex<HashMap<String, Slot>>,
    max_sessions: usize,
    ttl: Duration,
    next_id: AtomicU64,
    /// Fleet-wide change counter; the fleet events socket waits on it.
    changes: watch::Sender<u64>,
}

impl SessionRegistry {
    pub fn new(max_sessions: usize, ttl: Duration) -> Self {
        Self {
            slots: Mutex::new(HashMap::new()),
            max_sessions,
            ttl,
            next_id: AtomicU64::new(1),
            changes: watch::Sender::new(0),
        }
    }

    fn slots(&self) -> MutexGuard<'_, HashMap<String, Slot>> {
        self.slots.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A fresh connection id.
    pub fn connection_id(&self) -> u64 {
        self.next_id.fetch_add(1, Ordering::Relaxed)
    }

    /// Record a change of `session` at `now_unix_ms` and wake the fleet watchers.
    pub fn touch(&self, session: &mut StreamSession, now_unix_ms: u64) {
        session.updated_unix_ms = now_unix_ms;
        self.changes.send_modify(|v| {
            *v += 1;
            session.version = *v;
        });
    }

    /// Subscribe to fleet changes (the value is the change counter).
    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.changes.subscribe()
    }

    /// Resume the vehicle's session or open a new one, owned by `connection` from now on.
    pub fn claim(
        &self,
        vehicle_id: &str,
        config: SessionConfig,
        connection: u64,
        now_unix_ms: u64,
    ) -> Result<Claim, ClaimError> {
        let (tx, rx) = oneshot::channel();
        let owner = Owner { connection, takeover: tx };
        let mut slots = self.slots();
        self.sweep_locked(&mut slots, Instant::now());
        if let Some(slot) = slots.get_mut(vehicle_id) {
            if lock(&slot.session).config() != &config {
                return Err(ClaimError::ConfigMismatch);
            }
            if let Some(old) = slot.owner.replace(owner) {
                let _ = old.takeover.send(());
            }
            slot.detached_at = None;
            let session = slot.session.clone();
            drop(slots);
            self.touch(&mut lock(&session), now_unix_ms);
            return Ok(Claim { session, resumed: true, takeover: rx });
        }
        if slots.len() >= self.max_sessions {
            return Err(ClaimError::Full { max: self.max_sessions });
        }
        let id = format!("s{:016x}", self.next_id.fetch_add(1, Ordering::Relaxed));
        let mut session = StreamSession::new(id, vehicle_id.to_owned(), config);
        self.touch(&mut session, now_unix_ms);
        let session = Arc::new(Mutex::new(session));
        slots.insert(vehicle_id.to_owned(), Slot { session: session.clone(), owner: Some(owner), detached_at: None });
        Ok(Claim { session, resumed: false, takeover: rx })
    }

    /// The connection is gone; the session stays resumable for the TTL.
    pub fn release(&self, vehicle_id: &str, connection: u64, now_unix_ms: u64) {
        let mut slots = self.slots();
        let Some(slot) = slots.get_mut(vehicle_id) else {
            return;
        };
        if slot.owner.as_ref().map(|o| o.connection) != Some(connection) {
            return; // taken over: the newer connection owns it
        }
        slot.owner = None;
        slot.detached_at = Some(Instant::now());
        let session = slot.session.clone();
        drop(slots);
        self.touch(&mut lock(&session), now_unix_ms);
    }

    /// Drop sessions detached for longer than the TTL; returns their vehicle ids.
    pub fn sweep(&self) -> Vec<String> {
        self.sweep_locked(&mut self.slots(), Instant::now())
    }

    fn sweep_locked(&self, slots: &mut HashMap<String, Slot>, now: Instant) -> Vec<String> {
        let expired: Vec<String> = slots
            .iter()
            .filter(|(_, s)| {
                s.detached_at.is_some_and(|t| {
                    // A session that never got a step has nothing worth keeping: holding it
                    // for the whole TTL let start-then-disconnect connections fill the cap.
                    let ttl = if lock(&s.session).last_seq() == 0 { self.ttl.min(EMPTY_SESSION_TTL) } else { self.ttl };
                    now.duration_since(t) >= ttl
                })
            })
            .map(|(k, _)| k.clone())
            .collect();
        for k in &expired {
            slots.remove(k);
        }
        expired
    }

    /// The ids of every vehicle with a session.
    pub fn vehicle_ids(&self) -> std::collections::HashSet<String> {
        self.slots().keys().cloned().collect()
    }

    pub fn len(&self) -> usize {
        self.slots().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every vehicle, sorted by id.
    pub fn list(&self) -> Vec<VehicleView> {
        self.sweep();
        let mut out: Vec<VehicleView> =
            self.slots().values().map(|slot| VehicleView::new(&lock(&slot.session), slot.owner.is_some())).collect();
        out.sort_by(|a, b| a.vehicle_id.cmp(&b.vehicle_id));
        out
    }

    pub fn get(&self, vehicle_id: &str) -> Option<VehicleView> {
        let slots = self.slots();
        let slot = slots.get(vehicle_id)?;
        let view = VehicleView::new(&lock(&slot.session), slot.owner.is_some());
        Some(view)
    }

    /// Vehicles changed after `since` (by change counter), with the counter they are at.
    pub fn changed_since(&self, since: &HashMap<String, u64>) -> Vec<(u64, VehicleView)> {
        self.slots()
            .values()
            .filter_map(|slot| {
                let s = lock(&slot.session);
                let seen = since.get(s.vehicle_id()).copied().unwrap_or(0);
                (s.version > seen).then(|| (s.version, VehicleView::new(&s, slot.owner.is_some())))
            })
            .collect()
    }
}

/// One vehicle as the fleet view shows it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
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
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct VehicleMoments {
    pub model: ModelKind,
    pub mean_x: f64,
    pub mean_y: f64,
    pub var_x: f64,
    pub var_y: f64,
    /// Semi-major axis (m) of the error ellipse at `confidence`.
    pub semi_major: f64,
    pub confidence: f64,
    /// Autoware-style sizes at the nominal heading.
    pub localization: LocalizationMoments,
}

impl VehicleView {
    fn new(s: &StreamSession, connected: bool) -> Self {
        let (model, m) = s.lead_moments();
        let confidence = s.config().confidence;
        Self {
            vehicle_id: s.vehicle_id().to_owned(),
            session: s.id().to_owned(),
            last_seq: s.last_seq(),
            updated_unix_ms: s.updated_unix_ms,
            connected,
            moments: VehicleMoments {
                model,
                mean_x: m.mean_x,
                mean_y: m.mean_y,
                var_x: m.var_x,
                var_y: m.var_y,
                semi_major: m.ellipse(confidence).semi_major,
                confidence,
                localization: LocalizationMoments::new(&m, s.nominal().heading, &s.config().localization),
            },
            alert_exceeded: s.alert_exceeded(),
            honesty: s.lead_coverage(),
        }
    }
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
