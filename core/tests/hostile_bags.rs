//! Bags that claim more than they hold (issue 28, findings 1–4): each is refused with an error,
//! never an abort, and reading it never has more than a bounded amount of memory allocated at
//! once. The bound is measured by this test binary's own global allocator, which tracks the
//! peak of live heap bytes of each thread, so that each case's peak is its own.

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::Ordering;

use driftcast_core::formats::mcap::{read_bag, scan_topics, BagError, BagLimits, BagOptions, MAX_LISTED_TOPICS};
use support::crafted;

struct PeakAllocator;

// Per thread: a case's peak is what its own thread allocated, whatever the other tests'
// threads (building their bombs) do meanwhile. The readers run on the calling thread.
thread_local! {
    // Signed: a thread may free what another allocated.
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for PeakAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded to the system allocator with the caller's layout.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let _ = LIVE.try_with(|live| {
                live.set(live.get().wrapping_add(layout.size() as isize));
                let _ = PEAK.try_with(|peak| peak.set(peak.get().max(live.get())));
            });
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) };
        let _ = LIVE.try_with(|live| live.set(live.get().wrapping_sub(layout.size() as isize)));
    }
}

#[global_allocator]
static ALLOCATOR: PeakAllocator = PeakAllocator;

/// Run `f` and return what it returned with the peak heap bytes its thread allocated above
/// what that thread had live when it started.
fn peak_of<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let base = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(base));
    let out = f();
    (out, PEAK.with(Cell::get).wrapping_sub(base).max(0) as usize)
}

const MIB: usize = 1 << 20;

/// What the API passes for a body of `bytes`: the source's limits, odometry named.
fn options(bytes: &[u8]) -> BagOptions {
    BagOptions {
        odometry_topic: Some("/odom".into()),
        max_steps: 5_000_000,
        limits: BagLimits::for_source(bytes.len() as u64),
        ..Default::default()
    }
}

#[test]
fn a_record_length_of_two_to_the_forty_is_refused_without_allocating_it() {
    let bag = crafted::huge_record_length();
    assert!(bag.len() <= 64, "{} bytes", bag.len());
    let (result, peak) = peak_of(|| read_bag(&bag[..], &options(&bag)));
    match result {
        Err(BagError::Limit { limit: "record", message }) => assert!(message.contains("1099511627776"), "{message}"),
        other => panic!("{other:?}"),
    }
    assert!(peak < 2 * MIB, "peak {peak} bytes");
}

#[test]
fn a_record_length_over_the_body_is_never_allocated_even_without_a_known_size() {
    // Without a known source size, the record limit is 16 MiB and the source is read in
    // pieces: the claim of 1.5 GiB is refused at once.
    let bag = crafted::large_record_claim();
    assert!(bag.len() < 256, "{} bytes", bag.len());
    let unknown = BagOptions { limits: BagLimits::default(), ..options(&bag) };
    for opts in [options(&bag), unknown] {
        let (result, peak) = peak_of(|| read_bag(&bag[..], &opts));
        assert!(matches!(result, Err(BagError::Limit { limit: "record", .. })), "{result:?}");
        assert!(peak < 2 * MIB, "peak {peak} bytes");
    }
}

#[test]
fn a_claim_within_the_record_limit_buffers_no_more_than_the_file_holds() {
    // A 10 MiB claim is under the 16 MiB floor of the record limit: the reader asks for it,
    // gets it a piece at a time, and the file ends first (a truncated bag, at most the file
    // buffered: the claim is never allocated as a whole).
    let mut bag = crafted::start();
    bag.extend(crafted::schema(1, "nav_msgs/msg/Odometry"));
    bag.extend(crafted::claim(0x04, 10 * MIB as u64, 100));
    let (result, peak) = peak_of(|| read_bag(&bag[..], &options(&bag)));
    assert!(result.is_err(), "{result:?}");
    assert!(peak < 3 * MIB, "peak {peak} bytes");
}

#[test]
fn a_huge_record_inside_a_zstd_chunk_is_refused() {
    let bag = crafted::huge_record_in_zstd_chunk();
    assert!(bag.len() < 300, "{} bytes", bag.len());
    let (result, peak) = peak_of(|| read_bag(&bag[..], &options(&bag)));
    assert!(matches!(result, Err(BagError::Limit { limit: "record", .. })), "{result:?}");
    assert!(peak < 4 * MIB, "peak {peak} bytes");
}

#[test]
fn a_zstd_bomb_on_a_topic_in_use_stops_at_the_sample_budget() {
    // 2 M identical Odometry messages (~1.4 GB of CDR) in a body of well under a megabyte.
    let bag = crafted::zstd_bomb(2_000_000, true);
    assert!(bag.len() < 1 << 20, "{} bytes", bag.len());
    let budget = BagLimits::for_source(bag.len() as u64).sample_bytes;
    let (result, peak) = peak_of(|| read_bag(&bag[..], &options(&bag)));
    match result {
        Err(BagError::Limit { limit: "sample_bytes", .. }) => {}
        other => panic!("{other:?}"),
    }
    // The samples vector doubles: at most twice the budget, plus one chunk's buffers.
    assert!(peak < 2 * budget + 32 * MIB, "peak {peak} bytes, budget {budget}");
}

#[test]
fn a_zstd_bomb_on_a_topic_not_in_use_stops_at_the_record_budget() {
    let bag = crafted::zstd_bomb(2_000_000, false);
    let (result, peak) = peak_of(|| scan_topics(&bag[..], BagLimits::for_source(bag.len() as u64), &|| false));
    match result {
        Err(BagError::Limit { limit: "record_bytes", message }) => assert!(message.contains("compresses"), "{message}"),
        other => panic!("{other:?}"),
    }
    assert!(peak < 32 * MIB, "peak {peak} bytes");
}

#[test]
fn the_odometry_step_limit_is_checked_as_messages_are_read() {
    let bag = crafted::zstd_bomb(5_000, true);
    let opts = BagOptions { max_steps: 100, ..options(&bag) };
    match read_bag(&bag[..], &opts) {
        Err(BagError::Message { field: "odometry_topic", index: 101, message, .. }) => {
            assert!(message.contains("100 steps"), "{message}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn one_schema_name_shared_by_many_channels_is_not_copied_and_the_list_is_capped() {
    // 65,535 channels sharing a 16 KiB schema name: a copy per channel would be 1 GiB.
    let bag = crafted::shared_schema_name(u16::MAX, 16 << 10);
    let limits = BagLimits::for_source(bag.len() as u64);
    let ((topics, truncated), peak) = peak_of(|| scan_topics(&bag[..], limits, &|| false).unwrap());
    assert!(!truncated);
    assert!(topics.listed.len() <= MAX_LISTED_TOPICS && !topics.listed.is_empty());
    assert_eq!(topics.listed.len() + topics.more, usize::from(u16::MAX));
    assert!(peak < 64 * MIB, "peak {peak} bytes for a {} byte bag", bag.len());

    // The 422 of an unresolvable topic lists as little, and says how many more there are.
    let (result, peak) = peak_of(|| read_bag(&bag[..], &options(&bag)));
    match result {
        Err(e @ BagError::Topics { .. }) => {
            let BagError::Topics { topics, .. } = &e else { unreachable!() };
            let text = driftcast_core::formats::mcap::describe_topics(topics);
            assert!(text.len() < 1 << 20, "{} bytes", text.len());
            assert!(text.ends_with(&format!("and {} more topics", topics.more)), "{}", &text[text.len() - 80..]);
        }
        other => panic!("{other:?}"),
    }
    assert!(peak < 64 * MIB, "peak {peak} bytes");
}

#[test]
fn a_read_stops_when_asked() {
    let bag = crafted::zstd_bomb(100_000, false);
    let asked = std::sync::atomic::AtomicUsize::new(0);
    let stop = || asked.fetch_add(1, Ordering::Relaxed) >= 2;
    let result = scan_topics(&bag[..], BagLimits::for_source(bag.len() as u64), &stop);
    assert!(matches!(result, Err(BagError::Stopped)), "{result:?}");
    assert_eq!(asked.load(Ordering::Relaxed), 3);
}

/// The bags the mutations start from: the real ones the repository ships (zstd, lz4,
/// uncompressed and truncated, an unsupported type) and the crafted ones above.
fn seeds() -> Vec<Vec<u8>> {
    let mut seeds: Vec<Vec<u8>> = [
        &include_bytes!("../../tests/data/kitti-0001.mcap")[..],
        &include_bytes!("../../tests/data/kitti-0001-lz4.mcap")[..],
        &include_bytes!("../../tests/data/kitti-0001-truncated.mcap")[..],
        &include_bytes!("../../tests/data/unsupported.mcap")[..],
    ]
    .iter()
    .map(|b| b.to_vec())
    .collect();
    seeds.extend([
        crafted::huge_record_length(),
        crafted::large_record_claim(),
        crafted::huge_record_in_zstd_chunk(),
        crafted::zstd_bomb(1_000, true),
        crafted::shared_schema_name(64, 64),
    ]);
    seeds
}

/// One change to a bag: a byte set, a little-endian `u64` written (lengths are `u64`s, so this
/// is how a length is made to lie), a range cut out or repeated, the file cut short.
#[derive(Debug, Clone)]
enum Mutation {
    Byte { at: usize, value: u8 },
    Length { at: usize, value: u64 },
    Remove { at: usize, len: usize },
    Repeat { at: usize, len: usize },
    Truncate { at: usize },
}

fn mutation() -> impl proptest::strategy::Strategy<Value = Mutation> {
    use proptest::prelude::*;
    let lengths = prop_oneof![Just(u64::MAX), Just(1u64 << 40), Just(3u64 << 29), 0u64..4096, any::<u64>()];
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(at, value)| Mutation::Byte { at, value }),
        (any::<usize>(), lengths).prop_map(|(at, value)| Mutation::Length { at, value }),
        (any::<usize>(), 1usize..64).prop_map(|(at, len)| Mutation::Remove { at, len }),
        (any::<usize>(), 1usize..256).prop_map(|(at, len)| Mutation::Repeat { at, len }),
        any::<usize>().prop_map(|at| Mutation::Truncate { at }),
    ]
}

fn apply(bag: &mut Vec<u8>, m: &Mutation) {
    if bag.is_empty() {
        return;
    }
    let n = bag.len();
    match *m {
        Mutation::Byte { at, value } => bag[at % n] = value,
        Mutation::Length { at, value } => {
            let at = at % n;
            let bytes = value.to_le_bytes();
            let end = (at + 8).min(n);
            bag[at..end].copy_from_slice(&bytes[..end - at]);
        }
        Mutation::Remove { at, len } => {
            let at = at % n;
            bag.drain(at..(at + len).min(n));
        }
        Mutation::Repeat { at, len } => {
            let at = at % n;
            let piece = bag[at..(at + len).min(n)].to_vec();
            bag.splice(at..at, piece);
        }
        Mutation::Truncate { at } => bag.truncate(at % n),
    }
}

proptest::proptest! {
    // A bounded fuzz run in every `cargo test`, with a fixed seed so that a failure is the same
    // on every machine (PROPTEST_CASES raises the count); the coverage-guided fuzz target is
    // `fuzz/` (docs/deploy.md, "Bags").
    #![proptest_config(proptest::prelude::ProptestConfig {
        cases: 1500,
        failure_persistence: None,
        rng_algorithm: proptest::test_runner::RngAlgorithm::ChaCha,
        rng_seed: proptest::test_runner::RngSeed::Fixed(28),
        ..proptest::prelude::ProptestConfig::default()
    })]

    /// A mutated bag is read or refused, never a panic, and never more than the limits' worth of
    /// memory at once (records and samples bounded by the file's size, a floor of 16 MiB).
    #[test]
    fn mutated_bags_are_read_or_refused_within_bounded_memory(
        seed in 0usize..9,
        mutations in proptest::collection::vec(mutation(), 1..6),
        named in proptest::bool::ANY,
    ) {
        let mut bag = seeds().swap_remove(seed);
        for m in &mutations {
            apply(&mut bag, m);
        }
        let limits = BagLimits::for_source(bag.len() as u64);
        let opts = BagOptions {
            odometry_topic: named.then(|| "/odom".to_owned()),
            reference_topic: named.then(|| "/gps/fix".to_owned()),
            max_steps: 100_000,
            noise_from_bag: named,
            limits,
            ..Default::default()
        };
        let bound = 2 * limits.sample_bytes + 4 * bag.len() + 48 * MIB;
        let (_, peak) = peak_of(|| read_bag(&bag[..], &opts));
        proptest::prop_assert!(peak < bound, "read_bag peak {} bytes over {}", peak, bound);
        let (_, peak) = peak_of(|| scan_topics(&bag[..], limits, &|| false));
        proptest::prop_assert!(peak < bound, "scan_topics peak {} bytes over {}", peak, bound);
    }

    /// The CDR decoders on any bytes: a message or an error, never a panic or an allocation
    /// beyond the error's text.
    #[test]
    fn cdr_decoders_take_any_bytes(payload in proptest::collection::vec(proptest::num::u8::ANY, 0..800)) {
        use driftcast_core::formats::cdr;
        let (_, peak) = peak_of(|| {
            let _ = cdr::odometry(&payload);
            let _ = cdr::twist_stamped(&payload);
            let _ = cdr::pose_stamped(&payload, true);
            let _ = cdr::pose_stamped(&payload, false);
            let _ = cdr::imu(&payload);
            let _ = cdr::nav_sat_fix(&payload);
        });
        proptest::prop_assert!(peak < 4096, "peak {}", peak);
    }
}
