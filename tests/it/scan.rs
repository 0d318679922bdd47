//! `rig scan` as an operator and a power cut meet it: a full simulated scan; a scanner killed
//! (SIGKILL) at 20 random moments and resumed each time, ending with every frame committed
//! exactly once and no temporary files; damaged frames found by `rig verify` and recaptured by
//! `--resume`; Ctrl-C, SIGTERM and SIGHUP each leaving a resumable scan; a torn last journal
//! line cut off and its frame recaptured; journal lines and links that point outside the scan
//! refused without moving anything; object names that would leave the store refused; and a
//! second resume or reconstruction of a scan being captured refused at once, naming its pid; a
//! full disk (a small tmpfs) or a file-size limit mid-scan stopping it with nothing half-written,
//! and its resume finishing it.

use mvps_rig::store::{Problem, ScanWriter, inspect, read_journal, read_manifest};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

const SCAN: &[&str] = &[
    "scan",
    "--object",
    "vase",
    "--sim",
    "--fast-sim",
    "--resolution",
    "96x72",
];

use crate::support::quiet_rig as rig;

fn store(name: &str) -> PathBuf {
    crate::support::scratch(&format!("scan-{name}"))
}

fn the_scan_folder(root: &Path) -> Option<PathBuf> {
    let object = root.join("vase");
    let mut folders: Vec<PathBuf> = std::fs::read_dir(&object)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert!(folders.len() <= 1, "one scan, not {folders:?}");
    folders.pop()
}

fn run(command: &mut Command) -> Output {
    let output = command.output().expect("run rig");
    assert!(
        output.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// Every planned frame has exactly one journal line, its file matches, nothing else is left.
fn assert_complete_and_clean(dir: &Path) {
    let inspection = inspect(dir).unwrap();
    assert!(inspection.problems.is_empty(), "{:?}", inspection.problems);
    let manifest = read_manifest(dir).unwrap();
    let mut lines: HashMap<_, usize> = HashMap::new();
    for entry in read_journal(dir).unwrap() {
        *lines.entry((entry.view, entry.frame)).or_default() += 1;
    }
    for frame in manifest.planned_frames() {
        assert_eq!(
            lines.get(&frame),
            Some(&1),
            "frame {frame:?} must be committed exactly once"
        );
    }
    assert_eq!(lines.len(), manifest.planned_frames().len());
    let verify = rig().arg("verify").arg(dir).output().unwrap();
    assert!(
        verify.status.success(),
        "{}",
        String::from_utf8_lossy(&verify.stdout)
    );
}

#[test]
fn a_full_simulated_scan_is_complete_and_verified() {
    let root = store("full");
    run(rig()
        .args(SCAN)
        .args(["--views", "4", "--lights", "8", "--out"])
        .arg(&root));
    let dir = the_scan_folder(&root).expect("a scan folder");
    assert_complete_and_clean(&dir);
    // Per view: the dark frame, the 8 lights, and the reference LED before and after them.
    assert_eq!(read_journal(&dir).unwrap().len(), 4 * (1 + 8 + 2));
    assert!(dir.join("views/v003/ref-after.png").exists());
    assert!(
        dir.join("calibration.toml").exists(),
        "every scan carries its calibration"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_scanner_killed_twenty_times_resumes_to_a_complete_scan() {
    let root = store("kill");
    let mut seed: u64 = 0x5EED_1234;
    let mut random_ms = |low: u64, high: u64| {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        low + (seed >> 33) % (high - low)
    };
    let mut kills_mid_scan = 0;
    for _ in 0..20 {
        let mut command = crate::support::killable_rig(&root);
        match the_scan_folder(&root) {
            Some(dir) => command.arg("scan").arg("--resume").arg(&dir),
            // 16 × 33 frames: several times what 20 short runs capture, so every kill lands
            // mid-capture and the final resume still has work to do.
            None => command
                .args(SCAN)
                .args(["--views", "16", "--lights", "32", "--out"])
                .arg(&root),
        };
        let mut child = command
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(random_ms(50, 900)));
        let finished = child.try_wait().unwrap().is_some();
        child.kill().ok(); // SIGKILL
        child.wait().unwrap();
        kills_mid_scan += usize::from(!finished);
    }
    assert!(
        kills_mid_scan >= 10,
        "only {kills_mid_scan} kills landed before the scan finished"
    );
    let dir = the_scan_folder(&root).expect("some run got as far as creating the scan");
    let before_final = read_journal(&dir).unwrap().len();
    run(rig().arg("scan").arg("--resume").arg(&dir));
    assert_complete_and_clean(&dir);
    let quarantined = std::fs::read_dir(dir.join("quarantine"))
        .map(|d| d.count())
        .unwrap_or(0);
    eprintln!(
        "{kills_mid_scan} of 20 kills landed mid-scan; {before_final} frames committed by then; \
         {quarantined} uncommitted frame files quarantined and recaptured"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn damaged_frames_are_found_by_verify_and_recaptured_by_resume() {
    let root = store("damage");
    run(rig()
        .args(SCAN)
        .args(["--views", "3", "--lights", "4", "--out"])
        .arg(&root));
    let dir = the_scan_folder(&root).unwrap();
    let truncated = dir.join("views/v001/l002.png");
    let bytes = std::fs::read(&truncated).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let corrupted = dir.join("views/v002/l000.png");
    let mut bytes = std::fs::read(&corrupted).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x5A;
    std::fs::write(&corrupted, bytes).unwrap();
    std::fs::remove_file(dir.join("views/v000/dark.png")).unwrap();

    let verify = rig().arg("verify").arg(&dir).output().unwrap();
    assert!(
        !verify.status.success(),
        "verify must fail on a damaged scan"
    );
    let report = String::from_utf8_lossy(&verify.stdout);
    for damaged in [
        "views/v001/l002.png",
        "views/v002/l000.png",
        "views/v000/dark.png",
    ] {
        assert!(
            report.contains(damaged),
            "{damaged} not reported in:\n{report}"
        );
    }
    let problems = inspect(&dir).unwrap().problems;
    assert_eq!(problems.len(), 3, "{problems:?}");
    assert!(
        problems
            .iter()
            .any(|p| matches!(p, Problem::FileGone { .. }))
    );

    run(rig().arg("scan").arg("--resume").arg(&dir));
    assert!(inspect(&dir).unwrap().problems.is_empty());
    assert_eq!(
        std::fs::read_dir(dir.join("quarantine")).unwrap().count(),
        2,
        "damaged files are kept aside, not deleted"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

/// Starts a scan slow enough to interrupt (a 30 fps camera, 4 × 25 frames) and waits until it
/// has committed a few frames; returns the process and its folder.
fn a_scan_mid_capture(root: &Path) -> (std::process::Child, PathBuf) {
    let mut child = crate::support::killable_rig(root)
        .args([
            "scan",
            "--object",
            "vase",
            "--sim",
            "--resolution",
            "96x72",
            "--views",
            "4",
            "--lights",
            "24",
            "--out",
        ])
        .arg(root)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let folder = loop {
        if let Some(dir) = the_scan_folder(root)
            && read_journal(&dir).map(|j| j.len() >= 3).unwrap_or(false)
        {
            break dir;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the scan ended ({status}) before it was interrupted");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    (child, folder)
}

/// Sends `signal` (`INT`, `TERM`, `HUP`) to a scan mid-capture: it must finish the frame in
/// flight, say how to resume, leave only missing frames, and resume to a complete scan.
fn a_signal_leaves_a_resumable_scan(name: &str, signal: &str) {
    let root = store(name);
    let (child, folder) = a_scan_mid_capture(&root);
    let status = Command::new("kill")
        .args([&format!("-{signal}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let output = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "SIG{signal}: {:?}\n{stdout}{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        stdout.contains("scan interrupted") && stdout.contains("--resume"),
        "{stdout}"
    );
    // Only frames not yet captured are missing: nothing half-written, nothing uncommitted.
    let problems = inspect(&folder).unwrap().problems;
    assert!(!problems.is_empty(), "interrupted before the end");
    assert!(
        problems
            .iter()
            .all(|p| matches!(p, Problem::Missing { .. })),
        "{problems:?}"
    );
    run(rig()
        .arg("scan")
        .arg("--resume")
        .arg(&folder)
        .arg("--profile")
        .arg("default"));
    assert_complete_and_clean(&folder);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn ctrl_c_finishes_the_frame_in_flight_and_leaves_a_resumable_scan() {
    a_signal_leaves_a_resumable_scan("sigint", "INT");
}

#[test]
fn sigterm_is_handled_like_ctrl_c_and_leaves_a_resumable_scan() {
    a_signal_leaves_a_resumable_scan("sigterm", "TERM");
}

#[test]
fn sighup_is_handled_like_ctrl_c_and_leaves_a_resumable_scan() {
    a_signal_leaves_a_resumable_scan("sighup", "HUP");
}

/// A complete small scan in a fresh store named `name`: (store root, scan folder).
fn a_small_complete_scan(name: &str) -> (PathBuf, PathBuf) {
    let root = store(name);
    run(rig()
        .args(SCAN)
        .args(["--views", "2", "--lights", "3", "--out"])
        .arg(&root));
    let dir = the_scan_folder(&root).unwrap();
    (root, dir)
}

fn failure(command: &mut Command) -> String {
    let output = command.output().expect("run rig");
    assert!(
        !output.status.success(),
        "must fail:\n{}",
        String::from_utf8_lossy(&output.stdout)
    );
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn a_torn_last_journal_line_is_cut_off_and_its_frame_recaptured_on_resume() {
    // Power lost mid-append: half a line, or a whole line whose newline never made it. Either
    // way the append never completed, so the frame is not committed and the resume appends
    // its new line after the cut.
    for (case, keep_of_last_line) in [("half", 0.5), ("no-newline", 1.0)] {
        let (root, dir) = a_small_complete_scan(&format!("torn-{case}"));
        let journal = dir.join("journal.jsonl");
        let text = std::fs::read_to_string(&journal).unwrap();
        let body = text.strip_suffix('\n').unwrap();
        let last_start = body.rfind('\n').unwrap() + 1;
        let keep = last_start + ((body.len() - last_start) as f64 * keep_of_last_line) as usize;
        std::fs::write(&journal, &body[..keep]).unwrap();
        let lines_before = read_journal(&dir).unwrap().len();
        // Per view: dark, reference before, 3 lights, reference after.
        assert_eq!(
            lines_before,
            2 * 6 - 1,
            "{case}: the torn line is not committed"
        );

        run(rig().arg("scan").arg("--resume").arg(&dir));
        assert_complete_and_clean(&dir);
        assert!(std::fs::read_to_string(&journal).unwrap().ends_with('\n'));
        // The torn line's frame file had no journal line: kept aside, captured again.
        assert_eq!(
            std::fs::read_dir(dir.join("quarantine")).unwrap().count(),
            1,
            "{case}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}

#[test]
fn a_journal_line_naming_a_file_outside_the_scan_is_refused_and_nothing_outside_moves() {
    let (root, dir) = a_small_complete_scan("outside");
    let victim = root.join("victim.png");
    std::fs::write(&victim, b"not the scan's").unwrap();
    let journal = dir.join("journal.jsonl");
    let original = std::fs::read_to_string(&journal).unwrap();
    for bad in ["../../victim.png".to_string(), victim.display().to_string()] {
        let mut lines: Vec<String> = original.lines().map(String::from).collect();
        lines[1] = lines[1].replace("views/v000/ref-before.png", &bad);
        assert_ne!(lines[1], original.lines().nth(1).unwrap());
        std::fs::write(&journal, lines.join("\n") + "\n").unwrap();
        let error = failure(rig().arg("scan").arg("--resume").arg(&dir));
        assert!(
            error.contains("journal.jsonl line 2") && error.contains(&format!("{bad:?}")),
            "{error}"
        );
        let report = failure(rig().arg("verify").arg(&dir));
        assert!(report.contains("journal.jsonl line 2"), "{report}");
        assert_eq!(std::fs::read(&victim).unwrap(), b"not the scan's");
    }
    std::fs::write(&journal, &original).unwrap();

    // A view folder that is a link to another folder: its files are not the scan's.
    let elsewhere = root.join("elsewhere");
    std::fs::create_dir(&elsewhere).unwrap();
    std::fs::write(elsewhere.join("l000.png"), b"someone else's").unwrap();
    std::fs::write(elsewhere.join("l007.png"), b"someone else's").unwrap();
    std::fs::rename(dir.join("views/v001"), root.join("v001")).unwrap();
    std::os::unix::fs::symlink(&elsewhere, dir.join("views/v001")).unwrap();
    let error = failure(rig().arg("scan").arg("--resume").arg(&dir));
    assert!(
        error.contains("views/v001") && error.contains("symbolic link"),
        "{error}"
    );
    assert_eq!(
        std::fs::read_dir(&elsewhere).unwrap().count(),
        2,
        "nothing outside the scan folder is moved"
    );
    assert!(!dir.join("quarantine").exists());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn an_object_or_profile_name_that_would_leave_the_store_is_refused_and_nothing_is_created() {
    let root = store("names");
    let escaped = format!("rig-scan-escaped-{}", std::process::id());
    let outside = std::env::temp_dir().join(&escaped);
    for (flag, name) in [
        ("--object", format!("../{escaped}")),
        ("--object", outside.display().to_string()),
        ("--object", "a/b".to_string()),
        ("--object", "..".to_string()),
        ("--object", String::new()),
        ("--object", ".queue".to_string()),
        ("--profile", "../default".to_string()),
    ] {
        let mut command = rig();
        command.args([
            "scan",
            "--sim",
            "--fast-sim",
            "--views",
            "1",
            "--lights",
            "1",
        ]);
        if flag != "--object" {
            command.args(["--object", "vase"]);
        }
        command.arg("--out").arg(&root).arg(flag).arg(&name);
        let output = command.output().unwrap();
        let error = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{flag} {name:?}: {error}");
        assert!(error.contains("is not allowed"), "{flag} {name:?}: {error}");
    }
    assert!(!outside.exists(), "nothing outside the store");
    assert!(!root.exists(), "nothing in the store either");
    // A plain name still scans.
    run(rig()
        .args(SCAN)
        .args(["--views", "1", "--lights", "1", "--out"])
        .arg(&root));
    assert!(the_scan_folder(&root).is_some());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_second_resume_or_reconstruction_of_a_scan_being_captured_fails_at_once_naming_its_pid() {
    let root = store("lock");
    let (mut child, folder) = a_scan_mid_capture(&root);
    let holder = format!("pid {}", child.id());
    for command in [
        rig().arg("scan").arg("--resume").arg(&folder),
        rig()
            .arg("reconstruct")
            .arg(&folder)
            .args(["--device", "cpu"]),
    ] {
        let error = failure(command);
        assert!(
            error.contains("is in use by") && error.contains(&holder),
            "{error}"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "refused while the first scan still captures, not after it"
        );
    }
    // The lock dies with its holder: a killed scan resumes at once.
    child.kill().unwrap();
    child.wait().unwrap();
    run(rig().arg("scan").arg("--resume").arg(&folder));
    assert_complete_and_clean(&folder);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_scan_writer_holds_its_folder_until_dropped() {
    let (root, dir) = a_small_complete_scan("writer-lock");
    let writer = ScanWriter::reopen(&dir).unwrap();
    let error = ScanWriter::reopen(&dir).err().unwrap().to_string();
    assert!(
        error.contains(&format!("pid {} (capture)", std::process::id())),
        "{error}"
    );
    drop(writer);
    ScanWriter::reopen(&dir).unwrap();
    std::fs::remove_dir_all(&root).unwrap();
}

/// A tmpfs of `bytes` mounted on a fresh folder for one test, unmounted (lazily, so an open
/// file cannot keep it) when dropped.
struct SmallDisk {
    path: PathBuf,
}

impl SmallDisk {
    /// `None`, saying why, where this process may not mount (not root, or in a container
    /// without CAP_SYS_ADMIN).
    fn mount(name: &str, bytes: u64) -> Option<Self> {
        let path = std::env::temp_dir().join(format!("rig-disk-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&path).unwrap();
        let mounted = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(&path)
            .stderr(Stdio::piped())
            .output();
        match mounted {
            Ok(output) if output.status.success() => Some(Self { path }),
            other => {
                let _ = std::fs::remove_dir(&path);
                eprintln!(
                    "SKIPPED: cannot mount a {bytes}-byte tmpfs for the full-disk test ({}); run it as root",
                    match other {
                        Ok(output) => String::from_utf8_lossy(&output.stderr).trim().to_string(),
                        Err(e) => e.to_string(),
                    }
                );
                None
            }
        }
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.path).status();
        let _ = std::fs::remove_dir(&self.path);
    }
}

#[test]
fn a_full_disk_mid_scan_stops_it_naming_the_file_and_the_free_space_and_a_resume_finishes_it() {
    let Some(disk) = SmallDisk::mount("full", 1 << 20) else {
        return;
    };
    let root = disk.path.join("scans");
    std::fs::create_dir_all(&root).unwrap();
    // Fill the disk but for room for the scan folder and a few frames (a frame of this scan
    // takes about 12 KB), so the disk fills up mid-scan.
    let filler = disk.path.join("filler");
    let free = reconstruction::files::free_bytes(&disk.path).unwrap();
    std::fs::write(&filler, vec![0u8; (free - 80_000) as usize]).unwrap();

    let output = rig()
        .args(SCAN)
        .args(["--views", "2", "--lights", "8", "--out"])
        .arg(&root)
        .output()
        .unwrap();
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "the disk cannot hold the scan");
    let dir = the_scan_folder(&root).expect("the scan folder was created");
    assert!(
        error.contains(&format!("cannot write {}", dir.join("views").display()))
            && error.contains("the disk is full (")
            && error.contains("free on the file system holding it")
            && error.contains("No space left on device")
            && error.contains("rig scan --resume"),
        "{error}"
    );
    // Committed: some frames, each complete. Half-written: nothing (no temporary file, no
    // frame without its journal line, no torn journal line).
    let committed = read_journal(&dir).unwrap().len();
    assert!(
        committed > 0 && committed < 2 * 11,
        "the disk filled up mid-scan: {committed} frames"
    );
    assert!(
        std::fs::read_to_string(dir.join("journal.jsonl"))
            .unwrap()
            .ends_with('\n')
    );
    let problems = inspect(&dir).unwrap().problems;
    assert!(
        problems
            .iter()
            .all(|p| matches!(p, Problem::Missing { .. })),
        "{problems:?}"
    );
    // Per view: dark, reference before and after, 8 lights.
    assert_eq!(problems.len(), 2 * 11 - committed);

    std::fs::remove_file(&filler).unwrap();
    run(rig().arg("scan").arg("--resume").arg(&dir));
    assert_complete_and_clean(&dir);
}

#[test]
fn a_file_size_limit_mid_scan_stops_it_naming_the_file_and_the_limit_and_a_resume_finishes_it() {
    let root = store("fsize");
    // The rig process may write no file larger than 9000 bytes: the journal, manifest and
    // calibration fit, a dark frame (about 8.4 KB) fits, a lit frame (about 10 KB) does not.
    let mut command = rig();
    command
        .args(SCAN)
        .args(["--views", "2", "--lights", "8", "--out"])
        .arg(&root);
    // SAFETY: between fork and exec the closure only calls setrlimit and signal, both
    // async-signal-safe, on values it owns.
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(&mut command, || {
            let limit = libc::rlimit {
                rlim_cur: 9_000,
                rlim_max: 9_000,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &limit) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // Ignored, the write fails with EFBIG instead of the signal killing the process.
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    let output = command.output().unwrap();
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "no lit frame fits the limit");
    let dir = the_scan_folder(&root).expect("the scan folder was created");
    assert!(
        error.contains(&format!("cannot write {}", dir.join("views").display()))
            && error.contains("file-size limit (ulimit -f)")
            && error.contains("File too large"),
        "{error}"
    );
    let committed = read_journal(&dir).unwrap().len();
    assert!(committed >= 1, "the dark frame fitted");
    let problems = inspect(&dir).unwrap().problems;
    assert!(
        problems
            .iter()
            .all(|p| matches!(p, Problem::Missing { .. })),
        "nothing half-written: {problems:?}"
    );
    run(rig().arg("scan").arg("--resume").arg(&dir));
    assert_complete_and_clean(&dir);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn the_reference_led_is_chosen_on_the_command_line_and_one_the_rig_lacks_is_refused() {
    let root = store("reference-led");
    run(rig()
        .args(SCAN)
        .args([
            "--views",
            "1",
            "--lights",
            "4",
            "--reference-led",
            "2",
            "--out",
        ])
        .arg(&root));
    let dir = the_scan_folder(&root).unwrap();
    assert_complete_and_clean(&dir);
    let manifest = read_manifest(&dir).unwrap();
    assert_eq!(manifest.reference_led, Some(2));
    let curve = manifest.radiometry.and_then(|r| r.led_drift).unwrap();
    assert_eq!(curve.led, 2);
    // Steady simulated LEDs: no drift beyond the noise.
    assert!(curve.max_drift < 0.01, "{curve:?}");
    std::fs::remove_dir_all(&root).unwrap();

    let root = store("reference-led-bad");
    let error = failure(
        rig()
            .args(SCAN)
            .args([
                "--views",
                "1",
                "--lights",
                "4",
                "--reference-led",
                "9",
                "--out",
            ])
            .arg(&root),
    );
    assert!(
        error.contains("--reference-led 9") && error.contains("0–3"),
        "{error}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
