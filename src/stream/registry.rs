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
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use super::session::{SessionConfig, StreamSession};
use crate::predict::LocalizationMoments;
use crate::wire::fleet::{VehicleMoments, VehicleView};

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
    /// With a shared store (`shared.rs`): the generation this replica holds the vehicle under.
    generation: Option<i64>,
    /// The session's change counter at its last durable checkpoint.
    checkpointed_version: u64,
    /// The last durable seq, which the connection announces (`checkpointed`).
    durable: watch::Sender<u64>,
}

impl Slot {
    fn new(session: SharedSession, owner: Owner, generation: Option<i64>) -> Self {
        Self {
            session,
            owner: Some(owner),
            detached_at: None,
            generation,
            checkpointed_version: 0,
            durable: watch::Sender::new(0),
        }
    }
}

/// What a shared store says about a vehicle's row before this replica claimed it (`shared.rs`
/// reads it; the registry resumes from it). The registry's side of the store, declared here so
/// that the registry never imports the store (which imports the registry).
#[derive(Debug)]
pub struct PreviousOwner {
    pub owner: String,
    pub generation: i64,
    pub session: String,
    /// The last checkpoint (none before the first write).
    pub state: Option<Vec<u8>>,
}

/// One changed session, as the registry hands it to a shared store to checkpoint.
pub struct CheckpointWrite {
    pub vehicle_id: String,
    pub generation: i64,
    pub state: Vec<u8>,
    pub last_seq: u64,
    pub view: String,
    pub detached: bool,
    /// The session's change counter at the checkpoint.
    pub version: u64,
}

/// Another replica's vehicle, as the fleet view shows it (`shared.rs` reads them).
pub struct RemoteVehicle {
    pub vehicle_id: String,
    /// The database time of its last checkpoint: unchanged means the view is unchanged.
    pub updated_ms: i64,
    pub connected: bool,
    /// The view as JSON; `None` when it is the one already held (same `updated_ms`).
    pub view: Option<String>,
}

struct RemoteEntry {
    updated_ms: i64,
    view: VehicleView,
    /// The change counter at its last change, as a local session's `version`.
    version: u64,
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
    /// The shared store's checkpoint of the vehicle could not be restored.
    Restore(String),
}

/// A claimed session.
pub struct Claim {
    pub session: SharedSession,
    pub resumed: bool,
    /// Completes when a newer connection takes the vehicle over.
    pub takeover: oneshot::Receiver<()>,
    /// The last durable seq (changes only with a shared store).
    pub durable: watch::Receiver<u64>,
}

/// All sessions, by vehicle id, with the fleet-change signal.
pub struct SessionRegistry {
    slots: Mutex<HashMap<String, Slot>>,
    max_sessions: usize,
    ttl: Duration,
    next_id: AtomicU64,
    /// Fleet-wide change counter: each change of a session takes the next value.
    counter: AtomicU64,
    /// Wakes the fleet events sockets. It is sent only when one of them waits (`armed`), so a
    /// step costs an atomic add, not a notification of every socket.
    changes: watch::Sender<()>,
    armed: AtomicBool,
    /// Other replicas' vehicles (empty without a shared store), by vehicle id.
    remote: Mutex<HashMap<String, RemoteEntry>>,
    /// Expired shared sessions (vehicle id, generation) whose rows are still to be deleted.
    expired: Mutex<Vec<(String, i64)>>,
}

impl SessionRegistry {
    pub fn new(max_sessions: usize, ttl: Duration) -> Self {
        Self {
            slots: Mutex::new(HashMap::new()),
            max_sessions,
            ttl,
            next_id: AtomicU64::new(1),
            counter: AtomicU64::new(0),
            changes: watch::Sender::new(()),
            armed: AtomicBool::new(false),
            remote: Mutex::new(HashMap::new()),
            expired: Mutex::new(Vec::new()),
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
        session.version = self.next_change();
        self.wake_fleet();
    }

    /// Take the next value of the change counter (then [`wake_fleet`](Self::wake_fleet), once
    /// the change can be read).
    fn next_change(&self) -> u64 {
        self.counter.fetch_add(1, Ordering::SeqCst) + 1
    }

    /// Wake a fleet socket waiting for a change.
    fn wake_fleet(&self) {
        // SeqCst here and in `arm_changes`: either the waiter reads the change, or this reads
        // its arming and wakes it.
        if self.armed.load(Ordering::SeqCst) && self.armed.swap(false, Ordering::SeqCst) {
            self.changes.send_replace(());
        }
    }

    /// The fleet-wide change counter.
    pub fn change_counter(&self) -> u64 {
        self.counter.load(Ordering::SeqCst)
    }

    /// Ask to be woken (through [`subscribe`](Self::subscribe)'s receiver) at the next change.
    /// Read [`change_counter`](Self::change_counter) after arming: a change before the arming
    /// shows there, one after it wakes the receiver.
    pub fn arm_changes(&self) {
        self.armed.store(true, Ordering::SeqCst);
    }

    /// The receiver that [`arm_changes`](Self::arm_changes) wakes.
    pub fn subscribe(&self) -> watch::Receiver<()> {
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
            let durable = slot.durable.subscribe();
            drop(slots);
            self.touch(&mut lock(&session), now_unix_ms);
            return Ok(Claim { session, resumed: true, takeover: rx, durable });
        }
        if slots.len() >= self.max_sessions {
            return Err(ClaimError::Full { max: self.max_sessions });
        }
        let session = StreamSession::new(self.new_session_id(), vehicle_id.to_owned(), config);
        Ok(self.insert(&mut slots, session, owner, None, now_unix_ms, rx, false))
    }

    /// A fresh session id.
    pub fn new_session_id(&self) -> String {
        format!("s{:016x}", self.next_id.fetch_add(1, Ordering::Relaxed))
    }

    /// Whether a `start` for `vehicle_id` would find room (checked before a shared claim, so
    /// that a full replica does not take a vehicle it then refuses).
    pub fn has_room(&self, vehicle_id: &str) -> Result<(), ClaimError> {
        let mut slots = self.slots();
        self.sweep_locked(&mut slots, Instant::now());
        if slots.contains_key(vehicle_id) || slots.len() < self.max_sessions {
            Ok(())
        } else {
            Err(ClaimError::Full { max: self.max_sessions })
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn insert(
        &self,
        slots: &mut HashMap<String, Slot>,
        mut session: StreamSession,
        owner: Owner,
        generation: Option<i64>,
        now_unix_ms: u64,
        takeover: oneshot::Receiver<()>,
        resumed: bool,
    ) -> Claim {
        self.touch(&mut session, now_unix_ms);
        let vehicle_id = session.vehicle_id().to_owned();
        let session = Arc::new(Mutex::new(session));
        let slot = Slot::new(session.clone(), owner, generation);
        let durable = slot.durable.subscribe();
        slots.insert(vehicle_id, slot);
        Claim { session, resumed, takeover, durable }
    }

    /// Take the vehicle after the shared store gave this replica `generation` (see
    /// `shared.rs`): from memory when this replica held the generation just ended (`ours`),
    /// else from the store's checkpoint in `previous`.
    #[allow(clippy::too_many_arguments)]
    pub fn claim_shared(
        &self,
        vehicle_id: &str,
        config: SessionConfig,
        connection: u64,
        now_unix_ms: u64,
        generation: i64,
        previous: Option<PreviousOwner>,
        ours: bool,
    ) -> Result<Claim, ClaimError> {
        let (tx, rx) = oneshot::channel();
        let owner = Owner { connection, takeover: tx };
        let mut slots = self.slots();
        self.sweep_locked(&mut slots, Instant::now());
        self.remote_entries().remove(vehicle_id);
        let held = slots.get(vehicle_id).and_then(|s| s.generation);
        if let (true, Some(p), Some(held)) = (ours, &previous, held) {
            if held == p.generation {
                let slot = slots.get_mut(vehicle_id).expect("held");
                if let Some(old) = slot.owner.replace(owner) {
                    let _ = old.takeover.send(());
                }
                slot.detached_at = None;
                slot.generation = Some(generation);
                let session = slot.session.clone();
                let durable = slot.durable.subscribe();
                drop(slots);
                self.touch(&mut lock(&session), now_unix_ms);
                return Ok(Claim { session, resumed: true, takeover: rx, durable });
            }
        }
        // Our copy, if any, is older than the store's: another replica held the vehicle since.
        if let Some(old) = slots.remove(vehicle_id).and_then(|s| s.owner) {
            let _ = old.takeover.send(());
        }
        if slots.len() >= self.max_sessions {
            return Err(ClaimError::Full { max: self.max_sessions });
        }
        let resumed = previous.is_some();
        let session = match previous {
            Some(PreviousOwner { session, state: Some(state), .. }) => {
                StreamSession::restore(session, vehicle_id.to_owned(), config, &state)
                    .map_err(|e| ClaimError::Restore(e.to_string()))?
            }
            Some(PreviousOwner { session, state: None, .. }) => {
                StreamSession::new(session, vehicle_id.to_owned(), config)
            }
            None => StreamSession::new(self.new_session_id(), vehicle_id.to_owned(), config),
        };
        Ok(self.insert(&mut slots, session, owner, Some(generation), now_unix_ms, rx, resumed))
    }

    /// Every shared session this replica holds, with its generation.
    pub fn held(&self) -> Vec<(String, i64)> {
        self.slots().iter().filter_map(|(id, slot)| Some((id.clone(), slot.generation?))).collect()
    }

    /// The shared sessions changed since their last checkpoint, with `checkpoint(session)`.
    pub fn pending_checkpoints(&self, checkpoint: impl Fn(&StreamSession) -> Vec<u8>) -> Vec<CheckpointWrite> {
        let changed: Vec<(String, i64, SharedSession, bool, u64)> = self
            .slots()
            .iter()
            .filter_map(|(id, slot)| {
                let generation = slot.generation?;
                Some((id.clone(), generation, slot.session.clone(), slot.owner.is_some(), slot.checkpointed_version))
            })
            .collect();
        // Each session is read under its own lock only, not the map's.
        changed
            .into_iter()
            .filter_map(|(vehicle_id, generation, session, connected, done)| {
                let s = lock(&session);
                (s.version > done).then(|| CheckpointWrite {
                    vehicle_id,
                    generation,
                    state: checkpoint(&s),
                    last_seq: s.last_seq(),
                    view: serde_json::to_string(&VehicleView::new(&s, connected)).unwrap_or_default(),
                    detached: !connected,
                    version: s.version,
                })
            })
            .collect()
    }

    /// A checkpoint of the vehicle at change counter `version` and `seq` is durable.
    pub fn checkpointed(&self, vehicle_id: &str, generation: i64, version: u64, seq: u64) {
        if let Some(slot) = self.slots().get_mut(vehicle_id).filter(|s| s.generation == Some(generation)) {
            slot.checkpointed_version = slot.checkpointed_version.max(version);
            slot.durable.send_if_modified(|d| {
                let newer = seq > *d;
                *d = (*d).max(seq);
                newer
            });
        }
    }

    /// Another replica holds the vehicle now: drop our copy and end its connection (4000).
    pub fn lost(&self, vehicle_id: &str, generation: i64) {
        let mut slots = self.slots();
        if slots.get(vehicle_id).is_some_and(|s| s.generation == Some(generation)) {
            if let Some(owner) = slots.remove(vehicle_id).and_then(|s| s.owner) {
                let _ = owner.takeover.send(());
            }
        }
    }

    /// Expired shared sessions whose rows are to be deleted, since the last call.
    pub fn take_expired(&self) -> Vec<(String, i64)> {
        self.sweep();
        std::mem::take(&mut *self.expired.lock().unwrap_or_else(|p| p.into_inner()))
    }

    fn remote_entries(&self) -> MutexGuard<'_, HashMap<String, RemoteEntry>> {
        self.remote.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The other replicas' vehicles held, with the time of the view held.
    pub fn remote_known(&self) -> Vec<(String, i64)> {
        self.remote_entries().iter().map(|(k, e)| (k.clone(), e.updated_ms)).collect()
    }

    /// Replace the other replicas' vehicles (vehicles not listed are gone), waking the fleet
    /// watchers when anything changed. Vehicles this replica holds are left out.
    pub fn set_remote(&self, vehicles: Vec<RemoteVehicle>) {
        let local = self.slots().keys().cloned().collect::<std::collections::HashSet<_>>();
        let mut entries = self.remote_entries();
        let mut next = HashMap::with_capacity(vehicles.len());
        let mut changed = Vec::new();
        for v in vehicles.into_iter().filter(|v| !local.contains(&v.vehicle_id)) {
            let old = entries.remove(&v.vehicle_id);
            let (mut view, mut version, fresh) = match (v.view, old) {
                (Some(json), old) => match serde_json::from_str::<VehicleView>(&json) {
                    Ok(view) => (view, 0, true),
                    Err(e) => {
                        tracing::warn!(vehicle_id = v.vehicle_id, error = %e, "unreadable fleet view in the shared store");
                        match old {
                            Some(old) => (old.view, old.version, false),
                            None => continue,
                        }
                    }
                },
                (None, Some(old)) => (old.view, old.version, false),
                (None, None) => continue,
            };
            if fresh || view.connected != v.connected {
                view.connected = v.connected;
                version = 0; // assigned below
                changed.push(v.vehicle_id.clone());
            }
            next.insert(v.vehicle_id, RemoteEntry { updated_ms: v.updated_ms, view, version });
        }
        let removed = !entries.is_empty();
        let announce = !changed.is_empty() || removed;
        if announce {
            let version = self.next_change();
            for id in &changed {
                if let Some(e) = next.get_mut(id) {
                    e.version = version;
                }
            }
        }
        *entries = next;
        drop(entries);
        if announce {
            self.wake_fleet();
        }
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
        let mut shared = Vec::new();
        for k in &expired {
            if let Some(generation) = slots.remove(k).and_then(|s| s.generation) {
                shared.push((k.clone(), generation));
            }
        }
        if !shared.is_empty() {
            self.expired.lock().unwrap_or_else(|p| p.into_inner()).extend(shared);
        }
        expired
    }

    /// The ids of every vehicle with a session.
    pub fn vehicle_ids(&self) -> std::collections::HashSet<String> {
        let mut ids: std::collections::HashSet<String> = self.slots().keys().cloned().collect();
        ids.extend(self.remote_entries().keys().cloned());
        ids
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
        let remote = self.remote_entries();
        let local: std::collections::HashSet<&str> = out.iter().map(|v| v.vehicle_id.as_str()).collect();
        let others: Vec<VehicleView> =
            remote.values().filter(|e| !local.contains(e.view.vehicle_id.as_str())).map(|e| e.view.clone()).collect();
        drop(remote);
        out.extend(others);
        out.sort_by(|a, b| a.vehicle_id.cmp(&b.vehicle_id));
        out
    }

    pub fn get(&self, vehicle_id: &str) -> Option<VehicleView> {
        if let Some(slot) = self.slots().get(vehicle_id) {
            return Some(VehicleView::new(&lock(&slot.session), slot.owner.is_some()));
        }
        self.remote_entries().get(vehicle_id).map(|e| e.view.clone())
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
            .chain(self.remote_entries().values().filter_map(|e| {
                let seen = since.get(&e.view.vehicle_id).copied().unwrap_or(0);
                (e.version > seen).then(|| (e.version, e.view.clone()))
            }))
            .collect()
    }
}

impl VehicleView {
    fn new(s: &StreamSession, connected: bool) -> Self {
        let (model, m) = s.lead_moments();
        let confidence = s.config().confidence();
        Self {
            vehicle_id: s.vehicle_id().to_owned(),
            session: s.id().to_owned(),
            last_seq: s.last_seq(),
            updated_unix_ms: s.updated_unix_ms,
            connected,
            moments: VehicleMoments {
                model,
                moments: m,
                semi_major: m.ellipse(confidence).semi_major,
                confidence,
                localization: LocalizationMoments::new(&m, s.nominal().heading, s.config().localization()),
            },
            alert_exceeded: s.alert_exceeded(),
            honesty: s.lead_coverage(),
        }
    }
}
