//! The poison-tolerant lock every driver thread of the rig shares state with.

/// Locks `mutex` even when a thread panicked while holding it: the state a worker thread (a
/// link reader, a camera stream, a simulated device) shares is kept consistent by each
/// update, so a panic on one thread must not take the driver, the camera or the simulator
/// down with it. The one poison-tolerant lock of the workspace; `sim` uses it too.
pub fn lock_unpoisoned<T>(mutex: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}
