//! One vehicle's live state: the models, the nominal pose, the last applied seq, the alert.
//!
//! Pure logic, no I/O and no clock: the connection hands it validated messages and sends what
//! it pushes into `out`. Keeping it free of sockets is what lets a reconnecting logger pick the
//! state up unchanged (it lives in the [`super::SessionRegistry`], not in the connection) and
//! what makes the resume test's bitwise equality possible: a step is applied exactly once, in
//! seq order, whatever happens to the connections.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::formats::json::{validate as validate_columns, FieldError};
use crate::formats::{StepSigmas, Trajectory};
use crate::honesty::{CoverageSummary, FixCoverage};
use crate::model::{
    DeadReckoner, InputKind, Level, LocalizationThresholds, ModelConfig, ModelKind, MomentModel, Moments, Origin,
    Propagator, Step, StepNoise,
};
use crate::predict::{check_sd, localization_check, NoiseSpec, PredictionOptions, RequestedOptions};
use crate::wire::stream::{
    AckMessage, AlertMessage, AlertSpec, DistanceAlertMessage, ErrorMessage, FixAckMessage, FixMessage, FixModelScore,
    LocalizationAlertMessage, MiscalibratedMessage, ModelMoments, MomentsMessage, NominalPose, ServerMessage,
    StartMessage, StepMessage, StepsMessage,
};

/// Longest accepted `vehicle_id`, in characters.
pub const MAX_VEHICLE_ID_CHARS: usize = 128;
/// Longest accepted alert forecast horizon, in steps.
pub const MAX_FORECAST_HORIZON: u64 = 100_000;
/// Largest accepted magnitude of a fix's coordinates (m): a million km, past any local or
/// Earth-centred frame, and small enough that the difference of a dead-reckoned position and a
/// fix (the error a fix scores) is always a finite f64.
pub const MAX_FIX_COORDINATE_M: f64 = 1e9;
/// Largest accepted entry of a fix's position covariance (m²): an sd of 1,000 km, which says
/// nothing of a position any more; larger values only serve to overflow what is derived from
/// them (a covariance of 1e308 made the ellipse infinite, `null` on the wire; issue 28).
pub const MAX_FIX_VARIANCE_M2: f64 = 1e12;
/// Longest accepted `horizon_s` (a week): past it the exact model's quadrature bound is void
/// for any yaw-rate bias sd worth modelling (docs/math.md §7.4).
pub const MAX_HORIZON_S: f64 = 7.0 * 24.0 * 3600.0;

/// A session's configuration: the validated fields of its `start` message. Only
/// `TryFrom<&StartMessage>` builds one, so a session never runs on an unchecked option.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    noise: NoiseSpec,
    models: Vec<ModelKind>,
    input: InputKind,
    initial_heading: f64,
    initial_heading_sd: f64,
    report_every: u64,
    confidence: f64,
    alert: Option<RadiusAlert>,
    /// The distance since the last fix past which a `distance_alert` is sent.
    max_distance_m: Option<f64>,
    /// Scale and thresholds of the localization sizes.
    localization: LocalizationThresholds,
    /// Whether level changes of the localization sizes are sent as alerts.
    localization_alert: bool,
    /// Duration of steps that carry no time of their own (1 / `rate_hz`).
    rate_hz: Option<f64>,
    /// Longest expected time between fixes (s); 0: one hour (docs/math.md §7.4).
    horizon_s: f64,
}

impl TryFrom<&StartMessage> for SessionConfig {
    type Error = FieldError;

    /// Validate a `start` message with the vocabulary of `POST /v1/predictions`; pointers are
    /// relative to the message.
    fn try_from(start: &StartMessage) -> Result<Self, FieldError> {
        validate_vehicle_id(&start.vehicle_id)?;
        let options = PredictionOptions::try_from(RequestedOptions {
            noise: start.noise,
            models: start.models.clone(),
            input: start.input,
            initial_heading: start.initial_heading,
            initial_heading_sd: start.initial_heading_sd,
            every: start.report_every,
            confidence: start.confidence,
            localization: start.localization.unwrap_or_default(),
            read: Default::default(),
        })
        .map_err(|mut e| {
            // The prediction request calls it `every`; the stream says what it reports.
            if e.pointer == "/every" {
                e.pointer = "/report_every".to_owned();
            }
            e
        })?;
        let (alert, max_distance_m) = match &start.alert {
            Some(spec) => validate_alert(spec).map_err(|e| e.under("/alert"))?,
            None => (None, None),
        };
        if let Some(rate) = start.rate_hz {
            crate::formats::times_from_rate(rate, 0).map_err(|m| FieldError::new("/rate_hz", m))?;
        }
        let horizon_s = match start.horizon_s {
            None => 0.0,
            Some(h) if h > 0.0 && h <= MAX_HORIZON_S => h,
            Some(_) => {
                return Err(FieldError::new(
                    "/horizon_s",
                    format!("must be above 0 and at most {MAX_HORIZON_S} s (a week)"),
                ))
            }
        };
        Ok(Self {
            noise: *options.noise(),
            models: options.models().to_vec(),
            input: options.input(),
            initial_heading: options.initial_heading().unwrap_or(0.0),
            initial_heading_sd: options.initial_heading_sd(),
            report_every: options.every() as u64,
            confidence: options.confidence(),
            alert,
            max_distance_m,
            localization: *options.localization(),
            localization_alert: start.localization.is_some(),
            rate_hz: start.rate_hz,
            horizon_s,
        })
    }
}

impl SessionConfig {
    /// The radius alert the session checks, if its start asked for one.
    pub fn alert(&self) -> Option<&RadiusAlert> {
        self.alert.as_ref()
    }

    /// The distance since the last fix past which the session alerts, if its start set one.
    pub fn max_distance_m(&self) -> Option<f64> {
        self.max_distance_m
    }

    /// Confidence of the error ellipses, in (0, 1).
    pub fn confidence(&self) -> f64 {
        self.confidence
    }

    /// Scale and thresholds of the localization sizes.
    pub fn localization(&self) -> &LocalizationThresholds {
        &self.localization
    }

    fn model_config(&self) -> ModelConfig {
        ModelConfig {
            distribution: self.noise.distribution,
            input: self.input,
            origin: Origin {
                heading: self.initial_heading,
                heading_sd: self.initial_heading_sd,
                position_cov: [[0.0; 2]; 2],
            },
            systematic: crate::model::Systematic { horizon_s: self.horizon_s, ..self.noise.systematic() },
        }
    }

    /// The resolved noise (validated at start; the time check is per step, see [`Self::step_dt`]).
    fn noise_model(&self) -> crate::model::NoiseModel {
        self.noise.resolve(true).unwrap_or_else(|_| crate::model::NoiseModel::white(self.noise.step_noise()))
    }

    /// A step's duration: its own, else the session's 1/`rate_hz`, else 0 — which is an error
    /// (naming the noise term) only when the session's noise needs time.
    fn step_dt(&self, own: Option<f64>, pointer: &str) -> Result<f64, FieldError> {
        if let Some(dt) = own {
            if !(dt.is_finite() && dt > 0.0) {
                return Err(FieldError::new(pointer, "a step's duration must be a finite, positive number"));
            }
            return Ok(dt);
        }
        if let Some(rate) = self.rate_hz {
            return Ok(1.0 / rate);
        }
        self.noise.resolve(false).map_err(|e| {
            FieldError::new(pointer, format!("{} (noise{}; or set rate_hz in start)", e.message, e.pointer))
        })?;
        Ok(0.0)
    }

    /// The model that alerts and the fleet view follow: exact if running, else the first.
    /// A text that equals another's exactly when the configurations are equal: the shared
    /// store compares it when a vehicle resumes on another replica. Debug prints every f64 in
    /// its shortest exact form, so equal text means equal numbers (−0 and 0 aside, which no
    /// validated field tells apart).
    pub fn fingerprint(&self) -> String {
        format!("{self:?}")
    }

    pub fn lead_model(&self) -> usize {
        self.models.iter().position(|&m| m == ModelKind::Exact).unwrap_or(0)
    }
}

/// 1–128 characters, none of them a control character.
pub fn validate_vehicle_id(id: &str) -> Result<(), FieldError> {
    let pointer = "/vehicle_id";
    if id.is_empty() {
        return Err(FieldError::new(pointer, "must not be empty"));
    }
    let chars = id.chars().count();
    if chars > MAX_VEHICLE_ID_CHARS {
        return Err(FieldError::new(
            pointer,
            format!("{chars} characters is over the limit of {MAX_VEHICLE_ID_CHARS}"),
        ));
    }
    if id.chars().any(char::is_control) {
        return Err(FieldError::new(pointer, "must not contain control characters"));
    }
    Ok(())
}

/// The alert on the lead model's error ellipse: its semi-major axis at `confidence` against
/// `radius_m`, with a crossing forecast up to `forecast_horizon` steps ahead.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadiusAlert {
    pub radius_m: f64,
    pub confidence: f64,
    pub forecast_horizon: u64,
}

/// The start's `alert` as the radius alert and the distance limit it asks for (at least one).
fn validate_alert(alert: &AlertSpec) -> Result<(Option<RadiusAlert>, Option<f64>), FieldError> {
    let positive = |pointer: &str, value: Option<f64>| match value {
        Some(v) if !(v.is_finite() && v > 0.0) => Err(FieldError::new(pointer, "must be a finite number above 0")),
        _ => Ok(value),
    };
    let radius_m = positive("/radius_m", alert.radius_m)?;
    let max_distance_m = positive("/max_distance_m", alert.max_distance_m)?;
    if radius_m.is_none() && max_distance_m.is_none() {
        return Err(FieldError::new("/radius_m", "an alert needs radius_m, max_distance_m or both"));
    }
    if !(alert.confidence > 0.0 && alert.confidence < 1.0) {
        return Err(FieldError::new("/confidence", "must be strictly between 0 and 1"));
    }
    if alert.forecast_horizon > MAX_FORECAST_HORIZON {
        return Err(FieldError::new("/forecast_horizon", format!("must be at most {MAX_FORECAST_HORIZON}")));
    }
    let radius = radius_m.map(|radius_m| RadiusAlert {
        radius_m,
        confidence: alert.confidence,
        forecast_horizon: alert.forecast_horizon,
    });
    Ok((radius, max_distance_m))
}

fn check_finite(pointer: &str, value: f64) -> Result<(), FieldError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(FieldError::new(pointer, "must be a finite number"))
    }
}

/// Where a message's seq falls relative to the last applied one.
enum Admission {
    /// Already applied (all of it): acknowledge, change nothing.
    Duplicate,
    /// Applies, after skipping this many already-applied leading steps.
    Apply { skip: usize },
}

/// Model steps of alert forecast one message (`step`, `steps` or `fix`) may spend. A forecast
/// that needs more (a radius far away, up to `forecast_horizon` = 100 000 steps) is carried on
/// by the next messages, and meanwhile the last complete one is reported with the seq it is for
/// (`forecast_seq`): a session with an alert then costs at most about twice one without
/// (docs/deploy.md, "Forecast cost"), however hostile its steps.
pub const FORECAST_STEPS_PER_MESSAGE: u64 = 1_000;
/// Of that budget, the model steps a message spends looking for a crossing near its own seq
/// while an older search is being completed: a near crossing, the forecast that matters, is
/// then always answered for the latest seq.
pub const FORECAST_NEAR_STEPS: u64 = FORECAST_STEPS_PER_MESSAGE / 4;

/// The alert's state: whether the ellipse is past the radius, and the forecast.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct AlertState {
    exceeded: bool,
    /// The last complete forecast, and the seq it is for.
    published: Option<PublishedForecast>,
    /// The forecast being computed (resumed by the next message when its budget ran out), or
    /// the last one, kept to be extended while the real steps repeat its step.
    search: Option<ForecastSearch>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct PublishedForecast {
    crossing: Option<u64>,
    /// The seq whose state and step the forecast starts from.
    seq: u64,
}

/// A forecast in progress: the lead model pushed with `step`, from its state after the seq the
/// search started at, up to seq `at`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ForecastSearch {
    model: Propagator,
    step: Step,
    noise: StepNoise,
    /// The latest seq whose real lead model is the search's (the steps up to it repeated
    /// `step`): the seq the search answers for.
    valid_for: u64,
    at: u64,
    /// The first seq after the start, up to `at`, whose ellipse is past the radius.
    crossing: Option<u64>,
    /// Whether every real step since the start was `step` with `noise`: then the real lead
    /// model after the last seq is bit for bit the search's, so the search answers for the last
    /// seq too, and keeps answering, one model step per message, while the steps repeat.
    repeating: bool,
}

/// What a client is told of the crossing forecast.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Forecast {
    /// The seq at which the alert ellipse crosses the radius if the step of seq `seq` repeats
    /// from there; `None` when it does not within the horizon (or is already past it).
    pub step: Option<u64>,
    /// The seq the forecast is for: the last applied one when fresh, an earlier one while a
    /// newer forecast is still being computed; `None` before the first complete forecast
    /// (after the start or a fix).
    pub seq: Option<u64>,
}

/// The live state of one vehicle's stream.
#[derive(Debug, Clone)]
pub struct StreamSession {
    id: String,
    vehicle_id: String,
    config: SessionConfig,
    /// The configuration's resolved noise, once (resolving validates, which allocates).
    noise_model: crate::model::NoiseModel,
    propagators: Vec<Propagator>,
    nominal: DeadReckoner,
    last_seq: u64,
    /// The last applied step and its noise: what the forecast assumes continues.
    last_step: Option<(Step, StepNoise)>,
    alert: AlertState,
    /// Inside a `steps` batch: reports and alerts leave the forecast out (it costs up to the
    /// horizon in model steps); the batch's last moments carry it, so one message costs at
    /// most one forecast however many reports it makes.
    in_batch: bool,
    /// Forecast model steps the message being applied may still spend (set by each message).
    forecast_budget: u64,
    /// Forecast model steps spent since the session was created here (not checkpointed).
    forecast_steps: u64,
    /// The lead model's last localization levels (long radius, lateral).
    localization_levels: (Level, Level),
    /// Live honesty (docs/math.md §8): each model's coverage of the fixes, aligned with
    /// `propagators`.
    coverage: Vec<FixCoverage>,
    /// Whether a fix has placed the nominal pose in the fixes' frame: before the first, the
    /// nominal starts at an arbitrary (0, 0), so a fix measures nothing.
    anchored: bool,
    /// Steps applied since the last origin (start or fix): a fix right after another has
    /// nothing dead-reckoned to score.
    steps_since_origin: u64,
    /// The lead model's last announced miscalibration.
    miscalibrated: bool,
    /// Distance driven since the last fix (or the start), and whether a `distance_alert` said
    /// it passed the limit.
    distance: DistanceSinceFix,
    /// Set by the owner of the clock (the connection), read by the fleet view.
    pub updated_unix_ms: u64,
    /// Fleet-wide change counter at this session's last change (see the registry).
    pub version: u64,
    /// The state before the message being applied, to restore when it overflows; reused, so
    /// that a step allocates nothing for it.
    undo: SessionState,
}

/// Everything of a session that its steps and fixes change: what a checkpoint holds in the
/// shared session store (`src/stream/shared.rs`), so that another replica resumes the vehicle
/// with the same bits. The configuration is not in it: the resuming `start` message carries it
/// and must match the stored fingerprint ([`SessionConfig::fingerprint`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SessionState {
    propagators: Vec<Propagator>,
    nominal: DeadReckoner,
    last_seq: u64,
    last_step: Option<(Step, StepNoise)>,
    alert: AlertState,
    localization_levels: (Level, Level),
    coverage: Vec<FixCoverage>,
    anchored: bool,
    steps_since_origin: u64,
    miscalibrated: bool,
    /// Absent from checkpoints written before the distance alert: zero, as after a fix.
    #[serde(default)]
    distance: DistanceSinceFix,
}

/// The distance driven on dead reckoning alone since the last fix (or the start).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
struct DistanceSinceFix {
    /// Sum of the steps' |v| (m).
    metres: f64,
    /// Whether it passed the session's `max_distance_m` (and was alerted).
    exceeded: bool,
}

impl SessionState {
    /// A placeholder, filled by [`StreamSession::save_state`].
    fn empty() -> Self {
        Self {
            propagators: Vec::new(),
            nominal: DeadReckoner::new(0.0, 0.0, 0.0),
            last_seq: 0,
            last_step: None,
            alert: AlertState::default(),
            localization_levels: (Level::Ok, Level::Ok),
            coverage: Vec::new(),
            anchored: false,
            steps_since_origin: 0,
            miscalibrated: false,
            distance: DistanceSinceFix::default(),
        }
    }
}

/// A checkpoint that does not fit the session it is restored into.
#[derive(Debug, thiserror::Error)]
#[error("the stored session state cannot be restored: {0}")]
pub struct RestoreError(String);

impl StreamSession {
    pub fn new(id: String, vehicle_id: String, config: SessionConfig) -> Self {
        let model_config = config.model_config();
        let propagators = config.models.iter().map(|&kind| Propagator::new(kind, &model_config)).collect();
        let nominal = DeadReckoner::new(0.0, 0.0, config.initial_heading);
        let coverage = vec![FixCoverage::new(config.confidence); config.models.len()];
        Self {
            id,
            vehicle_id,
            noise_model: config.noise_model(),
            config,
            propagators,
            nominal,
            last_seq: 0,
            last_step: None,
            alert: AlertState::default(),
            in_batch: false,
            forecast_budget: 0,
            forecast_steps: 0,
            localization_levels: (Level::Ok, Level::Ok),
            coverage,
            anchored: false,
            steps_since_origin: 0,
            miscalibrated: false,
            distance: DistanceSinceFix::default(),
            updated_unix_ms: 0,
            version: 0,
            undo: SessionState::empty(),
        }
    }

    /// Copy the state that steps and fixes change into `into`, reusing its allocations.
    fn save_state(&self, into: &mut SessionState) {
        into.propagators.clone_from(&self.propagators);
        into.nominal = self.nominal;
        into.last_seq = self.last_seq;
        into.last_step = self.last_step;
        into.alert.clone_from(&self.alert);
        into.localization_levels = self.localization_levels;
        into.coverage.clone_from(&self.coverage);
        into.anchored = self.anchored;
        into.steps_since_origin = self.steps_since_origin;
        into.miscalibrated = self.miscalibrated;
        into.distance = self.distance;
    }

    /// The inverse of [`save_state`](Self::save_state).
    fn set_state(&mut self, from: &SessionState) {
        self.propagators.clone_from(&from.propagators);
        self.nominal = from.nominal;
        self.last_seq = from.last_seq;
        self.last_step = from.last_step;
        self.alert.clone_from(&from.alert);
        self.localization_levels = from.localization_levels;
        self.coverage.clone_from(&from.coverage);
        self.anchored = from.anchored;
        self.steps_since_origin = from.steps_since_origin;
        self.miscalibrated = from.miscalibrated;
        self.distance = from.distance;
    }

    /// Remember the state before a message applies, for [`rollback`](Self::rollback).
    fn save_undo(&mut self) {
        let mut undo = std::mem::replace(&mut self.undo, SessionState::empty());
        self.save_state(&mut undo);
        self.undo = undo;
    }

    /// Back to the state before the message (it overflowed).
    fn rollback(&mut self) {
        let undo = std::mem::replace(&mut self.undo, SessionState::empty());
        self.set_state(&undo);
        self.undo = undo;
    }

    /// The session's state as CBOR (RFC 8949; exact for every f64, non-finite ones included).
    pub fn checkpoint(&self) -> Vec<u8> {
        let mut state = SessionState::empty();
        self.save_state(&mut state);
        let mut out = Vec::with_capacity(1024);
        // Writing plain numbers into a Vec cannot fail.
        ciborium::into_writer(&state, &mut out).expect("a session state serializes");
        out
    }

    /// A session resumed from [`checkpoint`](Self::checkpoint) bytes, with `config` (which the
    /// caller has matched against the checkpoint's fingerprint).
    pub fn restore(id: String, vehicle_id: String, config: SessionConfig, bytes: &[u8]) -> Result<Self, RestoreError> {
        let state: SessionState = ciborium::from_reader(bytes).map_err(|e| RestoreError(e.to_string()))?;
        if state.propagators.len() != config.models.len()
            || state.coverage.len() != config.models.len()
            || state.propagators.iter().zip(&config.models).any(|(p, &kind)| p.kind() != kind)
        {
            return Err(RestoreError("its models differ from the configuration's".into()));
        }
        let mut session = Self::new(id, vehicle_id, config);
        session.set_state(&state);
        Ok(session)
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    pub fn vehicle_id(&self) -> &str {
        &self.vehicle_id
    }

    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// The lead model's coverage of the fixes so far (docs/math.md §8).
    pub fn lead_coverage(&self) -> CoverageSummary {
        self.coverage[self.config.lead_model()].summary()
    }

    /// Whether an alert of the session is raised (the radius, the distance since the last fix);
    /// `None` when its start asked for none.
    pub fn alert_exceeded(&self) -> Option<bool> {
        let radius = self.config.alert.map(|_| self.alert.exceeded);
        let distance = self.config.max_distance_m.map(|_| self.distance.exceeded);
        match (radius, distance) {
            (None, None) => None,
            (r, d) => Some(r.unwrap_or(false) || d.unwrap_or(false)),
        }
    }

    /// The lead model's kind and moments (see [`SessionConfig::lead_model`]).
    pub fn lead_moments(&self) -> (ModelKind, Moments) {
        let p = &self.propagators[self.config.lead_model()];
        (p.kind(), p.moments())
    }

    pub fn nominal(&self) -> NominalPose {
        NominalPose { x: self.nominal.x, y: self.nominal.y, heading: self.nominal.heading }
    }

    fn admit(&self, first_seq: u64, len: usize) -> Result<Admission, ErrorMessage> {
        let expected = self.last_seq + 1;
        if first_seq == 0 {
            return Err(ErrorMessage::new("invalid_field", "/seq", "seq numbers start at 1"));
        }
        if first_seq > expected {
            let mut e = ErrorMessage::new(
                "seq_gap",
                "/seq",
                format!("seq {first_seq} leaves a gap: the last applied is {}; resend from {expected}", self.last_seq),
            );
            e.expected = Some(expected);
            return Err(e);
        }
        let already = (expected - first_seq) as usize;
        if already >= len {
            Ok(Admission::Duplicate)
        } else {
            Ok(Admission::Apply { skip: already })
        }
    }

    fn duplicate(&self, out: &mut Vec<ServerMessage>) {
        out.push(ServerMessage::Ack(AckMessage { seq: self.last_seq, duplicate: true }));
    }

    /// One step. A reply is pushed when its seq is a multiple of `report_every`.
    pub fn step(&mut self, m: &StepMessage, out: &mut Vec<ServerMessage>) -> Result<(), ErrorMessage> {
        let invalid = |e: FieldError| ErrorMessage::new("invalid_field", e.pointer, e.message);
        check_finite("/v", m.v).map_err(invalid)?;
        check_finite("/theta", m.theta).map_err(invalid)?;
        check_finite("/beta", m.beta).map_err(invalid)?;
        let default = self.config.noise.step_noise();
        let mut noise = default;
        for (name, value, slot) in [
            ("/sigma_v", m.sigma_v, &mut noise.sigma_v),
            ("/sigma_theta", m.sigma_theta, &mut noise.sigma_theta),
            ("/sigma_beta", m.sigma_beta, &mut noise.sigma_beta),
        ] {
            if let Some(value) = value {
                check_sd(name, value).map_err(invalid)?;
                *slot = value;
            }
        }
        let seq_field = match self.admit(m.seq, 1)? {
            Admission::Duplicate => {
                self.duplicate(out);
                return Ok(());
            }
            Admission::Apply { .. } => m.seq,
        };
        let dt = self.config.step_dt(m.dt, "/dt").map_err(invalid)?;
        let (step, noise) = self.noise_model.step(&Step { v: m.v, theta: m.theta, beta: m.beta, dt }, &noise);
        let replies = out.len();
        self.new_message();
        self.save_undo();
        self.advance(&step, &noise, out);
        if self.overflowed() {
            self.rollback();
            out.truncate(replies);
            return Err(overflow("/v", m.seq));
        }
        debug_assert_eq!(self.last_seq, seq_field);
        Ok(())
    }

    /// A batch; validated whole before any of it applies. The duplicate prefix is skipped and
    /// the moments are always sent after the last step.
    pub fn steps(
        &mut self,
        m: StepsMessage,
        max_batch: usize,
        out: &mut Vec<ServerMessage>,
    ) -> Result<(), ErrorMessage> {
        let n = m.v.len();
        let batch = Trajectory {
            beta: m.beta.unwrap_or_else(|| vec![0.0; n]),
            v: m.v,
            theta: m.theta,
            sigmas: StepSigmas { sigma_v: m.sigma_v, sigma_theta: m.sigma_theta, sigma_beta: m.sigma_beta },
            ..Default::default()
        };
        validate_columns(&batch, max_batch).map_err(|e| ErrorMessage::new("invalid_field", e.pointer, e.message))?;
        let invalid = |e: FieldError| ErrorMessage::new("invalid_field", e.pointer, e.message);
        let (has_t, given_dt) = (m.t.is_some(), m.dt.clone());
        let time = crate::formats::json::TimeInput { t: m.t, dt: m.dt, rate_hz: None };
        let mut batch = batch;
        batch.t = match time.resolve(n).map_err(invalid)? {
            Some(t) => Some(t),
            None => {
                let dt = self.config.step_dt(None, "/dt").map_err(invalid)?;
                (dt > 0.0).then(|| (0..=n).map(|i| i as f64 * dt).collect())
            }
        };
        let skip = match self.admit(m.first_seq, n).map_err(|mut e| {
            e.field = "/first_seq".to_owned();
            e
        })? {
            Admission::Duplicate => {
                self.duplicate(out);
                return Ok(());
            }
            Admission::Apply { skip } => skip,
        };
        let noise_model = self.noise_model;
        let mut reported = false;
        let replies = out.len();
        self.new_message();
        self.save_undo();
        self.in_batch = true;
        // A step's duration as a single `step` message would have it: times rebuilt from
        // durations (or from the rate) and differenced again are off in the last bits, and by
        // an amount that depends on where the batch was cut, so a logger's batching (or a
        // resume after a failover) would change the moments.
        let session_dt = self.config.step_dt(None, "/dt").unwrap_or(0.0);
        let exact_dt = |i: usize| match (has_t, &given_dt) {
            (false, Some(dt)) => Some(dt[i]),
            (false, None) => Some(session_dt),
            (true, _) => None,
        };
        for i in skip..n {
            let mut raw = batch.step(i);
            if let Some(dt) = exact_dt(i) {
                raw.dt = dt;
            }
            let (step, noise) = noise_model.step(&raw, &batch.noise(i, &noise_model.base));
            reported = self.advance(&step, &noise, out);
            if self.overflowed() {
                let seq = self.last_seq;
                self.rollback();
                self.in_batch = false;
                out.truncate(replies);
                return Err(overflow(&format!("/v/{i}"), seq));
            }
        }
        self.in_batch = false;
        if !reported {
            out.push(self.moments_message());
        } else if self.config.alert.is_some() {
            // The last report of the batch is this seq's moments: give it the forecast.
            let forecast = self.forecast();
            if let Some(ServerMessage::Moments(m)) = out.last_mut() {
                m.forecast_step = Some(forecast.step);
                m.forecast_seq = Some(forecast.seq);
            }
        }
        Ok(())
    }

    /// A position fix consuming `seq`: restart every model's error from the fix (spec: the
    /// `reset` of [`MomentModel`]) and move the nominal pose to it. Always replies.
    pub fn fix(&mut self, m: &FixMessage, out: &mut Vec<ServerMessage>) -> Result<(), ErrorMessage> {
        let invalid = |e: FieldError| ErrorMessage::new("invalid_field", e.pointer, e.message);
        for (name, value) in [("/x", m.x), ("/y", m.y), ("/heading", m.heading)] {
            check_finite(name, value).map_err(invalid)?;
        }
        for (name, value) in [("/x", m.x), ("/y", m.y)] {
            if value.abs() > MAX_FIX_COORDINATE_M {
                return Err(invalid(FieldError::new(
                    name,
                    format!("a fix's coordinates must be within ±{MAX_FIX_COORDINATE_M:e} m"),
                )));
            }
        }
        check_sd("/heading_sd", m.heading_sd).map_err(invalid)?;
        validate_covariance(&m.cov).map_err(|e| invalid(e.under("/cov")))?;
        if let Admission::Duplicate = self.admit(m.seq, 1)? {
            self.duplicate(out);
            return Ok(());
        }
        self.new_message();
        let replies = out.len();
        self.save_undo();
        out.push(self.score_fix(m));
        self.check_miscalibration(m.seq, out);
        let origin = Origin { heading: m.heading, heading_sd: m.heading_sd, position_cov: m.cov };
        for p in &mut self.propagators {
            p.reset(&origin);
        }
        if self.overflowed() {
            // Bounded covariances keep the sizes finite; a huge localization scale may not.
            self.rollback();
            out.truncate(replies);
            return Err(ErrorMessage::new(
                "invalid_field",
                "/cov",
                format!("the sizes reported after the fix at seq {} overflow: the covariance is too large", m.seq),
            ));
        }
        self.nominal = DeadReckoner::new(m.x, m.y, m.heading);
        self.anchored = true;
        self.steps_since_origin = 0;
        self.end_distance_run(m.seq, out);
        self.last_seq = m.seq;
        // The forecasts were of the state the fix replaced.
        self.alert.published = None;
        self.alert.search = None;
        self.check_alert(out);
        if self.config.localization_alert {
            self.check_localization(out);
        }
        out.push(self.moments_message());
        Ok(())
    }

    /// The fix as a measurement of the truth, before it resets anything: the dead-reckoned
    /// error it reveals, scored against each model's moments plus the fix's own covariance
    /// (docs/math.md §8). Unscored before the first fix and right after another.
    fn score_fix(&mut self, m: &FixMessage) -> ServerMessage {
        let scored = self.anchored && self.steps_since_origin > 0;
        let error = scored.then_some([self.nominal.x - m.x, self.nominal.y - m.y]);
        let models = self
            .propagators
            .iter()
            .zip(&mut self.coverage)
            .map(|(p, coverage)| {
                let score = error.map(|e| coverage.record(e, &p.moments(), &m.cov));
                (p.kind(), FixModelScore { score, coverage: coverage.summary() })
            })
            .collect();
        ServerMessage::FixAck(FixAckMessage { seq: m.seq, error, models })
    }

    /// Emit a `miscalibrated` alert when the lead model's coverage leaves its honest band, or
    /// comes back into it.
    fn check_miscalibration(&mut self, seq: u64, out: &mut Vec<ServerMessage>) {
        let lead = self.config.lead_model();
        let coverage = self.coverage[lead].summary();
        if coverage.miscalibrated == self.miscalibrated {
            return;
        }
        self.miscalibrated = coverage.miscalibrated;
        out.push(ServerMessage::Miscalibrated(MiscalibratedMessage {
            seq,
            model: self.propagators[lead].kind(),
            miscalibrated: coverage.miscalibrated,
            coverage,
        }));
    }

    /// Apply one admitted step; returns whether a moments reply was pushed for it.
    #[inline]
    fn advance(&mut self, step: &Step, noise: &StepNoise, out: &mut Vec<ServerMessage>) -> bool {
        self.nominal.push(step);
        for p in &mut self.propagators {
            p.push(step, noise);
        }
        self.last_seq += 1;
        self.steps_since_origin += 1;
        self.last_step = Some((*step, *noise));
        self.distance.metres += step.v.abs();
        if let Some(limit) = self.config.max_distance_m {
            self.check_distance(limit, out);
        }
        if let Some(search) = &mut self.alert.search {
            if search.repeating && (search.step != *step || search.noise != *noise) {
                // Another step: the search still answers for the seq before it, not this one.
                search.repeating = false;
                search.valid_for = self.last_seq - 1;
            }
        }
        if self.config.alert.is_some() {
            self.check_alert(out);
        }
        if self.config.localization_alert {
            self.check_localization(out);
        }
        if self.last_seq.is_multiple_of(self.config.report_every) {
            out.push(self.moments_message());
            true
        } else {
            false
        }
    }

    /// Did the last step overflow a model's moments, what a moments message derives from them
    /// (ellipse, localization sizes) or the nominal pose? JSON has no infinity (serde writes
    /// `null` in a field the schema says is a number), so such a state could not be reported,
    /// nor alerted on.
    fn overflowed(&self) -> bool {
        let n = &self.nominal;
        let finite = |x: &f64| x.is_finite();
        !(n.x.is_finite() && n.y.is_finite() && n.heading.is_finite())
            || self.propagators.iter().any(|p| {
                let m = p.moments();
                if !m.to_array().iter().all(finite) {
                    return true;
                }
                // The ellipse is finite for finite moments; the sizes, times a large scale, may not be.
                let e = m.ellipse(self.config.confidence);
                let size = localization_check(&m, n.heading, &self.config.localization).size;
                ![e.semi_major, e.semi_minor, e.orientation, size.long_radius, size.lateral].iter().all(finite)
            })
    }

    /// The semi-major axis the alert compares with its radius (one function for the alert and
    /// the forecast, so that the forecast predicts exactly what the alert will do).
    fn lead_semi_major(model: &Propagator, alert: &RadiusAlert) -> f64 {
        model.moments().ellipse(alert.confidence).semi_major
    }

    /// Emit an alert when the lead model's ellipse crosses the radius, either way.
    fn check_alert(&mut self, out: &mut Vec<ServerMessage>) {
        let Some(alert) = self.config.alert else {
            return;
        };
        let lead = &self.propagators[self.config.lead_model()];
        let semi_major = Self::lead_semi_major(lead, &alert);
        let model = lead.kind();
        let exceeded = semi_major > alert.radius_m;
        if exceeded == self.alert.exceeded {
            return;
        }
        self.alert.exceeded = exceeded;
        let forecast = if exceeded || self.in_batch { Forecast::default() } else { self.forecast() };
        out.push(ServerMessage::Alert(AlertMessage {
            seq: self.last_seq,
            model,
            radius_m: alert.radius_m,
            confidence: alert.confidence,
            semi_major,
            exceeded,
            forecast_step: forecast.step,
            forecast_seq: forecast.seq,
        }));
    }

    /// Emit a `distance_alert` when the distance since the last fix first passes the limit.
    fn check_distance(&mut self, limit: f64, out: &mut Vec<ServerMessage>) {
        if self.distance.exceeded || self.distance.metres <= limit {
            return;
        }
        self.distance.exceeded = true;
        out.push(ServerMessage::DistanceAlert(DistanceAlertMessage {
            seq: self.last_seq,
            max_distance_m: limit,
            distance_m: self.distance.metres,
            exceeded: true,
        }));
    }

    /// A fix ends the run on dead reckoning: the distance restarts from zero, and an alert
    /// raised during the run is cleared.
    fn end_distance_run(&mut self, seq: u64, out: &mut Vec<ServerMessage>) {
        if let (Some(limit), true) = (self.config.max_distance_m, self.distance.exceeded) {
            out.push(ServerMessage::DistanceAlert(DistanceAlertMessage {
                seq,
                max_distance_m: limit,
                distance_m: self.distance.metres,
                exceeded: false,
            }));
        }
        self.distance = DistanceSinceFix::default();
    }

    /// Emit a `localization_alert` when either level of the lead model changes, either way.
    fn check_localization(&mut self, out: &mut Vec<ServerMessage>) {
        let lead = &self.propagators[self.config.lead_model()];
        let c = localization_check(&lead.moments(), self.nominal.heading, &self.config.localization);
        let levels = (c.long_radius_level, c.lateral_level);
        if levels == self.localization_levels {
            return;
        }
        self.localization_levels = levels;
        out.push(ServerMessage::LocalizationAlert(LocalizationAlertMessage {
            seq: self.last_seq,
            model: lead.kind(),
            scale: self.config.localization.scale,
            long_radius: c.size.long_radius,
            long_radius_level: c.long_radius_level.into(),
            lateral: c.size.lateral,
            lateral_level: c.lateral_level.into(),
        }));
    }

    /// The seq at which the lead ellipse first passes the radius if the last step repeats,
    /// found by pushing that step through a clone of the lead model (it is ~20 numbers) up to
    /// the alert's horizon, with at most the message's forecast budget
    /// ([`FORECAST_STEPS_PER_MESSAGE`]) of model steps. A search the budget does not finish is
    /// carried on by the next messages; meanwhile the last complete forecast is answered, with
    /// the seq it is for. While the real steps repeat the search's step, its answer stays exact
    /// for the latest seq, and keeping it so costs one model step per step.
    pub fn forecast(&mut self) -> Forecast {
        let Some(alert) = self.config.alert else {
            return Forecast::default();
        };
        let last = self.last_seq;
        if self.alert.exceeded {
            return Forecast { step: None, seq: Some(last) };
        }
        let Some((step, noise)) = self.last_step else {
            // Nothing to repeat yet.
            return Forecast { step: None, seq: Some(last) };
        };
        let lead = self.config.lead_model();
        if let Some(crossing) = self.near_crossing(step, noise, &alert) {
            return Forecast { step: Some(crossing), seq: Some(last) };
        }
        loop {
            let search = self.alert.search.get_or_insert_with(|| ForecastSearch {
                model: self.propagators[lead].clone(),
                step,
                noise,
                valid_for: last,
                at: last,
                crossing: None,
                repeating: true,
            });
            if search.repeating {
                search.valid_for = last;
            }
            // It answers for `valid_for`, so it must look `horizon` steps past it.
            let (target, answers_for) = (search.valid_for + alert.forecast_horizon, search.valid_for);
            let done = match search.crossing {
                Some(c) if c > answers_for => Some(Some(c)),
                Some(_) => {
                    // The real steps did cross there, and the ellipse is back inside the radius
                    // (it can shrink on a turn): look again from now.
                    self.alert.search = None;
                    continue;
                }
                None if search.at >= target => Some(None),
                None => None,
            };
            if let Some(crossing) = done {
                self.alert.published = Some(PublishedForecast { crossing, seq: answers_for });
                if search.repeating {
                    break;
                }
                // Out of date as soon as it is done: start the one for now with what is left.
                self.alert.search = None;
                continue;
            }
            if self.forecast_budget == 0 {
                break;
            }
            let n = (target - search.at).min(self.forecast_budget);
            let mut spent = 0;
            while spent < n {
                search.model.push(&search.step, &search.noise);
                search.at += 1;
                spent += 1;
                if Self::lead_semi_major(&search.model, &alert) > alert.radius_m {
                    search.crossing = Some(search.at);
                    break;
                }
            }
            self.forecast_budget -= spent;
            self.forecast_steps += spent;
        }
        match self.alert.published {
            Some(p) => Forecast { step: p.crossing, seq: Some(p.seq) },
            None => Forecast::default(),
        }
    }

    /// While a search for an older seq is under way, look [`FORECAST_NEAR_STEPS`] ahead of the
    /// latest seq: a crossing there is the fresh forecast (the first crossing of all), and the
    /// search that found it replaces the older one.
    fn near_crossing(&mut self, step: Step, noise: StepNoise, alert: &RadiusAlert) -> Option<u64> {
        let search = self.alert.search.as_ref()?;
        let done = search.crossing.is_some() || search.at >= search.valid_for + alert.forecast_horizon;
        if search.repeating || done {
            return None;
        }
        let last = self.last_seq;
        let mut model = self.propagators[self.config.lead_model()].clone();
        let n = FORECAST_NEAR_STEPS.min(alert.forecast_horizon).min(self.forecast_budget);
        let mut k = 0;
        let mut crossing = None;
        while k < n {
            model.push(&step, &noise);
            k += 1;
            if Self::lead_semi_major(&model, alert) > alert.radius_m {
                crossing = Some(last + k);
                break;
            }
        }
        self.forecast_budget -= k;
        self.forecast_steps += k;
        let c = crossing?;
        self.alert.search =
            Some(ForecastSearch { model, step, noise, valid_for: last, at: c, crossing, repeating: true });
        self.alert.published = Some(PublishedForecast { crossing, seq: last });
        Some(c)
    }

    /// Forecast model steps this session has spent since it was created (or restored) here.
    pub fn forecast_steps(&self) -> u64 {
        self.forecast_steps
    }

    /// Give the message being applied its forecast budget.
    fn new_message(&mut self) {
        self.forecast_budget = FORECAST_STEPS_PER_MESSAGE;
    }

    /// The moments of every model after the last applied seq.
    pub fn moments_message(&mut self) -> ServerMessage {
        let confidence = self.config.confidence;
        let (heading, localization) = (self.nominal.heading, &self.config.localization);
        let models: BTreeMap<ModelKind, ModelMoments> = self
            .propagators
            .iter()
            .map(|p| (p.kind(), ModelMoments::new(&p.moments(), confidence, heading, localization)))
            .collect();
        let forecast = if self.in_batch { None } else { self.config.alert.map(|_| self.forecast()) };
        ServerMessage::Moments(MomentsMessage {
            seq: self.last_seq,
            models,
            nominal: self.nominal(),
            forecast_step: forecast.map(|f| f.step),
            forecast_seq: forecast.map(|f| f.seq),
            distance_since_fix_m: self.config.max_distance_m.map(|_| self.distance.metres),
        })
    }
}

/// The refusal of a step whose moments overflow; nothing of its message was applied.
fn overflow(pointer: &str, seq: u64) -> ErrorMessage {
    ErrorMessage::new(
        "invalid_field",
        pointer,
        format!("the moments overflow at seq {seq} ({pointer} is too large): the steps or noise are too large"),
    )
}

/// A position covariance must be finite, symmetric and positive semi-definite.
fn validate_covariance(cov: &[[f64; 2]; 2]) -> Result<(), FieldError> {
    for (i, row) in cov.iter().enumerate() {
        for (j, value) in row.iter().enumerate() {
            let pointer = format!("/{i}/{j}");
            check_finite(&pointer, *value)?;
            if value.abs() > MAX_FIX_VARIANCE_M2 {
                return Err(FieldError::new(
                    pointer,
                    format!("must be at most {MAX_FIX_VARIANCE_M2:e} m² in magnitude (an sd of 1,000 km)"),
                ));
            }
        }
    }
    if cov[0][1] != cov[1][0] {
        return Err(FieldError::new("/1/0", "the covariance must be symmetric"));
    }
    if cov[0][0] < 0.0 || cov[1][1] < 0.0 || cov[0][0] * cov[1][1] < cov[0][1] * cov[0][1] {
        return Err(FieldError::new("", "the covariance must be positive semi-definite"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn session(extra: serde_json::Value) -> StreamSession {
        let mut start = json!({"type": "start", "vehicle_id": "v1"});
        start.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
        let start: StartMessage = serde_json::from_value(start).unwrap();
        StreamSession::new("s".into(), "v1".into(), SessionConfig::try_from(&start).unwrap())
    }

    fn step(seq: u64, v: f64, theta: f64) -> StepMessage {
        serde_json::from_value(json!({"seq": seq, "v": v, "theta": theta})).unwrap()
    }

    #[test]
    fn duplicates_are_acknowledged_and_gaps_refused() {
        let mut s = session(json!({}));
        let mut out = Vec::new();
        s.step(&step(1, 1.0, 0.0), &mut out).unwrap();
        s.step(&step(1, 1.0, 0.0), &mut out).unwrap();
        assert!(matches!(out[1], ServerMessage::Ack(AckMessage { seq: 1, duplicate: true })));
        let e = s.step(&step(3, 1.0, 0.0), &mut out).unwrap_err();
        assert_eq!((e.code.as_str(), e.expected), ("seq_gap", Some(2)));
        assert_eq!(s.last_seq(), 1);
    }

    #[test]
    fn forecast_is_where_the_repeated_step_crosses() {
        let mut s = session(json!({"alert": {"radius_m": 0.5}, "noise": {"sigma_theta": 0.002}}));
        let mut out = Vec::new();
        s.step(&step(1, 1.0, 0.01), &mut out).unwrap();
        let forecast = s.forecast().step.expect("crosses within the horizon");
        // Feed the same step until the forecast seq: the alert fires exactly there.
        let mut fired = None;
        for seq in 2..=forecast + 5 {
            out.clear();
            s.step(&step(seq, 1.0, 0.01), &mut out).unwrap();
            if out.iter().any(|m| matches!(m, ServerMessage::Alert(a) if a.exceeded)) {
                fired.get_or_insert(seq);
            }
        }
        assert_eq!(fired, Some(forecast));
    }

    /// The forecast computed from scratch, without a budget: the lead model after the last
    /// seq, pushed with the last step up to the horizon (what the cached one must equal).
    fn fresh_forecast(s: &StreamSession) -> Option<u64> {
        let alert = s.config.alert.unwrap();
        let (step, noise) = s.last_step?;
        if s.alert.exceeded {
            return None;
        }
        let mut model = s.propagators[s.config.lead_model()].clone();
        (1..=alert.forecast_horizon)
            .find(|_| {
                model.push(&step, &noise);
                StreamSession::lead_semi_major(&model, &alert) > alert.radius_m
            })
            .map(|k| s.last_seq + k)
    }

    fn forecast_of(out: &[ServerMessage]) -> Forecast {
        out.iter()
            .rev()
            .find_map(|m| match m {
                ServerMessage::Moments(m) => Some(Forecast { step: m.forecast_step?, seq: m.forecast_seq? }),
                _ => None,
            })
            .expect("moments with a forecast")
    }

    /// Over runs of repeated steps, varied steps and fixes, every forecast a client is sent is
    /// the fresh computation for the seq it names, that seq lags by at most two searches'
    /// worth of messages, and it is the latest seq whenever the steps repeat.
    #[test]
    fn a_cached_forecast_equals_a_fresh_computation_for_the_seq_it_names() {
        let horizon: u64 = 2_500; // three messages' budget: some searches span messages
                                  // Crossings some 450–750 steps after each fix at a speed of 1, beyond the horizon at 0.1.
        let mut s = session(json!({"noise": {"sigma_v": 0.005, "sigma_theta": 0.0001},
                                   "alert": {"radius_m": 5.0, "forecast_horizon": horizon}}));
        let mut states: Vec<StreamSession> = Vec::new();
        let (mut fresh_answers, mut lagging, mut crossings, mut clear) = (0, 0, 0, 0);
        let mut out = Vec::new();
        for seq in 1..=1_500u64 {
            out.clear();
            let phase = (seq / 150) % 3;
            let wobble = (seq as f64 * 0.7).sin();
            if seq % 300 == 0 {
                s.fix(&fix(seq, 0.0, 0.0, 0.0, 0.01), &mut out).unwrap();
            } else if phase == 0 {
                // Repeats of one step (a straight run, or a steady curve).
                s.step(&step(seq, 1.0, 0.004 * (seq / 150) as f64), &mut out).unwrap();
            } else {
                let v = if phase == 1 { 1.0 + 0.3 * wobble } else { 0.1 + 0.03 * wobble };
                s.step(&step(seq, v, 0.01 * (seq as f64 * 0.3).cos()), &mut out).unwrap();
            }
            states.push(s.clone());
            let f = forecast_of(&out);
            let Some(at) = f.seq else {
                continue; // nothing complete since the start or the fix yet
            };
            let per_message = FORECAST_STEPS_PER_MESSAGE - FORECAST_NEAR_STEPS; // for an older search
            assert!(at <= seq && seq - at <= 2 * horizon.div_ceil(per_message) + 1, "{seq}: {f:?}");
            assert_eq!(f.step, fresh_forecast(&states[at as usize - 1]), "seq {seq}: the forecast for seq {at}");
            if at == seq {
                fresh_answers += 1;
            } else {
                lagging += 1;
            }
            if f.step.is_some() {
                crossings += 1;
            } else {
                clear += 1;
            }
            if phase == 0 && seq % 150 > 10 && seq % 300 > 10 && !s.alert.exceeded {
                assert_eq!(at, seq, "repeated steps keep the forecast up to date");
            }
        }
        // The drive exercised every case.
        assert!(
            fresh_answers > 100 && lagging > 100 && crossings > 100 && clear > 100,
            "{fresh_answers} fresh, {lagging} lagging, {crossings} crossing, {clear} clear"
        );
    }

    /// Finding 7 of issue 28: each step of a session with a never-reached alert paid a full
    /// 100,000-step forecast. Now no message spends more than its budget of model steps, a
    /// forecast still completes, and repeated steps keep it up to date for one model step each.
    #[test]
    fn a_message_spends_at_most_its_forecast_budget() {
        let mut s = session(json!({"alert": {"radius_m": 1.0e6}}));
        let mut out = Vec::new();
        let mut completed = None;
        for seq in 1..=300u64 {
            let before = s.forecast_steps();
            out.clear();
            s.step(&step(seq, 1.0 + 1e-3 * seq as f64, 1e-4 * seq as f64), &mut out).unwrap();
            let spent = s.forecast_steps() - before;
            assert!(spent <= FORECAST_STEPS_PER_MESSAGE, "seq {seq} spent {spent} model steps");
            let f = forecast_of(&out);
            if f.seq.is_some() {
                assert_eq!(f.step, None, "never reached");
                completed.get_or_insert(seq);
            }
        }
        // The 100,000-step horizon took 133 messages, the first time: 1,000 steps in the
        // first, then 750 a message (250 look near the latest seq).
        let per_message = FORECAST_STEPS_PER_MESSAGE - FORECAST_NEAR_STEPS;
        assert_eq!(completed, Some(1 + (MAX_FORECAST_HORIZON - FORECAST_STEPS_PER_MESSAGE).div_ceil(per_message)));
        // A batch pays one message's budget, however many reports it makes.
        let before = s.forecast_steps();
        let batch: StepsMessage = serde_json::from_value(json!({"first_seq": 301, "v": vec![1.0; 500],
                                                                "theta": (0..500).map(|i| 1e-5 * i as f64).collect::<Vec<_>>()}))
        .unwrap();
        s.steps(batch, 10_000, &mut out).unwrap();
        assert!(s.forecast_steps() - before <= FORECAST_STEPS_PER_MESSAGE);
        // Once a forecast of the repeated step is complete, it stays fresh for one step each.
        let mut seq = 801;
        while forecast_of(&out).seq != Some(seq - 1) {
            out.clear();
            s.step(&step(seq, 1.0, 0.0), &mut out).unwrap();
            seq += 1;
            assert!(seq < 1_200, "the repeated step's forecast never completed");
        }
        for seq in seq..seq + 50 {
            let before = s.forecast_steps();
            out.clear();
            s.step(&step(seq, 1.0, 0.0), &mut out).unwrap();
            assert_eq!(s.forecast_steps() - before, 1, "seq {seq}");
            assert_eq!(forecast_of(&out), Forecast { step: None, seq: Some(seq) });
        }
    }

    fn fix(seq: u64, x: f64, y: f64, heading: f64, var: f64) -> FixMessage {
        serde_json::from_value(json!({"seq": seq, "x": x, "y": y, "heading": heading, "cov": [[var, 0.0], [0.0, var]]}))
            .unwrap()
    }

    fn fix_ack(out: &[ServerMessage]) -> &FixAckMessage {
        out.iter()
            .find_map(|m| match m {
                ServerMessage::FixAck(a) => Some(a),
                _ => None,
            })
            .expect("a fix_ack")
    }

    #[test]
    fn the_first_fix_anchors_and_later_ones_score_the_dead_reckoned_error() {
        let mut s = session(json!({"models": ["exact", "paper"]}));
        let mut out = Vec::new();
        s.fix(&fix(1, 10.0, 5.0, 0.0, 0.01), &mut out).unwrap();
        assert_eq!(fix_ack(&out).error, None, "nothing dead-reckoned yet: the fix places the nominal");
        assert!(fix_ack(&out).models.values().all(|m| m.score.is_none() && m.coverage.fixes == 0));
        for seq in 2..=11 {
            s.step(&step(seq, 1.0, 0.0), &mut out).unwrap();
        }
        out.clear();
        // Dead-reckoned to (20, 5); the fix says (19.9, 5.05).
        s.fix(&fix(12, 19.9, 5.05, 0.0, 0.01), &mut out).unwrap();
        let ack = fix_ack(&out);
        let e = ack.error.expect("scored");
        assert!((e[0] - 0.1).abs() < 1e-9 && (e[1] + 0.05).abs() < 1e-9, "{e:?}");
        for (kind, m) in &ack.models {
            assert_eq!(m.coverage.fixes, 1, "{kind:?}");
            assert!(m.score.is_some(), "{kind:?}");
        }
        // The fix_ack comes before the moments that restart from the fix.
        assert!(matches!(out.last(), Some(ServerMessage::Moments(_))));
        // A fix right after a fix has nothing to score.
        out.clear();
        s.fix(&fix(13, 19.9, 5.05, 0.0, 0.01), &mut out).unwrap();
        assert_eq!(fix_ack(&out).error, None);
        assert_eq!(s.lead_coverage().fixes, 1);
    }

    /// Drive `intervals` stretches of 20 steps with measured steps `truth + N(0, noise_scale·σ)`,
    /// a fix at the true position (plus its own N(0, 0.05²) error) after each; returns the lead
    /// coverage and the miscalibrated alerts.
    fn drive_with_fixes(noise_scale: f64, intervals: u64, seed: u64) -> (CoverageSummary, Vec<MiscalibratedMessage>) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let (sigma_v, sigma_theta, fix_sd) = (0.02, 0.002, 0.05);
        let mut s = session(json!({"noise": {"sigma_v": sigma_v, "sigma_theta": sigma_theta, "sigma_beta": 0.0}}));
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let n01 = Normal::new(0.0, 1.0).unwrap();
        let (mut out, mut alerts) = (Vec::new(), Vec::new());
        let mut truth = DeadReckoner::new(0.0, 0.0, 0.0);
        let mut seq = 0;
        let send_fix = |s: &mut StreamSession, truth: &DeadReckoner, seq: &mut u64, rng: &mut rand::rngs::StdRng| {
            *seq += 1;
            let (fx, fy) = (truth.x + fix_sd * n01.sample(rng), truth.y + fix_sd * n01.sample(rng));
            let mut out = Vec::new();
            s.fix(&fix(*seq, fx, fy, truth.heading, fix_sd * fix_sd), &mut out).unwrap();
            out
        };
        out.extend(send_fix(&mut s, &truth, &mut seq, &mut rng));
        for _ in 0..intervals {
            for _ in 0..20 {
                let (v, theta) = (1.0, 0.01);
                truth.push(&Step { v, theta, beta: 0.0, dt: 0.0 });
                seq += 1;
                let measured = step(
                    seq,
                    v + noise_scale * sigma_v * n01.sample(&mut rng),
                    theta + noise_scale * sigma_theta * n01.sample(&mut rng),
                );
                s.step(&measured, &mut out).unwrap();
            }
            out.extend(send_fix(&mut s, &truth, &mut seq, &mut rng));
            alerts.extend(out.drain(..).filter_map(|m| match m {
                ServerMessage::Miscalibrated(m) => Some(m),
                _ => None,
            }));
        }
        (s.lead_coverage(), alerts)
    }

    #[test]
    fn honest_noise_stays_calibrated_over_many_fixes() {
        let (c, alerts) = drive_with_fixes(1.0, 300, 7);
        assert_eq!(c.fixes, 300);
        let [lo, hi] = c.honest_band;
        let fraction = c.fraction.unwrap();
        assert!(!c.miscalibrated && fraction >= lo && fraction <= hi, "{c:?}");
        // The mean NEES of an honest 2-D model is 2 within its χ² bounds for 300 fixes.
        let [nlo, nhi] = crate::honesty::stats::mean_nees_bounds(300);
        let mean = c.mean_nees.unwrap();
        assert!(mean > nlo && mean < nhi, "mean NEES {mean} outside [{nlo}, {nhi}]");
        // A run that is honest at its end may still have crossed a band on the way (the test
        // is repeated at every fix); each such crossing comes with its clearing.
        assert!(alerts.len() % 2 == 0, "{alerts:?}");
    }

    #[test]
    fn noise_three_times_the_declared_raises_the_miscalibrated_alert() {
        let (c, alerts) = drive_with_fixes(3.0, 60, 7);
        assert!(c.miscalibrated, "{c:?}");
        let first = alerts.first().expect("an alert");
        assert!(first.miscalibrated && first.model == ModelKind::Exact);
        assert!(first.coverage.fraction.unwrap() < first.coverage.honest_band[0], "{first:?}");
    }

    /// A session checkpointed mid-stream and restored (as another replica does from the shared
    /// store) continues with the bits of the uninterrupted one: every model, the systematic
    /// terms' quadrature, the alert, the fixes' coverage and the nominal pose.
    #[test]
    fn a_restored_checkpoint_continues_bit_identically() {
        let extra = json!({
            "models": ["exact", "paper", "linearized"],
            "noise": {"sigma_v": 0.05, "sigma_theta": 0.01, "speed_scale_sd": 0.01, "yaw_rate_bias_sd": 0.001},
            "rate_hz": 10.0,
            "alert": {"radius_m": 3.0},
            "localization": {}
        });
        let messages: Vec<serde_json::Value> = (1..=400u64)
            .map(|seq| {
                if seq % 97 == 0 {
                    json!({"seq": seq, "x": seq as f64 * 0.9, "y": 1.0, "heading": 0.1, "cov": [[0.5, 0.0], [0.0, 0.5]]})
                } else {
                    json!({"seq": seq, "v": 1.0 + (seq as f64 * 0.37).sin() * 0.2, "theta": (seq as f64 * 0.11).cos() * 0.01})
                }
            })
            .collect();
        let apply = |s: &mut StreamSession, m: &serde_json::Value, out: &mut Vec<ServerMessage>| {
            if m.get("x").is_some() {
                s.fix(&serde_json::from_value(m.clone()).unwrap(), out).unwrap();
            } else {
                s.step(&serde_json::from_value(m.clone()).unwrap(), out).unwrap();
            }
        };
        let mut whole = session(extra.clone());
        let mut whole_out = Vec::new();
        for m in &messages {
            apply(&mut whole, m, &mut whole_out);
        }
        let mut first = session(extra.clone());
        let mut resumed_out = Vec::new();
        for m in &messages[..250] {
            apply(&mut first, m, &mut resumed_out);
        }
        let bytes = first.checkpoint();
        let config = session(extra).config().clone();
        let mut second = StreamSession::restore("s".into(), "v1".into(), config, &bytes).unwrap();
        assert_eq!(second.last_seq(), 250);
        // The logger resends from an earlier seq: the overlap is acknowledged as duplicates.
        let mut overlap = Vec::new();
        for m in &messages[240..250] {
            apply(&mut second, m, &mut overlap);
        }
        assert!(overlap.iter().all(|r| matches!(r, ServerMessage::Ack(AckMessage { duplicate: true, .. }))));
        for m in &messages[250..] {
            apply(&mut second, m, &mut resumed_out);
        }
        assert_eq!(second.checkpoint(), whole.checkpoint(), "the state differs after the resume");
        let json = |out: &[ServerMessage]| out.iter().map(ServerMessage::to_json).collect::<Vec<_>>();
        assert_eq!(json(&resumed_out), json(&whole_out), "the replies differ after the resume");
        assert!(whole_out.iter().any(|r| matches!(r, ServerMessage::FixAck(_))), "the drive scores fixes");
    }

    #[test]
    fn a_checkpoint_for_other_models_is_refused() {
        let bytes = session(json!({"models": ["exact"]})).checkpoint();
        let config = session(json!({"models": ["paper"]})).config().clone();
        let e = StreamSession::restore("s".into(), "v1".into(), config, &bytes).unwrap_err();
        assert!(e.to_string().contains("models differ"), "{e}");
        let config = session(json!({})).config().clone();
        assert!(StreamSession::restore("s".into(), "v1".into(), config, b"not cbor").is_err());
    }

    /// With time-based noise (a rate, or durations per step), how a logger cuts its steps into
    /// batches changes nothing: each step has the duration a single `step` message gives it.
    #[test]
    fn batching_does_not_change_the_bits_of_time_based_noise() {
        let extra = json!({"noise": {"speed_noise_density": 0.05, "yaw_rate_bias_sd": 0.001}, "rate_hz": 10.0,
                           "models": ["exact", "linearized"]});
        let n = 300u64;
        let v = |k: u64| 1.0 + (k as f64 * 0.3).sin() * 0.1;
        let batch = |first: u64, last: u64, with_dt: bool| -> StepsMessage {
            let mut m = json!({"first_seq": first, "v": (first..=last).map(v).collect::<Vec<_>>(),
                               "theta": vec![0.01; (last - first + 1) as usize]});
            if with_dt {
                m["dt"] = json!(vec![0.1; (last - first + 1) as usize]);
            }
            serde_json::from_value(m).unwrap()
        };
        for with_dt in [false, true] {
            let mut single = session(extra.clone());
            let mut out = Vec::new();
            for k in 1..=n {
                let mut m = json!({"seq": k, "v": v(k), "theta": 0.01});
                if with_dt {
                    m["dt"] = json!(0.1);
                }
                single.step(&serde_json::from_value(m).unwrap(), &mut out).unwrap();
            }
            for cuts in [vec![n], vec![1, 137, n], vec![99, 100, 250, n]] {
                let mut batched = session(extra.clone());
                let mut first = 1;
                for last in cuts {
                    batched.steps(batch(first, last, with_dt), 10_000, &mut out).unwrap();
                    first = last + 1;
                }
                assert_eq!(batched.checkpoint(), single.checkpoint(), "with_dt {with_dt}");
            }
        }
    }

    fn distance_alerts(out: &[ServerMessage]) -> Vec<DistanceAlertMessage> {
        out.iter()
            .filter_map(|m| match m {
                ServerMessage::DistanceAlert(a) => Some(*a),
                _ => None,
            })
            .collect()
    }

    /// Issue 24: the distance driven since the last fix, alerted once past the limit and
    /// cleared by the next fix, with the radius alert or without it; kept by a checkpoint.
    #[test]
    fn the_distance_since_the_last_fix_is_alerted_and_a_fix_clears_it() {
        let mut s = session(json!({"alert": {"max_distance_m": 5.5}, "report_every": 1}));
        assert!(s.config().alert().is_none(), "no radius alert was asked for");
        let mut out = Vec::new();
        for seq in 1..=10 {
            // Reversing counts: the distance is the sum of |v|.
            let v = if seq == 3 { -1.0 } else { 1.0 };
            s.step(&step(seq, v, 0.0), &mut out).unwrap();
        }
        let alerts = distance_alerts(&out);
        assert_eq!(alerts.len(), 1, "{alerts:?}");
        assert_eq!((alerts[0].seq, alerts[0].distance_m, alerts[0].exceeded), (6, 6.0, true));
        assert_eq!(s.alert_exceeded(), Some(true));
        let last = out.iter().rev().find_map(|m| match m {
            ServerMessage::Moments(m) => Some(m.distance_since_fix_m),
            _ => None,
        });
        assert_eq!(last, Some(Some(10.0)));

        // The state survives a checkpoint (another replica resumes it).
        let config = s.config().clone();
        let mut s = StreamSession::restore("s".into(), "v1".into(), config, &s.checkpoint()).unwrap();
        out.clear();
        s.fix(&fix(11, 0.0, 0.0, 0.0, 0.0), &mut out).unwrap();
        let cleared = distance_alerts(&out);
        assert_eq!(cleared.len(), 1);
        assert_eq!((cleared[0].seq, cleared[0].distance_m, cleared[0].exceeded), (11, 10.0, false));
        assert_eq!(s.alert_exceeded(), Some(false));
        out.clear();
        for seq in 12..=16 {
            s.step(&step(seq, 1.0, 0.0), &mut out).unwrap();
        }
        assert!(distance_alerts(&out).is_empty(), "5 m since the fix is inside 5.5 m");
        s.step(&step(17, 1.0, 0.0), &mut out).unwrap();
        assert_eq!(distance_alerts(&out).len(), 1);

        // Without the limit the moments say nothing of the distance.
        let mut plain = session(json!({"report_every": 1}));
        out.clear();
        plain.step(&step(1, 1.0, 0.0), &mut out).unwrap();
        assert!(matches!(&out[0], ServerMessage::Moments(m) if m.distance_since_fix_m.is_none()));
        assert_eq!(plain.alert_exceeded(), None);
    }

    #[test]
    fn an_alert_needs_a_radius_or_a_distance_and_each_must_be_positive() {
        let config = |alert: serde_json::Value| {
            let start: StartMessage =
                serde_json::from_value(json!({"type": "start", "vehicle_id": "v1", "alert": alert})).unwrap();
            SessionConfig::try_from(&start).map(|_| ()).map_err(|e| e.pointer)
        };
        assert_eq!(config(json!({})), Err("/alert/radius_m".to_owned()));
        assert_eq!(config(json!({"max_distance_m": -1.0})), Err("/alert/max_distance_m".to_owned()));
        assert_eq!(config(json!({"radius_m": 0.0, "max_distance_m": 10.0})), Err("/alert/radius_m".to_owned()));
        assert_eq!(config(json!({"radius_m": 2.0, "max_distance_m": 10.0})), Ok(()));
        assert_eq!(config(json!({"radius_m": 2.0})), Ok(()));
    }
}
