//! Per-step moments across runs, merged exactly and in a fixed order (docs/math.md §6).
//!
//! Each block of runs is summarised, per reported step, by its centred statistics
//! `(n, mean, M2, C)` computed two-pass over the block's lanes (the lanes are in cache, so the
//! second pass is free and there is no `Σe² − n·ē²` cancellation). Blocks are combined with
//! Chan et al.'s pairwise update, always in block-index order, so the result depends on the
//! seed and nothing else — not on threads, chunking, or a checkpoint in between.
//!
//! [`McAccumulator`] is that running merge, and it is the checkpoint: it serialises with serde,
//! and every f64 is stored as its IEEE bits (`u64`), so that a checkpoint resumes bit for bit
//! whatever JSON reader loads it (a float parser without serde_json's `float_roundtrip` may miss
//! the last ulp).

use serde::{Deserialize, Serialize};

use crate::model::Moments;

/// Centred statistics of one block of runs at every reported step. It serialises (every f64
/// as its bits, like the checkpoint), so that a block simulated by one process can be merged
/// by another: the merge order, not the place of simulation, fixes the result's bits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlockStats {
    runs: u64,
    stats: StepStats,
}

/// Struct-of-arrays statistics, one entry per reported step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StepStats {
    #[serde(with = "f64_bits")]
    mean_x: Vec<f64>,
    #[serde(with = "f64_bits")]
    mean_y: Vec<f64>,
    /// Σ (e_x − mean_x)² over the runs.
    #[serde(with = "f64_bits")]
    m2_x: Vec<f64>,
    #[serde(with = "f64_bits")]
    m2_y: Vec<f64>,
    /// Σ (e_x − mean_x)(e_y − mean_y) over the runs.
    #[serde(with = "f64_bits")]
    c_xy: Vec<f64>,
    /// The heading error ψ̃: mean, Σ (ψ̃ − mean)², and Σ (e_x − mean_x)(ψ̃ − mean), likewise y.
    /// Empty in a checkpoint written before the heading terms existed: it resumes with its
    /// position moments unchanged and no heading terms (see [`StepStats::has_heading`]).
    #[serde(default, with = "f64_bits")]
    mean_h: Vec<f64>,
    #[serde(default, with = "f64_bits")]
    m2_h: Vec<f64>,
    #[serde(default, with = "f64_bits")]
    c_xh: Vec<f64>,
    #[serde(default, with = "f64_bits")]
    c_yh: Vec<f64>,
}

impl StepStats {
    fn zeros(slots: usize) -> Self {
        Self {
            mean_x: vec![0.0; slots],
            mean_y: vec![0.0; slots],
            m2_x: vec![0.0; slots],
            m2_y: vec![0.0; slots],
            c_xy: vec![0.0; slots],
            mean_h: vec![0.0; slots],
            m2_h: vec![0.0; slots],
            c_xh: vec![0.0; slots],
            c_yh: vec![0.0; slots],
        }
    }

    fn len(&self) -> usize {
        self.mean_x.len()
    }

    /// Whether the heading columns are there (not an old checkpoint's).
    fn has_heading(&self) -> bool {
        [&self.mean_h, &self.m2_h, &self.c_xh, &self.c_yh].iter().all(|c| c.len() == self.len())
    }

    fn drop_heading(&mut self) {
        [&mut self.mean_h, &mut self.m2_h, &mut self.c_xh, &mut self.c_yh].into_iter().for_each(Vec::clear);
    }
}

impl BlockStats {
    pub(crate) fn new(runs: usize, slots: usize) -> Self {
        Self { runs: runs as u64, stats: StepStats::zeros(slots) }
    }

    /// Record reported step `slot` from the lanes' dead-reckoned positions `x, y` and headings
    /// `h` and the true ones; only the first `runs` lanes are real runs (the last block may be
    /// partial).
    ///
    /// The sums run in [`SUM_LANES`] interleaved partial sums, combined in a fixed order at the
    /// end: the compiler can vectorise that (it may not reorder one serial f64 sum), and the
    /// result is still the same on every machine. Always inlined, so that it is compiled into
    /// each copy of the kernel (AVX2 or portable) rather than once for the baseline target.
    #[inline(always)]
    pub(crate) fn record(&mut self, slot: usize, x: &[f64], y: &[f64], h: &[f64], truth: [f64; 3]) {
        let [true_x, true_y, true_h] = truth;
        let n = self.runs as usize;
        let (x, y, h) = (&x[..n], &y[..n], &h[..n]);
        // One reduction per loop: with two accumulators in one loop LLVM's SLP vectoriser packs
        // (x, y) pairs instead of four lanes of x, and shuffles every iteration.
        let inv_n = 1.0 / n as f64;
        let mx = lane_sum(x, x, |a, _| a - true_x) * inv_n;
        let my = lane_sum(y, y, |a, _| a - true_y) * inv_n;
        let s = &mut self.stats;
        s.mean_x[slot] = mx;
        s.mean_y[slot] = my;
        s.m2_x[slot] = lane_sum(x, x, |a, _| {
            let d = (a - true_x) - mx;
            d * d
        });
        s.m2_y[slot] = lane_sum(y, y, |a, _| {
            let d = (a - true_y) - my;
            d * d
        });
        s.c_xy[slot] = lane_sum(x, y, |a, b| ((a - true_x) - mx) * ((b - true_y) - my));
        // The heading error after the position sums, which it leaves untouched.
        let mh = lane_sum(h, h, |a, _| a - true_h) * inv_n;
        s.mean_h[slot] = mh;
        s.m2_h[slot] = lane_sum(h, h, |a, _| {
            let d = (a - true_h) - mh;
            d * d
        });
        s.c_xh[slot] = lane_sum(x, h, |a, b| ((a - true_x) - mx) * ((b - true_h) - mh));
        s.c_yh[slot] = lane_sum(y, h, |a, b| ((a - true_y) - my) * ((b - true_h) - mh));
    }
}

/// `Σ_l term(x_l, y_l)` as [`SUM_LANES`] interleaved partial sums folded pairwise at the end (a
/// fixed order, so the bits do not depend on the ISA; the compiler may vectorise it, which it
/// may not do with one serial f64 sum).
#[inline(always)]
fn lane_sum(x: &[f64], y: &[f64], term: impl Fn(f64, f64) -> f64) -> f64 {
    let (xc, yc) = (x.chunks_exact(SUM_LANES), y.chunks_exact(SUM_LANES));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    let mut acc = [0.0; SUM_LANES];
    for (xs, ys) in xc.zip(yc) {
        for j in 0..SUM_LANES {
            acc[j] += term(xs[j], ys[j]);
        }
    }
    for (j, (&a, &b)) in xr.iter().zip(yr).enumerate() {
        acc[j] += term(a, b);
    }
    (acc[0] + acc[2]) + (acc[1] + acc[3])
}

/// Partial sums per reduction in [`BlockStats::record`] (one AVX2 register of f64).
const SUM_LANES: usize = 4;

/// The merged state of blocks `0..blocks_done` of one Monte Carlo job: a resumable checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McAccumulator {
    /// Identifies the job (path, noise, seed, runs, sampler); resuming checks it.
    pub fingerprint: u64,
    /// Blocks merged so far; they are always a prefix `0..blocks_done`.
    pub blocks_done: u64,
    /// Runs merged so far.
    pub runs_done: u64,
    stats: StepStats,
}

impl McAccumulator {
    pub(crate) fn new(fingerprint: u64, slots: usize) -> Self {
        Self { fingerprint, blocks_done: 0, runs_done: 0, stats: StepStats::zeros(slots) }
    }

    pub(crate) fn slots(&self) -> usize {
        self.stats.len()
    }

    /// Merge `block` as the next block (`blocks_done`), as [`MonteCarloEngine::advance`] does:
    /// merging a job's blocks in block order gives the same bits wherever they were simulated.
    /// Refuses a block of another shape (the number of reported steps).
    ///
    /// [`MonteCarloEngine::advance`]: super::MonteCarloEngine::advance
    pub fn merge_block(&mut self, block: &BlockStats) -> Result<(), super::McError> {
        if block.stats.len() != self.stats.len() {
            return Err(super::McError::CheckpointMismatch);
        }
        self.merge_next(block);
        Ok(())
    }

    /// Merge the next block (Chan, Golub & LeVeque's pairwise update, per reported step).
    pub(crate) fn merge_next(&mut self, block: &BlockStats) {
        let (na, nb) = (self.runs_done as f64, block.runs as f64);
        let n = na + nb;
        let weight = nb / n;
        let cross = na * nb / n;
        let (a, b) = (&mut self.stats, &block.stats);
        let heading = a.has_heading() && b.has_heading();
        for i in 0..a.len() {
            let dx = b.mean_x[i] - a.mean_x[i];
            let dy = b.mean_y[i] - a.mean_y[i];
            a.mean_x[i] += dx * weight;
            a.mean_y[i] += dy * weight;
            a.m2_x[i] += b.m2_x[i] + dx * dx * cross;
            a.m2_y[i] += b.m2_y[i] + dy * dy * cross;
            a.c_xy[i] += b.c_xy[i] + dx * dy * cross;
            if heading {
                let dh = b.mean_h[i] - a.mean_h[i];
                a.mean_h[i] += dh * weight;
                a.m2_h[i] += b.m2_h[i] + dh * dh * cross;
                a.c_xh[i] += b.c_xh[i] + dx * dh * cross;
                a.c_yh[i] += b.c_yh[i] + dy * dh * cross;
            }
        }
        if !heading {
            a.drop_heading();
        }
        self.runs_done += block.runs;
        self.blocks_done += 1;
    }

    /// Mean and unbiased (n − 1) variances and covariances at reported slot `slot`; the heading
    /// terms unless the checkpoint predates them.
    pub fn moments(&self, slot: usize) -> Moments {
        let s = &self.stats;
        let dof = self.runs_done.saturating_sub(1).max(1) as f64;
        let heading =
            s.has_heading().then(|| [s.mean_h[slot], s.m2_h[slot] / dof, s.c_xh[slot] / dof, s.c_yh[slot] / dof]);
        Moments {
            mean_x: s.mean_x[slot],
            mean_y: s.mean_y[slot],
            var_x: s.m2_x[slot] / dof,
            var_y: s.m2_y[slot] / dof,
            cov_xy: Some(s.c_xy[slot] / dof),
            ..Moments::default()
        }
        .with_heading(heading)
    }
}
/// Serialise `Vec<f64>` as the IEEE bit patterns, so a JSON round trip is exact.
pub(super) mod f64_bits {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(values: &[f64], s: S) -> Result<S::Ok, S::Error> {
        let bits: Vec<u64> = values.iter().map(|v| v.to_bits()).collect();
        bits.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<u64>::deserialize(d)?.into_iter().map(f64::from_bits).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block_of(xs: &[f64], ys: &[f64]) -> BlockStats {
        let mut b = BlockStats::new(xs.len(), 1);
        let hs: Vec<f64> = xs.iter().zip(ys).map(|(x, y)| 0.3 * x - 0.1 * y * y).collect();
        b.record(0, xs, ys, &hs, [1.0, -2.0, 0.5]);
        b
    }

    #[test]
    fn chan_merge_equals_one_pass_over_all_runs() {
        let xs: Vec<f64> = (0..37).map(|i| 1.0 + (i as f64 * 0.37).sin()).collect();
        let ys: Vec<f64> = (0..37).map(|i| -2.0 + (i as f64 * 0.11).cos() * 0.5).collect();
        let mut acc = McAccumulator::new(0, 1);
        for (cx, cy) in xs.chunks(10).zip(ys.chunks(10)) {
            acc.merge_next(&block_of(cx, cy));
        }
        let whole = {
            let mut a = McAccumulator::new(0, 1);
            a.merge_next(&block_of(&xs, &ys));
            a.moments(0)
        };
        let m = acc.moments(0);
        for (a, b) in [
            (m.mean_x, whole.mean_x),
            (m.mean_y, whole.mean_y),
            (m.var_x, whole.var_x),
            (m.var_y, whole.var_y),
            (m.cov_xy.unwrap(), whole.cov_xy.unwrap()),
            (m.mean_heading.unwrap(), whole.mean_heading.unwrap()),
            (m.var_heading.unwrap(), whole.var_heading.unwrap()),
            (m.cov_x_heading.unwrap(), whole.cov_x_heading.unwrap()),
            (m.cov_y_heading.unwrap(), whole.cov_y_heading.unwrap()),
        ] {
            assert!((a - b).abs() < 1e-14, "{a} vs {b}");
        }
        assert_eq!(acc.runs_done, 37);
        assert_eq!(acc.blocks_done, 4);
    }

    /// A checkpoint written before the heading terms resumes with its position moments and no
    /// heading terms, also after merging a new block.
    #[test]
    fn a_checkpoint_without_heading_columns_resumes_without_heading_terms() {
        let mut acc = McAccumulator::new(7, 1);
        acc.merge_next(&block_of(&[1.0, 2.0, 4.0], &[0.0, 1.0, -1.0]));
        let mut json: serde_json::Value = serde_json::to_value(&acc).unwrap();
        for key in ["mean_h", "m2_h", "c_xh", "c_yh"] {
            json["stats"].as_object_mut().unwrap().remove(key);
        }
        let mut old: McAccumulator = serde_json::from_value(json).unwrap();
        let want = Moments {
            mean_heading: None,
            var_heading: None,
            cov_x_heading: None,
            cov_y_heading: None,
            ..acc.moments(0)
        };
        assert_eq!(old.moments(0), want);
        old.merge_next(&block_of(&[3.0], &[2.0]));
        acc.merge_next(&block_of(&[3.0], &[2.0]));
        assert_eq!(old.moments(0).heading(), None);
        assert_eq!(old.moments(0).to_array(), acc.moments(0).to_array());
    }

    #[test]
    #[allow(clippy::excessive_precision)] // 2.2250738585072011e-308: a classic parser trap, verbatim
    fn json_round_trip_is_bit_exact() {
        // Values whose shortest decimal form is long or awkward.
        let awkward =
            [0.1 + 0.2, 1.0 / 3.0, f64::MIN_POSITIVE, 5e-324, -1.7976931348623157e308, 2.2250738585072011e-308];
        let mut acc = McAccumulator::new(42, awkward.len());
        acc.stats.mean_x.copy_from_slice(&awkward);
        acc.stats.c_xy.copy_from_slice(&awkward);
        let back: McAccumulator = serde_json::from_str(&serde_json::to_string(&acc).unwrap()).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.stats.mean_x), bits(&awkward));
        assert_eq!(bits(&back.stats.c_xy), bits(&awkward));
        assert_eq!(back, acc);
    }
}
