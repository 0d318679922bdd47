//! Capture and persistence, overlapped: the sequencer hands frames to a bounded channel, and a
//! writer thread encodes them in parallel and commits them in order. A full channel makes the
//! sequencer wait; a frame is never dropped. A stop signal (Ctrl-C, SIGTERM, SIGHUP) finishes
//! the frame in flight and leaves the scan resumable.

use crate::store::{FrameKind, ScanWriter};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use rig::Rig;
use rig::sequencer::{CapturedFrame, ScanPlan, SequenceOutcome, run_sequence};
use std::collections::HashSet;
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use tokio::sync::mpsc;

/// Frames in flight between capture and the writer: enough to ride out a slow fsync, few
/// enough that a crash loses little work (uncommitted frames are recaptured on resume).
const FRAME_QUEUE: usize = 8;
/// Frames the writer encodes in parallel before committing them in order.
const ENCODE_BATCH: usize = 4;
/// Starts listening for a stop signal and returns the flag it sets. Registered before the
/// first frame rather than inside the task: a signal between spawning and the task's first
/// poll would otherwise take the default action (exit).
pub(super) fn cancel_on_stop_signal() -> Result<Arc<AtomicBool>> {
    let cancel = Arc::new(AtomicBool::new(false));
    let on_signal = Arc::clone(&cancel);
    let stop = stop_signals()?;
    tokio::spawn(async move {
        let signal = stop.await;
        on_signal.store(true, Ordering::SeqCst);
        // After SIGHUP the terminal may be gone: a failed write must not stop anything.
        let _ = writeln!(
            std::io::stderr(),
            "interrupted ({signal}): finishing the frame in flight"
        );
    });
    Ok(cancel)
}

/// A future that resolves, with the signal's name, at the first SIGINT (Ctrl-C), SIGTERM or
/// SIGHUP: every polite stop ends a scan the same way, its frame in flight committed, its LEDs
/// off and the scan resumable. Elsewhere only Ctrl-C.
#[cfg(unix)]
fn stop_signals() -> Result<impl std::future::Future<Output = &'static str>> {
    use tokio::signal::unix::{SignalKind, signal};
    let listen = |kind: SignalKind, name: &str| {
        signal(kind).with_context(|| format!("cannot listen for {name}"))
    };
    let mut interrupt = listen(SignalKind::interrupt(), "SIGINT")?;
    let mut terminate = listen(SignalKind::terminate(), "SIGTERM")?;
    let mut hangup = listen(SignalKind::hangup(), "SIGHUP")?;
    Ok(async move {
        tokio::select! {
            _ = interrupt.recv() => "SIGINT",
            _ = terminate.recv() => "SIGTERM",
            _ = hangup.recv() => "SIGHUP",
        }
    })
}

/// Ctrl-C only, where there are no Unix signals.
#[cfg(not(unix))]
fn stop_signals() -> Result<impl std::future::Future<Output = &'static str>> {
    Ok(async {
        match tokio::signal::ctrl_c().await {
            Ok(()) => "Ctrl-C",
            // No way to listen: never resolve, as before when ctrl_c failed.
            Err(_) => std::future::pending().await,
        }
    })
}

/// Runs the capture sequence on `rig` into `writer`: the sequencer feeds a bounded queue, a
/// writer thread encodes and commits. Returns how the sequence ended, the frames committed and
/// the writer (to finish the scan with).
pub async fn capture(
    rig: &Rig,
    plan: &ScanPlan,
    committed_before: &HashSet<(usize, FrameKind)>,
    mut writer: ScanWriter,
    cancel: Arc<AtomicBool>,
    progress: ProgressBar,
) -> Result<(
    Result<SequenceOutcome, rig::sequencer::SequenceError>,
    usize,
    ScanWriter,
)> {
    let (tx, rx) = mpsc::channel::<CapturedFrame>(FRAME_QUEUE);
    let persist = std::thread::Builder::new()
        .name("scan-writer".into())
        .spawn(move || persist_frames(rx, &mut writer).map(|n| (n, writer)))
        .context("cannot start the writer thread")?;
    let outcome = run_sequence(
        rig,
        plan,
        committed_before,
        tx,
        cancel,
        Box::new(move |done, total| {
            progress.set_length(total as u64);
            progress.set_position(done as u64);
        }),
    )
    .await;
    let persisted = tokio::task::spawn_blocking(move || persist.join())
        .await
        .context("waiting for the writer thread")?
        .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?;
    let (committed, writer) = persisted.context("writing frames")?;
    Ok((outcome, committed, writer))
}

/// The scan's progress bar: frames done of the plan's.
pub(super) fn progress_bar(total: u64) -> ProgressBar {
    ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} frames {per_sec} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    )
}

/// The writer thread: takes frames off the queue, encodes a batch in parallel, commits them in
/// capture order. Returns the number committed; stops at the first failure (the sequencer then
/// sees the queue closed and stops too).
fn persist_frames(mut rx: mpsc::Receiver<CapturedFrame>, writer: &mut ScanWriter) -> Result<usize> {
    let mut committed = 0;
    while let Some(first) = rx.blocking_recv() {
        let mut batch = vec![first];
        while batch.len() < ENCODE_BATCH {
            match rx.try_recv() {
                Ok(frame) => batch.push(frame),
                Err(_) => break,
            }
        }
        let encoded: Vec<Result<Vec<u8>, formats::png16::PngError>> = batch
            .par_iter()
            .map(|c| {
                formats::png16::encode_png16_channels(
                    c.frame.width,
                    c.frame.height,
                    c.frame.channels,
                    &c.frame.data,
                )
            })
            .collect();
        for (captured, png) in batch.iter().zip(encoded) {
            let png = png
                .with_context(|| format!("encoding view {} {:?}", captured.view, captured.kind))?;
            writer.commit_retaken(
                captured.view,
                captured.kind,
                &png,
                captured.frame.exposure_us,
                captured.captured_at,
                captured.retakes,
            )?;
            committed += 1;
            if let FrameKind::Light(_) = captured.kind {
                tracing::debug!(view = captured.view, kind = ?captured.kind, "frame committed");
            }
        }
    }
    Ok(committed)
}
