//! Random streams that depend only on (seed, block, lane) — the root of determinism (docs/math.md §6).
//!
//! A Monte Carlo result must not depend on how the runs were spread over threads, or on
//! whether the job was interrupted and resumed. So no generator is ever shared: every block of
//! [`super::BLOCK_RUNS`] runs derives its own key from `(seed, block index)` with SplitMix64
//! (a bijective 64-bit mixer, so distinct blocks give distinct keys), and every lane (run) of the
//! block gets its own xoshiro128+ state from that key. The state is kept struct-of-arrays, one
//! array per 32-bit state word, so that one generator step over all lanes is a straight-line
//! loop of shifts, xors and adds that the compiler turns into 8-wide AVX2 code — the width of
//! the f32 samplers it feeds.
//!
//! xoshiro128+ (period 2¹²⁸ − 1 per lane; lanes are seeded independently) is the generator its
//! authors recommend for single-precision floats. Its lowest bits are weak (low linear
//! complexity in bits 0–2); we only ever use bits 8–31 (see `super::kernel`).

use super::BLOCK_RUNS;

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;
/// Odd multiplier that spreads consecutive block indices before mixing.
const BLOCK_SPREAD: u64 = 0xD1B5_4A32_D192_ED03;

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

/// One xoshiro128+ generator per lane of a block, struct-of-arrays.
#[derive(Clone)]
pub(crate) struct LaneRng {
    s0: [u32; BLOCK_RUNS],
    s1: [u32; BLOCK_RUNS],
    s2: [u32; BLOCK_RUNS],
    s3: [u32; BLOCK_RUNS],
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
            // Two consecutive SplitMix64 outputs are never both zero (it is a bijection of a
            // counter), so every xoshiro state is valid.
            let (a, b) = (next(), next());
            rng.s0[l] = a as u32;
            rng.s1[l] = (a >> 32) as u32;
            rng.s2[l] = b as u32;
            rng.s3[l] = (b >> 32) as u32;
        }
        rng
    }

    /// Three consecutive outputs of every lane's generator: the words of one step's three noises.
    #[inline(always)]
    pub fn fill3(&mut self, a: &mut [u32; BLOCK_RUNS], b: &mut [u32; BLOCK_RUNS], c: &mut [u32; BLOCK_RUNS]) {
        for l in 0..BLOCK_RUNS {
            let mut s = [self.s0[l], self.s1[l], self.s2[l], self.s3[l]];
            a[l] = xoshiro128plus(&mut s);
            b[l] = xoshiro128plus(&mut s);
            c[l] = xoshiro128plus(&mut s);
            self.s0[l] = s[0];
            self.s1[l] = s[1];
            self.s2[l] = s[2];
            self.s3[l] = s[3];
        }
    }
}

#[inline(always)]
fn xoshiro128plus(s: &mut [u32; 4]) -> u32 {
    let result = s[0].wrapping_add(s[3]);
    let t = s[1] << 9;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = s[3].rotate_left(11);
    result
}

/// Tag that separates the systematic-error stream from the white-noise streams.
const SYSTEMATIC_TAG: u64 = 0x7379_7374_656d_6174; // "systemat"

/// The two unit normals (z_k, z_b) of run `lane` of block `block`: the speed-scale and yaw-rate
/// bias draws, one each per run (docs/math.md §6.3). A stream of their own, so the white-noise
/// streams, and every result without systematic errors, are unchanged by them.
pub(crate) fn systematic_unit_normals(seed: u64, block: u64, lane: usize) -> (f64, f64) {
    let h1 = splitmix64(block_key(seed, block) ^ SYSTEMATIC_TAG ^ (lane as u64).wrapping_mul(GOLDEN));
    let h2 = splitmix64(h1);
    // Box–Muller in f64 on (0, 1) uniforms with 53-bit resolution.
    let u1 = ((h1 >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64);
    let u2 = ((h2 >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64);
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xoshiro_matches_reference_vector() {
        // State 1,2,3,4: first outputs of the published algorithm, transcribed independently (Python).
        let mut s = [1u32, 2, 3, 4];
        let out: Vec<u32> = (0..4).map(|_| xoshiro128plus(&mut s)).collect();
        assert_eq!(out, vec![5, 12295, 25178119, 27286542]);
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
