//! `rig queue` as the overnight operator meets it: a queue of simulated scans and their
//! reconstructions runs to completion; `rig queue run` killed (SIGKILL) mid-scan and started
//! again completes every job exactly once; a job process that crashes is retried and resumes
//! its scan; a job with bad inputs ends failed with a clear reason while the queue goes on; a
//! running job can be cancelled; and no two runners work one store.

use mvps_rig::queue::{Job, JobKind, JobState, Queue};
use mvps_rig::store::{ScanState, inspect, read_journal, read_manifest};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A small simulated scan: 3 views × 4 lights (+ dark frames) of 80×64 pixels.
const SMALL_SCAN: &[&str] = &[
    "--sim",
    "--fast-sim",
    "--views",
    "3",
    "--lights",
    "4",
    "--resolution",
    "80x64",
];
/// A slower camera for the scans a test interrupts, so "mid-scan" lasts long enough to see.
const SLOW_CAMERA: &[&str] = &["--camera-fps", "25"];
/// Extra `rig reconstruct` arguments for the queued reconstructions, so they stay quick in CI
/// (a few seconds each: the mesh is not meant to be good); passed as `--reconstruct-arg=ARG`.
const RECONSTRUCT_ARGS: &[&str] = &[
    "--iters",
    "20",
    "--resolution",
    "32",
    "--ps",
    "least-squares",
    "--rays",
    "32",
    "--samples",
    "16",
];
/// Generous bound on any one `rig queue run` in these tests, so a hang fails instead of
/// blocking CI (not a timing assertion: a healthy run takes seconds).
const RUN_DEADLINE: Duration = Duration::from_secs(300);

use crate::support::quiet_rig as rig;

fn store(name: &str) -> PathBuf {
    crate::support::scratch(&format!("queue-{name}"))
}

fn queue(root: &Path, args: &[&str]) -> Output {
    rig()
        .arg("queue")
        .arg("--store")
        .arg(root)
        .args(args)
        .output()
        .expect("run rig queue")
}

fn succeed(output: Output) -> String {
    assert!(
        output.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn add_scan(root: &Path, object: &str, extra: &[&str]) {
    let mut args = vec!["add", "scan", "--object", object];
    args.extend_from_slice(SMALL_SCAN);
    args.extend_from_slice(extra);
    let reconstruct: Vec<String> = RECONSTRUCT_ARGS
        .iter()
        .map(|a| format!("--reconstruct-arg={a}"))
        .collect();
    args.extend(reconstruct.iter().map(String::as_str));
    succeed(queue(root, &args));
}

fn start_runner(root: &Path) -> Child {
    crate::support::killable_rig(root)
        .arg("queue")
        .arg("--store")
        .arg(root)
        .args(["run", "--retry-delay", "0.2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start rig queue run")
}

/// Runs `rig queue run` until the queue is empty; returns its stdout (the status lines).
fn run_to_completion(root: &Path) -> String {
    let mut runner = start_runner(root);
    let started = Instant::now();
    while runner.try_wait().unwrap().is_none() {
        if started.elapsed() > RUN_DEADLINE {
            let _ = runner.kill();
            panic!("rig queue run did not finish within {RUN_DEADLINE:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    succeed(runner.wait_with_output().unwrap())
}

fn jobs(root: &Path) -> Vec<Job> {
    Queue::open(root).unwrap().jobs().unwrap()
}

/// Polls the queue until `condition` holds for its jobs (bounded, like [`RUN_DEADLINE`]).
fn wait_for(root: &Path, what: &str, condition: impl Fn(&[Job]) -> bool) -> Vec<Job> {
    let started = Instant::now();
    loop {
        let jobs = jobs(root);
        if condition(&jobs) {
            return jobs;
        }
        assert!(
            started.elapsed() < RUN_DEADLINE,
            "waited in vain for {what}: {jobs:#?}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Whether a job's scan is mid-capture: its folder exists, some frames are committed, not all.
fn mid_scan(job: &Job) -> bool {
    job.state == JobState::Running
        && job.folder.as_deref().is_some_and(|folder| {
            read_manifest(folder).is_ok_and(|m| m.state == ScanState::Capturing)
                && read_journal(folder).is_ok_and(|lines| lines.len() >= 2)
        })
}

/// Every planned frame of the scan has exactly one journal line and a matching file.
fn assert_scanned_exactly_once(folder: &Path) {
    let manifest = read_manifest(folder).unwrap();
    assert_eq!(manifest.state, ScanState::Complete, "{}", folder.display());
    let inspection = inspect(folder).unwrap();
    assert!(inspection.problems.is_empty(), "{:?}", inspection.problems);
    let mut lines: HashMap<_, usize> = HashMap::new();
    for entry in read_journal(folder).unwrap() {
        *lines.entry((entry.view, entry.frame)).or_default() += 1;
    }
    for frame in manifest.planned_frames() {
        assert_eq!(
            lines.get(&frame),
            Some(&1),
            "frame {frame:?} of {}",
            folder.display()
        );
    }
    assert_eq!(lines.len(), manifest.planned_frames().len());
}

/// The scan folders of `object` in the store; fails on a staging folder left behind.
fn scan_folders(root: &Path, object: &str) -> Vec<PathBuf> {
    let mut folders: Vec<PathBuf> = std::fs::read_dir(root.join(object))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    folders.sort();
    assert!(
        folders
            .iter()
            .all(|f| !f.file_name().unwrap().to_string_lossy().starts_with('.')),
        "a staging folder was left: {folders:?}"
    );
    folders
}

fn scan_jobs(jobs: &[Job]) -> Vec<&Job> {
    jobs.iter().filter(|j| j.kind == JobKind::Scan).collect()
}

fn reconstruct_available() -> bool {
    rig()
        .args(["reconstruct", "--help"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap()
        .success()
}

#[test]
fn a_queue_of_simulated_scans_and_reconstructions_runs_to_completion() {
    let root = store("complete");
    add_scan(&root, "cup", &[]);
    add_scan(&root, "vase", &["--no-reconstruct"]);
    add_scan(&root, "bowl", &["--material", "textured"]);
    let outside = root.join("elsewhere").join("scan");
    succeed(queue(
        &root,
        &["add", "reconstruct", outside.to_str().unwrap()],
    ));

    let log = run_to_completion(&root);
    let jobs = jobs(&root);
    let scans = scan_jobs(&jobs);
    assert_eq!(scans.len(), 3);
    for scan in &scans {
        assert_eq!(scan.state, JobState::Done, "{scan:#?}");
        assert_eq!(scan.attempts, 1);
        let folder = scan.folder.as_deref().unwrap();
        assert_eq!(folder.parent().unwrap(), root.join(&scan.target));
        assert_scanned_exactly_once(folder);
        assert_eq!(scan_folders(&root, &scan.target), [folder.to_path_buf()]);
        assert!(log.contains(&format!(
            "job {} scan {}: running → done",
            scan.id, scan.target
        )));
    }
    // The finished scans queued their reconstructions (not the --no-reconstruct one).
    let follow_ups: Vec<&Job> = jobs.iter().filter(|j| j.parent.is_some()).collect();
    let parents: Vec<i64> = follow_ups.iter().map(|j| j.parent.unwrap()).collect();
    assert_eq!(parents, [scans[0].id, scans[2].id]);
    for job in &follow_ups {
        assert_eq!(job.kind, JobKind::Reconstruct);
        let parent = scans.iter().find(|s| Some(s.id) == job.parent).unwrap();
        assert_eq!(job.folder, parent.folder);
        assert_eq!(job.args, RECONSTRUCT_ARGS);
    }
    // The reconstruction of a folder that does not exist fails at once, naming it.
    let missing = jobs
        .iter()
        .find(|j| j.target == outside.to_str().unwrap())
        .unwrap();
    assert_eq!(missing.state, JobState::Failed);
    assert!(
        missing
            .message
            .as_deref()
            .unwrap()
            .contains("does not exist")
    );

    // Needs `rig reconstruct` (merged by the integrator): until then the queued
    // reconstructions end failed, with clap's reason, and everything else still completes.
    if reconstruct_available() {
        for job in &follow_ups {
            assert_eq!(job.state, JobState::Done, "{job:#?}");
            let folder = job.folder.as_deref().unwrap();
            assert!(folder.join("recon/mesh.ply").is_file());
            assert!(folder.join("recon/metrics.json").is_file());
        }
    } else {
        eprintln!("rig reconstruct is not in this build: its jobs must fail with the reason");
        for job in &follow_ups {
            assert_eq!(job.state, JobState::Failed, "{job:#?}");
            assert_eq!(job.attempts, 1, "a usage error is not retried");
            let message = job.message.as_deref().unwrap();
            assert!(message.contains("reconstruct"), "{message}");
        }
    }

    let list = succeed(queue(&root, &["list"]));
    assert!(list.contains("no queue runner"), "{list}");
    for scan in &scans {
        let row = list
            .lines()
            .find(|l| l.starts_with(&format!("{} ", scan.id)))
            .unwrap();
        assert!(row.contains("done") && row.contains(&scan.target), "{row}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&succeed(queue(&root, &["list", "--json"]))).unwrap();
    assert_eq!(json["jobs"].as_array().unwrap().len(), jobs.len());
    assert_eq!(json["jobs"][0]["state"], "done");
    assert_eq!(json["jobs"][0]["attempt_log"][0]["outcome"], "done");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn killing_queue_run_mid_scan_and_starting_it_again_completes_every_job_exactly_once() {
    let root = store("kill");
    for _ in 0..3 {
        add_scan(
            &root,
            "vase",
            &[&["--no-reconstruct"], SLOW_CAMERA].concat(),
        );
    }
    let mut runner = start_runner(&root);
    // Mid-scan of the second job, so the first is done and the third not started.
    let at_kill = wait_for(&root, "the second scan mid-capture", |jobs| {
        mid_scan(&jobs[1])
    });
    runner.kill().unwrap();
    runner.wait().unwrap();
    assert_eq!(at_kill[0].state, JobState::Done);
    assert_eq!(at_kill[2].state, JobState::Queued);
    let killed = &at_kill[1];

    // The scan process dies with its runner (Linux parent-death signal): nothing writes to
    // the folder while nobody watches it.
    #[cfg(target_os = "linux")]
    if let Some(pid) = jobs(&root)[1].pid {
        let started = Instant::now();
        while Path::new(&format!("/proc/{pid}/environ")).exists()
            && std::fs::read(format!("/proc/{pid}/environ")).is_ok_and(|e| !e.is_empty())
        {
            assert!(
                started.elapsed() < RUN_DEADLINE,
                "scan process {pid} outlived its runner"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let list = succeed(queue(&root, &["list"]));
    let row = list.lines().find(|l| l.starts_with("2 ")).unwrap();
    assert!(
        row.contains("stuck"),
        "a job whose runner died shows it: {row}"
    );

    let log = run_to_completion(&root);
    assert!(
        log.contains("running → queued"),
        "the restart says it resumes: {log}"
    );
    let jobs = jobs(&root);
    for job in &jobs {
        assert_eq!(job.state, JobState::Done, "{job:#?}");
        assert_scanned_exactly_once(job.folder.as_deref().unwrap());
    }
    let folders = scan_folders(&root, "vase");
    assert_eq!(
        folders.len(),
        3,
        "one folder per job, no second start: {folders:?}"
    );
    let queue = Queue::open(&root).unwrap();
    assert_eq!(
        jobs[1].folder, killed.folder,
        "the killed scan kept its folder"
    );
    let attempts = queue.attempts(jobs[1].id).unwrap();
    assert_eq!(attempts.len(), 2, "{attempts:#?}");
    assert_eq!(attempts[0].outcome.as_deref(), Some("interrupted"));
    assert_eq!(attempts[1].outcome.as_deref(), Some("done"));
    // The second attempt continues the folder: `rig queue exec-scan REQUEST`, a resume.
    let request: mvps_rig::scan::ScanRequest = attempts[1]
        .command
        .last()
        .and_then(|json| serde_json::from_str(json).ok())
        .unwrap_or_else(|| panic!("no scan request in {attempts:#?}"));
    assert_eq!(attempts[1].command[..2], ["queue", "exec-scan"]);
    assert_eq!(request.resume, killed.folder, "{attempts:#?}");
    assert_eq!(jobs[1].failures, 0, "an interruption is no failure");
    for job in [&jobs[0], &jobs[2]] {
        assert_eq!(queue.attempts(job.id).unwrap().len(), 1, "{job:#?}");
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_job_process_that_crashes_is_retried_and_resumes_its_scan() {
    let root = store("crash");
    add_scan(&root, "cup", &[&["--no-reconstruct"], SLOW_CAMERA].concat());
    let mut runner = start_runner(&root);
    let running = wait_for(&root, "the scan mid-capture", |jobs| mid_scan(&jobs[0]));
    let pid = running[0].pid.expect("a running job records its pid");
    // The job's own process crashes; the runner must carry on.
    assert!(
        Command::new("kill")
            .args(["-KILL", &pid.to_string()])
            .status()
            .unwrap()
            .success()
    );
    let started = Instant::now();
    while runner.try_wait().unwrap().is_none() {
        assert!(started.elapsed() < RUN_DEADLINE, "rig queue run hung");
        std::thread::sleep(Duration::from_millis(50));
    }
    let log = succeed(runner.wait_with_output().unwrap());
    assert!(log.contains("running → retrying"), "{log}");
    let job = &jobs(&root)[0];
    assert_eq!(job.state, JobState::Done, "{job:#?}");
    assert_eq!((job.attempts, job.failures), (2, 1));
    assert_scanned_exactly_once(job.folder.as_deref().unwrap());
    assert_eq!(scan_folders(&root, "cup").len(), 1);
    let attempts = Queue::open(&root).unwrap().attempts(job.id).unwrap();
    assert_eq!(attempts[0].outcome.as_deref(), Some("transient"));
    assert_eq!(attempts[0].exit.as_deref(), Some("signal 9"));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_job_whose_inputs_are_bad_ends_failed_with_a_clear_reason_and_the_queue_goes_on() {
    let root = store("bad");
    add_scan(
        &root,
        "teapot",
        &["--mesh", "/nonexistent/teapot.obj", "--no-reconstruct"],
    );
    let missing = root.join("teapot").join("never-scanned");
    succeed(queue(
        &root,
        &["add", "reconstruct", missing.to_str().unwrap()],
    ));
    add_scan(&root, "cup", &["--no-reconstruct"]);

    run_to_completion(&root);
    let jobs = jobs(&root);
    let bad_scan = &jobs[0];
    assert_eq!(bad_scan.state, JobState::Failed);
    assert_eq!(bad_scan.attempts, 1, "a bad input is not retried");
    let reason = bad_scan.message.as_deref().unwrap();
    assert!(
        reason.contains("mesh file /nonexistent/teapot.obj does not exist"),
        "{reason}"
    );
    let bad_reconstruct = &jobs[1];
    assert_eq!(bad_reconstruct.state, JobState::Failed);
    let reason = bad_reconstruct.message.as_deref().unwrap();
    assert!(
        reason.contains(&format!("scan folder {} does not exist", missing.display())),
        "{reason}"
    );
    assert_eq!(jobs[2].state, JobState::Done, "the queue went on");
    assert_scanned_exactly_once(jobs[2].folder.as_deref().unwrap());

    let list = succeed(queue(&root, &["list"]));
    let row = list.lines().find(|l| l.starts_with("1 ")).unwrap();
    assert!(row.contains("failed") && row.contains("mesh file"), "{row}");
    let log = std::fs::read_to_string(bad_scan.log.as_deref().unwrap()).unwrap();
    assert!(log.trim_end().ends_with(reason_tail(bad_scan)), "{log}");
    let refused = queue(&root, &["cancel", "1"]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("already failed"));
    let _ = std::fs::remove_dir_all(&root);
}

/// The end of a job's message, which its log's closing status line repeats.
fn reason_tail(job: &Job) -> &str {
    let message = job.message.as_deref().unwrap();
    &message[message.len().saturating_sub(30)..]
}

#[test]
fn queue_add_refuses_what_rig_scan_refuses_and_queues_nothing() {
    let root = store("refuse");
    let output = queue(
        &root,
        &["add", "scan", "--object", "cup", "--mesh", "m.obj"],
    );
    assert_eq!(output.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&output.stderr).contains("--sim"));
    let output = queue(
        &root,
        &["add", "scan", "--object", "cup", "--sim", "--scan-dir", "x"],
    );
    assert!(!output.status.success());
    // An object name that would put the scan outside the store.
    let output = queue(&root, &["add", "scan", "--object", "../cup", "--sim"]);
    assert!(!output.status.success());
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(
        error.contains("object name \"../cup\" is not allowed"),
        "{error}"
    );
    assert!(Queue::open(&root).unwrap().jobs().unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_running_scan_can_be_cancelled_and_no_second_runner_works_the_store() {
    let root = store("cancel");
    add_scan(&root, "cup", &[&["--no-reconstruct"], SLOW_CAMERA].concat());
    add_scan(&root, "vase", &["--no-reconstruct"]);
    let mut runner = start_runner(&root);
    let running = wait_for(&root, "the scan mid-capture", |jobs| mid_scan(&jobs[0]));

    let second = queue(&root, &["run"]);
    assert!(!second.status.success(), "a second runner must refuse");
    assert!(
        String::from_utf8_lossy(&second.stderr).contains("another `rig queue run`"),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    let cancel = succeed(queue(&root, &["cancel", "1"]));
    assert!(cancel.contains("stops it"), "{cancel}");

    let started = Instant::now();
    while runner.try_wait().unwrap().is_none() {
        assert!(started.elapsed() < RUN_DEADLINE, "rig queue run hung");
        std::thread::sleep(Duration::from_millis(50));
    }
    succeed(runner.wait_with_output().unwrap());
    let jobs = jobs(&root);
    assert_eq!(jobs[0].state, JobState::Cancelled, "{:#?}", jobs[0]);
    assert_eq!(jobs[1].state, JobState::Done, "the queue went on");
    // The cancelled scan was interrupted cleanly: resumable, nothing damaged.
    let folder = running[0].folder.as_deref().unwrap();
    assert_eq!(read_manifest(folder).unwrap().state, ScanState::Capturing);
    let inspection = inspect(folder).unwrap();
    assert!(
        inspection
            .problems
            .iter()
            .all(|p| matches!(p, mvps_rig::store::Problem::Missing { .. })),
        "{:?}",
        inspection.problems
    );
    let _ = std::fs::remove_dir_all(&root);
}
