//! `docs/accuracy.md`: the paper's sigmas against calibrated noise on KITTI OXTS drives, fitted
//! on some recording days and tested on the day left out (so no drive is tested with noise
//! fitted on itself or on a drive recorded the same day).
//!
//! For each recording day d: calibrate on the drives of every other day (window lengths of
//! [`CalibrationOptions::default`]), then cut the test windows of day d and score all three
//! models under the calibrated noise and under the paper's sigmas. The scores of all held-out
//! days are pooled per (noise, model, window length) into one [`LengthReport`].

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::calibrate::{calibrate, default_fit, systematic_fit, CalibrationOptions, CalibrationResult};
use super::evaluate::{length_report, window_scores, LengthReport};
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

/// The variants reported: the default fit (white noise per step) and the fit with the
/// systematic terms, so the report shows where they change the honesty.
pub fn variants() -> Vec<Variant> {
    vec![
        Variant { name: "calibrated".into(), fit: default_fit() },
        Variant { name: "calibrated, with systematic terms".into(), fit: systematic_fit() },
    ]
}

/// The leave-one-day-out result.
pub struct Accuracy {
    pub days: Vec<(String, usize)>,
    /// (noise name, model) → per test length.
    pub rows: BTreeMap<(String, ModelKind), Vec<LengthReport>>,
    /// Per held-out day and variant: the calibration fitted on the other days.
    pub fits: Vec<(String, String, CalibrationResult)>,
    /// Per test length: the held-out windows skipped, by reason.
    pub skipped: Vec<BTreeMap<SkipReason, usize>>,
}

/// Run the leave-one-day-out experiment (module docs).
pub fn leave_one_day_out(drives: &[Drive], test_lengths: &[f64]) -> Result<Accuracy, String> {
    let mut days: BTreeMap<String, usize> = BTreeMap::new();
    for d in drives {
        *days.entry(recording_day(&d.name)).or_default() += 1;
    }
    let test_windows = WindowOptions { lengths_s: test_lengths.to_vec(), ..Default::default() };
    // (noise, model) → per length → (nees, error, radius) pooled over held-out days.
    #[allow(clippy::type_complexity)] // (drive, model) → per-length (error², NEES, radius) triples
    let mut pooled: BTreeMap<(String, ModelKind), Vec<Vec<(f64, f64, f64)>>> = BTreeMap::new();
    let mut fits = Vec::new();
    let mut skipped = vec![BTreeMap::new(); test_lengths.len()];
    for day in days.keys() {
        let (test, train): (Vec<Drive>, Vec<Drive>) =
            drives.iter().cloned().partition(|d| recording_day(&d.name) == *day);
        let set = cut_windows(&test, &test_windows).map_err(|e| e.to_string())?;
        for (total, day_skips) in skipped.iter_mut().zip(&set.skipped) {
            for (reason, n) in day_skips {
                *total.entry(*reason).or_insert(0) += n;
            }
        }
        let mut noises = vec![("paper sigmas".to_string(), NoiseSpec::default())];
        for variant in variants() {
            let options = CalibrationOptions { fit: variant.fit.clone(), ..Default::default() };
            match calibrate(&train, &options) {
                Ok(fit) => {
                    noises.push((variant.name.clone(), fit.noise));
                    fits.push((day.clone(), variant.name.clone(), fit));
                }
                Err(e) => return Err(format!("calibrating without {day}: {e}")),
            }
        }
        for (name, noise) in &noises {
            for kind in ModelKind::ALL {
                let scores = window_scores(&test, &set, kind, noise);
                let slot = pooled.entry((name.clone(), kind)).or_insert_with(|| vec![Vec::new(); test_lengths.len()]);
                for (li, nees, err, radius) in scores {
                    slot[li].push((nees, err, radius));
                }
            }
        }
    }
    let rows = pooled
        .into_iter()
        .map(|(key, per_length)| {
            let reports = per_length.iter().zip(test_lengths).map(|(s, &l)| length_report(l, s)).collect();
            (key, reports)
        })
        .collect();
    Ok(Accuracy { days: days.into_iter().collect(), rows, fits, skipped })
}

/// The accuracy tables as Markdown.
pub fn markdown(a: &Accuracy) -> String {
    let mut out = String::new();
    let days: Vec<String> = a.days.iter().map(|(d, n)| format!("{d} ({n} drives)")).collect();
    let _ = writeln!(out, "Recording days: {}.\n", days.join(", "));
    out.push_str(
        "| noise | model | window s | held-out windows | in 95 % (95 % CI) | honest band | median NEES (honest 95 %) | median error m | median 95 % radius m |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let mut noise_names: Vec<String> = vec!["paper sigmas".into()];
    noise_names.extend(variants().into_iter().map(|v| v.name));
    for noise in &noise_names {
        for kind in ModelKind::ALL {
            let Some(rows) = a.rows.get(&(noise.clone(), kind)) else { continue };
            for r in rows {
                let c = &r.coverage[1];
                let _ = writeln!(
                    out,
                    "| {noise} | {} | {} | {} | {:.1} % ({:.0}–{:.0}) | {:.0}–{:.0} % | {:.2} ({:.2}–{:.2}) | {:.2} | {:.2} |",
                    kind.name(),
                    r.length_s,
                    r.count,
                    100.0 * c.fraction,
                    100.0 * c.ci95[0],
                    100.0 * c.ci95[1],
                    100.0 * c.honest_band[0],
                    100.0 * c.honest_band[1],
                    r.median_nees,
                    r.median_nees_bounds[0],
                    r.median_nees_bounds[1],
                    r.median_error_m,
                    r.median_radius95_m
                );
            }
        }
    }
    for (reasons, r) in a.skipped.iter().zip(a.rows.values().next().into_iter().flatten()) {
        let list: Vec<String> =
            reasons.iter().map(|(k, n)| format!("{n} {}", super::evaluate::skip_name(*k))).collect();
        let _ = writeln!(
            out,
            "\nSkipped {} s windows: {}.",
            r.length_s,
            if list.is_empty() { "none".into() } else { list.join(", ") }
        );
    }
    out.push_str("\nThe noise fitted with each day held out (value and 95 % interval):\n\n");
    out.push_str("| held out | fit | windows | term | value | 95 % interval |\n|---|---|---:|---|---:|---|\n");
    for (day, variant, fit) in &a.fits {
        for (name, e) in &fit.estimates {
            let _ = writeln!(
                out,
                "| {day} | {variant} | {} | {name} | {:.4e} | {:.3e} – {:.3e} |",
                fit.windows, e.value, e.ci95[0], e.ci95[1]
            );
        }
    }
    out
}

/// The small part of the document that `cargo test` regenerates from `tests/data`.
pub fn test_excerpt(test_data_kitti: &Path) -> Result<String, String> {
    let drives = load_kitti_drives(test_data_kitti)?;
    Ok(markdown(&leave_one_day_out(&drives, &[10.0, 30.0])?))
}

/// Markers around the excerpt in `docs/accuracy.md` (the same as every generated document's).
pub use crate::excerpt::{EXCERPT_END, EXCERPT_START};
