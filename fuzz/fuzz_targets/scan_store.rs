//! Fuzz target `scan_store`: see `mvps_fuzz::app::scan_store` for what it reads and checks.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

static FOLDER: OnceLock<PathBuf> = OnceLock::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let folder = FOLDER.get_or_init(|| mvps_fuzz::app::scratch_dir("scan"));
    mvps_fuzz::app::scan_store(data, folder)
});
