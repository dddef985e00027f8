//! Hostile MCAP files built byte by byte: the inputs of issue 28's findings 1–4 (a record length
//! of 2⁴⁰, a 1.5 GiB record claim, the same inside a zstd chunk, a zstd bomb of identical
//! messages, one schema name shared by 65,535 channels). Written from the MCAP specification's
//! record layouts (opcode `u8`, length `u64` LE, then the fields; strings and byte arrays are a
//! `u32` length then the bytes), not with the `mcap` crate's writer, which would refuse to write
//! most of them. Also the seed corpus of the fuzz target (`fuzz/`, `cargo run --bin seeds`).
#![allow(dead_code)]

use std::io::Write;

/// The magic that starts and ends an MCAP file.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

const OP_HEADER: u8 = 0x01;
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;

fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// One record: opcode, the content's length, the content.
pub fn record(op: u8, content: &[u8]) -> Vec<u8> {
    let mut out = vec![op];
    out.extend_from_slice(&(content.len() as u64).to_le_bytes());
    out.extend_from_slice(content);
    out
}

/// The start magic and a header record (profile `ros2`).
pub fn start() -> Vec<u8> {
    let mut content = Vec::new();
    string(&mut content, "ros2");
    string(&mut content, "crafted");
    let mut out = MAGIC.to_vec();
    out.extend(record(OP_HEADER, &content));
    out
}

/// Data end, an empty footer and the end magic.
pub fn finish(out: &mut Vec<u8>) {
    out.extend(record(OP_DATA_END, &0u32.to_le_bytes()));
    out.extend(record(OP_FOOTER, &[0u8; 20]));
    out.extend_from_slice(MAGIC);
}

pub fn schema(id: u16, name: &str) -> Vec<u8> {
    let mut c = id.to_le_bytes().to_vec();
    string(&mut c, name);
    string(&mut c, "ros2msg");
    c.extend_from_slice(&0u32.to_le_bytes());
    record(OP_SCHEMA, &c)
}

pub fn channel(id: u16, schema_id: u16, topic: &str) -> Vec<u8> {
    let mut c = id.to_le_bytes().to_vec();
    c.extend_from_slice(&schema_id.to_le_bytes());
    string(&mut c, topic);
    string(&mut c, "cdr");
    c.extend_from_slice(&0u32.to_le_bytes());
    record(OP_CHANNEL, &c)
}

pub fn message(channel_id: u16, sequence: u32, time_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut c = channel_id.to_le_bytes().to_vec();
    c.extend_from_slice(&sequence.to_le_bytes());
    c.extend_from_slice(&time_ns.to_le_bytes());
    c.extend_from_slice(&time_ns.to_le_bytes());
    c.extend_from_slice(payload);
    record(OP_MESSAGE, &c)
}

/// A chunk of `records` (already compressed when `compression` is `zstd`), declaring
/// `uncompressed_size`; CRC 0 (not checked).
pub fn chunk(compression: &str, uncompressed_size: u64, records: &[u8]) -> Vec<u8> {
    let mut c = Vec::new();
    c.extend_from_slice(&0u64.to_le_bytes());
    c.extend_from_slice(&u64::MAX.to_le_bytes());
    c.extend_from_slice(&uncompressed_size.to_le_bytes());
    c.extend_from_slice(&0u32.to_le_bytes());
    string(&mut c, compression);
    c.extend_from_slice(&(records.len() as u64).to_le_bytes());
    c.extend_from_slice(records);
    record(OP_CHUNK, &c)
}

/// A record header that claims `len` bytes, followed by `follow` bytes of nothing.
pub fn claim(op: u8, len: u64, follow: usize) -> Vec<u8> {
    let mut out = vec![op];
    out.extend_from_slice(&len.to_le_bytes());
    out.extend(std::iter::repeat_n(0u8, follow));
    out
}

/// Finding 1: a record length field of 2⁴⁰ in a file of about 60 bytes.
pub fn huge_record_length() -> Vec<u8> {
    let mut out = start();
    out.extend(claim(OP_SCHEMA, 1 << 40, 16));
    out
}

/// Finding 2: a 1.5 GiB message claim after a schema and channel (about 220 bytes).
pub fn large_record_claim() -> Vec<u8> {
    let mut out = start();
    out.extend(schema(1, "nav_msgs/msg/Odometry"));
    out.extend(channel(1, 1, "/odom"));
    out.extend(claim(OP_MESSAGE, 3 << 29, 64));
    out
}

/// Finding 1 inside a zstd chunk: the chunk's records claim 2⁴⁰ bytes after decompression.
pub fn huge_record_in_zstd_chunk() -> Vec<u8> {
    let inner = claim(OP_MESSAGE, 1 << 40, 32);
    let compressed = zstd::encode_all(&inner[..], 3).expect("zstd");
    let mut out = start();
    out.extend(chunk("zstd", 1 << 40, &compressed));
    finish(&mut out);
    out
}

/// Finding 3: `messages` identical messages on `/odom` in one zstd chunk (10 M of them compress
/// to well under 1 MB). `collected`: the channel is an Odometry (kept), else an unknown type.
pub fn zstd_bomb(messages: usize, collected: bool) -> Vec<u8> {
    let payload = odometry_payload();
    let one = message(1, 0, 1_000, &payload);
    let mut encoder = zstd::Encoder::new(Vec::new(), 3).expect("zstd");
    let mut uncompressed = 0u64;
    let mut records = schema(1, if collected { "nav_msgs/msg/Odometry" } else { "custom_msgs/msg/Blob" });
    records.extend(channel(1, 1, "/odom"));
    encoder.write_all(&records).expect("zstd");
    uncompressed += records.len() as u64;
    for _ in 0..messages {
        encoder.write_all(&one).expect("zstd");
        uncompressed += one.len() as u64;
    }
    let compressed = encoder.finish().expect("zstd");
    let mut out = start();
    out.extend(chunk("zstd", uncompressed, &compressed));
    finish(&mut out);
    out
}

/// Finding 4: one schema whose name is `name_bytes` long, shared by `channels` channels.
pub fn shared_schema_name(channels: u16, name_bytes: usize) -> Vec<u8> {
    let name = format!("pkg/msg/{}", "N".repeat(name_bytes));
    let mut out = start();
    out.extend(schema(1, &name));
    for id in 0..channels {
        out.extend(channel(id, 1, &format!("/t{id}")));
    }
    finish(&mut out);
    out
}

/// A little-endian CDR `nav_msgs/msg/Odometry` at rest with an identity orientation.
pub fn odometry_payload() -> Vec<u8> {
    let mut p = vec![0, 1, 0, 0];
    let align = |p: &mut Vec<u8>, n: usize| {
        while !(p.len() - 4).is_multiple_of(n) {
            p.push(0);
        }
    };
    // header: stamp (sec i32, nanosec u32), frame_id
    p.extend_from_slice(&1i32.to_le_bytes());
    p.extend_from_slice(&0u32.to_le_bytes());
    p.extend_from_slice(&4u32.to_le_bytes());
    p.extend_from_slice(b"map\0");
    // child_frame_id
    align(&mut p, 4);
    p.extend_from_slice(&5u32.to_le_bytes());
    p.extend_from_slice(b"base\0");
    align(&mut p, 8);
    // pose: position (3), orientation (4: x, y, z, w), covariance (36); twist: 6 + 36
    let mut values = vec![0.0f64; 3 + 4 + 36 + 6 + 36];
    values[6] = 1.0;
    for v in values {
        p.extend_from_slice(&v.to_le_bytes());
    }
    p
}
