//! Who gets a connection slot, so that no client can hold them all (issue 28, finding 8).
//!
//! Every connection is in one of three states: *unproven* (it has not yet sent one complete
//! request head: a slow client, or a slowloris socket trickling bytes), *busy* (a request is
//! being served: closing it would lose a response) or *idle* (a keep-alive connection between
//! requests: RFC 9112 §9.6 lets a server close it at any time, and clients retry on a fresh
//! one). Admission of a connection from client `c` (its peer IP, or the /64 of an IPv6 peer):
//!
//! 1. **Per-client budget.** When `c` already holds `per_client` connections, the newcomer
//!    replaces `c`'s own oldest unproven or least recently used idle connection; when all of
//!    `c`'s connections are busy it is refused ([`Refused::ClientBudget`]). One address can
//!    therefore never hold more than its budget, whatever its connections do.
//! 2. **Free slot.** Under the cap (`max_connections`) it is admitted.
//! 3. **At the cap** it evicts, of the connections that are not busy, one of the client
//!    holding the most slots: an unproven one first, then an idle one that never presented a
//!    valid API key, then the least recently used. An idle connection is only taken from a
//!    client that holds more slots than `c` (so eviction always moves towards a fair share);
//!    an unproven one from anyone (held partial heads must not lock real clients out).
//!    When every slot is busy, or no idle connection belongs to a bigger holder, it is refused
//!    ([`Refused::Full`]).
//! 4. **Probes at the cap.** A connection refused as `Full` may still take one of
//!    [`PROBE_CONNECTIONS`] reserved slots, served one request without keep-alive: `/healthz`
//!    and `/readyz` are answered normally, anything else 503 (see `server.rs`). Connections
//!    refused for their client's budget do not get one, so a greedy client cannot take them.
//!
//! The peer is the TCP peer, never `X-Forwarded-For`: behind `--trust-forwarded-for` the peer
//! is the gateway, whose budget defaults to the whole cap, and the gateway must apply its own
//! per-client connection and request limits (docs/deploy.md).

use std::collections::{BTreeMap, HashMap};
use std::net::IpAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};

/// How long a newcomer waits for the slot an evicted connection frees.
const EVICTION_WAIT: Duration = Duration::from_millis(500);

/// Slots kept for probes arriving when every regular slot is taken (see the module docs).
pub(super) const PROBE_CONNECTIONS: usize = 8;

/// The default per-client budget: a quarter of the cap (at least 1); the whole cap behind a
/// trusted gateway, where every connection comes from the gateway.
pub(super) fn per_client_budget(max_connections: usize, explicit: Option<usize>, behind_gateway: bool) -> usize {
    let max = max_connections.max(1);
    match explicit {
        Some(n) => n.clamp(1, max),
        None if behind_gateway => max,
        None => (max / 4).max(1),
    }
}

/// Whose budget a connection counts against: the peer's IPv4 address, or the /64 of an IPv6
/// address (one host is routinely given a whole /64, so a finer key would be free to multiply).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(super) struct ClientKey(IpAddr);

impl From<IpAddr> for ClientKey {
    fn from(ip: IpAddr) -> Self {
        match ip {
            IpAddr::V4(v4) => Self(IpAddr::V4(v4)),
            IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
                Some(v4) => Self(IpAddr::V4(v4)),
                None => Self(IpAddr::V6((u128::from(v6) & !((1u128 << 64) - 1)).into())),
            },
        }
    }
}

/// Why a connection was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Refused {
    /// Every slot is busy, or held by clients holding no more than this one.
    Full,
    /// The client holds its budget of connections and all of them are busy.
    ClientBudget,
}

/// The connection slots and what each admitted connection is doing.
pub(super) struct Admission {
    slots: Arc<Semaphore>,
    probe_slots: Arc<Semaphore>,
    max_connections: usize,
    per_client: usize,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    next_id: u64,
    /// Bumped at every request start and end: "least recently used" without a clock.
    tick: u64,
    /// By id, which is by age.
    conns: BTreeMap<u64, Conn>,
    /// Connections per client, counting admissions still waiting for their slot.
    held: HashMap<ClientKey, usize>,
}

struct Conn {
    client: ClientKey,
    proven: bool,
    /// Requests being served (hyper serves one at a time on HTTP/1.1; a count to be safe).
    in_flight: u32,
    /// Sent a valid API key at least once: evicted after the anonymous ones.
    authenticated: bool,
    last_used: u64,
    /// Already told to close: not chosen twice.
    evicting: bool,
    evict: Arc<Notify>,
}

impl State {
    fn held(&self, client: ClientKey) -> usize {
        self.held.get(&client).copied().unwrap_or(0)
    }

    /// The connection to close for a newcomer of `client` (see the module docs).
    fn victim(&self, client: ClientKey, own_only: bool) -> Option<u64> {
        let mine = self.held(client);
        self.conns
            .iter()
            .filter(|(_, c)| !c.evicting && c.in_flight == 0)
            .filter(|(_, c)| {
                if own_only {
                    c.client == client
                } else {
                    !c.proven || c.client == client || self.held(c.client) > mine
                }
            })
            // Largest holder, then unproven, then anonymous, then least recently used, then oldest.
            .max_by_key(|(&id, c)| {
                let (lru, oldest) = (std::cmp::Reverse(c.last_used), std::cmp::Reverse(id));
                (self.held(c.client), !c.proven, !c.authenticated, lru, oldest)
            })
            .map(|(&id, _)| id)
    }

    fn evict(&mut self, id: u64) {
        if let Some(conn) = self.conns.get_mut(&id) {
            conn.evicting = true;
            conn.evict.notify_one();
        }
    }

    fn release(&mut self, client: ClientKey) {
        if let Some(n) = self.held.get_mut(&client) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                self.held.remove(&client);
            }
        }
    }
}

/// One admitted connection: its slot and its entry. Dropping it frees both.
pub(super) struct Admitted {
    admission: Arc<Admission>,
    id: u64,
    client: ClientKey,
    _slot: OwnedSemaphorePermit,
    /// Notified when the connection is chosen for eviction: close it once it is not busy.
    pub evicted: Arc<Notify>,
}

/// Held while a request is served (moved into its response body, so until that is sent):
/// the connection is busy, and cannot be evicted, while one exists.
pub(super) struct InFlight {
    admission: Arc<Admission>,
    id: u64,
}

impl Admission {
    pub(super) fn new(max_connections: usize, per_client: usize) -> Arc<Self> {
        let max_connections = max_connections.max(1);
        Arc::new(Self {
            slots: Arc::new(Semaphore::new(max_connections)),
            probe_slots: Arc::new(Semaphore::new(PROBE_CONNECTIONS)),
            max_connections,
            per_client: per_client.clamp(1, max_connections),
            state: Mutex::default(),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A slot for a new connection from `peer` (see the module docs for who gives one up).
    pub(super) async fn admit(self: &Arc<Self>, peer: IpAddr) -> Result<Admitted, Refused> {
        let client = ClientKey::from(peer);
        // Decide, and count the newcomer against its client, under one lock, so that
        // concurrent newcomers of one client cannot all pass its budget.
        let slot = {
            let mut state = self.lock();
            let slot = self.slots.clone().try_acquire_owned().ok();
            if state.held(client) >= self.per_client {
                let victim = state.victim(client, true).ok_or(Refused::ClientBudget)?;
                state.evict(victim);
            } else if slot.is_none() {
                let victim = state.victim(client, false).ok_or(Refused::Full)?;
                state.evict(victim);
            }
            *state.held.entry(client).or_insert(0) += 1;
            slot
        };
        let slot = match slot {
            Some(slot) => slot,
            None => match tokio::time::timeout(EVICTION_WAIT, self.slots.clone().acquire_owned()).await {
                Ok(Ok(slot)) => slot,
                _ => {
                    self.lock().release(client);
                    return Err(Refused::Full);
                }
            },
        };
        let evict = Arc::new(Notify::new());
        let mut state = self.lock();
        let id = state.next_id;
        state.next_id += 1;
        let last_used = state.tick;
        state.conns.insert(
            id,
            Conn {
                client,
                proven: false,
                in_flight: 0,
                authenticated: false,
                last_used,
                evicting: false,
                evict: evict.clone(),
            },
        );
        Ok(Admitted { admission: self.clone(), id, client, _slot: slot, evicted: evict })
    }

    /// One of the slots kept for probes at the cap, if one is free.
    pub(super) fn probe_slot(&self) -> Option<OwnedSemaphorePermit> {
        self.probe_slots.clone().try_acquire_owned().ok()
    }

    /// Wait until every slot is free (every admitted connection, probes too, has ended).
    pub(super) async fn wait_all_closed(&self) {
        let _all = self.slots.acquire_many(self.max_connections as u32).await;
        let _probes = self.probe_slots.acquire_many(PROBE_CONNECTIONS as u32).await;
    }
}

impl Admitted {
    /// A request head arrived: the connection is proven and busy until the returned guard
    /// is dropped (after its response is sent). `authenticated`: it carried a valid API key.
    pub(super) fn request_started(&self, authenticated: bool) -> InFlight {
        let mut state = self.admission.lock();
        state.tick += 1;
        let tick = state.tick;
        if let Some(conn) = state.conns.get_mut(&self.id) {
            conn.proven = true;
            conn.in_flight += 1;
            conn.authenticated |= authenticated;
            conn.last_used = tick;
        }
        InFlight { admission: self.admission.clone(), id: self.id }
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        let mut state = self.admission.lock();
        state.tick += 1;
        let tick = state.tick;
        if let Some(conn) = state.conns.get_mut(&self.id) {
            conn.in_flight = conn.in_flight.saturating_sub(1);
            conn.last_used = tick;
        }
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        let mut state = self.admission.lock();
        state.conns.remove(&self.id);
        state.release(self.client);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn budgets_and_client_keys() {
        assert_eq!(per_client_budget(768, None, false), 192);
        assert_eq!(per_client_budget(768, None, true), 768);
        assert_eq!(per_client_budget(3, None, false), 1);
        assert_eq!(per_client_budget(16, Some(100), false), 16);
        assert_eq!(per_client_budget(16, Some(0), false), 1);
        assert_eq!(ClientKey::from(ip("2001:db8::1")), ClientKey::from(ip("2001:db8::ffff:2")));
        assert_ne!(ClientKey::from(ip("2001:db8::1")), ClientKey::from(ip("2001:db8:0:1::1")));
        assert_eq!(ClientKey::from(ip("::ffff:10.0.0.1")), ClientKey::from(ip("10.0.0.1")));
    }

    /// The slot accounting with connections that never close by themselves: evictions are
    /// observed through their notifications, and a closed connection is a dropped `Admitted`.
    #[tokio::test]
    async fn the_biggest_holders_idle_connection_makes_room() {
        let admission = Admission::new(4, 3);
        let (a, b) = (ip("127.0.0.2"), ip("127.0.0.3"));
        let mut held: Vec<Admitted> = Vec::new();
        for _ in 0..3 {
            held.push(admission.admit(a).await.unwrap());
        }
        // Past its budget, `a`'s busy connections are not replaced: refused.
        let busy: Vec<InFlight> = held.iter().map(|c| c.request_started(false)).collect();
        assert_eq!(admission.admit(a).await.err(), Some(Refused::ClientBudget));
        drop(busy);
        // `b` takes the last free slot; at the cap, busy `b` and idle `a`: a second `b`
        // evicts `a`'s least recently used idle connection (the first one).
        let b1 = admission.admit(b).await.unwrap();
        let _b1_busy = b1.request_started(false);
        let (first, rest) = held.split_first().unwrap();
        let evicted = first.evicted.clone();
        let admit = tokio::spawn({
            let admission = admission.clone();
            async move { admission.admit(b).await }
        });
        tokio::task::yield_now().await;
        evicted.notified().await;
        assert!(rest.iter().all(|c| !c.admission.lock().conns[&c.id].evicting));
        held.remove(0);
        let b2 = admit.await.unwrap().unwrap();
        // Now `a` holds 2 and `b` 2 (both busy): `b` may not take `a`'s idle slots any more.
        let _b2_busy = b2.request_started(false);
        assert_eq!(admission.admit(b).await.err(), Some(Refused::Full));
        // Every slot taken and busy: refused, but a probe slot is there.
        let _busy: Vec<InFlight> = held.iter().map(|c| c.request_started(false)).collect();
        assert_eq!(admission.admit(ip("127.0.0.4")).await.err(), Some(Refused::Full));
        assert!(admission.probe_slot().is_some());
    }

    #[tokio::test]
    async fn unproven_connections_are_evicted_first_and_from_anyone() {
        let admission = Admission::new(2, 2);
        let a = ip("127.0.0.2");
        let idle = admission.admit(a).await.unwrap();
        drop(idle.request_started(false));
        let silent = admission.admit(a).await.unwrap();
        // A newcomer of a client holding nothing: `a`'s unproven connection goes before its idle one.
        let evicted = silent.evicted.clone();
        let admit = tokio::spawn({
            let admission = admission.clone();
            async move { admission.admit(ip("127.0.0.3")).await }
        });
        evicted.notified().await;
        drop(silent);
        assert!(admit.await.unwrap().is_ok());
        assert!(!idle.admission.lock().conns[&idle.id].evicting);
    }
}
