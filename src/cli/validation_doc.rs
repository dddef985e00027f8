//! `docs/validation.md`, the paper's experiment on KITTI drives: every table is the output of a
//! `driftcast validate` command line shown above it, run through the same parser and code as
//! the binary, from a fixed seed. `cargo run --release --example validation` writes the whole
//! document (the command is its first line); `cargo test` regenerates its test excerpt from
//! `tests/data` and compares it exactly (`crate::excerpt`), which the deterministic engine allows.

use std::fmt::Write as _;
use std::path::Path;

use clap::Parser;

use super::{validate_reports, Cli, Command};
use crate::model::ModelKind;
use crate::validate::{markdown_table, DriveReport};

/// The command at the top of the document.
pub const COMMAND: &str = "cargo run --release --example validation -- ../shared/data/kitti-oxts > docs/validation.md";

/// The four drives of the paper's experiment, in the KITTI folder `$S`.
const DRIVES: &str = "$S/2011_10_03_drive_0027_sync $S/2011_10_03_drive_0034_sync \\\n    \
                      $S/2011_09_30_drive_0028_sync $S/2011_09_30_drive_0018_sync";

/// One table: a heading, the options after the inputs, and what to say about it.
struct Section {
    heading: &'static str,
    options: &'static str,
    after: &'static str,
}

const SECTIONS: [Section; 3] = [
    Section {
        heading: "The paper's noise (its Table 2: σ_v = 0.01 m, σ_β = 0.005 rad, σ_θ = 0.0005 rad per step)",
        options: "--runs 100000 --every 10 --seed 1",
        after: "The paper's mean (eq. 20/23) differs from the exact mean only at second order in σ², so at \
                this noise level it is as good; its variance is a Cauchy–Schwarz bound, not the variance. \
                The linearized (EKF) model gets the variance right at this noise level but has no bias term: \
                its mean is zero.",
    },
    Section {
        heading: "Noisier heading: σ_θ = 0.005 rad per step",
        options: "--runs 100000 --every 10 --seed 1 --sigma-theta 0.005",
        after: "",
    },
    Section {
        heading: "A poor gyro: σ_θ = 0.05 rad per step",
        options: "--runs 100000 --every 10 --seed 1 --sigma-theta 0.05",
        after: "With radian-sized heading errors the position error is far from Gaussian, so the Gaussian \
                sampling interval of a variance that the \"inside 95 %\" column uses is too narrow there; \
                the verdict's 5-SE test is not affected.",
    },
];

/// The test excerpt's commands, on a drive shipped in `tests/data/kitti-oxts` (`$S`).
const EXCERPT: [(&str, &str); 2] = [
    ("$S/2011_09_26_drive_0001_sync", "--runs 20000 --every 10 --seed 1"),
    ("$S/2011_09_26_drive_0001_sync", "--runs 20000 --every 10 --seed 1 --sigma-theta 0.05"),
];

const HEAD: &str = "\
# Reproducing the paper's experiment

Zhang et al. (*Electronics* 2022, 11, 647) check their formulas by Monte Carlo on KITTI drives
(their Figures 3–10). `driftcast validate` does the same with the same engine as `POST /v1/jobs`:
for each drive it simulates noisy dead-reckoning runs of the KITTI OXTS track (taken as the
truth), predicts the error moments with all three models, and compares them step by step
(every 10th step and the last). The engine is deterministic for a seed: the commands below give
these tables bit for bit, and `cargo test` checks that the excerpt at the end still does.
The drives come from the KITTI raw data (README, \"Data and licences\"); `S` is the folder that holds them.

Columns: **max |z| of mean** — the largest difference between predicted and simulated mean error, in
standard errors of the MC mean (x and y, all reported steps); **RMS ln(var ratio)** — root mean
square over steps and axes of ln(predicted / simulated variance); **mean var ratio** — the geometric
mean of that ratio; **inside 95 %** — the share of the checks (mean x, mean y, var x, var y at each
step) that fall inside the MC 95 % interval (about 95 % for a right model; the variance interval uses
the Gaussian sampling sd var·sqrt(2/(R−1))); **verdict** — \"consistent with Monte Carlo\" when every
mean is within 5 SE and every variance within 5 sampling SE.
";

/// Run `driftcast validate <inputs> <options>` with `$S` standing for `dir`.
fn run(dir: &Path, inputs: &str, options: &str) -> Result<Vec<DriveReport>, String> {
    let line = format!("{inputs} {options}").replace("\\\n", " ");
    let mut argv = vec!["driftcast".to_owned(), "validate".to_owned()];
    argv.extend(line.split_whitespace().map(|word| word.replace("$S", &dir.to_string_lossy())));
    let cli = Cli::try_parse_from(&argv).map_err(|e| e.to_string())?;
    let Some(Command::Validate(args)) = cli.command else { unreachable!("the line is a validate command") };
    validate_reports(&args)
}

/// The shell block and the table of one command, with a line per model summing it up.
fn section(out: &mut String, s: &str, inputs: &str, options: &str, reports: &[DriveReport]) {
    let _ = writeln!(out, "```sh\nS={s}\ndriftcast validate {inputs} {options}\n```\n");
    out.push_str(&markdown_table(reports));
    out.push('\n');
    for kind in ModelKind::ALL {
        let summaries: Vec<_> =
            reports.iter().filter_map(|r| r.result.comparison.get(&kind)).map(|c| &c.summary).collect();
        if summaries.is_empty() {
            continue;
        }
        let range = |f: &dyn Fn(&crate::compare::ComparisonSummary) -> f64, digits: usize| {
            let (lo, hi) = summaries
                .iter()
                .map(|s| f(s))
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
            format!("{lo:.digits$}–{hi:.digits$}")
        };
        let consistent = summaries.iter().filter(|s| s.verdict == "consistent with Monte Carlo").count();
        let _ = writeln!(
            out,
            "- **{}**: consistent with Monte Carlo on {consistent} of {} drives; max |z| of mean {}, \
             mean var ratio {}, inside 95 % {} %.",
            kind.name(),
            summaries.len(),
            range(&|s| s.max_abs_z_mean, 2),
            range(&|s| s.mean_var_ratio, 3),
            range(&|s| 100.0 * s.share_inside_95, 0),
        );
    }
}

/// The test excerpt, from the drives in `test_data_kitti` (`tests/data/kitti-oxts`).
pub fn test_excerpt(test_data_kitti: &Path) -> Result<String, String> {
    let mut out = String::new();
    for (inputs, options) in EXCERPT {
        let reports = run(test_data_kitti, inputs, options)?;
        section(&mut out, "tests/data/kitti-oxts", inputs, options, &reports);
        out.push('\n');
    }
    Ok(out)
}

/// The whole document, from the KITTI drives in `kitti` (the shell blocks show `kitti_shown`
/// as `S`) and the test excerpt from `test_data_kitti`. `seconds` is told how long each
/// section took, for the log.
pub fn document(
    kitti: &Path,
    kitti_shown: &str,
    test_data_kitti: &Path,
    mut seconds: impl FnMut(&str, f64),
) -> Result<String, String> {
    let mut out = format!("<!-- Generated by: {COMMAND} -->\n{HEAD}");
    let mut total = 0.0;
    for s in &SECTIONS {
        let started = std::time::Instant::now();
        let reports = run(kitti, DRIVES, s.options)?;
        let took = started.elapsed().as_secs_f64();
        seconds(s.heading, took);
        total += took;
        let _ = writeln!(out, "\n## {}\n", s.heading);
        section(&mut out, kitti_shown, DRIVES, s.options, &reports);
        if !s.after.is_empty() {
            let _ = writeln!(out, "\n{}", s.after);
        }
    }
    let build = if cfg!(debug_assertions) { "a debug build" } else { "the release build" };
    let _ = writeln!(
        out,
        "\nThe three commands took {total:.0} s together when this document was written ({build}, 2 cores shared \
         with other builds). `--csv-dir DIR` writes the step-by-step moments (MC and every model) as one CSV per drive.\n\n\
         ## Test excerpt (regenerated by `cargo test` from `tests/data/kitti-oxts`)\n"
    );
    out.push_str(&crate::excerpt::marked(&test_excerpt(test_data_kitti)?));
    Ok(out)
}
