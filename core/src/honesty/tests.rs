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
    use super::accuracy::{test_excerpt, EXCERPT_END, EXCERPT_START};
    let root = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let doc = std::fs::read_to_string(root.join("docs/accuracy.md")).expect("docs/accuracy.md");
    let start = doc.find(EXCERPT_START).expect("excerpt start marker") + EXCERPT_START.len();
    let end = doc.find(EXCERPT_END).expect("excerpt end marker");
    let regenerated = test_excerpt(&root.join("tests/data/kitti-oxts")).unwrap();
    assert_eq!(&doc[start..end], regenerated, "docs/accuracy.md is stale: rerun the command at its top");
}
