//! The fuzz functions that read through the app crate (feature `app` of the fuzz crate; see
//! `lib.rs`). The readers take folders and paths, so the bytes go through a real file.

use std::path::{Path, PathBuf};

/// A scratch folder of this process for the target `name` (made on first use, in the temp
/// directory): where a target writes the files it hands the readers.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mvps-fuzz-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir)
        .unwrap_or_else(|e| panic!("cannot make the scratch folder {}: {e}", dir.display()));
    dir
}

/// A scan folder's `journal.jsonl` (even first byte) or `scan.toml` (odd), written into `dir`,
/// through both readers of each: the store's (resume, verify) and the reconstruction's
/// read-only view.
pub fn scan_store(data: &[u8], dir: &Path) {
    let Some((&selector, bytes)) = data.split_first() else {
        return;
    };
    let write = |name: &str| {
        std::fs::write(dir.join(name), bytes)
            .unwrap_or_else(|e| panic!("cannot write the scratch {name} in {}: {e}", dir.display()))
    };
    match selector % 2 {
        0 => {
            write("journal.jsonl");
            if let Ok(entries) = mvps_rig::store::read_journal(dir) {
                assert!(entries.len() <= bytes.iter().filter(|&&b| b == b'\n').count());
            }
            let _ = reconstruction::scan::frame_capture_orders(dir);
        }
        _ => {
            write("scan.toml");
            let _ = mvps_rig::store::read_manifest(dir);
            let _ = reconstruction::scan::ScanLayout::read(dir);
        }
    }
}

/// `rig.toml`, written to `path`: the config checker (`rig config check`, `rig doctor`), the
/// reader, and every profile it defines turned into a scan plan.
pub fn rig_toml(data: &[u8], path: &Path) {
    std::fs::write(path, data)
        .unwrap_or_else(|e| panic!("cannot write the scratch {}: {e}", path.display()));
    let _ = mvps_rig::config::check_file(path);
    if let Ok(config) = mvps_rig::config::load(path) {
        for name in config.profiles.keys() {
            if let Ok(profile) = mvps_rig::profile::load_profile(name, Some(path)) {
                let _ = profile.plan(96);
            }
        }
    }
}
