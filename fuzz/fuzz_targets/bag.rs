//! Any bytes as a bag body, as the API reads one (the limits of a body of that size), with the
//! topics named and left to choose, and as each CDR message type. A panic, an abort, or (run
//! with `-malloc_limit_mb`) one allocation over the limit is a finding.
#![no_main]

use driftcast_core::formats::cdr;
use driftcast_core::formats::mcap::{read_bag, scan_topics, BagLimits, BagOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = BagLimits::for_source(data.len() as u64);
    let named = BagOptions {
        odometry_topic: Some("/odom".into()),
        reference_topic: Some("/gps/fix".into()),
        noise_from_bag: true,
        max_steps: 100_000,
        limits,
        ..Default::default()
    };
    let unnamed = BagOptions { max_steps: 100_000, limits, ..Default::default() };
    let _ = read_bag(data, &named);
    let _ = read_bag(data, &unnamed);
    let _ = scan_topics(data, limits, &|| false);
    let _ = cdr::odometry(data);
    let _ = cdr::twist_stamped(data);
    let _ = cdr::pose_stamped(data, true);
    let _ = cdr::imu(data);
    let _ = cdr::nav_sat_fix(data);
});
