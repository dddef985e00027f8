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
//! * [`model`] — the three models behind one streaming trait. Pure, synchronous,
//!   allocation-free per step; knows nothing of HTTP.
//! * [`formats`] — one parser per trajectory format (JSON, KITTI OXTS, KITTI poses, TUM, EuRoC).
//! * [`predict`] — running the models over a trajectory; the request vocabulary shared by
//!   the API, the stream and the CLI.
//! * [`sim`] — the Monte Carlo engine (docs/math.md §6): seeded, parallel, deterministic, resumable.
//! * [`compare`] — a model's prediction against Monte Carlo: z-scores, variance ratios, verdict.
//! * [`jobs`] — the job queue, workers and SQLite store behind `/v1/jobs`.
//! * [`validate`] — the paper's experiment on KITTI drives (`driftcast validate`).
//! * [`api`] — the HTTP edge: shared state, one error type, a router per resource.
//! * [`server`] — `run(listener, config, shutdown)`: serve until the shutdown future completes.
//! * [`stream`] — live drift over a WebSocket: sessions, sequence numbers, the fleet view.
//! * [`config`] — the service configuration (flags with environment variables).
//! * [`cli`] — the command line (`serve`, `predict`, `openapi`, `healthcheck`).
//! * [`telemetry`] — Prometheus metrics (`/metrics`) and the helpers that feed them.

pub mod api;
pub mod cli;
pub mod compare;
pub mod config;
pub mod formats;
pub mod honesty;
pub mod jobs;
pub(crate) mod math;
pub mod model;
pub mod predict;
pub mod replay;
pub mod server;
pub mod sim;
pub mod stream;
pub mod telemetry;
pub mod validate;
