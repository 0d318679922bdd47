//! Fuzz target `scan_store`: see `mvps_fuzz::app::scan_store` for what it reads and checks.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

/// A scratch scan folder of this process.
fn folder() -> &'static PathBuf {
    static FOLDER: OnceLock<PathBuf> = OnceLock::new();
    FOLDER.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("mvps-fuzz-scan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a scratch folder in the temp directory");
        dir
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::app::scan_store(data, folder()));
