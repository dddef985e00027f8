//! A prediction's request, and the bag listing of `POST /v1/bags/topics`. The response,
//! [`Prediction`](crate::predict::Prediction), is the core's own: built there, serialised as it is.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::formats::json::{FieldError, TrajectoryInput};
use crate::formats::{OnBadTime, Plane, ReadOptions, Trajectory};
use crate::model::{InputKind, ModelKind};
use crate::predict::{
    default_confidence, default_every, default_models, LocalizationSpec, NoiseSpec, PredictionOptions, RequestedOptions,
};

/// The body of `POST /v1/predictions` (and, field for field, the core of a job request).
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictionRequest {
    #[serde(deserialize_with = "crate::formats::object::object")]
    pub trajectory: TrajectoryInput,
    /// Initial heading psi0 (rad); defaults to the file's own (KITTI yaw, first pose) or 0.
    #[serde(default)]
    pub initial_heading: Option<f64>,
    /// sd of the initial heading error (rad, Gaussian).
    #[serde(default)]
    #[schema(minimum = 0.0)]
    pub initial_heading_sd: f64,
    #[serde(default, deserialize_with = "crate::formats::object::object")]
    pub noise: NoiseSpec,
    /// Models to run, each at most once; default `["exact"]`.
    #[serde(default = "default_models")]
    #[schema(min_items = 1, max_items = 3)]
    pub models: Vec<ModelKind>,
    /// Whether the steps are the true path (`reference`) or the noisy measurements (`measured`).
    #[serde(default)]
    pub input: InputKind,
    /// Report every k-th step, and always the last.
    #[serde(default = "default_every")]
    #[schema(minimum = 1, example = 1)]
    pub every: usize,
    /// Confidence of the error ellipses.
    #[serde(default = "default_confidence")]
    #[schema(example = 0.95, exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub confidence: f64,
    /// Scale and thresholds of the localization sizes; default Autoware's.
    #[serde(default)]
    pub localization: LocalizationSpec,
    /// tum and euroc: what to do with a record whose time is not after the previous one.
    /// Any value but `error` (the default) is refused (422) for the other inputs, which it
    /// would not change: the columnar and row forms, kitti_oxts, kitti_poses, a bag.
    #[serde(default)]
    pub on_bad_time: OnBadTime,
    /// Pose formats (tum, euroc, kitti_poses): the ground plane; `auto` takes the plane of
    /// largest extent and `settings.source.plane` says which. Any value but `auto` (the
    /// default) is refused (422) for the other inputs.
    #[serde(default)]
    pub plane: Plane,
}

impl PredictionRequest {
    /// A request for `trajectory` with every option at its default (what a command line starts
    /// from when its input is a bare trajectory).
    pub fn new(trajectory: TrajectoryInput) -> Self {
        let defaults = RequestedOptions::default();
        Self {
            trajectory,
            initial_heading: defaults.initial_heading,
            initial_heading_sd: defaults.initial_heading_sd,
            noise: defaults.noise,
            models: defaults.models,
            input: defaults.input,
            every: defaults.every,
            confidence: defaults.confidence,
            localization: defaults.localization,
            on_bad_time: defaults.read.on_bad_time,
            plane: defaults.read.plane,
        }
    }

    /// Validate everything; `max_steps` bounds the trajectory.
    pub fn into_parts(self, max_steps: usize) -> Result<(Trajectory, PredictionOptions), FieldError> {
        let options = PredictionOptions::try_from(RequestedOptions {
            noise: self.noise,
            models: self.models,
            input: self.input,
            initial_heading: self.initial_heading,
            initial_heading_sd: self.initial_heading_sd,
            every: self.every,
            confidence: self.confidence,
            localization: self.localization,
            read: ReadOptions { on_bad_time: self.on_bad_time, plane: self.plane },
        })?;
        options.read_trajectory(self.trajectory, max_steps)
    }
}

/// The topics of a bag, as `POST /v1/bags/topics` lists them.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct BagTopics {
    /// The bag's topics (channels) by name: the first 1,000 (or fewer, when their names add up to
    /// more than 256 KiB); `more_topics` counts the rest.
    pub topics: Vec<BagTopic>,
    /// Topics the bag has beyond those listed.
    pub more_topics: usize,
    /// The file ended before its end magic (a recorder that crashed); what was whole was read.
    pub truncated: bool,
}

/// One topic of a bag.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct BagTopic {
    #[schema(example = "/odom")]
    pub topic: String,
    /// The schema name (message type) as in the bag; empty without a schema.
    #[schema(example = "nav_msgs/msg/Odometry")]
    pub message_type: String,
    #[schema(example = "cdr")]
    pub message_encoding: String,
    pub message_count: u64,
    /// Whether driftcast reads this type (as odometry, reference or IMU).
    pub supported: bool,
}

/// A bag as `multipart/form-data` (the OpenAPI document's schema of it).
#[derive(utoipa::ToSchema)]
#[allow(dead_code)] // Documents the parts; they are read by `multipart`.
pub struct BagUpload {
    /// The ROS 2 bag (MCAP file).
    #[schema(value_type = String, format = Binary)]
    bag: Vec<u8>,
    /// `application/json`: the route's JSON request without its trajectory, plus the bag's
    /// options (`odometry_topic`, `reference_topic`, `imu_topic`, `noise_from_bag`).
    #[schema(value_type = Option<Object>)]
    options: Option<Value>,
}

/// The query parameters of a bag request (documented in the OpenAPI document). Each route
/// takes those of its JSON request's fields; these are the bag's own and the common ones.
#[derive(Debug, Default, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)] // The fields document the parameters; they are parsed by `query_to_json`.
pub struct BagParams {
    /// Topic with the odometry (`nav_msgs/msg/Odometry`, `geometry_msgs/msg/TwistWithCovarianceStamped`
    /// or a pose type); optional when the bag has one such topic.
    odometry_topic: Option<String>,
    /// Topic with the reference (`sensor_msgs/msg/NavSatFix` or a pose type); optional.
    reference_topic: Option<String>,
    /// `sensor_msgs/msg/Imu` topic whose yaw rate gives the heading increments.
    imu_topic: Option<String>,
    /// Per-step sds from the message covariances.
    noise_from_bag: Option<bool>,
    /// `noise.sigma_v` (and likewise every field of `noise`, `windows` and `localization`).
    sigma_v: Option<f64>,
    sigma_theta: Option<f64>,
    sigma_beta: Option<f64>,
    /// `gaussian`, `uniform` or `laplace`.
    distribution: Option<String>,
    /// Comma-separated: `exact,paper,linearized`.
    models: Option<String>,
    every: Option<usize>,
    confidence: Option<f64>,
}
