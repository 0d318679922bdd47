//! `rig config check [--file F]`: validates `rig.toml` and prints each finding as
//! `file:line:col: error|warning: …`, so an editor can jump to it. Fails (non-zero exit) when
//! any finding is an error; warnings (a device unplugged right now) do not fail.

use crate::config::{Severity, check_file, find_rig_toml};
use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// Arguments of `rig config`.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// What to do with the configuration.
    #[command(subcommand)]
    pub action: ConfigAction,
}

/// The `rig config` subcommands.
#[derive(Debug, Subcommand)]
pub enum ConfigAction {
    /// Validate rig.toml: unknown keys, wrong types, missing files, bad ports, profiles.
    Check {
        /// The file to check (default: ./rig.toml, then the user's config folder).
        #[arg(long)]
        file: Option<PathBuf>,
    },
    /// Print which rig.toml applies here.
    Path,
}

/// Runs `rig config`.
pub fn run(args: ConfigArgs) -> Result<()> {
    match args.action {
        ConfigAction::Path => {
            match find_rig_toml() {
                Some(path) => println!("{}", path.display()),
                None => println!(
                    "no rig.toml here or in the user's config folder; built-in defaults apply"
                ),
            }
            Ok(())
        }
        ConfigAction::Check { file } => {
            let path = file.or_else(find_rig_toml).context(
                "no rig.toml in the working directory or the user's config folder (~/.config/rig/); name one with --file",
            )?;
            let findings = check_file(&path);
            for finding in &findings {
                println!("{finding}");
            }
            let errors = findings
                .iter()
                .filter(|d| d.severity == Severity::Error)
                .count();
            if errors > 0 {
                bail!("{}: {errors} error(s)", path.display());
            }
            println!("{}: valid ({} warning(s))", path.display(), findings.len());
            Ok(())
        }
    }
}
