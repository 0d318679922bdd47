//! `rig report SCAN_DIR`: (re)writes `SCAN_DIR/recon/report.html` from what the
//! reconstruction left in `recon/` (see [`crate::report`]).

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `rig report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The scan folder (with its recon/ folder).
    pub dir: PathBuf,
}

/// Writes the report and prints where.
pub fn run(args: ReportArgs) -> Result<()> {
    let path = crate::report::write_report(&args.dir)?;
    println!("{}", path.display());
    Ok(())
}
