//! ROS 2 bags in MCAP (the default bag format since ROS 2 Iron) to a [`Trajectory`].
//!
//! The file is read in one streaming pass over its records with the `mcap` crate's sans-io
//! [`LinearReader`](::mcap::sans_io::LinearReader): chunks (uncompressed, zstd or lz4) are
//! decompressed one at a time, so the reader holds one chunk, not the file (the CLI streams
//! the file from disk; a request body is bounded by the body limit). What grows with the bag is
//! only the reduced samples of the topics in use (about 100 bytes per odometry message, the
//! size of the trajectory made from them); other topics are counted, not kept. Messages are CDR
//! (see [`super::cdr`]) and are reduced on the fly to the few numbers a step needs. The summary
//! and indexes are not needed: a bag written without them, or cut short by a crash, is read up to
//! its last whole record (and reported as `truncated`).
//!
//! **Topics.** An odometry topic gives the steps: `nav_msgs/Odometry`,
//! `geometry_msgs/TwistWithCovarianceStamped`, or a pose topic (`geometry_msgs/PoseStamped`,
//! `PoseWithCovarianceStamped`). A reference topic, when there is one, gives the ground truth:
//! `sensor_msgs/NavSatFix`, a pose topic or an `Odometry`. A `sensor_msgs/Imu` topic may give
//! the yaw rate. Without a name, a role takes the bag's only topic of its preferred types
//! (odometry: `Odometry`/twist, else a pose type; reference: `NavSatFix`, else the only pose
//! topic that is not the odometry); two candidates are an [`BagError::Topics`] listing them all.
//!
//! **Steps** — message i−1 → message i, in header-stamp order, `dt = t_i − t_{i−1} > 0`, the
//! same rules as [`super::kitti_oxts`] and [`super::poses`]:
//! * distance: `v_i = ½(vx_{i−1} + vx_i)·dt` from the twist (body frame, REP 103: x forward,
//!   y left) — or, for pose topics and for an `Odometry` whose twists are all zero, the planar
//!   distance between successive poses ([`super::poses`], which also takes the slip from the
//!   step's course);
//! * heading increment: `wrap(yaw_i − yaw_{i−1})` of the orientation when every message has one
//!   (non-zero quaternion), else the trapezoid `½(wz_{i−1} + wz_i)·dt` of the yaw rate — from
//!   the IMU topic when one is used (its piecewise-linear yaw rate integrated over the step);
//! * slip: `atan2(vy, vx)` of message i's velocity, against the rear axis when reversing
//!   (`atan2(−vy, −vx)`), and 0 below [`MIN_SLIP_SPEED`];
//! * initial heading: the first orientation's yaw, when there is one.
//!
//! **Per-step noise from the bag** (`noise_from_bag`): from the message covariances, with the
//! errors of different messages taken as independent: `σ_v = ½dt·sqrt(var_vx,i−1 + var_vx,i)`,
//! `σ_θ = sqrt(var_yaw,i−1 + var_yaw,i)` (orientation) or `½dt·sqrt(var_wz,i−1 + var_wz,i)`
//! (yaw rate), `σ_β = sqrt(vx²·var_vy + vy²·var_vx)/(vx² + vy²)` linearised at message i (0 where
//! the slip is set to 0). A covariance entry of −1 (ROS: unknown) or below 0 is refused.
//!
//! **Reference.** Positions are taken at each odometry stamp, linearly interpolated between the
//! reference messages around it (held at the first or last outside their span), relative to the
//! one at the first odometry stamp. A `NavSatFix` reference has gaps, and they are never
//! bridged: a fix with `status` −1, a NaN latitude or longitude, or a covariance type other than
//! 1–3 (0 is ROS's "unknown") is *no fix*, not an error; and a step is interpolated only between
//! two usable fixes at most [`FIX_GAP_PERIODS`] × the fix period apart (the median interval of the
//! topic's messages), else it has no fix either (fix quality 0, its position a placeholder). `NavSatFix` is projected like the KITTI GPS (the devkit's
//! Mercator, scale `cos lat` of the first fix); its status gives the fix quality (−1 → 0 no
//! fix, 0 → 1 single, 1/2 → 2 augmented), and its covariance the reference sd
//! `sqrt((var_e + var_n)/2)` (absent when a fix's covariance type is 0, unknown). A pose
//! reference gives `sqrt((var_x + var_y)/2)` when it has a covariance. The reference heading
//! (from which an outage window dead-reckons, `docs/accuracy.md`) is a pose reference's
//! orientation (interpolated the shorter way round); a fix has none, so it is the odometry's
//! orientation when every message has one — which assumes the odometry frame is aligned with
//! east-north-up (REP 105's `map`/`odom` as fused with GPS, KITTI's INS yaw); with another
//! frame, give a pose reference. The reference's times are the odometry stamps it is taken at.
//!
//! **Time.** `Trajectory::t` is the odometry stamps (s from the first), so the time-based noise
//! terms (densities, yaw-rate bias) apply to bags.
//!
//! **Limits** ([`BagLimits`]). A bag is untrusted input: every length in it is a claim, and a
//! few bytes can claim terabytes. So nothing is allocated from a length before it is bounded:
//! * the source is read in pieces of at most [`READ_PIECE`] bytes, so a record whose length runs
//!   past the end of the file buffers at most the file, then ends as a truncated bag;
//! * no record (at file level or inside a chunk, after decompression) may be longer than the
//!   record limit, `max(source size, 16 MiB)` — the `mcap` reader's `record_length_limit`,
//!   checked before it reserves the record's buffer (inside a compressed chunk a record may be
//!   larger than the file, hence the floor);
//! * the records read out of the file, decompressed, may add up to at most
//!   [`RECORD_BYTES_PER_SOURCE_BYTE`] × the source size + 64 MiB: a bag that compresses better
//!   than that (a zstd bomb) is refused as it is read, not after;
//! * the samples kept (about 100 bytes per message of a topic in use) may take at most
//!   `sample_bytes`, checked per message, and a named odometry topic with more than
//!   `max_steps + 1` messages is refused at the message that passes it;
//! * a schema's name is shared by the channels that use it, not copied per channel, and the
//!   topic lists in answers and errors hold at most [`MAX_LISTED_TOPICS`] topics (and
//!   [`MAX_LISTED_BYTES`] of names), counting the rest.
//!
//! CDR messages are decoded in place without allocation ([`super::cdr`]); a string length in a
//! message is checked against the bytes left before it is skipped.

use std::collections::BTreeMap;
use std::io::Read;
use std::sync::Arc;

use ::mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::cdr::{self, CdrError, Stamp};
use super::poses::{steps_from_poses, wrap_angle, yaw_from_quaternion, PlanarPose};
use super::{Format, ReferenceTrack, StepSigmas, Trajectory};

/// Below this speed (m/s) the direction of the velocity is noise: slip 0 (as for KITTI).
pub const MIN_SLIP_SPEED: f64 = super::kitti_oxts::MIN_SLIP_SPEED;

/// WGS-84 equatorial radius (m), as in the KITTI devkit.
const EARTH_RADIUS_M: f64 = 6_378_137.0;

/// The ROS 2 message types driftcast reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageType {
    Odometry,
    TwistWithCovarianceStamped,
    PoseStamped,
    PoseWithCovarianceStamped,
    Imu,
    NavSatFix,
}

impl MessageType {
    pub const ALL: [MessageType; 6] = [
        Self::Odometry,
        Self::TwistWithCovarianceStamped,
        Self::PoseStamped,
        Self::PoseWithCovarianceStamped,
        Self::Imu,
        Self::NavSatFix,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Odometry => "nav_msgs/msg/Odometry",
            Self::TwistWithCovarianceStamped => "geometry_msgs/msg/TwistWithCovarianceStamped",
            Self::PoseStamped => "geometry_msgs/msg/PoseStamped",
            Self::PoseWithCovarianceStamped => "geometry_msgs/msg/PoseWithCovarianceStamped",
            Self::Imu => "sensor_msgs/msg/Imu",
            Self::NavSatFix => "sensor_msgs/msg/NavSatFix",
        }
    }

    /// The type of a schema name, `pkg/msg/Name` (ROS 2) or `pkg/Name`.
    pub fn from_schema_name(name: &str) -> Option<Self> {
        let short = name.replacen("/msg/", "/", 1);
        Self::ALL.into_iter().find(|t| t.name().replacen("/msg/", "/", 1) == short)
    }

    fn is_pose(self) -> bool {
        matches!(self, Self::PoseStamped | Self::PoseWithCovarianceStamped)
    }

    fn can_be_odometry(self) -> bool {
        matches!(self, Self::Odometry | Self::TwistWithCovarianceStamped) || self.is_pose()
    }

    fn can_be_reference(self) -> bool {
        matches!(self, Self::Odometry | Self::NavSatFix) || self.is_pose()
    }
}

/// A topic of the bag, as listed in errors and by the info endpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    pub topic: String,
    /// The schema name (message type), as in the bag; shared by the channels that use it.
    pub message_type: Arc<str>,
    pub message_encoding: String,
    pub message_count: u64,
    /// Whether driftcast can read it (a known type in CDR).
    pub supported: bool,
}

/// What to read from a bag.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BagOptions {
    pub odometry_topic: Option<String>,
    pub reference_topic: Option<String>,
    pub imu_topic: Option<String>,
    /// Per-step sds from the message covariances (module docs).
    pub noise_from_bag: bool,
    /// Refuse more steps than this.
    pub max_steps: usize,
    /// What reading may cost (module docs, "Limits").
    pub limits: BagLimits,
}

/// Pieces the source is read in: a claimed length is never allocated at once.
pub const READ_PIECE: usize = 1 << 20;
/// The smallest record limit: a record inside a compressed chunk may be larger than the file.
pub const MIN_RECORD_LIMIT: usize = 16 << 20;
/// Decompressed record bytes allowed per byte of the source (real bags compress 2–10×).
pub const RECORD_BYTES_PER_SOURCE_BYTE: u64 = 64;
/// Record bytes allowed on top of the per-byte allowance, so small bags are never refused.
pub const RECORD_BYTES_FLOOR: u64 = 64 << 20;
/// Most topics an answer or an error lists (the rest are counted).
pub const MAX_LISTED_TOPICS: usize = 1000;
/// Most bytes of topic and type names an answer or an error lists.
pub const MAX_LISTED_BYTES: usize = 256 << 10;

/// What reading one bag may cost (module docs, "Limits").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BagLimits {
    /// The source's size in bytes, when known (a request body, a file on disk).
    pub source_len: Option<u64>,
    /// Bytes of reduced samples the read may keep.
    pub sample_bytes: usize,
}

impl Default for BagLimits {
    /// An unknown source: records up to [`MIN_RECORD_LIMIT`], 1 GiB of samples.
    fn default() -> Self {
        Self { source_len: None, sample_bytes: 1 << 30 }
    }
}

impl BagLimits {
    /// The limits of a source of `len` bytes: samples at most 16 × its size + 8 MiB (an
    /// odometry message is ~700 bytes of CDR and ~100 of samples, so only a bag compressed
    /// past 50× reaches it).
    pub fn for_source(len: u64) -> Self {
        let sample_bytes = len.saturating_mul(16).saturating_add(8 << 20);
        Self { source_len: Some(len), sample_bytes: usize::try_from(sample_bytes).unwrap_or(usize::MAX) }
    }

    /// The longest record accepted.
    fn record_limit(&self) -> usize {
        let source = self.source_len.map_or(0, |n| usize::try_from(n).unwrap_or(usize::MAX));
        source.max(MIN_RECORD_LIMIT)
    }

    /// The most record bytes (decompressed) the whole read may yield.
    fn record_bytes(&self) -> u64 {
        self.source_len
            .map_or(u64::MAX, |n| n.saturating_mul(RECORD_BYTES_PER_SOURCE_BYTE).saturating_add(RECORD_BYTES_FLOOR))
    }
}

/// What was read besides the trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct BagInfo {
    pub topics: Topics,
    pub odometry_topic: String,
    pub reference_topic: Option<String>,
    pub imu_topic: Option<String>,
    /// The file ended before its end magic (a recorder that crashed); what was whole was read.
    pub truncated: bool,
}

/// A bag that cannot be turned into a trajectory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BagError {
    /// Not an MCAP file, or a damaged one.
    #[error("not a readable MCAP file: {0}")]
    Mcap(String),
    /// A topic role (`field`: `odometry_topic`, `reference_topic`, `imu_topic`) cannot be
    /// resolved: missing, ambiguous, unknown or of an unsupported type. `topics` lists the bag's.
    #[error("{field}: {message}")]
    Topics { field: &'static str, message: String, topics: Topics },
    /// A message that cannot be used (`index`: 0-based among the topic's messages).
    #[error("{field} {topic:?} message {index}: {message}")]
    Message { field: &'static str, topic: String, index: usize, message: String },
    /// The bag claims or holds more than reading it may cost ([`BagLimits`]); `limit` names
    /// the limit (`record`, `record_bytes`, `sample_bytes`, `max_steps`).
    #[error("over the {limit} limit: {message}")]
    Limit { limit: &'static str, message: String },
    /// The caller stopped the read (its client's deadline passed).
    #[error("the read was stopped before its end")]
    Stopped,
}

/// A bag's topics as answers and errors list them: the first ones by name, at most
/// [`MAX_LISTED_TOPICS`] (and [`MAX_LISTED_BYTES`] of names), and how many more there are.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Topics {
    pub listed: Vec<TopicInfo>,
    /// Topics not listed.
    pub more: usize,
}

/// One odometry-like message, reduced.
#[derive(Debug, Clone, Copy)]
struct OdomSample {
    stamp: Stamp,
    x: f64,
    y: f64,
    /// Yaw of the orientation; `None` for a zero quaternion or a twist message.
    yaw: Option<f64>,
    vx: f64,
    vy: f64,
    wz: f64,
    var_vx: f64,
    var_vy: f64,
    var_wz: f64,
    var_yaw: f64,
    /// Horizontal position variance (mean of x and y), when the message has a covariance.
    var_xy: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct ImuSample {
    stamp: Stamp,
    wz: f64,
    yaw: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct FixSample {
    stamp: Stamp,
    lat: f64,
    lon: f64,
    quality: u8,
    /// `None` when the covariance is unknown.
    var_h: Option<f64>,
}

#[derive(Debug)]
enum Samples {
    Odom(Vec<OdomSample>),
    Imu(Vec<ImuSample>),
    Fix(Vec<FixSample>),
}

/// A channel as the pass sees it.
#[derive(Debug)]
struct ChannelState {
    topic: String,
    message_type: Arc<str>,
    encoding: String,
    kind: Option<MessageType>,
    count: u64,
    /// Collected when the channel can play a role asked for (or any, when unnamed).
    samples: Option<Samples>,
}

/// Read a bag from any byte source and convert it (module docs).
pub fn read_bag(source: impl Read, options: &BagOptions) -> Result<(Trajectory, BagInfo), BagError> {
    read_bag_until(source, options, &|| false)
}

/// [`read_bag`], stopping with [`BagError::Stopped`] once `stop()` says so (it is asked every
/// few thousand records, so a cancelled read ends within milliseconds).
pub fn read_bag_until(
    source: impl Read,
    options: &BagOptions,
    stop: &dyn Fn() -> bool,
) -> Result<(Trajectory, BagInfo), BagError> {
    let (channels, truncated) = scan(source, options, stop)?;
    convert(channels, truncated, options)
}

/// List a bag's topics with their message counts (reads the whole bag, decoding nothing).
pub fn list_topics(source: impl Read) -> Result<Topics, BagError> {
    scan_topics(source, BagLimits::default(), &|| false).map(|(topics, _)| topics)
}

/// The topics and whether the bag is truncated (reads the whole bag, decoding nothing).
pub fn scan_topics(source: impl Read, limits: BagLimits, stop: &dyn Fn() -> bool) -> Result<(Topics, bool), BagError> {
    let options = BagOptions { odometry_topic: Some(String::new()), limits, ..Default::default() };
    let (channels, truncated) = scan_guarded(source, &|_: &ChannelState| false, &options, stop)?;
    Ok((topic_list(&channels), truncated))
}

/// Longest topic or type name an error message quotes in full.
const DESCRIBED_NAME_BYTES: usize = 256;

/// `/odom (nav_msgs/msg/Odometry, 108 messages), …` for error messages (names over 256 bytes
/// cut, with `…`).
pub fn describe_topics(topics: &Topics) -> String {
    if topics.listed.is_empty() && topics.more == 0 {
        return "none".into();
    }
    let cut = cut_name;
    let mut text = topics
        .listed
        .iter()
        .map(|t| {
            let kind = if t.message_type.is_empty() { "no schema".to_owned() } else { cut(&t.message_type) };
            let unsupported = if t.supported { "" } else { ", unsupported" };
            format!("{} ({kind}, {} messages{unsupported})", cut(&t.topic), t.message_count)
        })
        .collect::<Vec<_>>()
        .join(", ");
    if topics.more > 0 {
        text.push_str(&format!(", and {} more topics", topics.more));
    }
    text
}

/// A name as an error message quotes it: whole up to [`DESCRIBED_NAME_BYTES`], else cut with `…`.
fn cut_name(s: &str) -> String {
    if s.len() <= DESCRIBED_NAME_BYTES {
        return s.to_owned();
    }
    let mut end = DESCRIBED_NAME_BYTES;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &s[..end])
}

/// Most names an error's list of candidate or unsupported topics quotes.
const QUOTED_TOPICS: usize = 20;

/// `a, b, c` of at most [`QUOTED_TOPICS`] names (each cut), then `and N more`.
fn quote_names<'a>(names: impl ExactSizeIterator<Item = String> + 'a) -> String {
    let total = names.len();
    let mut text = names.take(QUOTED_TOPICS).collect::<Vec<_>>().join(", ");
    if total > QUOTED_TOPICS {
        text.push_str(&format!(" and {} more", total - QUOTED_TOPICS));
    }
    text
}

/// The channels as listed (by topic name; [`Topics`] says how many).
fn topic_list(channels: &BTreeMap<u16, ChannelState>) -> Topics {
    let mut order: Vec<&ChannelState> = channels.values().collect();
    order.sort_by(|a, b| a.topic.cmp(&b.topic));
    let mut listed = Vec::new();
    let mut bytes = 0usize;
    for c in &order {
        bytes = bytes.saturating_add(c.topic.len() + c.message_type.len() + c.encoding.len());
        if listed.len() == MAX_LISTED_TOPICS || (bytes > MAX_LISTED_BYTES && !listed.is_empty()) {
            break;
        }
        listed.push(TopicInfo {
            topic: c.topic.clone(),
            message_type: c.message_type.clone(),
            message_encoding: c.encoding.clone(),
            message_count: c.count,
            supported: c.kind.is_some(),
        });
    }
    let more = order.len() - listed.len();
    Topics { listed, more }
}

fn scan(
    source: impl Read,
    options: &BagOptions,
    stop: &dyn Fn() -> bool,
) -> Result<(BTreeMap<u16, ChannelState>, bool), BagError> {
    let named: Vec<&str> = [&options.odometry_topic, &options.reference_topic, &options.imu_topic]
        .into_iter()
        .flatten()
        .map(String::as_str)
        .collect();
    let all_named = options.odometry_topic.is_some() && options.reference_topic.is_some();
    // Collect only what can be used: every usable channel when a role is left to choose.
    let wanted = move |c: &ChannelState| {
        c.kind.is_some()
            && (named.contains(&c.topic.as_str())
                || !all_named
                || (options.imu_topic.is_none() && c.kind == Some(MessageType::Imu)))
    };
    scan_guarded(source, &wanted, options, stop)
}

/// [`scan_with`] behind a net: a panic inside the `mcap` crate on a file no fuzzing has yet
/// found is this file's error, not the caller's crash (tests/hostile_bags.rs fuzzes for them).
fn scan_guarded(
    source: impl Read,
    wanted: &dyn Fn(&ChannelState) -> bool,
    options: &BagOptions,
    stop: &dyn Fn() -> bool,
) -> Result<(BTreeMap<u16, ChannelState>, bool), BagError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| scan_with(source, wanted, options, stop)))
        .unwrap_or_else(|_| Err(BagError::Mcap("the MCAP reader failed on this file".into())))
}

/// Records between two questions to the caller's `stop`.
const STOP_CHECK_RECORDS: u64 = 4096;

/// The one pass over the records, within the options' [`BagLimits`] (module docs).
fn scan_with(
    mut source: impl Read,
    wanted: &dyn Fn(&ChannelState) -> bool,
    options: &BagOptions,
    stop: &dyn Fn() -> bool,
) -> Result<(BTreeMap<u16, ChannelState>, bool), BagError> {
    let limits = options.limits;
    let record_limit = limits.record_limit();
    let mut reader = LinearReader::new_with_options(
        // CRCs are checked for chunks (cheap next to decompression), not for the whole data
        // section, which a truncated bag cannot have.
        LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_skip_end_magic(false)
            .with_record_length_limit(record_limit),
    );
    let mut schemas: BTreeMap<u16, (Arc<str>, String)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, ChannelState> = BTreeMap::new();
    let mut past_data_end = false;
    let mut truncated = false;
    let mut records = 0u64;
    let mut record_bytes = 0u64;
    let mut bytes_read = 0u64;
    let mut sample_bytes = 0usize;
    let max_record_bytes = limits.record_bytes();
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(e) => e,
            Err(::mcap::McapError::UnexpectedEof) if records > 0 => {
                truncated = true;
                break;
            }
            Err(::mcap::McapError::RecordTooLarge { len, .. }) => return Err(record_too_large(len, record_limit)),
            Err(::mcap::McapError::ChunkTooLarge(len)) => return Err(record_too_large(len, record_limit)),
            Err(e) => return Err(BagError::Mcap(e.to_string())),
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
                // At most a piece at a time, and never more than the source has left: the
                // claimed length is only a claim (module docs).
                let left = limits
                    .source_len
                    .map_or(usize::MAX, |n| usize::try_from(n.saturating_sub(bytes_read)).unwrap_or(usize::MAX));
                let want = need.min(READ_PIECE).min(left);
                if want == 0 {
                    reader.notify_read(0);
                    continue;
                }
                let buf = reader.insert(want);
                let n = read_some(&mut source, buf).map_err(|e| BagError::Mcap(format!("reading the bag: {e}")))?;
                bytes_read += n as u64;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                records += 1;
                record_bytes = record_bytes.saturating_add(data.len() as u64 + 9);
                if record_bytes > max_record_bytes {
                    return Err(BagError::Limit {
                        limit: "record_bytes",
                        message: format!(
                            "the bag's records decompress to more than {max_record_bytes} bytes \
                             ({RECORD_BYTES_PER_SOURCE_BYTE} × its size + {} MiB): a bag that compresses \
                             better than that is refused",
                            RECORD_BYTES_FLOOR >> 20
                        ),
                    });
                }
                if records.is_multiple_of(STOP_CHECK_RECORDS) && stop() {
                    return Err(BagError::Stopped);
                }
                if past_data_end {
                    continue;
                }
                if opcode == ::mcap::records::op::DATA_END {
                    past_data_end = true;
                    continue;
                }
                if opcode == ::mcap::records::op::MESSAGE {
                    // The hot path, parsed by hand: channel id (u16), sequence (u32), log and
                    // publish time (u64), then the payload.
                    if data.len() < 22 {
                        return Err(BagError::Mcap("a message record shorter than its header".into()));
                    }
                    let channel_id = u16::from_le_bytes([data[0], data[1]]);
                    let Some(channel) = channels.get_mut(&channel_id) else {
                        return Err(BagError::Mcap(format!(
                            "a message on channel {channel_id}, which has no channel record"
                        )));
                    };
                    let index = channel.count as usize;
                    channel.count += 1;
                    if channel.samples.is_some() {
                        sample_bytes = sample_bytes.saturating_add(collect(channel, index, &data[22..])?);
                        check_collected(channel, sample_bytes, options)?;
                    }
                    continue;
                }
                // Schemas and channels are read by hand too: the `mcap` crate's record parser
                // allocates a string's claimed length before it checks that the record holds it.
                match opcode {
                    ::mcap::records::op::SCHEMA => {
                        let mut f = Fields::new(data, "schema");
                        let id = f.u16()?;
                        let name = f.string()?;
                        let encoding = f.string()?;
                        schemas.insert(id, (Arc::from(name), encoding.to_owned()));
                    }
                    ::mcap::records::op::CHANNEL => {
                        let mut f = Fields::new(data, "channel");
                        let id = f.u16()?;
                        let schema_id = f.u16()?;
                        if channels.contains_key(&id) {
                            // A channel repeated (in every chunk) keeps its state and count.
                            continue;
                        }
                        let topic = f.string()?.to_owned();
                        let encoding = f.string()?.to_owned();
                        // The schema's name is shared, not copied per channel (module docs).
                        let message_type =
                            schemas.get(&schema_id).map_or_else(|| Arc::from(""), |(name, _)| name.clone());
                        let kind = if encoding == "cdr" { MessageType::from_schema_name(&message_type) } else { None };
                        let mut state = ChannelState { topic, message_type, encoding, kind, count: 0, samples: None };
                        if wanted(&state) {
                            state.samples = Some(match kind {
                                Some(MessageType::Imu) => Samples::Imu(Vec::new()),
                                Some(MessageType::NavSatFix) => Samples::Fix(Vec::new()),
                                _ => Samples::Odom(Vec::new()),
                            });
                        }
                        channels.insert(id, state);
                    }
                    _ => {}
                }
            }
        }
    }
    Ok((channels, truncated))
}

/// The fields of a schema or channel record (little-endian integers; a string is a `u32`
/// length then UTF-8), each length checked against the bytes left before it is used.
struct Fields<'a> {
    data: &'a [u8],
    pos: usize,
    record: &'static str,
}

impl<'a> Fields<'a> {
    fn new(data: &'a [u8], record: &'static str) -> Self {
        Self { data, pos: 0, record }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], BagError> {
        let bytes = self.data.get(self.pos..self.pos.saturating_add(n)).ok_or_else(|| {
            BagError::Mcap(format!("a {} record ends inside a field (byte {})", self.record, self.pos))
        })?;
        self.pos += n;
        Ok(bytes)
    }

    fn u16(&mut self) -> Result<u16, BagError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn string(&mut self) -> Result<&'a str, BagError> {
        let b = self.take(4)?;
        let len = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
        let bytes = self.take(len)?;
        std::str::from_utf8(bytes)
            .map_err(|_| BagError::Mcap(format!("a {} record has a string that is not UTF-8", self.record)))
    }
}

/// A record (or chunk) longer than the limit.
fn record_too_large(len: u64, limit: usize) -> BagError {
    BagError::Limit {
        limit: "record",
        message: format!(
            "a record claims {len} bytes, over the limit of {limit} (the larger of the file's size and {} MiB)",
            MIN_RECORD_LIMIT >> 20
        ),
    }
}

/// After a message was kept: the samples' budget, and the steps of a named odometry topic.
fn check_collected(channel: &ChannelState, sample_bytes: usize, options: &BagOptions) -> Result<(), BagError> {
    if sample_bytes > options.limits.sample_bytes {
        return Err(BagError::Limit {
            limit: "sample_bytes",
            message: format!(
                "the messages of the topics in use take more than {} bytes once reduced (at topic {:?}, \
                 message {}): the bag holds more than its size allows (16 × its size + 8 MiB); name the \
                 topics to read fewer",
                options.limits.sample_bytes, channel.topic, channel.count
            ),
        });
    }
    let is_odometry = options.odometry_topic.as_deref() == Some(channel.topic.as_str());
    if is_odometry && channel.count > options.max_steps as u64 + 1 {
        return Err(BagError::Message {
            field: "odometry_topic",
            topic: channel.topic.clone(),
            index: channel.count as usize - 1,
            message: format!("more than {} steps is over the limit", options.max_steps),
        });
    }
    Ok(())
}

/// `read` until some bytes or the end (0), retrying interruptions.
fn read_some(source: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        match source.read(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            other => return other,
        }
    }
}

/// Decode a message of a channel in use and keep its sample; the bytes kept.
fn collect(channel: &mut ChannelState, index: usize, payload: &[u8]) -> Result<usize, BagError> {
    let kind = channel.kind.expect("only known types collect");
    let decoded = decode(kind, payload).map_err(|e| BagError::Message {
        field: "topic",
        topic: channel.topic.clone(),
        index,
        message: format!("not a valid {} in CDR: {e}", channel.message_type),
    })?;
    Ok(match (decoded, channel.samples.as_mut()) {
        (Decoded::Odom(s), Some(Samples::Odom(v))) => {
            v.push(s);
            std::mem::size_of::<OdomSample>()
        }
        (Decoded::Imu(s), Some(Samples::Imu(v))) => {
            v.push(s);
            std::mem::size_of::<ImuSample>()
        }
        (Decoded::Fix(s), Some(Samples::Fix(v))) => {
            v.push(s);
            std::mem::size_of::<FixSample>()
        }
        _ => 0,
    })
}

enum Decoded {
    Odom(OdomSample),
    Imu(ImuSample),
    Fix(FixSample),
}

fn decode(kind: MessageType, payload: &[u8]) -> Result<Decoded, CdrError> {
    Ok(match kind {
        MessageType::Odometry => {
            let m = cdr::odometry(payload)?;
            let (q, c, t) = (m.pose.orientation, &m.pose_covariance, &m.twist);
            Decoded::Odom(OdomSample {
                stamp: m.stamp,
                x: m.pose.position[0],
                y: m.pose.position[1],
                yaw: yaw_from_quaternion(q[3], q[0], q[1], q[2]),
                vx: t.linear[0],
                vy: t.linear[1],
                wz: t.angular[2],
                var_vx: t.covariance[0],
                var_vy: t.covariance[7],
                var_wz: t.covariance[35],
                var_yaw: c[35],
                var_xy: Some(0.5 * (c[0] + c[7])),
            })
        }
        MessageType::TwistWithCovarianceStamped => {
            let (stamp, t) = cdr::twist_stamped(payload)?;
            Decoded::Odom(OdomSample {
                stamp,
                x: 0.0,
                y: 0.0,
                yaw: None,
                vx: t.linear[0],
                vy: t.linear[1],
                wz: t.angular[2],
                var_vx: t.covariance[0],
                var_vy: t.covariance[7],
                var_wz: t.covariance[35],
                var_yaw: 0.0,
                var_xy: None,
            })
        }
        MessageType::PoseStamped | MessageType::PoseWithCovarianceStamped => {
            let (stamp, p, cov) = cdr::pose_stamped(payload, kind == MessageType::PoseWithCovarianceStamped)?;
            let q = p.orientation;
            Decoded::Odom(OdomSample {
                stamp,
                x: p.position[0],
                y: p.position[1],
                yaw: yaw_from_quaternion(q[3], q[0], q[1], q[2]),
                vx: 0.0,
                vy: 0.0,
                wz: 0.0,
                var_vx: 0.0,
                var_vy: 0.0,
                var_wz: 0.0,
                var_yaw: cov.map_or(0.0, |c| c[35]),
                var_xy: cov.map(|c| 0.5 * (c[0] + c[7])),
            })
        }
        MessageType::Imu => {
            let m = cdr::imu(payload)?;
            let q = m.orientation;
            let known = m.orientation_covariance[0] != -1.0;
            Decoded::Imu(ImuSample {
                stamp: m.stamp,
                wz: m.angular_velocity[2],
                yaw: if known { yaw_from_quaternion(q[3], q[0], q[1], q[2]) } else { None },
            })
        }
        MessageType::NavSatFix => {
            let m = cdr::nav_sat_fix(payload)?;
            // No fix (quality 0): the receiver says so (status −1), the position is NaN (the
            // NMEA and u-blox drivers' convention during an outage), or the covariance type is
            // not one ROS defines as known (0 is COVARIANCE_TYPE_UNKNOWN, above 3 undefined).
            let usable = m.status >= 0
                && m.latitude.is_finite()
                && m.longitude.is_finite()
                && (1..=3).contains(&m.position_covariance_type);
            let quality = match m.status {
                _ if !usable => 0,
                0 => 1,
                _ => 2,
            };
            let c = m.position_covariance;
            let var_h = usable.then(|| 0.5 * (c[0] + c[4]));
            Decoded::Fix(FixSample { stamp: m.stamp, lat: m.latitude, lon: m.longitude, quality, var_h })
        }
    })
}

/// Pick the channel of a role: the named topic, else the only one of the preferred types.
fn resolve(
    channels: &BTreeMap<u16, ChannelState>,
    field: &'static str,
    name: Option<&str>,
    accepts: fn(MessageType) -> bool,
    tiers: &[fn(MessageType) -> bool],
    exclude: Option<u16>,
    required: bool,
) -> Result<Option<u16>, BagError> {
    let topics = || topic_list(channels);
    if let Some(name) = name {
        let Some((&id, c)) = channels.iter().find(|(_, c)| c.topic == name) else {
            return Err(BagError::Topics {
                field,
                message: format!("the bag has no topic {name:?}"),
                topics: topics(),
            });
        };
        return match c.kind {
            Some(kind) if accepts(kind) => Ok(Some(id)),
            Some(kind) => Err(BagError::Topics {
                field,
                message: format!("topic {name:?} is a {}, which cannot serve as {field}", kind.name()),
                topics: topics(),
            }),
            None => Err(BagError::Topics {
                field,
                message: format!(
                    "topic {name:?} has type {} ({} encoding), which driftcast cannot read; it reads {}",
                    if c.message_type.is_empty() { "(no schema)" } else { &c.message_type },
                    c.encoding,
                    MessageType::ALL.map(MessageType::name).join(", ")
                ),
                topics: topics(),
            }),
        };
    }
    for tier in tiers {
        let candidates: Vec<(&u16, &ChannelState)> = channels
            .iter()
            .filter(|(id, c)| Some(**id) != exclude && c.count > 0 && c.kind.is_some_and(|k| accepts(k) && tier(k)))
            .collect();
        match candidates.len() {
            0 => continue,
            1 => return Ok(Some(*candidates[0].0)),
            _ => {
                let names = quote_names(candidates.iter().map(|(_, c)| cut_name(&c.topic)));
                return Err(BagError::Topics {
                    field,
                    message: format!("the bag has several candidate topics ({names}): name one"),
                    topics: topics(),
                });
            }
        }
    }
    if required {
        let unsupported: Vec<String> = channels
            .values()
            .filter(|c| c.kind.is_none())
            .map(|c| {
                let kind = if c.message_type.is_empty() { "no schema".into() } else { cut_name(&c.message_type) };
                format!("{} ({kind})", cut_name(&c.topic))
            })
            .collect();
        let mut message = format!(
            "the bag has no topic of a type that can give the steps ({})",
            MessageType::ALL
                .into_iter()
                .filter(|k| k.can_be_odometry())
                .map(MessageType::name)
                .collect::<Vec<_>>()
                .join(", ")
        );
        if !unsupported.is_empty() {
            message.push_str(&format!("; unsupported: {}", quote_names(unsupported.into_iter())));
        }
        return Err(BagError::Topics { field, message, topics: topics() });
    }
    Ok(None)
}

fn convert(
    mut channels: BTreeMap<u16, ChannelState>,
    truncated: bool,
    options: &BagOptions,
) -> Result<(Trajectory, BagInfo), BagError> {
    let velocity_types: fn(MessageType) -> bool =
        |k| matches!(k, MessageType::Odometry | MessageType::TwistWithCovarianceStamped);
    let odom_id = resolve(
        &channels,
        "odometry_topic",
        options.odometry_topic.as_deref(),
        MessageType::can_be_odometry,
        &[velocity_types, MessageType::is_pose],
        None,
        true,
    )?
    .expect("required");
    let odom_kind = channels[&odom_id].kind.expect("resolved");
    let reference_id = resolve(
        &channels,
        "reference_topic",
        options.reference_topic.as_deref(),
        MessageType::can_be_reference,
        &[|k: MessageType| k == MessageType::NavSatFix, MessageType::is_pose],
        Some(odom_id),
        false,
    )?;
    if reference_id == Some(odom_id) {
        return Err(BagError::Topics {
            field: "reference_topic",
            message: "the reference must be another topic than the odometry".into(),
            topics: topic_list(&channels),
        });
    }
    // An IMU for the yaw rate: when named, or the bag's only one for a twist-only odometry.
    let imu_id = match &options.imu_topic {
        Some(_) => resolve(
            &channels,
            "imu_topic",
            options.imu_topic.as_deref(),
            |k: MessageType| k == MessageType::Imu,
            &[],
            None,
            false,
        )?,
        None if odom_kind == MessageType::TwistWithCovarianceStamped => resolve(
            &channels,
            "imu_topic",
            None,
            |k: MessageType| k == MessageType::Imu,
            &[|_: MessageType| true],
            None,
            false,
        )?,
        None => None,
    };

    let topic_of = |id: u16, channels: &BTreeMap<u16, ChannelState>| channels[&id].topic.clone();
    let info = BagInfo {
        topics: topic_list(&channels),
        odometry_topic: topic_of(odom_id, &channels),
        reference_topic: reference_id.map(|id| topic_of(id, &channels)),
        imu_topic: imu_id.map(|id| topic_of(id, &channels)),
        truncated,
    };
    let mut take = |id: u16| channels.get_mut(&id).and_then(|c| c.samples.take());
    let Some(Samples::Odom(mut odom)) = take(odom_id) else {
        unreachable!("odometry channels collect odometry samples")
    };
    let imu = match imu_id.map(&mut take) {
        Some(Some(Samples::Imu(v))) => Some(v),
        _ => None,
    };
    let reference = reference_id.and_then(&mut take);

    let field = "odometry_topic";
    let message_error =
        |index: usize, message: String| BagError::Message { field, topic: info.odometry_topic.clone(), index, message };
    // Header-stamp order; a stable sort keeps file order for equal stamps, which are refused.
    odom.sort_by_key(|s| s.stamp);
    if odom.len() < 2 {
        return Err(message_error(0, format!("need at least 2 messages to make a step, found {}", odom.len())));
    }
    let n = odom.len() - 1;
    if n > options.max_steps {
        return Err(message_error(n, format!("{n} steps is over the limit of {}", options.max_steps)));
    }
    let origin = odom[0].stamp;
    let times: Vec<f64> = odom.iter().map(|s| s.stamp.seconds_since(origin)).collect();
    if let Some(i) = (1..odom.len()).find(|&i| odom[i].stamp == odom[i - 1].stamp) {
        return Err(message_error(i, "two messages have the same header stamp".into()));
    }
    for (i, s) in odom.iter().enumerate() {
        let values = [s.x, s.y, s.vx, s.vy, s.wz, s.yaw.unwrap_or(0.0)];
        if values.iter().any(|x| !x.is_finite()) {
            return Err(message_error(i, "a pose or twist value is not finite".into()));
        }
    }

    let from_poses =
        odom_kind.is_pose() || (odom_kind == MessageType::Odometry && odom.iter().all(|s| s.vx == 0.0 && s.vy == 0.0));
    let with_orientation = odom.iter().all(|s| s.yaw.is_some());
    let mut trajectory = if from_poses {
        if !with_orientation {
            return Err(message_error(
                odom.iter().position(|s| s.yaw.is_none()).unwrap_or(0),
                "steps from poses need an orientation in every message (this one is a zero quaternion)".into(),
            ));
        }
        let poses: Vec<PlanarPose> =
            odom.iter().map(|s| PlanarPose { x: s.x, y: s.y, yaw: s.yaw.expect("checked") }).collect();
        let mut t = steps_from_poses(Format::Json, &poses).map_err(|e| message_error(0, e.message))?;
        t.reference = None;
        t
    } else {
        let mut v = Vec::with_capacity(n);
        let mut theta = Vec::with_capacity(n);
        let mut beta = Vec::with_capacity(n);
        let imu_theta = imu.as_deref().map(|imu| integrate_yaw_rate(imu, &odom, origin));
        for i in 1..odom.len() {
            let (prev, cur) = (&odom[i - 1], &odom[i]);
            let dt = times[i] - times[i - 1];
            v.push(0.5 * (prev.vx + cur.vx) * dt);
            theta.push(match (&imu_theta, prev.yaw, cur.yaw) {
                (Some(t), _, _) => t[i - 1],
                (None, Some(a), Some(b)) if with_orientation => wrap_angle(b - a),
                _ => 0.5 * (prev.wz + cur.wz) * dt,
            });
            beta.push(slip(cur.vx, cur.vy));
        }
        let initial_heading = if with_orientation {
            odom[0].yaw
        } else {
            imu.as_deref().and_then(|imu| imu.iter().find(|s| s.stamp >= origin).and_then(|s| s.yaw))
        };
        Trajectory { v, theta, beta, initial_heading, ..Default::default() }
    };

    if options.noise_from_bag {
        trajectory.sigmas = bag_sigmas(&odom, &times, from_poses, with_orientation && imu.is_none(), imu.is_some())
            .map_err(|(i, m)| message_error(i, m))?;
    }
    // Every format with a clock gives the pose times, so the time-based noise terms apply.
    trajectory.t = Some(times.clone());
    if let Some(reference) = reference {
        let field = "reference_topic";
        let topic = info.reference_topic.clone().unwrap_or_default();
        // A fix has no heading: the odometry's orientation gives it (module docs).
        let odom_headings = with_orientation.then(|| odom.iter().map(|s| s.yaw.expect("checked")).collect());
        let track = reference_track(reference, &odom, &times, odom_headings)
            .map_err(|(index, message)| BagError::Message { field, topic: topic.clone(), index, message })?;
        trajectory.reference = Some(track);
    }
    Ok((trajectory, info))
}

/// Slip of the body velocity `(vx, vy)` (y left) against the axis `v` moves along.
fn slip(vx: f64, vy: f64) -> f64 {
    if vx.hypot(vy) <= MIN_SLIP_SPEED {
        0.0
    } else if vx >= 0.0 {
        vy.atan2(vx)
    } else {
        (-vy).atan2(-vx)
    }
}

/// The IMU yaw rate, piecewise linear between samples (held outside them), integrated over each
/// odometry step.
fn integrate_yaw_rate(imu: &[ImuSample], odom: &[OdomSample], origin: Stamp) -> Vec<f64> {
    let mut imu: Vec<(f64, f64)> = imu.iter().map(|s| (s.stamp.seconds_since(origin), s.wz)).collect();
    imu.sort_by(|a, b| a.0.total_cmp(&b.0));
    let rate_at = |t: f64, j: usize| -> f64 {
        // j: first sample with time > t (or len).
        match (j.checked_sub(1).map(|k| imu[k]), imu.get(j)) {
            (Some((t0, w0)), Some(&(t1, w1))) => w0 + (w1 - w0) * (t - t0) / (t1 - t0),
            (Some((_, w)), None) | (None, Some(&(_, w))) => w,
            (None, None) => 0.0,
        }
    };
    let mut out = Vec::with_capacity(odom.len().saturating_sub(1));
    let mut j = 0;
    let times: Vec<f64> = odom.iter().map(|s| s.stamp.seconds_since(origin)).collect();
    for w in times.windows(2) {
        let (a, b) = (w[0], w[1]);
        while j < imu.len() && imu[j].0 <= a {
            j += 1;
        }
        // Trapezoids between a, the samples inside (a, b), and b.
        let (mut t_prev, mut w_prev) = (a, rate_at(a, j));
        let mut total = 0.0;
        let mut k = j;
        while k < imu.len() && imu[k].0 < b {
            let (t, w) = imu[k];
            total += 0.5 * (w_prev + w) * (t - t_prev);
            (t_prev, w_prev) = (t, w);
            k += 1;
        }
        total += 0.5 * (w_prev + rate_at(b, k)) * (b - t_prev);
        out.push(total);
    }
    out
}

/// Per-step sds from the message covariances (module docs); `Err((message index, why))`.
fn bag_sigmas(
    odom: &[OdomSample],
    times: &[f64],
    from_poses: bool,
    heading_from_orientation: bool,
    heading_from_imu: bool,
) -> Result<StepSigmas, (usize, String)> {
    if from_poses || heading_from_imu {
        return Err((
            0,
            if from_poses {
                "noise_from_bag needs twist covariances; steps from poses have none".into()
            } else {
                "noise_from_bag is not available with an IMU heading".into()
            },
        ));
    }
    let check = |i: usize, name: &str, var: f64| {
        if var.is_finite() && var >= 0.0 {
            Ok(var)
        } else {
            Err((i, format!("noise_from_bag needs the {name} covariance, which is {var} (unknown)")))
        }
    };
    let n = odom.len() - 1;
    let (mut sv, mut st, mut sb) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 1..odom.len() {
        let (prev, cur) = (&odom[i - 1], &odom[i]);
        let dt = times[i] - times[i - 1];
        sv.push(0.5 * dt * (check(i - 1, "vx", prev.var_vx)? + check(i, "vx", cur.var_vx)?).sqrt());
        st.push(if heading_from_orientation {
            (check(i - 1, "yaw", prev.var_yaw)? + check(i, "yaw", cur.var_yaw)?).sqrt()
        } else {
            0.5 * dt * (check(i - 1, "yaw rate", prev.var_wz)? + check(i, "yaw rate", cur.var_wz)?).sqrt()
        });
        let speed2 = cur.vx * cur.vx + cur.vy * cur.vy;
        sb.push(if speed2.sqrt() <= MIN_SLIP_SPEED {
            0.0
        } else {
            let (var_vx, var_vy) = (check(i, "vx", cur.var_vx)?, check(i, "vy", cur.var_vy)?);
            (cur.vx * cur.vx * var_vy + cur.vy * cur.vy * var_vx).sqrt() / speed2
        });
    }
    Ok(StepSigmas { sigma_v: Some(sv), sigma_theta: Some(st), sigma_beta: Some(sb) })
}

/// One reference point: stamp (ns), position (m), fix quality, horizontal variance, yaw.
type RefPoint = (i64, f64, f64, Option<u8>, Option<f64>, Option<f64>);

/// How far apart (ns) two fixes may be for a step between them to take a fix: 1.5 × the fix
/// period (the median interval between the reference's messages, usable or not), so that one
/// late or dropped message is not an outage but two are. `None` with fewer than two messages.
pub const FIX_GAP_PERIODS: f64 = 1.5;

fn fix_tolerance_ns(stamps: &mut [i64]) -> Option<i64> {
    stamps.sort_unstable();
    let mut intervals: Vec<i64> = stamps.windows(2).map(|w| w[1] - w[0]).filter(|&d| d > 0).collect();
    if intervals.is_empty() {
        return None;
    }
    let mid = intervals.len() / 2;
    let (_, median, _) = intervals.select_nth_unstable(mid);
    Some((FIX_GAP_PERIODS * *median as f64).round() as i64)
}

/// The reference at each odometry stamp (module docs); `odom_headings` are the odometry's
/// orientations, used when the reference has none (a fix).
fn reference_track(
    reference: Samples,
    odom: &[OdomSample],
    times: &[f64],
    odom_headings: Option<Vec<f64>>,
) -> Result<ReferenceTrack, (usize, String)> {
    let is_fix = matches!(reference, Samples::Fix(_));
    let mut tolerance_ns = None;
    let mut points: Vec<RefPoint> = match reference {
        Samples::Fix(fixes) => {
            if fixes.is_empty() {
                return Err((0, "the reference topic has no messages".into()));
            }
            tolerance_ns = fix_tolerance_ns(&mut fixes.iter().map(|f| f.stamp.nanos()).collect::<Vec<_>>());
            // Fixes flagged unusable are outages, not positions: only usable ones are kept
            // (a NaN position among them is no fix, a finite one out of range an error).
            if let Some(i) = fixes.iter().position(|f| f.quality != 0 && !(f.lat.abs() < 90.0 && f.lon.abs() <= 180.0))
            {
                return Err((i, "latitude/longitude out of range".into()));
            }
            let usable: Vec<&FixSample> = fixes.iter().filter(|f| f.quality != 0).collect();
            let scale = usable.first().map_or(1.0, |f| f.lat.to_radians().cos());
            usable
                .iter()
                .map(|f| {
                    let x = scale * EARTH_RADIUS_M * f.lon.to_radians();
                    let y = scale * EARTH_RADIUS_M * (std::f64::consts::PI * (90.0 + f.lat) / 360.0).tan().ln();
                    (f.stamp.nanos(), x, y, Some(f.quality), f.var_h, None)
                })
                .collect()
        }
        Samples::Odom(poses) => poses.iter().map(|p| (p.stamp.nanos(), p.x, p.y, None, p.var_xy, p.yaw)).collect(),
        Samples::Imu(_) => unreachable!("an IMU is never a reference"),
    };
    if points.is_empty() && !is_fix {
        return Err((0, "the reference topic has no messages".into()));
    }
    if points.is_empty() {
        // Not one usable fix: a reference without a fix anywhere (all outage), not an error.
        let n = odom.len();
        return Ok(ReferenceTrack {
            x: vec![0.0; n],
            y: vec![0.0; n],
            fix_quality: Some(vec![0; n]),
            sd: None,
            heading: odom_headings,
            t: Some(times.to_vec()),
        });
    }
    if let Some(i) = points.iter().position(|p| !(p.1.is_finite() && p.2.is_finite())) {
        return Err((i, "a reference position is not finite".into()));
    }
    points.sort_by_key(|p| p.0);
    let has_sd = points.iter().all(|p| p.4.is_some_and(|v| v.is_finite() && v >= 0.0));
    let has_quality = points.iter().all(|p| p.3.is_some());
    let has_yaw = !is_fix && points.iter().all(|p| p.5.is_some());
    let mut heading = Vec::with_capacity(if has_yaw { odom.len() } else { 0 });
    let (mut x, mut y) = (Vec::with_capacity(odom.len()), Vec::with_capacity(odom.len()));
    let mut quality = Vec::with_capacity(if has_quality { odom.len() } else { 0 });
    let mut sd = Vec::with_capacity(if has_sd { odom.len() } else { 0 });
    let near = |d: i64| tolerance_ns.is_none_or(|tol| d <= tol);
    let mut j = 0;
    for s in odom {
        let t = s.stamp.nanos();
        while j < points.len() && points[j].0 < t {
            j += 1;
        }
        // points[j] is the first at or after t. A fix is interpolated only between two usable
        // fixes at most the tolerance apart, and held past the ends only within it: a step in
        // a gap has no fix (quality 0), and its position is the nearer fix's, a placeholder.
        let (px, py, q, var, yaw) = match (j.checked_sub(1).map(|k| &points[k]), points.get(j)) {
            (_, Some(b)) if b.0 == t => (b.1, b.2, b.3, b.4, b.5),
            (Some(a), Some(b)) if near(b.0 - a.0) => {
                let w = (t - a.0) as f64 / (b.0 - a.0) as f64;
                let lerp = |u: f64, v: f64| u + (v - u) * w;
                let var = a.4.zip(b.4).map(|(u, v)| lerp(u, v));
                // The shorter way round between the two orientations.
                let yaw = a.5.zip(b.5).map(|(u, v)| wrap_angle(u + wrap_angle(v - u) * w));
                // The worse of the two fixes.
                (lerp(a.1, b.1), lerp(a.2, b.2), a.3.zip(b.3).map(|(u, v)| u.min(v)), var, yaw)
            }
            (Some(a), Some(b)) => {
                let nearer = if t - a.0 <= b.0 - t { a } else { b };
                (nearer.1, nearer.2, Some(0), nearer.4, nearer.5)
            }
            (Some(a), None) => (a.1, a.2, if near(t - a.0) { a.3 } else { Some(0) }, a.4, a.5),
            (None, Some(b)) => (b.1, b.2, if near(b.0 - t) { b.3 } else { Some(0) }, b.4, b.5),
            (None, None) => unreachable!("points is not empty"),
        };
        x.push(px);
        y.push(py);
        if has_yaw {
            heading.push(yaw.expect("checked"));
        }
        if has_quality {
            quality.push(q.unwrap_or(0));
        }
        if has_sd {
            sd.push(var.unwrap_or(0.0).max(0.0).sqrt());
        }
    }
    let (x0, y0) = (x[0], y[0]);
    x.iter_mut().for_each(|v| *v -= x0);
    y.iter_mut().for_each(|v| *v -= y0);
    Ok(ReferenceTrack {
        x,
        y,
        fix_quality: has_quality.then_some(quality),
        sd: has_sd.then_some(sd),
        heading: if has_yaw { Some(heading) } else { odom_headings },
        t: Some(times.to_vec()),
    })
}

#[cfg(test)]
mod reference_gap_tests {
    use super::*;

    fn stamp(ms: i64) -> Stamp {
        Stamp { sec: (ms / 1000) as i32, nanosec: ((ms % 1000) * 1_000_000) as u32 }
    }

    fn odom(ms: i64) -> OdomSample {
        OdomSample {
            stamp: stamp(ms),
            x: 0.0,
            y: 0.0,
            yaw: Some(0.0),
            vx: 1.0,
            vy: 0.0,
            wz: 0.0,
            var_vx: 0.0,
            var_vy: 0.0,
            var_wz: 0.0,
            var_yaw: 0.0,
            var_xy: None,
        }
    }

    /// A fix as `decode` makes it: quality 0 for an unusable one.
    fn fix(ms: i64, lon: f64, quality: u8) -> FixSample {
        FixSample { stamp: stamp(ms), lat: 49.0, lon, quality, var_h: (quality != 0).then_some(0.01) }
    }

    #[test]
    fn unusable_and_missing_fixes_are_gaps_never_bridged() {
        // Odometry every 50 ms for 2 s; fixes every 100 ms, one unusable at 500 ms (a NaN
        // position), none from 1000 to 1600 ms.
        let odometry: Vec<OdomSample> = (0..=40).map(|i| odom(50 * i)).collect();
        let times: Vec<f64> = (0..=40).map(|i| 0.05 * i as f64).collect();
        let mut fixes = Vec::new();
        for k in 0..=20 {
            let ms = 100 * k;
            if (1100..1600).contains(&ms) {
                continue;
            }
            let mut f = fix(ms, 8.4 + 1e-5 * k as f64, 1);
            if ms == 500 {
                f = FixSample { lon: f64::NAN, quality: 0, var_h: None, ..f };
            }
            fixes.push(f);
        }
        let track = reference_track(Samples::Fix(fixes), &odometry, &times, None).unwrap();
        let q = track.fix_quality.as_ref().unwrap();
        let no_fix: Vec<usize> = (0..q.len()).filter(|&i| q[i] == 0).collect();
        // 400..600 ms have only fixes 200 ms apart around them (> 1.5 × 100 ms): 450, 500, 550
        // (500 itself was the NaN fix); 1000..1600 ms: 1050..1550.
        assert_eq!(no_fix, [9, 10, 11].into_iter().chain(21..=31).collect::<Vec<_>>());
        // Interpolated between fixes 100 ms apart: 250 ms lies halfway between fixes 2 and 3.
        assert!(((track.x[5] - track.x[4]) - (track.x[6] - track.x[5])).abs() < 1e-6);
        assert!(track.x.iter().chain(&track.y).all(|v| v.is_finite()));
        assert_eq!(track.sd.as_ref().map(Vec::len), Some(41));
    }

    #[test]
    fn a_reference_without_one_usable_fix_is_all_outage() {
        let odometry: Vec<OdomSample> = (0..=4).map(|i| odom(100 * i)).collect();
        let times: Vec<f64> = (0..=4).map(|i| 0.1 * i as f64).collect();
        let fixes = (0..=4).map(|i| fix(100 * i, f64::NAN, 0)).collect();
        let track = reference_track(Samples::Fix(fixes), &odometry, &times, None).unwrap();
        assert_eq!(track.fix_quality, Some(vec![0; 5]));
        assert_eq!(track.no_fix_runs(), vec![(0, 4)]);
    }

    #[test]
    fn a_finite_position_out_of_range_is_still_an_error() {
        let odometry = vec![odom(0), odom(100)];
        let fixes = vec![fix(0, 8.4, 1), FixSample { lat: 95.0, ..fix(100, 8.4, 1) }];
        assert!(reference_track(Samples::Fix(fixes), &odometry, &[0.0, 0.1], None).is_err());
    }
}
