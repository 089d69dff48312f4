//! Group commit of finished runs: workers hand their encoded results to one task, which stores
//! whatever has gathered meanwhile (up to [`MAX_GROUP`]) in one transaction
//! ([`queue::finish_many`]). Under load that is one `BEGIN IMMEDIATE` and one WAL commit for
//! several runs, and the writer connection, which submissions share, is taken less often.
//!
//! A group the store refuses is retried run by run, so each worker learns its own run's fate
//! (and a fault in one result cannot fail the others).

use std::sync::Arc;

use tokio::sync::{mpsc, oneshot};

use crate::queue::{self, Claim, FinishedRun};
use crate::store::{DbResult, Store};

/// Most runs stored in one transaction. Submissions wait for the writer while a group is
/// written, so a group is kept to a few runs' rows (each run's metrics and ~30 trace chunks; it
/// was 16 runs): a transaction costs little beyond its rows (no fsync per commit at
/// `synchronous = NORMAL`). What it did to submit p99 is in the README (throughput).
pub const MAX_GROUP: usize = 4;
/// Most trace bytes stored in one transaction (a group holds at least one run): about two full
/// paper-run traces, a few milliseconds of writing. Counted only where the chunks are rows
/// (PostgreSQL): SQLite's are in trace files, written before the transaction, which holds their
/// ~30 index rows only.
pub const MAX_GROUP_BYTES: usize = 1 << 20;

struct Pending {
    claim: Arc<Claim>,
    finished: Arc<FinishedRun>,
    reply: oneshot::Sender<DbResult<bool>>,
}

/// The workers' handle on the group-commit task.
#[derive(Clone)]
pub struct ResultWriter {
    sender: mpsc::Sender<Pending>,
    store: Store,
}

impl ResultWriter {
    /// A handle and the task to run (spawn it); the task ends once every handle is dropped and
    /// the last group is stored.
    pub fn new(store: Store) -> (ResultWriter, impl Future<Output = ()> + Send + 'static) {
        let (sender, receiver) = mpsc::channel(4 * MAX_GROUP);
        let handle = ResultWriter {
            sender,
            store: store.clone(),
        };
        (handle, write_groups(store, receiver))
    }

    /// Stores a finished run (see [`queue::finish`]): true when stored, false when its claim
    /// was no longer current. Its trace file (SQLite) is written and fsynced first, by the caller's
    /// task on a blocking thread ([`queue::write_trace_file`]): the group's transaction then only
    /// names files already durable, and the writer never waits for a file.
    pub async fn store(&self, claim: Arc<Claim>, finished: Arc<FinishedRun>) -> DbResult<bool> {
        queue::write_trace_file(&self.store, &claim, &finished).await?;
        let (reply, answer) = oneshot::channel();
        let pending = Pending {
            claim,
            finished,
            reply,
        };
        if self.sender.send(pending).await.is_err() {
            return Err(sqlx::Error::PoolClosed);
        }
        answer.await.unwrap_or(Err(sqlx::Error::PoolClosed))
    }
}

async fn write_groups(store: Store, mut receiver: mpsc::Receiver<Pending>) {
    let mut received = Vec::with_capacity(MAX_GROUP);
    let chunks_in_rows = store.trace_dir().is_none();
    while receiver.recv_many(&mut received, MAX_GROUP).await > 0 {
        let mut group = Vec::with_capacity(received.len());
        let mut bytes = 0;
        for pending in received.drain(..) {
            let size = match &pending.finished.trace {
                Some(trace) if chunks_in_rows => trace.stored_bytes(),
                _ => 0,
            };
            if !group.is_empty() && bytes + size > MAX_GROUP_BYTES {
                store_group(&store, std::mem::take(&mut group)).await;
                bytes = 0;
            }
            bytes += size;
            group.push(pending);
        }
        store_group(&store, group).await;
    }
}

async fn store_group(store: &Store, group: Vec<Pending>) {
    let results: Vec<(&Claim, &FinishedRun)> = group
        .iter()
        .map(|pending| (pending.claim.as_ref(), pending.finished.as_ref()))
        .collect();
    match queue::finish_many(store, &results).await {
        Ok(stored) => {
            for (pending, stored) in group.into_iter().zip(stored) {
                let _ = pending.reply.send(Ok(stored));
            }
        }
        Err(error) if group.len() == 1 => {
            let _ = group.into_iter().next().map(|p| p.reply.send(Err(error)));
        }
        Err(_) => {
            for pending in group {
                let stored = queue::finish(store, &pending.claim, &pending.finished).await;
                let _ = pending.reply.send(stored);
            }
        }
    }
}
