//! `driftcast validate`: the paper's experiment (its Figures 3–10) on KITTI drives — simulate,
//! predict with every model, compare — written as a Markdown table and a CSV per drive.

use std::fmt::Write as _;
use std::path::Path;

use crate::compare::{assemble_result, JobResult};
use crate::formats::Trajectory;
use crate::model::ModelKind;
use crate::predict::{NoiseSpec, PredictionOptions};
use crate::sim::{McOutcome, McSetup, MonteCarloEngine, RunControl, Sampler};

/// One drive's validation.
pub struct DriveReport {
    pub name: String,
    pub steps: usize,
    pub path_length_m: f64,
    pub result: JobResult,
    pub seconds: f64,
}

/// Simulate `runs` runs of `trajectory` under `noise` and compare `models` with them.
pub fn validate_drive(
    name: &str,
    trajectory: &Trajectory,
    noise: NoiseSpec,
    runs: u64,
    seed: u64,
    every: usize,
    models: &[ModelKind],
) -> Result<DriveReport, String> {
    let started = std::time::Instant::now();
    let setup = McSetup {
        distribution: noise.distribution,
        runs,
        seed,
        report_every: every,
        initial_heading: trajectory.initial_heading,
        initial_heading_sd: 0.0,
        sampler: Sampler::Fast,
    };
    let engine = MonteCarloEngine::new(trajectory, &noise.step_noise(), setup).map_err(|e| e.to_string())?;
    let mc = match engine.run(RunControl::default()) {
        McOutcome::Finished(mc) => mc,
        McOutcome::Cancelled(_) => return Err("cancelled".into()),
    };
    let options = PredictionOptions { noise, models: models.to_vec(), every, ..Default::default() };
    let result = assemble_result(trajectory, &options, seed, &mc, None);
    Ok(DriveReport {
        name: name.to_owned(),
        steps: trajectory.len(),
        path_length_m: trajectory.v.iter().map(|v| v.abs()).sum(),
        result,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The Markdown table: one row per drive and model.
pub fn markdown_table(reports: &[DriveReport]) -> String {
    let mut out = String::from(
        "| drive | steps | path m | model | max \\|z\\| of mean | RMS ln(var ratio) | mean var ratio | inside 95 % | verdict |\n\
         |---|---:|---:|---|---:|---:|---:|---:|---|\n",
    );
    for r in reports {
        for (kind, c) in &r.result.comparison {
            let s = &c.summary;
            let _ = writeln!(
                out,
                "| {} | {} | {:.0} | {} | {:.2} | {:.3} | {:.3} | {:.0} % | {} |",
                r.name,
                r.steps,
                r.path_length_m,
                kind.name(),
                s.max_abs_z_mean,
                s.rms_log_var_ratio,
                s.mean_var_ratio,
                100.0 * s.share_inside_95,
                s.verdict
            );
        }
    }
    out
}

/// Per reported step: MC moments and each model's moments side by side.
pub fn write_csv(report: &DriveReport, path: &Path) -> std::io::Result<()> {
    let r = &report.result;
    let mut out = String::from("step");
    for prefix in std::iter::once("mc").chain(r.models.keys().map(|k| k.name())) {
        for col in crate::model::MomentsSeries::CSV_COLUMNS {
            let _ = write!(out, ",{prefix}_{col}");
        }
    }
    out.push('\n');
    let mc = &r.monte_carlo.moments;
    for (j, step) in r.step.iter().enumerate() {
        let _ = write!(out, "{step}");
        let _ = mc.write_csv_fields(j, &mut out);
        for s in r.models.values() {
            let _ = s.write_csv_fields(j, &mut out);
        }
        out.push('\n');
    }
    std::fs::write(path, out)
}
