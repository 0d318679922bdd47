//! `rig verify DIR`: is a scan complete and intact? Checks that every planned frame has a
//! committed file whose SHA-256 matches its journal line, and that no uncommitted or temporary
//! files are lying around. Exits non-zero with the list of problems.

use crate::store::inspect;
use anyhow::{Result, bail};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `rig verify`.
#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// The scan folder.
    pub dir: PathBuf,
}

/// Prints the verdict; an error (non-zero exit) when anything is wrong.
pub fn run(args: VerifyArgs) -> Result<()> {
    let inspection = inspect(&args.dir)?;
    if inspection.problems.is_empty() {
        println!(
            "{}: complete, {} frames, every checksum valid",
            args.dir.display(),
            inspection.committed.len()
        );
        return Ok(());
    }
    for problem in &inspection.problems {
        println!("{problem}");
    }
    bail!(
        "{}: {} problem(s), {} frames valid; `rig scan --resume {}` recaptures what is missing or damaged",
        args.dir.display(),
        inspection.problems.len(),
        inspection.committed.len(),
        args.dir.display()
    )
}
