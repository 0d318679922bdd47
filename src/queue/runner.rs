//! `rig queue run`: works through the queue of one store. A capture worker runs the scan jobs
//! one at a time (one rig), a reconstruction worker runs the reconstructions of finished scans
//! meanwhile, each job as a child process whose output goes to the job's log.
//!
//! Exactly once: the runner holds the store's lock (`flock` on `.queue/run.lock`) for as long
//! as it runs, so no second runner works on the same jobs; a job's state changes in one
//! transaction with the work it records (a finished scan and the reconstruction it queues are
//! one commit); and a scan's folder is recorded before its process starts. After a crash or a
//! power cut, the next runner finds the jobs still marked running, makes sure their processes
//! are gone, and runs them again: a scan resumes its folder (a resume request), a
//! reconstruction resumes from its own checkpoint. Only failures count towards the attempt
//! limit; an interruption does not.

use super::{Job, JobKind, JobState, Queue, absolute, insert_reconstruct, now, read_tail};
use crate::scan::ScanRequest;
use crate::store::{ScanState, read_manifest, unused_scan_dir};
use anyhow::{Context, Result, bail};
use rusqlite::{OptionalExtension, TransactionBehavior, params};
use std::ffi::OsString;
use std::fs::File;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

/// Environment variable naming the job and attempt a child process runs for, so a runner that
/// finds a process left over from a dead runner knows it is that job's (and not a stranger
/// that reuses the pid).
pub const JOB_ENV: &str = "RIG_QUEUE_JOB";
/// How often a worker looks for work when the queue has none for it.
const IDLE_POLL: Duration = Duration::from_millis(250);
/// How often a worker checks on its running child.
const CHILD_POLL: Duration = Duration::from_millis(100);
/// How often (in child polls) the worker reads the database for a cancel request.
const CANCEL_CHECK_EVERY: u32 = 5;
/// How long an interrupted child may take to finish its frame in flight and stop.
const STOP_GRACE: Duration = Duration::from_secs(30);
/// How long a left-over process of a dead runner gets to die after SIGKILL.
const ORPHAN_GRACE: Duration = Duration::from_secs(10);
/// The longest backoff between attempts: an overnight queue should retry a flaky rig a few
/// times an hour, not once a day.
const MAX_BACKOFF: Duration = Duration::from_secs(15 * 60);
/// How much of a log's end is read for the attempt's error line.
const ERROR_TAIL_BYTES: u64 = 64 * 1024;

/// How `rig queue run` runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The `rig` executable the jobs run (normally this very one).
    pub exe: PathBuf,
    /// Keep waiting for new jobs when the queue is empty.
    pub forever: bool,
    /// Failed attempts a job may have before it fails for good.
    pub max_attempts: u32,
    /// Backoff after the first failed attempt; each further failure doubles it.
    pub retry_delay: Duration,
    /// Set to stop: no new job starts, running ones are interrupted (scans stay resumable)
    /// and return to the queue.
    pub stop: Arc<AtomicBool>,
}

impl RunOptions {
    /// Options for running `exe`, with the defaults of `rig queue run`.
    pub fn new(exe: PathBuf) -> Self {
        Self {
            exe,
            forever: false,
            max_attempts: 3,
            retry_delay: Duration::from_secs(30),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }
}

/// What a run did, counted over the jobs that ended (or were interrupted) during it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunSummary {
    /// Jobs that finished.
    pub done: usize,
    /// Jobs that failed for good.
    pub failed: usize,
    /// Jobs cancelled while running.
    pub cancelled: usize,
    /// Jobs interrupted by a stop, back in the queue.
    pub interrupted: usize,
    /// Jobs found running from a runner that died, back in the queue.
    pub recovered: usize,
}

impl RunSummary {
    fn add(&mut self, other: &RunSummary) {
        self.done += other.done;
        self.failed += other.failed;
        self.cancelled += other.cancelled;
        self.interrupted += other.interrupted;
        self.recovered += other.recovered;
    }
}

/// The command line (after the executable) of a reconstruction job. One place, so the
/// integrator can adjust it: `rig reconstruct DIR EXTRA…` (e.g. `--iters N` for quick runs).
pub fn reconstruct_command_line(scan_dir: &Path, extra: &[String]) -> Vec<OsString> {
    let mut argv: Vec<OsString> = vec!["reconstruct".into(), scan_dir.into()];
    argv.extend(extra.iter().map(OsString::from));
    argv
}

/// Whether `scan_dir` holds a finished reconstruction (the contract: `recon/mesh.ply` and
/// `recon/metrics.json`).
pub fn reconstruction_finished(scan_dir: &Path) -> bool {
    let recon = scan_dir.join("recon");
    recon.join("mesh.ply").is_file() && recon.join("metrics.json").is_file()
}

/// Whether a failure is worth another attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureKind {
    /// A device hiccup, a crash, a timeout: try again after the backoff.
    Transient,
    /// Bad arguments, a missing folder, a bad input: trying again cannot help.
    Permanent,
}

/// How a child process ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// It exited with this status.
    Code(i32),
    /// A signal ended it (a crash, or it was killed).
    Signal(i32),
}

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Exit::Code(code) => write!(f, "exit {code}"),
            Exit::Signal(signal) => write!(f, "signal {signal}"),
        }
    }
}

impl Exit {
    fn of(status: std::process::ExitStatus) -> Self {
        #[cfg(unix)]
        {
            use std::os::unix::process::ExitStatusExt;
            if let Some(signal) = status.signal() {
                return Exit::Signal(signal);
            }
        }
        Exit::Code(status.code().unwrap_or(-1))
    }
}

/// Exit status clap uses for a command line it refuses.
const USAGE_EXIT: i32 = 2;

/// Words of error messages that mean the rig (or the machine) had a passing fault. They come
/// from the drivers' typed errors (`rig::error`) and the scan command's own resume hint, which
/// it adds to every failure during capture (a device that stopped answering mid-scan).
const TRANSIENT_MARKS: [&str; 11] = [
    "it can be resumed",
    // Another process holds the scan folder's lock (store::ScanLock): it ends, then this runs.
    "is in use by",
    "did not answer",
    "disappeared",
    "delivered no frame",
    "did not finish within",
    "timed out",
    "no rig controller on",
    "cannot use camera",
    "device lost",
    "out of memory",
];

/// Classifies a failed attempt by how its process ended and the error line it printed: a
/// signal is a crash (transient: the job resumes), clap's usage status is permanent, and an
/// error is transient only when it names a passing fault (`TRANSIENT_MARKS`).
pub fn classify(exit: Exit, error_line: Option<&str>) -> FailureKind {
    match exit {
        Exit::Signal(_) => FailureKind::Transient,
        Exit::Code(USAGE_EXIT) => FailureKind::Permanent,
        Exit::Code(_) => {
            let line = error_line.unwrap_or_default().to_lowercase();
            if TRANSIENT_MARKS.iter().any(|mark| line.contains(mark)) {
                FailureKind::Transient
            } else {
                FailureKind::Permanent
            }
        }
    }
}

/// The wait before attempt `failures + 1`: `first`, doubling with each failure, at most
/// `MAX_BACKOFF`.
pub fn backoff(first: Duration, failures: u32) -> Duration {
    let doublings = failures.saturating_sub(1).min(20);
    first.saturating_mul(1 << doublings).min(MAX_BACKOFF)
}

/// The store's runner lock, held for as long as this value lives.
struct RunnerLock {
    _file: File,
}

impl RunnerLock {
    fn acquire(queue_dir: &Path) -> Result<Self> {
        let path = queue_dir.join(super::LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the queue lock {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                bail!(
                    "another `rig queue run` (pid {}) is working on this store: {} is locked; one runner per store",
                    holder.trim(),
                    path.display()
                );
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        // The pid is only for the message above; the lock itself is the flock.
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| writeln!(file, "{}", std::process::id()))
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(Self { _file: file })
    }
}

/// Works through the queue of the store at `root` until it is empty (or, with
/// `options.forever`, until `options.stop` is set). Fails only if the queue itself cannot be
/// worked (locked by another runner, database unreadable); job failures are recorded.
pub fn run(root: &Path, options: &RunOptions) -> Result<RunSummary> {
    let mut queue = Queue::open(root)?;
    let _lock = RunnerLock::acquire(&queue.dir())?;
    let mut summary = recover(&mut queue)?;
    announce_line(&format!(
        "queue run on {}: {} jobs waiting",
        queue.root().display(),
        pending_count(&queue)?
    ));
    let root = queue.root().to_path_buf();
    let results: Vec<Result<RunSummary>> = std::thread::scope(|scope| {
        let workers: Vec<_> = [JobKind::Scan, JobKind::Reconstruct]
            .into_iter()
            .map(|kind| {
                let root = &root;
                std::thread::Builder::new()
                    .name(format!("queue-{kind}"))
                    .spawn_scoped(scope, move || Worker::new(root, kind, options)?.work())
            })
            .collect();
        workers
            .into_iter()
            .map(|worker| match worker {
                Ok(handle) => handle
                    .join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a queue worker panicked"))),
                Err(e) => Err(anyhow::Error::new(e).context("cannot start a queue worker")),
            })
            .collect()
    });
    for result in results {
        summary.add(&result?);
    }
    Ok(summary)
}

fn pending_count(queue: &Queue) -> Result<i64> {
    Ok(queue.conn.query_row(
        "SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'retrying', 'running')",
        [],
        |row| row.get(0),
    )?)
}

/// Puts the jobs a dead runner left running back in the queue, after making sure their
/// processes are gone (a scan must not be resumed while an old process still writes to it).
fn recover(queue: &mut Queue) -> Result<RunSummary> {
    let mut summary = RunSummary::default();
    let stranded: Vec<Job> = queue
        .jobs()?
        .into_iter()
        .filter(|job| job.state == JobState::Running)
        .collect();
    for job in stranded {
        if let Some(pid) = job.pid {
            stop_orphan(pid, &job_marker(queue.root(), job.id, job.attempts));
        }
        let now = now();
        let (state, message) = if job.cancel_requested {
            (JobState::Cancelled, "cancelled by the operator".to_string())
        } else {
            (
                JobState::Queued,
                format!(
                    "attempt {} was interrupted (the queue runner stopped: crash or power loss); it resumes",
                    job.attempts
                ),
            )
        };
        let tx = queue.conn.transaction()?;
        tx.execute(
            "UPDATE attempts SET ended = ?3, outcome = 'interrupted',
                    message = 'the queue runner stopped while it ran'
             WHERE job = ?1 AND number = ?2 AND ended IS NULL",
            params![job.id, job.attempts, now],
        )?;
        tx.execute(
            "UPDATE jobs SET state = ?2, pid = NULL, updated = ?3, message = ?4,
                    finished = CASE WHEN ?2 = 'cancelled' THEN ?3 ELSE finished END
             WHERE id = ?1",
            params![job.id, state.as_str(), now, message],
        )?;
        tx.commit()?;
        append_status(&job, &format!("{} → {state}: {message}", JobState::Running));
        announce(&job, JobState::Running, state, &message);
        summary.recovered += 1;
    }
    Ok(summary)
}

/// The value of [`JOB_ENV`] for an attempt.
fn job_marker(root: &Path, job: i64, attempt: u32) -> String {
    format!("{}#{job}#{attempt}", root.display())
}

/// Kills the process `pid` if it is still the one started for `marker`, and waits for it to
/// be gone. Children die with their runner anyway (Linux parent-death signal); this covers a
/// child that outlived it all the same.
#[cfg(target_os = "linux")]
fn stop_orphan(pid: u32, marker: &str) {
    let expected = format!("{JOB_ENV}={marker}");
    let ours = || {
        std::fs::read(format!("/proc/{pid}/environ"))
            .map(|environ| {
                environ
                    .split(|&byte| byte == 0)
                    .any(|entry| entry == expected.as_bytes())
            })
            .unwrap_or(false)
    };
    if !ours() {
        return;
    }
    tracing::warn!(
        pid,
        "a job process of the previous queue runner is still alive; killing it"
    );
    // SAFETY: kill(2) with a pid we just saw running our job; no memory is involved.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGKILL);
    }
    let deadline = Instant::now() + ORPHAN_GRACE;
    while ours() && Instant::now() < deadline {
        std::thread::sleep(CHILD_POLL);
    }
}

#[cfg(not(target_os = "linux"))]
fn stop_orphan(_pid: u32, _marker: &str) {}

/// An attempt the worker has claimed: the database says it runs.
struct Claim {
    job: Job,
    attempt: u32,
    command: Vec<OsString>,
    /// Known before any process starts: the job is already complete (a runner died between
    /// its end and recording it), or its inputs are bad.
    verdict: Option<Verdict>,
}

/// How an attempt ended, as the queue sees it.
#[derive(Debug, Clone)]
enum Verdict {
    Done(String),
    Failed(FailureKind, String),
    Cancelled,
    Interrupted,
}

/// One worker: runs the jobs of one kind, one at a time.
struct Worker<'a> {
    queue: Queue,
    kind: JobKind,
    options: &'a RunOptions,
}

impl<'a> Worker<'a> {
    fn new(root: &Path, kind: JobKind, options: &'a RunOptions) -> Result<Self> {
        Ok(Self {
            queue: Queue::open(root)?,
            kind,
            options,
        })
    }

    fn stopping(&self) -> bool {
        self.options.stop.load(Ordering::SeqCst)
    }

    fn work(mut self) -> Result<RunSummary> {
        let mut summary = RunSummary::default();
        while !self.stopping() {
            if let Some(claim) = self.claim()? {
                let (job, verdict, exit) = self.execute(claim)?;
                match (self.record(&job, &verdict, exit)?, verdict) {
                    (JobState::Done, _) => summary.done += 1,
                    (JobState::Failed, _) => summary.failed += 1,
                    (JobState::Cancelled, _) => summary.cancelled += 1,
                    (_, Verdict::Interrupted) => summary.interrupted += 1,
                    _ => {}
                }
                continue;
            }
            if !self.options.forever && !self.work_may_come()? {
                break;
            }
            std::thread::sleep(IDLE_POLL);
        }
        Ok(summary)
    }

    /// Whether a job for this worker is waiting (perhaps in backoff) or may yet be queued: a
    /// reconstruction follows any scan that has not ended.
    fn work_may_come(&self) -> Result<bool> {
        let sql = match self.kind {
            JobKind::Scan => {
                "SELECT EXISTS (SELECT 1 FROM jobs WHERE kind = 'scan'
                                AND state IN ('queued', 'retrying'))"
            }
            JobKind::Reconstruct => {
                "SELECT EXISTS (SELECT 1 FROM jobs WHERE
                    (kind = 'reconstruct' AND state IN ('queued', 'retrying'))
                    OR (kind = 'scan' AND state IN ('queued', 'retrying', 'running')))"
            }
        };
        Ok(self.queue.conn.query_row(sql, [], |row| row.get(0))?)
    }

    /// Takes the oldest job of this worker's kind that may run now and marks it running, with
    /// its attempt and (for a new scan) its folder recorded, in one transaction.
    fn claim(&mut self) -> Result<Option<Claim>> {
        let now = now();
        let tx = self
            .queue
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let id: Option<i64> = tx
            .query_row(
                "SELECT id FROM jobs WHERE kind = ?1 AND state IN ('queued', 'retrying')
                   AND (not_before IS NULL OR not_before <= ?2) ORDER BY id LIMIT 1",
                params![self.kind.as_str(), now],
                |row| row.get(0),
            )
            .optional()?;
        let Some(id) = id else {
            return Ok(None);
        };
        let mut job = tx
            .query_row(
                &format!("SELECT {} FROM jobs WHERE id = ?1", super::JOB_COLUMNS),
                [id],
                super::read_job_row,
            )?
            .into_job()?;
        let (command, verdict) = match self.kind {
            JobKind::Scan => {
                let folder = match &job.folder {
                    Some(folder) => folder.clone(),
                    None => {
                        let folder = new_scan_folder(&tx, &job)?;
                        job.folder = Some(folder.clone());
                        folder
                    }
                };
                scan_attempt(&job, &folder, job.attempts + 1)?
            }
            JobKind::Reconstruct => {
                let folder = job
                    .folder
                    .clone()
                    .context("a reconstruction job without a folder")?;
                let command = reconstruct_command_line(&folder, &job.args);
                let verdict = reconstruct_inputs_problem(&folder)
                    .map(|reason| Verdict::Failed(FailureKind::Permanent, reason));
                (command, verdict)
            }
        };
        let attempt = job.attempts + 1;
        let command_text: Vec<String> = command
            .iter()
            .map(|part| part.to_string_lossy().into_owned())
            .collect();
        let message = format!("attempt {attempt}: rig {}", command_text.join(" "));
        tx.execute(
            "UPDATE jobs SET state = 'running', attempts = ?2, started = ?3, updated = ?3,
                    folder = ?4, not_before = NULL, pid = NULL, message = ?5 WHERE id = ?1",
            params![
                id,
                attempt,
                now,
                job.folder.as_deref().map(super::path_text).transpose()?,
                message
            ],
        )?;
        tx.execute(
            "INSERT INTO attempts (job, number, command, started) VALUES (?1, ?2, ?3, ?4)",
            params![id, attempt, serde_json::to_string(&command_text)?, now],
        )?;
        tx.commit()?;
        let from = job.state;
        job.state = JobState::Running;
        job.attempts = attempt;
        announce(&job, from, JobState::Running, &message);
        Ok(Some(Claim {
            job,
            attempt,
            command,
            verdict,
        }))
    }

    /// Runs the claimed attempt's process to its end (unless the verdict is already known).
    fn execute(&mut self, claim: Claim) -> Result<(Job, Verdict, Option<Exit>)> {
        let Claim {
            job,
            attempt,
            command,
            verdict,
        } = claim;
        if let Some(verdict) = verdict {
            return Ok((job, verdict, None));
        }
        let log_path = job.log.clone().context("a job without a log file")?;
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("cannot open the job log {}", log_path.display()))?;
        let shown: Vec<String> = command
            .iter()
            .map(|part| part.to_string_lossy().into_owned())
            .collect();
        writeln!(
            log,
            "=== {} queue: job {} attempt {attempt}: rig {}",
            crate::store::rfc3339(SystemTime::now()),
            job.id,
            shown.join(" ")
        )
        .with_context(|| format!("cannot write the job log {}", log_path.display()))?;
        let output_from = log.stream_position().unwrap_or(0);
        let mut child = match self.spawn(&job, attempt, &command, &log) {
            Ok(child) => child,
            Err(e) => {
                let reason = format!("cannot start {}: {e:#}", self.options.exe.display());
                return Ok((job, Verdict::Failed(FailureKind::Permanent, reason), None));
            }
        };
        self.queue.conn.execute(
            "UPDATE jobs SET pid = ?2 WHERE id = ?1",
            params![job.id, child.id()],
        )?;
        let (exit, cancelled, stopped) = self.wait(&job, &mut child)?;
        let error_line = error_line_since(&log_path, output_from);
        let folder = job.folder.clone().unwrap_or_default();
        let finished = match job.kind {
            JobKind::Scan => scan_complete(&folder),
            JobKind::Reconstruct => reconstruction_finished(&folder),
        };
        let verdict = if exit == Exit::Code(0) && finished {
            Verdict::Done(format!("finished: {}", folder.display()))
        } else if cancelled {
            Verdict::Cancelled
        } else if stopped {
            Verdict::Interrupted
        } else if exit == Exit::Code(0) {
            match job.kind {
                JobKind::Scan => Verdict::Failed(
                    FailureKind::Transient,
                    format!(
                        "rig scan stopped before every frame of {} was committed",
                        folder.display()
                    ),
                ),
                JobKind::Reconstruct => Verdict::Failed(
                    FailureKind::Permanent,
                    format!(
                        "rig reconstruct exited 0 but left no recon/mesh.ply and recon/metrics.json in {}",
                        folder.display()
                    ),
                ),
            }
        } else {
            let kind = classify(exit, error_line.as_deref());
            let said = error_line.unwrap_or_else(|| "no error message".into());
            Verdict::Failed(kind, format!("{said} ({exit}; log {})", log_path.display()))
        };
        Ok((job, verdict, Some(exit)))
    }

    fn spawn(&self, job: &Job, attempt: u32, command: &[OsString], log: &File) -> Result<Child> {
        let mut process = Command::new(&self.options.exe);
        process
            .args(command)
            .current_dir(&job.cwd)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log.try_clone()?)
            .env(JOB_ENV, job_marker(self.queue.root(), job.id, attempt));
        die_with_this_thread(&mut process);
        process
            .spawn()
            .with_context(|| format!("in {}", job.cwd.display()))
    }

    /// Waits for the child; interrupts it when the operator cancels the job or the runner is
    /// stopping. Returns its exit and whether it was cancelled or stopped.
    fn wait(&self, job: &Job, child: &mut Child) -> Result<(Exit, bool, bool)> {
        let mut polls = 0u32;
        let mut interrupted_at: Option<(Instant, bool)> = None;
        loop {
            if let Some(status) = child.try_wait()? {
                let (cancelled, stopped) = match interrupted_at {
                    Some((_, true)) => (true, false),
                    Some((_, false)) => (false, true),
                    None => (false, self.stopping()),
                };
                return Ok((Exit::of(status), cancelled, stopped));
            }
            polls += 1;
            match interrupted_at {
                None => {
                    let cancel = polls.is_multiple_of(CANCEL_CHECK_EVERY)
                        && self.cancel_requested(job.id)?;
                    if cancel || self.stopping() {
                        interrupt(child);
                        interrupted_at = Some((Instant::now(), cancel));
                    }
                }
                Some((since, _)) if since.elapsed() > STOP_GRACE => {
                    let _ = child.kill();
                }
                Some(_) => {}
            }
            std::thread::sleep(CHILD_POLL);
        }
    }

    fn cancel_requested(&self, id: i64) -> Result<bool> {
        Ok(self.queue.conn.query_row(
            "SELECT cancel_requested FROM jobs WHERE id = ?1",
            [id],
            |row| row.get(0),
        )?)
    }

    /// Writes the attempt's end: the job's new state, the attempt row, and for a finished scan
    /// its reconstruction, in one transaction; then the status lines. Returns the new state.
    fn record(&mut self, job: &Job, verdict: &Verdict, exit: Option<Exit>) -> Result<JobState> {
        let now = now();
        let root = self.queue.root.clone();
        let tx = self
            .queue
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let failures = job.failures + u32::from(matches!(verdict, Verdict::Failed(..)));
        let (state, outcome, message, not_before) = match verdict {
            Verdict::Done(message) => (JobState::Done, "done", message.clone(), None),
            Verdict::Cancelled => (
                JobState::Cancelled,
                "cancelled",
                "cancelled by the operator".to_string(),
                None,
            ),
            Verdict::Interrupted => (
                JobState::Queued,
                "interrupted",
                format!(
                    "attempt {} was interrupted by a stop; it resumes",
                    job.attempts
                ),
                None,
            ),
            Verdict::Failed(FailureKind::Permanent, reason) => {
                (JobState::Failed, "permanent", reason.clone(), None)
            }
            Verdict::Failed(FailureKind::Transient, reason)
                if failures >= self.options.max_attempts =>
            {
                (
                    JobState::Failed,
                    "transient",
                    format!("gave up after {failures} failed attempts: {reason}"),
                    None,
                )
            }
            Verdict::Failed(FailureKind::Transient, reason) => {
                let wait = backoff(self.options.retry_delay, failures);
                (
                    JobState::Retrying,
                    "transient",
                    format!(
                        "attempt {} failed, retrying in {:.1} s: {reason}",
                        job.attempts,
                        wait.as_secs_f64()
                    ),
                    Some(now + wait.as_secs_f64()),
                )
            }
        };
        let finished = state.is_final().then_some(now);
        tx.execute(
            "UPDATE jobs SET state = ?2, failures = ?3, updated = ?4, finished = ?5,
                    not_before = ?6, pid = NULL, message = ?7 WHERE id = ?1",
            params![
                job.id,
                state.as_str(),
                failures,
                now,
                finished,
                not_before,
                message
            ],
        )?;
        tx.execute(
            "UPDATE attempts SET ended = ?3, outcome = ?4, message = ?5, exit = ?6
             WHERE job = ?1 AND number = ?2",
            params![
                job.id,
                job.attempts,
                now,
                outcome,
                message,
                exit.map(|exit| exit.to_string())
            ],
        )?;
        let mut follow_up = None;
        if state == JobState::Done
            && job.kind == JobKind::Scan
            && job.reconstruct_after
            && let Some(folder) = &job.folder
        {
            follow_up = Some(insert_reconstruct(
                &tx,
                &root,
                folder,
                &job.reconstruct_args,
                &job.cwd,
                Some(job.id),
            )?);
        }
        tx.commit()?;
        let line = format!("{} → {state}: {message}", JobState::Running);
        append_status(job, &line);
        announce(job, JobState::Running, state, &message);
        if let Some(id) = follow_up {
            announce_line(&format!(
                "job {id} reconstruct queued for the scan of job {}",
                job.id
            ));
        }
        Ok(state)
    }
}

/// The command of a scan attempt: resume the folder if it exists, else start the scan into it
/// (`rig queue exec-scan REQUEST`). A folder already complete needs no process at all.
fn scan_attempt(
    job: &Job,
    folder: &Path,
    attempt: u32,
) -> Result<(Vec<OsString>, Option<Verdict>)> {
    let queued = job.scan_request()?;
    let mut request = if folder.join(reconstruction::scan::MANIFEST).is_file() {
        ScanRequest::resume(folder)
    } else if queued.resume.is_some() {
        let reason = format!(
            "scan folder {} does not exist (or has no scan.toml); nothing to resume",
            folder.display()
        );
        let command = exec_scan_command_line(&ScanRequest::resume(folder))?;
        return Ok((
            command,
            Some(Verdict::Failed(FailureKind::Permanent, reason)),
        ));
    } else {
        ScanRequest {
            scan_dir: Some(folder.to_path_buf()),
            ..queued.clone()
        }
    };
    if request.resume.is_some() {
        if scan_complete(folder) {
            let verdict = Verdict::Done(format!("already complete: {}", folder.display()));
            return Ok((exec_scan_command_line(&request)?, Some(verdict)));
        }
        // The operator's word on where a GRBL table stands holds for the first attempt only:
        // a failed attempt may have turned the table since.
        if attempt == 1 {
            request.grbl_assume_position_deg = queued.grbl_assume_position_deg;
        }
    }
    Ok((exec_scan_command_line(&request)?, None))
}

/// `rig queue exec-scan REQUEST`: the child process that runs one scan request (as JSON).
pub fn exec_scan_command_line(request: &ScanRequest) -> Result<Vec<OsString>> {
    Ok(vec![
        "queue".into(),
        EXEC_SCAN.into(),
        serde_json::to_string(request)?.into(),
    ])
}

/// The hidden `rig queue` subcommand the runner starts a scan attempt with.
pub const EXEC_SCAN: &str = "exec-scan";

fn scan_complete(folder: &Path) -> bool {
    read_manifest(folder).is_ok_and(|manifest| manifest.state == ScanState::Complete)
}

/// Why a reconstruction of `folder` cannot run, if it cannot.
fn reconstruct_inputs_problem(folder: &Path) -> Option<String> {
    if !folder.is_dir() {
        return Some(format!("scan folder {} does not exist", folder.display()));
    }
    match read_manifest(folder) {
        Err(e) => Some(format!("{} is not a scan folder: {e:#}", folder.display())),
        Ok(manifest) if manifest.state != ScanState::Complete => Some(format!(
            "scan {} is not complete; finish it with `rig scan --resume {}` and queue its reconstruction again",
            folder.display(),
            folder.display()
        )),
        Ok(_) => None,
    }
}

/// A new scan's folder, `OUT/OBJECT/TIMESTAMP` as `rig scan` names it, unused on disk (its
/// staging folder included) and by any other job.
fn new_scan_folder(tx: &rusqlite::Transaction<'_>, job: &Job) -> Result<PathBuf> {
    let request = job.scan_request()?;
    let object = request
        .object
        .as_deref()
        .context("a scan job without an object")?;
    // `rig queue add scan` records the store root when the job names none.
    let out = request
        .store
        .as_ref()
        .context("a scan job without a store root (queued by an older rig?)")?;
    let out = absolute(&job.cwd.join(out))?;
    unused_scan_dir(&out, object, SystemTime::now(), |candidate| {
        let text = super::path_text(candidate)?;
        Ok(tx.query_row(
            "SELECT EXISTS (SELECT 1 FROM jobs WHERE folder = ?1)",
            [text],
            |row| row.get(0),
        )?)
    })
}

/// The last `error: …` line the attempt printed (main prints every failure so; clap too),
/// without its prefix; else its last line.
fn error_line_since(log: &Path, from: u64) -> Option<String> {
    let length = std::fs::metadata(log).ok()?.len();
    let text = read_tail(log, length.saturating_sub(from).min(ERROR_TAIL_BYTES)).ok()?;
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    lines
        .iter()
        .rev()
        .find_map(|line| {
            line.strip_prefix("error:")
                .map(|rest| rest.trim().to_string())
        })
        .or_else(|| lines.last().map(|line| line.to_string()))
}

/// Asks the child to stop as Ctrl-C would (a scan then commits its frame in flight and stays
/// resumable); where there are no signals, kills it.
fn interrupt(child: &mut Child) {
    #[cfg(unix)]
    {
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        unsafe {
            libc::kill(child.id() as libc::pid_t, libc::SIGINT);
        }
    }
    #[cfg(not(unix))]
    {
        let _ = child.kill();
    }
}

/// Makes the child die with the thread that starts it (the worker, which lives as long as the
/// runner): if the runner is killed, its jobs stop too rather than run on unwatched, and the
/// next runner resumes them.
#[cfg(target_os = "linux")]
fn die_with_this_thread(process: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: the closure runs between fork and exec and calls only async-signal-safe
    // functions (prctl, getppid), allocating nothing.
    unsafe {
        process.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The runner died before prctl took effect: do not run unwatched.
            if libc::getppid() != parent {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_this_thread(_process: &mut Command) {}

/// The status line of a transition, on stdout (the runner's log) and as a tracing record.
fn announce(job: &Job, from: JobState, to: JobState, detail: &str) {
    tracing::info!(job = job.id, kind = %job.kind, target = %job.target, %from, %to, detail, "queue job");
    announce_line(&format!(
        "job {} {} {}: {from} → {to} ({detail})",
        job.id, job.kind, job.target
    ));
}

fn announce_line(line: &str) {
    println!("{} {line}", crate::store::rfc3339(SystemTime::now()));
}

/// Appends a status line to the job's own log, so the log ends with how the job stands.
fn append_status(job: &Job, line: &str) {
    let Some(path) = &job.log else { return };
    let written = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .and_then(|mut log| {
            writeln!(
                log,
                "=== {} queue: job {} {line}",
                crate::store::rfc3339(SystemTime::now()),
                job.id
            )
        });
    if let Err(e) = written {
        tracing::warn!(log = %path.display(), "cannot append to the job log: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crashes_and_device_faults_are_transient_bad_inputs_permanent() {
        assert_eq!(classify(Exit::Signal(9), None), FailureKind::Transient);
        assert_eq!(
            classify(
                Exit::Code(1),
                Some(
                    "view 2, Light(5): camera sim delivered no frame within 2s: scan stopped; it can be resumed: rig scan --resume x"
                )
            ),
            FailureKind::Transient
        );
        assert_eq!(
            classify(
                Exit::Code(1),
                Some("controller on /dev/ttyACM0 did not answer Home after 3 attempts")
            ),
            FailureKind::Transient
        );
        assert_eq!(
            classify(Exit::Code(1), Some("mesh file /x.obj does not exist")),
            FailureKind::Permanent
        );
        assert_eq!(
            classify(
                Exit::Code(USAGE_EXIT),
                Some("unrecognized subcommand 'reconstruct'")
            ),
            FailureKind::Permanent
        );
        assert_eq!(classify(Exit::Code(1), None), FailureKind::Permanent);
        // `rig scan` words a refusal so that it is not retried (crate::scan::run), and a scan
        // folder held by another process so that it is.
        assert_eq!(
            classify(
                Exit::Code(1),
                Some(
                    "scan stopped by a refusal that retrying cannot fix; fix its cause, then continue with: rig scan --resume x: view 0, Light(200): controller on /dev/pts/3 refused SetLight: a value is out of range"
                )
            ),
            FailureKind::Permanent
        );
        assert_eq!(
            classify(
                Exit::Code(1),
                Some(
                    "cannot resume x: scan folder x is in use by pid 42 (capture): x/scan.lock is locked"
                )
            ),
            FailureKind::Transient
        );
    }

    #[test]
    fn backoff_doubles_from_the_first_delay_up_to_its_cap() {
        let first = Duration::from_secs(10);
        assert_eq!(backoff(first, 1), Duration::from_secs(10));
        assert_eq!(backoff(first, 2), Duration::from_secs(20));
        assert_eq!(backoff(first, 3), Duration::from_secs(40));
        assert_eq!(backoff(first, 40), MAX_BACKOFF);
    }

    #[test]
    fn the_error_line_is_the_attempts_last_error() {
        let path = std::env::temp_dir().join(format!("rig-queue-log-{}.log", std::process::id()));
        std::fs::write(&path, "error: an earlier attempt\n=== attempt 2\n").unwrap();
        let from = std::fs::metadata(&path).unwrap().len();
        let mut log = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        writeln!(
            log,
            "scanning into x\nerror: mesh file /x.obj does not exist\n"
        )
        .unwrap();
        assert_eq!(
            error_line_since(&path, from).as_deref(),
            Some("mesh file /x.obj does not exist")
        );
        writeln!(log, "=== 2026 queue: status").unwrap();
        let from = std::fs::metadata(&path).unwrap().len();
        writeln!(log, "Killed").unwrap();
        assert_eq!(error_line_since(&path, from).as_deref(), Some("Killed"));
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn the_reconstruct_command_line_names_the_folder_then_the_extra_arguments() {
        let argv =
            reconstruct_command_line(Path::new("/s/cup/1"), &["--iters".into(), "50".into()]);
        assert_eq!(
            argv,
            ["reconstruct", "/s/cup/1", "--iters", "50"].map(OsString::from)
        );
    }
}
