//! What crosses nodes when several share a PostgreSQL store, through `LISTEN/NOTIFY`: a queued
//! run wakes idle workers on every node at once (polling stays as the fallback), and the progress
//! and status events of the runs this node executes reach the watchers (SSE, `WatchRun`) of every
//! other node. Notifications are best-effort, like the event bus: a watcher also re-reads the
//! stored state every second, so the end of a run is never missed. On SQLite (one process)
//! there is nothing to relay.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::postgres::PgListener;
use tokio::sync::{Notify, broadcast, watch};
use tracing::warn;

use crate::run_control::Registry;
use crate::service::events::{EventBus, RunEvent};
use crate::store::{PgStore, QUEUED_CHANNEL, Store};
use crate::worker::Phase;

/// The `NOTIFY` channel of run events.
pub const EVENTS_CHANNEL: &str = "rovlab_events";

/// A run event as notified: who sent it, so a node drops its own when they come back.
#[derive(Serialize, Deserialize)]
struct Relayed {
    origin: String,
    event: RunEvent,
}

/// What the relay connects on a node.
pub struct Relay {
    pub store: Store,
    pub events: EventBus,
    pub running: Arc<Registry>,
    pub work: Arc<Notify>,
}

impl Relay {
    /// Relays until the phase leaves `Running` (at once on SQLite).
    pub async fn run(self, mut phase: watch::Receiver<Phase>) {
        let Store::Postgres(store) = &self.store else {
            let _ = phase.wait_for(|phase| *phase != Phase::Running).await;
            return;
        };
        let origin = uuid::Uuid::now_v7().to_string();
        let remote = Mutex::new(HashSet::new());
        tokio::select! {
            _ = listen(store, &self.events, &self.work, &origin, &remote) => {}
            _ = forward(store, &self.events, &self.running, &origin, &remote) => {}
            _ = phase.wait_for(|phase| *phase != Phase::Running) => {}
        }
    }
}

/// Ids of the runs whose events came from other nodes and have not ended yet.
type RemoteRuns = Mutex<HashSet<String>>;

/// Wakes the workers on queued runs and publishes other nodes' events here, reconnecting after a
/// lost connection (notifications sent meanwhile are lost: the polls cover them).
async fn listen(
    store: &PgStore,
    events: &EventBus,
    work: &Notify,
    origin: &str,
    remote: &RemoteRuns,
) {
    loop {
        let mut listener = match PgListener::connect(store.url()).await {
            Ok(listener) => listener,
            Err(error) => {
                warn!(%error, "LISTEN connection failed; polling until it is back");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        if let Err(error) = listener.listen_all([QUEUED_CHANNEL, EVENTS_CHANNEL]).await {
            warn!(%error, "LISTEN failed; polling until it is back");
            tokio::time::sleep(Duration::from_secs(1)).await;
            continue;
        }
        // Runs queued while not listening are found by the next poll.
        work.notify_waiters();
        while let Ok(Some(notification)) = listener.try_recv().await {
            if notification.channel() == QUEUED_CHANNEL {
                work.notify_waiters();
            } else if let Ok(relayed) = serde_json::from_str::<Relayed>(notification.payload())
                && relayed.origin != origin
            {
                let mut remote = remote.lock().expect("remote runs lock");
                if relayed.event.is_terminal() {
                    remote.remove(&relayed.event.id);
                } else {
                    remote.insert(relayed.event.id.clone());
                }
                drop(remote);
                events.publish(relayed.event);
            }
        }
    }
}

/// Most events notified in one statement.
const RELAY_BATCH: usize = 512;
/// Least time between two notifying statements: events gathered meanwhile go in one, and a
/// run's progress in one only as its latest (so a node finishing hundreds of short runs a second
/// sends a few statements a second, not one per percent of each run). The first event after a
/// quiet spell goes at once.
const RELAY_INTERVAL: Duration = Duration::from_millis(50);

/// Events waiting to be notified, in order per run; a run's progress is replaced by later
/// progress of the same status (watchers see a status change, and the end, always).
#[derive(Default)]
struct Outbox {
    events: Vec<RunEvent>,
    /// Where each run's last event is in `events`, while it may still be replaced.
    replaceable: HashMap<String, usize>,
}

impl Outbox {
    fn push(&mut self, event: RunEvent) {
        if let Some(&at) = self.replaceable.get(&event.id)
            && self.events[at].status == event.status
        {
            self.events[at] = event;
            return;
        }
        if event.is_terminal() {
            self.replaceable.remove(&event.id);
        } else {
            self.replaceable.insert(event.id.clone(), self.events.len());
        }
        self.events.push(event);
    }

    fn take(&mut self) -> Vec<RunEvent> {
        self.replaceable.clear();
        std::mem::take(&mut self.events)
    }
}

/// Notifies the events of the runs this node executes: those in its registry, and the end of a
/// run (published as it leaves the registry) unless the run is another node's. Events gather for
/// [`RELAY_INTERVAL`] after each statement and go in one ([`Outbox`]).
async fn forward(
    store: &PgStore,
    events: &EventBus,
    running: &Registry,
    origin: &str,
    remote: &RemoteRuns,
) {
    let mut received = events.subscribe();
    let mut outbox = Outbox::default();
    let mut quiet_until = tokio::time::Instant::now();
    loop {
        let gather = outbox.events.is_empty() || tokio::time::Instant::now() < quiet_until;
        let next = if gather && outbox.events.len() < RELAY_BATCH {
            tokio::select! {
                event = received.recv() => Some(event),
                _ = tokio::time::sleep_until(quiet_until), if !outbox.events.is_empty() => None,
            }
        } else {
            None
        };
        match next {
            Some(Ok(event)) => {
                if is_local(&event, running, remote) {
                    outbox.push(event);
                }
            }
            Some(Err(broadcast::error::RecvError::Lagged(_))) => {}
            Some(Err(broadcast::error::RecvError::Closed)) => return,
            None => {
                notify_events(store, origin, outbox.take()).await;
                quiet_until = tokio::time::Instant::now() + RELAY_INTERVAL;
            }
        }
    }
}

/// Whether `event` is this node's to relay: events of runs elsewhere came from the listener and
/// are not sent back.
fn is_local(event: &RunEvent, running: &Registry, remote: &RemoteRuns) -> bool {
    running.progress(&event.id).is_some()
        || (event.is_terminal() && !remote.lock().expect("remote runs lock").contains(&event.id))
}

/// One statement notifying `events` in their order (best-effort: a failure is logged).
async fn notify_events(store: &PgStore, origin: &str, events: Vec<RunEvent>) {
    let payloads: Vec<String> = events
        .into_iter()
        .filter_map(|event| {
            let relayed = Relayed {
                origin: origin.to_string(),
                event,
            };
            serde_json::to_string(&relayed).ok()
        })
        .collect();
    if let Err(error) = sqlx::query(
        "SELECT pg_notify($1, payload) FROM UNNEST($2::TEXT[]) WITH ORDINALITY AS p(payload, n) ORDER BY n",
    )
    .bind(EVENTS_CHANNEL)
    .bind(payloads)
    .execute(store.pool())
    .await
    {
        warn!(%error, "notifying run events failed");
    }
}
