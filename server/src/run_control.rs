//! Control of the runs this process is simulating: why one should stop, its live progress, and
//! the registry by run id. Shared by the workers (which set progress and read stop requests), the
//! service (which cancels and reads progress) and the application (which stops all at shutdown).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Why a simulation was asked to stop early. The first reason set wins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum StopReason {
    Cancelled = 1,
    TimedOut = 2,
    /// The server is shutting down past its grace period: the run goes back to the queue.
    Shutdown = 3,
    /// Another worker holds the run now: our result must not be stored.
    LeaseLost = 4,
}

/// Shared between a worker task, its simulation thread and the service (for cancellation).
pub struct RunControl {
    stop: AtomicU8,
    /// Bits of the latest progress (0 to 1) as `f64`.
    progress: AtomicU64,
}

impl RunControl {
    pub(crate) fn new() -> Self {
        RunControl {
            stop: AtomicU8::new(0),
            progress: AtomicU64::new(0f64.to_bits()),
        }
    }

    pub fn request_stop(&self, reason: StopReason) {
        let _ = self
            .stop
            .compare_exchange(0, reason as u8, Ordering::SeqCst, Ordering::SeqCst);
    }

    pub fn stop_reason(&self) -> Option<StopReason> {
        match self.stop.load(Ordering::SeqCst) {
            1 => Some(StopReason::Cancelled),
            2 => Some(StopReason::TimedOut),
            3 => Some(StopReason::Shutdown),
            4 => Some(StopReason::LeaseLost),
            _ => None,
        }
    }

    pub fn progress(&self) -> f64 {
        f64::from_bits(self.progress.load(Ordering::Relaxed))
    }

    pub(crate) fn set_progress(&self, progress: f64) {
        self.progress.store(progress.to_bits(), Ordering::Relaxed);
    }
}

/// The runs this process is simulating, by id.
#[derive(Default)]
pub struct Registry {
    runs: Mutex<HashMap<String, Arc<RunControl>>>,
}

impl Registry {
    pub(crate) fn insert(&self, id: &str) -> Arc<RunControl> {
        let control = Arc::new(RunControl::new());
        self.runs
            .lock()
            .expect("registry lock")
            .insert(id.to_string(), control.clone());
        control
    }

    pub(crate) fn remove(&self, id: &str) {
        self.runs.lock().expect("registry lock").remove(id);
    }

    pub fn progress(&self, id: &str) -> Option<f64> {
        self.runs
            .lock()
            .expect("registry lock")
            .get(id)
            .map(|control| control.progress())
    }

    /// Asks a local run to stop as cancelled; a no-op for runs not simulating here.
    pub fn cancel(&self, id: &str) {
        if let Some(control) = self.runs.lock().expect("registry lock").get(id) {
            control.request_stop(StopReason::Cancelled);
        }
    }

    pub fn stop_all(&self, reason: StopReason) {
        for control in self.runs.lock().expect("registry lock").values() {
            control.request_stop(reason);
        }
    }

    pub fn len(&self) -> usize {
        self.runs.lock().expect("registry lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
