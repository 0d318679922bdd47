//! Fuzz target `rig_toml`: see `mvps_fuzz::app::rig_toml` for what it reads and checks.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

/// A scratch `rig.toml` of this process.
fn rig_toml() -> &'static PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("mvps-fuzz-rig-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a scratch folder in the temp directory");
        dir.join("rig.toml")
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::app::rig_toml(data, rig_toml()));
