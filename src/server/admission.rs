//! Who gets a connection slot at the cap. A connection that has not yet sent one complete
//! request head is *unproven*: it may be a slow client, or a slowloris socket trickling bytes
//! to hold the slot until the header timeout. At the cap, a new connection evicts the oldest
//! unproven one instead of being refused, so that held partial heads cannot lock real clients
//! out; only when every slot is held by a connection that has sent a request is a newcomer
//! answered 503. A connection that has sent a request is never evicted (it may be mid-response).

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};

/// How long a newcomer waits for the slot an evicted connection frees.
const EVICTION_WAIT: Duration = Duration::from_millis(500);

/// The connection slots and the unproven connections, oldest first.
pub(super) struct Admission {
    slots: Arc<Semaphore>,
    unproven: Mutex<Unproven>,
}

#[derive(Default)]
struct Unproven {
    next_id: u64,
    /// By age (ids increase): the signal that tells each one to close.
    by_age: BTreeMap<u64, Arc<Notify>>,
}

/// One admitted connection: its slot, and (until its first request) its place among the
/// unproven. Dropping it frees both.
pub(super) struct Admitted {
    admission: Arc<Admission>,
    id: u64,
    _slot: OwnedSemaphorePermit,
    /// Notified when the connection is evicted: close it at once.
    pub evicted: Arc<Notify>,
}

impl Admission {
    pub(super) fn new(max_connections: usize) -> Arc<Self> {
        Arc::new(Self { slots: Arc::new(Semaphore::new(max_connections)), unproven: Mutex::default() })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Unproven> {
        self.unproven.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A slot for a new connection: a free one, or the one the oldest unproven connection gives
    /// up. `None` when every slot is held by a connection that has sent a request.
    pub(super) async fn admit(self: &Arc<Self>) -> Option<Admitted> {
        let slot = match self.slots.clone().try_acquire_owned() {
            Ok(slot) => slot,
            Err(_) => {
                let victim = self.lock().by_age.pop_first();
                let (_, evict) = victim?;
                evict.notify_one();
                tokio::time::timeout(EVICTION_WAIT, self.slots.clone().acquire_owned()).await.ok()?.ok()?
            }
        };
        let evicted = Arc::new(Notify::new());
        let mut unproven = self.lock();
        let id = unproven.next_id;
        unproven.next_id += 1;
        unproven.by_age.insert(id, evicted.clone());
        Some(Admitted { admission: self.clone(), id, _slot: slot, evicted })
    }

    /// Wait until every slot is free (every admitted connection has ended).
    pub(super) async fn wait_all_closed(&self, max_connections: usize) {
        let _all = self.slots.acquire_many(max_connections as u32).await;
    }
}

impl Admitted {
    /// The connection sent a complete request head: it is no longer evictable.
    pub(super) fn proven(&self) {
        self.admission.lock().by_age.remove(&self.id);
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        self.admission.lock().by_age.remove(&self.id);
    }
}
