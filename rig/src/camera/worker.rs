//! The one camera worker of every device backend (V4L2, nokhwa, Aravis): a thread that owns
//! a blocking device, answers the async camera's requests, and between them keeps the device's
//! stream drained; the time-out of every request; and re-opening the device after a time-out
//! or a failure.
//!
//! Why a thread per device: the drivers' calls block (a dequeue waits for the next frame), some
//! devices may not leave the thread that opened them (nokhwa's camera is not `Send`, Aravis'
//! objects are raw pointers), and a stream that is not drained fills the driver's queue with
//! stale frames. So the device is opened *on* the worker thread and never leaves it; the async
//! side sends it requests over a channel and waits for each reply with a time-out.
//!
//! What the worker guarantees:
//! - Requests are served in the order they were sent: jobs (settings, queries) run between two
//!   frames; each capture is answered with a frame dequeued after the worker saw the request,
//!   the oldest waiting capture first.
//! - A request not answered in time fails with [`WorkerError::TimedOut`] and tears the session
//!   down; a worker that ended (the stream failed, it panicked) fails the request with
//!   [`WorkerError::Stopped`] and why. Either way the device is re-opened before its next use
//!   ([`Worker::reopen`]), after the old thread let go of it.
//!
//! Two kinds of device use it: a free-running stream (V4L2, nokhwa), whose captures are
//! [`Worker::capture`] requests answered by [`StreamingDevice::next_frame`]; and a camera that
//! makes a frame only when triggered (Aravis), whose captures are jobs ([`Worker::run`]) that
//! trigger and take the frame, and whose `next_frame` only gives back frames nobody asked for.
//! What it is not for: decoding or settings logic (each backend brings its own, run as jobs).

use crate::camera::panic_message;
use crate::sync::lock_unpoisoned as lock;
use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::mpsc as std_mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// A device the worker streams from: the blocking calls it makes between requests.
pub(crate) trait StreamingDevice: 'static {
    /// A frame as the device decodes it.
    type Frame: Send + 'static;
    /// What opening the device or a job on it fails with.
    type Error: Send + 'static;

    /// Waits for the next frame, for a bounded time (so the worker sees new requests and the
    /// end of its session), and decodes it only when `wanted` (a capture waits for it):
    /// decoding frames nobody asked for would only cost time.
    ///
    /// An error means the stream cannot go on (the device went away); the worker then ends
    /// and the failure is reported to the request waiting for it.
    fn next_frame(&mut self, wanted: bool) -> Result<Dequeued<Self::Frame>, String>;

    /// Stops the stream and releases the device when the session ends; dropping it by
    /// default.
    fn close(self)
    where
        Self: Sized,
    {
    }
}

/// What one call of [`StreamingDevice::next_frame`] got.
#[derive(Debug, PartialEq)]
pub(crate) enum Dequeued<F> {
    /// No frame for a capture: the wait ran out, or the frame was not wanted or was corrupt.
    Nothing,
    /// A decoded frame, for the oldest waiting capture.
    Frame(F),
    /// A frame a capture wanted could not be decoded: dropped, the capture takes the next.
    Malformed(String),
}

/// Why a request to the worker failed.
#[derive(Debug, PartialEq)]
pub(crate) enum WorkerError<E> {
    /// The device's own error: opening it or a job on it failed.
    Device(E),
    /// No answer within this time; the session was torn down.
    TimedOut(Duration),
    /// The worker thread ended (or never started): why.
    Stopped(String),
}

/// A job run on the worker thread, with the device.
type Job<D> = Box<dyn FnOnce(&mut D) + Send>;

/// What the async side asks of the worker thread.
enum Request<D: StreamingDevice> {
    /// Run this between two frames.
    Job(Job<D>),
    /// Send the first frame dequeued from now on.
    Capture(oneshot::Sender<D::Frame>),
}

/// A running worker thread.
struct Session<D: StreamingDevice> {
    requests: std_mpsc::Sender<Request<D>>,
    /// Why the thread ended, if it failed (read once the reply channel closes).
    failure: Arc<Mutex<Option<String>>>,
    thread: JoinHandle<()>,
}

/// How re-opening a device goes: how long the old thread gets to let go of the device, how
/// long opening is retried, and how often.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ReopenPolicy {
    /// How long to wait for the thread of the torn-down session to end.
    pub join_wait: Duration,
    /// How long to keep trying (a USB camera that hung may be re-enumerated meanwhile).
    pub retry_for: Duration,
    /// Pause between tries.
    pub interval: Duration,
    /// How long one opening may take.
    pub open_timeout: Duration,
}

/// The async side of one device's worker thread (see the [module documentation](self)).
pub(crate) struct Worker<D: StreamingDevice> {
    /// The thread's name, for tools that list threads.
    thread_name: &'static str,
    session: Option<Session<D>>,
    /// The thread of a torn-down session, joined before the device is opened again.
    retired: Option<JoinHandle<()>>,
}

impl<D: StreamingDevice> Worker<D> {
    /// A worker with no device open yet.
    pub fn new(thread_name: &'static str) -> Self {
        Self {
            thread_name,
            session: None,
            retired: None,
        }
    }

    /// Whether a session is running (none after a time-out or a failure, until re-opened).
    pub fn is_open(&self) -> bool {
        self.session.is_some()
    }

    /// Starts a thread that opens the device with `open` (there, since a device need not be
    /// `Send`), answers with what opening found, and then streams until the session ends.
    /// Opening that takes longer than `open_timeout` fails with [`WorkerError::TimedOut`].
    pub async fn start<O: Send + 'static>(
        &mut self,
        open: impl FnOnce() -> Result<(D, O), D::Error> + Send + 'static,
        open_timeout: Duration,
    ) -> Result<O, WorkerError<D::Error>> {
        self.retire();
        let (requests, receiver) = std_mpsc::channel();
        let (ready, opened) = oneshot::channel();
        let failure = Arc::new(Mutex::new(None));
        let thread_failure = Arc::clone(&failure);
        let thread = std::thread::Builder::new()
            .name(self.thread_name.to_string())
            .spawn(move || run_thread(open, ready, receiver, &thread_failure))
            .map_err(|e| WorkerError::Stopped(format!("cannot start its thread: {e}")))?;
        let session = Session {
            requests,
            failure,
            thread,
        };
        match tokio::time::timeout(open_timeout, opened).await {
            Ok(Ok(Ok(found))) => {
                self.session = Some(session);
                Ok(found)
            }
            Ok(Ok(Err(error))) => Err(WorkerError::Device(error)),
            Ok(Err(_)) => Err(WorkerError::Stopped(
                lock(&session.failure)
                    .take()
                    .unwrap_or_else(|| "its thread ended while opening".to_string()),
            )),
            Err(_) => {
                // The thread is left to finish opening and then sees its session gone.
                self.retired = Some(session.thread);
                Err(WorkerError::TimedOut(open_timeout))
            }
        }
    }

    /// Opens the device again after the session was torn down: waits (up to
    /// `policy.join_wait`) for the old thread to let go of the device, then starts a new one
    /// with `open()`, retrying while `retry` says the failure may pass, for up to
    /// `policy.retry_for`.
    pub async fn reopen<O: Send + 'static, F>(
        &mut self,
        policy: &ReopenPolicy,
        mut open: impl FnMut() -> F,
        retry: impl Fn(&WorkerError<D::Error>) -> bool,
    ) -> Result<O, WorkerError<D::Error>>
    where
        F: FnOnce() -> Result<(D, O), D::Error> + Send + 'static,
    {
        self.retire();
        self.join_retired(policy.join_wait).await;
        let deadline = Instant::now() + policy.retry_for;
        loop {
            match self.start(open(), policy.open_timeout).await {
                Ok(found) => return Ok(found),
                Err(error) if retry(&error) && Instant::now() < deadline => {
                    tracing::debug!(thread = self.thread_name, "re-opening failed; retrying");
                    tokio::time::sleep(policy.interval).await;
                    // A try that timed out left its thread behind, still holding the device.
                    self.join_retired(policy.join_wait).await;
                }
                Err(error) => return Err(error),
            }
        }
    }

    /// Runs `job` on the worker thread between two frames and returns its result, waiting up
    /// to `timeout`.
    pub async fn run<T: Send + 'static>(
        &mut self,
        job: impl FnOnce(&mut D) -> Result<T, D::Error> + Send + 'static,
        timeout: Duration,
    ) -> Result<T, WorkerError<D::Error>> {
        let (reply, answer) = oneshot::channel();
        let job: Job<D> = Box::new(move |device| {
            let _ = reply.send(job(device));
        });
        self.exchange(Request::Job(job), answer, timeout)
            .await?
            .map_err(WorkerError::Device)
    }

    /// The first frame the worker dequeues after it saw this request, waiting up to `timeout`.
    pub async fn capture(&mut self, timeout: Duration) -> Result<D::Frame, WorkerError<D::Error>> {
        let (reply, answer) = oneshot::channel();
        self.exchange(Request::Capture(reply), answer, timeout)
            .await
    }

    /// Tears the session down: the thread ends once its current call returns, and is joined
    /// before the device is opened again.
    pub fn retire(&mut self) {
        if let Some(session) = self.session.take() {
            // Dropping the request sender ends the thread's loop.
            self.retired = Some(session.thread);
        }
    }

    /// Sends `request` and waits for its answer; a time-out or a thread that ended tears the
    /// session down.
    async fn exchange<T>(
        &mut self,
        request: Request<D>,
        answer: oneshot::Receiver<T>,
        timeout: Duration,
    ) -> Result<T, WorkerError<D::Error>> {
        let Some(session) = &self.session else {
            return Err(WorkerError::Stopped("the device is not open".to_string()));
        };
        if session.requests.send(request).is_ok() {
            match tokio::time::timeout(timeout, answer).await {
                Ok(Ok(value)) => return Ok(value),
                // The thread ended with the request unanswered.
                Ok(Err(_)) => {}
                Err(_) => {
                    self.retire();
                    return Err(WorkerError::TimedOut(timeout));
                }
            }
        }
        let message = lock(&session.failure)
            .take()
            .unwrap_or_else(|| "the worker thread ended".to_string());
        self.retire();
        Err(WorkerError::Stopped(message))
    }

    /// Waits up to `wait` for the thread of a torn-down session to end: the device must be
    /// off it before it is opened again. A thread stuck in the driver is left behind.
    async fn join_retired(&mut self, wait: Duration) {
        let Some(thread) = self.retired.take() else {
            return;
        };
        let joined = tokio::time::timeout(wait, tokio::task::spawn_blocking(move || thread.join()));
        if joined.await.is_err() {
            tracing::warn!(
                thread = self.thread_name,
                ?wait,
                "the old worker thread did not stop; re-opening anyway"
            );
        }
    }
}

/// The worker thread: opens the device, reports what opening found, streams, and records why
/// it stopped where it failed. A panic is caught and recorded like a failure *before* the
/// replies waiting on this thread are dropped, so the requests they answer can tell why.
fn run_thread<D: StreamingDevice, O>(
    open: impl FnOnce() -> Result<(D, O), D::Error>,
    ready: oneshot::Sender<Result<O, D::Error>>,
    requests: std_mpsc::Receiver<Request<D>>,
    failure: &Mutex<Option<String>>,
) {
    let mut device = match catch_unwind(AssertUnwindSafe(open)) {
        Ok(Ok((device, found))) => {
            let _ = ready.send(Ok(found));
            device
        }
        Ok(Err(error)) => {
            let _ = ready.send(Err(error));
            return;
        }
        Err(panic) => {
            *lock(failure) = Some(panicked(&*panic));
            return;
        }
    };
    let mut waiting = VecDeque::new();
    let served = catch_unwind(AssertUnwindSafe(|| {
        serve(&mut device, &requests, &mut waiting)
    }))
    .unwrap_or_else(|panic| Err(panicked(&*panic)));
    if let Err(message) = served {
        tracing::warn!(%message, "camera streaming stopped");
        *lock(failure) = Some(message);
    }
    drop(waiting);
    // Closing a stream that went away may panic in the driver's bindings: it must not take the
    // thread's report with it.
    if let Err(panic) = catch_unwind(AssertUnwindSafe(move || device.close())) {
        tracing::warn!(error = panicked(&*panic), "closing the camera failed");
    }
}

fn panicked(panic: &(dyn std::any::Any + Send)) -> String {
    format!("the camera thread panicked: {}", panic_message(panic))
}

/// Serves requests between frames until the session ends (`Ok`) or the stream fails.
fn serve<D: StreamingDevice>(
    device: &mut D,
    requests: &std_mpsc::Receiver<Request<D>>,
    waiting: &mut VecDeque<oneshot::Sender<D::Frame>>,
) -> Result<(), String> {
    loop {
        loop {
            match requests.try_recv() {
                Ok(Request::Job(job)) => job(device),
                Ok(Request::Capture(reply)) => waiting.push_back(reply),
                Err(std_mpsc::TryRecvError::Empty) => break,
                Err(std_mpsc::TryRecvError::Disconnected) => return Ok(()),
            }
        }
        // A capture that gave up (its future dropped) no longer wants a frame.
        waiting.retain(|reply| !reply.is_closed());
        match device.next_frame(!waiting.is_empty())? {
            Dequeued::Nothing => {}
            Dequeued::Frame(frame) => {
                if let Some(reply) = waiting.pop_front() {
                    let _ = reply.send(frame);
                }
            }
            Dequeued::Malformed(error) => {
                tracing::warn!(%error, "dropping a malformed frame");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

    /// What a fake device and its test share.
    #[derive(Default)]
    struct Shared {
        /// `next_frame` blocks while this is set (a hung driver).
        hang: AtomicBool,
        /// `next_frame` fails once when this is set (an unplugged camera).
        fail: AtomicBool,
        /// The next frame fails to decode when this is set.
        malformed: AtomicBool,
        opens: AtomicUsize,
        /// Frames dequeued, across opens.
        dequeued: AtomicU64,
        closes: AtomicUsize,
    }

    /// A device that makes a frame every millisecond, numbered by the count dequeued so far.
    struct FakeDevice {
        shared: Arc<Shared>,
        /// A setting, changed by jobs.
        exposure_us: u32,
    }

    impl StreamingDevice for FakeDevice {
        type Frame = u64;
        type Error = String;

        fn next_frame(&mut self, wanted: bool) -> Result<Dequeued<u64>, String> {
            while self.shared.hang.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(1));
            }
            if self.shared.fail.swap(false, Ordering::SeqCst) {
                return Err("the device went away".to_string());
            }
            std::thread::sleep(Duration::from_millis(1));
            let number = self.shared.dequeued.fetch_add(1, Ordering::SeqCst);
            if !wanted {
                return Ok(Dequeued::Nothing);
            }
            if self.shared.malformed.swap(false, Ordering::SeqCst) {
                return Ok(Dequeued::Malformed(format!("frame {number} is short")));
            }
            Ok(Dequeued::Frame(number))
        }

        fn close(self) {
            self.shared.closes.fetch_add(1, Ordering::SeqCst);
        }
    }

    const TIMEOUT: Duration = Duration::from_millis(300);

    fn opener(
        shared: &Arc<Shared>,
        exposure_us: u32,
    ) -> impl FnOnce() -> Result<(FakeDevice, u32), String> + Send + 'static {
        let shared = Arc::clone(shared);
        move || {
            shared.opens.fetch_add(1, Ordering::SeqCst);
            let device = FakeDevice {
                shared,
                exposure_us,
            };
            Ok((device, exposure_us))
        }
    }

    fn policy() -> ReopenPolicy {
        ReopenPolicy {
            join_wait: Duration::from_secs(1),
            retry_for: Duration::from_secs(1),
            interval: Duration::from_millis(10),
            open_timeout: Duration::from_secs(1),
        }
    }

    async fn started(shared: &Arc<Shared>) -> Worker<FakeDevice> {
        let mut worker = Worker::new("test-camera");
        assert_eq!(worker.start(opener(shared, 100), TIMEOUT).await, Ok(100));
        worker
    }

    #[tokio::test]
    async fn jobs_run_on_the_device_and_captures_get_frames_dequeued_after_the_request() {
        let shared = Arc::new(Shared::default());
        let mut worker = started(&shared).await;
        let read = worker
            .run(
                |device| {
                    device.exposure_us = 250;
                    Ok(device.exposure_us)
                },
                TIMEOUT,
            )
            .await;
        assert_eq!(read, Ok(250));
        let before = shared.dequeued.load(Ordering::SeqCst);
        let frame = worker.capture(TIMEOUT).await.unwrap();
        assert!(
            frame >= before,
            "frame {frame} was dequeued before the request ({before})"
        );
        // The worker kept streaming meanwhile: nothing stale is left for the next capture.
        while shared.dequeued.load(Ordering::SeqCst) < frame + 20 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let later = shared.dequeued.load(Ordering::SeqCst);
        assert!(worker.capture(TIMEOUT).await.unwrap() >= later);
        let failed = worker.run(|_| Err::<(), _>("refused".to_string()), TIMEOUT);
        assert_eq!(
            failed.await,
            Err(WorkerError::Device("refused".to_string()))
        );
        assert!(
            worker.is_open(),
            "a job's own error leaves the session open"
        );
    }

    #[tokio::test]
    async fn requests_are_answered_in_the_order_they_were_sent() {
        let shared = Arc::new(Shared::default());
        let worker = started(&shared).await;
        // Queue jobs and captures while the device hangs, so the worker sees them all at once.
        shared.hang.store(true, Ordering::SeqCst);
        let order = Arc::new(Mutex::new(Vec::new()));
        let session = worker.session.as_ref().unwrap();
        let mut frames = Vec::new();
        for step in 0..3 {
            let order = Arc::clone(&order);
            let job: Job<FakeDevice> = Box::new(move |_| lock(&order).push(step));
            session.requests.send(Request::Job(job)).unwrap();
            let (reply, frame) = oneshot::channel();
            session.requests.send(Request::Capture(reply)).unwrap();
            frames.push(frame);
        }
        shared.hang.store(false, Ordering::SeqCst);
        let mut numbers = Vec::new();
        for frame in frames {
            numbers.push(tokio::time::timeout(TIMEOUT, frame).await.unwrap().unwrap());
        }
        assert_eq!(*lock(&order), [0, 1, 2]);
        assert!(
            numbers.windows(2).all(|pair| pair[0] < pair[1]),
            "captures answered out of order: {numbers:?}"
        );
    }

    #[tokio::test]
    async fn a_malformed_frame_is_dropped_and_the_capture_takes_the_next() {
        let shared = Arc::new(Shared::default());
        let mut worker = started(&shared).await;
        shared.malformed.store(true, Ordering::SeqCst);
        assert!(worker.capture(TIMEOUT).await.is_ok());
        assert!(
            !shared.malformed.load(Ordering::SeqCst),
            "no frame was malformed"
        );
    }

    #[tokio::test]
    async fn a_hung_device_times_out_and_is_reopened_after_its_thread_lets_go() {
        let shared = Arc::new(Shared::default());
        let mut worker = started(&shared).await;
        shared.hang.store(true, Ordering::SeqCst);
        assert_eq!(
            worker.capture(TIMEOUT).await,
            Err(WorkerError::TimedOut(TIMEOUT))
        );
        assert!(!worker.is_open());
        assert_eq!(
            worker.run(|_| Ok(()), TIMEOUT).await,
            Err(WorkerError::Stopped("the device is not open".to_string()))
        );
        // The hung thread lets go of the device once the driver returns.
        let unhang = Arc::clone(&shared);
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(50)).await;
            unhang.hang.store(false, Ordering::SeqCst);
        });
        let reopened = worker
            .reopen(&policy(), || opener(&shared, 200), |_| true)
            .await;
        assert_eq!(reopened, Ok(200));
        assert_eq!(
            shared.closes.load(Ordering::SeqCst),
            1,
            "old device closed first"
        );
        assert_eq!(shared.opens.load(Ordering::SeqCst), 2);
        assert!(worker.capture(TIMEOUT).await.is_ok());
    }

    #[tokio::test]
    async fn a_failed_stream_reports_why_and_reopening_retries_until_the_device_is_back() {
        let shared = Arc::new(Shared::default());
        let mut worker = started(&shared).await;
        shared.fail.store(true, Ordering::SeqCst);
        assert_eq!(
            worker.capture(TIMEOUT).await,
            Err(WorkerError::Stopped("the device went away".to_string()))
        );
        // The device is missing for the first two tries.
        let tries = Arc::new(AtomicUsize::new(0));
        let reopened = worker
            .reopen(
                &policy(),
                || {
                    let (tries, open) = (Arc::clone(&tries), opener(&shared, 300));
                    move || match tries.fetch_add(1, Ordering::SeqCst) {
                        0 | 1 => Err("no such device".to_string()),
                        _ => open(),
                    }
                },
                |error| matches!(error, WorkerError::Device(message) if message == "no such device"),
            )
            .await;
        assert_eq!(reopened, Ok(300));
        assert_eq!(tries.load(Ordering::SeqCst), 3);
        assert!(worker.capture(TIMEOUT).await.is_ok());
        // A failure `retry` does not accept ends the reopening at once.
        worker.retire();
        let refused = worker
            .reopen(
                &policy(),
                || || Err::<(FakeDevice, u32), _>("refused".to_string()),
                |_| false,
            )
            .await;
        assert_eq!(refused, Err(WorkerError::Device("refused".to_string())));
    }

    #[tokio::test]
    async fn a_panicking_device_is_reported_not_hung() {
        struct Panics;
        impl StreamingDevice for Panics {
            type Frame = ();
            type Error = String;
            fn next_frame(&mut self, _wanted: bool) -> Result<Dequeued<()>, String> {
                panic!("driver bug")
            }
        }
        let mut worker = Worker::new("test-camera");
        worker.start(|| Ok((Panics, ())), TIMEOUT).await.unwrap();
        let error = worker.capture(TIMEOUT).await.unwrap_err();
        assert_eq!(
            error,
            WorkerError::Stopped("the camera thread panicked: driver bug".to_string())
        );
        let stuck = Worker::<Panics>::new("test-camera")
            .start(
                || {
                    std::thread::sleep(Duration::from_millis(200));
                    Ok((Panics, ()))
                },
                Duration::from_millis(20),
            )
            .await;
        assert_eq!(stuck, Err(WorkerError::TimedOut(Duration::from_millis(20))));
    }
}
