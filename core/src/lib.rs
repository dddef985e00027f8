//! # driftcast-core
//!
//! The pure core of driftcast: how wrong a dead-reckoned position has become, as the exact mean
//! and covariance of its error, next to the paper's model (Zhang et al., Electronics 2022) and the
//! linearized (EKF) model; the seeded Monte Carlo that checks them; the trajectory formats; and
//! the calibration of the noise against a reference track. The mathematics is derived in the
//! repository's `docs/math.md`, which the code cites by section.
//!
//! Nothing here knows HTTP, async, SQL or the command line: the service (`driftcast`) is a thin
//! edge over this crate, and `docs/architecture.md` lists what each layer may import.
//!
//! ## Layout
//!
//! * [`model`] — the three models behind one streaming trait. Synchronous and allocation-free
//!   per step.
//! * [`formats`] — one parser per trajectory format (JSON, KITTI OXTS, KITTI poses, TUM, EuRoC,
//!   MCAP bags) into one validated [`formats::Trajectory`].
//! * [`predict`] — running the models over a trajectory, and the request vocabulary (noise,
//!   models, reporting) every entry point shares.
//! * [`sim`] — the Monte Carlo engine (docs/math.md §6): seeded, parallel, deterministic, resumable.
//! * [`compare`] — a model's prediction against Monte Carlo: z-scores, variance ratios, verdict.
//! * [`honesty`] — GPS-outage windows, NEES and coverage, and noise calibration (docs/math.md §7).
//! * [`validate`] — the paper's experiment on KITTI drives: simulate, predict, compare.
//! * [`cancel`] — the token long work looks at to stop when nobody waits for it any more.
//!
//! ## Features
//!
//! * `openapi` — derives `utoipa::ToSchema` on the types the service puts on the wire.
//!
//! ## Example
//!
//! ```
//! use driftcast_core::formats::Trajectory;
//! use driftcast_core::model::ModelKind;
//! use driftcast_core::predict::{predict, PredictionOptions};
//!
//! // A kilometre of straight 1 m steps with the paper's noise (docs/math.md §1).
//! let trajectory = Trajectory { v: vec![1.0; 1000], theta: vec![0.0; 1000], beta: vec![0.0; 1000], ..Default::default() };
//! let prediction = predict(&trajectory, &PredictionOptions::default());
//! let exact = &prediction.models[&ModelKind::Exact];
//! assert_eq!(prediction.step.last(), Some(&1000));
//! // Heading noise grows the error across the track (~n³) far faster than along it (~n).
//! assert!(exact.var_y.last().unwrap() > exact.var_x.last().unwrap());
//! ```

pub mod cancel;
pub mod compare;
pub mod excerpt;
pub mod formats;
pub mod honesty;
pub(crate) mod math;
pub mod model;
pub mod predict;
pub mod sim;
pub mod validate;

pub use cancel::{CancelToken, Cancelled};
