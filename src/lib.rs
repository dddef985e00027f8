//! # driftcast
//!
//! How wrong has a dead-reckoned position become while GPS is denied? driftcast gives the
//! **exact** mean and covariance of the position error of odometry dead reckoning, in O(1) per
//! step, next to the model of Zhang et al. (Electronics 2022) and the linearized (EKF) model.
//! The mathematics is derived in the repository's `docs/math.md` (motion model, exact moments,
//! the paper's model and its errata, measured input, the linearized model, the Monte Carlo
//! design, densities and systematic errors); the code cites its sections and equations.
//!
//! ## Layout
//!
//! The mathematics lives in the pure core crate, `driftcast-core` (`core/`), re-exported here;
//! this crate is the edges over it. `docs/architecture.md` draws the layers and what each may
//! import (checked by `tests/architecture.rs` and `scripts/check-boundary.sh`).
//!
//! Core (re-exported):
//!
//! * [`model`] — the three models behind one streaming trait; synchronous, allocation-free.
//! * [`formats`] — one parser per trajectory format into one [`formats::Trajectory`].
//! * [`predict`] — running the models over a trajectory; the noise and options vocabulary.
//! * [`sim`] — the Monte Carlo engine (docs/math.md §6): seeded, parallel, deterministic, resumable.
//! * [`compare`] — a model's prediction against Monte Carlo: z-scores, variance ratios, verdict.
//! * [`honesty`] — outage windows, NEES and coverage, noise calibration (docs/math.md §7).
//! * [`validate`] — the paper's experiment on KITTI drives (`driftcast validate`).
//!
//! Edges:
//!
//! * [`wire`] — everything a client sends or receives, parsed once, then converted into the
//!   validated domain type beside which its conversion lives.
//! * [`api`] — the HTTP edge: shared state, one error type, a router per resource.
//! * [`server`] — `run(listener, config, shutdown)`: serve until the shutdown future completes.
//! * [`jobs`] — the job queue, workers and SQLite store behind `/v1/jobs`.
//! * [`stream`] — live drift over a WebSocket: sessions, sequence numbers, the fleet view.
//! * [`config`] — the service configuration (flags with environment variables).
//! * [`cli`] — the command line (`serve`, `predict`, `replay`, `calibrate`, `openapi`, …).
//! * [`telemetry`] — the Prometheus recorder and the helpers that feed it.

// The pure core, re-exported so that `driftcast::model` and `crate::model` name the same thing.
pub use driftcast_core::{cancel, compare, excerpt, formats, honesty, model, predict, sim, validate};

pub mod api;
pub mod cli;
pub mod config;
pub mod jobs;
pub mod server;
pub mod stream;
pub mod telemetry;
pub mod wire;
