//! Live drift over a WebSocket: the pure logic behind `GET /v1/stream` and the fleet view.
//!
//! A fleet logger streams its odometry one step (or one batch) at a time and gets the error
//! moments back as it drives — the O(1)-per-step recursion of docs/math.md §2 is what makes a stream
//! cheap. Everything here is socket-free, so that it can be tested without a server: a session is
//! plain synchronous state, and the registry only uses tokio's `watch`/`oneshot` channels to
//! signal changes and hand a vehicle over between connections. The connection handling is in
//! `api::stream`.
//!
//! * The JSON messages are in [`crate::wire::stream`], one named struct per message type.
//! * [`session`] — [`StreamSession`]: one vehicle's models, nominal pose, last seq and alert.
//! * [`registry`] — [`SessionRegistry`]: the sessions by vehicle id, resumable within a TTL,
//!   and the change signal the fleet view ([`FleetEvent`](crate::wire::FleetEvent)) follows.
//! * [`shared`] — [`SharedSessions`](shared::SharedSessions): the sessions the replicas share
//!   through PostgreSQL, its table, and the sync task. It imports the registry; the registry
//!   does not import it.
//!
//! ## Sequence numbers
//!
//! Every step and every fix consumes one seq, starting at 1. A message whose seq is at or
//! below the last applied one is a duplicate: acknowledged, not applied. A seq beyond the next
//! one is a gap: refused with `seq_gap` and the expected seq, so that the logger resends. A
//! fix with seq n applies after step n − 1. Together with resuming by `vehicle_id`, this makes
//! delivery loss-free and exactly-once whatever happens to the connections.

pub mod registry;
pub mod session;
pub mod shared;

pub use registry::SessionRegistry;
pub use session::{SessionConfig, StreamSession};
