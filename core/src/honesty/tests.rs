//! Calibration against drives sampled with known noise: the fit must recover each term inside
//! its interval, and the intervals must cover at about their nominal rate over seeds.

use rand::rngs::StdRng;
use rand::SeedableRng;

use super::calibrate::{calibrate, CalibrationOptions};
use super::evaluate::evaluate;
use super::synthetic::sampled_drive;
use super::windows::{cut_windows, Drive, WindowOptions};
use crate::model::ModelKind;
use crate::predict::NoiseSpec;

fn truth() -> NoiseSpec {
    NoiseSpec { sigma_v: 0.02, sigma_theta: 0.001, sigma_beta: 0.01, ..Default::default() }
}

#[test]
fn calibration_recovers_known_white_noise_inside_its_intervals() {
    let noise = truth();
    let mut covered = 0;
    let mut total = 0;
    for seed in 0..4u64 {
        let mut rng = StdRng::seed_from_u64(1000 + seed);
        let drives: Vec<Drive> =
            (0..16).map(|d| sampled_drive(&mut rng, &format!("d{d}"), 120.0, &noise, 0.02)).collect();
        let r = calibrate(&drives, &CalibrationOptions::default()).unwrap();
        assert_eq!(r.cluster_kind, "drive");
        for (name, truth) in
            [("sigma_v", noise.sigma_v), ("sigma_theta", noise.sigma_theta), ("sigma_beta", noise.sigma_beta)]
        {
            let e = &r.estimates[name];
            assert!(e.ci95[0] < e.value && e.value < e.ci95[1], "{name}: {e:?}");
            // The distance and heading terms dominate the windows and are pinned down to a factor
            // of 2 either way; a slip of 0.01 rad per step is a small part of the error, so its
            // interval is wide (the interval says so, which is the point).
            if name != "sigma_beta" {
                assert!(e.ci95[1] / e.ci95[0] < 4.0, "seed {seed} {name}: {e:?}");
            }
            covered += usize::from(e.ci95[0] <= truth && truth <= e.ci95[1]);
            total += 1;
        }
    }
    // 12 intervals at 95 %: P(fewer than 10 covered) = 2 % for honest intervals.
    assert!(covered >= 10, "{covered} of {total} intervals hold the truth");
}

#[test]
fn the_true_noise_is_honest_and_the_paper_sigmas_are_not() {
    let noise = truth();
    let mut rng = StdRng::seed_from_u64(7);
    let drives: Vec<Drive> = (0..12).map(|d| sampled_drive(&mut rng, &format!("d{d}"), 120.0, &noise, 0.02)).collect();
    let set = cut_windows(&drives, &WindowOptions { lengths_s: vec![10.0, 30.0], ..Default::default() }).unwrap();
    let honest = evaluate(&drives, &set, &[ModelKind::Exact], &noise);
    for r in &honest.models[&ModelKind::Exact] {
        let c95 = &r.coverage[1];
        assert!(c95.ci95[0] <= 0.95 && 0.95 <= c95.ci95[1], "{r:?}");
        assert!(
            r.median_nees_bounds[0] * 0.8 < r.median_nees && r.median_nees < r.median_nees_bounds[1] * 1.2,
            "{r:?}"
        );
    }
    // The paper's sigmas are 2× too small for σ_θ: the 95 % coverage falls below its band.
    let paper = evaluate(&drives, &set, &[ModelKind::Exact], &NoiseSpec::default());
    let r = &paper.models[&ModelKind::Exact][1];
    assert!(r.coverage[1].fraction < r.coverage[1].honest_band[0], "{r:?}");
}

#[test]
fn docs_accuracy_excerpt_regenerates_from_the_shipped_drives() {
    use super::accuracy::test_excerpt;
    let root = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let doc = std::fs::read_to_string(root.join("docs/accuracy.md")).expect("docs/accuracy.md");
    let regenerated = test_excerpt(&root.join("tests/data/kitti-oxts")).unwrap();
    assert_eq!(
        crate::excerpt::committed(&doc).expect("excerpt markers"),
        regenerated,
        "docs/accuracy.md is stale: rerun the command at its top"
    );
}

/// Drives whose odometry carries a per-drive speed scale and yaw-rate bias (different on each
/// drive, as on different vehicles or days): fitting white noise on the raw steps absorbs the
/// systematic errors into inflated sigmas whose intervals miss the truth; with `estimate_corrections` the corrections are
/// recovered per drive and the white noise is fitted where it is.
#[test]
fn per_drive_corrections_are_estimated_and_leave_the_white_noise_to_the_fit() {
    use super::synthetic::{sampled_drive_with_errors, SensorErrors};
    let noise = truth();
    let mut rng = StdRng::seed_from_u64(77);
    let errors: Vec<SensorErrors> = (0..12)
        .map(|d| SensorErrors {
            speed_scale: 0.02 * ((d % 5) as f64 - 2.0),
            yaw_rate_bias: 0.002 * ((d % 3) as f64 - 1.0),
        })
        .collect();
    let drives: Vec<Drive> = errors
        .iter()
        .enumerate()
        .map(|(d, e)| sampled_drive_with_errors(&mut rng, &format!("d{d}"), 120.0, &noise, 0.02, *e))
        .collect();
    let raw = calibrate(&drives, &CalibrationOptions::default()).unwrap();
    assert!(raw.corrections.is_empty(), "not asked for");
    let options = CalibrationOptions { estimate_corrections: true, ..Default::default() };
    let fixed = calibrate(&drives, &options).unwrap();
    for (d, e) in errors.iter().enumerate() {
        let c = &fixed.corrections[&format!("d{d}")];
        // Standard errors on a 120 s drive (see corrections.rs): 4.5e-4 rad/s and about 1e-3.
        assert!((c["yaw_rate_bias"] - e.yaw_rate_bias).abs() < 5.0 * 4.5e-4, "d{d}: {c:?} vs {e:?}");
        assert!((c["speed_scale"] - e.speed_scale).abs() < 5.0e-3, "d{d}: {c:?} vs {e:?}");
    }
    for (name, truth) in [("sigma_v", noise.sigma_v), ("sigma_theta", noise.sigma_theta)] {
        let e = &fixed.estimates[name];
        assert!(e.ci95[0] <= truth && truth <= e.ci95[1], "corrected {name}: {e:?}");
        // Uncorrected, the scale and bias pass for larger white noise: the interval misses it.
        assert!(raw.estimates[name].ci95[0] > truth, "raw {name}: {:?}", raw.estimates[name]);
    }
    assert!(fixed.log_likelihood > raw.log_likelihood);
}

/// The work estimate made before the cut bounds the pass the cut then takes (each window's
/// steps), with or without a stride, and is not far above it.
#[test]
fn the_work_estimate_bounds_a_pass_over_the_windows() {
    let noise = truth();
    let mut rng = StdRng::seed_from_u64(11);
    let drives: Vec<Drive> = (0..3).map(|d| sampled_drive(&mut rng, &format!("d{d}"), 120.0, &noise, 0.02)).collect();
    for stride_s in [None, Some(0.5), Some(0.1), Some(1e-3)] {
        let options =
            WindowOptions { lengths_s: vec![5.0, 10.0, 30.0], stride_s, min_distance_m: 0.0, ..Default::default() };
        let set = cut_windows(&drives, &options).unwrap();
        let pass: u64 = set.windows.iter().map(|w| (w.end - w.start) as u64).sum();
        let estimate = super::pass_work_units(&drives, &options);
        assert!(estimate >= pass && estimate <= 2 * pass, "stride {stride_s:?}: estimate {estimate}, pass {pass}");
        // The model's pass runs each start once, to its farthest end.
        let mut farthest = std::collections::BTreeMap::new();
        for w in &set.windows {
            let end = farthest.entry((w.drive, w.start)).or_insert(w.end);
            *end = (*end).max(w.end);
        }
        let model: u64 = farthest.iter().map(|(&(_, start), &end)| (end - start) as u64).sum();
        let estimate = super::model_pass_work_units(&drives, &options);
        assert!(estimate >= model && estimate <= 3 * model.max(1), "stride {stride_s:?}: {estimate} vs {model}");
    }
}

/// A cancelled token stops a calibration and an evaluation with `Cancelled`, before or during
/// the work (its deadline passes while the fit runs: the fit below would take minutes).
#[test]
fn a_cancelled_token_stops_calibration_and_evaluation() {
    use super::RunError;
    use crate::cancel::{CancelToken, Cancelled};
    let noise = truth();
    let mut rng = StdRng::seed_from_u64(5);
    let drives: Vec<Drive> = (0..2).map(|d| sampled_drive(&mut rng, &format!("d{d}"), 600.0, &noise, 0.02)).collect();
    let cancelled = CancelToken::never();
    cancelled.cancel();
    let options = CalibrationOptions::default();
    assert_eq!(super::calibrate_with(&drives, &options, &cancelled), Err(RunError::Cancelled(Cancelled)));
    let set = cut_windows(&drives, &options.windows).unwrap();
    assert_eq!(super::evaluate_with(&drives, &set, &[ModelKind::Exact], &noise, &cancelled), Err(Cancelled));
    // Windows starting every step: millions of model steps per likelihood evaluation.
    let heavy = CalibrationOptions {
        windows: WindowOptions { lengths_s: vec![60.0, 120.0], stride_s: Some(0.1), ..options.windows.clone() },
        ..options
    };
    let soon = CancelToken::with_deadline(std::time::Instant::now() + std::time::Duration::from_millis(50));
    assert_eq!(super::calibrate_with(&drives, &heavy, &soon), Err(RunError::Cancelled(Cancelled)));
}

/// Overlapping windows count for the time they cover: three 10 s windows every 5 s on one
/// drive cover 20 s, two windows' worth; a lone window on another drive counts one. Kish's
/// effective drive count weighs the drives by their windows: (3 + 1)² / (3² + 1²) = 1.6.
#[test]
fn overlapping_windows_are_counted_for_the_time_they_cover() {
    use super::evaluate::{effective_windows, length_report, WindowScore};
    let score = |drive, start_s: f64, nees| WindowScore {
        drive,
        length: 0,
        start_s,
        end_s: start_s + 10.0,
        nees,
        error_m: 1.0,
        radius95_m: 1.0,
    };
    let scores = [score(0, 0.0, 0.5), score(0, 5.0, 1.0), score(0, 10.0, 9.0), score(1, 0.0, 2.0)];
    assert!((effective_windows(&scores) - 3.0).abs() < 1e-12);
    let r = length_report(10.0, &scores);
    assert_eq!((r.count, r.drives), (4, 2));
    assert!((r.effective_windows - 3.0).abs() < 1e-12 && (r.effective_drives - 1.6).abs() < 1e-12, "{r:?}");
    // The 95 % limit is 5.99: drive 0 has 2 of 3 inside, drive 1 1 of 1; resampling two drives
    // gives 2/3 (both drive 0), 3/4 (one each) or 1 (both drive 1).
    let c = &r.coverage[1];
    assert_eq!(c.inside, 3);
    assert!((c.cluster_ci95[0] - 2.0 / 3.0).abs() < 1e-12 && (c.cluster_ci95[1] - 1.0).abs() < 1e-12, "{c:?}");
    assert!(r.ks_statistic > 0.0 && (0.0..=1.0).contains(&r.ks_p));
}
