//! `rig scan --object NAME`: the operator's main command. Its arguments become a
//! [`ScanRequest`] and [`run_scan`] captures it (see [`crate::scan`]): every view × light
//! (plus dark frames) into a new scan folder of the store, or, with `--resume DIR`, the rest of
//! an interrupted one. Ctrl-C, SIGTERM and SIGHUP leave a resumable scan.
//!
//! [`ScanRequest`]: crate::scan::ScanRequest

pub use super::args::ScanArgs;
use crate::scan::run_scan;
use anyhow::Result;
use std::io::Write;

/// Runs `rig scan`.
pub async fn run(args: ScanArgs) -> Result<()> {
    let summary = run_scan(args.into_request()?).await?;
    // Written, not println!: after SIGHUP the terminal may be gone, and the scan is already
    // safe on disk, so a lost summary line is no reason to panic.
    let _ = writeln!(std::io::stdout(), "{}", summary.outcome_line());
    Ok(())
}
