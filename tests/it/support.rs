//! What several test modules share: the `rig` binary under test, scratch folders and the
//! shared data.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The `rig` binary this build made, with the environment of the test.
pub fn rig() -> Command {
    Command::new(env!("CARGO_BIN_EXE_rig"))
}

/// [`rig`] keeping its temporary files in `root/.tmp` (created), for a process the test kills
/// with SIGKILL: what such a process keeps in the temp directory (the simulated controller's
/// pty link folder) outlives it, and under the test's root it goes when the test removes its
/// scratch. No object folder can be named `.tmp` (names may not start with a dot).
pub fn killable_rig(root: &Path) -> Command {
    let temp = root.join(".tmp");
    std::fs::create_dir_all(&temp).expect("create the killed process's temp folder");
    let mut command = rig();
    command.env("TMPDIR", temp);
    command
}

/// [`rig`] logging errors only, for tests that read its output and not its log.
pub fn quiet_rig() -> Command {
    let mut command = rig();
    command.env("RUST_LOG", "error");
    command
}

/// A scratch path `rig-NAME-PID` in the temp directory, emptied (removed if it exists; not
/// created). The pid keeps concurrent runs of the suite apart; the name keeps tests apart.
/// The same name's scratch of runs that have ended is removed first: scans shared by a
/// module's tests live in a static, which no test can remove when it is done with it.
pub fn scratch(name: &str) -> PathBuf {
    let temp = std::env::temp_dir();
    remove_scratch_of_ended_runs(&temp, name);
    let dir = temp.join(format!("rig-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Removes `rig-NAME-PID` folders in `temp` whose process has ended (Linux: no `/proc/PID`).
fn remove_scratch_of_ended_runs(temp: &Path, name: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let prefix = format!("rig-{name}-");
    let Ok(entries) = std::fs::read_dir(temp) else {
        return;
    };
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(pid) = file_name
            .to_str()
            .and_then(|n| n.strip_prefix(&prefix))
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// The shared spot cow mesh (`../shared/data/meshes/spot.obj`), or `None`, saying that the test
/// is skipped, where `../shared` is absent.
pub fn spot_mesh() -> Option<PathBuf> {
    shared_mesh("spot.obj")
}

/// The shared Stanford bunny mesh (`../shared/data/meshes/stanford-bunny.obj`), or `None`,
/// saying that the test is skipped, where `../shared` is absent.
pub fn bunny_mesh() -> Option<PathBuf> {
    shared_mesh("stanford-bunny.obj")
}

/// `../shared/data/meshes/{file}`, or `None`, saying that the test is skipped, where it is
/// absent.
fn shared_mesh(file: &str) -> Option<PathBuf> {
    let path = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/meshes"
    ))
    .join(file);
    if !path.exists() {
        eprintln!("skipped: {} is absent (the shared meshes)", path.display());
        return None;
    }
    Some(path)
}
