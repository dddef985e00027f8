//! Writes `docs/validation.md` (see its first line for the command):
//!
//! ```text
//! cargo run --release --example validation -- ../shared/data/kitti-oxts > docs/validation.md
//! ```
//!
//! The KITTI folder is the argument (default `../shared/data/kitti-oxts`, relative to the
//! repository); the test excerpt is regenerated from `tests/data/kitti-oxts`.

use std::path::{Path, PathBuf};

fn main() -> Result<(), String> {
    let shown = std::env::args().nth(1).unwrap_or_else(|| "../shared/data/kitti-oxts".to_owned());
    let dir = PathBuf::from(&shown);
    let doc = driftcast::cli::validation_doc::document(&dir, &shown, Path::new("tests/data/kitti-oxts"), |name, s| {
        eprintln!("{name}: {s:.1} s")
    })?;
    print!("{doc}");
    Ok(())
}
