//! MCAP parse speed: build a big bag from the shipped test bag, then time `formats::mcap::read_bag`
//! over it on one core, streaming from disk.
//!
//! ```text
//! cargo run --release --example mcap_bench -- [--mb 1024] [--compression none|zstd|lz4] [--path FILE]
//! ```
//!
//! `--mb` counts the message bytes written (uncompressed), so a zstd file is much smaller on disk;
//! MB/s is of the file's bytes. The big bag repeats `tests/data/kitti-0001.mcap`'s messages (all four topics), shifting each
//! copy's header stamps and log times past the previous one so that the odometry stays strictly
//! increasing. Reported: MB/s of file bytes per wall second and per CPU second of the reading
//! thread, and the process's peak RSS (VmHWM) before and after the read.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::time::Instant;

use driftcast::formats::mcap::{read_bag, BagOptions};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

/// Peak resident set (kB) from /proc/self/status.
fn peak_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l[6..].trim().trim_end_matches(" kB").trim().parse().unwrap_or(0))
        })
        .unwrap_or(0)
}

/// CPU time of this thread (ns), from the scheduler's accounting.
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

fn main() {
    let mb: u64 = arg("--mb").map_or(1024, |s| s.parse().expect("--mb"));
    let compression = arg("--compression").unwrap_or_else(|| "none".into());
    let path = arg("--path").unwrap_or_else(|| format!("/var/tmp/driftcast-bench-{compression}.mcap"));
    let source = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/kitti-0001.mcap")).unwrap();
    let stream = mcap::MessageStream::new(&source).unwrap();
    let messages: Vec<mcap::Message> = stream.map(|m| m.unwrap()).collect();
    let span_ns =
        messages.iter().map(|m| m.log_time).max().unwrap() - messages.iter().map(|m| m.log_time).min().unwrap();
    let shift_s = span_ns / 1_000_000_000 + 1;

    let target = mb * 1024 * 1024;
    let made = std::fs::metadata(&path).map(|m| m.len() >= target).unwrap_or(false);
    if !made {
        let t = Instant::now();
        let file = BufWriter::new(std::fs::File::create(&path).unwrap());
        let options = mcap::WriteOptions::new().compression(match compression.as_str() {
            "zstd" => Some(mcap::Compression::Zstd),
            "lz4" => Some(mcap::Compression::Lz4),
            _ => None,
        });
        let mut w = options.create(file).unwrap();
        let mut channels = BTreeMap::new();
        for m in &messages {
            let c = &m.channel;
            channels.entry(c.id).or_insert_with(|| {
                let s = c.schema.as_ref().unwrap();
                let sid = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
                w.add_channel(sid, &c.topic, &c.message_encoding, &c.metadata).unwrap()
            });
        }
        let mut copy = 0u64;
        let mut written = 0u64;
        let mut data = Vec::new();
        while written < target {
            for m in &messages {
                data.clear();
                data.extend_from_slice(&m.data);
                // CDR: 4-byte encapsulation, then header.stamp.sec (i32, little-endian).
                let sec = i32::from_le_bytes(data[4..8].try_into().unwrap()) + (copy * shift_s) as i32;
                data[4..8].copy_from_slice(&sec.to_le_bytes());
                let time = m.log_time + copy * shift_s * 1_000_000_000;
                let header = mcap::records::MessageHeader {
                    channel_id: channels[&m.channel.id],
                    sequence: 0,
                    log_time: time,
                    publish_time: time,
                };
                w.write_to_known_channel(&header, &data).unwrap();
                written += data.len() as u64 + 31;
            }
            copy += 1;
        }
        w.finish().unwrap();
        drop(w);
        eprintln!("wrote {path} ({copy} copies) in {:.1} s", t.elapsed().as_secs_f64());
    }
    let bytes = std::fs::metadata(&path).unwrap().len();
    let rss_before = peak_rss_kb();
    let options = BagOptions {
        odometry_topic: Some("/odom".into()),
        reference_topic: Some("/gps/fix".into()),
        imu_topic: None,
        noise_from_bag: false,
        max_steps: usize::MAX,
        ..Default::default()
    };
    let (cpu0, t0) = (thread_cpu_ns(), Instant::now());
    let file = std::io::BufReader::with_capacity(1 << 20, std::fs::File::open(&path).unwrap());
    let (trajectory, info) = read_bag(file, &options).unwrap();
    let (wall, cpu) = (t0.elapsed().as_secs_f64(), (thread_cpu_ns() - cpu0) as f64 * 1e-9);
    let mb = bytes as f64 / 1e6;
    println!(
        "{path}: {mb:.0} MB ({compression}), {} steps, truncated {}: {:.2} s wall = {:.0} MB/s, {:.2} s CPU = {:.0} MB/CPU-s; \
         peak RSS {} MB before the read, {} MB after ({} MB of it the trajectory's {} steps)",
        trajectory.len(),
        info.truncated,
        wall,
        mb / wall,
        cpu,
        mb / cpu,
        rss_before / 1024,
        peak_rss_kb() / 1024,
        // v, theta, beta and t per step; x, y, sd, heading, t and the fix quality per reference point.
        (trajectory.len() * 8 * 4 + trajectory.reference.as_ref().map_or(0, |r| r.x.len() * (8 * 5 + 1))) / 1_000_000,
        trajectory.len()
    );
}
