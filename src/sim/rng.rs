//! Random streams that depend only on (seed, block, lane) — the root of determinism (spec §6).
//!
//! A Monte Carlo result must not depend on how the runs were spread over threads, or on
//! whether the job was interrupted and resumed. So no generator is ever shared: every block of
//! [`super::BLOCK_RUNS`] runs derives its own key from `(seed, block index)` with SplitMix64
//! (a bijective 64-bit mixer, so distinct blocks give distinct keys), and every lane (run) of the
//! block gets its own xoshiro256+ state from that key. The state is kept struct-of-arrays, one
//! array per state word, so that one generator step over all lanes is a straight-line loop of
//! shifts, xors and adds that the compiler turns into 4-wide AVX2 code.
//!
//! xoshiro256+ has weak lowest bits (linear complexity in bits 0–2); we only ever use bits
//! 11–63 (see [`unit_open_closed`], [`unit_closed_open`], and the Laplace sign bit).

use super::BLOCK_RUNS;

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;
/// Odd multiplier that spreads consecutive block indices before mixing.
const BLOCK_SPREAD: u64 = 0xD1B5_4A32_D192_ED03;
const ONE_BITS: u64 = 0x3FF0_0000_0000_0000;

/// The SplitMix64 finaliser: a bijection on u64 with good avalanche.
#[inline]
pub(crate) const fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(GOLDEN);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The key of block `block` of a job seeded with `seed`.
#[inline]
pub(crate) fn block_key(seed: u64, block: u64) -> u64 {
    splitmix64(splitmix64(seed) ^ block.wrapping_mul(BLOCK_SPREAD))
}

/// A 64-bit word to a uniform in (0, 1] on a 2⁻⁵² grid (never 0, so its log is finite).
#[inline(always)]
pub(crate) fn unit_open_closed(x: u64) -> f64 {
    2.0 - f64::from_bits((x >> 12) | ONE_BITS)
}

/// A 64-bit word to a uniform in [0, 1) on a 2⁻⁵² grid.
#[inline(always)]
pub(crate) fn unit_closed_open(x: u64) -> f64 {
    f64::from_bits((x >> 12) | ONE_BITS) - 1.0
}

/// One xoshiro256+ generator per lane of a block, struct-of-arrays.
#[derive(Clone)]
pub(crate) struct LaneRng {
    s0: [u64; BLOCK_RUNS],
    s1: [u64; BLOCK_RUNS],
    s2: [u64; BLOCK_RUNS],
    s3: [u64; BLOCK_RUNS],
}

impl LaneRng {
    /// The generators of block `block`; lane l's stream does not depend on the number of runs.
    pub fn for_block(seed: u64, block: u64) -> Box<Self> {
        let mut rng =
            Box::new(Self { s0: [0; BLOCK_RUNS], s1: [0; BLOCK_RUNS], s2: [0; BLOCK_RUNS], s3: [0; BLOCK_RUNS] });
        let mut counter = block_key(seed, block);
        let mut next = || {
            counter = counter.wrapping_add(GOLDEN);
            splitmix64(counter)
        };
        for l in 0..BLOCK_RUNS {
            // Four consecutive SplitMix64 outputs are never all zero (it is a bijection of a
            // counter), so every xoshiro state is valid.
            rng.s0[l] = next();
            rng.s1[l] = next();
            rng.s2[l] = next();
            rng.s3[l] = next();
        }
        rng
    }

    /// Three consecutive outputs of every lane's generator: the words of one step's three noises.
    #[inline(always)]
    pub fn fill3(&mut self, a: &mut [u64; BLOCK_RUNS], b: &mut [u64; BLOCK_RUNS], c: &mut [u64; BLOCK_RUNS]) {
        for l in 0..BLOCK_RUNS {
            let mut s = [self.s0[l], self.s1[l], self.s2[l], self.s3[l]];
            a[l] = xoshiro256plus(&mut s);
            b[l] = xoshiro256plus(&mut s);
            c[l] = xoshiro256plus(&mut s);
            self.s0[l] = s[0];
            self.s1[l] = s[1];
            self.s2[l] = s[2];
            self.s3[l] = s[3];
        }
    }
}

#[inline(always)]
fn xoshiro256plus(s: &mut [u64; 4]) -> u64 {
    let result = s[0].wrapping_add(s[3]);
    let t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = s[3].rotate_left(45);
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xoshiro_matches_reference_vector() {
        // State 1,2,3,4: first outputs of the published algorithm, transcribed independently (Python).
        let mut s = [1u64, 2, 3, 4];
        let out: Vec<u64> = (0..3).map(|_| xoshiro256plus(&mut s)).collect();
        assert_eq!(out, vec![5, 211106232532999, 211106635186183]);
    }

    #[test]
    fn unit_conversions_stay_in_range() {
        for x in [0u64, 1, u64::MAX, 1 << 12, (1 << 12) - 1] {
            let a = unit_open_closed(x);
            let b = unit_closed_open(x);
            assert!(a > 0.0 && a <= 1.0, "{x}: {a}");
            assert!((0.0..1.0).contains(&b), "{x}: {b}");
        }
    }

    #[test]
    fn blocks_get_distinct_streams() {
        let a = LaneRng::for_block(7, 0);
        let b = LaneRng::for_block(7, 1);
        let c = LaneRng::for_block(8, 0);
        assert_ne!(a.s0[0], b.s0[0]);
        assert_ne!(a.s0[0], c.s0[0]);
        assert_ne!(a.s0[0], a.s0[1]);
    }
}
