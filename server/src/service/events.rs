//! Progress and status of runs as they happen, for SSE and `WatchRun`.
//!
//! Workers publish on one broadcast channel; a watcher subscribes, then reads the stored state, so
//! it misses nothing between the two. Events are best-effort (a slow watcher may lag and skip some);
//! the stored state is the truth and watchers re-read it when they lag or every second.

use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;

use crate::domain::{RunOutcome, RunStatus};
use crate::store::RunRecord;

/// Progress or a status change of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RunEvent {
    pub id: String,
    pub status: RunStatus,
    pub outcome: Option<RunOutcome>,
    /// Simulated time reached (s).
    pub sim_time_s: f64,
    /// Simulated duration of the run (s).
    pub duration_s: f64,
    /// `sim_time_s / duration_s`, 0 to 1.
    pub progress: f64,
}

impl RunEvent {
    pub fn from_record(run: &RunRecord, live_progress: Option<f64>) -> Self {
        let progress = match run.status {
            RunStatus::Done => 1.0,
            _ => live_progress.unwrap_or(run.progress),
        };
        RunEvent {
            id: run.id.clone(),
            status: run.status,
            outcome: run.outcome,
            sim_time_s: progress * run.duration_s,
            duration_s: run.duration_s,
            progress,
        }
    }

    pub fn is_terminal(&self) -> bool {
        self.status.is_terminal()
    }
}

#[derive(Clone)]
pub struct EventBus {
    sender: broadcast::Sender<RunEvent>,
}

impl EventBus {
    pub fn new(capacity: usize) -> Self {
        EventBus {
            sender: broadcast::channel(capacity).0,
        }
    }

    /// Publishes to current watchers (none is fine).
    pub fn publish(&self, event: RunEvent) {
        let _ = self.sender.send(event);
    }

    /// Whether anybody receives events now: an SSE or `WatchRun` stream, or the relay to other
    /// nodes on PostgreSQL. A watcher subscribes before it reads the stored state, so an event
    /// nobody was subscribed for is one nobody could have missed; progress, published ~100
    /// times a run, is only built when this holds.
    pub fn has_watchers(&self) -> bool {
        self.sender.receiver_count() > 0
    }

    pub fn subscribe(&self) -> broadcast::Receiver<RunEvent> {
        self.sender.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn progress(id: &str) -> RunEvent {
        RunEvent {
            id: id.into(),
            status: RunStatus::Running,
            outcome: None,
            sim_time_s: 1.0,
            duration_s: 70.0,
            progress: 1.0 / 70.0,
        }
    }

    #[test]
    fn watchers_are_counted_while_subscribed() {
        let bus = EventBus::new(8);
        assert!(!bus.has_watchers());
        let mut watcher = bus.subscribe();
        assert!(bus.has_watchers());
        bus.publish(progress("run-1"));
        assert_eq!(watcher.try_recv().unwrap(), progress("run-1"));
        drop(watcher);
        assert!(!bus.has_watchers());
    }
}
