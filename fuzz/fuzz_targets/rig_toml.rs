//! Fuzz target `rig_toml`: see `mvps_fuzz::app::rig_toml` for what it reads and checks.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

static PATH: OnceLock<PathBuf> = OnceLock::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let path = PATH.get_or_init(|| mvps_fuzz::app::scratch_dir("rig").join("rig.toml"));
    mvps_fuzz::app::rig_toml(data, path)
});
