//! The overnight job queue: scans and reconstructions waiting for the rig, kept in an SQLite
//! database in the store root, and the runner that works through them.
//!
//! ```text
//! <store root>/.queue/
//!   queue.sqlite     jobs (state, attempts, times, folder, last message) and every attempt
//!   run.lock         held (flock) by the one `rig queue run` working on this store
//!   logs/<ID>.log    stdout and stderr of every attempt of job ID, with a status line each
//! ```
//!
//! A scan job is stored as its [`ScanRequest`] (JSON), checked when it is added; a
//! reconstruction as its folder and the extra arguments of `rig reconstruct`. A job runs as a
//! child process of the same binary (`rig queue exec-scan REQUEST`, `rig reconstruct DIR`),
//! so a crashing job never takes the queue down. The database is the truth about each job: a
//! scan's folder is chosen and recorded *before* its process starts (the request's
//! `scan_dir`), so after a crash or power loss the runner knows every folder and resumes it (a
//! resume request) instead of starting a second scan; a finished job is never started again.
//! This module is the database and its job model; [`runner`] is the worker loop and the child
//! processes.
//!
//! Not for: scheduling across several machines or several rigs per store (one runner per
//! store root, one capture at a time), nor priorities beyond first come, first served.

pub mod runner;

use crate::scan::ScanRequest;
use anyhow::{Context, Result, bail};
use rusqlite::{Connection, OptionalExtension, TransactionBehavior, params};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Folder of the queue inside the store root; hidden so it never looks like a scanned object.
pub const QUEUE_DIR: &str = ".queue";
/// The database file inside [`QUEUE_DIR`].
pub const DATABASE: &str = "queue.sqlite";
/// The runner's lock file inside [`QUEUE_DIR`].
pub const LOCK_FILE: &str = "run.lock";
/// The per-job log folder inside [`QUEUE_DIR`].
pub const LOG_DIR: &str = "logs";
/// Schema version in `PRAGMA user_version`; a newer database is refused, not misread.
/// Version 2 stores a scan job's [`ScanRequest`] as a JSON object in `args`; version 1 stored
/// `rig scan`'s argument list there ([`Queue::legacy_scan_jobs`] finds those rows, and the
/// command layer, which knows that command line, converts them).
const SCHEMA_VERSION: i64 = 2;
/// How long a statement waits for another connection's write (the runner's workers, `queue
/// add` from another terminal) before giving up; writes are tiny, so this is generous.
const BUSY_TIMEOUT: Duration = Duration::from_secs(30);

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL CHECK (kind IN ('scan', 'reconstruct')),
    state TEXT NOT NULL,
    target TEXT NOT NULL,
    args TEXT NOT NULL,
    cwd TEXT NOT NULL,
    folder TEXT,
    reconstruct_after INTEGER NOT NULL DEFAULT 0,
    reconstruct_args TEXT NOT NULL DEFAULT '[]',
    parent INTEGER REFERENCES jobs(id),
    attempts INTEGER NOT NULL DEFAULT 0,
    failures INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL,
    updated REAL NOT NULL,
    started REAL,
    finished REAL,
    not_before REAL,
    pid INTEGER,
    log TEXT,
    message TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS attempts (
    job INTEGER NOT NULL REFERENCES jobs(id),
    number INTEGER NOT NULL,
    command TEXT NOT NULL,
    started REAL NOT NULL,
    ended REAL,
    outcome TEXT,
    exit TEXT,
    message TEXT,
    PRIMARY KEY (job, number)
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (kind, state, id);
";

/// What a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobKind {
    /// A scan request: capture on the rig (one at a time).
    Scan,
    /// `rig reconstruct DIR`: GPU/CPU work on a finished scan (overlaps captures).
    Reconstruct,
}

impl JobKind {
    /// The name stored in the database and shown in `rig queue list`.
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Scan => "scan",
            JobKind::Reconstruct => "reconstruct",
        }
    }

    fn parse(text: &str) -> Result<Self> {
        Ok(match text {
            "scan" => JobKind::Scan,
            "reconstruct" => JobKind::Reconstruct,
            _ => bail!("unknown job kind {text:?} in the queue database"),
        })
    }
}

impl std::fmt::Display for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where a job stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobState {
    /// Waiting for its worker.
    Queued,
    /// Its process is running (or was, when the runner died: the next runner resumes it).
    Running,
    /// A transient fault stopped it; it runs again after its backoff (`not_before`).
    Retrying,
    /// Finished; never run again.
    Done,
    /// Ended for good; `message` says why.
    Failed,
    /// Cancelled by the operator.
    Cancelled,
}

impl JobState {
    /// The name stored in the database and shown in `rig queue list`.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Retrying => "retrying",
            JobState::Done => "done",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Whether the job has ended (done, failed or cancelled) and will not run again.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobState::Done | JobState::Failed | JobState::Cancelled
        )
    }

    fn parse(text: &str) -> Result<Self> {
        Ok(match text {
            "queued" => JobState::Queued,
            "running" => JobState::Running,
            "retrying" => JobState::Retrying,
            "done" => JobState::Done,
            "failed" => JobState::Failed,
            "cancelled" => JobState::Cancelled,
            _ => bail!("unknown job state {text:?} in the queue database"),
        })
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One job as the database holds it.
#[derive(Debug, Clone, Serialize)]
pub struct Job {
    /// Queue-wide id, in the order jobs were added.
    pub id: i64,
    /// Scan or reconstruction.
    pub kind: JobKind,
    /// Where it stands.
    pub state: JobState,
    /// A scan's object name, or the folder a reconstruction works on.
    pub target: String,
    /// A scan: what to capture. `None` for a reconstruction, and for a scan queued by a rig
    /// older than this one until it is converted ([`Queue::legacy_scan_jobs`]).
    pub scan: Option<ScanRequest>,
    /// A reconstruction's extra arguments of `rig reconstruct` (empty for a scan).
    pub args: Vec<String>,
    /// The working folder the job was added from; its attempts run there, so relative paths
    /// in its request or arguments are relative to it.
    pub cwd: PathBuf,
    /// The scan folder: for a scan, chosen before its first attempt starts; for a
    /// reconstruction, the folder it reconstructs.
    pub folder: Option<PathBuf>,
    /// A scan: queue its reconstruction when it is done.
    pub reconstruct_after: bool,
    /// A scan: the extra arguments of the reconstruction it queues.
    pub reconstruct_args: Vec<String>,
    /// A reconstruction queued by a scan: that scan's job id.
    pub parent: Option<i64>,
    /// Attempts started (interrupted ones included).
    pub attempts: u32,
    /// Attempts that failed (what the attempt limit counts; an interruption is no failure).
    pub failures: u32,
    /// When it was added (Unix seconds).
    pub created: f64,
    /// Its last change (Unix seconds).
    pub updated: f64,
    /// When its latest attempt started (Unix seconds).
    pub started: Option<f64>,
    /// When it ended (Unix seconds).
    pub finished: Option<f64>,
    /// A retrying job waits until then (Unix seconds).
    pub not_before: Option<f64>,
    /// The process of the running attempt.
    pub pid: Option<u32>,
    /// The job's log file (every attempt's output).
    pub log: Option<PathBuf>,
    /// The latest word on it: why it failed, what it is waiting for, where its output went.
    pub message: Option<String>,
    /// The operator asked to cancel it while it ran; the runner stops it.
    pub cancel_requested: bool,
}

impl Job {
    /// A scan job's request; an error for a job an older rig queued that was not converted
    /// (see [`Queue::legacy_scan_jobs`]), or for a reconstruction.
    pub fn scan_request(&self) -> Result<&ScanRequest> {
        self.scan.as_ref().with_context(|| {
            format!(
                "job {} has no scan request (queued by an older rig and not converted; \
                 `rig queue list` converts it)",
                self.id
            )
        })
    }
}

/// One attempt of a job.
#[derive(Debug, Clone, Serialize)]
pub struct Attempt {
    /// The job.
    pub job: i64,
    /// 1 for the first attempt.
    pub number: u32,
    /// The command line run (after the executable).
    pub command: Vec<String>,
    /// When it started (Unix seconds).
    pub started: f64,
    /// When it ended (Unix seconds); none while it runs or if the runner died under it.
    pub ended: Option<f64>,
    /// How it ended: done, transient, permanent, interrupted or cancelled.
    pub outcome: Option<String>,
    /// The process's exit: `exit N` or `signal N`.
    pub exit: Option<String>,
    /// What it said (its error line, or the status line).
    pub message: Option<String>,
}

/// What `cancel` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CancelOutcome {
    /// The job had not started (or was waiting to retry): it is cancelled.
    Cancelled,
    /// The job is running: the runner stops it and marks it cancelled.
    Requested,
}

/// Options of a scan job beyond its `rig scan` arguments.
#[derive(Debug, Clone, Default)]
pub struct ScanJobOptions {
    /// Queue no reconstruction when the scan is done.
    pub no_reconstruct: bool,
    /// Extra arguments of that reconstruction (`rig reconstruct DIR ARGS…`).
    pub reconstruct_args: Vec<String>,
}

/// Unix seconds now.
pub fn now() -> f64 {
    unix_seconds(SystemTime::now())
}

fn unix_seconds(time: SystemTime) -> f64 {
    time.duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64()
}

/// RFC 3339 of Unix seconds, for people and JSON.
pub fn rfc3339_of(unix: f64) -> String {
    crate::store::rfc3339(UNIX_EPOCH + Duration::from_secs_f64(unix.max(0.0)))
}

/// The queue of one store root.
pub struct Queue {
    root: PathBuf,
    conn: Connection,
}

impl Queue {
    /// Opens (creating if needed) the queue of the store at `root`.
    pub fn open(root: &Path) -> Result<Self> {
        let root = absolute(root)?;
        let dir = root.join(QUEUE_DIR);
        std::fs::create_dir_all(dir.join(LOG_DIR))
            .with_context(|| format!("cannot create the queue folder {}", dir.display()))?;
        let path = dir.join(DATABASE);
        let conn = Connection::open(&path)
            .with_context(|| format!("cannot open the queue database {}", path.display()))?;
        let context = || format!("cannot set up the queue database {}", path.display());
        conn.busy_timeout(BUSY_TIMEOUT).with_context(context)?;
        // WAL: readers (`queue list`) never block the runner, and a commit survives power loss
        // once it returns.
        conn.pragma_update(None, "journal_mode", "WAL")
            .with_context(context)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .with_context(context)?;
        let version: i64 = conn
            .query_row("PRAGMA user_version", [], |row| row.get(0))
            .with_context(context)?;
        if version > SCHEMA_VERSION {
            bail!(
                "the queue database {} has schema version {version}; this rig knows {SCHEMA_VERSION} (written by a newer rig?)",
                path.display()
            );
        }
        conn.execute_batch(SCHEMA).with_context(context)?;
        conn.pragma_update(None, "user_version", SCHEMA_VERSION)
            .with_context(context)?;
        Ok(Self { root, conn })
    }

    /// The store root (absolute).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The queue's folder in the store root.
    pub fn dir(&self) -> PathBuf {
        self.root.join(QUEUE_DIR)
    }

    /// Adds a scan job; the request is checked as `rig scan` checks it, so a job that could
    /// never run is refused now, not at night. Relative paths in it are relative to `cwd`.
    pub fn add_scan(
        &mut self,
        request: &ScanRequest,
        cwd: &Path,
        options: &ScanJobOptions,
    ) -> Result<i64> {
        request.validate()?;
        let (target, folder) = match (&request.resume, &request.object) {
            (Some(dir), _) => {
                let folder = cwd.join(dir);
                let object = crate::store::read_manifest(&folder)
                    .map(|m| m.object)
                    .unwrap_or_else(|_| folder.display().to_string());
                (object, Some(folder))
            }
            (None, Some(object)) => (object.clone(), None),
            (None, None) => bail!("a scan job needs --object NAME (or --resume DIR)"),
        };
        let now = now();
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT INTO jobs (kind, state, target, args, cwd, folder, reconstruct_after,
                               reconstruct_args, created, updated, message)
             VALUES ('scan', 'queued', ?1, ?2, ?3, ?4, ?5, ?6, ?7, ?7, 'waiting for the rig')",
            params![
                target,
                serde_json::to_string(request)?,
                path_text(cwd)?,
                folder.as_deref().map(path_text).transpose()?,
                !options.no_reconstruct,
                serde_json::to_string(&options.reconstruct_args)?,
                now,
            ],
        )?;
        let id = tx.last_insert_rowid();
        set_log(&tx, &self.root, id)?;
        tx.commit()?;
        Ok(id)
    }

    /// Adds a reconstruction of the scan folder `dir` (relative to `cwd`), with extra
    /// arguments for `rig reconstruct`. The folder is checked when the job runs, not now: a
    /// reconstruction may be queued for a scan that is still being captured.
    pub fn add_reconstruct(&mut self, dir: &Path, extra: &[String], cwd: &Path) -> Result<i64> {
        let folder = cwd.join(dir);
        let tx = self.conn.transaction()?;
        let id = insert_reconstruct(&tx, &self.root, &folder, extra, cwd, None)?;
        tx.commit()?;
        Ok(id)
    }

    /// The scan jobs queued by a rig older than this one, whose `args` are still `rig scan`'s
    /// argument list (schema version 1): id and list. [`Queue::convert_legacy_scan_job`]
    /// replaces each with its request; until then such a job has no [`Job::scan`].
    pub fn legacy_scan_jobs(&self) -> Result<Vec<(i64, Vec<String>)>> {
        let mut statement = self
            .conn
            .prepare("SELECT id, args FROM jobs WHERE kind = 'scan' ORDER BY id")?;
        let rows = statement.query_map([], |row| {
            Ok((row.get::<_, i64>(0)?, row.get::<_, String>(1)?))
        })?;
        let mut legacy = Vec::new();
        for row in rows {
            let (id, args) = row?;
            if is_legacy_argument_list(&args) {
                let list = serde_json::from_str(&args).with_context(|| {
                    format!("job {id}: its arguments in the queue database are not a JSON list")
                })?;
                legacy.push((id, list));
            }
        }
        Ok(legacy)
    }

    /// Stores `request` as legacy scan job `id`'s request, in place of its argument list.
    pub fn convert_legacy_scan_job(&mut self, id: i64, request: &ScanRequest) -> Result<()> {
        request.validate()?;
        let changed = self.conn.execute(
            "UPDATE jobs SET args = ?2 WHERE id = ?1 AND kind = 'scan' AND ltrim(args) LIKE '[%'",
            params![id, serde_json::to_string(request)?],
        )?;
        if changed != 1 {
            bail!("job {id} is not a scan job queued by an older rig");
        }
        Ok(())
    }

    /// Every job, oldest first.
    pub fn jobs(&self) -> Result<Vec<Job>> {
        let mut statement = self
            .conn
            .prepare(&format!("SELECT {JOB_COLUMNS} FROM jobs ORDER BY id"))?;
        let rows = statement.query_map([], read_job_row)?;
        rows.map(|row| row?.into_job()).collect()
    }

    /// One job.
    pub fn job(&self, id: i64) -> Result<Job> {
        self.find_job(id)?.with_context(|| {
            format!(
                "there is no job {id} in the queue of {}",
                self.root.display()
            )
        })
    }

    fn find_job(&self, id: i64) -> Result<Option<Job>> {
        self.conn
            .query_row(
                &format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?1"),
                [id],
                read_job_row,
            )
            .optional()?
            .map(RawJob::into_job)
            .transpose()
    }

    /// Every attempt of job `id`, first first.
    pub fn attempts(&self, id: i64) -> Result<Vec<Attempt>> {
        let mut statement = self.conn.prepare(
            "SELECT job, number, command, started, ended, outcome, exit, message
             FROM attempts WHERE job = ?1 ORDER BY number",
        )?;
        let rows = statement.query_map([id], |row| {
            Ok((
                row.get::<_, i64>(0)?,
                row.get::<_, u32>(1)?,
                row.get::<_, String>(2)?,
                row.get::<_, f64>(3)?,
                row.get::<_, Option<f64>>(4)?,
                row.get::<_, Option<String>>(5)?,
                row.get::<_, Option<String>>(6)?,
                row.get::<_, Option<String>>(7)?,
            ))
        })?;
        rows.map(|row| {
            let (job, number, command, started, ended, outcome, exit, message) = row?;
            Ok(Attempt {
                job,
                number,
                command: serde_json::from_str(&command)
                    .with_context(|| format!("job {job} attempt {number}: bad command"))?,
                started,
                ended,
                outcome,
                exit,
                message,
            })
        })
        .collect()
    }

    /// Cancels job `id`: at once if it is waiting; through the runner if it runs (the runner
    /// interrupts its process, so a scan stays resumable). A job that ended cannot be cancelled.
    pub fn cancel(&mut self, id: i64) -> Result<CancelOutcome> {
        let runner_alive = self.runner_alive()?;
        let tx = self
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let state: Option<String> = tx
            .query_row("SELECT state FROM jobs WHERE id = ?1", [id], |row| {
                row.get(0)
            })
            .optional()?;
        let state =
            JobState::parse(&state.with_context(|| format!("there is no job {id} in the queue"))?)?;
        let now = now();
        let outcome = match state {
            JobState::Queued | JobState::Retrying => CancelOutcome::Cancelled,
            // No runner holds the lock: nobody runs it, whatever the database says.
            JobState::Running if !runner_alive => CancelOutcome::Cancelled,
            JobState::Running => CancelOutcome::Requested,
            ended => {
                bail!("job {id} is already {ended}; only waiting or running jobs can be cancelled")
            }
        };
        match outcome {
            CancelOutcome::Cancelled => tx.execute(
                "UPDATE jobs SET state = 'cancelled', finished = ?2, updated = ?2, pid = NULL,
                        message = 'cancelled by the operator' WHERE id = ?1",
                params![id, now],
            )?,
            CancelOutcome::Requested => tx.execute(
                "UPDATE jobs SET cancel_requested = 1, updated = ?2,
                        message = 'cancel requested; the runner is stopping it' WHERE id = ?1",
                params![id, now],
            )?,
        };
        tx.commit()?;
        Ok(outcome)
    }

    /// Whether a `rig queue run` holds this store's lock right now.
    pub fn runner_alive(&self) -> Result<bool> {
        let path = self.dir().join(LOCK_FILE);
        let file = match std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
        {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
            Err(e) => return Err(e).with_context(|| format!("cannot open {}", path.display())),
        };
        match file.try_lock() {
            Ok(()) => Ok(false),
            Err(std::fs::TryLockError::WouldBlock) => Ok(true),
            Err(std::fs::TryLockError::Error(e)) => {
                Err(e).with_context(|| format!("cannot test the lock {}", path.display()))
            }
        }
    }

    /// The last line the job's log holds (what it was doing when last heard of).
    pub fn last_log_line(&self, job: &Job) -> Option<String> {
        let text = read_tail(job.log.as_deref()?, 4096).ok()?;
        text.lines()
            .rev()
            .map(str::trim)
            .find(|line| !line.is_empty())
            .map(str::to_string)
    }
}

/// The columns [`read_job_row`] reads, in its order.
const JOB_COLUMNS: &str = "id, kind, state, target, args, cwd, folder, reconstruct_after,
    reconstruct_args, parent, attempts, failures, created, updated, started, finished,
    not_before, pid, log, message, cancel_requested";

/// A job row before its text columns are parsed (rusqlite's row closure cannot return ours).
struct RawJob {
    id: i64,
    kind: String,
    state: String,
    target: String,
    args: String,
    cwd: String,
    folder: Option<String>,
    reconstruct_after: bool,
    reconstruct_args: String,
    parent: Option<i64>,
    attempts: u32,
    failures: u32,
    created: f64,
    updated: f64,
    started: Option<f64>,
    finished: Option<f64>,
    not_before: Option<f64>,
    pid: Option<u32>,
    log: Option<String>,
    message: Option<String>,
    cancel_requested: bool,
}

fn read_job_row(row: &rusqlite::Row<'_>) -> rusqlite::Result<RawJob> {
    Ok(RawJob {
        id: row.get(0)?,
        kind: row.get(1)?,
        state: row.get(2)?,
        target: row.get(3)?,
        args: row.get(4)?,
        cwd: row.get(5)?,
        folder: row.get(6)?,
        reconstruct_after: row.get(7)?,
        reconstruct_args: row.get(8)?,
        parent: row.get(9)?,
        attempts: row.get(10)?,
        failures: row.get(11)?,
        created: row.get(12)?,
        updated: row.get(13)?,
        started: row.get(14)?,
        finished: row.get(15)?,
        not_before: row.get(16)?,
        pid: row.get(17)?,
        log: row.get(18)?,
        message: row.get(19)?,
        cancel_requested: row.get(20)?,
    })
}

impl RawJob {
    fn into_job(self) -> Result<Job> {
        let id = self.id;
        let kind = JobKind::parse(&self.kind)?;
        let list = |text: &str, what: &str| -> Result<Vec<String>> {
            serde_json::from_str(text).with_context(|| {
                format!("job {id}: its {what} in the queue database are not a JSON list")
            })
        };
        Ok(Job {
            id,
            kind,
            state: JobState::parse(&self.state)?,
            target: self.target,
            scan: match kind {
                JobKind::Scan if is_legacy_argument_list(&self.args) => None,
                JobKind::Scan => Some(serde_json::from_str(&self.args).with_context(|| {
                    format!("job {id}: its scan request in the queue database is not readable")
                })?),
                JobKind::Reconstruct => None,
            },
            args: match kind {
                JobKind::Scan => Vec::new(),
                JobKind::Reconstruct => list(&self.args, "arguments")?,
            },
            cwd: PathBuf::from(self.cwd),
            folder: self.folder.map(PathBuf::from),
            reconstruct_after: self.reconstruct_after,
            reconstruct_args: list(&self.reconstruct_args, "reconstruction arguments")?,
            parent: self.parent,
            attempts: self.attempts,
            failures: self.failures,
            created: self.created,
            updated: self.updated,
            started: self.started,
            finished: self.finished,
            not_before: self.not_before,
            pid: self.pid,
            log: self.log.map(PathBuf::from),
            message: self.message,
            cancel_requested: self.cancel_requested,
        })
    }
}

/// Whether a scan job's stored `args` are a version-1 argument list rather than a request.
fn is_legacy_argument_list(args: &str) -> bool {
    args.trim_start().starts_with('[')
}

fn insert_reconstruct(
    tx: &rusqlite::Transaction<'_>,
    root: &Path,
    folder: &Path,
    extra: &[String],
    cwd: &Path,
    parent: Option<i64>,
) -> Result<i64> {
    let now = now();
    let folder_text = path_text(folder)?;
    tx.execute(
        "INSERT INTO jobs (kind, state, target, args, cwd, folder, parent, created, updated, message)
         VALUES ('reconstruct', 'queued', ?1, ?2, ?3, ?1, ?4, ?5, ?5, 'waiting for a reconstruction worker')",
        params![
            folder_text,
            serde_json::to_string(extra)?,
            path_text(cwd)?,
            parent,
            now
        ],
    )?;
    let id = tx.last_insert_rowid();
    set_log(tx, root, id)?;
    Ok(id)
}

fn set_log(tx: &rusqlite::Transaction<'_>, root: &Path, id: i64) -> Result<()> {
    let log = root.join(QUEUE_DIR).join(LOG_DIR).join(format!("{id}.log"));
    tx.execute(
        "UPDATE jobs SET log = ?2 WHERE id = ?1",
        params![id, path_text(&log)?],
    )?;
    Ok(())
}

fn path_text(path: &Path) -> Result<String> {
    path.to_str().map(str::to_string).with_context(|| {
        format!(
            "{} is not valid UTF-8; the queue stores paths as text",
            path.display()
        )
    })
}

/// `path` made absolute against the current folder (without resolving links: the folder
/// may not exist yet).
pub fn absolute(path: &Path) -> Result<PathBuf> {
    std::path::absolute(path).with_context(|| format!("cannot make {} absolute", path.display()))
}

/// The last `bytes` bytes of a file, as text (a log's tail).
pub(crate) fn read_tail(path: &Path, bytes: u64) -> Result<String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let length = file.metadata()?.len();
    file.seek(SeekFrom::Start(length.saturating_sub(bytes)))?;
    let mut tail = Vec::new();
    file.read_to_end(&mut tail)
        .with_context(|| format!("cannot read {}", path.display()))?;
    Ok(String::from_utf8_lossy(&tail).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("rig-queue-unit-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn args(text: &str) -> Vec<String> {
        text.split_whitespace().map(String::from).collect()
    }

    fn simulated_scan(object: &str) -> ScanRequest {
        let mut request = ScanRequest::new(
            object,
            crate::scan::RigRequest::Simulated(crate::scan::SimulatedRigRequest::default()),
        );
        request.plan.views = Some(3);
        request.plan.lights = Some(4);
        request
    }

    #[test]
    fn a_scan_job_keeps_its_request_and_a_bad_one_is_refused_as_rig_scan_would() {
        let root = store("add");
        let mut queue = Queue::open(&root).unwrap();
        let cwd = std::env::temp_dir();
        let scan = simulated_scan("cup");
        let id = queue
            .add_scan(&scan, &cwd, &ScanJobOptions::default())
            .unwrap();
        let job = queue.job(id).unwrap();
        assert_eq!(job.kind, JobKind::Scan);
        assert_eq!(job.state, JobState::Queued);
        assert_eq!(job.target, "cup");
        assert_eq!(job.scan.as_ref(), Some(&scan));
        assert!(job.args.is_empty());
        assert!(job.reconstruct_after);
        assert_eq!(
            job.folder, None,
            "a new scan's folder is chosen when it starts"
        );

        let error = queue
            .add_scan(&simulated_scan("../cup"), &cwd, &ScanJobOptions::default())
            .unwrap_err()
            .to_string();
        assert!(error.contains("object"), "{error}");
        let mut no_views = simulated_scan("cup");
        no_views.plan.views = Some(0);
        let error = queue
            .add_scan(&no_views, &cwd, &ScanJobOptions::default())
            .unwrap_err()
            .to_string();
        assert!(error.contains("--views"), "{error}");
        assert_eq!(
            queue.jobs().unwrap().len(),
            1,
            "refused jobs are not queued"
        );
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_scan_job_of_an_older_rig_is_found_and_converted_in_place() {
        let root = store("legacy");
        let mut queue = Queue::open(&root).unwrap();
        let cwd = std::env::temp_dir();
        let id = queue
            .add_scan(&simulated_scan("cup"), &cwd, &ScanJobOptions::default())
            .unwrap();
        // What a version-1 rig stored: the argument list of `rig scan`.
        queue
            .conn
            .execute(
                "UPDATE jobs SET args = ?2 WHERE id = ?1",
                params![id, r#"["--object","cup","--sim"]"#],
            )
            .unwrap();
        assert_eq!(queue.job(id).unwrap().scan, None);
        assert_eq!(
            queue.legacy_scan_jobs().unwrap(),
            vec![(id, args("--object cup --sim"))]
        );
        let request = simulated_scan("cup");
        queue.convert_legacy_scan_job(id, &request).unwrap();
        assert_eq!(queue.job(id).unwrap().scan, Some(request.clone()));
        assert!(queue.legacy_scan_jobs().unwrap().is_empty());
        let error = queue
            .convert_legacy_scan_job(id, &request)
            .unwrap_err()
            .to_string();
        assert!(error.contains("older rig"), "{error}");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn waiting_jobs_cancel_at_once_and_ended_ones_refuse() {
        let root = store("cancel");
        let mut queue = Queue::open(&root).unwrap();
        let cwd = std::env::temp_dir();
        let id = queue
            .add_reconstruct(Path::new("scans/cup/1"), &[], &cwd)
            .unwrap();
        assert_eq!(queue.cancel(id).unwrap(), CancelOutcome::Cancelled);
        let job = queue.job(id).unwrap();
        assert_eq!(job.state, JobState::Cancelled);
        assert_eq!(job.folder, Some(cwd.join("scans/cup/1")));
        let error = queue.cancel(id).unwrap_err().to_string();
        assert!(error.contains("already cancelled"), "{error}");
        assert!(
            queue
                .cancel(999)
                .unwrap_err()
                .to_string()
                .contains("no job 999")
        );
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn the_database_survives_reopening_and_a_newer_schema_is_refused() {
        let root = store("reopen");
        let id = {
            let mut queue = Queue::open(&root).unwrap();
            queue
                .add_reconstruct(
                    Path::new("/nowhere/scan"),
                    &args("--iters 10"),
                    Path::new("/"),
                )
                .unwrap()
        };
        let queue = Queue::open(&root).unwrap();
        let job = queue.job(id).unwrap();
        assert_eq!(job.args, args("--iters 10"));
        assert_eq!(
            job.log,
            Some(root.join(QUEUE_DIR).join(LOG_DIR).join(format!("{id}.log")))
        );
        queue
            .conn
            .pragma_update(None, "user_version", SCHEMA_VERSION + 1)
            .unwrap();
        drop(queue);
        let error = Queue::open(&root).err().unwrap().to_string();
        assert!(error.contains("newer rig"), "{error}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
