//! `docs/accuracy.md`: the paper's sigmas against calibrated noise on KITTI OXTS drives, each
//! drive tested only with noise fitted on other drives, in three splits (issue 23):
//!
//! * leave one recording day out (no drive tested with noise fitted on its own day);
//! * train on the 2011_09_26 drives of at least 200 frames, test on every other day;
//! * leave one drive out.
//!
//! In each fold both variants ([`variants`]: white noise per step, and the systematic terms) are
//! calibrated on the training drives (window lengths of [`CalibrationOptions::default`], every
//! window scored) and the one with the smaller AIC (`2k − 2 ln L`, the training likelihood with
//! its terms counted) is the fold's *selected* noise: the choice is made without the test drives.
//! The test drives' windows (every length, a start every 5 s, every window with a fix at both
//! ends) are scored with the exact model under each noise and pooled per (split, noise, length)
//! into one [`LengthReport`], whose bootstrap clusters are the test drives. The verdict at each
//! length is the worst split's ([`worst_split`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::calibrate::{calibrate, default_fit, systematic_fit, CalibrationOptions, CalibrationResult};
use super::evaluate::{
    length_report, p_value, percent_with_interval, skip_name, window_scores, LengthReport, WindowScore,
};
use super::stats::{BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED};
use super::windows::{cut_windows, Drive, SkipReason, WindowOptions};
use crate::formats::{self, Format};
use crate::model::ModelKind;
use crate::predict::NoiseSpec;

/// The KITTI recording day of a drive name (`2011_09_26_drive_0001_sync` → `2011_09_26`).
pub fn recording_day(name: &str) -> String {
    name.get(..10).unwrap_or(name).to_string()
}

/// Read every KITTI OXTS drive under `dir`: drive folders (`<drive>/oxts/`) and concatenated
/// pairs (`<drive>.oxts.txt` + `<drive>.timestamps.txt`), by name, each drive once.
pub fn load_kitti_drives(dir: &Path) -> Result<Vec<Drive>, String> {
    let mut by_name = BTreeMap::new();
    let entries = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut paths: Vec<_> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for path in paths {
        let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let (name, trajectory) = if path.join("oxts").is_dir() {
            (file_name.clone(), formats::kitti_oxts::read_drive_dir(&path).map_err(|e| e.to_string())?)
        } else if let Some(name) = file_name.strip_suffix(".oxts.txt") {
            let read = |p: &Path| std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()));
            let stamps = read(&path.with_file_name(format!("{name}.timestamps.txt")))?;
            (
                name.to_string(),
                formats::parse_text(Format::KittiOxts, &read(&path)?, Some(&stamps)).map_err(|e| e.to_string())?,
            )
        } else {
            continue;
        };
        if let std::collections::btree_map::Entry::Vacant(slot) = by_name.entry(name.clone()) {
            slot.insert(Drive::from_trajectory(name.clone(), trajectory, None, &name).map_err(|e| e.to_string())?);
        }
    }
    Ok(by_name.into_values().collect())
}

/// One calibration variant: a name and the terms it fits.
#[derive(Debug, Clone)]
pub struct Variant {
    pub name: String,
    pub fit: Vec<String>,
}

/// The variants each fold chooses between: the default fit (white noise per step) and the fit
/// with the systematic terms.
pub fn variants() -> Vec<Variant> {
    vec![
        Variant { name: "white noise".into(), fit: default_fit() },
        Variant { name: "systematic terms".into(), fit: systematic_fit() },
    ]
}

/// The noise the report's main rows use: in each fold, the variant with the smaller AIC on the
/// training drives.
pub const SELECTED: &str = "selected in fold";

/// The noise names scored, in the order the tables show them.
pub fn noise_names() -> Vec<String> {
    let mut names = vec![SELECTED.to_string(), "paper sigmas".to_string()];
    names.extend(variants().into_iter().map(|v| v.name));
    names
}

/// How the drives are split into training and test drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SplitKind {
    /// Each recording day is tested with noise fitted on the other days.
    LeaveOneDayOut,
    /// Fitted on the 2011_09_26 drives of at least [`MIN_TRAIN_FRAMES`] frames, tested on the
    /// drives of every other day.
    TrainOnFirstDay,
    /// Each drive is tested with noise fitted on all the others.
    LeaveOneDriveOut,
}

/// The day [`SplitKind::TrainOnFirstDay`] trains on.
pub const TRAIN_DAY: &str = "2011_09_26";

/// The shortest training drive of [`SplitKind::TrainOnFirstDay`] (frames: steps + 1).
pub const MIN_TRAIN_FRAMES: usize = 200;

impl SplitKind {
    pub const ALL: [SplitKind; 3] = [Self::LeaveOneDayOut, Self::TrainOnFirstDay, Self::LeaveOneDriveOut];

    pub fn name(self) -> &'static str {
        match self {
            Self::LeaveOneDayOut => "leave one recording day out",
            Self::TrainOnFirstDay => "train on 2011_09_26 (≥ 200 frames), test on the other days",
            Self::LeaveOneDriveOut => "leave one drive out",
        }
    }

    /// The folds: (name, training drive indices, test drive indices).
    pub fn folds(self, drives: &[Drive]) -> Vec<(String, Vec<usize>, Vec<usize>)> {
        let all: Vec<usize> = (0..drives.len()).collect();
        let day = |i: usize| recording_day(&drives[i].name);
        match self {
            Self::LeaveOneDayOut => {
                let days: std::collections::BTreeSet<String> = all.iter().map(|&i| day(i)).collect();
                days.into_iter()
                    .map(|d| {
                        let (test, train): (Vec<usize>, Vec<usize>) = all.iter().partition(|&&i| day(i) == d);
                        (d, train, test)
                    })
                    .collect()
            }
            Self::TrainOnFirstDay => {
                let train: Vec<usize> = all
                    .iter()
                    .copied()
                    .filter(|&i| day(i) == TRAIN_DAY && drives[i].trajectory.len() + 1 >= MIN_TRAIN_FRAMES)
                    .collect();
                let test: Vec<usize> = all.iter().copied().filter(|&i| day(i) != TRAIN_DAY).collect();
                vec![(TRAIN_DAY.to_string(), train, test)]
            }
            Self::LeaveOneDriveOut => all
                .iter()
                .map(|&i| (drives[i].name.clone(), all.iter().copied().filter(|&j| j != i).collect(), vec![i]))
                .collect(),
        }
    }
}

/// What the experiment scores.
#[derive(Debug, Clone, PartialEq)]
pub struct AccuracyOptions {
    /// Test window lengths (s).
    pub lengths_s: Vec<f64>,
    /// Time between test window starts (s): shorter than a window, windows overlap, and the
    /// effective counts and the cluster bootstrap say what they are worth.
    pub stride_s: Option<f64>,
    pub splits: Vec<SplitKind>,
    /// The reference filter the report counts (but does not apply): how many test windows it
    /// would remove, from how many drives.
    pub counted_filter_m: f64,
}

impl Default for AccuracyOptions {
    fn default() -> Self {
        Self {
            lengths_s: vec![10.0, 30.0, 60.0, 120.0],
            stride_s: Some(5.0),
            splits: SplitKind::ALL.to_vec(),
            counted_filter_m: 0.1,
        }
    }
}

/// One fold's choice between the variants.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    pub fold: String,
    /// Per variant, in [`variants`] order: (log-likelihood, terms fitted, AIC).
    pub candidates: Vec<(f64, usize, f64)>,
    /// Index into [`variants`] of the chosen one.
    pub chosen: usize,
}

/// One split's result.
#[derive(Debug, Clone)]
pub struct SplitResult {
    pub kind: SplitKind,
    pub folds: usize,
    /// Drives tested (each once).
    pub test_drives: usize,
    /// Noise name → per test length, the exact model's scores pooled over the folds.
    pub rows: BTreeMap<String, Vec<LengthReport>>,
    pub selections: Vec<Selection>,
    /// Per fold and variant: the fit (kept for the day splits; the drive split has too many).
    pub fits: Vec<(String, String, CalibrationResult)>,
    /// Per test length: skipped test windows by reason, (windows, drives).
    pub skipped: Vec<BTreeMap<SkipReason, (usize, usize)>>,
    /// Per test length: (windows, drives) the counted reference filter would remove.
    pub filter_would_remove: Vec<(usize, usize)>,
}

/// The whole experiment.
pub struct Accuracy {
    pub days: Vec<(String, usize)>,
    pub drives: usize,
    pub options: AccuracyOptions,
    pub splits: Vec<SplitResult>,
}

/// The AIC, `2k − 2 ln L`: the likelihood, with the systematic variant's extra terms paid for
/// (its model is not nested in the white noise's, but it has more freedom).
fn aic(fit: &CalibrationResult) -> f64 {
    2.0 * fit.estimates.len() as f64 - 2.0 * fit.log_likelihood
}

/// Run every split of `options` on the drives (module docs).
pub fn run(drives: &[Drive], options: &AccuracyOptions) -> Result<Accuracy, String> {
    let mut days: BTreeMap<String, usize> = BTreeMap::new();
    for d in drives {
        *days.entry(recording_day(&d.name)).or_default() += 1;
    }
    // Per day and variant, the leave-one-day-out fit: the start of the leave-one-drive-out fits
    // of that day's drives (it has not seen them), so that 2 × 149 fits start near their optimum.
    let mut day_fits: BTreeMap<(String, usize), NoiseSpec> = BTreeMap::new();
    let mut splits = Vec::new();
    // The day split first: its fits start the drive split's.
    let mut kinds = options.splits.clone();
    kinds.sort_by_key(|k| *k != SplitKind::LeaveOneDayOut);
    for kind in kinds {
        splits.push(run_split(drives, options, kind, &mut day_fits)?);
    }
    splits.sort_by_key(|s| SplitKind::ALL.iter().position(|k| *k == s.kind));
    Ok(Accuracy { days: days.into_iter().collect(), drives: drives.len(), options: options.clone(), splits })
}

/// One fold's share of a split.
struct FoldOutput {
    fold: String,
    test_drives: usize,
    /// Per length: the skips (reason → (windows, drives)) and what the filter would remove.
    skipped: Vec<BTreeMap<SkipReason, (usize, usize)>>,
    filter_would_remove: Vec<(usize, usize)>,
    selection: Selection,
    fits: Vec<(String, CalibrationResult)>,
    /// Noise name → the test windows' scores, drive indices into all the drives.
    scores: Vec<(String, Vec<WindowScore>)>,
}

fn run_fold(
    drives: &[Drive],
    options: &AccuracyOptions,
    kind: SplitKind,
    (fold, train_ix, test_ix): (String, Vec<usize>, Vec<usize>),
    day_fits: &BTreeMap<(String, usize), NoiseSpec>,
) -> Result<FoldOutput, String> {
    let lengths = options.lengths_s.len();
    let test_windows =
        WindowOptions { lengths_s: options.lengths_s.clone(), stride_s: options.stride_s, ..Default::default() };
    let filtered = WindowOptions { max_reference_sd_m: Some(options.counted_filter_m), ..test_windows.clone() };
    let train: Vec<Drive> = train_ix.iter().map(|&i| drives[i].clone()).collect();
    let test: Vec<Drive> = test_ix.iter().map(|&i| drives[i].clone()).collect();
    let set = cut_windows(&test, &test_windows).map_err(|e| e.to_string())?;
    let skipped = (0..lengths)
        .map(|li| {
            set.skipped[li]
                .iter()
                .map(|(reason, &n)| (*reason, (n, set.skipped_drives[li].get(reason).copied().unwrap_or(0))))
                .collect()
        })
        .collect();
    let with_filter = cut_windows(&test, &filtered).map_err(|e| e.to_string())?;
    let removed = |m: &BTreeMap<SkipReason, usize>| m.get(&SkipReason::ReferenceAccuracy).copied().unwrap_or(0);
    let filter_would_remove =
        (0..lengths).map(|li| (removed(&with_filter.skipped[li]), removed(&with_filter.skipped_drives[li]))).collect();
    let mut noises = vec![("paper sigmas".to_string(), NoiseSpec::default())];
    let mut candidates = Vec::new();
    let mut fits = Vec::new();
    let day = recording_day(&drives[test_ix[0]].name);
    for (vi, variant) in variants().into_iter().enumerate() {
        let start = match kind {
            SplitKind::LeaveOneDriveOut => day_fits.get(&(day.clone(), vi)).copied().unwrap_or_default(),
            _ => NoiseSpec::default(),
        };
        let calibration = CalibrationOptions { fit: variant.fit.clone(), start, ..Default::default() };
        let fit = calibrate(&train, &calibration).map_err(|e| format!("{}, fold {fold}: {e}", kind.name()))?;
        candidates.push((fit.log_likelihood, fit.estimates.len(), aic(&fit)));
        noises.push((variant.name.clone(), fit.noise));
        fits.push((variant.name, fit));
    }
    let chosen = (0..candidates.len()).min_by(|&a, &b| candidates[a].2.total_cmp(&candidates[b].2)).unwrap_or(0);
    noises.push((SELECTED.to_string(), fits[chosen].1.noise));
    let scores = noises
        .iter()
        .map(|(name, noise)| {
            let mut scores = window_scores(&test, &set, ModelKind::Exact, noise);
            // The bootstrap's clusters are the drives of the whole split.
            scores.iter_mut().for_each(|s| s.drive = test_ix[s.drive]);
            (name.clone(), scores)
        })
        .collect();
    Ok(FoldOutput {
        selection: Selection { fold: fold.clone(), candidates, chosen },
        fold,
        test_drives: test_ix.len(),
        skipped,
        filter_would_remove,
        fits,
        scores,
    })
}

fn run_split(
    drives: &[Drive],
    options: &AccuracyOptions,
    kind: SplitKind,
    day_fits: &mut BTreeMap<(String, usize), NoiseSpec>,
) -> Result<SplitResult, String> {
    use rayon::prelude::*;
    let lengths = options.lengths_s.len();
    let folds: Vec<_> = kind.folds(drives).into_iter().filter(|f| !(f.1.is_empty() || f.2.is_empty())).collect();
    // The folds are independent: each fits on its own training drives.
    let outputs: Vec<FoldOutput> =
        folds.into_par_iter().map(|fold| run_fold(drives, options, kind, fold, day_fits)).collect::<Result<_, _>>()?;
    let mut result = SplitResult {
        kind,
        folds: outputs.len(),
        test_drives: 0,
        rows: BTreeMap::new(),
        selections: Vec::new(),
        fits: Vec::new(),
        skipped: vec![BTreeMap::new(); lengths],
        filter_would_remove: vec![(0, 0); lengths],
    };
    let mut pooled: BTreeMap<String, Vec<Vec<WindowScore>>> = BTreeMap::new();
    for out in outputs {
        result.test_drives += out.test_drives;
        for (li, skips) in out.skipped.into_iter().enumerate() {
            for (reason, (n, d)) in skips {
                let slot = result.skipped[li].entry(reason).or_insert((0, 0));
                slot.0 += n;
                slot.1 += d;
            }
        }
        for (slot, (n, d)) in result.filter_would_remove.iter_mut().zip(out.filter_would_remove) {
            slot.0 += n;
            slot.1 += d;
        }
        if kind == SplitKind::LeaveOneDayOut {
            for (vi, (_, fit)) in out.fits.iter().enumerate() {
                day_fits.insert((out.fold.clone(), vi), fit.noise);
            }
        }
        if kind != SplitKind::LeaveOneDriveOut {
            result.fits.extend(out.fits.into_iter().map(|(v, f)| (out.fold.clone(), v, f)));
        }
        result.selections.push(out.selection);
        for (name, scores) in out.scores {
            let slot = pooled.entry(name).or_insert_with(|| vec![Vec::new(); lengths]);
            for s in scores {
                slot[s.length].push(s);
            }
        }
    }
    result.rows = pooled
        .into_iter()
        .map(|(name, per_length)| {
            let reports = per_length.iter().zip(&options.lengths_s).map(|(s, &l)| length_report(l, s)).collect();
            (name, reports)
        })
        .collect();
    Ok(result)
}

/// The goals of issue 23 at one length, for one split's selected noise.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Fewer than [`MIN_EFFECTIVE_WINDOWS`] effective windows: nothing is claimed.
    TooFew,
    Honest,
    /// The goals missed, in words.
    Fails(Vec<String>),
}

/// The fewest effective windows a length needs before its verdict claims anything.
pub const MIN_EFFECTIVE_WINDOWS: f64 = 30.0;

/// Judge one length against the goals: the cluster interval of the 95 % coverage holds 95 %
/// and its point is ≥ 90 %; the 50 % and 99 % coverages inside their honest bands; median NEES
/// within 0.7–2.8 and mean within 1.3–3.5.
pub fn verdict(r: &LengthReport) -> Verdict {
    if !(r.effective_windows >= MIN_EFFECTIVE_WINDOWS) {
        return Verdict::TooFew;
    }
    let mut fails = Vec::new();
    let level = |l: f64| r.coverage.iter().find(|c| (c.level - l).abs() < 1e-9);
    if let Some(c) = level(0.95) {
        if !(c.cluster_ci95[0] <= 0.95 && 0.95 <= c.cluster_ci95[1]) {
            fails.push(format!(
                "95 % cluster CI {:.0}–{:.0} % misses 95 %",
                100.0 * c.cluster_ci95[0],
                100.0 * c.cluster_ci95[1]
            ));
        }
        if c.fraction < 0.90 {
            fails.push(format!("95 % coverage {:.1} % < 90 %", 100.0 * c.fraction));
        }
    }
    for l in [0.5, 0.99] {
        if let Some(c) = level(l) {
            if !(c.honest_band[0] <= c.fraction && c.fraction <= c.honest_band[1]) {
                fails.push(format!("{:.0} % coverage {:.1} % outside its band", 100.0 * l, 100.0 * c.fraction));
            }
        }
    }
    if !(0.7..=2.8).contains(&r.median_nees) {
        let side = if r.median_nees > 2.8 { "optimistic" } else { "pessimistic" };
        fails.push(format!("median NEES {:.2} outside 0.7–2.8 ({side})", r.median_nees));
    }
    if !(1.3..=3.5).contains(&r.mean_nees) {
        fails.push(format!("mean NEES {:.2} outside 1.3–3.5", r.mean_nees));
    }
    if fails.is_empty() {
        Verdict::Honest
    } else {
        Verdict::Fails(fails)
    }
}

fn verdict_words(v: &Verdict) -> String {
    match v {
        Verdict::TooFew => format!("fewer than {MIN_EFFECTIVE_WINDOWS} effective windows: no claim"),
        Verdict::Honest => "honest".into(),
        Verdict::Fails(f) => format!("fails: {}", f.join("; ")),
    }
}

/// The worst split at length index `li` (the one missing the most goals; among equals, the one
/// whose 95 % coverage is farthest from 95 %), with its verdict. Splits with too few windows
/// are worse than none only when no split has enough.
pub fn worst_split(a: &Accuracy, li: usize) -> Option<(SplitKind, Verdict)> {
    let rank = |v: &Verdict| match v {
        Verdict::TooFew => 0,
        Verdict::Honest => 1,
        Verdict::Fails(f) => 1 + f.len(),
    };
    a.splits
        .iter()
        .filter_map(|s| {
            let r = s.rows.get(SELECTED)?.get(li)?;
            let v = verdict(r);
            let distance =
                r.coverage.iter().find(|c| (c.level - 0.95).abs() < 1e-9).map_or(0.0, |c| (c.fraction - 0.95).abs());
            Some((rank(&v), distance, s.kind, v))
        })
        .max_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)))
        .map(|(_, _, k, v)| (k, v))
}

/// The accuracy tables as Markdown.
pub fn markdown(a: &Accuracy) -> String {
    let mut out = String::new();
    let days: Vec<String> = a.days.iter().map(|(d, n)| format!("{d} ({n} drives)")).collect();
    let _ = writeln!(out, "Recording days: {}.\n", days.join(", "));
    let stride = a.options.stride_s.map_or("each window's own length".to_string(), |s| format!("{s} s"));
    let _ = writeln!(
        out,
        "Test windows of {} s, a start every {stride}; exact model; every window with a fix at both ends scored \
         (no reference filter). Bootstrap: {} resamples of the drives, seed {}.\n",
        a.options.lengths_s.iter().map(|l| l.to_string()).collect::<Vec<_>>().join(", "),
        BOOTSTRAP_RESAMPLES,
        BOOTSTRAP_SEED
    );
    // The verdict first: the worst split per length.
    out.push_str("### Verdict (worst split per length, noise selected in each fold)\n\n");
    out.push_str("| window s |");
    for s in &a.splits {
        let _ = write!(out, " {} |", s.kind.name());
    }
    out.push_str(" worst split | verdict |\n|---:|");
    out.push_str(&"---|".repeat(a.splits.len() + 2));
    out.push('\n');
    for (li, l) in a.options.lengths_s.iter().enumerate() {
        let _ = write!(out, "| {l} |");
        for s in &a.splits {
            let cell = s.rows.get(SELECTED).and_then(|r| r.get(li)).map_or("–".to_string(), |r| {
                let c95 = r.coverage.iter().find(|c| (c.level - 0.95).abs() < 1e-9);
                let v = match verdict(r) {
                    Verdict::TooFew => "too few",
                    Verdict::Honest => "honest",
                    Verdict::Fails(_) => "fails",
                };
                c95.map_or(v.to_string(), |c| {
                    format!(
                        "{v}: {} n_eff {:.0}",
                        percent_with_interval(c.fraction, c.cluster_ci95),
                        r.effective_windows
                    )
                })
            });
            let _ = write!(out, " {cell} |");
        }
        match worst_split(a, li) {
            Some((k, v)) => {
                let _ = writeln!(out, " {} | {} |", k.name(), verdict_words(&v));
            }
            None => {
                let _ = writeln!(out, " – | no windows |");
            }
        }
    }
    for s in &a.splits {
        split_markdown(&mut out, s);
    }
    out
}

fn split_markdown(out: &mut String, s: &SplitResult) {
    let _ = writeln!(out, "\n### {} ({} folds, {} test drives)\n", s.kind.name(), s.folds, s.test_drives);
    out.push_str(
        "| noise | window s | windows (effective) | drives (effective) | in 50 % (cluster 95 % CI) | in 95 % (cluster 95 % CI) | honest band (95 %) | in 99 % (cluster 95 % CI) | mean NEES (cluster 95 % CI) | median NEES (honest 95 %) | KS p vs χ²₂ | median error m | median 95 % radius m |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for name in noise_names() {
        let Some(rows) = s.rows.get(&name) else { continue };
        for r in rows {
            if r.count == 0 {
                let _ = writeln!(out, "| {name} | {} | 0 | 0 |{}", r.length_s, " – |".repeat(9));
                continue;
            }
            let cov = |i: usize| {
                r.coverage.get(i).map_or("–".into(), |c| percent_with_interval(c.fraction, c.cluster_ci95))
            };
            let band = r
                .coverage
                .get(1)
                .map_or("–".into(), |c| format!("{:.0}–{:.0} %", 100.0 * c.honest_band[0], 100.0 * c.honest_band[1]));
            let _ = writeln!(
                out,
                "| {name} | {} | {} ({:.1}) | {} ({:.1}) | {} | {} | {band} | {} | {:.2} ({:.2}–{:.2}) | {:.2} ({:.2}–{:.2}) | {} | {:.2} | {:.2} |",
                r.length_s,
                r.count,
                r.effective_windows,
                r.drives,
                r.effective_drives,
                cov(0),
                cov(1),
                cov(2),
                r.mean_nees,
                r.mean_nees_cluster_ci95[0],
                r.mean_nees_cluster_ci95[1],
                r.median_nees,
                r.median_nees_bounds[0],
                r.median_nees_bounds[1],
                p_value(r.ks_p),
                r.median_error_m,
                r.median_radius95_m
            );
        }
    }
    let lengths: Vec<f64> = s.rows.values().next().map_or_else(Vec::new, |r| r.iter().map(|r| r.length_s).collect());
    out.push('\n');
    for (li, l) in lengths.iter().enumerate() {
        let reasons: Vec<String> =
            s.skipped[li].iter().map(|(k, (n, d))| format!("{n} {} (from {d} drives)", skip_name(*k))).collect();
        let (fw, fd) = s.filter_would_remove[li];
        let _ = writeln!(
            out,
            "- {l} s: skipped {}; the reference filter (0.1 m), off here, would remove {fw} windows from {fd} drives.",
            if reasons.is_empty() { "none".into() } else { reasons.join(", ") }
        );
    }
    let chosen: Vec<usize> =
        (0..variants().len()).map(|v| s.selections.iter().filter(|x| x.chosen == v).count()).collect();
    let _ = writeln!(
        out,
        "\nSelected by AIC on the training drives: {}.",
        variants().iter().zip(&chosen).map(|(v, n)| format!("{} in {n} folds", v.name)).collect::<Vec<_>>().join(", ")
    );
    if !s.fits.is_empty() {
        out.push_str("\n| fold | fit | windows | log-likelihood | term | value | 95 % interval | selected |\n|---|---|---:|---:|---|---:|---|---|\n");
        for (fold, variant, fit) in &s.fits {
            let selected = s
                .selections
                .iter()
                .find(|x| &x.fold == fold)
                .is_some_and(|x| variants().get(x.chosen).is_some_and(|v| &v.name == variant));
            for (name, e) in &fit.estimates {
                let _ = writeln!(
                    out,
                    "| {fold} | {variant} | {} | {:.1} | {name} | {:.4e} | {:.3e} – {:.3e} | {} |",
                    fit.windows,
                    fit.log_likelihood,
                    e.value,
                    e.ci95[0],
                    e.ci95[1],
                    if selected { "yes" } else { "" }
                );
            }
        }
    }
}

/// The small part of the document that `cargo test` regenerates from `tests/data`: every
/// split, at 10 and 30 s.
pub fn test_excerpt(test_data_kitti: &Path) -> Result<String, String> {
    let drives = load_kitti_drives(test_data_kitti)?;
    let options = AccuracyOptions { lengths_s: vec![10.0, 30.0], ..Default::default() };
    Ok(markdown(&run(&drives, &options)?))
}

/// Markers around the excerpt in `docs/accuracy.md` (the same as every generated document's).
pub use crate::excerpt::{EXCERPT_END, EXCERPT_START};
