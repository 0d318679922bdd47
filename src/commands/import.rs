//! `rig import SRC --out DIR`: a DiLiGenT-MV object folder as a scan-store folder (see
//! [`crate::diligent_import`] for how the turntable is recovered from the dataset's poses).

use crate::diligent_import::import_diligent_mv;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `rig import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The DiLiGenT-MV object folder (Calib_Results.mat, view_01/ …).
    pub src: PathBuf,
    /// Scan folder to create.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the import.
pub fn run(args: ImportArgs) -> Result<()> {
    let fit = import_diligent_mv(&args.src, &args.out)?;
    println!(
        "imported {} views into {} (turntable axis fitted to the poses: RMS {:.2e}°, {:.2e} mm)",
        fit.views,
        args.out.display(),
        fit.rms_deg,
        fit.rms_mm
    );
    Ok(())
}
