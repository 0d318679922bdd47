//! `rig queue`: the overnight job queue of a store. `add scan` (every option of `rig scan`),
//! `add reconstruct DIR`, `list`, `cancel ID` and `run`; the queue itself is
//! [`crate::queue`]. A scan job is stored as the [`ScanRequest`] its arguments make; the
//! runner's child process for it is the hidden `rig queue exec-scan REQUEST`.

use super::args::{ReconstructArgs, ScanArgs};
use crate::queue::runner::{self, RunOptions};
use crate::queue::{CancelOutcome, Job, JobKind, JobState, Queue, ScanJobOptions, absolute, now};
use crate::scan::{ScanRequest, run_scan};
use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// Arguments of `rig queue`.
#[derive(Debug, Args)]
pub struct QueueArgs {
    /// What to do with the queue.
    #[command(subcommand)]
    pub command: QueueCommand,
}

/// The `rig queue` subcommands.
#[derive(Debug, Subcommand)]
pub enum QueueCommand {
    /// Queue a job: a scan (followed by its reconstruction) or a reconstruction.
    #[command(subcommand)]
    Add(Box<AddCommand>),
    /// Show every job: state, attempts, age and the latest word on it.
    List(ListArgs),
    /// Cancel a waiting job, or stop a running one (a scan stays resumable).
    Cancel(CancelArgs),
    /// Work through the queue: captures one at a time, reconstructions meanwhile.
    Run(RunArgs),
    /// Run one scan request (JSON): the runner's child process for a scan attempt.
    #[command(name = runner::EXEC_SCAN, hide = true)]
    ExecScan(ExecScanArgs),
}

/// Arguments of the hidden `rig queue exec-scan`.
#[derive(Debug, Args)]
pub struct ExecScanArgs {
    /// The scan request, as the queue stores it (JSON).
    pub request: String,
}

/// The kinds of job `rig queue add` queues.
#[derive(Debug, Subcommand)]
pub enum AddCommand {
    /// A scan, with every option of `rig scan`; its reconstruction is queued when it is done.
    Scan(Box<AddScanArgs>),
    /// A reconstruction of a scan folder (`rig reconstruct DIR`).
    Reconstruct(AddReconstructArgs),
}

/// Arguments of `rig queue add scan`.
#[derive(Debug, Args)]
pub struct AddScanArgs {
    /// The scan, exactly as `rig scan` takes it.
    #[command(flatten)]
    pub scan: ScanArgs,
    /// Do not queue the scan's reconstruction.
    #[arg(long)]
    pub no_reconstruct: bool,
    /// An extra argument of the reconstruction (repeat it: --reconstruct-arg=--iters
    /// --reconstruct-arg=200).
    #[arg(
        long = "reconstruct-arg",
        value_name = "ARG",
        allow_hyphen_values = true
    )]
    pub reconstruct_args: Vec<String>,
}

/// Arguments of `rig queue add reconstruct`.
#[derive(Debug, Args)]
pub struct AddReconstructArgs {
    /// The scan folder to reconstruct.
    pub dir: PathBuf,
    /// An extra argument of `rig reconstruct` (repeatable).
    #[arg(
        long = "reconstruct-arg",
        value_name = "ARG",
        allow_hyphen_values = true
    )]
    pub reconstruct_args: Vec<String>,
}

/// Arguments of `rig queue list`.
#[derive(Debug, Args)]
pub struct ListArgs {
    /// One JSON document (jobs with their attempts) instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `rig queue cancel`.
#[derive(Debug, Args)]
pub struct CancelArgs {
    /// The job's id (the first column of `rig queue list`).
    pub id: i64,
}

/// Arguments of `rig queue run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Keep waiting for new jobs when the queue is empty (until Ctrl-C).
    #[arg(long)]
    pub forever: bool,
    /// Failed attempts a job may have before it fails for good.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_attempts: u32,
    /// Wait after a job's first failed attempt, seconds; it doubles with each further failure
    /// (at most 15 minutes).
    #[arg(long, default_value_t = 30.0, value_parser = parse_seconds)]
    pub retry_delay: f64,
}

fn parse_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(seconds) if seconds.is_finite() && (0.0..=86_400.0).contains(&seconds) => Ok(seconds),
        _ => Err(format!(
            "{text:?} is not a number of seconds between 0 and 86400"
        )),
    }
}

/// [`QueueCommand`] with the boxed arguments unboxed, to match on.
enum Command {
    Add(AddCommand),
    List(ListArgs),
    Cancel(CancelArgs),
    Run(RunArgs),
    ExecScan(ExecScanArgs),
}

/// Runs `rig queue`.
///
/// The queue lives in the store root (`--store`, else rig.toml's `store`, else `./scans`), in
/// ROOT/.queue; scans go to ROOT/OBJECT/TIMESTAMP unless a scan job says `--out`.
pub async fn run(args: QueueArgs, store_flag: Option<&Path>) -> Result<()> {
    let store = crate::config::store_root(store_flag)?;
    let cwd = std::env::current_dir().context("cannot read the current folder")?;
    let command = match args.command {
        QueueCommand::Add(add) => Command::Add(*add),
        QueueCommand::List(list) => Command::List(list),
        QueueCommand::Cancel(cancel) => Command::Cancel(cancel),
        QueueCommand::Run(run) => Command::Run(run),
        QueueCommand::ExecScan(exec) => Command::ExecScan(exec),
    };
    match command {
        Command::Add(AddCommand::Scan(scan)) => {
            if scan.scan.scan_dir.is_some() {
                bail!(
                    "--scan-dir is for the queue to choose; a scan job goes to --out/OBJECT/TIMESTAMP"
                );
            }
            let mut request = scan.scan.into_request()?;
            request.store.get_or_insert_with(|| store.clone());
            if !scan.no_reconstruct {
                check_reconstruct_arguments(&scan.reconstruct_args)?;
            }
            let options = ScanJobOptions {
                no_reconstruct: scan.no_reconstruct,
                reconstruct_args: scan.reconstruct_args,
            };
            let mut queue = open_queue(&store)?;
            let id = queue.add_scan(&request, &cwd, &options)?;
            println!("queued job {id}: {}", describe_scan(&request));
            Ok(())
        }
        Command::Add(AddCommand::Reconstruct(reconstruct)) => {
            check_reconstruct_arguments(&reconstruct.reconstruct_args)?;
            let mut queue = open_queue(&store)?;
            let id =
                queue.add_reconstruct(&reconstruct.dir, &reconstruct.reconstruct_args, &cwd)?;
            println!("queued job {id}: rig reconstruct {}", queue.job(id)?.target);
            Ok(())
        }
        Command::List(list) => {
            let queue = open_queue(&store)?;
            if list.json {
                println!("{}", serde_json::to_string_pretty(&list_json(&queue)?)?);
            } else {
                print!("{}", list_table(&queue, &cwd)?);
            }
            Ok(())
        }
        Command::Cancel(cancel) => {
            let mut queue = open_queue(&store)?;
            match queue.cancel(cancel.id)? {
                CancelOutcome::Cancelled => println!("job {} cancelled", cancel.id),
                CancelOutcome::Requested => println!(
                    "job {} is running; the queue runner stops it and marks it cancelled",
                    cancel.id
                ),
            }
            Ok(())
        }
        Command::Run(run) => {
            let exe = std::env::current_exe().context("cannot find the rig executable")?;
            let mut options = RunOptions::new(exe);
            options.forever = run.forever;
            options.max_attempts = run.max_attempts;
            options.retry_delay = Duration::from_secs_f64(run.retry_delay);
            let stop = Arc::clone(&options.stop);
            tokio::spawn(async move {
                if tokio::signal::ctrl_c().await.is_ok() {
                    eprintln!("interrupted: stopping the running jobs (scans stay resumable)");
                    stop.store(true, Ordering::SeqCst);
                }
            });
            drop(open_queue(&store)?);
            let runner_store = store.clone();
            let summary = tokio::task::spawn_blocking(move || runner::run(&runner_store, &options))
                .await
                .context("the queue runner panicked")??;
            println!(
                "queue run ended: {} done, {} failed, {} cancelled, {} interrupted, {} resumed from a previous run (rig queue --store {} list)",
                summary.done,
                summary.failed,
                summary.cancelled,
                summary.interrupted,
                summary.recovered,
                store.display()
            );
            Ok(())
        }
        Command::ExecScan(exec) => {
            let request: ScanRequest = serde_json::from_str(&exec.request)
                .context("the scan request given to `rig queue exec-scan` is not readable")?;
            let summary = run_scan(request).await?;
            // Not println!: the runner may be gone with its end of the log (see `rig scan`).
            let _ = writeln!(std::io::stdout(), "{}", summary.outcome_line());
            Ok(())
        }
    }
}

/// Opens the store's queue, converting the scan jobs an older rig queued as `rig scan`
/// argument lists into requests (this layer knows that command line; the queue does not).
/// A list that no longer parses is left as it is, with a warning, and that job fails when
/// it is claimed, naming why.
fn open_queue(store: &Path) -> Result<Queue> {
    let mut queue = Queue::open(store)?;
    for (id, argv) in queue.legacy_scan_jobs()? {
        match legacy_scan_request(&argv) {
            Ok(request) => queue.convert_legacy_scan_job(id, &request)?,
            Err(error) => eprintln!("warning: job {id}: {error:#}"),
        }
    }
    Ok(queue)
}

/// `rig scan`'s arguments alone: a stored argument list parsed exactly as `rig scan` parses it.
#[derive(Debug, clap::Parser)]
#[command(name = "rig scan")]
struct ScanLine {
    #[command(flatten)]
    scan: ScanArgs,
}

/// The request a version-1 job's `rig scan` argument list makes.
fn legacy_scan_request(argv: &[String]) -> Result<ScanRequest> {
    use clap::Parser;
    let words = std::iter::once("rig scan".to_string()).chain(argv.iter().cloned());
    match ScanLine::try_parse_from(words) {
        Ok(line) => line.scan.into_request(),
        Err(e) => bail!(
            "`rig scan {}` is not a valid scan: {}",
            argv.join(" "),
            e.render().to_string().trim()
        ),
    }
}

/// `rig reconstruct`'s arguments alone, to check a queued reconstruction's.
#[derive(Debug, clap::Parser)]
#[command(name = "rig reconstruct")]
struct ReconstructLine {
    #[command(flatten)]
    reconstruct: ReconstructArgs,
}

/// Refuses extra `rig reconstruct` arguments that `rig reconstruct` would refuse (an unknown
/// flag, a bad value, a conflict), now rather than when the job runs at night. They are kept
/// as given: the job runs `rig reconstruct DIR ARGS…`, and the queue never reads them.
fn check_reconstruct_arguments(extra: &[String]) -> Result<()> {
    use clap::Parser;
    let words = ["rig reconstruct".to_string(), "SCAN".to_string()]
        .into_iter()
        .chain(extra.iter().cloned());
    match ReconstructLine::try_parse_from(words) {
        Ok(_) => Ok(()),
        Err(e) => bail!(
            "the reconstruction's arguments `{}` are not valid: {}",
            extra.join(" "),
            e.render().to_string().trim()
        ),
    }
}

/// One line naming what a scan job captures, for the operator.
fn describe_scan(request: &ScanRequest) -> String {
    let what = match (&request.resume, &request.object) {
        (Some(dir), _) => format!("resume {}", dir.display()),
        (None, object) => format!("scan {}", object.as_deref().unwrap_or("?")),
    };
    let rig = match &request.rig {
        crate::scan::RigRequest::Simulated(sim) => format!(
            "on the simulated rig ({}, {}, {}x{})",
            sim.mesh, sim.material, sim.resolution.0, sim.resolution.1
        ),
        crate::scan::RigRequest::Hardware(devices) => match (&devices.port, &devices.camera) {
            (Some(port), Some(camera)) => format!("on the rig at {port} with camera {camera}"),
            _ => "on the rig rig.toml names".to_string(),
        },
    };
    match &request.store {
        Some(store) if request.resume.is_none() => {
            format!("{what} {rig} into {}", store.display())
        }
        _ => format!("{what} {rig}"),
    }
}

/// `rig queue list --json`: the store, whether a runner is at work, every job with its
/// attempts.
fn list_json(queue: &Queue) -> Result<serde_json::Value> {
    let mut jobs = Vec::new();
    for job in queue.jobs()? {
        let mut value = serde_json::to_value(&job)?;
        value["attempt_log"] = serde_json::to_value(queue.attempts(job.id)?)?;
        value["created_at"] = crate::queue::rfc3339_of(job.created).into();
        jobs.push(value);
    }
    Ok(serde_json::json!({
        "store": queue.root(),
        "runner_alive": queue.runner_alive()?,
        "jobs": jobs,
    }))
}

/// Longest message shown in the table (the full one is in `--json` and the job's log).
const TABLE_MESSAGE_CHARS: usize = 110;

/// `rig queue list`: one line per job, then a count per state and whether a runner is at work.
pub fn list_table(queue: &Queue, cwd: &Path) -> Result<String> {
    let jobs = queue.jobs()?;
    let runner_alive = queue.runner_alive()?;
    let now = now();
    let mut rows = vec![[
        "ID".to_string(),
        "KIND".into(),
        "STATE".into(),
        "TRIES".into(),
        "AGE".into(),
        "TARGET".into(),
        "MESSAGE".into(),
    ]];
    for job in &jobs {
        let state = match job.state {
            JobState::Running if !runner_alive => "running (stuck: no runner)".to_string(),
            state => state.to_string(),
        };
        rows.push([
            job.id.to_string(),
            job.kind.to_string(),
            state,
            job.attempts.to_string(),
            age(now - job.created),
            target(job, cwd),
            shorten(&message(queue, job, runner_alive, now), TABLE_MESSAGE_CHARS),
        ]);
    }
    let widths: Vec<usize> = (0..7)
        .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
        .collect();
    let mut table = String::new();
    for row in &rows {
        let mut line = String::new();
        for (c, cell) in row.iter().enumerate() {
            if c + 1 == row.len() {
                line.push_str(cell);
            } else {
                line.push_str(&format!("{cell:<width$}  ", width = widths[c]));
            }
        }
        table.push_str(line.trim_end());
        table.push('\n');
    }
    let count = |state: JobState| jobs.iter().filter(|j| j.state == state).count();
    table.push_str(&format!(
        "{} jobs: {} queued, {} running, {} retrying, {} done, {} failed, {} cancelled; {}\n",
        jobs.len(),
        count(JobState::Queued),
        count(JobState::Running),
        count(JobState::Retrying),
        count(JobState::Done),
        count(JobState::Failed),
        count(JobState::Cancelled),
        if runner_alive {
            "a queue runner is at work"
        } else {
            "no queue runner (start one: rig queue run)"
        }
    ));
    Ok(table)
}

fn target(job: &Job, cwd: &Path) -> String {
    let shown = |path: &Path| {
        let path = absolute(path).unwrap_or_else(|_| path.to_path_buf());
        path.strip_prefix(cwd)
            .map(Path::to_path_buf)
            .unwrap_or(path)
            .display()
            .to_string()
    };
    match (job.kind, &job.folder) {
        (JobKind::Scan, Some(folder)) => format!("{} → {}", job.target, shown(folder)),
        (JobKind::Scan, None) => job.target.clone(),
        (JobKind::Reconstruct, _) => shown(Path::new(&job.target)),
    }
}

fn message(queue: &Queue, job: &Job, runner_alive: bool, now: f64) -> String {
    let said = job.message.clone().unwrap_or_default();
    match job.state {
        JobState::Running if !runner_alive => {
            format!("the queue runner stopped under it; `rig queue run` resumes it ({said})")
        }
        JobState::Running => {
            let running_for = age(now - job.started.unwrap_or(job.updated));
            match queue.last_log_line(job) {
                Some(line) => format!("running {running_for}; last output: {line}"),
                None => format!("running {running_for}"),
            }
        }
        JobState::Retrying => match job.not_before {
            Some(at) if at > now => format!("next attempt in {}; {said}", age(at - now)),
            _ => said,
        },
        _ => said,
    }
}

/// `42s`, `5m`, `3h`, `2d`.
fn age(seconds: f64) -> String {
    let seconds = seconds.max(0.0) as u64;
    match seconds {
        0..60 => format!("{seconds}s"),
        60..3600 => format!("{}m", seconds / 60),
        3600..86_400 => format!("{}h", seconds / 3600),
        _ => format!("{}d", seconds / 86_400),
    }
}

fn shorten(text: &str, chars: usize) -> String {
    let line = text.replace('\n', " ");
    if line.chars().count() <= chars {
        return line;
    }
    let mut short: String = line.chars().take(chars - 1).collect();
    short.push('…');
    short
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn queue_add_scan_makes_the_request_rig_scan_would_and_a_legacy_list_replays_as_it() {
        let parsed = crate::cli::Cli::try_parse_from([
            "rig",
            "queue",
            "add",
            "scan",
            "--sim",
            "--no-reconstruct",
            "--object=cup",
            "--angles",
            "-90,0,90",
            "--reconstruct-arg=--iters",
            "--lights",
            "4",
            "--fast-sim",
        ])
        .unwrap();
        let crate::cli::Command::Queue(QueueArgs {
            command: QueueCommand::Add(add),
        }) = parsed.command
        else {
            panic!("parsed as {:?}", parsed.command);
        };
        let AddCommand::Scan(scan) = *add else {
            panic!("not a scan job");
        };
        assert_eq!(scan.reconstruct_args, ["--iters"]);
        assert!(scan.no_reconstruct);
        let request = scan.scan.into_request().unwrap();
        assert_eq!(request.object.as_deref(), Some("cup"));
        assert_eq!(request.plan.angles_deg, Some(vec![-90.0, 0.0, 90.0]));
        assert_eq!(request.plan.lights, Some(4));
        assert!(request.simulated().is_some_and(|sim| sim.fast));

        // What a version-1 queue stored for the same job replays as the same request.
        let legacy = [
            "--angles=-90,0,90",
            "--fast-sim",
            "--lights=4",
            "--object=cup",
            "--sim",
        ]
        .map(String::from);
        assert_eq!(legacy_scan_request(&legacy).unwrap(), request);
        let error = legacy_scan_request(&["--object".into(), "cup".into(), "--mesh=x".into()])
            .unwrap_err()
            .to_string();
        assert!(error.contains("--sim"), "{error}");
        assert!(describe_scan(&request).starts_with("scan cup on the simulated rig"));
        // A queued reconstruction's arguments are checked as `rig reconstruct` checks them.
        check_reconstruct_arguments(&["--iters".into(), "50".into()]).unwrap();
        let error = check_reconstruct_arguments(&["--iters".into(), "many".into()])
            .unwrap_err()
            .to_string();
        assert!(error.contains("--iters"), "{error}");
        assert!(check_reconstruct_arguments(&["--no-such-flag".into()]).is_err());
    }

    #[test]
    fn ages_read_at_a_glance() {
        assert_eq!(age(5.2), "5s");
        assert_eq!(age(600.0), "10m");
        assert_eq!(age(7300.0), "2h");
        assert_eq!(age(200_000.0), "2d");
        assert_eq!(shorten("abcdef", 4), "abc…");
    }
}
